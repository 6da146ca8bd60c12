"""The SE(3) force controller (nldamp/control/spatial.py) on the UR5, the Panda and the planar arm: q̈ = α gives
eq. 9's task acceleration, the posture stays in the null space, the axis modes, the log-map error, the planar
special case against the planar controller, singularities and refused inputs."""

from __future__ import annotations

import importlib.util
import math

import numpy as np
import pytest

pytest.importorskip("pinocchio")

import pinocchio as pin

from nldamp.control.computed_torque import SingularityRobustInverse
from nldamp.control.controller import PRESETS, ForceController
from nldamp.control.force_loop import ForceLaw, force_loop_step
from nldamp.control.metrics import METRIC_NAMES
from nldamp.control.position import PositionGains
from nldamp.control.se3 import exp3, log3
from nldamp.control.spatial import AxisMode, PostureTask, SpatialForceController, TaskFrame
from nldamp.errors import ConfigError
from nldamp.model.planar import PAPER_ARM
from nldamp.model.robots import load_robot
from nldamp.model.spatial import SpatialArm
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, periods, scenario_inner_gains, simulate, trace_metrics

robots_extra = pytest.mark.skipif(importlib.util.find_spec("example_robot_data") is None,
                                  reason="needs the robots extra (example-robot-data)")

F, P, X = AxisMode.FORCE, AxisMode.POSITION, AxisMode.FREE
PERIOD = 1e-3
LAW = ForceLaw.make(ka=1.0, kv=20.0, alpha=400.0, sigma=0.3, n=6)
INNER = PositionGains.make(250_000.0, 1000.0, n=6)
#: a task frame that is not the base: z tilted 0.3 rad about base x, then turned 0.5 rad about it
TILTED = TaskFrame(exp3(np.array([0.3, 0.0, 0.0])) @ exp3(np.array([0.0, 0.0, 0.5])))
EPS = np.finfo(float).eps


@pytest.fixture(scope="module")
def robots() -> dict[str, tuple[SpatialArm, np.ndarray]]:
    if importlib.util.find_spec("example_robot_data") is None:
        pytest.skip("needs the robots extra (example-robot-data)")
    return {name: load_robot(name) for name in ("ur5", "panda")}


def _task_accel(arm: SpatialArm, frame: TaskFrame, q: np.ndarray, qd: np.ndarray, qdd: np.ndarray) -> np.ndarray:
    """T (J q̈ + J̇ q̇): the tool's acceleration in task axes."""
    t = arm.terms(q, qd)
    acc = t.jacobian @ qdd + t.jdot_qdot
    Rt = frame.rotation
    return np.concatenate([Rt.T @ acc[:3], Rt.T @ acc[3:]])


def _plant_qdd(arm: SpatialArm, q: np.ndarray, qd: np.ndarray, tau: np.ndarray, f: np.ndarray) -> np.ndarray:
    """Eq. 1 solved for q̈: M⁻¹ (τ − C − G − Jᵀ F_s)."""
    t = arm.terms(q, qd)
    return np.linalg.solve(t.mass, tau - t.nle - t.jacobian.T @ f)


def _eq9(arm: SpatialArm, frame: TaskFrame, q: np.ndarray, qd: np.ndarray, p_r: np.ndarray, R_r: np.ndarray,
         v_r: np.ndarray, a_r: np.ndarray) -> np.ndarray:
    """Eq. 9 written out independently: errors by Pinocchio's log3, gains of INNER."""
    t = arm.terms(q, qd)
    Rt = frame.rotation
    e = np.concatenate([Rt.T @ (p_r - t.position), Rt.T @ pin.log3(R_r @ t.rotation.T)])
    tw = t.jacobian @ qd
    v_e = np.concatenate([Rt.T @ tw[:3], Rt.T @ tw[3:]])
    return a_r + INNER.kd * (v_r - v_e) + INNER.kp * e


def _state(rng: np.random.Generator, q0: np.ndarray, spread: float = 0.15) -> tuple[np.ndarray, np.ndarray]:
    return q0 + rng.uniform(-spread, spread, q0.shape), rng.uniform(-0.5, 0.5, q0.shape)


