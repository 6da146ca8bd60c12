"""The contract every Robot and ForceSensor backend passes, as test mixins (as dm_env's EnvironmentTestMixin).

The rules are those of :mod:`nldamp.hal.base` — lifecycle, shapes, finiteness, staleness, a missing sample never
read as zero — and what the base classes cannot check for a backend: that time brings new samples, that a dead
link goes stale, and that a known bias on the sensor is removed by the F/T chain's tare
(:meth:`~nldamp.ft.chain.WrenchChain.tare`, what the loop runs at start) and by the device's own tare where it has
one. How a backend's tests use them: :mod:`nldamp.testing`.

A broken rule raises AssertionError with a message naming the rule, not a bare ``assert``: pytest rewrites
``assert`` only in test modules and in modules registered with ``pytest.register_assert_rewrite`` (an installed
package is neither, so a failing ``assert`` would say nothing but its line), and ``python -O`` strips ``assert``
altogether. Nothing here imports pytest (a dependency of the ``test`` extra only); a backend without a device that
can carry a known bias skips the tare cases with :class:`unittest.SkipTest`, which pytest reports as a skip.
"""

from __future__ import annotations

import math
import re
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from nldamp.clock import Clock
from nldamp.errors import BackendError, ConfigError, StaleData
from nldamp.ft.chain import ChainParams, WrenchChain
from nldamp.ft.filters import PassThrough
from nldamp.hal.base import ForceSensor, Robot
from nldamp.types import Mat, Vec, Wrench


def _check(ok: bool, rule: str) -> None:
    """Fail with ``rule`` (what the backend must do, and what it did) unless ``ok``."""
    __tracebackhide__ = True  # pytest shows the contract's line, not this one
    if not ok:
        raise AssertionError(rule)


@contextmanager
def _raises(kind: type[BaseException], match: str, rule: str) -> Iterator[None]:
    """The block must raise ``kind`` with a message matching ``match``; another exception passes through."""
    __tracebackhide__ = True
    try:
        yield
    except kind as exc:
        if not re.search(match, str(exc)):
            raise AssertionError(f"{rule}: the {type(exc).__name__} says {str(exc)!r}, not {match!r}") from exc
    else:
        raise AssertionError(f"{rule}: nothing was raised, expected {kind.__name__} saying {match!r}")


def _present(w: Wrench | None, rule: str) -> Wrench:
    """The sample ``w``; fail with ``rule`` if there is none."""
    __tracebackhide__ = True
    if w is None:
        raise AssertionError(rule)
    return w


def _within(got: ArrayLike, want: ArrayLike, tolerance: ArrayLike, rule: str) -> None:
    """Every sensor-frame axis of ``got`` within ``tolerance`` [N, N m] of ``want``."""
    __tracebackhide__ = True
    g, w = np.asarray(got, dtype=float), np.broadcast_to(np.asarray(want, dtype=float), (6,))
    tol = np.broadcast_to(np.asarray(tolerance, dtype=float), (6,))
    off = np.flatnonzero(~(np.abs(g - w) <= tol))
    if off.size:
        raise AssertionError(f"{rule}: got {np.round(g, 6).tolist()}, expected {w.tolist()} within "
                             f"{tol.tolist()} [N, N m] (axes {off.tolist()} are not)")


class _Contract:
    """What both contracts share: the time a sample takes, the backend's dead link, cleanups after each test."""

    #: one sample period of the backend [s]: :meth:`advance` lets this much time pass
    period: float = 1e-3

    def advance(self, clock: Clock) -> None:
        """Let one sample period pass, so that the device has something new."""
        clock.sleep_until(clock.now() + self.period)

    def freeze(self, device: Any) -> None:
        """Hook: make the backend stop producing new samples for ``device``, as a dead link (a pulled cable, a hung
        simulator); the devices stay open."""
        raise NotImplementedError(f"{type(self).__name__}.freeze(device): stop the backend's samples (a dead link)")

    def add_cleanup(self, close: Callable[[], object]) -> None:
        """Run ``close`` after the test, the last added first: the partner device, the rig, the simulator."""
        self.__dict__.setdefault("_cleanups", []).append(close)

    def teardown_method(self, method: object = None) -> None:
        """pytest's teardown after each test: every cleanup runs, the first failure is raised. A subclass with
        its own ``teardown_method`` calls this one."""
        cleanups: list[Callable[[], object]] = self.__dict__.pop("_cleanups", [])
        first: Exception | None = None
        for close in reversed(cleanups):
            try:
                close()
            except Exception as exc:  # the others still run (a rig left open keeps a bus or a session)
                first = first or exc
        if first is not None:
            raise first


