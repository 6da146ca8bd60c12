"""Which frames go on which bus every control cycle, and the worst-case bus load they make.

Pure computation: the frame set is the one :mod:`.canopen301`, :mod:`.cia402` and :mod:`nldamp.hal.can.ati`
encode. Per bus and cycle: one SYNC (on a bus with drives), per joint RPDO1 (4 bytes), TPDO1 (4
bytes) and TPDO2 (8 bytes), and for the ATI sensor one READ_SG request (0 bytes) and its two
answers (8 and 6 bytes). Our heartbeat and each drive's heartbeat (1 byte) come once per
``heartbeat_period`` and are amortised.
EMCY and SDO traffic is sporadic and not budgeted: it is what the margin below 70 % is for.

Frame lengths are worst case (maximal bit stuffing), as bus-load budgets are (docs/can.md, bus
budget):

* classic CAN, standard ID, n data bytes: 44 + 8n bits of frame, 3 bits of interframe space and
  up to ⌊(34 + 8n − 1)/4⌋ stuff bits over the 34 + 8n bits from SOF to the end of the CRC;
  n = 8 gives 44 + 64 + 3 + 24 = 135 bits (≈ 7,400 frames/s at 1 Mbit/s);
* CAN FD (ISO, standard ID, bit-rate switch): arbitration phase at the nominal rate (SOF, ID, RRS,
  IDE, FDF, res, BRS = 17 bits, then ACK, ACK delimiter, EOF, IFS = 12 bits), data phase at the
  data rate (ESI, DLC, data, stuff count 4, CRC 17 or 21, fixed stuff bits 6 or 7, CRC
  delimiter). Dynamic stuffing covers SOF to the end of the data, ⌊(22 + 8n − 1)/4⌋ bits at
  most, of which up to 4 fall in the arbitration phase (counted at the slower rate: an upper
  bound). CANopen frames on an FD bus are FD frames with the same payloads.

The ATI Net CAN OEM is a classic CAN device; a classic controller answers every FD frame with an
error frame, so the plan refuses the sensor on a CAN FD bus unless ``ati_fd_tolerant``.

The load of a bus is the fraction of time it is busy (bits / bit rate for classic CAN). Above
:data:`WARN_LOAD` the plan warns; above :data:`MAX_LOAD` it refuses with a ConfigError naming the
bus, the load and the fixes, unless ``allow_overload``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

from nldamp._validate import positive
from nldamp.errors import ConfigError
from nldamp.hal.can.ati import AtiOp, ati_id, ati_ids
from nldamp.hal.can.canopen301 import HEARTBEAT_BASE, NMT_ID, RPDO1_BASE, SYNC_ID, TPDO1_BASE, TPDO2_BASE, canopen_ids
from nldamp.hal.can.cia402 import RPDO1_DLC, TPDO1_DLC, TPDO2_DLC
from nldamp.hal.can.frame import FrameKind

WARN_LOAD = 0.70
MAX_LOAD = 0.90

#: payload lengths a CAN FD frame can carry
FD_LENGTHS = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)


def classic_frame_bits(n: int) -> int:
    """Worst-case length [bits] of a classic standard-ID data frame with n data bytes, including
    the 3-bit interframe space: 44 + 8n + 3 + ⌊(34 + 8n − 1)/4⌋ (135 for n = 8)."""
    if not 0 <= n <= 8:
        raise ConfigError(f"a classic CAN frame carries 0..8 data bytes, got {n}")
    return 44 + 8 * n + 3 + (34 + 8 * n - 1) // 4


def fd_frame_bits(n: int) -> tuple[int, int]:
    """Worst-case (arbitration-phase bits, data-phase bits) of a CAN FD standard-ID frame with
    n data bytes and bit-rate switch, interframe space included."""
    if n not in FD_LENGTHS:
        raise ConfigError(f"a CAN FD frame carries one of {FD_LENGTHS} data bytes, got {n}")
    arbitration, tail = 17, 12  # SOF..BRS; ACK, ACK delimiter, EOF, IFS
    stuff = (22 + 8 * n - 1) // 4  # dynamic stuffing, SOF .. end of data
    stuff_nominal = min(stuff, (arbitration - 1) // 4)
    crc, fixed_stuff = (17, 6) if n <= 16 else (21, 7)
    data = 1 + 4 + 8 * n + (stuff - stuff_nominal) + 4 + crc + fixed_stuff + 1
    return arbitration + stuff_nominal + tail, data


@dataclass(frozen=True, slots=True)
class Bus:
    """One CAN bus: its interface name, nominal bit rate [bit/s] and, for CAN FD, the data-phase
    bit rate [bit/s] (None: classic CAN)."""

    name: str
    bitrate: float = 1_000_000
    data_bitrate: float | None = None

    def __post_init__(self) -> None:
        if not self.name:
            raise ConfigError("bus name must not be empty (e.g. 'can0')")
        object.__setattr__(self, "bitrate", positive(f"bus {self.name} bitrate [bit/s]", self.bitrate))
        if self.data_bitrate is not None:
            rate = positive(f"bus {self.name} data_bitrate [bit/s]", self.data_bitrate)
            if rate < self.bitrate:
                raise ConfigError(f"bus {self.name}: CAN FD data_bitrate ({rate:g}) must be >= the nominal "
                                  f"bitrate ({self.bitrate:g})")
            object.__setattr__(self, "data_bitrate", rate)

    @property
    def fd(self) -> bool:
        return self.data_bitrate is not None

    def describe(self) -> str:
        if self.data_bitrate is None:
            return f"{self.name} ({self.bitrate / 1e6:g} Mbit/s classic)"
        return f"{self.name} (CAN FD {self.bitrate / 1e6:g}/{self.data_bitrate / 1e6:g} Mbit/s)"


@dataclass(frozen=True, slots=True)
class PlannedFrame:
    """One frame of the plan: its ID, DLC, what it is, whether it goes as CAN FD, how often it is
    sent [frames/s] and its worst-case length (arbitration-phase and data-phase bits; a classic
    frame has all its bits in ``nominal_bits``)."""

    can_id: int
    dlc: int
    kind: FrameKind
    node: int | None
    fd: bool
    per_second: float
    nominal_bits: int
    data_bits: int

    def seconds(self, bus: Bus) -> float:
        """Worst-case time one instance occupies ``bus`` [s]."""
        data_rate = bus.data_bitrate if bus.data_bitrate is not None else bus.bitrate
        return self.nominal_bits / bus.bitrate + self.data_bits / data_rate


@dataclass(frozen=True, slots=True)
class BusLoad:
    """The frames of one bus and the load they make at the plan's rate."""

    bus: Bus
    rate_hz: float
    frames: tuple[PlannedFrame, ...]
    joints: tuple[int, ...]
    has_sensor: bool

    @property
    def load(self) -> float:
        """Fraction of time the bus is busy (bits per second / bit rate for classic CAN)."""
        return sum(f.per_second * f.seconds(self.bus) for f in self.frames)

    @property
    def bits_per_second(self) -> float:
        return sum(f.per_second * (f.nominal_bits + f.data_bits) for f in self.frames)

    @property
    def cycle_frames(self) -> tuple[PlannedFrame, ...]:
        """The frames sent every cycle, in cycle order (SYNC, TPDOs, ATI request and answers,
        RPDOs); the amortised heartbeats are left out."""
        return tuple(f for f in self.frames if f.kind is not FrameKind.HEARTBEAT)

    @property
    def cycle_ids(self) -> tuple[int, ...]:
        """The IDs sent every cycle, in cycle order (the wire order of the ATI frames relative to
        the PDOs is not fixed: compare as multisets)."""
        return tuple(f.can_id for f in self.cycle_frames)

    @property
    def cycle_bits(self) -> int:
        """Worst-case bits of one cycle, heartbeats left out."""
        return sum(f.nominal_bits + f.data_bits for f in self.cycle_frames)

    @property
    def frame_rates(self) -> dict[int, float]:
        """Expected frames per second for every ID of the plan (heartbeats included), to check a
        candump recording against: count(ID) / duration ≈ frame_rates[ID]."""
        rates: dict[int, float] = {}
        for f in self.frames:
            rates[f.can_id] = rates.get(f.can_id, 0.0) + f.per_second
        return rates

    @property
    def expected_ids(self) -> frozenset[int]:
        """Every ID the plan puts on this bus in steady operation."""
        return frozenset(f.can_id for f in self.frames)

    def max_rate(self, load: float = WARN_LOAD) -> float:
        """The highest cycle rate [Hz] that keeps this bus at or below ``load``."""
        fixed = sum(f.per_second * f.seconds(self.bus) for f in self.frames if f.kind is FrameKind.HEARTBEAT)
        cycle = sum(f.seconds(self.bus) for f in self.cycle_frames)
        return math.inf if cycle == 0.0 else max(0.0, (load - fixed) / cycle)

    def describe(self) -> str:
        what = [f"{len(self.joints)} joint(s) {list(self.joints)}"] if self.joints else []
        if self.has_sensor:
            what.append("ATI sensor")
        return (f"{self.bus.describe()}: {' + '.join(what) or 'nothing'} at {self.rate_hz:g} Hz: "
                f"{len(self.cycle_frames)} frames, {self.cycle_bits} bits per cycle, "
                f"load {100 * self.load:.1f} %")


