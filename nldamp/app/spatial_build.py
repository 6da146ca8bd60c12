"""The parts of a named URDF arm's run in SE(3) (``nldamp run --arm ur5|panda``, ``nldamp sim --arm …``), which
:mod:`nldamp.app.build` and :mod:`nldamp.app.devices` put together.

The same :class:`~nldamp.runtime.loop.ControlLoop` as the planar arm's (:mod:`nldamp.app.build`), here with

- the table scenario of :func:`nldamp.sim.spatial_scenario.table_scenario` (variant A: the tool face parallel to
  the table, F_r = |F| along the inward normal, the other axes held) at the spec's gap, force, stiffness,
  duration and direction (the table's inward normal and the task frame's z; straight down if not given), and its
  controller (:func:`nldamp.sim.spatial_scenario.controller`: the paper's inner gains on six
  axes, the Panda's null-space posture) under the spec's law on six axes (a preset and its overrides, one value or
  six: :meth:`nldamp.app.spec.ControllerSpec.law`);
- the F/T chain on all six components of the wrench, through the Kalman filter with six axes (or, ideal, none);
- the limits of the URDF (joint range, speed, effort; :attr:`nldamp.model.spatial.SpatialArm.limits`) with the
  paper's force and moment limits on |F| and |τ|;
- the simulated arm (in-process, :func:`nldamp.app.build.spatial_sim_session`, or in ``nldamp sim``): a
  :class:`~nldamp.sim.spatial_plant.SpatialPlant` on the table in a :class:`~nldamp.sim.world.SimWorld`.

The arm is a named one (``ur5``, ``panda``) or, from a config file, any URDF (``arm = "urdf"``); the start pose
the task's q0 if given, else the named arm's. A config file's limits narrow the URDF's (:func:`limits`), never widen
them. On the CAN backend the drives are the config file's [[robot.joints]]. What is not there yet is refused before
anything opens: a tilt without variant B, a planar model.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path

import numpy as np

from nldamp.app.spec import LimitsSpec, RunSpec, SensorSpec, TaskSpec
from nldamp.clock import Clock
from nldamp.control.force_loop import ForceLaw
from nldamp.errors import ConfigError
from nldamp.ft.chain import ChainParams, WrenchChain
from nldamp.ft.filters import (
    DEFAULT_ACCEL_PSD,
    EXAMPLE_NOISE_STD_TASK,
    KalmanParams,
    PassThrough,
    TaskFilter,
    WrenchKalman,
)
from nldamp.ft.frames import ToolLoad
from nldamp.hal.base import ForceSensor, Robot
from nldamp.model.base import Vec
from nldamp.model.robots import load_robot, robot_spec
from nldamp.model.spatial import SpatialArm
from nldamp.runtime.loop import ControlLoop, LoopConfig
from nldamp.runtime.safety import SafetyLimits
from nldamp.runtime.tasks import SPATIAL_COMPONENTS
from nldamp.sim.sensor import SensorModel
from nldamp.sim.spatial_plant import SpatialPlant
from nldamp.sim.spatial_scenario import DOWN, SpatialScenario, controller, periods, table_scenario
from nldamp.sim.world import SimWorld

#: the Kalman filter's noise on the 6-D wrench (F_x, F_y, F_z [N], τ_x, τ_y, τ_z [N m]) and the spectral density of
#: its second derivative: the planar defaults' force and moment values on every force and every moment axis
NOISE_STD_6 = (EXAMPLE_NOISE_STD_TASK[0],) * 3 + (EXAMPLE_NOISE_STD_TASK[2],) * 3
ACCEL_PSD_6 = (DEFAULT_ACCEL_PSD[0],) * 3 + (DEFAULT_ACCEL_PSD[2],) * 3
#: D of the safe stop, every joint [N m s/rad]: the UR5's shoulder (≈ 3 kg m² about it) comes to rest in about
#: 0.15 s, and on the Panda's wrists (12 N m) it is clipped at the URDF effort
STOP_DAMPING = 20.0
#: the paper's limits on the contact wrench, here on |F| [N] and |τ| [N m] (nldamp.app.build.paper_limits)
MAX_FORCE, MAX_MOMENT = 150.0, 20.0


def check(spec: RunSpec) -> None:
    """Refuse, naming it, what the SE(3) run of ``spec.robot.arm`` does not take (yet); changes nothing."""
    arm, given = spec.robot.arm, []
    if spec.backend.kind == "can" and spec.can.scales is None:
        raise ConfigError(f"arm {arm} on the CAN backend: each joint's drive (node, bus, scale) comes from a config "
                          f"file's [[robot.joints]] (docs/can.md): nldamp run --config FILE")
    spec.controller.law(6)  # gains of one value or six (the task frame's axes)
    t, default = spec.task, TaskSpec()
    if t.direction is not None and len(t.direction) != 3:
        given.append("a planar task's direction (x, y): an SE(3) arm's is the table's inward normal (x, y, z)")
    if t.tilt != default.tilt and t.variant == "A":
        given.append("a tilt without variant B, whose tool face it tilts (--tilt; --variant B)")
    if spec.robot.model != "planar":
        given.append("a URDF model for the planar arm (robot.model)")
    if given:
        raise ConfigError(f"arm {arm} runs the fixed table scenario of docs/se3.md: drop "
                          + "; ".join(given))


def load_arm(spec: RunSpec) -> tuple[SpatialArm, Vec]:
    """The spec's SE(3) arm — named (:mod:`nldamp.model.robots`), or arm = urdf: its file at its tool frame with its
    locked joints — and the start pose: the task's q0, else the named arm's."""
    r, q0 = spec.robot, spec.task.q0
    if r.arm == "urdf":
        arm = SpatialArm.from_urdf(r.urdf, r.tool_frame, lock=r.lock, name=Path(r.urdf).stem)
        if q0 is None:
            raise ConfigError(f"arm urdf ({r.urdf}): its start pose is the task's q0, one angle [rad] per joint "
                              f"({arm.n_joints}): give it")
        start = np.array(q0, dtype=float)
    else:
        arm, start = load_robot(r.arm)
        start = start if q0 is None else np.array(q0, dtype=float)
    if start.shape != (arm.n_joints,):
        raise ConfigError(f"the start pose q0 has {start.size} values, the arm {arm.name} {arm.n_joints} joints")
    return arm, start


def arm_scenario(spec: RunSpec) -> SpatialScenario:
    """The table scenario of the spec's arm at its task's start pose, gap, force, stiffness, duration, variant (B:
    the tool face tilted by the task's tilt) and direction (the table's inward normal; straight down if None)."""
    arm, q0 = load_arm(spec)
    t = spec.task
    return table_scenario(arm.name, arm, q0, t.variant, gap=t.gap, force=t.force, k_f=t.stiffness, tilt=t.tilt,
                          duration=t.duration, normal=DOWN if t.direction is None else t.direction)


def urdf_limits(scenario: SpatialScenario) -> SafetyLimits:
    """The URDF's joint range, speed and effort; the paper's |F| and |τ| limits; :data:`STOP_DAMPING`."""
    lim = scenario.arm.limits
    return SafetyLimits.make(scenario.arm.n_joints, q_min=lim.q_min, q_max=lim.q_max, qd_max=lim.qd_max,
                             tau_max=lim.tau_max, max_force=MAX_FORCE, max_moment=MAX_MOMENT,
                             stop_damping=STOP_DAMPING)


def joint_names(arm: SpatialArm) -> list[str]:
    """The URDF's names of the arm's joints, from the base out (the locked ones taken out)."""
    return [str(n) for n in list(arm.model.names)[1:]]  # type: ignore[attr-defined]  # [0]: Pinocchio's "universe"


def narrowing_problems(spec: LimitsSpec, arm: SpatialArm) -> list[str]:
    """Where ``spec``'s joint limits are wider than the URDF's (each naming the joint and both values)."""
    lim, names = arm.limits, joint_names(arm)
    problems = []
    for key, urdf, wider in (("tau_max", lim.tau_max, np.greater), ("qd_max", lim.qd_max, np.greater),
                             ("q_min", lim.q_min, np.less), ("q_max", lim.q_max, np.greater)):
        given = np.asarray(getattr(spec, key), dtype=float)
        if given.shape != urdf.shape:
            problems.append(f"{key}: {given.size} values for the {urdf.size} joints of {arm.name}")
            continue
        for i in np.flatnonzero(wider(given, urdf)):
            side = "below" if key == "q_min" else "above"
            problems.append(f"joint {i + 1} {names[i]!r}: {key} {given[i]:g} is {side} the URDF's {urdf[i]:g}")
    return problems


def limits(spec: RunSpec, scenario: SpatialScenario) -> SafetyLimits:
    """The spec's limits (a config file's: the URDF's unless it narrows them), else :func:`urdf_limits`; limits
    wider than the URDF's are refused, naming the joint and both values."""
    s = spec.limits
    if s is None:
        return urdf_limits(scenario)
    problems = narrowing_problems(s, scenario.arm)
    if problems:
        raise ConfigError(f"the limits may narrow the URDF's, never widen them: {'; '.join(problems)}")
    return SafetyLimits.make(scenario.arm.n_joints, q_min=s.q_min, q_max=s.q_max, qd_max=s.qd_max, tau_max=s.tau_max,
                             max_force=s.max_force, max_moment=s.max_moment, stop_damping=s.stop_damping,
                             overshoot_margin=s.overshoot_margin, direction_cone=s.direction_cone)


