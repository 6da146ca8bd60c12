"""The Robot and ForceSensor interfaces every backend implements.

The base classes own the invariants — lifecycle, shapes, finiteness, staleness — and a backend
fills a narrow hook (``_read``, ``_write``, ``_enable``, ``_disable``, ``_close``), as python-can's
``BusABC.recv`` does timeouts and filtering around a backend's ``_recv_internal``.

Lifecycle: created (disabled) → :meth:`Robot.enable` → enabled → :meth:`Robot.disable` → disabled
→ … → :meth:`Robot.close` → closed. Every transition is idempotent; ``close`` disables first; a closed
device refuses everything but ``close``.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections import OrderedDict, deque
from types import TracebackType
from typing import Self

import numpy as np
from numpy.typing import ArrayLike

from nldamp._jit import jit
from nldamp.clock import Clock
from nldamp.errors import BackendError, ConfigError, SensorFault, StaleData
from nldamp.model.base import Vec
from nldamp.types import JointState, Wrench


def _finite_vector(v: ArrayLike, n: int) -> bool:
    """Whether v is n finite numbers: every device read and write asks it, so a float array in one compiled
    call (a numpy reduction costs ten times that), anything else through numpy."""
    if type(v) is np.ndarray and v.dtype == np.float64 and v.ndim == 1 and v.flags.c_contiguous \
            and v.flags.writeable:  # the one signature the kernel is compiled for (another would compile now)
        return v.shape[0] == n and _all_finite(v)
    return np.shape(v) == (n,) and bool(np.all(np.isfinite(v)))


@jit
def _all_finite(v: Vec) -> bool:
    for x in v:  # noqa: SIM110 (numba compiles the loop; not a generator)
        if not math.isfinite(x):
            return False
    return True


class _Device:
    """Lifecycle and staleness shared by robots and sensors."""

    def __init__(self, clock: Clock, max_age: float) -> None:
        if not max_age > 0:
            raise ConfigError(f"max_age must be > 0 s, got {max_age!r}")
        self.clock = clock
        self.max_age = float(max_age)
        self._closed = False
        self._last_seq: int | None = None

    @property
    def closed(self) -> bool:
        return self._closed

    def _check_open(self, what: str) -> None:
        if self._closed:
            raise BackendError(f"{type(self).__name__}.{what}() after close()")

    def _check_fresh(self, stamp: float, seq: int, what: str) -> None:
        if self._last_seq is not None and seq < self._last_seq:
            raise BackendError(f"{what} sequence went backwards ({self._last_seq} → {seq})")
        self._last_seq = seq
        age = self.clock.now() - stamp
        if age > self.max_age:
            raise StaleData(f"{what} is {age * 1e3:.1f} ms old (limit {self.max_age * 1e3:.1f} ms)")

    def close(self) -> None:
        """Release the device; safe to call more than once."""
        if self._closed:
            return
        try:
            try:
                self._before_close()
            finally:
                self._close()  # released even when the disable before it failed (a peer gone)
        finally:
            self._closed = True

    def _before_close(self) -> None:
        """What must happen before the hook closes the device (a robot disables)."""

    def _close(self) -> None:
        """Hook: release the device."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


#: the longest delay [periods] a measurement is taken for: a command older than that is no delay but a loss
MAX_DELAY = 4
#: commands remembered for matching a device's report to what was sent (a few periods of delay are plenty)
SENT_KEPT = 16
#: the commands to start acting whose delays the prediction's horizon is the smallest of (CommandTiming.horizon)
DELAY_WINDOW = 8


