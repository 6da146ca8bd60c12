"""A simulated drive's object dictionary: its factory defaults, and the dictionary as its SDO
server and PDOs see it (the checks a CiA 301/402 device makes on every write).

The dictionary is a :class:`canopen.ObjectDictionary` built in code (exportable as an EDS with
:func:`canopen.export_od`); the SDO server is :class:`canopen.LocalNode`'s (expedited, segmented
and abort handling, its data store, read and write callbacks). Every index, code and PDO table is
the one the master uses (:mod:`nldamp.hal.can.canopen301`, :mod:`nldamp.hal.can.cia402`).
"""

from __future__ import annotations

import struct
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import canopen
from canopen import objectdictionary as cod
from canopen.sdo.exceptions import SdoAbortedError

from nldamp.errors import ConfigError
from nldamp.hal.can.canopen301 import (
    ABORT_CANNOT_MAP,
    ABORT_DEVICE_STATE,
    ABORT_INCOMPATIBLE,
    ABORT_PDO_LENGTH,
    ABORT_VALUE_RANGE,
    EMCY_BASE,
    MAP_OFFSET,
    MAX_MAPPED,
    NMT_ID,
    OD_COMM_CYCLE_PERIOD,
    OD_CONSUMER_HEARTBEAT,
    OD_DEVICE_NAME,
    OD_DEVICE_TYPE,
    OD_EMCY_COB_ID,
    OD_ERROR_REGISTER,
    OD_IDENTITY,
    OD_PRODUCER_HEARTBEAT,
    OD_RPDO1_COMM,
    OD_SOFTWARE_VERSION,
    OD_SYNC_COB_ID,
    OD_TPDO1_COMM,
    OD_TPDO1_MAP,
    PDO_EXTENDED,
    PDO_INVALID,
    PDO_NO_RTR,
    PDO_TRANSMISSION_SYNC,
    SYNC_ID,
    PdoEntry,
    map_entry,
    map_value,
)
from nldamp.hal.can.cia402 import (
    CST_PDOS,
    DEVICE_TYPE_SERVO,
    MODE_CST,
    OD_ABORT_CONNECTION_OPTION,
    OD_CONTROLWORD,
    OD_ERROR_CODE,
    OD_INTERPOLATION_PERIOD,
    OD_MODES_DISPLAY,
    OD_MODES_OF_OPERATION,
    OD_POSITION_ACTUAL,
    OD_QUICK_STOP_OPTION,
    OD_RATED_TORQUE,
    OD_STATUSWORD,
    OD_SUPPORTED_MODES,
    OD_TARGET_TORQUE,
    OD_TORQUE_ACTUAL,
    OD_TORQUE_OFFSET,
    OD_VELOCITY_ACTUAL,
    SUPPORTED_MODES_CST,
    interpolation_period,
)
from nldamp.hal.can.frame import U32_MAX

#: a made-up vendor ID ("NLDP" in ASCII), not one assigned by CiA: the drives are simulated
SIM_VENDOR_ID = 0x4E4C_4450

#: objects whose value the drive computes when read (never cached), and how a PDO packs them
LIVE_PACK = {OD_STATUSWORD: struct.Struct("<H"), OD_POSITION_ACTUAL: struct.Struct("<i"),
             OD_VELOCITY_ACTUAL: struct.Struct("<i"), OD_TORQUE_ACTUAL: struct.Struct("<h"),
             OD_ERROR_CODE: struct.Struct("<H"), OD_ERROR_REGISTER: struct.Struct("<B"),
             OD_MODES_DISPLAY: struct.Struct("<b")}


