"""The simulator as its own process over Zenoh (``nldamp sim``): lockstep or real time.

Lockstep (default). A queryable at ``nldamp/v1/<robot>/sim/step`` (:mod:`nldamp.hal.zenoh.wire`)
owns a :class:`~nldamp.sim.world.SimWorld`: each Step request sets the torque written since the
last one (applied from the world's current time, where the previous request left it), advances the
world to the request's time (never back: a request for an earlier time is refused), and replies
with the joint state and the sensor sample there — the in-process backend's semantics, so a
lockstep run through this process reproduces the in-process run sample for sample.

Real time (``rate=``). The world advances with the wall clock and is the clock master, as a
robot's controller box or a SYNC producer is: a thread ticks every period — advance the world to
the tick's time k·T, publish the State there on ``sim/state``, then apply the latest torque command
(Step, op STEP, on ``sim/torque``) for the coming period. A command answers the state it was
computed from (its time is the controller's, which :class:`~nldamp.clock.DeviceClock`
keeps on the simulator's ticks), so it acts one period after that state, like a CiA 402 drive in
cyclic synchronous torque; one that came too late for its tick is counted (``missed``). If no
command comes for ``hold_after`` seconds while enabled, the simulator holds the safe torque
G(q) − D q̇ — gravity carried, motion damped out, no push on the workpiece —, says so in every
state it publishes, and ignores torque commands until the next ENABLE, as a drive that lost its
master waits to be enabled again. If the ticking thread fails, the liveliness token goes with it.
ENABLE, DISABLE and TARE still come as Step requests on ``sim/step``, applied at once.

Both modes declare a liveliness token; the controller safe-stops when it goes. Malformed requests
and commands get an ``error:`` reply (requests) or are counted and dropped (commands), and change nothing.
"""

from __future__ import annotations

import gc
import logging
import math
import threading
from collections import deque
from dataclasses import asdict, dataclass, field

import numpy as np
import zenoh

from nldamp._validate import positive
from nldamp.clock import Clock, RealTimeClock
from nldamp.hal.zenoh.wire import (
    Op,
    State,
    Step,
    ZenohError,
    alive_key,
    decode_step,
    realtime_publisher,
    state_key,
    step_key,
    torque_key,
)
from nldamp.model.base import ArmModel
from nldamp.sim.world import SimWorld

log = logging.getLogger(__name__)

RESPONSES = 100_000  #: response times kept for the statistics (100 s at 1 kHz)


@dataclass
class SimStats:
    requests: int = 0  #: Step requests answered (ENABLE/DISABLE/TARE only, in real time)
    refused: int = 0  #: of which refused with an ``error:`` reply
    published: int = 0  #: real time: states published (ticks)
    torques: int = 0  #: real time: torque commands received and taken
    dropped: int = 0  #: real time: torque commands dropped (malformed, out of order, braked or holding)
    missed: int = 0  #: real time: ticks whose command had not come (the previous torque went on)
    late_ticks: int = 0  #: real time: ticks that woke more than a period late (the world caught up)
    holds: int = 0  #: real time: times the commands stopped and the safe torque was held
    #: real time: wall time from publishing a state to the arrival of the command answering it [s],
    #: the latest RESPONSES
    response: deque[float] = field(default_factory=lambda: deque(maxlen=RESPONSES))

    def summary(self) -> dict[str, object]:
        out: dict[str, object] = {k: v for k, v in asdict(self).items() if k != "response"}
        if self.response:
            r = np.array(self.response) * 1e6
            out["response_us"] = {"p50": float(np.percentile(r, 50)), "p99": float(np.percentile(r, 99)),
                                  "max": float(r.max())}
        return out


