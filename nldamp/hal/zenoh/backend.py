"""The Zenoh backend: a robot and a sensor served by a simulator process (``nldamp sim``).

``ZenohBackend.open(clock=…, connect="tcp/127.0.0.1:7447", robot="arm", n_joints=3,
realtime=False)`` → (ZenohRobot, ZenohForceSensor) over one :class:`ZenohLink`.

Lockstep: each :meth:`ZenohRobot.read` is one Step request (:mod:`.wire`) carrying the torque
written since the last one and the loop's time; the reply is the state there, which the sensor's
next read returns too. A request without a reply within ``timeout`` leaves the last state, which
the staleness check then catches.

Real time (``realtime=True``, against ``nldamp sim --realtime``): the simulator is the clock
master. Its published States tick a :class:`~nldamp.clock.DeviceClock` (``robot.clock``,
which the loop must run on: ``clock=`` is not taken), reads return the latest one, each write puts
one torque command, which the simulator applies at its next tick: ``actuation_delay`` is one
period, as with CiA 402 drives on CAN. A simulator that stops publishing goes stale.

In both modes the simulator's liveliness token is watched: once it is gone every read raises
:class:`~nldamp.errors.PeerLost` (the loop's PEER_LOST safe stop).
"""

from __future__ import annotations

import math
import threading
import time
from typing import Any

import numpy as np
import zenoh

from nldamp.clock import Clock, DeviceClock
from nldamp.errors import BackendError, ConfigError, PeerLost
from nldamp.hal.base import ForceSensor, Robot
from nldamp.hal.registry import check_options
from nldamp.hal.zenoh.session import DEFAULT_ENDPOINT, open_session
from nldamp.hal.zenoh.wire import (
    Op,
    State,
    Step,
    ZenohError,
    alive_key,
    decode_state,
    realtime_publisher,
    state_key,
    step_key,
    torque_key,
)
from nldamp.model.base import Vec
from nldamp.types import JointState, Wrench


class ZenohLink:
    """The request/reply path to one simulated robot, shared by its robot and sensor."""

    def __init__(self, session: zenoh.Session, robot: str, n_joints: int, clock: Clock, timeout: float,
                 own_session: bool = False, realtime: bool = False) -> None:
        self.session, self.robot, self.n, self.clock = session, robot, n_joints, clock
        self.own_session = own_session
        self._querier = session.declare_querier(step_key(robot), timeout=timeout)
        self._alive = threading.Event()
        self._lost = threading.Event()
        self._gone = False
        self._liveliness = session.liveliness().declare_subscriber(alive_key(robot), self._on_alive, history=True)
        self.seq = 0
        self.state: State | None = None
        self.pending = np.full(n_joints, np.nan)  #: torque written since the last request
        self.timeouts = 0
        self.users = 0  #: the robot and the sensor: closed when both are
        self.realtime = realtime
        self.latest: State | None = None  #: real time: the latest state published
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

    def put_torque(self, tau: Vec) -> None:
        """One torque command, stamped with the time of the state it answers (the latest read)."""
        self._check_alive()
        self.seq += 1
        answered = self.clock.now() if self.latest is None else self.latest.t
        self._torque.put(Step(Op.STEP, self.seq, answered, tau).encode())

    def latest_state(self) -> State:
        self._check_alive()
        if self.latest is None:
            raise BackendError("no state from the simulator yet")
        if self.latest.holding:
            raise BackendError(f"the simulator of robot {self.robot!r} holds its safe torque: it had no torque "
                               f"command for too long and takes none until enabled again")
        return self.latest

    def _on_alive(self, sample: zenoh.Sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            self._alive.set()
            self._lost.clear()
            self._gone = False
        else:
            self._gone = True
            self._lost.set()

    def wait_alive(self, timeout: float) -> None:
        if not self._alive.wait(timeout):
            raise BackendError(f"no simulator for robot {self.robot!r} within {timeout:g} s: is `nldamp sim` "
                               f"running and reachable?")

    def request(self, op: Op, tau: Vec | None = None) -> State | None:
        """One Step; the reply's state, or None if none came within the timeout."""
        self._check_alive()
        self.seq += 1
        torque = self.pending if tau is None else tau
        payload = Step(op, self.seq, self.clock.now(), np.asarray(torque, dtype=float)).encode()
        self.pending = np.full(self.n, np.nan)
        replies = list(self._querier.get(payload=payload))
        if not replies:
            self.timeouts += 1
            # no reply at all: the simulator's route is gone, or it is hung; its token says which
            # (a killed process's token goes with its connection, within milliseconds)
            if self._gone or self._lost.wait(0.05):
                raise PeerLost(f"the simulator of robot {self.robot!r} is gone (no reply, and its liveliness "
                               f"token was withdrawn)")
            return None
        ok = replies[0].ok
        if ok is None:
            raise BackendError(f"the simulator answered with an error: {replies[0].err}")
        state = self._check_joints(decode_state(ok.payload.to_bytes()))
        if state.seq != self.seq:
            raise ZenohError(f"reply to request {state.seq}, expected {self.seq}")
        self.state = state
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
    def __init__(self, link: ZenohLink, clock: Clock, max_age: float) -> None:
        super().__init__(link.n, clock, max_age)
        self.link = link
        self.actuation_delay = 1 if link.realtime else 0

    def _read(self) -> JointState:
        if self.link.realtime:
            now = self.link.latest_state()
            return JointState(now.q, now.qd, now.t, now.joint_seq)
        got = self.link.request(Op.STEP) or self.link.state
        if got is None:
            raise BackendError("no state from the simulator yet")
        return JointState(got.q, got.qd, got.t, got.joint_seq)

    def _write(self, tau: Vec) -> None:
        if self.link.realtime:
            self.link.put_torque(tau)
        else:
            self.link.pending = tau.copy()  # goes with the next request, applied from the world's time now

    def _enable(self, hold: Vec) -> None:
        if self.link.request(Op.ENABLE, hold) is None:
            raise BackendError("the simulator did not answer the enable request")

    def _disable(self) -> None:
        if self.link.request(Op.DISABLE, np.full(self.link.n, np.nan)) is None:
            raise BackendError("the simulator did not answer the disable request")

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
    zenoh_config=None, session=None, realtime=False)`` → (ZenohRobot, ZenohForceSensor); ``session`` hands in an
    open Zenoh session the caller owns (tests), else one is opened (loopback only unless a Zenoh
    config file is given)."""

    @classmethod
    def open(cls, **options: Any) -> tuple[ZenohRobot, ZenohForceSensor]:
        known = {"clock", "connect", "robot", "n_joints", "timeout", "max_age", "zenoh_config", "session",
                 "realtime"}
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
        given = options.get("session")
        own = given is None
        config_file = options.get("zenoh_config")  # its own endpoints, unless connect= is given too
        session: zenoh.Session = given if given is not None else open_session(
            connect=options.get("connect") or (None if config_file else DEFAULT_ENDPOINT), config_file=config_file)
        link = ZenohLink(session, str(options.get("robot", "arm")), n, clock, timeout, own_session=own,
                         realtime=realtime)
        try:
            link.wait_alive(max(timeout, 2.0))
            if link.realtime:
                link.wait_state(max(timeout, 2.0))
        except BaseException:
            link.close()
            raise
        link.users = 2
        max_age = float(options.get("max_age", math.inf))
        return ZenohRobot(link, clock, max_age), ZenohForceSensor(link, clock, max_age)