@dataclass(frozen=True)
class DriveConfig:
    """What a simulated drive ships with (its factory defaults); the master changes the writable
    ones over SDO, and NMT reset node brings them back.

    heartbeat_ms: producer heartbeat time 0x1017 [ms] (0: off, as drives commonly ship);
    abort_connection_option: 0x6007 (0 none, 1 fault, 2 disable voltage, 3 quick stop);
    quick_stop_option: 0x605A (0 disable at once; 1..4 stop, then switch on disabled; 5..8 stop
    and stay in quick stop active); mode_of_operation: 0x6060 at power-up (0: none; the master
    selects CST = 10); consumer_entries: how many heartbeats 0x1016 can watch.
    """

    vendor_id: int = SIM_VENDOR_ID
    product_code: int = 0x0000_0402
    revision: int = 0x0001_0000
    serial_base: int = 0x5100_0000  #: the serial number is serial_base + node id
    device_name: str = "nldamp simulated CiA 402 drive"
    software_version: str = "nldamp-sim 1.0"
    heartbeat_ms: int = 0
    abort_connection_option: int = 1
    quick_stop_option: int = 2
    mode_of_operation: int = 0
    consumer_entries: int = 2

    def __post_init__(self) -> None:
        for name, value, low, high in (("heartbeat_ms", self.heartbeat_ms, 0, 0xFFFF),
                                       ("abort_connection_option", self.abort_connection_option, 0, 3),
                                       ("quick_stop_option", self.quick_stop_option, 0, 8),
                                       ("consumer_entries", self.consumer_entries, 1, 127)):
            if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
                raise ConfigError(f"DriveConfig.{name} must be an integer in {low}..{high}, got {value!r}")
        if self.mode_of_operation not in (0, MODE_CST):
            raise ConfigError(f"DriveConfig.mode_of_operation must be 0 (none) or {MODE_CST} (CST, the only "
                              f"mode the simulated drive implements), got {self.mode_of_operation!r}")
        for name, value in (("vendor_id", self.vendor_id), ("product_code", self.product_code),
                            ("revision", self.revision), ("serial_base", self.serial_base)):
            if not isinstance(value, int) or not 0 <= value <= U32_MAX - 127:
                raise ConfigError(f"DriveConfig.{name} must be a U32, got {value!r}")


# ============================================================================================
# the factory defaults


def _var(name: str, index: int, sub: int, dtype: int, access: str, default: int | str,
         mappable: bool = False) -> cod.ODVariable:
    var = cod.ODVariable(name, index, sub)
    var.data_type = dtype
    var.access_type = access
    var.default = default  # type: ignore[assignment]  # canopen annotates int only; strings work
    var.pdo_mappable = mappable
    return var


def _record(od: cod.ObjectDictionary, name: str, index: int,
            members: Sequence[tuple[str, int, str, int | str]]) -> None:
    """A record with sub 0 = the highest sub-index and ``members`` at 1, 2, … (None skips one)."""
    rec = cod.ODRecord(name, index)
    subs = [i + 1 for i, m in enumerate(members) if m[0]]
    rec.add_member(_var("Highest sub-index supported", index, 0, cod.UNSIGNED8, "ro", max(subs)))
    for sub, (member, dtype, access, default) in zip(range(1, len(members) + 1), members, strict=True):
        if member:
            rec.add_member(_var(member, index, sub, dtype, access, default))
    od.add_object(rec)


def _mapping_record(od: cod.ObjectDictionary, name: str, index: int, mapping: Sequence[PdoEntry]) -> None:
    rec = cod.ODRecord(name, index)
    rec.add_member(_var("Number of mapped objects", index, 0, cod.UNSIGNED8, "rw", len(mapping)))
    for sub in range(1, MAX_MAPPED + 1):
        entry = mapping[sub - 1] if sub <= len(mapping) else (0, 0, 0)
        rec.add_member(_var(f"Mapped object {sub}", index, sub, cod.UNSIGNED32, "rw", map_value(entry)))
    od.add_object(rec)