# ---------------------------------------------------------------------------------------------- q̈ = α, eq. 9


@robots_extra
@pytest.mark.parametrize("name", ["ur5", "panda"])
@pytest.mark.parametrize("frame", [TaskFrame(), TILTED], ids=["base", "tilted"])
def test_qdd_is_alpha_and_the_task_acceleration_is_eq9(robots, name: str, frame: TaskFrame) -> None:
    arm, q0 = robots[name]
    modes = [P, P, F, F, P, F]
    posture = PostureTask.make(q0, 25.0, 10.0) if arm.n_joints > 6 else None
    rng = np.random.default_rng(7)
    for _ in range(8):
        ctrl = SpatialForceController(arm, LAW, INNER, PERIOD, modes, frame, posture)
        ctrl.reset(*_state(rng, q0))
        for _ in range(3):  # a few periods: the reference has moved and has a rate
            q, qd = _state(rng, q0)
            f = rng.uniform(-20.0, 20.0, 6)
            f_ref = np.array([0.0, 0.0, 15.0, 0.5, 0.0, -0.3])
            out = ctrl.step(q, qd, f, f_ref)
        assert not out.damped
        qdd = _plant_qdd(arm, q, qd, out.tau, f)
        # one M solve and one M product between them: relative rounding ~ κ(M) ε, κ(M) < 1e4 on both arms here
        scale = np.max(np.abs(out.alpha))
        np.testing.assert_allclose(qdd, out.alpha, rtol=0, atol=1e4 * 100 * EPS * scale)
        a = _eq9(arm, frame, q, qd, out.p_r, out.R_r, out.v_r, out.a_r)
        got = _task_accel(arm, frame, q, qd, qdd)
        np.testing.assert_allclose(got, a, rtol=0, atol=1e4 * 100 * EPS * np.max(np.abs(a)))


@robots_extra
@pytest.mark.parametrize("name", ["ur5", "panda"])
def test_the_force_axes_reference_follows_eq12_and_the_position_axes_never_move(robots, name: str) -> None:
    arm, q0 = robots[name]
    modes = [F, P, P, P, F, P]
    ctrl = SpatialForceController(arm, LAW, INNER, PERIOD, modes, TILTED)
    rng = np.random.default_rng(3)
    ctrl.reset(q0, np.zeros(arm.n_joints))
    R0, p0 = arm.tool_pose(q0)
    Rt = TILTED.rotation
    f_ref = np.array([12.0, 0.0, 0.0, 0.0, 0.8, 0.0])
    p_loop, v_loop = np.array([*(Rt.T @ p0), 0.0, 0.0, 0.0]), np.zeros(6)
    R_ref = R0.copy()
    for _ in range(40):
        q, qd = _state(rng, q0, 0.05)
        f = rng.uniform(-30.0, 30.0, 6)  # large forces on every axis, also the POSITION ones
        out = ctrl.step(q, qd, f, f_ref)
        fs = np.concatenate([Rt.T @ f[:3], Rt.T @ f[3:]])
        fl = force_loop_step(LAW, p_loop, v_loop, f_ref, fs, PERIOD)
        # eq. 12 per FORCE axis, exactly; nothing on the others
        np.testing.assert_array_equal(out.v_r, np.where([1, 0, 0, 0, 1, 0], fl.v_r, 0.0))
        np.testing.assert_array_equal(out.a_r, np.where([1, 0, 0, 0, 1, 0], fl.a_r, 0.0))
        np.testing.assert_array_equal(out.rho, np.where([1, 0, 0, 0, 1, 0], fl.rho, 0.0))
        p_task = Rt.T @ out.p_r
        np.testing.assert_allclose(p_task[1:], (Rt.T @ p0)[1:], rtol=0, atol=8 * EPS)  # R (Rᵀ p) rounds, only
        assert abs(p_task[0] - p_loop[0]) <= 8 * EPS
        np.testing.assert_allclose(out.R_r, R_ref, rtol=0, atol=1e-14)
        # the rotation increment of the FORCE axis ry, applied on SO(3) about the task's y
        R_ref = exp3(Rt @ np.array([0.0, fl.p_next[4] - p_loop[4], 0.0])) @ R_ref
        p_loop = np.array([fl.p_next[0], *p_loop[1:]])
        v_loop = np.where([1, 0, 0, 0, 1, 0], fl.v_next, 0.0)
    # the reference went somewhere on the FORCE axes: the test would see a frozen one
    assert abs(Rt.T @ out.p_r - Rt.T @ p0)[0] > 1e-4
    assert np.linalg.norm(pin.log3(out.R_r @ R0.T)) > 1e-4