class CommandTiming:
    """Which command acts when, from a device that says so: the delay of each, and the commands that missed their tick.

    A backend whose device reports the command acting over a period (a state stamped with it, a drive's torque
    feedback) keeps one: :meth:`sent` for each command — its write number, the tick of the state it answers and the
    device's tag for it —, :meth:`report` for each tick the device tells of. A command is due ``nominal`` ticks after
    the state it answers; one that is not acting by then (an older one still is) missed its tick: counted in
    ``late``, and ``streak`` counts such commands in a row. ``delay`` is the measured delay of the latest command to
    start acting (ticks from its state to its first period); ``horizon``, the one the loop predicts over, is the
    smallest of the last :data:`DELAY_WINDOW` such delays: the delay the device keeps when a command is on time.
    A late command is no sign that the next one will be late: predicting each over the delay of the latest (one
    period or two, as lateness comes and goes) made the horizon jump and the loop go unstable with a third of the
    commands late at random (a velocity-limit trip in the free approach), while a delay that stays — every command
    late — is the horizon after :data:`DELAY_WINDOW` commands (tests/integration/test_late_commands.py).
    """

    def __init__(self, nominal: int) -> None:
        self.nominal = nominal
        self.delay = nominal  #: [periods] measured: of the latest command to start acting
        self.horizon = nominal  #: [periods] the loop predicts over: the smallest of the latest delays
        self._delays: deque[int] = deque(maxlen=DELAY_WINDOW)
        self.late = 0  #: commands that missed their tick
        self.streak = 0  #: of which in a row, up to the latest due
        self.tick = -1  #: the latest tick reported
        self.acting = 0  #: the write number acting from that tick (0: none of ours, the holding torque)
        self.current = False  #: that tick is the latest state's (the device tells of the period now beginning)
        self._newest = 0  #: the newest write seen acting
        self._sent: OrderedDict[int, tuple[int, int]] = OrderedDict()  #: tag → (write number, tick answered)

    def sent(self, write: int, tick: int, tag: int) -> None:
        self._sent[tag] = (write, tick)
        while len(self._sent) > SENT_KEPT:
            self._sent.popitem(last=False)

    def write_of(self, tag: int) -> int | None:
        """The write number of the command the device knows as ``tag`` (None: not one of the commands kept)."""
        got = self._sent.get(tag)
        return None if got is None else got[0]

    def report(self, tick: int, tag: int | None, current: bool = True) -> None:
        """The device says command ``tag`` acts over the period from ``tick`` on (a tag not sent, e.g. 0: none of
        ours, the holding torque; None: it cannot tell, nothing is learnt). ``current``: the tick is the latest
        state's (else an earlier one's: a drive's feedback tells of the period that just ended)."""
        if tag is None or tick <= self.tick:
            return  # nothing known, or told already (a second read of the same state)
        self.tick, self.current = tick, current
        got = self._sent.get(tag)
        write = 0 if got is None else got[0]
        if got is not None and write > self._newest:
            self._newest = write
            if 0 < tick - got[1] <= MAX_DELAY:
                self.delay = tick - got[1]  # a command starts acting: its delay
                self._delays.append(self.delay)
                self.horizon = min(self._delays)
        self.acting = write
        # the newest command due by this tick: a cycle the loop skipped (no command answering its state) leaves
        # the one before it due, which is no late command
        due = next((w for w, answered in reversed(self._sent.values()) if answered <= tick - self.nominal), None)
        if due is None:
            return  # no command due yet (the holding torque until the first)
        if write < due:
            self.late += 1
            self.streak += 1
        else:
            self.streak = 0


