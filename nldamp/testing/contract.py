"""The contract every Robot and ForceSensor backend passes (as dm_env's EnvironmentTestMixin).

A backend's test module subclasses :class:`RobotContract` / :class:`ForceSensorContract` and
implements ``make`` (a fresh device plus the clock it runs on) and ``advance`` (let one sample
period pass, so that the device has something new).
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from nldamp.clock import LockstepClock
from nldamp.errors import BackendError, ConfigError, StaleData
from nldamp.hal.base import ForceSensor, Robot


class RobotContract:
    def make_robot(self, max_age: float = math.inf) -> tuple[Robot, LockstepClock]:
        raise NotImplementedError

    def advance(self, clock: LockstepClock) -> None:
        clock.sleep_until(clock.now() + 1e-3)

    def test_reads_finite_state_of_the_right_shape(self) -> None:
        robot, _ = self.make_robot()
        with robot:
            s = robot.read()
            assert s.q.shape == s.qd.shape == (robot.n_joints,)
            assert np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.qd))

    def test_sequence_increases_as_time_passes(self) -> None:
        robot, clock = self.make_robot()
        with robot:
            a = robot.read()
            self.advance(clock)
            b = robot.read()
            assert b.seq > a.seq and b.stamp > a.stamp

    def test_write_needs_enable(self) -> None:
        robot, _ = self.make_robot()
        with robot, pytest.raises(BackendError, match="enable"):
            robot.write(np.zeros(robot.n_joints))

    def test_lifecycle_is_idempotent(self) -> None:
        robot, _ = self.make_robot()
        robot.enable()
        robot.enable()
        assert robot.enabled
        robot.write(np.zeros(robot.n_joints))
        robot.disable()
        robot.disable()
        assert not robot.enabled
        robot.close()
        robot.close()
        assert robot.closed

    def test_closed_robot_refuses_use(self) -> None:
        robot, _ = self.make_robot()
        robot.close()
        for call in (robot.read, robot.enable, lambda: robot.write(np.zeros(robot.n_joints))):
            with pytest.raises(BackendError, match="after close"):
                call()

    def test_context_manager_disables_and_closes(self) -> None:
        robot, _ = self.make_robot()
        with robot as r:
            r.enable()
        assert robot.closed and not robot.enabled

    @pytest.mark.parametrize("bad", ["shape", "nan", "inf"])
    def test_bad_torque_is_refused(self, bad: str) -> None:
        robot, _ = self.make_robot()
        with robot:
            robot.enable()
            tau = {"shape": np.zeros(robot.n_joints + 1), "nan": np.full(robot.n_joints, np.nan),
                   "inf": np.full(robot.n_joints, np.inf)}[bad]
            with pytest.raises(ConfigError, match="finite"):
                robot.write(tau)

    def test_stale_state_is_detected(self) -> None:
        robot, clock = self.make_robot(max_age=5e-3)
        with robot:
            robot.read()
            self._freeze(robot)
            clock.sleep_until(clock.now() + 0.02)
            with pytest.raises(StaleData, match="old"):
                robot.read()

    def _freeze(self, robot: Robot) -> None:
        """Make the backend stop producing new samples (a dead link)."""
        raise NotImplementedError


class ForceSensorContract:
    def make_sensor(self, max_age: float = math.inf) -> tuple[ForceSensor, LockstepClock]:
        raise NotImplementedError

    def advance(self, clock: LockstepClock) -> None:
        clock.sleep_until(clock.now() + 1e-3)

    def test_reads_six_finite_values(self) -> None:
        sensor, clock = self.make_sensor()
        with sensor:
            self.advance(clock)
            w = sensor.read()
            assert w is not None and w.values.shape == (6,) and np.all(np.isfinite(w.values))

    def test_no_new_sample_reads_none_not_zero(self) -> None:
        sensor, clock = self.make_sensor()
        with sensor:
            self.advance(clock)
            assert sensor.read() is not None
            assert sensor.read() is None  # nothing new at the same instant

    def test_new_samples_as_time_passes(self) -> None:
        sensor, clock = self.make_sensor()
        with sensor:
            seqs = []
            for _ in range(3):
                self.advance(clock)
                w = sensor.read()
                assert w is not None
                seqs.append(w.seq)
            assert seqs == sorted(set(seqs))

    def test_a_dead_sensor_reads_none_never_its_last_sample(self) -> None:
        sensor, clock = self.make_sensor(max_age=5e-3)
        with sensor:
            self.advance(clock)
            assert sensor.read() is not None
            self._freeze(sensor)
            for _ in range(5):
                self.advance(clock)
                assert sensor.read() is None  # the loop counts these as missing: a fault after 3

    def test_tare_zeroes_the_device_or_says_which_tare_to_use(self) -> None:
        sensor, clock = self.make_sensor()
        with sensor:
            try:
                sensor.tare()
            except BackendError as exc:
                assert "tare" in str(exc)
            self.advance(clock)
            assert sensor.read() is not None

    def _freeze(self, sensor: ForceSensor) -> None:
        """Make the backend stop producing new samples (a dead link)."""
        raise NotImplementedError

    def test_close_is_idempotent_and_final(self) -> None:
        sensor, _ = self.make_sensor()
        sensor.close()
        sensor.close()
        with pytest.raises(BackendError, match="after close"):
            sensor.read()
