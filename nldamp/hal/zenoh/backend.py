"""The Zenoh backend: a robot and a sensor served by a simulator process (``nldamp sim``).

``ZenohBackend.open(clock=…, connect="tcp/127.0.0.1:7447", robot="arm", n_joints=3,
realtime=False)`` → (ZenohRobot, ZenohForceSensor) over one :class:`ZenohLink`.

Before anything else, :meth:`ZenohBackend.open` asks who answers for the robot (a PROBE, to every
queryable): exactly one simulator must, and no other controller may hold the arm's lease (the
simulator's, taken at ENABLE, :mod:`nldamp.sim.zenoh_sim`); else it refuses to start, having moved
nothing. Every Step carries this controller's lease id, random per connection.

Lockstep: each :meth:`ZenohRobot.read` is one Step request (:mod:`.wire`) carrying the torque
written since the last one and the loop's time; the reply is the state there, which the sensor's
next read returns too. A request without a reply — none, or Zenoh's own ``Timeout`` error reply
after ``timeout`` — is a lost peer if the simulator's token goes within ``timeout``
(:class:`~nldamp.errors.PeerLost`); else the last state stays, which the staleness check then
catches, its message saying that the request got no reply. An error reply from a queryable, or more
than one reply, is a BackendError naming it.

Real time (``realtime=True``, against ``nldamp sim --realtime``): the simulator is the clock
master. Its published States tick a :class:`~nldamp.clock.DeviceClock` (``robot.clock``,
which the loop must run on: ``clock=`` is not taken), reads return the latest one, each write puts
one torque command stamped with the time of the state it answers, which the simulator applies at its
next tick: ``actuation_delay`` is one period, as with CiA 402 drives on CAN. Each state says which
command acts from its tick on: given ``period=`` (the tick), the robot measures the delay of each
command and counts those that missed their tick (``robot.timing``), and the loop predicts over the
delay measured, with the commands that do act (a late one is overtaken by the next, or acts a period late).
A simulator that stops publishing goes stale; the stale read
first gives its token ``GRACE`` to say whether it is gone (a killed process's token goes when its
sockets close, after its states stopped). A state saying the lease has ended is a BackendError.

In both modes the simulator's liveliness token is watched: once it is gone every read raises
:class:`~nldamp.errors.PeerLost` (the loop's PEER_LOST safe stop).
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from typing import Any

import numpy as np
import zenoh

from nldamp.clock import Clock, DeviceClock
from nldamp.errors import BackendError, ConfigError, PeerLost, StaleData
from nldamp.hal.base import CommandTiming, ForceSensor, Robot
from nldamp.hal.registry import check_options
from nldamp.hal.zenoh.session import DEFAULT_ENDPOINT, open_session
from nldamp.hal.zenoh.wire import (
    Op,
    State,
    Step,
    ZenohError,
    alive_key,
    decode_state,
    next_seq,
    realtime_publisher,
    state_key,
    step_key,
    torque_key,
)
from nldamp.model.base import Vec
from nldamp.types import JointState, Wrench

#: [s] real time: how long a stale read waits for the simulator's token to tell a dead simulator (PEER_LOST) from a
#: silent one (JOINT_STALE): a killed process's token goes when its sockets close, 8.5–17 ms after SIGKILL here
#: (docs/zenoh.md), after its last state; the arm's last torque stays that long, well within hold_after (100 ms)
GRACE = 0.05
#: Zenoh 1.x's own error reply to a query that got no final reply within its timeout (no replier sends it)
TIMEOUT_REPLY = b"Timeout"


class ZenohLink:
    """The request/reply path to one simulated robot, shared by its robot and sensor."""

    def __init__(self, session: zenoh.Session, robot: str, n_joints: int, clock: Clock, timeout: float,
                 own_session: bool = False, realtime: bool = False) -> None:
        self.session, self.robot, self.n, self.clock = session, robot, n_joints, clock
        self.own_session = own_session
        self.timeout = timeout
        self.lease = secrets.randbits(64) or 1  #: this controller's id in every Step (0 is none)
        # every queryable of the key, every reply: two simulators answering must be seen, not consolidated away
        self._querier = session.declare_querier(step_key(robot), target=zenoh.QueryTarget.ALL,
                                                consolidation=zenoh.ConsolidationMode.NONE, timeout=timeout)
        self._alive = threading.Event()
        self._lost = threading.Event()
        self._gone = False
        self._liveliness = session.liveliness().declare_subscriber(alive_key(robot), self._on_alive, history=True)
        self.seq = 0
        self.state: State | None = None
        self.pending = np.full(n_joints, np.nan)  #: torque written since the last request
        self.timeouts = 0
        self.silence = ""  #: lockstep: why the latest request got no reply ("": it got one)
        self.enabled_at: float | None = None  #: real time: time of the state our ENABLE answered (None: disabled)
        self.users = 0  #: the robot and the sensor: closed when both are
        self.realtime = realtime
        self.latest: State | None = None  #: real time: the latest state published
        self.answered: State | None = None  #: real time: the state the robot's latest read returned
        self.received = self.malformed = 0
        if realtime:
            self._states = session.declare_subscriber(state_key(robot), self._on_state)
            self._torque = realtime_publisher(session, torque_key(robot))

    def _check_joints(self, state: State) -> State:
        if state.q.shape != (self.n,):
            raise ZenohError(f"the simulator has {state.q.shape[0]} joints, this robot {self.n}")
        return state

    def _check_alive(self) -> None:
        if self._gone:
            raise PeerLost(f"the simulator of robot {self.robot!r} is gone (its liveliness token was withdrawn)")

    def _on_state(self, sample: zenoh.Sample) -> None:
        try:
            state = self._check_joints(decode_state(sample.payload.to_bytes()))
        except ZenohError:
            self.malformed += 1
            return
        self.received += 1
        if isinstance(self.clock, DeviceClock):
            self.clock.tick(state.t)  # before the state is seen: its time is the clock's
        self.latest = state  # one reference swap: the loop's thread reads it whole

    def wait_state(self, timeout: float) -> None:
        end = time.monotonic() + timeout
        while self.latest is None:
            if time.monotonic() > end:
                raise BackendError(f"no state from the simulator of robot {self.robot!r} on {state_key(self.robot)} "
                                   f"within {timeout:g} s: is it running in real time (`nldamp sim --realtime`)?")
            time.sleep(0.005)

    def put_torque(self, tau: Vec) -> float:
        """One torque command, stamped with the time of the state it answers — the one the robot's latest read
        returned, not one that came since (the simulator applies it a period after its stamp); that time."""
        self._check_alive()
        self.seq = next_seq(self.seq)
        state = self.answered or self.latest
        answered = self.clock.now() if state is None else state.t
        self._torque.put(Step(Op.STEP, self.seq, answered, tau, self.lease).encode())
        return answered

    def latest_state(self) -> State:
        self._check_alive()
        if self.latest is None:
            raise BackendError("no state from the simulator yet")
        latest = self.latest
        if latest.holding:
            raise BackendError(f"the simulator of robot {self.robot!r} holds its safe torque: it had no torque "
                               f"command for too long and takes none until enabled again")
        if self.enabled_at is not None and latest.t > self.enabled_at and not latest.leased:
            raise BackendError(f"the simulator of robot {self.robot!r} ended this controller's lease (no command "
                               f"for its lease time, or a plant that would have diverged): the arm is braked")
        return latest

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._alive.set()
            self._lost.clear()
            self._gone = False
        else:
            self._gone = True
            self._lost.set()

    def why_silent(self) -> str:
        """Why the simulator has said nothing new, for a stale read's message ("": no reason known)."""
        if self.realtime and self.latest is not None:
            return (f"no state on {state_key(self.robot)} since t = {self.latest.t:.6f} s, and the simulator's "
                    f"liveliness token is still there (a hung simulator, or a broken link)")
        return self.silence

    def gone_within(self, seconds: float) -> bool:
        """Whether the simulator's token is withdrawn, or is within ``seconds``."""
        return self._gone or self._lost.wait(seconds)

    def wait_alive(self, timeout: float) -> None:
        if not self._alive.wait(timeout):
            raise BackendError(f"no simulator for robot {self.robot!r} within {timeout:g} s: is `nldamp sim` "
                               f"running and reachable?")

    def request(self, op: Op, tau: Vec | None = None) -> State | None:
        """One Step; the reply's state, or None if none came (the simulator's token still there)."""
        self._check_alive()
        self.seq = next_seq(self.seq)
        torque = self.pending if tau is None else tau
        payload = Step(op, self.seq, self.clock.now(), np.asarray(torque, dtype=float), self.lease).encode()
        self.pending = np.full(self.n, np.nan)
        answer, timed_out = self._ask(payload)
        if answer is None:
            self._no_reply(timed_out)
            return None
        state = self._check_joints(decode_state(answer))
        if state.seq != self.seq:
            raise ZenohError(f"reply to request {state.seq}, expected {self.seq}")
        self.state, self.silence = state, ""
        return state

    def _ask(self, payload: bytes) -> tuple[bytes | None, bool]:
        """The one simulator's answer to ``payload`` (None: no answer), and whether Zenoh said Timeout."""
        answers: list[bytes] = []
        errors: list[str] = []
        timed_out = False
        for reply in self._querier.get(payload=payload):
            if reply.ok is not None:
                answers.append(reply.ok.payload.to_bytes())
                continue
            err = reply.err
            text = b"" if err is None else err.payload.to_bytes()
            if text == TIMEOUT_REPLY:
                timed_out = True
            else:
                errors.append(text.decode(errors="replace"))
        if len(answers) + len(errors) > 1:
            raise BackendError(f"{len(answers) + len(errors)} simulators answer for robot {self.robot!r} on "
                               f"{step_key(self.robot)}: one robot id, one simulator (stop the others)")
        if errors:
            raise BackendError(f"the simulator of robot {self.robot!r} replied with an error: {errors[0]}")
        return (answers[0] if answers else None), timed_out

    def _no_reply(self, timed_out: bool) -> None:
        """A request without a reply: a gone simulator (its token withdrawn) is PeerLost, a silent one says why."""
        self.timeouts += 1
        why = (f"no reply within {self.timeout:g} s (Zenoh's Timeout)" if timed_out
               else "no reply (no route to its queryable, or it answered nothing)")
        # a killed process's token goes with its connection, as its queryable's route does: after a Timeout it
        # is long gone, after no route at all it may take a moment
        if self.gone_within(0.05 if timed_out else self.timeout):
            raise PeerLost(f"the simulator of robot {self.robot!r} is gone: request {self.seq} got {why}, and its "
                           f"liveliness token was withdrawn")
        self.silence = f"request {self.seq} got {why}, and the simulator's liveliness token is still there (hung?)"

    def probe(self, timeout: float) -> State:
        """Who answers for this robot, before anything moves: exactly one simulator, its arm free of any lease."""
        end = time.monotonic() + timeout
        while True:  # the queryable's route may reach this session after the token did
            self.seq = next_seq(self.seq)
            # (its time is not read: a real-time controller's clock has no tick yet)
            payload = Step(Op.PROBE, self.seq, 0.0, np.full(self.n, np.nan), self.lease).encode()
            answer, _ = self._ask(payload)
            if answer is not None:
                break
            if time.monotonic() > end:
                raise BackendError(f"the simulator of robot {self.robot!r} is alive but answered no request on "
                                   f"{step_key(self.robot)} within {timeout:g} s")
            time.sleep(0.05)
        state = self._check_joints(decode_state(answer))
        if state.leased:
            raise BackendError(f"robot {self.robot!r} is held by another controller (the lease it took at its "
                               f"enable lasts until its disable, or until its commands stop): not starting")
        return state

    def close(self) -> None:
        if self.realtime:
            self._states.undeclare()  # type: ignore[no-untyped-call]
            self._torque.undeclare()  # type: ignore[no-untyped-call]
        self._liveliness.undeclare()  # type: ignore[no-untyped-call]
        self._querier.undeclare()  # type: ignore[no-untyped-call]
        if self.own_session:
            self.session.close()  # type: ignore[no-untyped-call]