class Robot(_Device, ABC):
    """An arm of ``n_joints`` torque-controlled joints.

    ``actuation_delay``: whole control periods between a :meth:`write` and the period over which
    that torque acts, beyond the zero-order hold (0: it acts from the write on; 1: a CiA 402 CST
    drive, which applies an RPDO at the next SYNC). The loop predicts the state that far ahead —
    as far as :meth:`actuation` says, with the acceleration of the writes that act on the way.
    ``timing``: the device's account of which write acts when, where it gives one (:class:`CommandTiming`).
    """

    actuation_delay: int = 0
    timing: CommandTiming | None = None

    def __init__(self, n_joints: int, clock: Clock, max_age: float = math.inf) -> None:
        super().__init__(clock, max_age)
        if n_joints < 1:
            raise ConfigError(f"n_joints must be ≥ 1, got {n_joints}")
        self._n = int(n_joints)
        self._enabled = False
        self.writes = 0  #: torques written so far: the write number of the latest

    @property
    def n_joints(self) -> int:
        return self._n

    @property
    def enabled(self) -> bool:
        return self._enabled

    def read(self) -> JointState:
        """The latest joint state; raises StaleData if it is older than ``max_age``."""
        self._check_open("read")
        state = self._read()
        n = self._n
        for name, v in (("q", state.q), ("qd", state.qd)):
            if not _finite_vector(v, n):
                raise BackendError(f"joint {name} must be {n} finite values, got {v!r}")
        if state.tau_measured is not None and np.shape(state.tau_measured) != (n,):
            raise BackendError(f"measured torque must have {n} values, got {state.tau_measured!r}")
        self._check_fresh(state.stamp, state.seq, "joint state")
        return state

    def write(self, tau: ArrayLike) -> None:
        """Command joint torques [N m], held until the next write."""
        self._check_open("write")
        if not self._enabled:
            raise BackendError("torque written while the robot is disabled: call enable() first")
        t = np.asarray(tau, dtype=float)
        if not _finite_vector(t, self._n):
            raise ConfigError(f"torque must be {self._n} finite values [N m], got {tau!r}")
        self.writes += 1  # before the hook: a backend tags the command with its number
        self._write(t)

    def actuation(self) -> tuple[int, int]:
        """(d, w): the periods from the latest state read to the one at which the next write acts, and the write
        whose torque acts over the period from that state on (0: none, the holding torque; writes w, w + 1, …
        then act in turn). Where the device says it (``timing``), measured (d its ``horizon``); else
        ``actuation_delay`` and the write that many writes back."""
        timing = self.timing
        if timing is None:
            d = self.actuation_delay
            return d, self.writes - d + 1
        d = timing.horizon
        if timing.current:
            return d, timing.acting
        return d, self.writes - d + 1  # told of an earlier period only: the writes are taken to act as measured

    def enable(self, hold: ArrayLike | None = None) -> None:
        """Power the joints (drives to operation enabled) holding the torques ``hold`` [N m]
        (default zero; the loop passes gravity compensation so that releasing the brakes does not
        drop the arm) until the first :meth:`write`; idempotent."""
        self._check_open("enable")
        if not self._enabled:
            h = np.zeros(self._n) if hold is None else np.asarray(hold, dtype=float)
            if h.shape != (self._n,) or not np.all(np.isfinite(h)):
                raise ConfigError(f"holding torque must be {self._n} finite values [N m], got {hold!r}")
            self._enable(h)
            self._enabled = True

    def disable(self) -> None:
        """Safe state: torque off, brakes on; idempotent, also after a failure."""
        if self._enabled and not self._closed:
            self._enabled = False
            self._disable()

    def _before_close(self) -> None:
        self.disable()

    @abstractmethod
    def _read(self) -> JointState: ...

    @abstractmethod
    def _write(self, tau: Vec) -> None: ...

    @abstractmethod
    def _enable(self, hold: Vec) -> None: ...

    @abstractmethod
    def _disable(self) -> None: ...


class ForceSensor(_Device, ABC):
    """A 6-axis force/torque sensor; values in its own frame."""

    def read(self) -> Wrench | None:
        """A new sample, or None when the sensor has produced nothing new since the last read.

        Raises SensorFault for a sample that is not 6 finite numbers, StaleData for one older
        than ``max_age``. A missing sample is never returned as zeros.
        """
        self._check_open("read")
        w = self._read()
        if w is None:
            return None
        if not _finite_vector(w.values, 6):
            raise SensorFault(f"F/T sample must be 6 finite values, got {w.values!r}")
        if self._last_seq is not None and w.seq == self._last_seq:
            return None
        self._check_fresh(w.stamp, w.seq, "F/T sample")
        return w

    def tare(self) -> None:
        """Zero the sensor in the device, where it can (the host-side bias is the F/T chain's)."""
        self._check_open("tare")
        self._tare()

    @abstractmethod
    def _read(self) -> Wrench | None: ...

    def _tare(self) -> None:
        raise BackendError(f"{type(self).__name__} cannot tare itself: use the F/T chain's tare()")
