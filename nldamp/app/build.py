"""The composition root: a :class:`~nldamp.app.spec.RunSpec` → the loop with its backends and clock
(docs/architecture.md).

:func:`open_session` opens what the spec's backend says — the in-process simulator
(:func:`sim_session`), the Zenoh simulator process or CiA 402 drives and an ATI sensor on SocketCAN
(:func:`backend_session`, e.g. ``nldamp sim``, ``nldamp can-sim``) — and puts the same
:class:`~nldamp.runtime.loop.ControlLoop` on it: F/T chain, controller, supervisor and clock
(:func:`paper_loop`). The runtime never imports the simulator; this is where the two meet. A named URDF arm
in SE(3) (``spec.robot.arm``) gets its loop from :mod:`nldamp.app.spatial_build` (:func:`open_spatial_session`).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from nldamp.app import spatial_build
from nldamp.app.devices import sensor_model
from nldamp.app.session import MeasuredTrace, Session
from nldamp.app.spec import RunSpec
from nldamp.clock import Clock, LockstepClock, RealTimeClock, TickedClock
from nldamp.control.controller import ForceController
from nldamp.control.force_loop import ForceLaw
from nldamp.control.position import PositionGains
from nldamp.errors import ConfigError
from nldamp.ft.chain import ChainParams, WrenchChain
from nldamp.ft.filters import KalmanParams, PassThrough, TaskFilter, WrenchKalman
from nldamp.ft.frames import SensorMounting, ToolLoad
from nldamp.hal import registry
from nldamp.hal.base import ForceSensor, Robot
from nldamp.hal.can.config import CanConfig
from nldamp.model.base import ArmModel
from nldamp.runtime.loop import ControlLoop, LoopConfig
from nldamp.runtime.safety import SafetyLimits
from nldamp.runtime.tasks import SPATIAL_COMPONENTS
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, periods, scenario_inner_gains
from nldamp.sim.spatial_scenario import SpatialScenario
from nldamp.sim.spatial_scenario import periods as spatial_periods
from nldamp.sim.world import SimWorld


def paper_limits(n: int) -> SafetyLimits:
    """Limits that leave the paper's study untouched but catch anything far outside it.

    The paper's arm is ideal: at impact the nonlinear controller asks for up to 6.8 kN m on joint
    1 (ρ jumps to α and brakes the reference at ≈ 360 m/s²), 8.5 kN m with the real sensor's
    sample of delay, and about 400 N m more per 100 µs of latency in real time; the limit is
    10 kN m, and a command above it is clipped for up to saturation_time before it is a fault.
    The stop damping [N m s/rad] brings the arm to rest in a few tenths of a second. On CAN the
    drives' own peak torques bound it further (:func:`open_session`).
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
               model: ArmModel | None = None, chain: ChainParams | None = None,
               kalman: KalmanParams | None = None) -> ControlLoop:
    """The loop of the paper scenario on any backend's devices.

    ideal: no filter, F_r stepped, no tare — the settings of ``nldamp simulate --rate``; else the
    Kalman filter (``kalman``, default :class:`~nldamp.ft.filters.KalmanParams`'s at the period),
    F_r ramped and the sensor tared at start. limits: default :func:`paper_limits`.
    model: the controller's arm model (default the scenario's closed-form arm; e.g. a URDF one).
    chain: the sensor's mounting and the tool it carries (default: neither).
    """
    period, _ = periods(scenario, rate_hz)
    ramp = force_ramp if force_ramp is not None else (math.inf if ideal else LoopConfig.force_ramp)
    config = LoopConfig(rate_hz=1.0 / period, force_ramp=ramp, tare_samples=0 if ideal else 100)
    if kalman is not None and kalman.period != period:
        raise ConfigError(f"the Kalman filter's period {kalman.period:g} s is not the loop's {period:g} s")
    filt: TaskFilter = PassThrough(3) if ideal else WrenchKalman(kalman or KalmanParams(period=period))
    inner = scenario_inner_gains(scenario, config.rate_hz).gains
    loop = make_loop(robot, sensor, model or scenario.arm, law, inner, clock, config,
                     limits or paper_limits(scenario.arm.n_joints), filt, chain)
    loop.observer = observer
    return loop


def backend_session(scenario: Scenario, law: ForceLaw, robot: Robot, sensor: ForceSensor, clock: Clock,
                    rate_hz: float, ideal: bool = False, limits: SafetyLimits | None = None,
                    model: ArmModel | None = None, chain: ChainParams | None = None,
                    kalman: KalmanParams | None = None) -> Session:
    """The paper scenario on a backend's devices, measured by its sensor (``chain``: its mounting
    and tool; ``kalman``: the filter's noise, as :func:`paper_loop`)."""
    trace = MeasuredTrace()
    loop = paper_loop(scenario, law, robot, sensor, clock, rate_hz, ideal, observer=trace, limits=limits,
                      model=model, chain=chain, kalman=kalman)
    return Session(scenario, loop, clock, trace=trace)


