"""The in-process backend passes the Robot and ForceSensor contract (nldamp.testing).

The world's sensor has the example noise; the tare cases give it the bias of the real sensor model, no noise and
a tool whose weight the sensor reads too, so that the chain's tare must tell the bias from the tool's weight to
rounding, and the device tare (SimWorld.tare_sensor) must cancel the bias as exactly.
"""

from __future__ import annotations

import math

from numpy.typing import ArrayLike

from nldamp.clock import LockstepClock
from nldamp.ft.chain import ChainParams
from nldamp.ft.frames import ToolLoad, planar_tool_pose
from nldamp.hal import registry
from nldamp.hal.base import ForceSensor, Robot
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import EXAMPLE_NOISE_STD, REAL_SENSOR, SensorModel
from nldamp.sim.world import SimWorld
from nldamp.testing import ForceSensorContract, RobotContract

SCENARIO = Scenario()
TOOL = ToolLoad(mass=0.4, com=(0.01, 0.0, 0.05))  #: [kg], [m] in the sensor frame


class _Sim:
    """The paper scenario's world behind the in-process backend; ``freeze`` stops it."""

    world: SimWorld

    def open(self, max_age: float, model: SensorModel | None = None,
             tool: ToolLoad | None = None) -> tuple[Robot, ForceSensor, LockstepClock]:
        self.world = SimWorld(Plant(SCENARIO.arm, SCENARIO.workpiece, SCENARIO.q0), tool=tool,
                              sensor=model or SensorModel(noise_std=EXAMPLE_NOISE_STD))
        clock = LockstepClock()
        robot, sensor = registry.get("sim").open(world=self.world, clock=clock, max_age=max_age)
        return robot, sensor, clock

    def freeze(self, device: object) -> None:
        self.world.inject.add("freeze")


class TestSimRobot(_Sim, RobotContract):
    def make_robot(self, max_age: float = math.inf) -> tuple[Robot, LockstepClock]:
        robot, _, clock = self.open(max_age)
        return robot, clock


class TestSimForceSensor(_Sim, ForceSensorContract):
    device_tare = True  #: SimWorld.tare_sensor
    chain_params = ChainParams(tool=TOOL)
    rest_orientation = planar_tool_pose(SCENARIO.arm.pose(SCENARIO.q0))[0]  # the brakes hold the arm at q0

    def make_sensor(self, max_age: float = math.inf) -> tuple[ForceSensor, LockstepClock]:
        _, sensor, clock = self.open(max_age)
        return sensor, clock

    def make_biased_sensor(self) -> tuple[ForceSensor, LockstepClock, ArrayLike]:
        _, sensor, clock = self.open(math.inf, SensorModel(bias=REAL_SENSOR.bias), TOOL)
        return sensor, clock, REAL_SENSOR.bias