class ZenohSim:
    """Serves ``world`` on ``session`` as robot ``robot`` until :meth:`close`; lockstep, or real
    time at ``rate`` [Hz] (see the module docstring; ``damping`` D [N m s/rad] of the safe torque)."""

    def __init__(self, world: SimWorld, session: zenoh.Session, robot: str = "arm", rate: float | None = None,
                 hold_after: float = 0.1, damping: float = 5.0, clock: Clock | None = None) -> None:
        self.world = world
        self.stats = SimStats()
        self.paused = False  #: answer no step request (a hung lockstep simulator, for tests)
        self.realtime = rate is not None
        self.holding = False  #: real time: the safe torque is held (commands stopped)
        self._t = 0.0  #: lockstep: the latest time a request asked for
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._queryable = session.declare_queryable(step_key(robot), self._on_query)
        self._token_gone = False
        if rate is not None:
            self.period = 1.0 / positive("rate [Hz]", rate)
            self.hold_after = positive("hold_after [s]", hold_after)
            self.damping = float(damping)
            self.clock: Clock = clock or RealTimeClock(spin=0.0)
            self._enabled = False
            self._command: Step | None = None  #: the latest torque command, applied at the next tick
            self._applied = 0  #: seq of the command applied over the current period (0: none yet)
            self._last_command = -math.inf  #: wall (self.clock) time it arrived
            self._published: dict[int, float] = {}  #: tick → when its state went out, for the response time
            self._state_pub = realtime_publisher(session, state_key(robot))
            self._torque_sub = session.declare_subscriber(torque_key(robot), self._on_torque)
        self._token = session.liveliness().declare_token(alive_key(robot))
        if rate is not None:
            self._thread = threading.Thread(target=self._run, name="zenoh-sim", daemon=True)
            self._thread.start()

    # -- requests (both modes) ---------------------------------------------------------------------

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
        """One Step request; the caller holds the lock."""
        w = self.world
        if step.tau.shape != (w.n_joints,):
            raise ZenohError(f"step request for {step.tau.shape[0]} joints; this arm has {w.n_joints}")
        if self.realtime:
            if step.op is Op.STEP:
                raise ZenohError("this simulator runs in real time: torques go to sim/torque and the state comes "
                                 "on sim/state (run the controller without --lockstep)")
            t = w.t  # at once, from the latest tick on; the ticks move the world
        else:
            if step.t < self._t - 1e-9:
                raise ZenohError(f"time goes backwards: the world is at {self._t:.6f} s, the request asks for "
                                 f"{step.t:.6f} s (another controller, or a restarted one: restart the simulator)")
            t = self._t = max(self._t, step.t)
        if step.op is Op.ENABLE:
            if np.any(np.isnan(step.tau)):
                raise ZenohError("enable needs a finite holding torque for every joint")
            w.advance_to(t)
            w.set_torque(step.tau)
            w.brake(False)
            if self.realtime:  # the holding torque until the first command
                self._enabled, self.holding = True, False
                self._command, self._last_command = None, self.clock.now()
        elif step.op is Op.DISABLE:
            w.advance_to(t)
            w.brake(True)
            if self.realtime:
                self._enabled = self.holding = False
        elif step.op is Op.TARE:
            w.tare_sensor()
        else:
            given = ~np.isnan(step.tau)
            if np.any(given):
                if not np.all(given):
                    raise ZenohError("a torque for every joint, or none (all NaN)")
                w.set_torque(step.tau)
            w.advance_to(t)
        return self._state(step.seq)

    def _state(self, seq: int) -> State:
        q, qd, t, joint_seq = self.world.joint_state()
        values, _, sensor_seq = self.world.sensor_sample()
        return State(seq, joint_seq, t, q, qd, sensor_seq, values, self.holding)

    # -- real time ---------------------------------------------------------------------------------

    def _on_torque(self, sample: zenoh.Sample) -> None:
        try:
            step = decode_step(sample.payload.to_bytes())
            if step.op is not Op.STEP or step.tau.shape != (self.world.n_joints,) or not np.all(np.isfinite(step.tau)):
                raise ZenohError(f"a torque command is op STEP with {self.world.n_joints} finite torques, got op "
                                 f"{step.op.name} with {step.tau.tolist()}")
        except ZenohError as exc:
            with self._lock:
                self.stats.dropped += 1
            log.warning("dropped a torque command: %s", exc)
            return
        now = self.clock.now()
        with self._lock:
            newer = self._command is None or step.seq > self._command.seq
            if not self._enabled or self.holding or not newer:
                self.stats.dropped += 1  # braked, holding until the next ENABLE, or overtaken
                return
            self._command, self._last_command = step, now
            self.stats.torques += 1
            sent = self._published.pop(self._tick_of(step.t), None)
            if sent is not None:
                self.stats.response.append(now - sent)

    def _tick_of(self, t: float) -> int:
        """The tick whose state a command of (controller) time ``t`` answers."""
        return math.floor(t / self.period + 1e-6)

    def _run(self) -> None:
        try:
            self._ticks()
        except Exception:
            log.exception("the simulator's ticks failed: withdrawing its liveliness token")
            self._token.undeclare()  # type: ignore[no-untyped-call]
            self._token_gone = True

    def _ticks(self) -> None:
        arm = self.world.plant.arm
        k = self._tick_of(self.world.t)
        # as the control loop does: what exists now is never scanned again, and the young objects of
        # each tick are collected in its slack, not whenever the allocator decides (a late tick)
        gc_was_enabled = gc.isenabled()
        gc.freeze()
        gc.disable()
        try:
            self._tick_loop(k, arm)
        finally:
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()

    def _tick_loop(self, k: int, arm: ArmModel) -> None:
        while not self._stop.is_set():
            k += 1
            if self.clock.now() < (k - 0.5) * self.period:
                gc.collect(0)
            self.clock.sleep_until(k * self.period)
            now = self.clock.now()
            if now > (k + 1) * self.period:
                self.stats.late_ticks += 1
                k = self._tick_of(now)  # catch up: the world does not run behind the wall
            with self._lock:
                self.world.advance_to(k * self.period)  # under the torque taken at the previous tick
                payload = self._state(self._applied).encode()
                self.stats.published += 1
                self._published[k] = self.clock.now()
                for old in [j for j in self._published if j < k - 100]:  # unanswered ticks
                    del self._published[old]
                if self._enabled and not self.holding:
                    if now - self._last_command > self.hold_after:
                        self.holding = True
                        self.stats.holds += 1
                        log.warning("no torque command for %.1f ms: holding the safe torque until the next "
                                    "enable", (now - self._last_command) * 1e3)
                    elif self._command is not None:
                        if self._tick_of(self._command.t) < k - 1:
                            self.stats.missed += 1
                        self.world.set_torque(self._command.tau)
                        self._applied = self._command.seq
                if self.holding:
                    q, qd, _, _ = self.world.joint_state()
                    self.world.set_torque(arm.gravity(q) - self.damping * qd)
            self._state_pub.put(payload)

    def close(self) -> None:
        if not self._token_gone:
            self._token.undeclare()  # type: ignore[no-untyped-call]
        if self._thread is not None:
            self._stop.set()
            self._thread.join(timeout=2.0)
            self._torque_sub.undeclare()  # type: ignore[no-untyped-call]
            self._state_pub.undeclare()  # type: ignore[no-untyped-call]
        self._queryable.undeclare()  # type: ignore[no-untyped-call]