def sim_clock(lockstep: bool, period: float) -> Clock:
    """The in-process simulator's clock: lockstep time, or real time ticking every control period — the world
    sampled and actuated at the ticks the loop's deadlines are on, so that the plant's time of a real-time run is
    the lockstep run's (:class:`~nldamp.clock.TickedClock`)."""
    return LockstepClock() if lockstep else TickedClock(period)


def sim_session(scenario: Scenario, law: ForceLaw, rate_hz: float, lockstep: bool = True,
                ideal: bool = False, force_ramp: float | None = None, seed: int = 0,
                limits: SafetyLimits | None = None, model: ArmModel | None = None,
                chain: ChainParams | None = None, kalman: KalmanParams | None = None) -> Session:
    """The paper scenario through the in-process backend.

    ideal: the sensor reads the contact wrench exactly, no filter, F_r stepped — the settings of
    ``nldamp simulate --rate``, which this then reproduces sample for sample. Otherwise the sensor
    is a real one (:data:`~nldamp.sim.sensor.REAL_SENSOR`: data-sheet noise, a bias the loop tares
    away at start, one sample of delay), the task wrench goes through the Kalman filter, and F_r ramps.
    chain: the sensor's mounting and tool, on the simulated arm and in the loop (default: neither).
    """
    period, _ = periods(scenario, rate_hz)
    clock = sim_clock(lockstep, period)
    plant = Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt)
    world = SimWorld(plant, *_carried(chain), sensor=sensor_model(ideal, seed))
    # stale after more than 3 periods (3.5: clear of rounding at exactly 3)
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 * period)
    loop = paper_loop(scenario, law, robot, sensor, clock, rate_hz, ideal, force_ramp, limits=limits, model=model,
                      chain=chain, kalman=kalman)
    return Session(scenario, loop, clock, world=world)


def spatial_sim_session(scenario: SpatialScenario, law: ForceLaw, rate_hz: float, lockstep: bool = True,
                        ideal: bool = False, seed: int = 0, chain: ChainParams | None = None,
                        kalman: KalmanParams | None = None, limits: SafetyLimits | None = None) -> Session:
    """An SE(3) table scenario through the in-process backend, as :func:`sim_session` (ideal: the settings of
    :func:`~nldamp.sim.spatial_scenario.simulate_spatial`, which this then reproduces); limits: default the
    URDF's (:func:`nldamp.app.spatial_build.urdf_limits`)."""
    period, _ = spatial_periods(scenario, rate_hz)
    chain = chain or ChainParams(components=SPATIAL_COMPONENTS, tool=ToolLoad(gravity=(0.0, 0.0, -9.81)))
    clock = sim_clock(lockstep, period)
    world = spatial_build.spatial_world(scenario, chain, sensor_model(ideal, seed))
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 * period)
    loop = spatial_build.spatial_loop(scenario, law, robot, sensor, clock, rate_hz, ideal, chain, kalman, limits)
    return Session(scenario, loop, clock, world=world)


def spatial_backend_session(spec: RunSpec, scenario: SpatialScenario, robot: Robot, sensor: ForceSensor,
                            clock: Clock, limits: SafetyLimits) -> Session:
    """The spec's SE(3) run on a backend's devices (Zenoh, CAN), measured by its sensor."""
    rate = spec.loop.rate
    assert rate is not None  # open_spatial_session's
    period, _ = spatial_periods(scenario, rate)
    law, chain = spec.controller.law(6), spatial_build.chain_params(spec)
    trace = MeasuredTrace()
    loop = spatial_build.spatial_loop(scenario, law, robot, sensor, clock, rate, spec.backend.ideal, chain,
                                      spatial_build.kalman(spec.sensor, period), limits, observer=trace)
    return Session(scenario, loop, clock, trace=trace)


