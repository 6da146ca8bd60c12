"""The SocketCAN backend passes the Robot and ForceSensor contract (nldamp.testing), against the simulated
CiA 402 drives and ATI sensor on python-can's ``virtual`` bus (tests/integration/_can.py).

The ATI sensor has no device tare (the host removes the bias): its known bias is the simulated sensor model's
(``scenario_devices(sensor_model=…)``), which reaches the backend as INT16 gauges through the calibration matrix;
the chain's tare finds it to within half a count of every gauge.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike

from nldamp.clock import LockstepClock
from nldamp.hal.base import ForceSensor, Robot
from nldamp.hal.can.backend import CanForceSensor, CanRobot
from nldamp.sim.can.ati import realistic_calibration
from nldamp.sim.sensor import REAL_SENSOR, SensorModel
from nldamp.testing import ForceSensorContract, RobotContract
from tests.integration._can import Rig, make_rig


class _Can:
    """A rig per device under test; ``freeze`` kills the devices (they stop answering on the bus)."""

    rig: Rig
    period = 2e-3  #: make_rig's 500 Hz

    def open(self, max_age: float, model: SensorModel | None = None) -> tuple[CanRobot, CanForceSensor, Rig]:
        self.rig = make_rig(sensor_model=model)
        self.add_cleanup(self.rig.close)  # type: ignore[attr-defined]  # the contract's
        robot, sensor = self.rig.open(max_age=max_age if math.isfinite(max_age) else 1e9)
        return robot, sensor, self.rig

    def freeze(self, device: object) -> None:
        self.rig.buses[0].dead = True


class TestCanRobot(_Can, RobotContract):
    def make_robot(self, max_age: float = math.inf) -> tuple[Robot, LockstepClock]:
        robot, _, rig = self.open(max_age)
        return robot, rig.clock


class TestCanForceSensor(_Can, ForceSensorContract):
    device_tare = False  #: the ATI Net CAN OEM has none: the chain's tare removes the bias
    #: half a count of every INT16 gauge through the simulated sensor's calibration (≈ 0.01 N, 0.001 N m; the
    #: bias is constant, so its rounding does not average out)
    tare_tolerance = 0.5 * np.abs(realistic_calibration()).sum(axis=1) / 1e6  # its counts per N, per N m

    def make_sensor(self, max_age: float = math.inf) -> tuple[ForceSensor, LockstepClock]:
        _, sensor, rig = self.open(max_age)
        return sensor, rig.clock

    def make_biased_sensor(self) -> tuple[ForceSensor, LockstepClock, ArrayLike]:
        _, sensor, rig = self.open(math.inf, SensorModel(bias=REAL_SENSOR.bias))
        return sensor, rig.clock, REAL_SENSOR.bias
