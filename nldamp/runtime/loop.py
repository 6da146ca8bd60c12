"""ControlLoop: the one loop that runs the force controller on every backend.

Each cycle, at an absolute deadline k·T (no drift): read the joints and the F/T sensor, run the
F/T chain, step the :class:`~nldamp.control.ForceController`, let the supervisor check limits,
write the torques — on the planar arm a usual cycle's compute in one compiled call
(:mod:`nldamp.runtime.cycle`), the rest step by step. The clock is injected:
:class:`~nldamp.clock.RealTimeClock` on a robot, :class:`~nldamp.clock.LockstepClock` in simulation and tests.

Faults (docs/architecture.md, the fault table) are latched: the loop switches to a safe stop,
records the fault with the last cycles from its ring buffer, and stays stopped until
:meth:`ControlLoop.reset`. A device or peer lost (:class:`~nldamp.errors.DeviceLost`,
:class:`~nldamp.errors.PeerLost`) no reset can clear: :meth:`ControlLoop.run` returns once the
arm is in its safe state (:attr:`ControlLoop.fatal`).
"""

from __future__ import annotations

import gc
import logging
import math
import queue
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from nldamp._validate import positive, whole
from nldamp.clock import Clock
from nldamp.control.controller import ForceController
from nldamp.control.spatial import SpatialForceController
from nldamp.control.task import TaskController, TaskOutput, TaskTerms
from nldamp.errors import BackendError, ConfigError, DeviceFault, DeviceLost, PeerLost, SensorFault, StaleData
from nldamp.ft.chain import TaskWrench, WrenchChain
from nldamp.hal.base import ForceSensor, Robot
from nldamp.model.base import Vec
from nldamp.runtime.cycle import PlanarCycle
from nldamp.runtime.ramp import RateLimiter
from nldamp.runtime.record import FtStatus, LoopState
from nldamp.runtime.report import LoopReport
from nldamp.runtime.ring import CycleRing
from nldamp.runtime.safety import Fault, FaultCode, SafeStop, SafetyLimits, check_state, check_wrench, torque_problems
from nldamp.runtime.tasks import task_controller
from nldamp.types import JointState, Wrench

log = logging.getLogger(__name__)

#: F/T samples looked back on, and the share of them that the filter may distrust (rejected by
#: its gate, or re-initialised on) before that is a fault. An impact or a bouncing contact at
#: 1 kHz distrusts up to 60 % of 50 samples (the paper's low-damping run); a sensor delivering
#: spikes on every sample, 100 %.
REJECT_WINDOW = 50
REJECT_SHARE = 0.8
#: the F/T statuses of a cycle that had a new sample (its task wrench is the row's f_raw)
_NEW_SAMPLE = (FtStatus.FRESH, FtStatus.REJECTED)
#: the α of the latest writes kept for the prediction over the delay (a delay of up to 4 periods, and spare)
ALPHAS_KEPT = 8


@dataclass(frozen=True)
class LoopConfig:
    """rate_hz: control rate; force_ramp: the largest rate of change of F_r [N/s, N m/s] (inf:
    a step); predict_delay: control the state predicted over the robot's actuation delay (a CST
    drive applies a torque one period late; without the prediction the inner loop at its gain cap
    goes unstable, bench/canbus.py); ft_max_missing: periods without a usable F/T sample (missing,
    NaN/Inf) before a fault — they are held, never read as zero; overrun_streak: deadlines missed in a row before
    a fault; late_streak: commands in a row that missed the tick they were due at, as the device tells
    (``Robot.timing``), before a fault; history: cycles kept for fault records; tare_samples: F/T samples averaged
    into the chain's bias at start, with the drives still off and the tool out of contact (0: no tare);
    compiled_cycle: run a usual cycle of the planar arm as one compiled call (nldamp/runtime/cycle.py; False: the
    general path every cycle — the same numbers, slower)."""

    rate_hz: float = 1000.0
    force_ramp: float = 2000.0
    ft_max_missing: int = 3
    overrun_streak: int = 10
    late_streak: int = 5
    history: int = 256
    tare_samples: int = 0
    predict_delay: bool = True
    compiled_cycle: bool = True

    def __post_init__(self) -> None:
        positive("rate_hz", self.rate_hz)
        if not self.force_ramp > 0:
            raise ConfigError(f"force_ramp must be > 0 N/s (inf for a step), got {self.force_ramp!r}")
        for name in ("ft_max_missing", "overrun_streak", "late_streak", "history"):
            whole(name, getattr(self, name), 1)
        whole("tare_samples", self.tare_samples)

    @property
    def period(self) -> float:
        return 1.0 / self.rate_hz


