"""The simulator as its own process over Zenoh (``nldamp sim``): lockstep or real time.

Lockstep (default). A queryable at ``nldamp/v1/<robot>/sim/step`` (:mod:`nldamp.hal.zenoh.wire`)
owns a :class:`~nldamp.sim.world.SimWorld`: each Step request sets the torque written since the
last one (applied from the world's current time, where the previous request left it), advances the
world to the request's time (never back, and at most ``max_advance`` ahead: a request for an earlier
or a far later time is refused), and replies with the joint state and the sensor sample there — the
in-process backend's semantics, so a lockstep run through this process reproduces the in-process run
sample for sample.

Real time (``rate=``). The world advances with the wall clock and is the clock master, as a
robot's controller box or a SYNC producer is: a thread ticks every period — advance the world to
the tick's time k·T, take the latest torque command (Step, op STEP, on ``sim/torque``) for the coming
period, then publish the State at k·T on ``sim/state``, its seq that command's (0: none, the holding torque):
the controller learns from it which of its commands acts from each tick. A command answers the state it was
computed from (its time is the controller's, which :class:`~nldamp.clock.DeviceClock`
keeps on the simulator's ticks), so it acts one period after that state, like a CiA 402 drive in
cyclic synchronous torque; one that came too late for its tick is counted (``missed``). If no
command comes for ``hold_after`` seconds while enabled, the simulator holds the safe torque
G(q) − D q̇ — gravity carried, motion damped out, no push on the workpiece —, says so in every
state it publishes, and ignores torque commands until the next ENABLE, as a drive that lost its
master waits to be enabled again. If the ticking thread fails, the liveliness token goes with it.
ENABLE, DISABLE and TARE still come as Step requests on ``sim/step``, applied at once.

One arm, one simulator, one controller. The simulator refuses to start under a robot id whose
liveliness token is already alive. An ENABLE takes the arm's lease for the controller whose id it
carries; its requests and torque commands renew it, its DISABLE gives it back, and ``lease`` seconds
without either end it (the arm braked, as at a DISABLE). While the lease is held, every request of
another controller but PROBE is refused and its torque commands are dropped and counted
(``foreign``); a torque command must also be 1 … ``WINDOW`` ahead of the holder's latest in sequence
(``jumped`` otherwise: one packet cannot jump the counter and shut the holder out), and answer a state
already published.

Both modes declare a liveliness token; the controller safe-stops when it goes. Every input is
bounded: times (never back, at most ``max_advance`` ahead), torques and holds (finite, within
``tau_max``); a request that would make the plant diverge is refused (the plant refuses to leave the
finite numbers, :meth:`~nldamp.sim.plant.Plant.advance`). A refused request gets an ``error:`` reply
naming why and changes nothing — neither the simulator's time, nor the plant, nor the lease or the
brakes; a bad torque command is counted and dropped. A request whose handling fails unexpectedly
gets an ``error:`` reply too (the traceback goes to this process's log).
"""

from __future__ import annotations

import gc
import logging
import math
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, field

import numpy as np
import zenoh
from numpy.typing import ArrayLike

from nldamp._validate import axis_vector, positive
from nldamp.clock import Clock, RealTimeClock
from nldamp.errors import ConfigError, ModelError
from nldamp.hal.zenoh.wire import (
    Op,
    State,
    Step,
    ZenohError,
    alive_key,
    decode_step,
    realtime_publisher,
    seq_ahead,
    state_key,
    step_key,
    torque_key,
)
from nldamp.model.planar import PlanarArm
from nldamp.model.spatial import SpatialArm
from nldamp.sim.world import SimWorld

log = logging.getLogger(__name__)

RESPONSES = 100_000  #: response times kept for the statistics (100 s at 1 kHz)
#: [N m] the default bound on every torque and hold taken from outside: the paper's joint torque limit
#: (:func:`nldamp.app.build.paper_limits`, and the config's default ``limits.tau_max``), where a controller clips
TAU_MAX = 10_000.0
MAX_ADVANCE = 1.0  #: [s] the furthest one lockstep request may advance the world (a control period is ms)
#: [s] a controller's lease ends this long after its latest request or command (in real time its arm is held
#: from hold_after on): long enough for a lockstep controller's pauses, short enough for a crashed one's successor
LEASE = 5.0
#: a torque command is taken only 1 … WINDOW ahead in sequence of the holder's latest: a controller that lost more
#: in a row has been held long before (hold_after = 100 ms is 100 commands at 1 kHz)
WINDOW = 1024


