"""What to run: a :class:`RunSpec`, one frozen section per part of the run, whoever says it.

``nldamp``'s flags (:mod:`nldamp.cli`) and a service's config file (:mod:`nldamp.app.config`, whose
tables the sections follow) both make one; :mod:`nldamp.app.build` turns it into the loop with its
backends and clock, :mod:`nldamp.app.service` runs it, and the studies (``simulate``, ``tune``,
``stability``) take their scenario and force law from it (docs/architecture.md).

The defaults are ``nldamp run``'s: the paper's study (Section IV) on the in-process simulator. Numbers
are checked where they are used — by the arm, the scenario, the force law, the limits each section
builds (:class:`~nldamp.model.planar.PlanarArm`, :class:`~nldamp.sim.scenario.Scenario`,
:class:`~nldamp.control.force_loop.ForceLaw`, :class:`~nldamp.runtime.safety.SafetyLimits`), which
name the value and what is allowed; a section checks what nothing downstream would (its choices, and
what belongs together).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from nldamp.control.controller import PRESETS
from nldamp.control.force_loop import ForceLaw
from nldamp.errors import ConfigError
from nldamp.ft.chain import ChainParams
from nldamp.ft.filters import DEFAULT_ACCEL_PSD, EXAMPLE_NOISE_STD_TASK, KalmanParams
from nldamp.ft.frames import SensorMounting, ToolLoad
from nldamp.hal.can.busplan import Bus
from nldamp.hal.can.config import EXAMPLE_SCALE, AtiConfig, CanConfig
from nldamp.hal.can.scaling import JointScale
from nldamp.hal.zenoh.wire import check_robot_id
from nldamp.model.base import ArmModel
from nldamp.model.pinocchio_arm import PinocchioArm
from nldamp.model.planar import PAPER_ARM, PlanarArm
from nldamp.runtime.safety import DIRECTION_CONE, OVERSHOOT_MARGIN, SafetyLimits
from nldamp.sim.scenario import Scenario
from nldamp.sim.spatial_scenario import MODES as SPATIAL_VARIANTS

BACKENDS = ("sim", "zenoh", "can")  #: where the arm is: the in-process simulator, `nldamp sim`, SocketCAN
MODELS = ("planar", "urdf")  #: the controller's arm model: closed form, or a URDF through Pinocchio
#: the arm: the paper's planar one (of the [robot] joints), or a named URDF arm in SE(3) (nldamp.model.robots)
ARMS = ("paper", "ur5", "panda")
#: what a config file's robot.arm may say: the arms of :data:`ARMS`, or "urdf" — an SE(3) arm from a URDF file
ROBOT_ARMS = (*ARMS, "urdf")
LOG_LEVELS = ("debug", "info", "warning", "error")
VARIANTS = tuple(SPATIAL_VARIANTS)  #: of an SE(3) arm's table scenario (nldamp.sim.spatial_scenario.MODES)


def _choice(what: str, value: str, allowed: Sequence[str]) -> None:
    if value not in allowed:
        raise ConfigError(f"{what} {value!r} is not one of {', '.join(allowed)}")


def _floats(values: Sequence[float] | None) -> tuple[float, ...] | None:
    return None if values is None else tuple(float(v) for v in values)


@dataclass(frozen=True)
class JointSpec:
    """One joint, from the base out: of the planar arm, the point mass at the end of its link [kg] and the link's
    length [m] (None for an SE(3) arm, whose links are its URDF's); the joint's name (None: known by its number),
    which errors and logs use."""

    mass: float | None
    length: float | None
    name: str | None = None


@dataclass(frozen=True)
class RobotSpec:
    """The arm: its id (one segment of the Zenoh key expressions), its joints in order from the base,
    gravity along −y of the base frame [m/s²], and the controller's model — ``planar`` (closed form,
    from the joints) or ``urdf`` (Pinocchio: the file ``urdf``, the task at ``tool_frame``; the
    joints still give the simulated arm and the start pose). ``arm``: "paper" (these joints, the planar
    task), or a named URDF arm in SE(3) (:data:`ARMS`: the UR5 or the Panda pressing on a table,
    nldamp.sim.spatial_scenario; the joints, gravity and model then play no part)."""

    id: str = "arm"
    joints: tuple[JointSpec, ...] = tuple(JointSpec(m, ln) for m, ln in zip(PAPER_ARM.masses, PAPER_ARM.lengths,
                                                                           strict=True))
    gravity: float = PAPER_ARM.gravity_accel
    model: str = "planar"
    urdf: str = ""
    tool_frame: str = "tool"
    arm: str = "paper"
    lock: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", tuple(self.joints))
        object.__setattr__(self, "lock", tuple(self.lock))
        check_robot_id(self.id)  # every path (flags, file) names its keys and its fault files by it
        _choice("robot model", self.model, MODELS)
        _choice("arm", self.arm, ROBOT_ARMS)
        if self.arm == "urdf" and not self.urdf:
            raise ConfigError("arm urdf: needs the URDF file (robot.urdf) and its tool frame (robot.tool_frame)")
        if self.lock and self.arm != "urdf":
            raise ConfigError(f"locked joints {list(self.lock)} belong to arm = urdf (a named arm locks its own)")

    @property
    def spatial(self) -> bool:
        """A named URDF arm in SE(3), not the planar one of the joints."""
        return self.arm != "paper"

    @property
    def n_joints(self) -> int:
        return len(self.joints)

    @property
    def names(self) -> tuple[str | None, ...]:
        return tuple(j.name for j in self.joints)

    def planar_arm(self) -> PlanarArm:
        """The closed-form arm of the joints: the simulated one, and the controller's with model = planar."""
        masses = tuple(j.mass for j in self.joints if j.mass is not None)
        lengths = tuple(j.length for j in self.joints if j.length is not None)
        if len(masses) != self.n_joints or len(lengths) != self.n_joints:
            raise ConfigError("the planar arm needs every joint's mass and length")
        return PlanarArm(masses, lengths, self.gravity)

    def arm_model(self) -> ArmModel | None:
        """The controller's model if it is not :meth:`planar_arm` (the URDF's), loaded and checked."""
        if self.model != "urdf":
            return None
        model = PinocchioArm.from_urdf(self.urdf, self.tool_frame, gravity=np.array([0.0, -self.gravity, 0.0]))
        if model.n_joints != self.n_joints:
            raise ConfigError(f"the URDF has {model.n_joints} joints, the robot {self.n_joints}")
        return model


