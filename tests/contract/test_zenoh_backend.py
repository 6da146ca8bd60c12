"""The Zenoh backend in lockstep passes the Robot and ForceSensor contract (nldamp.testing), on real Zenoh
sessions over loopback (explicit endpoints, no scouting: tests/integration/_zenoh.py).

Each device under test gets its own simulator: the lockstep ZenohSim of ``nldamp sim``, served in this process so
that ``freeze`` can hang it (it answers no request). The tare cases run against a ``nldamp sim`` process with its
real sensor — its own way of carrying a bias: REAL_SENSOR's, with data-sheet noise (seed 0) and one sample of
delay — which the chain's tare must find, and the simulator's device tare (a TARE request) must cancel.
"""

from __future__ import annotations

import math
import signal

import numpy as np
from numpy.typing import ArrayLike

from nldamp.clock import LockstepClock
from nldamp.hal import registry
from nldamp.hal.base import ForceSensor, Robot
from nldamp.sim.sensor import REAL_SENSOR
from nldamp.testing import ForceSensorContract, RobotContract
from tests.integration._zenoh import Server, serve, sim_process


class _Zenoh:
    server: Server

    def connect(self, ep: str, max_age: float, timeout: float = 0.05) -> tuple[Robot, ForceSensor, LockstepClock]:
        """Both devices of the robot on ``ep``; the one not under test is closed after the test (a Zenoh session
        left open keeps the process from exiting). ``timeout``: of each step request [s]."""
        clock = LockstepClock()
        robot, sensor = registry.get("zenoh").open(clock=clock, connect=ep, timeout=timeout,
                                                   max_age=max_age if math.isfinite(max_age) else 1e9)
        self.add_cleanup(robot.close)  # type: ignore[attr-defined]  # the contract's
        self.add_cleanup(sensor.close)  # type: ignore[attr-defined]
        return robot, sensor, clock

    def open(self, max_age: float) -> tuple[Robot, ForceSensor, LockstepClock]:
        self.server = serve()
        self.add_cleanup(self.server.close)  # type: ignore[attr-defined]
        return self.connect(self.server.endpoint, max_age)

    def freeze(self, device: object) -> None:
        self.server.sim.paused = True


class TestZenohRobot(_Zenoh, RobotContract):
    def make_robot(self, max_age: float = math.inf) -> tuple[Robot, LockstepClock]:
        robot, _, clock = self.open(max_age)
        return robot, clock


class TestZenohForceSensor(_Zenoh, ForceSensorContract):
    device_tare = True  #: a TARE request: the simulator's SimWorld.tare_sensor
    #: five standard deviations of the mean of tare_samples noisy samples
    tare_tolerance = 5.0 * np.asarray(REAL_SENSOR.noise_std) / math.sqrt(ForceSensorContract.tare_samples)

    def make_sensor(self, max_age: float = math.inf) -> tuple[ForceSensor, LockstepClock]:
        _, sensor, clock = self.open(max_age)
        return sensor, clock

    def make_biased_sensor(self) -> tuple[ForceSensor, LockstepClock, ArrayLike]:
        proc, ep = sim_process(ideal=False)

        def stop() -> None:
            proc.send_signal(signal.SIGTERM)
            _, err = proc.communicate(timeout=30)
            if proc.returncode != 0:
                raise AssertionError(f"nldamp sim exited with {proc.returncode}: {err}")

        self.add_cleanup(stop)
        # another process on a loaded 2-core machine may answer a lockstep step late: give it a second, not 50 ms
        _, sensor, clock = self.connect(ep, math.inf, timeout=1.0)
        return sensor, clock, REAL_SENSOR.bias