class ControlLoop:
    """Runs ``controller`` on ``robot`` and ``sensor`` at a fixed rate on ``clock``."""

    def __init__(self, robot: Robot, sensor: ForceSensor,
                 controller: ForceController | SpatialForceController | TaskController, chain: WrenchChain,
                 clock: Clock, limits: SafetyLimits, config: LoopConfig | None = None,
                 observer: Callable[[np.void], None] | None = None) -> None:
        self.controller: TaskController = task_controller(controller)
        self.robot, self.sensor, self.chain = robot, sensor, chain
        self.clock, self._limits, self._config = clock, limits, config or LoopConfig()
        if abs(self.controller.period - self.config.period) > 1e-12:
            raise ConfigError(f"controller period {self.controller.period} s differs from the loop's "
                              f"{self.config.period} s")
        self.task_dim = self.controller.task_dim  #: the axes of F_r and of the task wrench (3 planar, 6 in SE(3))
        if tuple(chain.params.components) != tuple(self.controller.components):
            raise ConfigError(f"the F/T chain selects components {chain.params.components} of the wrench, the "
                              f"controller's task needs {self.controller.components}")
        self.observer = observer
        self.state = LoopState.IDLE
        self.report = LoopReport()
        n = robot.n_joints
        self._ring = CycleRing(self.config.history, n, self.task_dim)
        self._last_js: JointState | None = None
        self._js_fresh = False
        self._ft_status = FtStatus.MISSING
        self._last_task: TaskWrench | None = None
        self._fast_sample: Wrench | None = None  #: the sample of the last usual cycle, while _last_task is not made
        self._fast: PlanarCycle | None = None
        self._compile()
        self._missing = 0
        self._rejects: deque[bool] = deque(maxlen=REJECT_WINDOW)
        self._distrusted = 0  #: how many of _rejects are True (kept, not summed every cycle)
        self._streak = 0
        self._saturated = 0
        self._tau = np.zeros(n)
        self._no_alpha = np.zeros(n)
        self._alpha = self._no_alpha  #: α commanded last cycle, for the state prediction over an actuation delay
        #: the α that went with each of the latest writes (row: write number mod ALPHAS_KEPT, tagged with it): the
        #: prediction integrates the ones that act over the delay, not the latest commanded
        self._alphas = np.zeros((ALPHAS_KEPT, n))
        self._alpha_write = np.full(ALPHAS_KEPT, -1)
        self._stop: SafeStop | None = None
        #: the fault of a device or peer lost: no reset clears it, and run() returns once the drives are disabled
        self.fatal: Fault | None = None
        self._ramp: RateLimiter | None = None
        self._cycle = 0
        self.t_active = 0.0  #: clock time of the first cycle of the last run()
        self.f_target = np.zeros(self.task_dim)  #: the force reference F_r is ramped towards
        #: the unit force direction of the run's F_r ((x, y) planar, (x, y, z) in SE(3)): new ones stay near it
        self.task_direction: Vec | None = None
        self._commands: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()

    # -- what the compiled usual cycle is built from: a change rebuilds it ------------------------
    @property
    def limits(self) -> SafetyLimits:
        return self._limits

    @limits.setter
    def limits(self, limits: SafetyLimits) -> None:
        self._limits = limits
        self._compile()

    @property
    def config(self) -> LoopConfig:
        return self._config

    @config.setter
    def config(self, config: LoopConfig) -> None:
        self._config = config
        self._compile()

    def _compile(self) -> None:
        """The compiled usual cycle for the limits and config now, where it applies (None: the general path every
        cycle); its kernel is loaded at the warm-up."""
        self._held_task()  # the wrench held from the old one's outputs, before they go
        c = self._config
        self._fast = None if not c.compiled_cycle else \
            PlanarCycle.of(self.controller, self.chain, self._limits, c.period, c.force_ramp)

    # -- lifecycle -----------------------------------------------------------------------------
    def warm_up(self, q: Vec) -> None:
        """Run the controller and the F/T chain once off-line at joint angles ``q`` and forget it.

        The first call of a compiled kernel in a process loads it from disk (milliseconds): that
        must not happen inside the first real cycle, where it would read as a stale sample.
        """
        q = np.asarray(q, dtype=float)
        terms = self.controller.evaluate(q, np.zeros_like(q))
        for seq in range(3):  # initialise, then update: every code path of the filter
            self.chain.process(Wrench(np.zeros(6), 0.0, seq), terms.rotation, terms.position)
        self.chain.filter.reset()
        self.controller.reset(q, np.zeros_like(q))
        zero = np.zeros(self.task_dim)
        self.controller.step(q, np.zeros_like(q), zero, zero, terms)
        check_state(self.limits, q, np.zeros_like(q))
        check_wrench(self.limits, zero)
        torque_problems(self.limits, terms.gravity)
        RateLimiter(zero, 1.0).step(zero, self.config.period)
        if self._fast is not None:  # on a sample it refuses (NaN): loaded, and nothing changed
            self._fast.run(q, np.zeros_like(q), np.full(6, np.nan), zero.copy(), zero, 0, 0, 0, self._alphas,
                           self._alpha_write)

    def start(self) -> None:
        """Tare the F/T chain if configured, enable the drives; the controller then activates
        bumplessly on the first good cycle."""
        if self.state is LoopState.IDLE:
            # the compiled kernels load before the first device read, not between two of them (a
            # CAN master's heartbeat only goes out with the reads)
            self.warm_up(np.zeros(self.robot.n_joints))
            q = self._first_state()
            if self.config.tare_samples:
                self.tare(q, self.config.tare_samples)
            self._enable_holding(q)
        else:
            self.robot.enable()
        self.state = LoopState.RUNNING
        self._ramp = None

    def _first_state(self) -> Vec:
        """The joint angles to start from: a fresh state, waiting up to 10 periods for one (a device
        that ticks by itself may just have been late; one that stays stale fails the start)."""
        t = self.clock.now()
        for _ in range(9):
            try:
                return self.robot.read().q
            except StaleData:
                t += self.config.period
                self.clock.sleep_until(t)
        return self.robot.read().q  # the tenth: stale still is an error

    def _enable_holding(self, q: Vec) -> None:
        """Enable the drives holding gravity at joint angles q: no drop when the brakes open."""
        g = self.controller.evaluate(q, np.zeros_like(q)).gravity
        self.robot.enable(hold=np.clip(g, -self.limits.tau_max, self.limits.tau_max))

    def tare(self, q: Vec, samples: int) -> None:
        """Average ``samples`` fresh F/T samples, one per period, into the chain's bias (at rest,
        out of contact, at joint angles q)."""
        got: list[Wrench] = []
        t = self.clock.now()
        for _ in range(10 * samples):  # lost samples are skipped, within reason
            if len(got) == samples:
                break
            t += self.config.period
            self.clock.sleep_until(t)
            try:
                w = self.sensor.read()
            except (StaleData, SensorFault):  # a stall or a bad sample: skip it, as a cycle would
                continue
            if w is not None:
                got.append(w)
        if len(got) < samples:
            raise BackendError(f"tare got {len(got)} of {samples} F/T samples: is the sensor connected?")
        R, p = self.controller.tool_pose(q)
        self.chain.tare(got, R, p)
        self.clock.sleep_until(t + self.config.period)  # the first cycle then has a fresh sample

    @property
    def fault(self) -> Fault | None:
        return self.report.faults[-1] if self.state in (LoopState.STOPPING, LoopState.STOPPED) else None

    def reset(self) -> None:
        """Clear a latched fault and resume force control from where the arm is (bumpless); refused
        (BackendError) after a device or peer was lost, and before the safe stop has finished."""
        if self.state not in (LoopState.STOPPING, LoopState.STOPPED):
            return
        if self.fatal is not None:
            raise BackendError(f"no reset: {self.fatal.message} (a device or peer lost; the run ends)")
        if self.state is LoopState.STOPPING:  # resuming mid-stop would hand a moving arm back to the law
            raise BackendError("no reset while the safe stop is still braking the arm: reset once it is stopped")
        self._stop = None
        self._missing = self._streak = self._saturated = 0
        self._rejects.clear()
        self._distrusted = 0
        if self._last_js is not None:
            self._enable_holding(self._last_js.q)
        else:
            self.robot.enable()
        self.state = LoopState.RUNNING
        self._ramp = None

    # -- commands from other threads (Zenoh, signals): run by the loop between two cycles --------
    def submit(self, command: Callable[[], None]) -> None:
        """Run ``command`` in the loop's thread before its next cycle (thread-safe)."""
        self._commands.put(command)

    def set_force_reference(self, f_ref: Vec) -> None:
        """A new F_r (F_x, F_y, τ_z; in SE(3) six values in the task frame's axes), checked against the limits
        (ConfigError with the reason); the loop ramps to it from its next cycle."""
        f = self._checked_reference(f_ref)
        self.submit(lambda: setattr(self, "f_target", f))

    def _checked_reference(self, f_ref: Vec, task: bool = False) -> Vec:
        """``f_ref`` if the limits allow it (ConfigError with the reason if not); ``task``: the run's
        own F_r, whose direction every later one must stay near."""
        f = np.asarray(f_ref, dtype=float)
        n = self.task_dim
        if f.shape != (n,) or not np.all(np.isfinite(f)):
            axes = "F_x, F_y, τ_z" if n == 3 else "forces and moments in the task frame's axes"
            raise ConfigError(f"force reference must be {n} finite values ({axes}), got {f_ref!r}")
        fixed = [i for i, free in enumerate(self.controller.force_axes) if not free and f[i] != 0.0]
        if fixed:
            raise ConfigError(f"force reference {f.tolist()} refused: axes {fixed} are not force-controlled "
                              "(the task's modes): F_r must be 0 there")
        problem = self.limits.reference_problem(f, None if task else self.task_direction)
        if problem:
            raise ConfigError(f"force reference {f.tolist()} refused: {problem}")
        force = f[:2] if n == 3 else f[:3]
        if task and math.hypot(*force) > 0.0:
            self.task_direction = force / math.hypot(*force)
        return f

    def _run_commands(self) -> None:
        while True:
            try:
                command = self._commands.get_nowait()
            except queue.Empty:
                return
            try:
                command()
            except BackendError as exc:  # e.g. a reset the drives refuse: the fault stays
                log.error("command failed: %s", exc)

    def safe_stop(self, code: FaultCode, message: str, joint: int | None = None, **values: Any) -> None:
        """Latch a fault and begin the safe stop (also called from outside: commands, signals)."""
        fault = Fault(code, message, self.clock.now(), self._cycle, joint, values, self._history())
        fault.log()
        self.report.faults.append(fault)
        if self.state in (LoopState.RUNNING, LoopState.IDLE):
            self.state = LoopState.STOPPING
            self._stop = SafeStop(self.limits, self._tau, self.clock.now())

    # -- the cycle -----------------------------------------------------------------------------
    def run(self, f_ref: Vec, duration: float | None = None, cycles: int | None = None,
            should_stop: Callable[[], bool] | None = None) -> LoopReport:
        """Run cycles until ``duration`` [s] or ``cycles`` elapse or ``should_stop()`` is true — or a
        device or peer is lost (:attr:`fatal`) and the drives are disabled; a force reference the
        law's overshoot would take past the limits is refused (ConfigError) before anything moves."""
        f_target = self._checked_reference(f_ref, task=True)
        if self.state is LoopState.IDLE:
            self.start()
        T = self.config.period
        n_cycles = cycles if cycles is not None else (None if duration is None else round(duration / T))
        self.f_target = f_target
        gc_was_enabled = gc.isenabled()
        gc.freeze()   # what exists now is never scanned again
        gc.disable()  # young collections happen in the slack after a cycle, never inside one
        try:
            start = self.clock.now()
            grid = getattr(self.clock, "grid", None)  # a device-paced clock: deadlines on its ticks
            start = self.t_active = start if grid is None else float(grid(start))
            slot = 0  # deadlines are start + slot·T, never accumulated: no drift
            k = 0
            while (n_cycles is None or k < n_cycles) and not self._ended() and not (should_stop and should_stop()):
                deadline = start + slot * T
                self.clock.sleep_until(deadline)
                self._run_commands()
                self._one_cycle(deadline, self.f_target)
                k += 1
                slot += 1
                now = self.clock.now()
                if now > start + slot * T:
                    self.report.overruns += 1
                    self._streak += 1
                    missed = math.floor((now - start) / T) - slot  # whole periods already gone
                    self.report.missed_deadlines += missed
                    slot += missed
                    if self._streak == self.config.overrun_streak and self.state is LoopState.RUNNING:
                        self.safe_stop(FaultCode.OVERRUN_STREAK,
                                       f"{self._streak} deadlines missed in a row", streak=self._streak)
                else:
                    self._streak = 0
                    if start + slot * T - now > 0.5 * T:
                        gc.collect(1 if k % 1000 == 0 else 0)
        except BaseException as exc:
            # the loop itself failed (a bug, KeyboardInterrupt): nothing can be trusted to stop
            # the arm gently, so the drives go to their safe state at once
            fault = Fault(FaultCode.INTERNAL, f"control loop aborted: {exc!r}", self.clock.now(), self._cycle,
                          history=self._history())
            fault.log()
            self.report.faults.append(fault)
            self._disable()
            raise
        finally:
            gc.unfreeze()
            if gc_was_enabled:
                gc.enable()
        return self.report

    def _ended(self) -> bool:
        """A device or peer is lost and the arm is in its safe state: nothing is left to run."""
        return self.fatal is not None and self.state is LoopState.STOPPED

    def _one_cycle(self, deadline: float, f_target: Vec) -> None:
        t0 = self.clock.now()
        self._cycle += 1
        self.report.cycles += 1
        js = self._read_joints()
        sample = self._sample_sensor()
        c0 = time.perf_counter()  # compute: F/T chain, controller, supervisor — not device I/O
        if js is not None and self._usual(js, sample, f_target):
            fast = self._fast
            assert fast is not None
            compute = time.perf_counter() - c0
            self._write(fast.tau)
            self._finish(t0, deadline, compute, js, (fast.raw, fast.value, fast.rate), (fast.rho, fast.p_r))
            return
        terms = None if js is None else self.controller.evaluate(js.q, js.qd)
        task = self._process_wrench(sample, terms)
        out: TaskOutput | None = None
        tau: Vec | None = None
        if self.state is LoopState.RUNNING and js is not None and terms is not None and task is not None:
            decided = self._control(js, terms, task, f_target)
            if decided is not None:
                out, tau = decided
        if self.state is LoopState.STOPPING:
            tau = self._stopping(js, terms)
        elif self.state is LoopState.RUNNING and tau is None and terms is not None:
            # nothing usable yet: hold the arm against gravity, do not push
            tau = np.clip(terms.gravity, -self.limits.tau_max, self.limits.tau_max)
        compute = time.perf_counter() - c0
        if out is None:
            self._alpha = self._no_alpha  # holding or stopping: no commanded acceleration to predict with
        if tau is not None:
            self._write(tau)
        self._finish(t0, deadline, compute, js, None if task is None else (task.raw, task.value, task.rate),
                     None if out is None else (out.rho, out.p_r))

    def _usual(self, js: JointState, sample: Wrench | str | None, f_target: Vec) -> bool:
        """Run the cycle as one compiled call if it is a usual one (:mod:`nldamp.runtime.cycle`): force control
        running, a fresh joint state, a new sample, the filter initialised, no streak of late commands — and the
        call finds nothing unusual. False: nothing changed, the general path takes the cycle."""
        fast = self._fast
        if (fast is None or self.state is not LoopState.RUNNING or not self._js_fresh or self._ramp is None
                or not isinstance(sample, Wrench) or not fast.ready):
            return False
        timing = self.robot.timing
        if timing is not None and timing.streak >= self.config.late_streak:
            return False  # the general path stops on it
        delay, acting = self.robot.actuation() if self.robot.actuation_delay and self.config.predict_delay \
            else (0, 0)
        if fast.run(js.q, js.qd, sample.values, self._ramp.value, f_target, delay, acting, self.robot.writes,
                    self._alphas, self._alpha_write):
            return False
        # what the general path keeps of a usual cycle (_process_wrench, _control)
        self._missing = 0
        self._ft_status = FtStatus.FRESH
        self._trust(False)
        self._fast_sample = sample  # _last_task is made from the outputs only when the general path needs it
        self._alpha = fast.alpha
        if fast.damped:
            self.report.damped_cycles += 1
        self._saturated = 0
        self.report.compiled_cycles += 1
        return True

    def _held_task(self) -> TaskWrench | None:
        """The last task wrench the controller used: made from the compiled cycle's outputs (copies) if that cycle
        had it."""
        sample, fast = self._fast_sample, self._fast
        if sample is not None and fast is not None:
            self._last_task = TaskWrench(fast.value.copy(), fast.rate.copy(), fast.raw.copy(), True, sample.stamp,
                                         sample.seq, fast.d2.copy(), False)
            self._fast_sample = None
        return self._last_task

    def _trust(self, distrusted: bool) -> None:
        """One new sample into the window of the filter's distrust (REJECT_WINDOW samples)."""
        if len(self._rejects) == REJECT_WINDOW:
            self._distrusted -= self._rejects[0]  # the oldest leaves the window
        self._rejects.append(distrusted)
        self._distrusted += distrusted

    def _read_joints(self) -> JointState | None:
        self._js_fresh = False
        try:
            js = self.robot.read()
        except StaleData as exc:
            self._fault_once(FaultCode.JOINT_STALE, str(exc))
            return self._last_js
        except BackendError as exc:
            self._backend_fault("joint state", exc)
            return self._last_js
        self._last_js, self._js_fresh = js, True
        if self.state is LoopState.RUNNING:
            bad = check_state(self.limits, js.q, js.qd)
            if bad:
                self.safe_stop(bad[0], bad[2], bad[1], q=js.q.tolist(), qd=js.qd.tolist())
        return js

    def _sample_sensor(self) -> Wrench | str | None:
        """A new F/T sample; None if there is none; the reason if the sample is unusable."""
        try:
            return self.sensor.read()
        except SensorFault as exc:
            return str(exc)
        except StaleData:
            return None
        except BackendError as exc:
            self._backend_fault("F/T sensor", exc)
            return None

    def _process_wrench(self, sample: Wrench | str | None, terms: TaskTerms | None) -> TaskWrench | None:
        """The task wrench to control with: a new accepted sample, else the last one held —
        never zeros. Faults when samples stay missing, invalid or rejected."""
        if not isinstance(sample, Wrench) or terms is None:
            self._ft_status = FtStatus.INVALID if isinstance(sample, str) else FtStatus.MISSING
            self._missing += 1
            self.report.ft_missing += 1
            if self._missing > self.config.ft_max_missing:
                invalid = isinstance(sample, str)
                self._fault_once(FaultCode.FT_INVALID if invalid else FaultCode.FT_MISSING,
                                 sample if isinstance(sample, str) else
                                 f"no F/T sample for {self._missing} periods", periods=self._missing)
            return self._held_task()
        self._missing = 0
        task = self.chain.process(sample, terms.rotation, terms.position)
        self._ft_status = FtStatus.FRESH if task.accepted else FtStatus.REJECTED
        self._trust((not task.accepted) or task.reinit)
        if not task.accepted:
            self.report.ft_rejected += 1
            held = self._held_task()
            if held is not None and not np.all(np.isfinite(task.value)):
                return held
        recent = self._distrusted
        if recent > REJECT_SHARE * REJECT_WINDOW:
            self._fault_once(FaultCode.FT_REJECTED, f"the filter distrusted {recent} of the last {REJECT_WINDOW} "
                             "F/T samples (gate rejections and re-initialisations)", distrusted=recent)
        self._last_task, self._fast_sample = task, None
        if self.state is LoopState.RUNNING:
            bad = check_wrench(self.limits, task.raw)
            if bad:
                self.safe_stop(bad[0], bad[2], bad[1], wrench=task.raw.tolist())
        return task

    def _control(self, js: JointState, terms: TaskTerms, task: TaskWrench,
                 f_target: Vec) -> tuple[TaskOutput, Vec] | None:
        """The controller's output and the torque to write (clipped to the limit), or None after a fault."""
        if self._ramp is None:  # activation: bumpless reference, F_r ramps from the measured force
            self.controller.reset(js.q, js.qd)
            self._ramp = RateLimiter(self.controller.reference_of(task.value), self.config.force_ramp)
            self._alpha = np.zeros_like(js.q)
        f_ref = self._ramp.step(f_target, self.config.period)
        q, qd = js.q, js.qd
        timing = self.robot.timing
        if timing is not None and timing.streak >= self.config.late_streak:
            self.safe_stop(FaultCode.COMMAND_LATE_STREAK, f"{timing.streak} torque commands in a row missed the tick "
                           f"they were due at ({timing.late} late in all; measured delay {timing.delay} periods)",
                           streak=timing.streak, late=timing.late, delay=timing.delay)
            return None
        if self.robot.actuation_delay and self.config.predict_delay:
            # the torque written now acts d periods later: control the state it will meet there, predicted
            # under the acceleration of the writes that act on the way (q̈ = α on the model) — the ones the
            # device applies, not the latest commanded: after a late command the one before it still acts
            q, qd = self._predicted(q, qd)
            terms = self.controller.evaluate(q, qd)
        out = self.controller.step(q, qd, task.value, f_ref, terms, f_rate=task.rate)
        k, j = torque_problems(self.limits, out.tau)
        if k is not None:  # a law's bug: clipped, an inf would be written as the full torque limit
            self.safe_stop(FaultCode.TORQUE_LIMIT, f"joint {k + 1}: the controller's torque {out.tau[k]} is not "
                           f"finite: never written, a safe stop from the last torque", k, tau=out.tau.tolist())
            return None
        if out.alpha is not None:
            self._alpha = out.alpha
        if out.damped:
            self.report.damped_cycles += 1
        if j is None:
            self._saturated = 0
            return out, out.tau
        self._saturated += 1
        self.report.saturated_cycles += 1
        if self._saturated * self.config.period > self.limits.saturation_time:
            self.safe_stop(FaultCode.TORQUE_LIMIT, f"joint {j + 1} torque saturated at the limit "
                           f"{self.limits.tau_max[j]:.2f} N m for {self._saturated} cycles (asked "
                           f"{out.tau[j]:.2f} N m)", j, tau=out.tau.tolist())
            return None
        clipped = np.clip(out.tau, -self.limits.tau_max, self.limits.tau_max)
        if self.robot.actuation_delay:  # the acceleration the clipped torque gives, for the prediction
            self._alpha = self._alpha + np.linalg.solve(terms.mass, clipped - out.tau)
        return out, clipped

    def _predicted(self, q: Vec, qd: Vec) -> tuple[Vec, Vec]:
        """The joint state at the tick the next write acts at (``Robot.actuation``), one period at a time under
        the α of the write acting over each (zero for the holding torque, or a write no longer kept)."""
        delay, acting = self.robot.actuation()
        T = self.config.period
        last = self.robot.writes
        for ahead in range(acting, acting + delay):
            w = min(ahead, last)  # the writes not yet acting are taken to act in turn; none beyond the latest
            i = w % ALPHAS_KEPT
            alpha = self._alphas[i] if w > 0 and self._alpha_write[i] == w else self._no_alpha
            q = q + T * qd + 0.5 * T * T * alpha
            qd = qd + T * alpha
        return q, qd

    def _stopping(self, js: JointState | None, terms: TaskTerms | None) -> Vec | None:
        """The safe-stop torque; disables the drives once the arm is at rest — or at once when the
        joint state is stale: damping a velocity that is no longer measured would push, not brake."""
        if self._stop is None:
            return None
        if js is None or terms is None or not self._js_fresh:
            self._disable()
            return None
        t = self.clock.now()
        tau = self._stop.torque(t, terms.gravity, js.qd)
        if self._stop.done(t, js.qd):
            self._disable()
            return None
        return tau

    def _disable(self) -> None:
        try:
            self.robot.disable()
        except BackendError as exc:  # nothing more can be done from here; say so
            log.error("disabling the drives failed: %s", exc)
        self.state = LoopState.STOPPED

    def _write(self, tau: Vec) -> None:
        self._tau = np.asarray(tau, dtype=float)
        if not self.robot.enabled:
            return
        try:
            self.robot.write(self._tau)
            w = self.robot.writes  # the α that goes with this write, for the prediction of the cycles to come
            self._alphas[w % ALPHAS_KEPT] = self._alpha
            self._alpha_write[w % ALPHAS_KEPT] = w
        except BackendError as exc:
            self._backend_fault("torque write", exc)
            self._disable()

    def _backend_fault(self, what: str, exc: BackendError) -> None:
        """A device failed; a DeviceFault (EMCY, lost heartbeat, bus-off …, latched by the backend
        too) brings its kind, joint and values into the record. A device or peer lost is recorded
        even when the loop is stopped for another fault already: it is why the run ends."""
        code = FaultCode.PEER_LOST if isinstance(exc, PeerLost) else FaultCode.BACKEND
        joint, values = (exc.joint, {"kind": exc.kind, **exc.values}) if isinstance(exc, DeviceFault) else (None, {})
        if not isinstance(exc, PeerLost | DeviceLost):
            self._fault_once(code, f"{what}: {exc}", joint, **values)
        elif self.fatal is None:
            self.safe_stop(code, f"{what}: {exc}", joint, **values)
            self.fatal = self.report.faults[-1]
            log.error("a device or peer is lost, which no reset clears: the run ends once the drives are disabled")

    def _fault_once(self, code: FaultCode, message: str, joint: int | None = None, **values: Any) -> None:
        """Raise a fault unless the loop is already stopping for one."""
        if self.state in (LoopState.RUNNING, LoopState.IDLE):
            self.safe_stop(code, message, joint, **values)

    # -- ring buffer ---------------------------------------------------------------------------
    def _finish(self, t: float, deadline: float, compute: float, js: JointState | None,
                task: tuple[Vec, Vec, Vec] | None, out: tuple[Vec, Vec] | None) -> None:
        """The cycle's timing into the report and its row into the ring buffer: ``task`` the task wrench (raw,
        filtered, its rate), ``out`` the controller's (ρ, p_r), None for what the cycle did not have (NaN in the
        row: a row is never half old). f_raw is the new sample's (NaN when none arrived: ``ft`` says why), f_meas
        and f_rate what the controller used (held over missing samples), q/qd the joint state used."""
        self.report.period_error.append(t - deadline)
        self.report.compute.append(compute)
        ft = self._ft_status
        i = self._ring.write(
            self._cycle, t, t - deadline, compute, self.state, ft, None if js is None else js.q,
            None if js is None else js.qd, task[0] if task is not None and ft in _NEW_SAMPLE else None,
            None if task is None else task[1], None if task is None else task[2],
            (self._ramp.value if self._ramp else 0.0) if out is not None else None,
            None if out is None else out[0], None if out is None else out[1], self._tau)
        if self.observer is not None:
            self.observer(self._ring[i])

    def _history(self) -> np.ndarray:
        """The ring buffer's cycles, oldest first (a copy)."""
        return self._ring.history()
