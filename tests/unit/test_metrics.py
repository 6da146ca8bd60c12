"""Transient metrics of a force response, on synthetic signals with known answers.

Signals are built on integer sample indices with every threshold half a sample away from a
sample value, so each expected index is unambiguous.
"""

from __future__ import annotations

import numpy as np
import pytest

from nldamp.control.metrics import METRIC_NAMES, StreamingMetrics, force_metrics
from nldamp.errors import ConfigError

DT = 1e-3
N = 1001
REF = 20.0
t = np.arange(N) * DT
i = np.arange(N)


def _ramp_hold() -> np.ndarray:
    """0 until sample 100, then (k + ½)/10 N for k = i − 100, held at 20 N from k = 200."""
    k = i - 100
    return np.where(k < 0, 0.0, np.minimum((k + 0.5) / 10.0, REF))


def test_ramp_then_hold() -> None:
    f = _ramp_hold()
    tau = np.linspace(0.0, 1.5, N)
    m = force_metrics(t, f, REF, tau)
    assert m.contact_time_s == pytest.approx(t[100])
    # 10 % = 2 N first reached at k = 20 (2.05 N), 90 % = 18 N at k = 180 (18.05 N)
    assert m.rise_time_s == pytest.approx(t[280] - t[120])
    # ±2 % = [19.6, 20.4]: last sample outside is k = 195 (19.55 N), settled from the next one
    assert m.settling_time_s == pytest.approx(t[296])
    assert m.overshoot_pct == 0.0
    assert m.peak_force_n == REF
    assert m.contact_losses == 0
    assert m.final_force_n == REF
    assert m.final_torque_nm == 1.5


def test_reference_sign_does_not_matter() -> None:
    f = _ramp_hold()
    assert force_metrics(t, f, -REF, np.zeros(N)) == force_metrics(t, f, REF, np.zeros(N))


def test_overshooting_response() -> None:
    # up to 26 N at sample 300 (30 % overshoot), back down to 20 N at sample 500, then held
    f = np.interp(i, [0, 100, 300, 500, N - 1], [0.0, 0.0, 26.0, 20.0, 20.0])
    m = force_metrics(t, f, REF, np.zeros(N))
    assert m.peak_force_n == pytest.approx(26.0)
    assert m.overshoot_pct == pytest.approx(30.0)
    # on the way down f = 26 − 0.03 (i − 300): 20.42 N at 486 (outside), 20.39 N at 487 (inside)
    assert m.settling_time_s == pytest.approx(t[487])
    # 10 % and 90 % on the way up, f = 0.13 (i − 100): 2 N between 115 and 116, 18 N at 238.5
    assert m.rise_time_s == pytest.approx(t[239] - t[116])
    assert m.contact_time_s == pytest.approx(t[101])
    assert m.contact_losses == 0
    assert m.final_force_n == pytest.approx(20.0)


def test_ends_outside_the_band() -> None:
    f = _ramp_hold()
    f[-50:] = 21.0  # 5 % high at the end
    m = force_metrics(t, f, REF, np.zeros(N))
    assert m.settling_time_s is None
    assert m.final_force_n == 21.0
    assert m.rise_time_s == pytest.approx(t[280] - t[120])


def test_leaves_and_reenters_the_band() -> None:
    # settled, then a disturbance at samples 700–719, then settled again: settling counts the last exit
    f = _ramp_hold()
    f[700:720] = 23.0
    m = force_metrics(t, f, REF, np.zeros(N))
    assert m.settling_time_s == pytest.approx(t[720])
    assert m.overshoot_pct == pytest.approx(15.0)


def test_bounces_lose_contact_twice() -> None:
    f = _ramp_hold()
    f[150:170] = 0.0   # first bounce
    f[400:430] = 0.0   # second bounce
    f[430:432] = -1.0  # pulling counts as not touching too
    m = force_metrics(t, f, REF, np.zeros(N))
    assert m.contact_losses == 2
    assert m.contact_time_s == pytest.approx(t[100])
    assert m.settling_time_s == pytest.approx(t[432])


