"""The Zenoh backend: a robot and a sensor served by a simulator process (``nldamp sim``), lockstep.

``ZenohBackend.open(clock=…, connect="tcp/127.0.0.1:7447", robot="arm", n_joints=3)`` →
(ZenohRobot, ZenohForceSensor) over one :class:`ZenohLink`. Each :meth:`ZenohRobot.read` is one
Step request (:mod:`.wire`) carrying the torque written since the last one and the loop's time;
the reply is the state there, which the sensor's next read returns too. The simulator's
liveliness token is watched: once it is gone every read raises :class:`~nldamp.errors.PeerLost`
(the loop's PEER_LOST safe stop). A request without a reply within ``timeout`` leaves the last
state, which the staleness check then catches.
"""

from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
import zenoh

from nldamp.errors import BackendError, ConfigError, PeerLost
from nldamp.hal.base import ForceSensor, Robot
from nldamp.hal.registry import check_options
from nldamp.hal.zenoh.session import DEFAULT_ENDPOINT, open_session
from nldamp.hal.zenoh.wire import Op, State, Step, ZenohError, alive_key, decode_state, step_key
from nldamp.model.base import Vec
from nldamp.types import Clock, JointState, Wrench


class ZenohLink:
    """The request/reply path to one simulated robot, shared by its robot and sensor."""

    def __init__(self, session: zenoh.Session, robot: str, n_joints: int, clock: Clock, timeout: float,
                 own_session: bool = False) -> None:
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
        if self._gone:
            raise PeerLost(f"the simulator of robot {self.robot!r} is gone (its liveliness token was withdrawn)")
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
        state = decode_state(ok.payload.to_bytes())
        if state.seq != self.seq:
            raise ZenohError(f"reply to request {state.seq}, expected {self.seq}")
        if state.q.shape != (self.n,):
            raise ZenohError(f"the simulator has {state.q.shape[0]} joints, this robot {self.n}")
        self.state = state
        return state

    def close(self) -> None:
        self._liveliness.undeclare()  # type: ignore[no-untyped-call]
        self._querier.undeclare()  # type: ignore[no-untyped-call]
        if self.own_session:
            self.session.close()  # type: ignore[no-untyped-call]


class ZenohRobot(Robot):
    def __init__(self, link: ZenohLink, clock: Clock, max_age: float) -> None:
        super().__init__(link.n, clock, max_age)
        self.link = link

    def _read(self) -> JointState:
        state = self.link.request(Op.STEP) or self.link.state
        if state is None:
            raise BackendError("no state from the simulator yet")
        return JointState(state.q, state.qd, state.t, state.joint_seq)

    def _write(self, tau: Vec) -> None:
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
    zenoh_config=None, session=None)`` → (ZenohRobot, ZenohForceSensor); ``session`` hands in an
    open Zenoh session the caller owns (tests), else one is opened (loopback only unless a Zenoh
    config file is given)."""

    @classmethod
    def open(cls, **options: Any) -> tuple[ZenohRobot, ZenohForceSensor]:
        known = {"clock", "connect", "robot", "n_joints", "timeout", "max_age", "zenoh_config", "session"}
        check_options("Zenoh", options, known)
        clock = options.get("clock")
        if clock is None:
            raise ConfigError("the zenoh backend needs clock=")
        n = int(options.get("n_joints", 3))
        timeout = float(options.get("timeout", 1.0))
        if not timeout > 0:
            raise ConfigError(f"timeout must be > 0 s, got {timeout!r}")
        given = options.get("session")
        own = given is None
        session: zenoh.Session = given if given is not None else open_session(
            connect=options.get("connect") or DEFAULT_ENDPOINT, config_file=options.get("zenoh_config"))
        link = ZenohLink(session, str(options.get("robot", "arm")), n, clock, timeout, own_session=own)
        try:
            link.wait_alive(max(timeout, 2.0))
        except BaseException:
            link.close()
            raise
        link.users = 2
        max_age = float(options.get("max_age", math.inf))
        return ZenohRobot(link, clock, max_age), ZenohForceSensor(link, clock, max_age)
