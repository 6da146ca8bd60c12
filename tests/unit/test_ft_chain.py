"""The F/T chain (nldamp.ft.chain): frames, tool gravity, tare, the Kalman filter and its gate,
the low-pass baseline, and the validation of every parameter. Checked against hand statics,
the simulated sensor's inverse transform and the filters' own analytic properties."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from nldamp.errors import ConfigError
from nldamp.ft.chain import ChainParams, WrenchChain
from nldamp.ft.filters import KalmanParams, LowPass, LowPassParams, PassThrough, WrenchKalman
from nldamp.ft.frames import SensorMounting, ToolLoad, planar_tool_pose, propagate_noise_std
from nldamp.sim.sensor import sensor_reading
from nldamp.types import Wrench

T = 1e-3
SIGMA = np.array([0.06, 0.06, 0.0013])

MOUNTINGS = {
    "identity": SensorMounting(),
    "planar": SensorMounting.planar(0.7, (-0.12, 0.03)),
    "flipped": SensorMounting(Rotation.from_euler("x", np.pi).as_matrix(), (-0.08, 0.0, 0.02)),
    "random": SensorMounting(Rotation.random(random_state=3).as_matrix(), (0.05, -0.02, 0.04)),
}
TOOL = ToolLoad(mass=0.8, com=(0.01, -0.02, 0.06))


def _kf(**kw: object) -> WrenchKalman:
    params: dict[str, object] = {"period": T, "noise_std": SIGMA, "accel_psd": (1e4, 1e4, 5.0)}
    params.update(kw)
    return WrenchKalman(KalmanParams(**params))  # type: ignore[arg-type]


def _chain(mounting: SensorMounting = MOUNTINGS["planar"], tool: ToolLoad = TOOL,
           bias: object = None) -> WrenchChain:
    return WrenchChain(ChainParams(mounting, tool), _kf(), bias)  # type: ignore[arg-type]


def _poses(seed: int, count: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [np.array([rng.uniform(-2, 2), rng.uniform(-2, 2), rng.uniform(-np.pi, np.pi)])
            for _ in range(count)]


# ---------------------------------------------------------------------------------------------
# frames and gravity


@pytest.mark.parametrize("name", list(MOUNTINGS))
def test_sensor_model_reading_round_trips_to_the_plant_wrench(name: str) -> None:
    mounting = MOUNTINGS[name]
    rng = np.random.default_rng(1)
    for pose in _poses(2, 25):
        R, p = planar_tool_pose(pose)
        f_s = rng.normal(0.0, 20.0, 3)
        w = sensor_reading(f_s, R, p, mounting, TOOL)
        out = _chain(mounting).process(Wrench(w, 0.0, 0), R, p)
        np.testing.assert_allclose(out.raw, f_s, rtol=0, atol=1e-12)
        # the first sample initialises the filter on the measurement itself
        np.testing.assert_allclose(out.value, f_s, rtol=0, atol=1e-12)
        assert out.accepted


def test_frame_transform_matches_hand_statics() -> None:
    """Sensor 0.1 m behind the tip along the tool's x, tool along base x; the tool pushes the
    workpiece with F_s = (0, 10) N at the tip: about the sensor origin that is τ_z = 0.1 · 10."""
    mounting = SensorMounting.planar(0.0, (-0.1, 0.0))
    R, p = planar_tool_pose((0.5, 0.2, 0.0))
    w = sensor_reading(np.array([0.0, 10.0, 0.0]), R, p, mounting, ToolLoad())
    np.testing.assert_allclose(w, [0, 10, 0, 0, 0, 1.0], atol=1e-12)
    # the same sensor rotated by +90° about z sees the force along its −x axis
    mounting = SensorMounting.planar(np.pi / 2, (-0.1, 0.0))
    w = sensor_reading(np.array([0.0, 10.0, 0.0]), R, p, mounting, ToolLoad())
    np.testing.assert_allclose(w, [10, 0, 0, 0, 0, 1.0], atol=1e-12)
    back = WrenchChain(ChainParams(mounting), _kf()).process(Wrench(w, 0.0, 0), R, p)
    np.testing.assert_allclose(back.raw, [0, 10, 0], atol=1e-12)


def _unloaded_reading(mounting: SensorMounting, tool: ToolLoad, R_base_tool: np.ndarray) -> np.ndarray:
    """Statics in the base frame, written independently of the chain: the sensor carries the
    tool's weight m g at its COM c, so it applies −m g and −(c × m g) about its origin."""
    R_bs = R_base_tool @ mounting.rotation
    weight = tool.mass * np.asarray(tool.gravity)
    c_base = R_bs @ np.asarray(tool.com)
    return np.concatenate([R_bs.T @ -weight, R_bs.T @ -np.cross(c_base, weight)])