def _pdo_records(od: cod.ObjectDictionary, node: int) -> None:
    """The communication and mapping parameters of :data:`~nldamp.hal.can.cia402.CST_PDOS`."""
    U8, U16, U32 = cod.UNSIGNED8, cod.UNSIGNED16, cod.UNSIGNED32
    for comm, base, mapping in CST_PDOS:
        if comm < OD_TPDO1_COMM:
            name = f"RPDO{comm - OD_RPDO1_COMM + 1}"
            _record(od, f"{name} communication parameter", comm,
                    [("COB-ID used by RPDO", U32, "rw", base + node),
                     ("Transmission type", U8, "rw", PDO_TRANSMISSION_SYNC)])
        else:
            name = f"TPDO{comm - OD_TPDO1_COMM + 1}"
            _record(od, f"{name} communication parameter", comm,
                    [("COB-ID used by TPDO", U32, "rw", PDO_NO_RTR | (base + node)),
                     ("Transmission type", U8, "rw", PDO_TRANSMISSION_SYNC),
                     ("Inhibit time", U16, "rw", 0), ("", 0, "", 0),
                     ("Event timer", U16, "rw", 0), ("SYNC start value", U8, "rw", 0)])
        _mapping_record(od, f"{name} mapping parameter", comm + MAP_OFFSET, mapping)


def drive_object_dictionary(node: int, rated_torque_mnm: int, period: float,
                            config: DriveConfig | None = None) -> cod.ObjectDictionary:
    """The object dictionary of one simulated drive, with its factory defaults (table in the
    module's tests and the issue report): identity, PDO parameters as :mod:`nldamp.hal.can.cia402`
    maps them (RPDO1 controlword + target torque; TPDO1 statusword + torque actual; TPDO2
    position + velocity; all synchronous, COB-IDs at their CiA 301 defaults), heartbeat, CiA 402
    objects. ``rated_torque_mnm``: motor rated torque 0x6076 [mN m]; ``period`` [s]: the
    communication cycle period 0x1006 and interpolation period 0x60C2 it ships with."""
    cfg = config or DriveConfig()
    if not 1 <= node <= 127:
        raise ConfigError(f"CANopen node id must be 1..127, got {node!r}")
    od = cod.ObjectDictionary()  # type: ignore[no-untyped-call]
    od.node_id = node
    od.device_information.vendor_name = "nldamp (simulated)"
    od.device_information.product_name = cfg.device_name
    od.device_information.vendor_number = cfg.vendor_id
    od.device_information.product_number = cfg.product_code
    od.device_information.revision_number = cfg.revision
    U8, U16, U32, I8, I16, I32, STR = (cod.UNSIGNED8, cod.UNSIGNED16, cod.UNSIGNED32, cod.INTEGER8,
                                       cod.INTEGER16, cod.INTEGER32, cod.VISIBLE_STRING)
    period_us = round(period * 1e6)
    ip_value, ip_index = interpolation_period(period)
    for var in (
        _var("Device type", OD_DEVICE_TYPE, 0, U32, "ro", DEVICE_TYPE_SERVO),
        _var("Error register", OD_ERROR_REGISTER, 0, U8, "ro", 0, mappable=True),
        _var("COB-ID SYNC", OD_SYNC_COB_ID, 0, U32, "rw", SYNC_ID),
        _var("Communication cycle period", OD_COMM_CYCLE_PERIOD, 0, U32, "rw", period_us),
        _var("Manufacturer device name", OD_DEVICE_NAME, 0, STR, "ro", cfg.device_name),
        _var("Manufacturer software version", OD_SOFTWARE_VERSION, 0, STR, "ro", cfg.software_version),
        _var("COB-ID EMCY", OD_EMCY_COB_ID, 0, U32, "ro", EMCY_BASE + node),
        _var("Producer heartbeat time", OD_PRODUCER_HEARTBEAT, 0, U16, "rw", cfg.heartbeat_ms),
        _var("Abort connection option code", OD_ABORT_CONNECTION_OPTION, 0, I16, "rw",
             cfg.abort_connection_option),
        _var("Error code", OD_ERROR_CODE, 0, U16, "ro", 0, mappable=True),
        _var("Controlword", OD_CONTROLWORD, 0, U16, "rw", 0, mappable=True),
        _var("Statusword", OD_STATUSWORD, 0, U16, "ro", 0, mappable=True),
        _var("Quick stop option code", OD_QUICK_STOP_OPTION, 0, I16, "rw", cfg.quick_stop_option),
        _var("Modes of operation", OD_MODES_OF_OPERATION, 0, I8, "rw", cfg.mode_of_operation, mappable=True),
        _var("Modes of operation display", OD_MODES_DISPLAY, 0, I8, "ro", cfg.mode_of_operation, mappable=True),
        _var("Position actual value", OD_POSITION_ACTUAL, 0, I32, "ro", 0, mappable=True),
        _var("Velocity actual value", OD_VELOCITY_ACTUAL, 0, I32, "ro", 0, mappable=True),
        _var("Target torque", OD_TARGET_TORQUE, 0, I16, "rw", 0, mappable=True),
        _var("Motor rated torque", OD_RATED_TORQUE, 0, U32, "ro", rated_torque_mnm),
        _var("Torque actual value", OD_TORQUE_ACTUAL, 0, I16, "ro", 0, mappable=True),
        _var("Torque offset", OD_TORQUE_OFFSET, 0, I16, "rw", 0, mappable=True),
        _var("Supported drive modes", OD_SUPPORTED_MODES, 0, U32, "ro", SUPPORTED_MODES_CST),
    ):
        od.add_object(var)
    _record(od, "Consumer heartbeat time", OD_CONSUMER_HEARTBEAT,
            [(f"Consumer heartbeat time {i + 1}", U32, "rw", 0) for i in range(cfg.consumer_entries)])
    _record(od, "Identity object", OD_IDENTITY,
            [("Vendor-ID", U32, "ro", cfg.vendor_id), ("Product code", U32, "ro", cfg.product_code),
             ("Revision number", U32, "ro", cfg.revision), ("Serial number", U32, "ro", cfg.serial_base + node)])
    _pdo_records(od, node)
    _record(od, "Interpolation time period", OD_INTERPOLATION_PERIOD,
            [("Interpolation time period value", U8, "rw", ip_value),
             ("Interpolation time index", I8, "rw", ip_index)])
    return od