@robots_extra
def test_free_rows_are_absent_from_the_task(robots) -> None:
    arm, q0 = robots["ur5"]
    modes = [P, P, F, P, P, X]  # rz FREE: five task rows on six joints
    rng = np.random.default_rng(11)
    q, qd = _state(rng, q0)
    f = rng.uniform(-10.0, 10.0, 6)
    f_ref = np.array([0.0, 0.0, 10.0, 0.0, 0.0, 0.0])
    outs = []
    for kp_free in (250_000.0, 1.0):  # the FREE axis's gain can be anything: it acts on nothing
        inner = PositionGains.make([250_000.0] * 5 + [kp_free], [1000.0] * 5 + [7.0], n=6)
        ctrl = SpatialForceController(arm, LAW, inner, PERIOD, modes)
        ctrl.reset(q0, np.zeros(6))
        outs.append(ctrl.step(q, qd, f, f_ref))
    np.testing.assert_array_equal(outs[0].tau, outs[1].tau)
    assert abs(outs[0].error[5]) > 1e-3  # the rz error is there and is not acted on
    qdd = _plant_qdd(arm, q, qd, outs[0].tau, f)
    a = _eq9(arm, TaskFrame(), q, qd, outs[0].p_r, outs[0].R_r, outs[0].v_r, outs[0].a_r)
    got = _task_accel(arm, TaskFrame(), q, qd, qdd)
    np.testing.assert_allclose(got[:5], a[:5], rtol=0, atol=1e4 * 100 * EPS * np.max(np.abs(a)))
    assert abs(got[5] - a[5]) > 1.0  # the FREE row is not made to follow eq. 9


# ---------------------------------------------------------------------------------------------- redundancy


@robots_extra
def test_the_posture_is_in_the_null_space(robots) -> None:
    arm, q0 = robots["panda"]
    modes = [P, P, F, P, P, P]
    rng = np.random.default_rng(5)
    q, qd = _state(rng, q0)
    f, f_ref = rng.uniform(-5.0, 5.0, 6), np.array([0.0, 0.0, 8.0, 0.0, 0.0, 0.0])
    outs = {}
    for key, posture in (("none", None), ("posture", PostureTask.make(q0 + 0.4, 100.0, 20.0))):
        ctrl = SpatialForceController(arm, LAW, INNER, PERIOD, modes, posture=posture)
        ctrl.reset(q0, np.zeros(7))
        outs[key] = ctrl.step(q, qd, f, f_ref)
    J = arm.terms(q, qd).jacobian
    a0, a1 = outs["none"].alpha, outs["posture"].alpha
    assert np.linalg.norm(a1 - a0) > 1.0  # the posture changes α …
    # … but not J α: both solve J α = b (scale |J| |α|), rounding only
    np.testing.assert_allclose(J @ a1, J @ a0, rtol=0, atol=1e4 * 100 * EPS * np.max(np.abs(J)) * np.max(np.abs(a0)))


def _self_motion(arm: SpatialArm, q: np.ndarray, distance: float) -> np.ndarray:
    """A pose of the arm with the tool where it is at q, ``distance`` [rad] away along the self-motion."""
    R0, p0 = arm.tool_pose(q)
    q = q.copy()
    for _ in range(200):
        J = arm.terms(q, np.zeros_like(q)).jacobian
        q = q + distance / 200 * np.linalg.svd(J)[2][-1]  # J's null vector (its sign: continuous here)
        for _ in range(3):  # back onto the tool pose: Gauss-Newton on (p, log R)
            R, p = arm.tool_pose(q)
            q = q + np.linalg.pinv(arm.terms(q, np.zeros_like(q)).jacobian) @ np.concatenate(
                [p0 - p, pin.log3(R0 @ R.T)])
    return q