class RobotContract(_Contract):
    """The Robot rules; a subclass implements :meth:`make_robot` and :meth:`~_Contract.freeze`."""

    def make_robot(self, max_age: float = math.inf) -> tuple[Robot, Clock]:
        """Hook: a fresh robot, created and disabled, whose samples older than ``max_age`` [s] are stale, and the
        clock it runs on (a :class:`~nldamp.clock.LockstepClock`: the tests let time pass at once). Close its
        partner sensor, rig or simulator with :meth:`~_Contract.add_cleanup`; the robot is closed for you."""
        raise NotImplementedError(f"{type(self).__name__}.make_robot(max_age): open the backend's robot")

    def _robot(self, max_age: float = math.inf) -> tuple[Robot, Clock]:
        robot, clock = self.make_robot(max_age)
        self.add_cleanup(robot.close)
        return robot, clock

    def test_reads_finite_state_of_the_right_shape(self) -> None:
        robot, _ = self._robot()
        with robot:
            s, n = robot.read(), robot.n_joints
            _check(np.shape(s.q) == np.shape(s.qd) == (n,),
                   f"read() gives q and q̇ of n_joints = {n} values, got shapes {np.shape(s.q)} and {np.shape(s.qd)}")
            _check(bool(np.all(np.isfinite(s.q)) and np.all(np.isfinite(s.qd))),
                   f"read() gives finite q and q̇, got {s.q} and {s.qd}")

    def test_sequence_increases_as_time_passes(self) -> None:
        robot, clock = self._robot()
        with robot:
            a = robot.read()
            self.advance(clock)
            b = robot.read()
            _check(b.seq > a.seq and b.stamp > a.stamp,
                   f"a new joint state comes once a period ({self.period:g} s) has passed: seq {a.seq} → {b.seq}, "
                   f"stamp {a.stamp:g} → {b.stamp:g} s")

    def test_write_needs_enable(self) -> None:
        robot, _ = self._robot()
        with robot, _raises(BackendError, "enable",
                            "write() on a disabled robot raises BackendError saying to enable() first"):
            robot.write(np.zeros(robot.n_joints))

    def test_lifecycle_is_idempotent(self) -> None:
        robot, _ = self._robot()
        robot.enable()
        robot.enable()
        _check(robot.enabled, "enable() twice leaves the robot enabled")
        robot.write(np.zeros(robot.n_joints))
        robot.disable()
        robot.disable()
        _check(not robot.enabled, "disable() twice leaves the robot disabled")
        robot.close()
        robot.close()
        _check(robot.closed, "close() twice leaves the robot closed")

    def test_closed_robot_refuses_use(self) -> None:
        robot, _ = self._robot()
        robot.close()
        calls: dict[str, Callable[[], object]] = {"read()": robot.read, "enable()": robot.enable,
                                                  "write()": lambda: robot.write(np.zeros(robot.n_joints))}
        for name, call in calls.items():
            with _raises(BackendError, "after close", f"{name} after close() raises BackendError saying so"):
                call()

    def test_context_manager_disables_and_closes(self) -> None:
        robot, _ = self._robot()
        with robot as r:
            r.enable()
        _check(robot.closed and not robot.enabled,
               f"leaving `with robot:` disables and closes it: closed={robot.closed}, enabled={robot.enabled}")

    def test_bad_torque_is_refused(self) -> None:
        robot, _ = self._robot()
        n = robot.n_joints
        with robot:
            robot.enable()
            for bad, tau in ((f"{n + 1} values", np.zeros(n + 1)), ("NaN", np.full(n, np.nan)),
                             ("inf", np.full(n, np.inf))):
                with _raises(ConfigError, "finite", f"write() of a torque of {bad} raises ConfigError"):
                    robot.write(tau)

    def test_stale_state_is_detected(self) -> None:
        robot, clock = self._robot(max_age=5e-3)
        with robot:
            robot.read()
            self.freeze(robot)
            clock.sleep_until(clock.now() + 0.02)
            with _raises(StaleData, "old", "read() of a joint state older than max_age raises StaleData (stamp each "
                                           "sample with the time it was taken, not the time it was read)"):
                robot.read()


