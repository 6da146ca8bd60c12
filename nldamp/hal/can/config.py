"""What the SocketCAN backend needs to know about a robot: per joint its drive's node id, scale and
name; the sensor; timing.

The joints may have different drives: each :class:`CanJoint` has its own
:class:`~nldamp.hal.can.scaling.JointScale` (rated torque, counts per revolution, gear ratio,
direction, zero offset). Without a description every joint has :data:`EXAMPLE_SCALE`.

All values are SI at the joint (N m, rad, s) and validated when built: a bad value is a
ConfigError naming the field, the value and what is allowed, before anything is sent on a bus.
:meth:`CanConfig.plan` checks the cyclic traffic against the bus budget (:mod:`.busplan`).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

from nldamp._validate import positive, whole
from nldamp.errors import ConfigError
from nldamp.hal.can.ati import ati_ids
from nldamp.hal.can.busplan import Bus, BusPlan, plan_buses
from nldamp.hal.can.cia402 import interpolation_period
from nldamp.hal.can.frame import INT16_MAX
from nldamp.hal.can.scaling import JointScale

#: an example joint scale: 300 N m at 1000 ‰ (a 3 N m motor behind a 100:1 gear), a 17-bit
#: encoder — 0.48 µrad per count and 0.3 N m per ‰ at the joint. The simulated drives ship with
#: it; an example only: use the robot's.
EXAMPLE_SCALE = JointScale(rated_torque=300.0, counts_per_rev=2**17, gear_ratio=100.0)


@dataclass(frozen=True)
class CanJoint:
    """One joint: its drive's CANopen node id, its scaling, the torque the drive may be asked
    for [N m at the joint] (None: the whole INT16 ‰ range of the drive), the bus it is on (an
    index into the backend's buses), and its name (None: known by its number), which errors and
    logs use."""

    node: int
    scale: JointScale
    torque_limit: float | None = None
    bus: int = 0
    name: str | None = None

    def __post_init__(self) -> None:
        whole("joint node id", self.node, 1)
        whole(f"bus of node {self.node}", self.bus)
        if self.node > 127:
            raise ConfigError(f"joint node id must be 1..127, got {self.node}")
        if not isinstance(self.scale, JointScale):
            raise ConfigError(f"scale of node {self.node} must be a JointScale, got {self.scale!r}")
        if self.torque_limit is not None:
            positive(f"torque_limit of node {self.node} [N m]", self.torque_limit)
        if self.name is not None and (not isinstance(self.name, str) or not self.name.strip()
                                      or not self.name.isprintable()):
            raise ConfigError(f"name of node {self.node} must be a non-empty printable string or None, "
                              f"got {self.name!r}")

    @property
    def permille_limit(self) -> int:
        """The torque clamp in ‰ of rated torque (what the RPDO may carry)."""
        if self.torque_limit is None:
            return INT16_MAX
        return min(INT16_MAX, math.floor(self.torque_limit / self.scale.rated_torque * 1000.0))


@dataclass(frozen=True)
class AtiConfig:
    """The ATI Net CAN OEM sensor: base ID (CAN IDs base << 4 | opcode), the calibration to
    select at start (0..15), and optionally the serial number it must report."""

    base: int = 0x68
    calibration: int = 0
    serial: str | None = None

    def __post_init__(self) -> None:
        ati_ids(self.base)  # validates the base
        if isinstance(self.calibration, bool) or not isinstance(self.calibration, int) \
                or not 0 <= self.calibration <= 15:
            raise ConfigError(f"ATI calibration index must be 0..15, got {self.calibration!r}")


@dataclass(frozen=True)
class CanConfig:
    """The arm's drives and the sensor.

    period [s]: the SYNC period (= control period), written to 0x1006 and 0x60C2;
    master_node: our node id, whose heartbeat the drives consume (0x1016); heartbeat_period [s]:
    our heartbeat and the drives' (0x1017); heartbeat_misses: periods without a heartbeat before
    either side calls the other lost; abort_connection_option: the drives' reaction to losing
    ours (0x6007: 1 fault, 2 disable voltage, 3 quick stop); response_timeout [s]: how long a
    cycle waits for the TPDOs and the F/T answer after SYNC (None: half a period; a lockstep run
    on a slow machine needs more); sdo_timeout [s] for each set-up transfer; enable_timeout [s]:
    the CiA 402 state machine must reach operation enabled within it; start_timeout [s]: the
    first cycle after NMT start waits this long for every device's answer (a device may load
    its code on the first SYNC); sensor_bus: the index of the sensor's bus.
    """

    joints: tuple[CanJoint, ...]
    period: float = 1e-3
    sensor: AtiConfig | None = field(default_factory=AtiConfig)
    master_node: int = 0x7F
    heartbeat_period: float = 0.05
    heartbeat_misses: int = 3
    abort_connection_option: int = 1
    response_timeout: float | None = None
    sdo_timeout: float = 0.5
    enable_timeout: float = 0.5
    start_timeout: float = 5.0
    sensor_bus: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, "joints", tuple(self.joints))
        if not self.joints:
            raise ConfigError("a CAN arm needs at least one joint")
        nodes = [j.node for j in self.joints]
        if len(set(nodes)) != len(nodes):
            raise ConfigError(f"joint node ids must be distinct, got {nodes}")
        names = [j.name for j in self.joints if j.name is not None]
        if len(set(names)) != len(names):
            raise ConfigError(f"joint names must be distinct, got {names}")
        whole("master_node", self.master_node, 1)
        if self.master_node > 127 or self.master_node in nodes:
            raise ConfigError(f"master_node must be 1..127 and not a drive's id {nodes}, got {self.master_node}")
        positive("period [s]", self.period)
        interpolation_period(self.period)  # representable in 0x60C2
        if abs(self.period * 1e6 - round(self.period * 1e6)) > 1e-6:
            raise ConfigError(f"period must be a whole number of µs (0x1006), got {self.period!r} s")
        hb_ms = self.heartbeat_period * 1e3
        if not (1 <= round(hb_ms) <= 0xFFFF and abs(hb_ms - round(hb_ms)) < 1e-9):
            raise ConfigError(f"heartbeat_period must be a whole number of ms, 1..65535, "
                              f"got {self.heartbeat_period!r} s")
        whole("heartbeat_misses", self.heartbeat_misses, 2)
        if self.abort_connection_option not in (1, 2, 3):
            raise ConfigError(f"abort_connection_option (0x6007) must be 1 (fault), 2 (disable voltage) or "
                              f"3 (quick stop), got {self.abort_connection_option!r}")
        if self.response_timeout is not None:
            positive("response_timeout [s]", self.response_timeout)
        positive("sdo_timeout [s]", self.sdo_timeout)
        positive("enable_timeout [s]", self.enable_timeout)
        positive("start_timeout [s]", self.start_timeout)
        whole("sensor_bus", self.sensor_bus)
        used = {j.bus for j in self.joints} | ({self.sensor_bus} if self.sensor is not None else set())
        if used != set(range(self.bus_count)):
            raise ConfigError(f"buses are numbered 0..n-1 and each carries a device: joints are on "
                              f"{sorted({j.bus for j in self.joints})}, the sensor on {self.sensor_bus}")

    @classmethod
    def make(cls, nodes: Sequence[int], scales: JointScale | Sequence[JointScale],
             buses: Sequence[int] | None = None, names: Sequence[str | None] | None = None,
             **options: object) -> CanConfig:
        """One joint per node id, with one scale for all or one each, on bus 0 or ``buses[i]``,
        named ``names[i]`` (default: unnamed)."""
        n = len(nodes)
        per = [scales] * n if isinstance(scales, JointScale) else list(scales)
        on = [0] * n if buses is None else list(buses)
        called = [None] * n if names is None else list(names)
        if len(per) != n or len(on) != n or len(called) != n:
            raise ConfigError(f"give one JointScale, one bus and one name per joint ({n}), got {len(per)}, "
                              f"{len(on)} and {len(called)}")
        joints = tuple(CanJoint(node, s, bus=b, name=name) for node, s, b, name in zip(nodes, per, on, called,
                                                                                         strict=True))
        return cls(joints, **options)  # type: ignore[arg-type]

    def joint_label(self, joint: int) -> str:
        """How errors name joint ``joint`` (0-based): "joint 2", or "joint 2 'elbow'" when named."""
        name = self.joints[joint].name
        return f"joint {joint + 1}" + ("" if name is None else f" {name!r}")

    @property
    def scales(self) -> tuple[JointScale, ...]:
        """Each joint's scale, in joint order."""
        return tuple(j.scale for j in self.joints)

    @property
    def bus_count(self) -> int:
        return 1 + max([j.bus for j in self.joints] + ([self.sensor_bus] if self.sensor is not None else []))

    @property
    def nodes(self) -> tuple[int, ...]:
        return tuple(j.node for j in self.joints)

    @property
    def wait(self) -> float:
        """How long a cycle waits for its answers [s]."""
        return self.response_timeout if self.response_timeout is not None else 0.5 * self.period

    @property
    def heartbeat_timeout(self) -> float:
        """A heartbeat is lost after this long without one [s]."""
        return self.heartbeat_misses * self.heartbeat_period

    def plan(self, buses: Sequence[Bus], *, allow_overload: bool = False) -> BusPlan:
        """The bus plan of this arm at 1/period on ``buses`` (one per bus index). Refuses
        (ConfigError) a load above 90 % unless ``allow_overload``."""
        if len(buses) != self.bus_count:
            raise ConfigError(f"the configuration places devices on {self.bus_count} bus(es), got {len(buses)}")
        placement = {j.node: buses[j.bus].name for j in self.joints}
        base = None if self.sensor is None else self.sensor.base
        ati_bus = None if base is None else buses[self.sensor_bus].name
        return plan_buses(list(buses), placement, 1.0 / self.period, ati_base=base, ati_bus=ati_bus,
                          heartbeat_period=self.heartbeat_period, master_node=self.master_node,
                          allow_overload=allow_overload)