@robots_extra
@pytest.mark.parametrize("with_posture", [True, False])
def test_the_posture_moves_q_toward_q0_and_the_tool_stays(robots, with_posture: bool) -> None:
    arm, q0 = robots["panda"]
    target = _self_motion(arm, q0, 0.4)  # reachable without moving the tool
    posture = PostureTask.make(target, 25.0, 10.0) if with_posture else None
    ctrl = SpatialForceController(arm, LAW, INNER, PERIOD, [P] * 6, posture=posture)
    q, qd = q0.copy(), np.zeros(7)
    ctrl.reset(q, qd)
    R0, p0 = arm.tool_pose(q)
    for _ in range(3000):  # 3 s of q̈ = α (the ideal plant of the model), semi-implicit Euler
        out = ctrl.step(q, qd, np.zeros(6), np.zeros(6))
        qd = qd + PERIOD * out.alpha
        q = q + PERIOD * qd
    R, p = arm.tool_pose(q)
    assert np.linalg.norm(p - p0) < 1e-4 and np.linalg.norm(pin.log3(R @ R0.T)) < 1e-4  # the task held
    before, after = np.linalg.norm(q0 - target), np.linalg.norm(q - target)
    if with_posture:
        assert after < 0.05 * before
    else:
        assert after > 0.95 * before  # no posture: nothing pulls q anywhere


# ---------------------------------------------------------------------------------------------- log map


@pytest.mark.parametrize("theta", [1e-9, 0.4, 1.5, 2.0, 3.0, math.pi - 1e-7])
def test_log3_is_the_exact_log_map(theta: float) -> None:
    rng = np.random.default_rng(int(theta * 1e3))
    for _ in range(20):
        u = rng.standard_normal(3)
        u /= np.linalg.norm(u)
        R = exp3(theta * u)
        w = log3(R)
        # exp3 and log3 round to a few ε in R's entries; θ u then to ε/sin θ near π (the axis from R + Rᵀ)
        tol = 50 * EPS * max(1.0, 1.0 / math.sqrt(max(math.sin(theta), 1e-300)))
        np.testing.assert_allclose(w, theta * u, rtol=0, atol=tol)
        np.testing.assert_allclose(R, pin.exp3(theta * u), rtol=0, atol=20 * EPS)


def test_log3_at_pi_gives_the_axis_up_to_its_sign() -> None:
    for u in (np.array([1.0, 0.0, 0.0]), np.array([0.0, 0.6, 0.8]), np.array([-0.48, 0.6, 0.64])):
        w = log3(exp3(math.pi * u))
        assert abs(np.linalg.norm(w) - math.pi) < 1e-12
        assert min(np.linalg.norm(w - math.pi * u), np.linalg.norm(w + math.pi * u)) < 1e-7


@robots_extra
@pytest.mark.parametrize("theta", [0.3, -1.2, 2.0, 2.9])
def test_the_rotation_error_is_on_the_axis_rotated_about_with_the_right_sign(robots, theta: float) -> None:
    # the UR5's last joint turns tool0 about its own z without moving its origin: a pure rotation. At q0 that axis
    # is −base z (to the URDF's rounding of π/2: 1.5e-11 rad, so it is taken from the model); a task frame with x
    # along it makes the rotation one about task x, where Euler differences fail
    arm, q0 = robots["ur5"]
    R0, _ = arm.tool_pose(q0)
    x = arm.terms(q0, np.zeros(6)).jacobian[3:, 5]  # the last joint's axis: ω per unit q̇_6
    frame = TaskFrame.z_along(np.cross(x, [0.0, 1.0, 0.0]), x_hint=x)
    np.testing.assert_allclose(frame.rotation[:, 0], x, atol=1e-15)
    ctrl = SpatialForceController(arm, LAW, INNER, PERIOD, [P] * 6, frame)
    ctrl.reset(q0, np.zeros(6))
    q = q0 + np.array([0.0, 0.0, 0.0, 0.0, 0.0, theta])
    out = ctrl.step(q, np.zeros(6), np.zeros(6), np.zeros(6))
    # the tool turned by +θ about task x: the error that turns it back is −θ there, 0 elsewhere
    np.testing.assert_allclose(out.error, [0.0, 0.0, 0.0, -theta, 0.0, 0.0], rtol=0, atol=1e-12)
    if abs(theta) > math.pi / 2:  # what an Euler-angle difference would have said: not that
        from scipy.spatial.transform import Rotation

        R = arm.tool_pose(q)[0]
        euler = (Rotation.from_matrix(frame.rotation.T @ R0).as_euler("ZYX")
                 - Rotation.from_matrix(frame.rotation.T @ R).as_euler("ZYX"))
        assert np.max(np.abs(euler[::-1] - [-theta, 0.0, 0.0])) > 0.5