class ForceSensorContract(_Contract):
    """The ForceSensor rules; a subclass implements :meth:`make_sensor`, :meth:`make_biased_sensor` and
    :meth:`~_Contract.freeze`, and sets the tare attributes below that its sensor needs."""

    #: whether the sensor zeroes itself (:meth:`~nldamp.hal.base.ForceSensor.tare`): True, its tare must cancel the
    #: known bias; False, it must refuse, naming the chain's tare. Every backend says which: None fails the case
    device_tare: bool | None = None
    #: samples averaged by each tare (the loop's ``tare_samples``)
    tare_samples: int = 100
    #: how close [N, N m] each tare comes to the known bias: a scalar, or one per sensor-frame axis (an exact
    #: sensor: rounding; else the backend's noise over ``tare_samples`` and its quantisation)
    tare_tolerance: ArrayLike = 1e-9
    #: samples dropped after a device tare before it is checked (a delay line, a sensor's settling)
    tare_settle: int = 10
    #: the mounting and tool of the biased sensor, whose weight the chain's tare separates from the bias
    chain_params: ChainParams = ChainParams()
    #: R_base_tool (3, 3), the tool's orientation at rest (only the tool's weight depends on it)
    rest_orientation: ArrayLike = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))

    def make_sensor(self, max_age: float = math.inf) -> tuple[ForceSensor, Clock]:
        """Hook: a fresh sensor whose samples older than ``max_age`` [s] are stale, and the clock it runs on (a
        :class:`~nldamp.clock.LockstepClock`). Close its partner robot, rig or simulator with
        :meth:`~_Contract.add_cleanup`; the sensor is closed for you."""
        raise NotImplementedError(f"{type(self).__name__}.make_sensor(max_age): open the backend's sensor")

    def make_biased_sensor(self) -> tuple[ForceSensor, Clock, ArrayLike]:
        """Hook: a fresh sensor whose every sample carries a known constant bias, at rest and out of contact with
        the tool of :attr:`chain_params` at :attr:`rest_orientation`; its clock; that bias (6,) [N, N m], sensor
        frame. Raise :class:`unittest.SkipTest` if the device cannot be given one."""
        raise NotImplementedError(f"{type(self).__name__}.make_biased_sensor(): a sensor with a known bias")

    def _sensor(self, max_age: float = math.inf) -> tuple[ForceSensor, Clock]:
        sensor, clock = self.make_sensor(max_age)
        self.add_cleanup(sensor.close)
        return sensor, clock

    def _biased(self) -> tuple[ForceSensor, Clock, Vec]:
        sensor, clock, bias = self.make_biased_sensor()
        self.add_cleanup(sensor.close)
        return sensor, clock, np.broadcast_to(np.asarray(bias, dtype=float), (6,))

    def _samples(self, sensor: ForceSensor, clock: Clock, n: int) -> list[Wrench]:
        """``n`` new samples, one per period; lost ones are skipped within reason, as the loop's tare does."""
        got: list[Wrench] = []
        for _ in range(10 * n):
            if len(got) == n:
                break
            self.advance(clock)
            w = sensor.read()
            if w is not None:
                got.append(w)
        _check(len(got) == n, f"a working sensor gives a sample most periods: {len(got)} in {10 * n} periods")
        return got

    def _chain_bias(self, samples: list[Wrench]) -> Vec:
        """The bias the F/T chain's tare finds in ``samples`` taken at rest."""
        chain = WrenchChain(self.chain_params, PassThrough(len(self.chain_params.components)))
        R: Mat = np.asarray(self.rest_orientation, dtype=float)
        return chain.tare(samples, R, np.zeros(3))

    def test_reads_six_finite_values(self) -> None:
        sensor, clock = self._sensor()
        with sensor:
            self.advance(clock)
            w = _present(sensor.read(), "a period after opening, read() gives a sample")
            _check(np.shape(w.values) == (6,) and bool(np.all(np.isfinite(w.values))),
                   f"a sample is 6 finite values, got {w.values!r}")

    def test_no_new_sample_reads_none_not_zero(self) -> None:
        sensor, clock = self._sensor()
        with sensor:
            self.advance(clock)
            _present(sensor.read(), "a period after opening, read() gives a sample")
            again = sensor.read()
            _check(again is None, f"a second read() at the same instant gives None (nothing new), got {again!r}")

    def test_new_samples_as_time_passes(self) -> None:
        sensor, clock = self._sensor()
        with sensor:
            seqs = []
            for _ in range(3):
                self.advance(clock)
                seqs.append(_present(sensor.read(), f"a new sample comes every period ({self.period:g} s)").seq)
            _check(seqs == sorted(set(seqs)), f"samples of successive periods have increasing seq, got {seqs}")

    def test_a_dead_sensor_reads_none_never_its_last_sample(self) -> None:
        sensor, clock = self._sensor(max_age=5e-3)
        with sensor:
            self.advance(clock)
            _present(sensor.read(), "a period after opening, read() gives a sample")
            self.freeze(sensor)
            for k in range(5):
                self.advance(clock)
                w = sensor.read()  # the loop counts a None as missing: a fault after 3
                _check(w is None, f"a dead link reads None, never its last sample or zeros: period {k + 1} gave {w!r}")

    def test_close_is_idempotent_and_final(self) -> None:
        sensor, _ = self._sensor()
        sensor.close()
        sensor.close()
        _check(sensor.closed, "close() twice leaves the sensor closed")
        with _raises(BackendError, "after close", "read() after close() raises BackendError saying so"):
            sensor.read()

    def test_the_chain_tare_removes_a_known_bias(self) -> None:
        sensor, clock, bias = self._biased()
        with sensor:
            found = self._chain_bias(self._samples(sensor, clock, self.tare_samples))
            _within(found, bias, self.tare_tolerance, "the F/T chain's tare at rest finds the sensor's known bias "
                                                      "(the samples arrive in the sensor frame, in N and N m)")

    def test_the_device_tare_does_what_the_backend_declares(self) -> None:
        _check(isinstance(self.device_tare, bool), f"{type(self).__name__}.device_tare says whether the sensor tares "
                                                   f"itself (True or False), got {self.device_tare!r}")
        sensor, clock, bias = self._biased()
        with sensor:
            before = self._chain_bias(self._samples(sensor, clock, self.tare_samples))
            _within(before, bias, self.tare_tolerance, "before the device's tare the sensor carries its known bias")
            if not self.device_tare:
                with _raises(BackendError, "tare", "a sensor without a device tare (device_tare = False) refuses "
                                                   "tare() with BackendError naming the chain's tare"):
                    sensor.tare()
                after = self._chain_bias(self._samples(sensor, clock, self.tare_samples))
                _within(after, bias, self.tare_tolerance, "a refused device tare changes nothing: the chain's tare "
                                                          "still finds the known bias")
                return
            try:
                sensor.tare()
            except BackendError as exc:
                raise AssertionError(f"a sensor with a device tare (device_tare = True) zeroes itself: tare() "
                                     f"raised {exc!r}") from exc
            self._samples(sensor, clock, self.tare_settle)
            after = self._chain_bias(self._samples(sensor, clock, self.tare_samples))
            _within(after, np.zeros(6), self.tare_tolerance, "after the device's tare the sensor reads without its "
                                                             "bias (the chain's tare then finds none)")
