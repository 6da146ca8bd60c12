"""The paper scenario as a control session: F/T chain, controller, supervisor, clock and loop on a
backend's devices — the in-process simulator's (:func:`sim_session`, ``nldamp run --backend sim``)
or any other's (:func:`backend_session`, e.g. CAN devices served by ``nldamp can-sim``).

The same :class:`~nldamp.runtime.loop.ControlLoop` runs whatever the backend; this is where the
scenario's side is assembled (the runtime itself never imports the simulator).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np

from nldamp.clock import Clock, LockstepClock, RealTimeClock
from nldamp.control.controller import ForceController
from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import ForceMetrics
from nldamp.control.position import PositionGains
from nldamp.errors import BackendError
from nldamp.ft.chain import ChainParams, WrenchChain
from nldamp.ft.filters import KalmanParams, PassThrough, TaskFilter, WrenchKalman
from nldamp.hal import registry
from nldamp.hal.base import ForceSensor, Robot
from nldamp.model.base import ArmModel
from nldamp.runtime.loop import ControlLoop, LoopConfig
from nldamp.runtime.safety import SafetyLimits
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, periods, scenario_inner_gains, trace_metrics
from nldamp.sim.sensor import REAL_SENSOR, SensorModel
from nldamp.sim.world import SimWorld


def paper_limits(n: int) -> SafetyLimits:
    """Limits that leave the paper's study untouched but catch anything far outside it.

    The paper's arm is ideal: at impact the nonlinear controller asks for up to 6.8 kN m on joint
    1 (ρ jumps to α and brakes the reference at ≈ 360 m/s²), 8.5 kN m with the real sensor's
    sample of delay, and about 400 N m more per 100 µs of latency in real time; the limit is
    10 kN m, and a command above it is clipped for up to saturation_time before it is a fault.
    The stop damping [N m s/rad] brings the arm to rest in a few tenths of a second.
    """
    damping = np.array([200.0, 100.0, 20.0])[:n] if n <= 3 else 50.0
    return SafetyLimits.make(n, q_min=-math.pi, q_max=math.pi, qd_max=5.0, tau_max=10_000.0, max_force=150.0,
                             max_moment=20.0, stop_damping=damping)


def make_loop(robot: Robot, sensor: ForceSensor, model: ArmModel, law: ForceLaw, inner: PositionGains,
              clock: Clock, config: LoopConfig, limits: SafetyLimits, filt: TaskFilter,
              chain: ChainParams | None = None) -> ControlLoop:
    """The loop for any backend."""
    controller = ForceController(model, law, inner, config.period)
    return ControlLoop(robot, sensor, controller, WrenchChain(chain or ChainParams(), filt), clock, limits,
                       config)


def paper_loop(scenario: Scenario, law: ForceLaw, robot: Robot, sensor: ForceSensor, clock: Clock,
               rate_hz: float, ideal: bool = False, force_ramp: float | None = None,
               observer: Callable[[np.void], None] | None = None, limits: SafetyLimits | None = None,
               model: ArmModel | None = None, chain: ChainParams | None = None) -> ControlLoop:
    """The loop of the paper scenario on any backend's devices.

    ideal: no filter, F_r stepped, no tare — the settings of ``nldamp simulate --rate``; else the
    Kalman filter, F_r ramped and the sensor tared at start. limits: default :func:`paper_limits`.
    model: the controller's arm model (default the scenario's closed-form arm; e.g. a URDF one).
    chain: the sensor's mounting and the tool it carries (default: neither).
    """
    period, _ = periods(scenario, rate_hz)
    ramp = force_ramp if force_ramp is not None else (math.inf if ideal else LoopConfig.force_ramp)
    config = LoopConfig(rate_hz=1.0 / period, force_ramp=ramp, tare_samples=0 if ideal else 100)
    filt: TaskFilter = PassThrough(3) if ideal else WrenchKalman(KalmanParams(period=period))
    inner = scenario_inner_gains(scenario, config.rate_hz).gains
    loop = make_loop(robot, sensor, model or scenario.arm, law, inner, clock, config,
                     limits or paper_limits(scenario.arm.n_joints), filt, chain)
    loop.observer = observer
    return loop


class MeasuredTrace:
    """A loop observer keeping each cycle's time and measured task wrench (f_raw; a cycle without
    a new sample holds the last one) — the force response where no plant trace exists."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.w: list[np.ndarray] = []

    def __call__(self, row: np.void) -> None:
        w = row["f_raw"]
        if np.all(np.isfinite(w)):
            self.t.append(float(row["t"]))
            self.w.append(np.array(w))

    def metrics(self, scenario: Scenario, t0: float) -> ForceMetrics:
        if not self.t:
            raise BackendError("no F/T sample was recorded: nothing to measure")
        t = np.array(self.t)
        keep = t >= t0 - 1e-12
        return trace_metrics(scenario, t[keep] - t0, np.array(self.w)[keep])