@dataclass(frozen=True)
class BackendSpec:
    """Where the arm is (:data:`BACKENDS`); ideal: exact sensor, no filter, F_r stepped (the settings of
    ``nldamp simulate --rate``, which a lockstep run then reproduces) instead of a real sensor (noise,
    a bias tared at start, one sample late), the Kalman filter and F_r ramped; seed: of the simulated
    sensor noise."""

    kind: str = "sim"
    ideal: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        _choice("backend", self.kind, BACKENDS)


@dataclass(frozen=True)
class ZenohSpec:
    """connect: the simulator's endpoint (backend zenoh; None: tcp/127.0.0.1:7447, or the config
    file's); config: a Zenoh config file for every session of the run (a router, mTLS) instead of the
    loopback-only default."""

    connect: str | None = None
    config: str | None = None


@dataclass(frozen=True)
class CanSpec:
    """Backend can: the python-can interface and the buses (bus 0, bus 1, …); the nominal bit rate of
    the bus plan [bit/s]; the CANopen node id of each joint's drive, its bus (None: all on bus 0) and
    its scale (None: :data:`~nldamp.hal.can.config.EXAMPLE_SCALE` for every joint, the simulated
    drives' default); the ATI sensor's bus and base id; how long a cycle waits for its frames [s]
    (None: half a period, 1 s in lockstep); and whether to run on a plan loaded above 90 %."""

    interface: str = "socketcan"
    channels: tuple[str, ...] = ("can0",)
    bitrate: float = 1_000_000
    nodes: tuple[int, ...] = (1, 2, 3)
    joint_buses: tuple[int, ...] | None = None
    sensor_bus: int = 0
    ati_base: int = 0x68
    response_timeout: float | None = None
    allow_overload: bool = False
    scales: tuple[JointScale, ...] | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "channels", tuple(self.channels))
        object.__setattr__(self, "nodes", tuple(self.nodes))
        if self.joint_buses is not None:
            object.__setattr__(self, "joint_buses", tuple(self.joint_buses))
        if self.scales is not None:
            object.__setattr__(self, "scales", tuple(self.scales))

    @property
    def virtual(self) -> bool:
        """Every bus is a virtual one (python-can's, or SocketCAN vcan): no real drive can be on it."""
        return self.interface == "virtual" or (self.interface == "socketcan"
                                               and all(ch.startswith("vcan") for ch in self.channels))

    def master_config(self, period: float, lockstep: bool,
                      names: tuple[str | None, ...] | None = None) -> CanConfig:
        """The drives (named ``names``) and the sensor as the master sets them up, SYNC every ``period`` [s]."""
        timeout = self.response_timeout if self.response_timeout is not None else (1.0 if lockstep else None)
        return CanConfig.make(self.nodes, self.scales or EXAMPLE_SCALE, buses=self.joint_buses, names=names,
                              period=period, sensor=AtiConfig(base=self.ati_base), sensor_bus=self.sensor_bus,
                              response_timeout=timeout)

    def buses(self) -> list[Bus]:
        """The buses at their bit rate, for the bus plan."""
        return [Bus(ch, self.bitrate) for ch in self.channels]