# ---------------------------------------------------------------------------------------------- planar special case


def _law6(law: ForceLaw) -> ForceLaw:
    """The planar law on (x, y, φ) as a 6-axis law (x, y, rz; the FREE axes get the x gains, never read)."""
    pick = [0, 1, 0, 0, 0, 2]
    d = law.damping
    return ForceLaw.make(law.ka[pick], law.kv[pick], d.alpha[pick], d.sigma[pick], n=6,
                         horizon=None if d.horizon is None else d.horizon[pick])


def _pad(v: np.ndarray) -> np.ndarray:
    """(F_x, F_y, τ_z) → (F_x, F_y, 0, 0, 0, τ_z)."""
    return np.array([v[0], v[1], 0.0, 0.0, 0.0, v[2]])


PLANAR_MODES = [F, F, X, X, X, F]


@pytest.mark.parametrize("rate", [1000.0, 10_000.0])
@pytest.mark.parametrize("name", list(PRESETS))
def test_the_planar_arm_is_the_planar_controller(name: str, rate: float) -> None:
    sc = Scenario()
    law = PRESETS[name]
    period, steps = periods(sc, rate)
    gains = scenario_inner_gains(sc, rate).gains
    inner6 = PositionGains.make(gains.kp[[0, 1, 0, 0, 0, 2]], gains.kd[[0, 1, 0, 0, 0, 2]], n=6)
    spatial = SpatialForceController(SpatialArm.from_planar(sc.arm), _law6(law), inner6, period, PLANAR_MODES)
    planar = ForceController(sc.arm, law, gains, period)
    plant = Plant(sc.arm, sc.workpiece, sc.q0, dt=sc.plant_dt)
    spatial.reset(plant.q, plant.qd)
    planar.reset(plant.q, plant.qd)
    total = round(sc.duration / sc.plant_dt)
    ts, ws, worst, k = [np.zeros(1)], [plant.wrench[None, :]], 0.0, 0
    while plant.steps < total:
        out = spatial.step(plant.q, plant.qd, _pad(plant.wrench), _pad(sc.f_ref))
        ref = planar.step(plant.q, plant.qd, plant.wrench, sc.f_ref)
        k += 1
        # per step the same inputs give the same torques but for rounding: the models (Pinocchio, closed form) and
        # the solves (LU, SVD) to ~100 ε of |τ|, and the reference's φ — a product of rotations here, a sum of
        # angles there — which drifts apart by at most k ε after k periods and reaches τ through
        # δτ = M J⁻¹ K_Pp δφ (Frobenius norms: a bound on the 2-norms, and cheap)
        t = sc.arm.terms(plant.q, plant.qd)
        gain = np.linalg.norm(t.mass) * np.linalg.norm(np.linalg.inv(t.jacobian)) * np.max(gains.kp)
        tol = 100 * EPS * np.max(np.abs(ref.tau)) + gain * k * EPS
        worst = max(worst, float(np.max(np.abs(out.tau - ref.tau)) / tol))
        seg = plant.advance(out.tau, min(steps, total - plant.steps))
        ts.append(seg.t)
        ws.append(seg.wrench)
    assert worst <= 1.0
    got = trace_metrics(sc, np.concatenate(ts), np.concatenate(ws)).to_dict()
    want = simulate(sc, law, rate).metrics.to_dict()
    for key in METRIC_NAMES:  # two closed loops that differ by the rounding above: to 1e-6
        if want[key] is None or isinstance(want[key], int):
            assert got[key] == want[key], key
        else:
            assert got[key] == pytest.approx(want[key], rel=1e-6, abs=1e-6), key


