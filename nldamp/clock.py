"""Clocks the control loop runs on: wall-clock real time, real time paced by a device's samples,
or lockstep simulated time.

Time is injected everywhere (backends, loop, supervisor), so tests never sleep for real.
"""

from __future__ import annotations

import math
import threading
import time
from typing import Protocol

from nldamp.errors import ConfigError

__all__ = ["Clock", "DeviceClock", "LockstepClock", "RealTimeClock", "SyncClock", "TickedClock"]


class Clock(Protocol):
    """Seconds on one monotonic time line shared by the loop and its backends.

    Implementations: :class:`RealTimeClock`, :class:`LockstepClock`, :class:`DeviceClock` and
    :class:`SyncClock`; a clock paced by a device also has ``grid(t)``, the tick the loop's deadlines
    start from.
    """

    def now(self) -> float: ...

    def sleep_until(self, deadline: float) -> None:
        """Return at (or, in real time, just after) ``deadline``; at once if it has passed."""
        ...


class LockstepClock:
    """Simulated time that jumps straight to each deadline: as fast as possible, deterministic."""

    def __init__(self, start: float = 0.0) -> None:
        self._t = float(start)

    def now(self) -> float:
        return self._t

    def sleep_until(self, deadline: float) -> None:
        self._t = max(self._t, float(deadline))


class SyncClock:
    """Time that moves only when the owner of a time base says so, e.g. simulated devices one
    communication cycle period per SYNC (:meth:`advance`): in a lockstep run across processes the
    devices' heartbeats and timeouts then count SYNC periods, as the master's lockstep clock does,
    whatever the machine's speed. (Without SYNC time stands still: a master that dies is noticed
    only by a real-time run.)"""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        """One step of the time base: ``dt`` [s] later."""
        self.t += dt

    def sleep_until(self, deadline: float) -> None:
        raise ConfigError("SyncClock moves with its time base only (advance): nothing sleeps on it")


class RealTimeClock:
    """Wall-clock seconds since the clock was made (time.perf_counter()), with sleeps that land
    on the deadline: sleep, then spin.

    The OS wakes a sleeping thread late by tens to hundreds of µs, so the clock sleeps until
    ``spin`` seconds before the deadline and busy-waits the rest. docs/benchmarks.md gives 0.3 µs at
    p99 with 150 µs on a quiet day; on this shared VM time.sleep has woken 350 µs late at p99,
    and a bare loop's p99 went from 142 µs (spin 150 µs) to 5 µs (300 µs): hence the default.
    """

    def __init__(self, spin: float = 300e-6) -> None:
        self.spin = spin
        self._epoch = time.perf_counter()

    def now(self) -> float:
        return time.perf_counter() - self._epoch

    def sleep_until(self, deadline: float) -> None:
        end = deadline + self._epoch
        remaining = end - time.perf_counter()
        if remaining > self.spin:
            time.sleep(remaining - self.spin)
        while time.perf_counter() < end:
            pass


class TickedClock(RealTimeClock):
    """Real time with a simulated device's cycle: ticks every ``period`` seconds of its own time line.

    The in-process simulator in real time is sampled and actuated at these ticks, as ``nldamp sim --realtime``
    and a CiA 402 bus are at theirs (:meth:`grid`): the loop's first deadline is the tick at or before its
    start, every later one a tick, each read sees the world at the latest tick and a torque written within
    a period acts from that period's tick — where the lockstep run has it. Without the ticks the world was
    sampled at the read's wall time and actuated at the write's (the wake-up and the compute after the
    deadline, 0.1–0.2 periods, a phase lag the lockstep run does not have), from a start off the plant's
    step grid: settling came 11 ms later than in lockstep (docs/architecture.md, "One time origin").
    """

    def __init__(self, period: float, spin: float = 300e-6) -> None:
        if not period > 0:
            raise ConfigError(f"a tick period must be > 0 s, got {period!r}")
        super().__init__(spin)
        self.period = float(period)

    def grid(self, t: float) -> float:
        """The tick the loop's deadlines start from: the first at or after ``t``, which its first cycle sleeps to."""
        return math.ceil(t / self.period - 1e-6) * self.period

    def device_time(self, t: float) -> float:
        """Where the device is at time ``t``: its latest tick at or before (a tick within float rounding of ``t``
        is ``t``'s)."""
        return math.floor(t / self.period + 1e-6) * self.period


class DeviceClock:
    """Real time whose ticks are a device's samples: the device is the clock master.

    A robot's own controller box (Franka's FCI) or a SYNC producer sends its state every period
    and takes the torque that answers it at its next tick. The backend calls :meth:`tick` with
    the device time of every sample it receives; :meth:`now` is the latest tick's time plus the
    wall time since it arrived (never going back), :meth:`sleep_until` returns once a sample at
    or after the deadline has arrived, and :meth:`grid` puts the loop's deadlines on the ticks.
    If no sample comes, :meth:`sleep_until` gives up ``patience`` seconds after the deadline and
    the loop's staleness checks see the silence.
    """

    def __init__(self, patience: float = 3e-3) -> None:
        self.patience = patience
        # a plain lock, taken directly by now() and grid() (a few times a cycle, on the path from a state's arrival
        # to the torque answering it): Condition's own default is an RLock behind Python-level __enter__/__exit__
        self._lock = threading.Lock()
        self._cond = threading.Condition(self._lock)
        self._tick = -math.inf  #: device time of the latest sample [s]
        self._wall = time.perf_counter()  #: when it arrived
        self._last = -math.inf  #: the latest time now() returned

    def tick(self, t: float) -> None:
        with self._cond:
            if t > self._tick:
                self._tick, self._wall = t, time.perf_counter()
                self._cond.notify_all()

    def now(self) -> float:
        with self._lock:
            t = max(self._last, self._tick + (time.perf_counter() - self._wall))
            self._last = t
            return t

    def grid(self, t: float) -> float:
        """The tick time the loop's deadline grid starts from: the latest tick at or before ``t``."""
        with self._lock:
            return min(t, self._tick)

    def sleep_until(self, deadline: float) -> None:
        give_up = time.perf_counter() + max(0.0, deadline - self.now()) + self.patience
        with self._cond:
            while self._tick < deadline - _TICK_TOLERANCE:
                left = give_up - time.perf_counter()
                if left <= 0:
                    return
                self._cond.wait(left)


_TICK_TOLERANCE = 1e-6  #: a tick this close before the deadline is the deadline's (float rounding)