@dataclass(frozen=True, slots=True)
class BusPlan:
    """The frame set and load of every bus, and the warnings (loads above 70 %)."""

    rate_hz: float
    buses: tuple[BusLoad, ...]
    warnings: tuple[str, ...]

    def bus(self, name: str) -> BusLoad:
        for b in self.buses:
            if b.bus.name == name:
                return b
        raise ConfigError(f"no bus {name!r} in the plan (buses: {[b.bus.name for b in self.buses]})")

    def describe(self) -> str:
        return "\n".join([b.describe() for b in self.buses] + [f"warning: {w}" for w in self.warnings])


def _frame(can_id: int, dlc: int, kind: FrameKind, node: int | None, fd: bool, per_second: float) -> PlannedFrame:
    if fd:
        nominal, data = fd_frame_bits(dlc)
    else:
        nominal, data = classic_frame_bits(dlc), 0
    return PlannedFrame(can_id, dlc, kind, node, fd, per_second, nominal, data)


def _fix_hint(load: BusLoad) -> str:
    faster = "raise the (data) bit rate" if load.bus.fd else "raise the bit rate, or use CAN FD for the drives"
    return (f"lower the rate (at most {load.max_rate():.0f} Hz keeps it at {100 * WARN_LOAD:.0f} %), split "
            f"the devices onto more buses, {faster}")


