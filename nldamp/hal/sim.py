"""The in-process backend: a robot and a sensor over one simulated world, on the loop's clock.

The world (``nldamp.sim.world.SimWorld``) is handed in; this module does not import the
simulator. Whenever a device is read, the world first catches up with the clock: in lockstep it
advances exactly one control period per cycle, so a run through the loop reproduces
``nldamp simulate --rate`` sample for sample; in real time it advances by the wall time passed — on a clock
with ticks (:class:`~nldamp.clock.TickedClock`) to the latest tick, a device sampled and actuated
once a period, so that a real-time run reproduces the lockstep one in the plant's time.
Disabling the robot engages the simulated brakes.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Callable
from typing import Any, Protocol

from nldamp._validate import whole
from nldamp.clock import Clock
from nldamp.errors import ConfigError
from nldamp.hal.base import CommandTiming, ForceSensor, Robot
from nldamp.model.base import Vec
from nldamp.types import JointState, Wrench


class SimulatedWorld(Protocol):
    n_joints: int

    def advance_to(self, t: float) -> None: ...

    def set_torque(self, tau: Vec) -> None: ...

    def brake(self, on: bool) -> None: ...

    def joint_state(self) -> tuple[Vec, Vec, float, int]:
        """(q, q̇, time of the sample, sequence number)."""
        ...

    def sensor_sample(self) -> tuple[Vec | None, float, int]:
        """(6-D sensor-frame wrench or None if the sample was lost, time, sequence number)."""
        ...

    def tare_sensor(self) -> None: ...


def device_now(clock: Clock) -> float:
    """The time the world is brought to at a device access: the clock's, or its latest tick if it ticks."""
    at: Callable[[float], float] | None = getattr(clock, "device_time", None)
    return clock.now() if at is None else at(clock.now())


class SimRobot(Robot):
    """``actuation_delay`` > 0 makes the simulated joints act like CiA 402 CST drives: a torque
    written in one cycle acts that many cycles later (the world gets each write's torque that
    many writes on; the hold torque of enable() fills the gap)."""

    def __init__(self, world: SimulatedWorld, clock: Clock, max_age: float = math.inf,
                 actuation_delay: int = 0) -> None:
        super().__init__(world.n_joints, clock, max_age)
        self.world = world
        self.actuation_delay = whole("actuation_delay", actuation_delay)
        self._queue: deque[Vec] = deque()

    def _read(self) -> JointState:
        self.world.advance_to(device_now(self.clock))
        q, qd, t, seq = self.world.joint_state()
        return JointState(q, qd, t, seq)

    # the world integrates lazily: bring it up to now under the old torque or brake state first (on a ticking
    # clock a torque written within the period of the tick just read acts from that tick: the world is still there)
    def _write(self, tau: Vec) -> None:
        self.world.advance_to(device_now(self.clock))
        self._queue.append(tau.copy())
        self.world.set_torque(self._queue.popleft())

    def _enable(self, hold: Vec) -> None:
        self.world.advance_to(device_now(self.clock))
        self.world.set_torque(hold)
        self._queue = deque([hold.copy()] * self.actuation_delay)
        self.world.brake(False)

    def _disable(self) -> None:
        self.world.advance_to(device_now(self.clock))
        self.world.brake(True)


class LateSimRobot(SimRobot):
    """A :class:`SimRobot` whose device delivers the writes numbered in ``late`` one period late (a command that
    missed its tick), and says which write acts over each period, as a stamped device does (``timing``).

    A write answers the state of its cycle and is due ``actuation_delay`` (≥ 1) periods on; a late one arrives a
    period after that. At each read (a tick) the world takes, for the period beginning there, the newest write that
    has arrived: a late write is overtaken by the next one when that one comes in time, and acts a period late
    when it does not. Without late writes it is :class:`SimRobot`'s delay, torque for torque.
    """

    def __init__(self, world: SimulatedWorld, clock: Clock, max_age: float = math.inf, actuation_delay: int = 1,
                 late: frozenset[int] = frozenset()) -> None:
        super().__init__(world, clock, max_age, actuation_delay)
        if self.actuation_delay < 1:
            raise ConfigError(f"a late command needs an actuation delay of ≥ 1 period, got {actuation_delay}")
        self.late = frozenset(late)  #: the write numbers delivered a period late
        self._timing = self.timing = CommandTiming(self.actuation_delay)
        self._ticks = 0  #: states read at distinct times: the tick of the latest
        self._read_at = -math.inf
        self._hold: Vec | None = None
        self._pending: list[tuple[int, int, Vec]] = []  #: (tick it arrives at, write number, torque)
        self._acting = 0

    def _read(self) -> JointState:
        now = self.clock.now()
        self.world.advance_to(now)  # the period that ended, under the torque that acted over it
        if now > self._read_at:  # a tick: a new time (a second read at the same time is the same state)
            self._ticks, self._read_at = self._ticks + 1, now
        tick = self._ticks
        arrived = [p for p in self._pending if p[0] <= tick]
        if arrived:
            _, self._acting, tau = max(arrived, key=lambda p: p[1])
            self._pending = [p for p in self._pending if p[1] > self._acting]
            self.world.set_torque(tau)
        self._timing.report(tick, self._acting)
        q, qd, t, seq = self.world.joint_state()
        return JointState(q, qd, t, seq)

    def _write(self, tau: Vec) -> None:
        w = self.writes
        self._timing.sent(w, self._ticks, w)
        self._pending.append((self._ticks + self.actuation_delay + (w in self.late), w, tau.copy()))

    def _enable(self, hold: Vec) -> None:
        self.world.advance_to(self.clock.now())
        self.world.set_torque(hold)
        self._pending, self._acting = [], 0
        self.world.brake(False)


class SimForceSensor(ForceSensor):
    def __init__(self, world: SimulatedWorld, clock: Clock, max_age: float = math.inf) -> None:
        super().__init__(clock, max_age)
        self.world = world

    def _read(self) -> Wrench | None:
        self.world.advance_to(device_now(self.clock))
        values, t, seq = self.world.sensor_sample()
        return None if values is None else Wrench(values, t, seq)

    def _tare(self) -> None:
        self.world.tare_sensor()


class SimBackend:
    """``open(world=…, clock=…, max_age=…, actuation_delay=0, late=None)`` → (SimRobot, SimForceSensor)
    sharing the world; ``late``: write numbers delivered a period late (a :class:`LateSimRobot`)."""

    @classmethod
    def open(cls, **options: Any) -> tuple[SimRobot, SimForceSensor]:
        missing = {"world", "clock"} - set(options)
        if missing:
            raise ConfigError(f"the sim backend needs {' and '.join(sorted(missing))}: "
                              "SimBackend.open(world=SimWorld(...), clock=...)")
        world, clock = options["world"], options["clock"]
        max_age = options.get("max_age", math.inf)
        delay = options.get("actuation_delay", 0)
        late = options.get("late")
        robot = SimRobot(world, clock, max_age, delay) if late is None else \
            LateSimRobot(world, clock, max_age, delay, frozenset(late))
        return robot, SimForceSensor(world, clock, max_age)