# ============================================================================================
# the dictionary at run time


@dataclass(frozen=True, slots=True)
class Pdo:
    """One PDO as its communication and mapping parameters configure it."""

    number: int  #: 1-based
    cob_id: int
    valid: bool
    transmission: int
    entries: tuple[PdoEntry, ...]

    @property
    def dlc(self) -> int:
        return sum(bits for _, _, bits in self.entries) // 8


@dataclass
class Consumer:
    """One heartbeat consumer entry of 0x1016, and what it has seen."""

    node: int
    time: float  #: [s]
    last: float | None = None
    lost: bool = False


#: the values an object accepts, of those a write checks by range only
_RANGES = {OD_ABORT_CONNECTION_OPTION: (0, 3), OD_QUICK_STOP_OPTION: (0, 8)}
_PDO_COMMS = frozenset(comm for comm, _, _ in CST_PDOS)
_PDO_MAPS = frozenset(comm + MAP_OFFSET for comm, _, _ in CST_PDOS)


class _DriveNode(canopen.LocalNode):
    """canopen's local node (SDO server, data store, callbacks) without the NmtSlave hook on
    0x1017: its heartbeat is a wall-clock periodic task; the drive's runs on the injected clock."""

    def __init__(self, node_id: int, od: cod.ObjectDictionary, stored: Callable[[int, int], None]) -> None:
        super().__init__(node_id, od)
        self._write_callbacks.clear()
        self._stored = stored

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        super().set_data(index, subindex, data, check_writable)
        self._stored(index, subindex)  # after the store: the value cache must not keep the old one