def plan_buses(buses: Sequence[Bus], joints: Mapping[int, str] | Sequence[int], rate_hz: float, *,
               ati_base: int | None = None, ati_bus: str | None = None, ati_fd_tolerant: bool = False,
               heartbeat_period: float = 0.1, master_node: int = 0x7F, allow_overload: bool = False) -> BusPlan:
    """Plan the cyclic traffic of ``joints`` (CANopen node id → bus name; a plain sequence of
    node ids puts them all on the only bus) and the ATI sensor at ``ati_base`` on ``ati_bus``
    (default: the only bus) at ``rate_hz``.

    Refuses (ConfigError) unknown buses, node ids outside 1..127 or equal to ``master_node``, an
    ATI base whose 16 IDs overlap a CANopen ID on the same bus, the ATI sensor on a CAN FD bus
    (unless ``ati_fd_tolerant``) and, unless ``allow_overload``, any bus above 90 % load.
    Heartbeats (ours and the drives', 1 byte each, every ``heartbeat_period`` [s]) are amortised.
    """
    rate = positive("rate_hz", rate_hz)
    hb_rate = 1.0 / positive("heartbeat_period [s]", heartbeat_period)
    placement, sensor_bus = _placement(buses, joints, ati_base, ati_bus, ati_fd_tolerant, master_node)
    loads: list[BusLoad] = []
    warnings: list[str] = []
    for bus in buses:
        nodes = sorted(n for n, name in placement.items() if name == bus.name)
        sensor = sensor_bus == bus.name
        _check_ids(bus, nodes, ati_base if sensor else None, master_node)
        frames = _bus_frames(bus.fd, nodes, ati_base if sensor else None, master_node, rate, hb_rate)
        load = BusLoad(bus, rate, frames, tuple(nodes), sensor)
        loads.append(load)
        if load.load > MAX_LOAD:
            msg = (f"bus {bus.name}: worst-case load {100 * load.load:.1f} % at {rate:g} Hz is above "
                   f"{100 * MAX_LOAD:.0f} %: {_fix_hint(load)}")
            if not allow_overload:
                raise ConfigError(msg)
            warnings.append(msg + " (allowed by allow_overload)")
        elif load.load > WARN_LOAD:
            warnings.append(f"bus {bus.name}: worst-case load {100 * load.load:.1f} % at {rate:g} Hz is above "
                            f"{100 * WARN_LOAD:.0f} %, little margin for EMCY/SDO or retransmissions: "
                            f"{_fix_hint(load)}")
    return BusPlan(rate, tuple(loads), tuple(warnings))