@dataclass
class SimStats:
    requests: int = 0  #: Step requests answered (ENABLE/DISABLE/TARE/PROBE only, in real time)
    refused: int = 0  #: of which refused with an ``error:`` reply
    published: int = 0  #: real time: states published (ticks)
    torques: int = 0  #: real time: torque commands received and taken
    dropped: int = 0  #: real time: torque commands dropped (malformed, out of order, braked or holding; all below)
    foreign: int = 0  #: real time: of which from a controller without the lease
    jumped: int = 0  #: real time: of which outside the sequence window or answering a state not yet published
    missed: int = 0  #: real time: ticks whose command had not come (the previous torque went on)
    late_ticks: int = 0  #: real time: ticks that woke more than a period late (the world caught up)
    holds: int = 0  #: real time: times the commands stopped and the safe torque was held
    expired: int = 0  #: leases that ran out (the arm braked)
    diverged: int = 0  #: real time: ticks whose plant would have diverged (the arm braked instead)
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
    time at ``rate`` [Hz] (see the module docstring; ``damping`` D [N m s/rad] of the safe torque,
    ``tau_max`` [N m] the bound on torques and holds, per joint or one for all, ``lease`` [s],
    ``max_advance`` [s]). Raises ConfigError, having declared nothing, if ``robot`` is already alive."""

    def __init__(self, world: SimWorld, session: zenoh.Session, robot: str = "arm", rate: float | None = None,
                 hold_after: float = 0.1, damping: float = 5.0, clock: Clock | None = None,
                 tau_max: ArrayLike = TAU_MAX, lease: float = LEASE, max_advance: float = MAX_ADVANCE,
                 on_tick_thread: Callable[[], object] | None = None) -> None:
        self.world = world
        self.on_tick_thread = on_tick_thread  #: real time: called first in the tick thread (its scheduling policy)
        self.robot = robot
        self.stats = SimStats()
        self.paused = False  #: answer no step request (a hung lockstep simulator, for tests)
        self.realtime = rate is not None
        self.holding = False  #: real time: the safe torque is held (commands stopped)
        self.tau_max = axis_vector("tau_max [N m]", tau_max, world.n_joints, low=0.0, strict=True)
        self.lease = positive("lease [s]", lease)
        self.max_advance = positive("max_advance [s]", max_advance)
        self.clock: Clock = clock or RealTimeClock(spin=0.0)
        self._t = 0.0  #: lockstep: the latest time a request asked for
        self._holder = 0  #: the lease holder's id (0: the arm is free)
        self._renewed = -math.inf  #: self.clock time the lease was last renewed
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        _refuse_if_alive(session, robot)
        if rate is not None:
            self.period = 1.0 / positive("rate [Hz]", rate)
            self.hold_after = positive("hold_after [s]", hold_after)
            self.damping = float(damping)
            self._enabled = False
            self._command: Step | None = None  #: the latest torque command, applied at the next tick
            self._seq = 0  #: the holder's latest sequence number taken (its ENABLE's, then its commands')
            self._tick = self._tick_of(world.t)  #: the latest tick published
            self._applied = 0  #: seq of the command acting from the latest tick on (0: none, the holding torque)
            self._last_command = -math.inf  #: wall (self.clock) time it arrived
            self._published: dict[int, float] = {}  #: tick → when its state went out, for the response time
        self._queryable = session.declare_queryable(step_key(robot), self._on_query)
        self._token_gone = False
        if rate is not None:
            self._state_pub = realtime_publisher(session, state_key(robot))
            self._torque_sub = session.declare_subscriber(torque_key(robot), self._on_torque)
        self._token = session.liveliness().declare_token(alive_key(robot))
        if rate is not None:
            self._thread = threading.Thread(target=self._run, name="zenoh-sim", daemon=True)
            self._thread.start()

    # -- requests (both modes) ---------------------------------------------------------------------

    def _on_query(self, query: zenoh.Query) -> None:
        # finalized once answered: Python may drop the query late (an exception's frames, a log record holding them
        # refer to it), and the requester would wait for its timeout
        with query:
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
                except Exception as exc:  # a bug: the requester still gets a reason, not silence
                    self.stats.refused += 1
                    log.error("a step request failed", exc_info=True)
                    reply = f"error: the simulator failed on this request ({type(exc).__name__}: {exc})".encode()
            query.reply(query.key_expr, reply)

    def apply(self, step: Step) -> State:
        """One Step request; the caller holds the lock. A refused one (ZenohError) changes nothing: every check
        comes before the first change, and the one change that can still fail (the plant diverging) is undone."""
        self._check(step)
        self._expire()  # a lease that ran out is over before anyone is heard
        if step.op is Op.PROBE:
            return self._state(step.seq)
        self._check_lease(step)
        w = self.world
        t = w.t if self.realtime else self._checked_time(step.t)  # real time: at once, the ticks move the world
        if step.op is Op.ENABLE:
            self._advance(t)
            w.set_torque(step.tau)
            w.brake(False)
            if self.realtime:  # the holding torque until the first command
                self._enabled, self.holding = True, False
                self._command, self._last_command, self._seq = None, self.clock.now(), step.seq
                self._applied = 0  # the holding torque acts until the first command
            self._holder = step.lease
        elif step.op is Op.DISABLE:
            try:
                self._advance(t)
            except ZenohError:  # braking is always possible: the plant held from where it is
                w.brake(True)
                w.advance_to(t)
            w.brake(True)
            if self.realtime:
                self._enabled = self.holding = False
            self._holder = 0
        elif step.op is Op.TARE:
            w.tare_sensor()
        elif np.any(~np.isnan(step.tau)):
            before = w.torque
            w.set_torque(step.tau)
            try:
                self._advance(t)
            except ZenohError:
                w.set_torque(before)
                raise
        else:
            self._advance(t)
        if self._holder and step.lease == self._holder:
            self._renewed = self.clock.now()
        self._t = t
        return self._state(step.seq)

    def _check(self, step: Step) -> None:
        """What a request may ask for, whoever sends it (changes nothing)."""
        n = self.world.n_joints
        if step.tau.shape != (n,):
            raise ZenohError(f"step request for {step.tau.shape[0]} joints; this arm has {n}")
        if self.realtime and step.op is Op.STEP:
            raise ZenohError("this simulator runs in real time: torques go to sim/torque and the state comes "
                             "on sim/state (run the controller without --lockstep)")
        given = ~np.isnan(step.tau)
        if step.op is Op.ENABLE and not np.all(given):
            raise ZenohError("enable needs a finite holding torque for every joint")
        if step.op is Op.STEP and np.any(given) and not np.all(given):
            raise ZenohError("a torque for every joint, or none (all NaN)")
        if step.op in (Op.ENABLE, Op.STEP) and np.any(np.abs(step.tau[given]) > self.tau_max[given]):
            raise ZenohError(f"torque {step.tau.tolist()} N m is beyond this arm's ±{self.tau_max.tolist()} N m")

    def _check_lease(self, step: Step) -> None:
        """Only the lease holder may change the arm while the lease is held; a torque needs the lease."""
        if step.op is Op.ENABLE and step.lease == 0:
            raise ZenohError("an enable must carry the controller's lease id (0 is none)")
        if self._holder and step.lease != self._holder:
            raise ZenohError(f"robot {self.robot!r} is held by another controller (its lease: from its enable to "
                             f"its disable, or {self.lease:g} s after its last command)")
        if not self._holder and step.op is Op.STEP and np.any(~np.isnan(step.tau)):
            raise ZenohError(f"a torque from a controller without the lease of robot {self.robot!r} (never "
                             f"enabled, disabled, or its lease ran out after {self.lease:g} s): enable first")

    def _checked_time(self, t: float) -> float:
        """Lockstep: the time a request may advance the world to (never back, at most max_advance ahead)."""
        if t < self._t - 1e-9:
            raise ZenohError(f"time goes backwards: the world is at {self._t:.6f} s, the request asks for "
                             f"{t:.6f} s (another controller, or a restarted one: restart the simulator)")
        if t > self._t + self.max_advance:
            raise ZenohError(f"a request may advance the world by at most {self.max_advance:g} s: it is at "
                             f"{self._t:.6f} s, the request asks for {t:.6f} s")
        return max(self._t, t)

    def _advance(self, t: float) -> None:
        try:
            self.world.advance_to(t)
        except ModelError as exc:  # the plant is as it was
            raise ZenohError(str(exc)) from None

    def _expire(self) -> None:
        """End a lease whose holder went silent: the arm braked, as at a DISABLE (the caller holds the lock)."""
        if self._holder and self.clock.now() - self._renewed > self.lease:
            log.warning("robot %r: no request or command from the lease holder for %.1f s: braked, lease ended",
                        self.robot, self.clock.now() - self._renewed)
            self._holder = 0
            self.stats.expired += 1
            self.world.brake(True)
            if self.realtime:
                self._enabled = self.holding = False

    def _state(self, seq: int) -> State:
        q, qd, t, joint_seq = self.world.joint_state()
        values, _, sensor_seq = self.world.sensor_sample()
        return State(seq, joint_seq, t, q, qd, sensor_seq, values, self.holding, self._holder != 0)

    # -- real time ---------------------------------------------------------------------------------

    def _on_torque(self, sample: zenoh.Sample) -> None:
        arrived = self.clock.now()  # the response ends here, as the bare ping-pong's does: the decode is ours
        try:
            step = decode_step(sample.payload.to_bytes())
            n = self.world.n_joints
            if step.op is not Op.STEP or step.tau.shape != (n,) or not np.all(np.isfinite(step.tau)):
                raise ZenohError(f"a torque command is op STEP with {n} finite torques, got op "
                                 f"{step.op.name} with {step.tau.tolist()}")
            if np.any(np.abs(step.tau) > self.tau_max):
                raise ZenohError(f"torque {step.tau.tolist()} N m is beyond this arm's ±{self.tau_max.tolist()} N m")
        except ZenohError as exc:
            with self._lock:
                self.stats.dropped += 1
            log.warning("dropped a torque command: %s", exc)
            return
        with self._lock:
            self._take(step, arrived)

    def _take(self, step: Step, now: float) -> None:
        """A well-formed torque command that arrived at ``now``: taken if it is the lease holder's next; the caller
        holds the lock."""
        self._expire()
        if not self._holder or step.lease != self._holder:
            self.stats.foreign += 1
            self.stats.dropped += 1
            return
        if not 0 < seq_ahead(step.seq, self._seq) <= WINDOW or self._tick_of(step.t) > self._tick:
            self.stats.jumped += 1  # a jump ahead, a replay, or a state it cannot have seen
            self.stats.dropped += 1
            return
        if not self._enabled or self.holding:
            self.stats.dropped += 1  # braked, or holding until the next ENABLE
            return
        self._seq, self._renewed = step.seq, now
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
            if self.on_tick_thread is not None:
                self.on_tick_thread()
            self._ticks()
        except Exception:
            if self._stop.is_set():
                return  # closed under a late tick (the join timed out): its publisher is gone, and its token
            log.exception("the simulator's ticks failed: withdrawing its liveliness token")
            if not self._token_gone:
                self._token_gone = True
                self._token.undeclare()  # type: ignore[no-untyped-call]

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

    def _tick_loop(self, k: int, arm: PlanarArm | SpatialArm) -> None:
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
                self._tick_advance(k * self.period)  # under the torque taken at the previous tick
                self._expire()
                if self._enabled and not self.holding:
                    if now - self._last_command > self.hold_after:
                        self.holding = True
                        self.stats.holds += 1
                        self._applied = 0
                        log.warning("no torque command for %.1f ms: holding the safe torque until the next "
                                    "enable", (now - self._last_command) * 1e3)
                    elif self._command is not None:
                        if self._tick_of(self._command.t) < k - 1:
                            self.stats.missed += 1
                        self.world.set_torque(self._command.tau)
                        self._applied = self._command.seq
                if self.holding:
                    q, qd, _, _ = self.world.joint_state()
                    self.world.set_torque(np.clip(arm.gravity(q) - self.damping * qd, -self.tau_max, self.tau_max))
                # the state at k·T (the torque set above acts from k·T on) says which command acts from this tick:
                # the backend measures each command's delay from it (docs/zenoh.md, late commands)
                payload = self._state(self._applied).encode()
                self.stats.published += 1
                self._tick = k
                for old in [j for j in self._published if j < k - 100]:  # unanswered ticks
                    del self._published[old]
                self._published[k] = self.clock.now()  # the response starts as the state goes out
            self._state_pub.put(payload)

    def _tick_advance(self, t: float) -> None:
        """Real time: the world to the tick's time; a plant that would diverge is braked there instead, the
        lease ended (the caller holds the lock)."""
        try:
            self.world.advance_to(t)
        except ModelError as exc:
            log.error("robot %r: %s; braked, lease ended", self.robot, exc)
            self.stats.diverged += 1
            self.world.brake(True)
            self.world.advance_to(t)
            self._enabled = self.holding = False
            self._holder = 0

    def close(self) -> None:
        if self._thread is not None:
            self._stop.set()  # first: a tick that fails on what is undeclared below is then no failure of the ticks
        if not self._token_gone:
            self._token_gone = True
            self._token.undeclare()  # type: ignore[no-untyped-call]
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._torque_sub.undeclare()  # type: ignore[no-untyped-call]
            self._state_pub.undeclare()  # type: ignore[no-untyped-call]
        self._queryable.undeclare()  # type: ignore[no-untyped-call]


def _refuse_if_alive(session: zenoh.Session, robot: str) -> None:
    """One robot id, one simulator: refuse to serve ``robot`` if a simulator's token for it is already seen."""
    alive = [r for r in session.liveliness().get(alive_key(robot), timeout=2.0) if r.ok is not None]
    if alive:
        raise ConfigError(f"robot {robot!r} is already served by a simulator (its liveliness token "
                          f"{alive_key(robot)} is alive): stop that one, or serve this arm under another robot id")