# ---------------------------------------------------------------------------------------------- singularities


@robots_extra
# the UR5's wrist (q5 = 0: joints 4 and 6 aligned); the Panda stretched straight up (q2 = q4 = q6 = 0, joint 4
# 0.07 rad past its URDF stop — the controller does not read limits; inside them the Panda is never exactly singular)
@pytest.mark.parametrize("name, joints", [("ur5", {4: 0.0}), ("panda", {1: 0.0, 3: 0.0, 5: 0.0})],
                         ids=["ur5 wrist", "panda stretched"])
def test_damping_is_reported_at_a_singular_pose_and_zero_away(robots, name: str, joints: dict[int, float]) -> None:
    arm, q0 = robots[name]
    n = arm.n_joints
    ctrl = SpatialForceController(arm, LAW, INNER, PERIOD, [P] * 6)
    ctrl.reset(q0, np.zeros(n))
    away = ctrl.step(q0, np.zeros(n), np.zeros(6), np.zeros(6))
    assert away.damping == 0.0 and not away.damped and away.sigma_min > SingularityRobustInverse().threshold
    q = q0.copy()
    for j, v in joints.items():
        q[j] = v
    ctrl.reset(q, np.zeros(n))
    at = ctrl.step(q, np.zeros(n), np.zeros(6), np.zeros(6))
    assert at.sigma_min < 1e-6  # singular: down to √ε σ_max, what an eigenvalue of J Jᵀ resolves
    assert at.damped and at.damping == pytest.approx(SingularityRobustInverse().lambda_max ** 2, rel=1e-6)
    assert np.all(np.isfinite(at.tau))


# ---------------------------------------------------------------------------------------------- refused


@pytest.fixture
def planar_ctrl() -> SpatialForceController:
    arm = SpatialArm.from_planar(PAPER_ARM)
    return SpatialForceController(arm, ForceLaw.make(1.0, 20.0, 400.0, 0.3, n=6, horizon=0.01), INNER, PERIOD,
                                  PLANAR_MODES)


Q = np.array([0.3, 0.9, 0.6])
GOOD = (Q, np.zeros(3), np.array([1.0, 2.0, 0.0, 0.0, 0.0, 0.1]), np.array([5.0, 0.0, 0.0, 0.0, 0.0, 0.0]))


@pytest.mark.parametrize("bad, match", [
    ((np.array([0.3, np.nan, 0.6]), *GOOD[1:]), "q must be finite"),
    ((Q, np.array([0.0, np.inf, 0.0]), *GOOD[2:]), "qd must be finite"),
    ((*GOOD[:2], np.array([1.0, np.nan, 0, 0, 0, 0]), GOOD[3]), "f_meas must be 6 finite"),
    ((*GOOD[:3], np.array([np.inf, 0, 0, 0, 0, 0])), "f_ref must be 6 finite"),
    ((*GOOD[:3], np.array([5.0, 0, 1.0, 0, 0, 0])), "f_ref must be 0 on every axis that is not FORCE"),
    ((*GOOD[:2], np.zeros(3), GOOD[3]), "f_meas must be 6 values"),
    ((Q[:2], *GOOD[1:]), "q must be 3 values"),
])
def test_a_bad_input_is_refused_and_changes_nothing(planar_ctrl: SpatialForceController, bad: tuple,
                                                    match: str) -> None:
    twin = SpatialForceController(planar_ctrl.model, planar_ctrl.law, INNER, PERIOD, PLANAR_MODES)
    for c in (planar_ctrl, twin):
        c.reset(Q, np.zeros(3))
        c.step(*GOOD)
    with pytest.raises(ConfigError, match=match):
        planar_ctrl.step(*bad)
    with pytest.raises(ConfigError, match="f_rate must be 6 values"):
        planar_ctrl.step(*GOOD, f_rate=np.zeros(3))
    a, b = planar_ctrl.step(*GOOD), twin.step(*GOOD)  # the refused steps left no trace (nor in Ḟ_s's memory)
    for key in ("tau", "alpha", "p_r", "R_r", "v_r", "a_r", "rho", "error"):
        np.testing.assert_array_equal(getattr(a, key), getattr(b, key))