def _placement(buses: Sequence[Bus], joints: Mapping[int, str] | Sequence[int], ati_base: int | None,
               ati_bus: str | None, ati_fd_tolerant: bool, master_node: int) -> tuple[dict[int, str], str | None]:
    """Each joint's bus (node id → bus name) and the sensor's (None: no sensor), checked as :func:`plan_buses`
    says."""
    if not buses:
        raise ConfigError("plan_buses needs at least one bus")
    by_name = {b.name: b for b in buses}
    if len(by_name) != len(buses):
        raise ConfigError(f"bus names must be unique, got {[b.name for b in buses]}")
    if not 1 <= master_node <= 127:
        raise ConfigError(f"master_node must be 1..127, got {master_node}")

    def only_bus(what: str) -> str:
        if len(buses) != 1:
            raise ConfigError(f"{what}: name the bus for each device when there are {len(buses)} buses")
        return buses[0].name

    if not isinstance(joints, Mapping) and len(set(joints)) != len(joints):
        raise ConfigError(f"joint node ids must be unique, got {list(joints)}")
    placement = dict(joints) if isinstance(joints, Mapping) else dict.fromkeys(joints, only_bus("joints"))
    for node, name in placement.items():
        if not isinstance(node, int) or not 1 <= node <= 127 or node == master_node:
            raise ConfigError(f"joint node id must be 1..127 and not the master's ({master_node}), got {node!r}")
        if name not in by_name:
            raise ConfigError(f"joint {node} is on bus {name!r}, which is not configured (buses: {list(by_name)})")
    sensor_bus: str | None = None
    if ati_base is not None:
        ati_ids(ati_base)  # validates the base
        sensor_bus = ati_bus if ati_bus is not None else only_bus("ati_bus")
        if sensor_bus not in by_name:
            raise ConfigError(f"ATI sensor is on bus {sensor_bus!r}, which is not configured (buses: {list(by_name)})")
        if by_name[sensor_bus].fd and not ati_fd_tolerant:
            raise ConfigError(f"bus {sensor_bus} is CAN FD, but the ATI Net CAN OEM is a classic CAN device (a "
                              f"classic controller flags every FD frame as an error): put the sensor on its own "
                              f"classic bus, or pass ati_fd_tolerant=True if yours tolerates CAN FD")
    return placement, sensor_bus


def _bus_frames(fd: bool, nodes: Sequence[int], ati_base: int | None, master_node: int, rate: float,
                hb_rate: float) -> tuple[PlannedFrame, ...]:
    """One bus's frames in the order of a cycle: SYNC, the drives' TPDOs, the sensor's request and answers, the
    RPDOs; then the heartbeats (the drives' and ours), at ``hb_rate``. ``ati_base``: the sensor's, if on this bus."""
    frames: list[PlannedFrame] = []
    if nodes:
        frames.append(_frame(SYNC_ID, 0, FrameKind.SYNC, None, fd, rate))
        for n in nodes:
            frames.append(_frame(TPDO1_BASE + n, TPDO1_DLC, FrameKind.TPDO1, n, fd, rate))
            frames.append(_frame(TPDO2_BASE + n, TPDO2_DLC, FrameKind.TPDO2, n, fd, rate))
    if ati_base is not None:  # a classic CAN device, also on an FD bus that tolerates it
        frames.append(_frame(ati_id(ati_base, AtiOp.READ_SG), 0, FrameKind.ATI_SG_REQUEST, None, False, rate))
        frames.append(_frame(ati_id(ati_base, AtiOp.READ_SG), 8, FrameKind.ATI_SG_EVEN, None, False, rate))
        frames.append(_frame(ati_id(ati_base, AtiOp.SG_ODD), 6, FrameKind.ATI_SG_ODD, None, False, rate))
    for n in nodes:
        frames.append(_frame(RPDO1_BASE + n, RPDO1_DLC, FrameKind.RPDO1, n, fd, rate))
    if nodes:
        for n in [*nodes, master_node]:
            frames.append(_frame(HEARTBEAT_BASE + n, 1, FrameKind.HEARTBEAT, n, fd, hb_rate))
    return tuple(frames)


def _check_ids(bus: Bus, nodes: Sequence[int], ati_base: int | None, master_node: int) -> None:
    """Refuse a bus on which two devices would use the same ID."""
    if ati_base is None:
        return
    used: dict[int, str] = {NMT_ID: "NMT", SYNC_ID: "SYNC", HEARTBEAT_BASE + master_node: "our heartbeat"}
    for n in nodes:
        used.update({cid: f"{kind.value} of node {n}" for cid, kind in canopen_ids(n).items()})
    clash = [f"{cid:#05x} ({used[cid]})" for cid in ati_ids(ati_base) if cid in used]
    if clash:
        raise ConfigError(f"bus {bus.name}: the ATI sensor at base {ati_base:#04x} uses IDs "
                          f"{ati_base << 4:#05x}..{(ati_base << 4) | 0xF:#05x}, which collide with "
                          f"{', '.join(clash)}: choose a base outside the CANopen ranges of these nodes "
                          f"(e.g. 0x68 → 0x680..0x68F) or put the sensor on its own bus")
