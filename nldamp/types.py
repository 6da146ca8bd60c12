"""Small frozen value types that cross the boundary between backends, the loop and telemetry."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from nldamp.model.base import Vec


@dataclass(frozen=True, slots=True)
class JointState:
    """One sample of the arm's joints.

    q [rad], qd [rad/s], tau_measured [N m] (None when the drives do not report torque),
    stamp [s] on the loop's clock when the sample was taken, seq a counter that increases by one
    per new sample (a repeated seq means the backend has nothing new: stale).
    """

    q: Vec
    qd: Vec
    stamp: float
    seq: int
    tau_measured: Vec | None = None


@dataclass(frozen=True, slots=True)
class Wrench:
    """One 6-axis force/torque sample (F_x, F_y, F_z [N], τ_x, τ_y, τ_z [N m]).

    ``values`` are in the sensor frame unless a producer says otherwise; stamp [s] on the loop's
    clock, seq as for :class:`JointState`.
    """

    values: Vec
    stamp: float
    seq: int

    @property
    def force(self) -> Vec:
        return np.asarray(self.values[:3])

    @property
    def torque(self) -> Vec:
        return np.asarray(self.values[3:])


class Clock(Protocol):
    """Seconds on one monotonic time line shared by the loop and its backends.

    Implementations: :class:`nldamp.runtime.clock.RealTimeClock`, ``LockstepClock`` and
    ``DeviceClock``; a clock paced by a device also has ``grid(t)``, the tick the loop's deadlines
    start from.
    """

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> None:
        """Return at (or, in real time, just after) ``deadline``; at once if it has passed."""
        ...