def test_step_before_reset_is_refused(planar_ctrl: SpatialForceController) -> None:
    assert not planar_ctrl.active
    with pytest.raises(ConfigError, match="before reset"):
        planar_ctrl.step(*GOOD)
    planar_ctrl.reset(Q, np.zeros(3))
    assert planar_ctrl.active


def test_the_improved_law_reads_f_rate_and_else_the_backward_difference(planar_ctrl: SpatialForceController) -> None:
    twin = SpatialForceController(planar_ctrl.model, planar_ctrl.law, INNER, PERIOD, PLANAR_MODES)
    f0, f1 = GOOD[2], GOOD[2] + np.array([3.0, -1.0, 0.0, 0.0, 0.0, 0.2])
    for c in (planar_ctrl, twin):
        c.reset(Q, np.zeros(3))
        c.step(GOOD[0], GOOD[1], f0, GOOD[3])
    a = planar_ctrl.step(GOOD[0], GOOD[1], f1, GOOD[3])  # the backward difference …
    b = twin.step(GOOD[0], GOOD[1], f1, GOOD[3], f_rate=np.full(6, np.nan))  # … where the filter has none
    np.testing.assert_array_equal(a.rho, b.rho)
    c = twin.step(GOOD[0], GOOD[1], f1, GOOD[3], f_rate=np.array([-4000.0, 0, 0, 0, 0, 0]))  # rate read
    assert c.rho[0] != a.rho[0]


def _arm3() -> SpatialArm:
    return SpatialArm.from_planar(PAPER_ARM)


@pytest.mark.parametrize("kwargs, match", [
    ({"modes": [F] * 5}, "one mode per axis"),
    ({"modes": ["force", "push", "free", "free", "free", "force"]}, "modes must be"),
    ({"modes": [X] * 6}, "every axis is FREE"),
    ({"modes": [F, F, F, X, X, F]}, "4 task rows but the arm has 3 joints"),
    ({"law": ForceLaw.make(1.0, 20.0)}, "gains must have 6 axes"),
    ({"inner": PositionGains.make(1.0, 1.0)}, "gains must have 6 axes"),
    ({"period": 0.0}, "period must be > 0"),
    ({"posture": PostureTask.make([0.0, 0.0, 0.0], 1.0, 1.0)}, "needs a redundant arm"),
])
def test_bad_configurations_are_refused(kwargs: dict, match: str) -> None:
    args = {"model": _arm3(), "law": LAW, "inner": INNER, "period": PERIOD, "modes": PLANAR_MODES, **kwargs}
    with pytest.raises(ConfigError, match=match):
        SpatialForceController(**args)


@robots_extra
def test_a_posture_of_the_wrong_length_is_refused(robots) -> None:
    arm, q0 = robots["panda"]
    with pytest.raises(ConfigError, match="needs 7 joint values"):
        SpatialForceController(arm, LAW, INNER, PERIOD, [P] * 6, posture=PostureTask.make(q0[:6], 1.0, 1.0))
    with pytest.raises(ConfigError, match="posture kp must be >= 0"):
        PostureTask.make(q0, -1.0, 1.0)


@pytest.mark.parametrize("R, match", [
    (np.diag([1.0, 1.0, -1.0]), "not a rotation"),
    (np.eye(3) * 1.01, "not a rotation"),
    (np.full((3, 3), np.nan), "3 × 3 finite"),
    (np.eye(2), "3 × 3 finite"),
])
def test_a_task_frame_must_be_a_rotation(R: np.ndarray, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        TaskFrame(R)


def test_z_along_puts_z_on_the_normal() -> None:
    n = np.array([0.2, -0.5, 0.8])
    f = TaskFrame.z_along(n)
    np.testing.assert_allclose(f.rotation[:, 2], n / np.linalg.norm(n), atol=1e-15)
    np.testing.assert_allclose(f.rotation.T @ f.rotation, np.eye(3), atol=1e-15)
    with pytest.raises(ConfigError, match="parallel"):
        TaskFrame.z_along([0.0, 0.0, 1.0], x_hint=[0.0, 0.0, 2.0])
