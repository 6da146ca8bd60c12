"""The F_r ramp: :class:`RateLimiter` and its compiled step."""

from __future__ import annotations

import math

import numpy as np

from nldamp._jit import jit
from nldamp.model.base import Vec


class RateLimiter:
    """Moves a vector towards its target along a straight line, no component faster than
    ``rate`` per second (F_r ramps instead of stepping, and keeps its direction, so the force
    ratios of Assumption 1 hold during the ramp too)."""

    def __init__(self, start: Vec, rate: float) -> None:
        self.value = np.array(start, dtype=float)
        self.rate = rate

    def step(self, target: Vec, dt: float) -> Vec:
        if math.isinf(self.rate):
            self.value = np.array(target, dtype=float)
        else:
            self.value = _ramp_step(self.value, np.asarray(target, dtype=float), self.rate, dt)
        return self.value


@jit
def _ramp_step(value: Vec, target: Vec, rate: float, dt: float) -> Vec:
    """RateLimiter's step in one compiled call: value + δ min(1, rate dt / max|δ|), δ = target − value (value
    itself, the same array, when δ = 0)."""
    delta = target - value
    biggest = np.max(np.abs(delta))
    if biggest > 0:
        moved: Vec = value + delta * min(1.0, rate * dt / biggest)
        return moved
    return value