class ZenohRobot(Robot):
    """``period`` [s] (real time): the simulator's tick, from which each command's delay is measured (``timing``:
    every state says which command acts from its tick on); None: not measured, one period assumed."""

    def __init__(self, link: ZenohLink, clock: Clock, max_age: float, period: float | None = None) -> None:
        super().__init__(link.n, clock, max_age)
        self.link = link
        self.actuation_delay = 1 if link.realtime else 0
        self.period = period
        if link.realtime and period is not None:
            self.timing = CommandTiming(self.actuation_delay)

    def _tick(self, t: float) -> int:
        assert self.period is not None
        return math.floor(t / self.period + 1e-6)  # as the simulator counts its ticks

    def read(self) -> JointState:
        """As :meth:`Robot.read`; a stale state names why (a dead simulator is PeerLost: see the module)."""
        try:
            return super().read()
        except StaleData as exc:
            link = self.link
            if link.realtime and link.gone_within(GRACE):
                raise PeerLost(f"the simulator of robot {link.robot!r} is gone (its liveliness token was "
                               f"withdrawn): {exc}") from None
            why = link.why_silent()
            if not why:
                raise
            raise StaleData(f"{exc}: {why}") from None

    def _read(self) -> JointState:
        if self.link.realtime:
            now = self.link.latest_state()
            self.link.answered = now
            if self.timing is not None:
                self.timing.report(self._tick(now.t), now.seq)
            return JointState(now.q, now.qd, now.t, now.joint_seq)
        got = self.link.request(Op.STEP) or self.link.state
        if got is None:
            raise BackendError(f"no state from the simulator yet: {self.link.silence}")
        return JointState(got.q, got.qd, got.t, got.joint_seq)

    def _write(self, tau: Vec) -> None:
        if self.link.realtime:
            answered = self.link.put_torque(tau)
            if self.timing is not None:
                self.timing.sent(self.writes, self._tick(answered), self.link.seq)
        else:
            self.link.pending = tau.copy()  # goes with the next request, applied from the world's time now

    def _enable(self, hold: Vec) -> None:
        state = self.link.request(Op.ENABLE, hold)
        if state is None:
            raise BackendError(f"the simulator did not answer the enable request: {self.link.silence}")
        self.link.enabled_at = state.t

    def _disable(self) -> None:
        self.link.enabled_at = None
        if self.link.request(Op.DISABLE, np.full(self.link.n, np.nan)) is None:
            raise BackendError(f"the simulator did not answer the disable request: {self.link.silence}")

    def _close(self) -> None:
        _release(self.link)