def test_one_sample_contacts_count() -> None:
    f = np.zeros(N)
    f[[10, 20, 30]] = 1.0
    assert force_metrics(t, f, REF, np.zeros(N)).contact_losses == 3


def test_never_touching() -> None:
    m = force_metrics(t, np.zeros(N), REF, np.zeros(N))
    assert m.contact_time_s is None
    assert m.rise_time_s is None
    assert m.settling_time_s is None
    assert m.contact_losses == 0
    assert m.peak_force_n == 0.0
    assert m.overshoot_pct == 0.0


def test_touching_but_never_reaching_90_percent() -> None:
    f = np.where(i >= 100, 10.0, 0.0)
    m = force_metrics(t, f, REF, np.zeros(N))
    assert m.contact_time_s == pytest.approx(t[100])
    assert m.rise_time_s is None
    assert m.settling_time_s is None


def test_always_inside_the_band_settles_at_the_start() -> None:
    m = force_metrics(t, np.full(N, REF), REF, np.zeros(N))
    assert m.settling_time_s == 0.0
    assert m.contact_time_s == 0.0
    assert m.rise_time_s == 0.0


def test_custom_band() -> None:
    f = _ramp_hold()
    # ±5 % = [19, 21]: last outside k = 189 (18.95 N)
    assert force_metrics(t, f, REF, np.zeros(N), band=0.05).settling_time_s == pytest.approx(t[290])


def test_to_dict_has_every_metric() -> None:
    d = force_metrics(t, _ramp_hold(), REF, np.zeros(N)).to_dict()
    assert tuple(d) == METRIC_NAMES


@pytest.mark.parametrize(("tt", "f", "tau"), [
    (t, np.zeros(N - 1), np.zeros(N)),
    (t, np.zeros(N), np.zeros(N + 1)),
    (t[:10], np.zeros(N), np.zeros(N)),
    (np.zeros((2, 5)), np.zeros((2, 5)), np.zeros((2, 5))),
    (np.zeros(0), np.zeros(0), np.zeros(0)),
])
def test_shape_mismatch_raises(tt: np.ndarray, f: np.ndarray, tau: np.ndarray) -> None:
    with pytest.raises(ConfigError, match="one length"):
        force_metrics(tt, f, REF, tau)


@pytest.mark.parametrize("ref", [0.0, float("nan")])
def test_bad_reference_raises(ref: float) -> None:
    with pytest.raises(ConfigError, match="F_r"):
        force_metrics(t, _ramp_hold(), ref, np.zeros(N))


def _signals() -> list[np.ndarray]:
    rng = np.random.default_rng(7)
    bounce = np.where((i > 100) & (i % 97 < 30), 25.0, 0.0)
    return [_ramp_hold(), _ramp_hold() * 1.3, bounce, np.zeros(N), np.full(N, REF), REF * (1 + 0.05 * np.sin(i)),
            REF + rng.normal(0.0, 2.0, N), np.r_[_ramp_hold()[:-1], 0.0], np.array([25.0])]


@pytest.mark.parametrize("k", range(9))
def test_streaming_metrics_are_the_batch_metrics_in_constant_memory(k: int) -> None:
    """What a service keeps instead of a trace (nldamp/app/session.py): sample by sample, shifted by t0, the values
    force_metrics gives on the whole trace — every case above and noise."""
    f = _signals()[k]
    t0 = 2.5
    tt, tau = t[:f.size] + t0, np.cos(i[:f.size] * 0.01)
    stream = StreamingMetrics(REF)
    for a, b, c in zip(tt, f, tau, strict=True):
        stream.add(float(a), float(b), float(c))
    assert stream.result(t0) == force_metrics(tt - t0, f, REF, tau)


def test_streaming_metrics_need_a_sample() -> None:
    with pytest.raises(ConfigError, match="no sample"):
        StreamingMetrics(REF).result()