def chain_params(spec: RunSpec) -> ChainParams:
    """The sensor's mounting and tool under the arm's gravity, all six components of the wrench."""
    gravity = (robot_spec(spec.robot.arm).gravity if spec.robot.arm != "urdf" else None) or (0.0, 0.0, -9.81)
    s = spec.sensor
    return ChainParams(s.mounting(), ToolLoad(s.tool_mass, s.tool_com, gravity), SPATIAL_COMPONENTS)


def kalman(sensor: SensorSpec, period: float) -> KalmanParams:
    """The six-axis filter: the sensor section's noise if it gives six values, else :data:`NOISE_STD_6`."""
    default = SensorSpec()
    std = sensor.noise_std if len(sensor.noise_std) == 6 else NOISE_STD_6
    psd = sensor.accel_psd if len(sensor.accel_psd) == 6 else ACCEL_PSD_6
    if (len(sensor.noise_std) != 6 and sensor.noise_std != default.noise_std) or \
            (len(sensor.accel_psd) != 6 and sensor.accel_psd != default.accel_psd):
        raise ConfigError("the SE(3) filter has six axes (F_x, F_y, F_z, τ_x, τ_y, τ_z): give the sensor's "
                          "noise_std and accel_psd six values each")
    return KalmanParams(period, std, psd)