@pytest.mark.parametrize("name", list(MOUNTINGS))
def test_unloaded_sensor_reads_zero_at_every_pose(name: str) -> None:
    mounting = MOUNTINGS[name]
    for pose in _poses(5, 40):
        R, p = planar_tool_pose(pose)
        w = _unloaded_reading(mounting, TOOL, R)
        assert np.linalg.norm(w[:3]) == pytest.approx(TOOL.mass * 9.81)
        out = _chain(mounting).process(Wrench(w, 0.0, 0), R, p)
        np.testing.assert_allclose(out.raw, 0.0, atol=1e-12)
        # without the compensation the same sample would read as a contact force
        bare = WrenchChain(ChainParams(mounting), _kf()).process(Wrench(w, 0.0, 0), R, p)
        assert np.abs(bare.raw[:2]).max() > 0.5


def test_gravity_along_a_configured_axis() -> None:
    tool = ToolLoad(mass=2.0, com=(0.0, 0.0, 0.1), gravity=(0.0, 0.0, -9.81))
    mounting = MOUNTINGS["random"]
    for pose in _poses(6, 10):
        R, p = planar_tool_pose(pose)
        out = _chain(mounting, tool).process(Wrench(_unloaded_reading(mounting, tool, R), 0.0, 0), R, p)
        np.testing.assert_allclose(out.raw, 0.0, atol=1e-12)


def test_lever_arm_propagates_force_noise_into_torque() -> None:
    mounting = SensorMounting.planar(0.4, (-0.1, 0.0))
    std = propagate_noise_std((0.06, 0.06, 0.06, 0.0013, 0.0013, 0.0013), mounting, np.eye(3))
    np.testing.assert_allclose(std[:2], 0.06)
    assert std[2] == pytest.approx(math.hypot(0.0013, 0.1 * 0.06))


# ---------------------------------------------------------------------------------------------
# tare


def test_tare_removes_a_bias_measured_at_another_pose() -> None:
    mounting = MOUNTINGS["planar"]
    bias = np.array([1.5, -0.7, 3.0, 0.05, -0.02, 0.11])
    rng = np.random.default_rng(7)
    R0, p0 = planar_tool_pose((1.0, 0.5, 0.3))
    samples = [Wrench(sensor_reading(np.zeros(3), R0, p0, mounting, TOOL) + bias
                      + rng.normal(0, 0.01, 6), k * T, k) for k in range(400)]
    chain = _chain(mounting)
    got = chain.tare(samples, R0, p0)
    np.testing.assert_allclose(got, bias, atol=3e-3)
    np.testing.assert_allclose(chain.bias, bias, atol=3e-3)
    R1, p1 = planar_tool_pose((0.2, 1.4, 2.5))          # the tool weight now pulls another way
    f_s = np.array([4.0, -12.0, 0.8])
    out = chain.process(Wrench(sensor_reading(f_s, R1, p1, mounting, TOOL) + bias, 1.0, 500), R1, p1)
    np.testing.assert_allclose(out.raw, f_s, atol=3e-3)
    untared = _chain(mounting).process(Wrench(sensor_reading(f_s, R1, p1, mounting, TOOL) + bias, 1.0, 0),
                                       R1, p1)
    assert np.abs(untared.raw - f_s).max() > 0.5