@dataclass(frozen=True)
class ControllerSpec:
    """The force law: a preset of :data:`~nldamp.control.controller.PRESETS` and the gains it overrides,
    each one value for every task axis or three (x, y, φ): K_Ap and K_Vp of eq. 11, α and σ of the
    nonlinear damping (eq. 12), h [s] of the improved law (damping on F_s + h Ḟ_s)."""

    preset: str = "nonlinear_damping"
    ka: tuple[float, ...] | None = None
    kv: tuple[float, ...] | None = None
    alpha: tuple[float, ...] | None = None
    sigma: tuple[float, ...] | None = None
    horizon: tuple[float, ...] | None = None

    def __post_init__(self) -> None:
        _choice("controller", self.preset, tuple(PRESETS))
        for name in ("ka", "kv", "alpha", "sigma", "horizon"):
            object.__setattr__(self, name, _floats(getattr(self, name)))
        if self.horizon is not None and PRESETS[self.preset].damping.horizon is None:
            raise ConfigError(f"the horizon is a gain of the improved law, not of {self.preset}: choose the "
                              "improved preset, or no horizon")

    def law(self, n: int = 3) -> ForceLaw:
        """The preset with the gains given instead of its own, on ``n`` task axes: 3 (x, y, φ) for the planar arm,
        6 (x, y, z, rx, ry, rz of the task frame) for an SE(3) arm. A preset has one value on every axis; an
        override gives one value or ``n``."""
        base = PRESETS[self.preset]

        def pick(name: str, override: tuple[float, ...] | None, default: np.ndarray) -> np.ndarray:
            if override is None:
                return default if n == default.shape[0] else np.full(n, default[0])
            if len(override) not in (1, n):
                axes = "x, y, φ" if n == 3 else "x, y, z, rx, ry, rz"
                raise ConfigError(f"controller {name}: one value or {n} ({axes}) for this arm's task, got "
                                  f"{len(override)}: {list(override)}", name)
            return np.broadcast_to(np.array(override), (n,))

        d = base.damping
        return ForceLaw.make(pick("ka", self.ka, base.ka), pick("kv", self.kv, base.kv),
                             pick("alpha", self.alpha, d.alpha), pick("sigma", self.sigma, d.sigma), n=n,
                             horizon=None if d.horizon is None else pick("horizon", self.horizon, d.horizon))


