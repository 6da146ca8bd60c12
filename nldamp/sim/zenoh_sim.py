"""The simulator as its own process over Zenoh (``nldamp sim``): lockstep.

A queryable at ``nldamp/v1/<robot>/sim/step`` (:mod:`nldamp.hal.zenoh.wire`) owns a
:class:`~nldamp.sim.world.SimWorld`: each Step request sets the torque written since the last one
(applied from the world's current time, where the previous request left it), advances the world
to the request's time (never back: a request for an earlier time is refused), and replies with
the joint state and the sensor sample there — the
in-process backend's semantics, so a lockstep run through this process reproduces the in-process
run sample for sample. A liveliness token says the simulator is there; the controller safe-stops
when it goes. Malformed requests get an ``error:`` reply and change nothing.
"""

from __future__ import annotations

import logging
import threading
from dataclasses import dataclass

import numpy as np
import zenoh

from nldamp.hal.zenoh.wire import Op, State, Step, ZenohError, alive_key, decode_step, step_key
from nldamp.sim.world import SimWorld

log = logging.getLogger(__name__)


@dataclass
class SimStats:
    requests: int = 0
    refused: int = 0


class ZenohSim:
    """Serves ``world`` on ``session`` as robot ``robot`` until :meth:`close`."""

    def __init__(self, world: SimWorld, session: zenoh.Session, robot: str = "arm") -> None:
        self.world = world
        self.stats = SimStats()
        self.paused = False  #: answer nothing (a hung simulator, for tests)
        self._t = 0.0  #: the latest time a request asked for
        self._lock = threading.Lock()
        self._queryable = session.declare_queryable(step_key(robot), self._on_query)
        self._token = session.liveliness().declare_token(alive_key(robot))

    def _on_query(self, query: zenoh.Query) -> None:
        if self.paused:
            return
        data = b"" if query.payload is None else query.payload.to_bytes()
        with self._lock:
            self.stats.requests += 1
            try:
                reply = self.apply(decode_step(data)).encode()
            except ZenohError as exc:
                self.stats.refused += 1
                log.warning("refused a step request: %s", exc)
                reply = f"error: {exc}".encode()
        query.reply(query.key_expr, reply)

    def apply(self, step: Step) -> State:
        w = self.world
        if step.tau.shape != (w.n_joints,):
            raise ZenohError(f"step request for {step.tau.shape[0]} joints; this arm has {w.n_joints}")
        if step.t < self._t - 1e-9:
            raise ZenohError(f"time goes backwards: the world is at {self._t:.6f} s, the request asks for "
                             f"{step.t:.6f} s (another controller, or a restarted one: restart the simulator)")
        self._t = max(self._t, step.t)
        if step.op is Op.ENABLE:
            if np.any(np.isnan(step.tau)):
                raise ZenohError("enable needs a finite holding torque for every joint")
            w.advance_to(step.t)
            w.set_torque(step.tau)
            w.brake(False)
        elif step.op is Op.DISABLE:
            w.advance_to(step.t)
            w.brake(True)
        elif step.op is Op.TARE:
            w.tare_sensor()
        else:
            given = ~np.isnan(step.tau)
            if np.any(given):
                if not np.all(given):
                    raise ZenohError("a torque for every joint, or none (all NaN)")
                w.set_torque(step.tau)
            w.advance_to(step.t)
        q, qd, t, seq = w.joint_state()
        values, _, sensor_seq = w.sensor_sample()
        return State(step.seq, seq, t, q, qd, sensor_seq, values)

    def close(self) -> None:
        self._token.undeclare()  # type: ignore[no-untyped-call]
        self._queryable.undeclare()  # type: ignore[no-untyped-call]