class DriveDictionary:
    """One drive's object dictionary at run time: the SDO server's store, with the checks a CiA
    301/402 device makes on every write (a refused write is an SDO abort), a cache of the stored
    values the cyclic path reads every SYNC, and the PDOs and heartbeat consumers as configured.

    ``live(index, sub)``: the value of an object the drive computes when read (None: a stored
    one); ``act(index, sub, value)``: what an accepted write does to the drive, called before the
    value is stored (raising SdoAbortedError refuses it).
    """

    def __init__(self, node: int, rated_torque_mnm: int, period: float, config: DriveConfig,
                 live: Callable[[int, int], int | None], act: Callable[[int, int, int], None]) -> None:
        self.node = node
        self.config = config
        self.od = drive_object_dictionary(node, rated_torque_mnm, period, config)
        self._live, self._act = live, act
        self._cache: dict[tuple[int, int], int] = {}
        self._pdos: dict[int, Pdo] | None = None
        self._consumers: list[Consumer] | None = None
        self.local = _DriveNode(node, self.od, self._forget)
        self.local.add_read_callback(self._on_read)  # type: ignore[no-untyped-call]
        self.local.add_write_callback(self._on_write)  # type: ignore[no-untyped-call]

    # ---------------------------------------------------------------- values

    def read(self, index: int, subindex: int = 0) -> int | str:
        """An object's current value, as the SDO server would upload it."""
        var = self.od.get_variable(index, subindex)
        if var is None:
            raise ConfigError(f"drive {self.node} has no object {index:#06x}:{subindex}")
        value = var.decode_raw(self.local.get_data(index, subindex))
        if isinstance(value, int | str):
            return value
        raise ConfigError(f"object {index:#06x}:{subindex} is neither an integer nor a string")

    def value(self, index: int, subindex: int = 0) -> int:
        """An integer object's value; stored ones are cached until the next store (the cyclic
        path reads a few per SYNC), live ones are always fresh."""
        key = (index, subindex)
        if key in self._cache:
            return self._cache[key]
        value = self.read(index, subindex)
        if not isinstance(value, int):
            raise ConfigError(f"object {index:#06x}:{subindex} is not an integer")
        if index not in LIVE_PACK:
            self._cache[key] = value
        return value

    def raw(self, index: int, subindex: int) -> bytes:
        """The bytes a PDO carries for an object; live ones packed directly (the cyclic path)."""
        live = self._live(index, subindex)
        if live is not None:
            return LIVE_PACK[index].pack(live)
        return self.local.get_data(index, subindex)

    def store(self, index: int, subindex: int, data: bytes) -> None:
        """Write as an RPDO does: through the write checks (SdoAbortedError: refused)."""
        self.local.set_data(index, subindex, data)

    def reset(self, communication_only: bool) -> None:
        """NMT reset: every value back to its default (reset node), or only the communication
        objects 0x1000..0x1FFF (reset communication)."""
        if communication_only:
            for index in [i for i in self.local.data_store if 0x1000 <= i <= 0x1FFF]:
                del self.local.data_store[index]
        else:
            self.local.data_store.clear()
        self._cache.clear()
        self._pdos = None
        self._consumers = None

    def _forget(self, index: int, subindex: int) -> None:
        """After a store: drop what was derived from the old value."""
        self._cache.pop((index, subindex), None)
        if 0x1400 <= index <= 0x1BFF:
            self._pdos = None
        elif index == OD_CONSUMER_HEARTBEAT:
            self._consumers = None

    def _on_read(self, index: int, subindex: int, od: cod.ODVariable | None = None) -> int | None:
        return self._live(index, subindex)

    # ---------------------------------------------------------------- what is configured

    def pdos(self) -> dict[int, Pdo]:
        """The PDOs as configured now, by communication parameter index."""
        if self._pdos is None:
            pdos = {}
            for comm, _, _ in CST_PDOS:
                cob = self.value(comm, 1)
                number = comm - (OD_RPDO1_COMM if comm < OD_TPDO1_COMM else OD_TPDO1_COMM) + 1
                pdos[comm] = Pdo(number, cob & 0x7FF, not cob & PDO_INVALID, self.value(comm, 2),
                                 self._mapping(comm + MAP_OFFSET))
            self._pdos = pdos
        return self._pdos

    def consumers(self) -> list[Consumer]:
        """The heartbeat consumer entries of 0x1016 that watch a node."""
        if self._consumers is None:
            out = []
            for sub in range(1, self.config.consumer_entries + 1):
                v = self.value(OD_CONSUMER_HEARTBEAT, sub)
                if v & 0xFFFF:
                    out.append(Consumer(v >> 16 & 0xFF, (v & 0xFFFF) / 1000.0))
            self._consumers = out
        return self._consumers

    def _mapping(self, map_index: int, count: int | None = None) -> tuple[PdoEntry, ...]:
        n = self.value(map_index, 0) if count is None else count
        return tuple(map_entry(self.value(map_index, sub)) for sub in range(1, n + 1))

    # ---------------------------------------------------------------- the write checks

    def _on_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        """Checks every write (raising SdoAbortedError refuses it), then lets the drive act on it;
        canopen stores the value after this returns."""
        value = od.decode_raw(bytes(data))
        if not isinstance(value, int):
            return
        if index in _RANGES and not _RANGES[index][0] <= value <= _RANGES[index][1]:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == OD_MODES_OF_OPERATION and value not in (0, MODE_CST):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if index == OD_SYNC_COB_ID and value != SYNC_ID:
            raise SdoAbortedError(ABORT_VALUE_RANGE)  # the drives consume SYNC on 0x080 only
        if index == OD_CONSUMER_HEARTBEAT and subindex >= 1:
            self._check_consumer(subindex, value)
        elif index in _PDO_COMMS:
            self._check_pdo_comm(index, subindex, value)
        elif index in _PDO_MAPS:
            self._check_pdo_map(index, subindex, value)
        elif index == OD_INTERPOLATION_PERIOD and subindex == 2 and not -6 <= value <= 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        self._act(index, subindex, value)

    def _check_consumer(self, subindex: int, value: int) -> None:
        node, ms = value >> 16 & 0xFF, value & 0xFFFF
        if value >> 24 or (ms and not 1 <= node <= 127):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if ms:
            for sub in range(1, self.config.consumer_entries + 1):
                other = self.value(OD_CONSUMER_HEARTBEAT, sub)
                if sub != subindex and other & 0xFFFF and (other >> 16 & 0xFF) == node:
                    raise SdoAbortedError(ABORT_INCOMPATIBLE)  # one node watched twice

    def _check_pdo_comm(self, index: int, subindex: int, value: int) -> None:
        receive = index < OD_TPDO1_COMM
        old = self.value(index, 1)
        if subindex == 1:
            if value & PDO_EXTENDED or not 0x001 <= value & 0x1FFF_FFFF <= 0x7FF or value & 0x7FF in (NMT_ID, SYNC_ID):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if not old & PDO_INVALID and not value & PDO_INVALID and (old ^ value) & 0x7FF:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # bits 0-29 fixed while the PDO exists
            if not value & PDO_INVALID:
                self._check_entries(self._mapping(index + MAP_OFFSET), receive)
        elif subindex == 2:
            allowed = (0 <= value <= 240 or value >= 254) if receive else 0 <= value <= 240
            if not allowed:
                raise SdoAbortedError(ABORT_VALUE_RANGE)

    def _check_entries(self, entries: Sequence[PdoEntry], receive: bool) -> None:
        bits = 0
        for index, sub, length in entries:
            var = self.od.get_variable(index, sub)
            if var is None or not var.pdo_mappable or len(var) != length:
                raise SdoAbortedError(ABORT_CANNOT_MAP)
            if (receive and not var.writable) or (not receive and not var.readable):
                raise SdoAbortedError(ABORT_CANNOT_MAP)
            bits += length
        if bits > 64:
            raise SdoAbortedError(ABORT_PDO_LENGTH)

    def _check_pdo_map(self, index: int, subindex: int, value: int) -> None:
        if not self.value(index - MAP_OFFSET, 1) & PDO_INVALID:
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # CiA 301: make the PDO invalid first
        receive = index < OD_TPDO1_MAP
        if subindex == 0:
            if value > MAX_MAPPED:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._check_entries(self._mapping(index, value), receive)
        else:
            if self.value(index, 0) != 0:
                raise SdoAbortedError(ABORT_DEVICE_STATE)  # CiA 301: set sub 0 to 0 first
            if value:
                self._check_entries([map_entry(value)], receive)
