"""The simulated F/T sensor (nldamp.sim.sensor): reproducible corruption of a wrench stream —
noise, bias, spikes, lost samples, delay — and validation of its parameters."""

from __future__ import annotations

import numpy as np
import pytest

from nldamp.errors import ConfigError
from nldamp.ft.frames import SensorMounting, ToolLoad, planar_tool_pose
from nldamp.sim.sensor import EXAMPLE_NOISE_STD, SensorModel, SensorNoise, sensor_reading


def _stream(model: SensorModel, n: int, seed: int = 0) -> list[np.ndarray | None]:
    clean = np.random.default_rng(100 + seed).normal(0.0, 5.0, (n, 6))
    noise = SensorNoise(model)
    return [noise.apply(v) for v in clean]


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    if a is None or b is None:
        return a is None and b is None
    return bool(np.array_equal(a, b))


FULL = SensorModel(noise_std=EXAMPLE_NOISE_STD, bias=(0.3, -0.2, 1.0, 0.01, 0.0, -0.02),
                   dropout=0.05, spike_probability=0.02, spike_magnitude=5.0, seed=42)


def test_same_seed_same_stream_other_seed_other_stream() -> None:
    a, b = _stream(FULL, 2000), _stream(FULL, 2000)
    assert all(_same(x, y) for x, y in zip(a, b, strict=True))
    other = SensorModel(noise_std=EXAMPLE_NOISE_STD, dropout=0.05, seed=43)
    c = _stream(other, 2000)
    assert not all(_same(x, y) for x, y in zip(a, c, strict=True))


def test_reset_replays_the_stream() -> None:
    noise = SensorNoise(FULL)
    v = np.ones(6)
    first = [noise.apply(v) for _ in range(300)]
    noise.reset()
    again = [noise.apply(v) for _ in range(300)]
    assert all(_same(x, y) for x, y in zip(first, again, strict=True))
    assert noise.dropped == sum(x is None for x in again)


def test_dropout_rate_matches_the_probability() -> None:
    n, p = 40000, 0.2
    out = _stream(SensorModel(dropout=p, seed=5), n)
    rate = sum(x is None for x in out) / n
    assert abs(rate - p) < 4 * np.sqrt(p * (1 - p) / n)


def test_no_dropout_means_no_missing_sample() -> None:
    assert all(x is not None for x in _stream(SensorModel(noise_std=0.1, seed=6), 5000))


@pytest.mark.parametrize("delay", [1, 3, 17])
def test_delay_shifts_the_stream_by_exactly_n_samples(delay: int) -> None:
    base = SensorModel(noise_std=EXAMPLE_NOISE_STD, dropout=0.1, spike_probability=0.05,
                       spike_magnitude=2.0, seed=9)
    delayed = SensorModel(noise_std=EXAMPLE_NOISE_STD, dropout=0.1, spike_probability=0.05,
                          spike_magnitude=2.0, seed=9, delay=delay)
    a, b = _stream(base, 500), _stream(delayed, 500)
    assert all(x is None for x in b[:delay])             # nothing has arrived yet
    assert all(_same(x, y) for x, y in zip(a[:-delay], b[delay:], strict=True))
    assert sum(x is None for x in a[:-delay]) > 10        # lost samples are shifted too


def test_noise_and_bias_statistics() -> None:
    std = np.array(EXAMPLE_NOISE_STD)
    bias = np.array([0.3, -0.2, 1.0, 0.01, 0.0, -0.02])
    noise = SensorNoise(SensorModel(noise_std=std, bias=bias, seed=7))
    clean = np.array([1.0, 2.0, 3.0, 0.1, 0.2, 0.3])
    out = np.array([noise.apply(clean) for _ in range(20000)])
    err = out - clean
    np.testing.assert_array_less(np.abs(err.mean(axis=0) - bias), 4 * std / np.sqrt(20000))
    np.testing.assert_allclose(err.std(axis=0), std, rtol=0.03)


def test_spikes_have_the_given_magnitude_and_frequency() -> None:
    mag = np.array([5.0, 5.0, 8.0, 0.5, 0.5, 0.2])
    n, p = 20000, 0.01
    noise = SensorNoise(SensorModel(spike_probability=p, spike_magnitude=mag, seed=8))
    out = np.array([noise.apply(np.zeros(6)) for _ in range(n)])
    hit = np.any(out != 0.0, axis=1)
    assert hit.sum() == noise.spikes
    assert abs(hit.mean() - p) < 4 * np.sqrt(p * (1 - p) / n)
    np.testing.assert_allclose(np.abs(out[hit]), np.broadcast_to(mag, (int(hit.sum()), 6)))
    assert 0.3 < np.mean(out[hit] > 0) < 0.7                # both signs


def test_sensor_reading_includes_the_tool_weight() -> None:
    tool = ToolLoad(mass=1.0, com=(0.0, 0.0, 0.05))
    R, p = planar_tool_pose((0.5, 0.5, 0.0))
    w = sensor_reading(np.zeros(3), R, p, SensorMounting(), tool)
    # the sensor holds the tool up, +9.81 N along base y, and balances the weight's moment
    # c × W = (0, 0, 0.05) × (0, −9.81, 0) = (0.4905, 0, 0) about its origin
    np.testing.assert_allclose(w, [0.0, 9.81, 0.0, -0.4905, 0.0, 0.0], atol=1e-12)


@pytest.mark.parametrize(("kwargs", "field"), [
    ({"noise_std": -0.1}, "noise_std"),
    ({"noise_std": (0.1, 0.1)}, "noise_std"),
    ({"bias": np.nan}, "bias"),
    ({"delay": -1}, "delay"),
    ({"delay": 1.5}, "delay"),
    ({"dropout": 1.2}, "dropout"),
    ({"spike_probability": -0.1}, "spike_probability"),
    ({"spike_magnitude": -1.0}, "spike_magnitude"),
    ({"seed": -3}, "seed"),
])
def test_model_validation_names_the_field(kwargs: dict[str, object], field: str) -> None:
    with pytest.raises(ConfigError, match=field):
        SensorModel(**kwargs)  # type: ignore[arg-type]


def test_bad_inputs_are_refused() -> None:
    with pytest.raises(ConfigError, match="6 values"):
        SensorNoise(SensorModel()).apply(np.zeros(3))
    R, p = planar_tool_pose((0.0, 0.0, 0.0))
    with pytest.raises(ConfigError, match="3 values"):
        sensor_reading(np.zeros(6), R, p, SensorMounting(), ToolLoad())