def open_spatial_session(spec: RunSpec) -> Session:
    """The spec's run of a URDF arm in SE(3) (:mod:`nldamp.app.spatial_build`), ready to run; what it does not take
    yet is refused before anything opens."""
    spatial_build.check(spec)
    rate = spec.loop.rate
    if rate is None:
        raise ConfigError("a run needs a control rate (loop.rate), e.g. 1000 Hz")
    scenario = spatial_build.arm_scenario(spec)
    period, _ = spatial_periods(scenario, rate)
    law, chain = spec.controller.law(6), spatial_build.chain_params(spec)
    kalman, limits = spatial_build.kalman(spec.sensor, period), spatial_build.limits(spec, scenario)
    problem = limits.reference_problem(scenario.f_ref)
    if problem:
        raise ConfigError(f"the task's force: {problem}")
    b, lockstep = spec.backend, spec.loop.lockstep
    if b.kind == "sim":
        return spatial_sim_session(scenario, law, rate, lockstep, b.ideal, b.seed, chain, kalman, limits)
    robot, sensor, clock, config = _open_devices(spec, scenario.arm.n_joints, scenario.arm.name, period)
    if config is not None:
        limits = within_drives(limits, config)
    try:
        return spatial_backend_session(spec, scenario, robot, sensor, clock, limits)
    except BaseException:
        robot.close()
        sensor.close()
        raise


def _open_devices(spec: RunSpec, n: int, arm: str, period: float) -> tuple[Robot, ForceSensor, Clock, CanConfig | None]:
    """The spec's Zenoh or CAN devices for an arm of ``n`` joints, the clock its loop runs on, and the CAN config
    (None on Zenoh); a drive count other than ``n`` is refused before the bus is opened."""
    lockstep = spec.loop.lockstep
    clock: Clock = LockstepClock() if lockstep else RealTimeClock()
    if spec.backend.kind == "zenoh":  # in real time, on the simulator's ticks
        robot, sensor = registry.get("zenoh").open(
            clock=clock if lockstep else None, realtime=not lockstep, connect=spec.zenoh.connect,
            robot=spec.robot.id, n_joints=n, max_age=3.5 * period, zenoh_config=spec.zenoh.config,
            **({} if lockstep else {"period": period}))
        return robot, sensor, robot.clock, None
    c, config = spec.can, spec.can_config(period)
    if len(config.joints) != n:
        raise ConfigError(f"the CAN backend has {len(config.joints)} drives for the {n} joints of {arm}: one "
                          "[[robot.joints]] (node, bus, scale) per joint")
    robot, sensor = registry.get("can").open(
        config=config, clock=clock, interface=c.interface, channel=list(c.channels), bitrate=c.bitrate,
        allow_overload=c.allow_overload)
    return robot, sensor, clock, config


def _carried(chain: ChainParams | None) -> tuple[SensorMounting | None, ToolLoad | None]:
    """What a simulated arm's sensor is mounted as and carries."""
    return (None, None) if chain is None else (chain.mounting, chain.tool)


def within_drives(limits: SafetyLimits, config: CanConfig) -> SafetyLimits:
    """``limits`` with each joint's torque limit at most what its drive can be asked for (its peak:
    32 767 ‰ of rated torque): the supervisor must see the saturation the drive would hide."""
    peak = np.array([j.scale.peak_torque for j in config.joints])
    return replace(limits, tau_max=np.minimum(limits.tau_max, peak))


def open_session(spec: RunSpec) -> Session:
    """The spec's run on its backend, ready to run; a backend opened here is closed again if the rest fails."""
    if spec.robot.spatial:
        return open_spatial_session(spec)
    scenario, law, lockstep = spec.scenario(), spec.controller.law(), spec.loop.lockstep
    rate = spec.loop.rate
    if rate is None:
        raise ConfigError("a run needs a control rate (loop.rate), e.g. 1000 Hz; the plant rate is for the studies")
    limits = None if spec.limits is None else spec.limits.safety_limits(scenario.arm.n_joints)
    # the loop refuses such an F_r too, but only in run(): with the devices and Zenoh open by then
    problem = (limits or paper_limits(scenario.arm.n_joints)).reference_problem(scenario.f_ref)
    if problem:
        raise ConfigError(f"the task's force: {problem}")
    model = spec.robot.arm_model()
    period, _ = periods(scenario, rate)
    chain, kalman = spec.chain(), spec.sensor.kalman(period)
    b = spec.backend
    if b.kind == "sim":
        return sim_session(scenario, law, rate, lockstep=lockstep, ideal=b.ideal, seed=b.seed, limits=limits,
                           model=model, chain=chain, kalman=kalman)
    robot, sensor, clock, config = _open_devices(spec, scenario.arm.n_joints, "the arm", period)
    if config is not None:
        limits = within_drives(limits or paper_limits(scenario.arm.n_joints), config)
    try:
        return backend_session(scenario, law, robot, sensor, clock, rate, ideal=b.ideal, limits=limits, model=model,
                               chain=chain, kalman=kalman)
    except BaseException:
        robot.close()
        sensor.close()
        raise