class ZenohForceSensor(ForceSensor):
    def __init__(self, link: ZenohLink, clock: Clock, max_age: float) -> None:
        super().__init__(clock, max_age)
        self.link = link
        self._taken = -1  #: the request whose sample was returned last

    def _read(self) -> Wrench | None:
        link = self.link
        if link.realtime:
            now = link.latest_state()
            return None if now.wrench is None else Wrench(now.wrench, now.t, now.sensor_seq)
        if (link.state is None or self._taken == link.state.seq) and link.request(Op.STEP) is None:
            return None
        state = link.state
        assert state is not None
        self._taken = state.seq
        if state.wrench is None:
            return None
        return Wrench(state.wrench, state.t, state.sensor_seq)

    def _tare(self) -> None:
        self.link.request(Op.TARE, np.full(self.link.n, np.nan))

    def _close(self) -> None:
        _release(self.link)


def _release(link: ZenohLink) -> None:
    link.users -= 1
    if link.users <= 0:
        link.close()


class ZenohBackend:
    """``open(clock=…, connect=DEFAULT_ENDPOINT, robot="arm", n_joints=3, timeout=1.0, max_age=…,
    zenoh_config=None, session=None, realtime=False, period=None)`` → (ZenohRobot, ZenohForceSensor); ``period``:
    the simulator's tick in real time, for the delay of each command (:class:`ZenohRobot`); ``session`` hands in an
    open Zenoh session the caller owns (tests), else one is opened (loopback only unless a Zenoh
    config file is given)."""

    @classmethod
    def open(cls, **options: Any) -> tuple[ZenohRobot, ZenohForceSensor]:
        known = {"clock", "connect", "robot", "n_joints", "timeout", "max_age", "zenoh_config", "session",
                 "realtime", "period"}
        check_options("Zenoh", options, known)
        clock = options.get("clock")
        realtime = bool(options.get("realtime", False))
        if realtime:
            if clock is not None:
                raise ConfigError("the zenoh backend in real time runs on the simulator's ticks (robot.clock): "
                                  "do not pass clock=")
            clock = DeviceClock()
        elif clock is None:
            raise ConfigError("the zenoh backend needs clock= (or realtime=True)")
        n = int(options.get("n_joints", 3))
        timeout = float(options.get("timeout", 1.0))
        if not timeout > 0:
            raise ConfigError(f"timeout must be > 0 s, got {timeout!r}")
        period = options.get("period")
        if period is not None and not (isinstance(period, int | float) and math.isfinite(period) and period > 0):
            raise ConfigError(f"period must be > 0 s (the simulator's tick), got {period!r}")
        period = None if period is None else float(period)
        given = options.get("session")
        own = given is None
        config_file = options.get("zenoh_config")  # its own endpoints, unless connect= is given too
        session: zenoh.Session = given if given is not None else open_session(
            connect=options.get("connect") or (None if config_file else DEFAULT_ENDPOINT), config_file=config_file)
        link = ZenohLink(session, str(options.get("robot", "arm")), n, clock, timeout, own_session=own,
                         realtime=realtime)
        try:
            link.wait_alive(max(timeout, 2.0))
            link.probe(max(timeout, 2.0))
            if link.realtime:
                link.wait_state(max(timeout, 2.0))
        except BaseException:
            link.close()
            raise
        link.users = 2
        max_age = float(options.get("max_age", math.inf))
        return (ZenohRobot(link, clock, max_age, period),
                ZenohForceSensor(link, clock, max_age))