@dataclass(frozen=True)
class SensorSpec:
    """The F/T sensor on the tool: its frame in the tool frame (roll, pitch, yaw [rad] about the fixed
    x, y, z axes, as a URDF origin; its origin [m]); the tool it carries (mass [kg], centre of mass in
    the sensor frame [m]), whose weight the chain removes and the simulators' sensor feels; the noise
    the Kalman filter assumes on the task wrench (F_x, F_y [N], τ_z [N m]: std per sample and the
    spectral density of the force's second derivative, :class:`~nldamp.ft.filters.KalmanParams`)."""

    rotation: tuple[float, ...] = (0.0, 0.0, 0.0)
    offset: tuple[float, ...] = (0.0, 0.0, 0.0)
    tool_mass: float = 0.0
    tool_com: tuple[float, ...] = (0.0, 0.0, 0.0)
    noise_std: tuple[float, ...] = EXAMPLE_NOISE_STD_TASK
    accel_psd: tuple[float, ...] = DEFAULT_ACCEL_PSD

    def __post_init__(self) -> None:
        for name in ("rotation", "offset", "tool_com", "noise_std", "accel_psd"):
            object.__setattr__(self, name, _floats(getattr(self, name)))
        self.chain(9.81)  # checked here: a bad mounting or tool is the sensor section's error
        KalmanParams(1.0, self.noise_std, self.accel_psd)

    def chain(self, gravity: float) -> ChainParams:
        """The mounting and the tool under gravity [m/s²] along −y of the base frame."""
        return ChainParams(self.mounting(), ToolLoad(self.tool_mass, self.tool_com, (0.0, -gravity, 0.0)))

    def mounting(self) -> SensorMounting:
        return SensorMounting.from_rpy(self.rotation, self.offset)

    def kalman(self, period: float) -> KalmanParams:
        """The filter's parameters at a control period [s]."""
        return KalmanParams(period, self.noise_std, self.accel_psd)


@dataclass(frozen=True)
class TaskSpec:
    """Approach and press: |F_r| along the surface normal [N]; the gap from tool tip to surface at the
    start pose [m]; F_r's direction — a vector (x, y) in the base frame, or (None) the tilt φ(q0) − φ_n
    of the surface normal [rad] from the tool's angle at the start pose; for an SE(3) arm a vector (x, y, z),
    the table's inward normal and the task frame's z (None: straight down); the workpiece's contact
    stiffness k_f [N/m] (the inner loop's speed rule ω_p = 5√(k_f / 1 kg), and the simulated
    workpiece); how long [s] — or until stopped (SIGTERM: the service; the duration then only sizes
    the scenario); the simulators' start pose q0 [rad] (None: the paper's)."""

    force: float = 20.0
    gap: float = 0.05
    tilt: float = 0.1
    stiffness: float = 10_000.0
    duration: float = 1.5
    until_stopped: bool = False
    direction: tuple[float, ...] | None = None
    q0: tuple[float, ...] | None = None
    #: an SE(3) arm's table scenario (docs/se3.md): A, the tool face parallel to the table; B, tilted by ``tilt``
    #: to it, k_τ = 50 N m/rad and the in-plane moments controlled to 0. The planar arm's is A.
    variant: str = "A"

    def __post_init__(self) -> None:
        object.__setattr__(self, "direction", _floats(self.direction))
        object.__setattr__(self, "q0", _floats(self.q0))
        _choice("task variant", self.variant, VARIANTS)


@dataclass(frozen=True)
class LimitsSpec:
    """What stops the arm (:class:`~nldamp.runtime.safety.SafetyLimits`): contact force |F_xy| [N] and
    moment |τ_z| [N m]; per joint, torque [N m], speed [rad/s], angle range [rad], and the damping of
    the safe stop [N m s/rad]; the overshoot a force reference must leave below the force limits and
    the cone [rad] about the task's direction it must point in."""

    max_force: float
    max_moment: float
    tau_max: tuple[float, ...]
    qd_max: tuple[float, ...]
    q_min: tuple[float, ...]
    q_max: tuple[float, ...]
    stop_damping: tuple[float, ...]
    overshoot_margin: float = OVERSHOOT_MARGIN
    direction_cone: float = DIRECTION_CONE

    def __post_init__(self) -> None:
        for name in ("tau_max", "qd_max", "q_min", "q_max", "stop_damping"):
            object.__setattr__(self, name, _floats(getattr(self, name)))

    def safety_limits(self, n_joints: int) -> SafetyLimits:
        return SafetyLimits.make(n_joints, q_min=self.q_min, q_max=self.q_max, qd_max=self.qd_max,
                                 tau_max=self.tau_max, max_force=self.max_force, max_moment=self.max_moment,
                                 stop_damping=self.stop_damping, overshoot_margin=self.overshoot_margin,
                                 direction_cone=self.direction_cone)