def spatial_loop(scenario: SpatialScenario, law: ForceLaw, robot: Robot, sensor: ForceSensor, clock: Clock,
                 rate_hz: float, ideal: bool, chain: ChainParams, filter_params: KalmanParams | None = None,
                 limits: SafetyLimits | None = None, force_ramp: float | None = None,
                 observer: Callable[[np.void], None] | None = None) -> ControlLoop:
    """The loop of ``scenario`` on a backend's devices; ideal: no filter, F_r stepped, no tare (the settings of
    :func:`~nldamp.sim.spatial_scenario.simulate_spatial`), else the six-axis Kalman filter, F_r ramped, a tare."""
    period, _ = periods(scenario, rate_hz)
    ramp = force_ramp if force_ramp is not None else (math.inf if ideal else LoopConfig.force_ramp)
    config = LoopConfig(rate_hz=1.0 / period, force_ramp=ramp, tare_samples=0 if ideal else 100)
    filt: TaskFilter = PassThrough(6) if ideal else WrenchKalman(filter_params or KalmanParams(
        period, NOISE_STD_6, ACCEL_PSD_6))
    ctrl, _ = controller(scenario, law, config.rate_hz)
    return ControlLoop(robot, sensor, ctrl, WrenchChain(chain, filt), clock, limits or urdf_limits(scenario),
                       config, observer)


def spatial_world(scenario: SpatialScenario, chain: ChainParams, sensor: SensorModel, record: bool = True) -> SimWorld:
    """The arm on its table, its sensor (``sensor``: how it corrupts the wrench) mounted and loaded as ``chain``
    says."""
    plant = SpatialPlant(scenario.arm, scenario.contact, scenario.q0, dt=scenario.plant_dt)
    return SimWorld(plant, chain.mounting, chain.tool, sensor, record=record)
