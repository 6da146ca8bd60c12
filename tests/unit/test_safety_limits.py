"""The rule a force reference must meet (nldamp/runtime/safety.py): |F_r| (1 + overshoot_margin) and
|τ_zr| (1 + overshoot_margin) within the force and moment limits, so the law's overshoot at impact does not
trip them."""

from __future__ import annotations

import numpy as np
import pytest

from nldamp.errors import ConfigError
from nldamp.runtime.safety import OVERSHOOT_MARGIN, SafetyLimits


def test_a_reference_leaves_the_laws_overshoot_below_the_limits() -> None:
    limits = SafetyLimits.make(3, max_force=150.0, max_moment=20.0)
    assert limits.overshoot_margin == OVERSHOOT_MARGIN == 2.0
    assert limits.reference_problem(np.array([30.0, -40.0, 0.0])) is None  # 50 N × 3 = 150 N: on the limit
    assert "at most 50 N" in str(limits.reference_problem(np.array([30.0, -40.1, 0.0])))
    assert limits.reference_problem(np.array([0.0, 20.0, 6.6])) is None
    assert "6.66667 N m" in str(limits.reference_problem(np.array([0.0, 20.0, -6.7])))


def test_the_margin_is_the_users() -> None:
    none = SafetyLimits.make(3, max_force=150.0, overshoot_margin=0.0)
    assert none.reference_problem(np.array([0.0, 150.0, 0.0])) is None
    assert none.reference_problem(np.array([0.0, 150.1, 0.0])) is not None
    with pytest.raises(ConfigError, match="overshoot_margin must be ≥ 0"):
        SafetyLimits.make(3, overshoot_margin=-0.1)


def test_a_new_reference_points_into_the_workpiece_within_the_cone() -> None:
    limits = SafetyLimits.make(3, direction_cone=0.35)
    down = np.array([0.0, -1.0])
    assert limits.reference_problem(np.array([0.0, -20.0, 0.0]), down) is None
    assert limits.reference_problem(np.array([20 * np.sin(0.34), -20 * np.cos(0.34), 0.0]), down) is None
    assert "0.360 rad" in str(limits.reference_problem(np.array([20 * np.sin(0.36), -20 * np.cos(0.36), 0.0]), down))
    assert "3.142 rad" in str(limits.reference_problem(np.array([0.0, 20.0, 0.0]), down))  # pulling away
    assert limits.reference_problem(np.zeros(3), down) is None  # no force: no direction to check
    assert limits.reference_problem(np.array([0.0, 20.0, 0.0])) is None  # the run's own F_r sets the direction
    with pytest.raises(ConfigError, match="direction_cone must be ≤ π/2"):
        SafetyLimits.make(3, direction_cone=2.0)