@dataclass
class Session:
    """The paper scenario on a backend: run it, get the force metrics.

    With a world (the in-process simulator) the metrics are the plant's, at the plant rate; else
    those of the force the sensor measured, at the control rate (:class:`MeasuredTrace`).
    """

    scenario: Scenario
    loop: ControlLoop
    clock: Clock
    world: SimWorld | None = None
    trace: MeasuredTrace | None = None

    def run(self, should_stop: Callable[[], bool] | None = None, until_stopped: bool = False) -> ForceMetrics:
        """Run the scenario's duration — or, ``until_stopped``, as long as ``should_stop()`` is
        false (a service) — through the loop; metrics from the loop's first cycle on (a tare before
        it takes time with the drives off)."""
        self.loop.run(self.scenario.f_ref, duration=None if until_stopped else self.scenario.duration,
                      should_stop=should_stop)
        t0 = self.loop.t_active
        if self.world is None:
            assert self.trace is not None
            return self.trace.metrics(self.scenario, t0)
        ran = self.loop.report.cycles * self.loop.config.period if until_stopped else self.scenario.duration
        self.world.advance_to(t0 + ran)  # the last period's plant steps
        t, _, w = self.world.trace()
        keep = t >= t0 - 1e-12
        return trace_metrics(self.scenario, t[keep] - t0, w[keep])

    def close(self) -> None:
        try:
            self.loop.robot.close()
        finally:
            self.loop.sensor.close()


def backend_session(scenario: Scenario, law: ForceLaw, robot: Robot, sensor: ForceSensor, clock: Clock,
                    rate_hz: float, ideal: bool = False, limits: SafetyLimits | None = None,
                    model: ArmModel | None = None, chain: ChainParams | None = None) -> Session:
    """The paper scenario on a backend's devices, measured by its sensor (``chain``: its mounting
    and tool, as :func:`paper_loop`)."""
    trace = MeasuredTrace()
    loop = paper_loop(scenario, law, robot, sensor, clock, rate_hz, ideal, observer=trace, limits=limits,
                      model=model, chain=chain)
    return Session(scenario, loop, clock, trace=trace)


def sim_session(scenario: Scenario, law: ForceLaw, rate_hz: float, lockstep: bool = True,
                ideal: bool = False, force_ramp: float | None = None, seed: int = 0,
                limits: SafetyLimits | None = None, model: ArmModel | None = None) -> Session:
    """The paper scenario through the in-process backend.

    ideal: the sensor reads the contact wrench exactly, no filter, F_r stepped — the settings of
    ``nldamp simulate --rate``, which this then reproduces sample for sample. Otherwise the sensor
    is a real one (:data:`REAL_SENSOR`: data-sheet noise, a bias the loop tares away at start, one
    sample of delay), the task wrench goes through the Kalman filter, and F_r ramps.
    """
    period, _ = periods(scenario, rate_hz)
    clock: Clock = LockstepClock() if lockstep else RealTimeClock()
    sensor_model = SensorModel() if ideal else replace(REAL_SENSOR, seed=seed)
    plant = Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt)
    world = SimWorld(plant, sensor=sensor_model)
    # stale after more than 3 periods (3.5: clear of rounding at exactly 3)
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 * period)
    loop = paper_loop(scenario, law, robot, sensor, clock, rate_hz, ideal, force_ramp, limits=limits, model=model)
    return Session(scenario, loop, clock, world=world)
