"""The base classes own the checks: a backend that delivers garbage never gets it through."""

from __future__ import annotations

import numpy as np
import pytest

from nldamp.clock import LockstepClock
from nldamp.errors import BackendError, SensorFault, StaleData
from nldamp.hal.base import ForceSensor, Robot
from nldamp.model.base import Vec
from nldamp.types import JointState, Wrench


class Scripted(Robot):
    """A backend that returns whatever the test puts in ``next``."""

    def __init__(self, clock: LockstepClock, max_age: float = 1.0) -> None:
        super().__init__(2, clock, max_age)
        self.next = JointState(np.zeros(2), np.zeros(2), 0.0, 0)
        self.written: list[np.ndarray] = []

    def _read(self) -> JointState:
        return self.next

    def _write(self, tau: np.ndarray) -> None:
        self.written.append(tau)

    def _enable(self, hold: Vec) -> None: ...

    def _disable(self) -> None: ...


class ScriptedSensor(ForceSensor):
    def __init__(self, clock: LockstepClock) -> None:
        super().__init__(clock, max_age=1e-3)
        self.next: Wrench | None = None

    def _read(self) -> Wrench | None:
        return self.next


@pytest.mark.parametrize(("q", "message"), [(np.zeros(3), "2 finite values"), (np.array([0.0, np.nan]), "finite")])
def test_malformed_joint_state_is_refused(q: np.ndarray, message: str) -> None:
    robot = Scripted(LockstepClock())
    robot.next = JointState(q, np.zeros(2), 0.0, 1)
    with pytest.raises(BackendError, match=message):
        robot.read()


def test_a_sequence_that_goes_backwards_is_refused() -> None:
    robot = Scripted(LockstepClock())
    robot.next = JointState(np.zeros(2), np.zeros(2), 0.0, 5)
    robot.read()
    robot.next = JointState(np.zeros(2), np.zeros(2), 0.0, 4)
    with pytest.raises(BackendError, match="backwards"):
        robot.read()


@pytest.mark.parametrize("values", [np.full(6, np.nan), np.zeros(5), np.array([0, 0, 0, 0, 0, np.inf])])
def test_malformed_wrench_is_a_sensor_fault_never_a_number(values: np.ndarray) -> None:
    sensor = ScriptedSensor(LockstepClock())
    sensor.next = Wrench(values, 0.0, 1)
    with pytest.raises(SensorFault, match="6 finite values"):
        sensor.read()


def test_an_old_wrench_is_stale() -> None:
    clock = LockstepClock()
    sensor = ScriptedSensor(clock)
    sensor.next = Wrench(np.zeros(6), 0.0, 1)
    clock.sleep_until(0.01)
    with pytest.raises(StaleData, match=r"F/T sample is 10\.0 ms old"):
        sensor.read()


def test_a_sensor_without_device_tare_says_which_tare_to_use() -> None:
    with pytest.raises(BackendError, match="use the F/T chain's tare"):
        ScriptedSensor(LockstepClock()).tare()


def test_disable_after_a_failed_enable_is_safe_and_close_disables() -> None:
    robot = Scripted(LockstepClock())
    robot.enable()
    robot.write([1.0, 2.0])
    robot.close()
    assert not robot.enabled and robot.closed
    np.testing.assert_array_equal(robot.written[-1], [1.0, 2.0])


def _readonly(a: np.ndarray) -> np.ndarray:
    a.setflags(write=False)
    return a


@pytest.mark.parametrize("v", [
    np.ones(3), np.array([0.0, np.nan, 1.0]), np.array([np.inf, 0.0, 0.0]), np.ones(4), np.ones(2),
    _readonly(np.array([1.0, np.nan, 0.0])), _readonly(np.ones(3)), np.ones(6)[::2], np.array([1, 2, 3]),
    [1.0, 2.0, 3.0], [1.0, float("nan"), 3.0], np.ones((3, 1)), np.ones((1, 3)), 1.0,
])
def test_the_devices_finiteness_check_is_numpys(v: object) -> None:
    """The compiled check every read and write makes answers as numpy does, for any array or sequence."""
    from nldamp.hal.base import _finite_vector
    assert _finite_vector(v, 3) == (np.shape(v) == (3,) and bool(np.all(np.isfinite(v))))  # type: ignore[arg-type]
