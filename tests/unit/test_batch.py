"""The batch simulator against the single run it vectorises, member by member."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nldamp.app.tune import pareto_front
from nldamp.control.controller import PRESETS
from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import METRIC_NAMES, ForceMetrics
from nldamp.errors import ConfigError
from nldamp.model.planar import PlanarArm
from nldamp.sim.batch import LawBatch, simulate_batch
from nldamp.sim.scenario import Scenario, simulate

SHORT = Scenario(duration=0.35)  # contact at 0.09 s, the impact and the nonlinear controller's settling


def assert_same(batch: ForceMetrics | None, single: ForceMetrics) -> None:
    assert batch is not None
    for name in METRIC_NAMES:
        b, s = getattr(batch, name), getattr(single, name)
        if s is None:
            assert b is None, name
        else:
            assert b == pytest.approx(s, rel=1e-9, abs=1e-9), name


def test_every_preset_as_the_single_run() -> None:
    laws = list(PRESETS.values())
    result = simulate_batch(SHORT, LawBatch.of(laws))
    assert result.plant_steps == 3500
    for law, m in zip(laws, result.metrics, strict=True):
        assert_same(m, simulate(SHORT, law).metrics)
    assert result.settling_time_s[2] == pytest.approx(0.2069)  # the paper's nonlinear controller settles


def test_at_a_control_rate_below_the_plant_rate() -> None:
    laws = [PRESETS["nonlinear_damping"], ForceLaw.make(1.5, 60.0, 300.0, 0.5, horizon=0.002)]
    result = simulate_batch(SHORT, LawBatch.of(laws), rate_hz=1000.0)
    for law, m in zip(laws, result.metrics, strict=True):
        assert_same(m, simulate(SHORT, law, 1000.0).metrics)


def test_a_schedule_is_its_low_damping_before_the_switch_and_its_high_damping_after() -> None:
    c_min, c_max = 20.0, 420.0
    law = ForceLaw.make(1.0, c_min, c_max - c_min, 1.0)
    result = simulate_batch(SHORT, LawBatch.of([law, law], [10.0, 0.0]))  # never switches, switched from the start
    assert_same(result.metrics[0], simulate(SHORT, ForceLaw.make(1.0, c_min)).metrics)
    assert_same(result.metrics[1], simulate(SHORT, ForceLaw.make(1.0, c_max)).metrics)


def test_a_diverging_member_is_reported_and_leaves_the_others_alone() -> None:
    bad = ForceLaw.make(1e-4, 0.0)  # a virtual mass far too small for the 10 kHz force loop
    with pytest.raises(Exception, match="diverged"):
        simulate(SHORT, bad)
    result = simulate_batch(SHORT, LawBatch.of([bad, PRESETS["nonlinear_damping"]]))
    assert result.metrics[0] is None and math.isnan(result.overshoot_pct[0])
    assert_same(result.metrics[1], simulate(SHORT, PRESETS["nonlinear_damping"]).metrics)


def test_bad_batches_are_refused() -> None:
    with pytest.raises(ConfigError, match="at least one"):
        LawBatch.of([])
    with pytest.raises(ConfigError, match="switch"):
        LawBatch.of([PRESETS["low_damping"]], [0.1, 0.2])
    with pytest.raises(ConfigError, match="3 task axes"):
        LawBatch.of([ForceLaw.make(1.0, 20.0, n=2)])
    four = Scenario(arm=PlanarArm((10.0, 8.0, 6.0, 1.0), (0.8, 0.6, 0.4, 0.2)), q0=(0.3, 0.9, 0.6, 0.1))
    with pytest.raises(ConfigError, match="3-joint"):
        simulate_batch(four, LawBatch.of([PRESETS["low_damping"]]))


def test_peaks_are_those_of_the_single_run() -> None:
    laws = [PRESETS["nonlinear_damping"], PRESETS["improved"]]
    result = simulate_batch(SHORT, LawBatch.of(laws))
    for i, law in enumerate(laws):
        r = simulate(SHORT, law)
        np.testing.assert_allclose(result.max_torque[i], np.abs(r.ctrl["tau"]).max(axis=0), rtol=1e-9)
        qd = np.diff(r.q, axis=0) / SHORT.plant_dt  # the single run keeps q only: a bound check
        assert np.all(result.max_speed[i] >= 0.99 * np.abs(qd).max(axis=0))
        assert result.max_moment[i] == pytest.approx(np.abs(r.wrench[:, 2]).max(), rel=1e-9)


def test_pareto_front() -> None:
    settling = np.array([0.3, 0.1, 0.2, np.nan, 0.15, 0.5])
    overshoot = np.array([0.0, 50.0, 10.0, 0.0, 60.0, 0.0])
    assert pareto_front(settling, overshoot) == [1, 2, 0]  # 4 is dominated by 1, 5 by 0; 3 never settles
    # settling times are multiples of the plant step: ties are common, the lower overshoot wins
    assert pareto_front(np.array([0.1, 0.1, 0.2]), np.array([5.0, 1.0, 0.5])) == [1, 2]