def test_tare_resets_the_filter_and_bias_can_be_given() -> None:
    chain = _chain(bias=np.full(6, 0.5))
    np.testing.assert_allclose(chain.bias, 0.5)
    R, p = planar_tool_pose((1.0, 0.0, 0.0))
    chain.process(Wrench(np.ones(6), 0.0, 0), R, p)
    chain.tare([Wrench(np.ones(6), 0.0, 0)], R, p)
    assert np.all(np.isnan(chain.filter.step(np.full(3, np.nan)).value))   # no estimate survives


def test_tare_rejects_empty_and_non_finite_samples() -> None:
    chain = _chain()
    R, p = planar_tool_pose((1.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="at least one"):
        chain.tare([], R, p)
    bad = [Wrench(np.zeros(6), 0.0, 0), Wrench(np.array([0, 0, np.nan, 0, 0, 0.0]), 0.001, 1)]
    with pytest.raises(ConfigError, match=r"finite.*\[1\]"):
        chain.tare(bad, R, p)
    np.testing.assert_array_equal(chain.bias, 0.0)      # a failed tare changes nothing


# ---------------------------------------------------------------------------------------------
# Kalman filter


def _noisy(f: np.ndarray, n: int, seed: int, sigma: np.ndarray = SIGMA) -> np.ndarray:
    return f + np.random.default_rng(seed).normal(0.0, 1.0, (n, 3)) * sigma


def test_kalman_converges_on_a_constant_force_and_shrinks_the_noise() -> None:
    f = np.array([5.0, -20.0, 0.3])
    kf = _kf()
    values = np.array([kf.step(z).value for z in _noisy(f, 6000, 11)])
    tail = values[1000:]
    gain = kf.params.noise_gain()
    assert np.all(gain < 0.6)
    # the mean is within a few std of the output noise (correlated: allow 5 of them)
    np.testing.assert_array_less(np.abs(tail.mean(axis=0) - f), 5 * gain * SIGMA)
    np.testing.assert_allclose(tail.std(axis=0), gain * SIGMA, rtol=0.15)
    np.testing.assert_array_less(tail.std(axis=0), 0.6 * SIGMA)


def test_kalman_estimates_the_rate_of_a_ramp() -> None:
    slope = np.array([200.0, -50.0, 2.0])                # [N/s, N/s, N m/s]
    t = np.arange(3000) * T
    z = _noisy(np.zeros(3), t.size, 12) + np.outer(t, slope)
    kf = _kf()
    out = [kf.step(zk) for zk in z]
    rates = np.array([o.rate for o in out[1000:]])
    np.testing.assert_allclose(rates.mean(axis=0), slope, rtol=0.02)
    values = np.array([o.value for o in out[1000:]])
    # a constant-rate model follows a ramp without lag
    np.testing.assert_array_less(np.abs((values - np.outer(t[1000:], slope)).mean(axis=0)), 0.5 * SIGMA)


def test_gate_rejects_a_single_spike_without_being_pulled() -> None:
    f = np.array([5.0, -20.0, 0.3])
    kf, twin = _kf(), _kf()
    for z in _noisy(f, 500, 13):
        before = kf.step(z)
        twin.step(z)
    rejected_before = kf.rejections.copy()               # the gate's 0.1 % false alarms
    spike = f + np.array([3.0, 0.0, 0.0])               # 50 σ on F_x only
    out = kf.step(spike)
    assert not out.accepted and not out.reinit
    assert out.d2[0] > 10.83 and out.d2[1] < 10.83
    assert abs(out.value[0] - before.value[0]) < 3 * SIGMA[0]
    assert (kf.rejections - rejected_before).tolist() == [1, 0, 0]
    # the twin gets a non-finite sample instead: predict only (the axes are independent)
    twin_out = twin.step(np.array([np.nan, spike[1], spike[2]]))
    assert twin_out.value[0] == pytest.approx(out.value[0], abs=1e-12)
    for z in _noisy(f, 50, 14):
        a, b = kf.step(z), twin.step(z)
        np.testing.assert_allclose(a.value[0], b.value[0], rtol=0, atol=1e-12)
    assert kf.reinits.tolist() == [0, 0, 0]


def test_gate_follows_a_genuine_step_after_max_rejects() -> None:
    f = np.array([5.0, -20.0, 0.3])
    kf = _kf(max_rejects=3)
    for z in _noisy(f, 500, 15):
        kf.step(z)
    rejected_before = kf.rejections.copy()
    stepped = f + np.array([0.0, 8.0, 0.0])             # an impact on F_y that stays
    outs = [kf.step(z) for z in _noisy(stepped, 30, 16)]
    assert [o.accepted for o in outs[:4]] == [False, False, False, True]
    assert outs[3].reinit and not any(o.reinit for o in outs[4:])
    assert all(o.accepted for o in outs[3:])
    assert abs(outs[3].value[1] - stepped[1]) < 4 * SIGMA[1]
    assert abs(outs[2].value[1] - f[1]) < 4 * SIGMA[1]       # held while rejecting
    np.testing.assert_array_less(np.abs(outs[-1].value - stepped), 4 * SIGMA)
    assert (kf.rejections - rejected_before).tolist() == [0, 3, 0]
    assert kf.reinits.tolist() == [0, 1, 0]


def test_reinit_picks_up_the_rate_of_a_fast_ramp() -> None:
    kf = _kf(max_rejects=3)
    for z in _noisy(np.zeros(3), 300, 17):
        kf.step(z)
    slope = np.array([5000.0, 0.0, 0.0])                # 5 N per period: far outside the gate
    outs = [kf.step(z) for z in _noisy(np.zeros(3), 40, 18) + np.outer(np.arange(1, 41) * T, slope)]
    assert outs[3].reinit
    assert outs[3].rate[0] == pytest.approx(5000.0, rel=0.05)
    assert outs[3].value[0] == pytest.approx(4 * 5.0, abs=0.25)   # line fit: std ≈ 0.84 σ


def test_max_rejects_zero_reinitialises_at_once() -> None:
    kf = _kf(max_rejects=0)
    for z in _noisy(np.zeros(3), 200, 19):
        kf.step(z)
    out = kf.step(np.array([10.0, 0.0, 0.0]))
    assert out.accepted and out.reinit and out.value[0] == pytest.approx(10.0)


def test_nan_and_inf_never_become_a_value() -> None:
    kf = _kf(max_rejects=2)
    first = kf.step(np.array([np.nan, 1.0, 0.0]))      # before any estimate: NaN, not zero
    assert not first.accepted and np.all(np.isnan(first.value)) and np.all(np.isnan(first.rate))
    f = np.array([5.0, -20.0, 0.3])
    for z in _noisy(f, 300, 20):
        last = kf.step(z)
    x_before, _ = kf.state
    for bad in ([np.nan, 0.0, 0.0], [0.0, np.inf, 0.0], [0.0, 0.0, -np.inf], [np.nan] * 3, [np.nan] * 3):
        out = kf.step(np.array(bad))
        assert not out.accepted and not out.reinit
        assert np.all(np.isfinite(out.value)) and np.all(np.isnan(out.d2))
        np.testing.assert_array_less(np.abs(out.value - last.value), 10 * SIGMA)   # held, not replaced
    x_after, P_after = kf.state
    assert np.all(np.isfinite(x_after)) and np.all(np.isfinite(P_after))
    np.testing.assert_allclose(x_after[3:], x_before[3:], atol=1e-9)     # prediction only
    assert kf.nonfinite == 6 and kf.reinits.tolist() == [0, 0, 0]        # NaN never re-initialises
    assert kf.step(f).accepted


def test_chain_reports_a_non_finite_sample_as_rejected_raw_nan() -> None:
    chain = _chain()
    R, p = planar_tool_pose((1.0, 0.5, 0.3))
    good = sensor_reading(np.array([1.0, 2.0, 0.1]), R, p, MOUNTINGS["planar"], TOOL)
    ok = chain.process(Wrench(good, 0.0, 7), R, p)
    bad_values = good.copy()
    bad_values[2] = np.nan                               # F_z is not even a task component
    bad = chain.process(Wrench(bad_values, 0.001, 8), R, p)
    assert ok.accepted and not bad.accepted
    assert np.all(np.isnan(bad.raw)) and np.all(np.isfinite(bad.value))
    assert (bad.stamp, bad.seq) == (0.001, 8)


def test_the_chain_and_its_kalman_filter_in_one_call_are_the_chain_then_the_filter_bit_for_bit() -> None:
    """The chain runs the Kalman filter's usual step in its own compiled call: over noise, spikes (rejections), an
    impact (re-initialisations) and non-finite samples it gives exactly what compensate, select and the filter's own
    step give, counters included."""
    rng = np.random.default_rng(5)
    chain = _chain()
    kf = _kf()
    idx = list(chain.params.components)
    for k in range(400):
        R, p = planar_tool_pose((1.0 + 1e-4 * k, 0.5, 0.3 + 1e-3 * k))
        f = np.array([1.0, 2.0 + (30.0 if k >= 200 else 0.0), 0.1]) + rng.normal(0.0, SIGMA)
        if k % 37 == 5:
            f[k % 3] += 50.0                               # a spike on one axis
        values = sensor_reading(f, R, p, MOUNTINGS["planar"], TOOL)
        if k % 53 == 9:
            values[k % 6] = np.nan if k % 2 else np.inf
        got = chain.process(Wrench(values, k * T, k), R, p)
        raw = chain.compensate(values, R)[idx] if np.isfinite(values).all() else np.full(3, np.nan)
        want = kf.step(raw)
        for a, b in ((got.raw, raw), (got.value, want.value), (got.rate, want.rate), (got.d2, want.d2)):
            assert a.tobytes() == b.tobytes(), k
        assert (got.accepted, got.reinit) == (want.accepted, want.reinit), k
    filt = chain.filter
    assert isinstance(filt, WrenchKalman)
    assert filt.rejections.tolist() == kf.rejections.tolist() and filt.rejections.sum() > 0
    assert filt.reinits.tolist() == kf.reinits.tolist() and filt.reinits.sum() > 0
    assert filt.nonfinite == kf.nonfinite > 0


def test_kalman_noise_gain_matches_a_long_run() -> None:
    params = KalmanParams(period=T, noise_std=(1.0,), accel_psd=(300.0,), gate_probability=1.0)
    kf = WrenchKalman(params)
    z = np.random.default_rng(21).normal(0.0, 1.0, 40000)
    y = np.array([kf.step(np.array([v])).value[0] for v in z])
    assert y[500:].std() == pytest.approx(params.noise_gain()[0], rel=0.05)


# ---------------------------------------------------------------------------------------------
# low-pass baseline


def test_lowpass_step_response_is_the_sampled_exponential() -> None:
    tau = 0.007
    lp = LowPass(LowPassParams(tau, T, dim=3))
    lp.step(np.zeros(3))
    k = np.arange(1, 60)
    outs = [lp.step(np.array([1.0, 2.0, -1.0])) for _ in k]
    y = np.array([o.value for o in outs])
    expected = 1.0 - np.exp(-k * T / tau)
    np.testing.assert_allclose(y, np.outer(expected, [1.0, 2.0, -1.0]), rtol=0, atol=1e-12)
    np.testing.assert_allclose(outs[9].rate, (np.array([1.0, 2.0, -1.0]) - y[9]) / tau, atol=1e-12)


def test_lowpass_noise_gain_and_its_inverse() -> None:
    params = LowPassParams.for_noise_gain(0.3, T, dim=1)
    assert params.noise_gain() == pytest.approx(0.3)
    lp = LowPass(params)
    z = np.random.default_rng(22).normal(0.0, 1.0, 40000)
    y = np.array([lp.step(np.array([v])).value[0] for v in z])
    assert y[500:].std() == pytest.approx(0.3, rel=0.05)


def test_lowpass_holds_on_nan_and_starts_as_nan() -> None:
    lp = LowPass(LowPassParams(0.005, T, dim=3))
    assert np.all(np.isnan(lp.step(np.full(3, np.nan)).value))
    lp.step(np.ones(3))
    out = lp.step(np.array([np.inf, 1.0, 1.0]))
    assert not out.accepted
    np.testing.assert_array_equal(out.value, np.ones(3))
    assert lp.nonfinite == 2


def test_passthrough_returns_the_measurement_and_never_a_nan_as_value() -> None:
    pt = PassThrough(3, period=T)
    assert np.all(np.isnan(pt.step(np.full(3, np.nan)).value))
    a = pt.step(np.array([1.0, 2.0, 3.0]))
    assert a.accepted and np.all(np.isnan(a.rate))
    b = pt.step(np.array([1.5, 2.0, 2.0]))
    np.testing.assert_array_equal(b.value, [1.5, 2.0, 2.0])
    np.testing.assert_allclose(b.rate, [500.0, 0.0, -1000.0])
    held = pt.step(np.array([np.inf, 0.0, 0.0]))
    assert not held.accepted
    np.testing.assert_array_equal(held.value, [1.5, 2.0, 2.0])
    assert np.all(np.isnan(PassThrough(3).step(np.ones(3)).rate))     # no period: rate unknown


# ---------------------------------------------------------------------------------------------
# validation: every error names the field


@pytest.mark.parametrize(("make", "field"), [
    (lambda: SensorMounting(np.diag([1.0, 1.0, 2.0])), "R_tool_sensor"),
    (lambda: SensorMounting(np.diag([1.0, 1.0, -1.0])), "det"),
    (lambda: SensorMounting(np.eye(2)), "R_tool_sensor"),
    (lambda: SensorMounting(np.eye(3), (0.0, np.nan, 0.0)), "p_tool_sensor"),
    (lambda: SensorMounting.planar(0.0, (1.0,)), "offset"),
    (lambda: ToolLoad(mass=-1.0), "tool mass"),
    (lambda: ToolLoad(mass=1.0, com=(0.0, 0.0)), "tool com"),
    (lambda: ToolLoad(gravity=(0.0, np.inf, 0.0)), "gravity"),
    (lambda: KalmanParams(period=0.0), "period"),
    (lambda: KalmanParams(period=T, noise_std=(0.06, -0.1, 0.001)), "noise_std"),
    (lambda: KalmanParams(period=T, accel_psd=0.0), "accel_psd"),
    (lambda: KalmanParams(period=T, gate_probability=1.5), "gate_probability"),
    (lambda: KalmanParams(period=T, max_rejects=-1), "max_rejects"),
    (lambda: KalmanParams(period=T, max_rejects=2.5), "max_rejects"),
    (lambda: KalmanParams(period=T, initial_rate_std=(1.0, 2.0)), "initial_rate_std"),
    (lambda: LowPassParams(tau=-0.01, period=T), "tau"),
    (lambda: LowPassParams(tau=0.01, period=T, dim=0), "dim"),
    (lambda: PassThrough(0), "dim"),
    (lambda: PassThrough(3, period=-1.0), "period"),
    (lambda: ChainParams(components=(0, 1, 6)), "components"),
    (lambda: ChainParams(components=(0, 0)), "components"),
    (lambda: WrenchChain(ChainParams(components=(0, 1)), _kf()), "axes"),
    (lambda: WrenchChain(ChainParams(), _kf(), bias=(1.0, 2.0)), "bias"),
])
def test_config_errors_name_the_field(make: object, field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        make()  # type: ignore[operator]


def test_bad_sample_shapes_are_refused() -> None:
    chain = _chain()
    R, p = planar_tool_pose((1.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="6 values"):
        chain.process(Wrench(np.zeros(3), 0.0, 0), R, p)
    with pytest.raises(ConfigError, match="R_base_tool"):
        chain.process(Wrench(np.zeros(6), 0.0, 0), np.eye(2), p)
    with pytest.raises(ConfigError, match="3 values"):
        _kf().step(np.zeros(2))