@dataclass(frozen=True)
class LoopSpec:
    """The control rate [Hz] (a divisor of the 10 kHz plant rate; None: the plant rate, the paper's
    continuous-time study — for the studies only); lockstep: simulated time, as fast as possible,
    instead of the wall clock; rt: SCHED_FIFO and mlockall for the control thread, pinned to cpu."""

    rate: float | None = 1000.0
    lockstep: bool = False
    rt: bool = False
    cpu: int | None = None


@dataclass(frozen=True)
class TelemetrySpec:
    """Telemetry every ``every``-th cycle, the faults and the command queryable over Zenoh, if enabled:
    at the loopback endpoint ``listen``, or (None) through the run's Zenoh config (a router)."""

    enabled: bool = False
    listen: str | None = None
    every: int = 10


@dataclass(frozen=True)
class LoggingSpec:
    """The root logger's level (:data:`LOG_LEVELS`; None: left as it is)."""

    level: str | None = None

    def __post_init__(self) -> None:
        if self.level is not None:
            _choice("log level", self.level, LOG_LEVELS)


@dataclass(frozen=True)
class RunSpec:
    """A run, section by section; limits None: none given — a run stops the arm at the paper's
    (:func:`nldamp.app.build.paper_limits`), a tune's sweep checks none."""

    robot: RobotSpec = field(default_factory=RobotSpec)
    backend: BackendSpec = field(default_factory=BackendSpec)
    zenoh: ZenohSpec = field(default_factory=ZenohSpec)
    can: CanSpec = field(default_factory=CanSpec)
    controller: ControllerSpec = field(default_factory=ControllerSpec)
    sensor: SensorSpec = field(default_factory=SensorSpec)
    task: TaskSpec = field(default_factory=TaskSpec)
    limits: LimitsSpec | None = None
    loop: LoopSpec = field(default_factory=LoopSpec)
    telemetry: TelemetrySpec = field(default_factory=TelemetrySpec)
    logging: LoggingSpec = field(default_factory=LoggingSpec)

    def __post_init__(self) -> None:
        if self.telemetry.enabled and self.telemetry.listen is None and self.zenoh.config is None:
            raise ConfigError("telemetry goes through a Zenoh config file (a router) or a loopback endpoint to "
                              "listen at: give one of them")

    def scenario(self) -> Scenario:
        """The paper's approach-and-press task with this arm and task."""
        t = self.task
        if t.direction is not None and len(t.direction) != 2:
            raise ConfigError(f"task direction {t.direction}: the planar arm's is (x, y) in the base frame",
                              "direction")
        if t.variant != "A":
            raise ConfigError(f"task variant {t.variant} is an SE(3) arm's table scenario (docs/se3.md); the planar "
                              "arm's task has its own tilt: drop the variant", "variant")
        return Scenario(arm=self.robot.planar_arm(), q0=Scenario.q0 if t.q0 is None else t.q0, duration=t.duration,
                        force=t.force, gap=t.gap, tilt=t.tilt,
                        direction=None if t.direction is None else (t.direction[0], t.direction[1]), k_f=t.stiffness)

    def chain(self) -> ChainParams:
        """The sensor's mounting and tool under this robot's gravity."""
        return self.sensor.chain(self.robot.gravity)

    def can_config(self, period: float) -> CanConfig:
        """The robot's drives and sensor as the CAN master (and ``nldamp can-sim``) sets them up."""
        return self.can.master_config(period, self.loop.lockstep, self.robot.names)
