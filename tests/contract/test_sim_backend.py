"""The in-process backend passes the Robot and ForceSensor contract."""

from __future__ import annotations

import math

from nldamp.clock import LockstepClock
from nldamp.hal import registry
from nldamp.hal.base import ForceSensor, Robot
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import EXAMPLE_NOISE_STD, SensorModel
from nldamp.sim.world import SimWorld
from nldamp.testing.contract import ForceSensorContract, RobotContract


def _open(max_age: float) -> tuple[Robot, ForceSensor, LockstepClock, SimWorld]:
    sc = Scenario()
    world = SimWorld(Plant(sc.arm, sc.workpiece, sc.q0), sensor=SensorModel(noise_std=EXAMPLE_NOISE_STD))
    clock = LockstepClock()
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=max_age)
    return robot, sensor, clock, world


class TestSimRobot(RobotContract):
    def make_robot(self, max_age: float = math.inf) -> tuple[Robot, LockstepClock]:
        robot, _, clock, self.world = _open(max_age)
        return robot, clock

    def _freeze(self, robot: Robot) -> None:
        self.world.inject.add("freeze")


class TestSimForceSensor(ForceSensorContract):
    def make_sensor(self, max_age: float = math.inf) -> tuple[ForceSensor, LockstepClock]:
        _, sensor, clock, self.world = _open(max_age)
        return sensor, clock

    def _freeze(self, sensor: ForceSensor) -> None:
        self.world.inject.add("freeze")
