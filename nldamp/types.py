"""Small frozen value types that cross the boundary between backends, the loop and telemetry."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

Vec = NDArray[np.float64]  #: a float vector; units and frame in the docstring of whatever holds it
Mat = NDArray[np.float64]  #: a float matrix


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
