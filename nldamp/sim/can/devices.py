"""Simulated CAN devices: CiA 402 drives in cyclic synchronous torque (CST) mode and an ATI Net
CAN OEM force/torque sensor, on any python-can bus — the ``virtual`` interface in tests, SocketCAN
``vcan0`` under ``nldamp can-sim``. A real CANopen master (the ``canopen`` package, can-utils, the
product's ``CanRobot``) talks to them as to real devices; every frame they send or accept is the
one :mod:`nldamp.hal.can.codec` encodes (DESIGN §4).

Pieces:

* :class:`SimDrive` — one CiA 402 drive per joint: NMT (boot-up, pre-operational, operational,
  stopped, resets), an SDO server over the object dictionary of :func:`drive_object_dictionary`
  (identity, supported modes with CST, PDO communication and mapping parameters readable and
  writable, heartbeat producer 0x1017 and consumer 0x1016, reaction 0x6007 to a lost master), the
  CiA 402 power state machine (:func:`next_drive_state`) driven by controlword writes by SDO or
  RPDO, and EMCY.
* :class:`SimCanArm` — the joints of one arm: N drives sharing one
  :class:`~nldamp.sim.world.SimWorld`. Torque ‰ → N m and rad → counts with each joint's
  :class:`~nldamp.hal.can.codec.JointScale`.
* :class:`SimAtiSensor` — answers ATI requests from the world's sensor sample, through a
  calibration matrix and counts per unit (:func:`realistic_calibration`).
* :class:`SimCanDevices` — the I/O: receives frames from one bus, routes them, sends the answers,
  runs the timers (heartbeats, heartbeat consumer, late frames) on an injected
  :class:`~nldamp.types.Clock`, and injects faults (:meth:`SimCanDevices.inject`).

**Lockstep.** The plant advances on SYNC, one communication cycle period (0x1006) per SYNC, so a
run is deterministic whatever the machine's speed. On each SYNC (DESIGN §4 cycle) every drive in
NMT operational, in this order:

1. the world advances one period under the torques applied at the previous SYNC — a joint is
   *driven* when its drive is NMT operational, in operation enabled and in CST (0x6061 = 10); the
   others get zero torque, and with ``brakes=True`` (the default) the whole arm is held by its
   brakes while any joint is not driven (the plant brakes all joints together);
2. RPDOs received since the previous SYNC are applied (controlword → state machine, target
   torque latched for the coming period);
3. TPDO1 (statusword, torque actual) and TPDO2 (position, velocity) are sent, sampled at this
   SYNC: the world now sits at the SYNC instant.

So a torque sent after the TPDOs of SYNC k acts over the period from SYNC k + 1 to SYNC k + 2,
as on a real CST drive: one period of transport delay, which ``nldamp simulate`` does not have.
Between SYNCs the world stands still at the last SYNC instant, so an F/T request answered after
SYNC k reads the wrench of the same instant as the joint state in the TPDOs of SYNC k. Without
SYNC the world does not move (the lockstep clock is the master's SYNC).

**canopen pieces.** The object dictionary is a :class:`canopen.ObjectDictionary` built in code
(exportable as an EDS with :func:`canopen.export_od`); each drive's SDO server is
:class:`canopen.LocalNode`'s (expedited, segmented and abort handling, its data store, read and
write callbacks), attached to a :class:`canopen.Network` subclass that never connects and sends
through :class:`SimCanDevices` (canopen's documented hook for custom back ends). canopen's
``NmtSlave`` heartbeat (a wall-clock periodic task) and its PDO classes (no TPDOs on SYNC for a
local node, DESIGN §4) are not used: NMT, heartbeat, EMCY and the cyclic path are ours, on the
injected clock.

**Faults.** :meth:`SimCanDevices.inject` queues a fault that takes effect at the devices' next
processing step; :data:`FAULT_KINDS` lists them with their parameters.

**Simplifications** (a real drive may differ): only CST is implemented (0x6502 says so; 0x6060
accepts 0 and 10); a write of 0x1006 to any drive sets the period of the whole arm (the world has
one clock; it must be a whole number of plant steps); 0x60C2 is stored, not used; TPDO
transmission types 0 (on SYNC when changed) and 1..240 (every n-th SYNC) are supported, RPDO
types 0..240 (applied at the next SYNC) and 254/255 (at once); SYNC start value, inhibit time and
event timer are stored, not used; a lost master heartbeat does not change the NMT state (as if
0x1029 = 1); fault reaction and quick stop ramp last until the next SYNC or one period.
"""

from __future__ import annotations

import logging
import math
import queue
import struct
import threading
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Protocol

import can
import canopen
import numpy as np
from canopen import objectdictionary as cod
from canopen.sdo.exceptions import SdoAbortedError
from numpy.typing import ArrayLike, NDArray

from nldamp.clock import Clock, RealTimeClock
from nldamp.errors import ConfigError, FrameError
from nldamp.ft.frames import SensorMounting, ToolLoad
from nldamp.hal.can.codec import (
    ATI_STATUS_ANY_ERROR,
    HEARTBEAT_BASE,
    INT16_MAX,
    INT16_MIN,
    INT32_MAX,
    INT32_MIN,
    MODE_CST,
    NMT_ID,
    OD_ABORT_CONNECTION_OPTION,
    OD_COMM_CYCLE_PERIOD,
    OD_CONSUMER_HEARTBEAT,
    OD_CONTROLWORD,
    OD_INTERPOLATION_PERIOD,
    OD_MODES_OF_OPERATION,
    OD_POSITION_ACTUAL,
    OD_PRODUCER_HEARTBEAT,
    OD_RATED_TORQUE,
    OD_STATUSWORD,
    OD_TARGET_TORQUE,
    OD_TORQUE_ACTUAL,
    OD_TORQUE_OFFSET,
    OD_VELOCITY_ACTUAL,
    PDO_TRANSMISSION_SYNC,
    RPDO1_BASE,
    RPDO1_MAPPING,
    SDO_REQUEST_BASE,
    SDO_RESPONSE_BASE,
    STATUSWORD_OF,
    SYNC_ID,
    TPDO1_BASE,
    TPDO1_MAPPING,
    TPDO2_BASE,
    TPDO2_MAPPING,
    AtiOp,
    DriveState,
    Frame,
    JointScale,
    NmtCommand,
    NmtState,
    PdoEntry,
    ati_ids,
    decode_ati_request,
    decode_heartbeat,
    decode_nmt,
    decode_sync,
    encode_ati_calibration,
    encode_ati_counts,
    encode_ati_firmware,
    encode_ati_matrix_row,
    encode_ati_serial,
    encode_ati_sg,
    encode_ati_units,
    encode_emcy,
    encode_heartbeat,
    from_message,
    interpolation_period,
    permille_to_torque,
    rad_per_s_to_counts_per_s,
    rad_to_counts,
    to_message,
)
from nldamp.hal.can.codec import ati_wrench_to_gauges as _wrench_to_gauges
from nldamp.hal.can.config import EXAMPLE_SCALE
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld

log = logging.getLogger(__name__)

# ============================================================================================
# object dictionary: indices beyond the codec's, abort and EMCY codes

OD_DEVICE_TYPE = 0x1000
OD_ERROR_REGISTER = 0x1001
OD_SYNC_COB_ID = 0x1005
OD_DEVICE_NAME = 0x1008
OD_SOFTWARE_VERSION = 0x100A
OD_EMCY_COB_ID = 0x1014
OD_IDENTITY = 0x1018
OD_RPDO1_COMM, OD_RPDO1_MAP = 0x1400, 0x1600
OD_TPDO1_COMM, OD_TPDO1_MAP = 0x1800, 0x1A00
OD_TPDO2_COMM, OD_TPDO2_MAP = 0x1801, 0x1A01
OD_ERROR_CODE = 0x603F
OD_QUICK_STOP_OPTION = 0x605A
OD_MODES_DISPLAY = 0x6061
OD_SUPPORTED_MODES = 0x6502

#: 0x1000: CiA 402 (0x192) servo drive (additional information 0x02)
DEVICE_TYPE_SERVO = 0x0002_0192
#: 0x6502 bit of a mode m (1..10) is m − 1: cyclic synchronous torque is bit 9
SUPPORTED_MODES_CST = 1 << (MODE_CST - 1)
#: a made-up vendor ID ("NLDP" in ASCII), not one assigned by CiA: the drives are simulated
SIM_VENDOR_ID = 0x4E4C_4450

PDO_INVALID = 1 << 31  #: COB-ID bit 31: the PDO does not exist
PDO_NO_RTR = 1 << 30  #: COB-ID bit 30: no remote transmission request
PDO_EXTENDED = 1 << 29  #: COB-ID bit 29: 29-bit identifier (not supported)
MAX_MAPPED = 8  #: mapping entries per PDO

ABORT_UNSUPPORTED_ACCESS = 0x0601_0000
ABORT_CANNOT_MAP = 0x0604_0041
ABORT_PDO_LENGTH = 0x0604_0042
ABORT_INCOMPATIBLE = 0x0604_0043
ABORT_VALUE_RANGE = 0x0609_0030
ABORT_DEVICE_STATE = 0x0800_0022

EMCY_NO_ERROR = 0x0000
EMCY_CONTINUOUS_OVERCURRENT = 0x2310  #: CiA 402; the default injected EMCY
EMCY_HEARTBEAT = 0x8130  #: life guard or heartbeat error (CiA 301)
EMCY_PDO_LENGTH = 0x8210  #: PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220

# statusword bits beyond the state pattern
_SW_VOLTAGE_ENABLED = 1 << 4
_SW_REMOTE = 1 << 9
_SW_FOLLOWING = 1 << 12  #: CSx modes: the drive follows the target value

#: objects whose value the drive computes when read (never cached), and how a PDO packs them
_PACK = {OD_STATUSWORD: struct.Struct("<H"), OD_POSITION_ACTUAL: struct.Struct("<i"),
         OD_VELOCITY_ACTUAL: struct.Struct("<i"), OD_TORQUE_ACTUAL: struct.Struct("<h"),
         OD_ERROR_CODE: struct.Struct("<H"), OD_ERROR_REGISTER: struct.Struct("<B"),
         OD_MODES_DISPLAY: struct.Struct("<b")}
_LIVE = frozenset(_PACK)

_POWERED = (DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED,
            DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT_REACTION_ACTIVE)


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
            if not isinstance(value, int) or not 0 <= value <= 0xFFFF_FFFF - 127:
                raise ConfigError(f"DriveConfig.{name} must be a U32, got {value!r}")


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
        rec.add_member(_var(f"Mapped object {sub}", index, sub, cod.UNSIGNED32, "rw", _map_value(entry)))
    od.add_object(rec)


def _map_value(entry: PdoEntry) -> int:
    index, sub, bits = entry
    return index << 16 | sub << 8 | bits


def drive_object_dictionary(node: int, rated_torque_mnm: int, period: float,
                            config: DriveConfig | None = None) -> cod.ObjectDictionary:
    """The object dictionary of one simulated drive, with its factory defaults (table in the
    module's tests and the issue report): identity, PDO parameters as :mod:`nldamp.hal.can.codec`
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
        _var("COB-ID EMCY", OD_EMCY_COB_ID, 0, U32, "ro", 0x80 + node),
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
    _record(od, "RPDO1 communication parameter", OD_RPDO1_COMM,
            [("COB-ID used by RPDO", U32, "rw", RPDO1_BASE + node),
             ("Transmission type", U8, "rw", PDO_TRANSMISSION_SYNC)])
    _mapping_record(od, "RPDO1 mapping parameter", OD_RPDO1_MAP, RPDO1_MAPPING)
    for comm, mapping_index, base, mapping in ((OD_TPDO1_COMM, OD_TPDO1_MAP, TPDO1_BASE, TPDO1_MAPPING),
                                               (OD_TPDO2_COMM, OD_TPDO2_MAP, TPDO2_BASE, TPDO2_MAPPING)):
        n = comm - OD_TPDO1_COMM + 1
        _record(od, f"TPDO{n} communication parameter", comm,
                [("COB-ID used by TPDO", U32, "rw", PDO_NO_RTR | (base + node)),
                 ("Transmission type", U8, "rw", PDO_TRANSMISSION_SYNC),
                 ("Inhibit time", U16, "rw", 0), ("", 0, "", 0),
                 ("Event timer", U16, "rw", 0), ("SYNC start value", U8, "rw", 0)])
        _mapping_record(od, f"TPDO{n} mapping parameter", mapping_index, mapping)
    _record(od, "Interpolation time period", OD_INTERPOLATION_PERIOD,
            [("Interpolation time period value", U8, "rw", ip_value),
             ("Interpolation time index", I8, "rw", ip_index)])
    return od


# ============================================================================================
# CiA 402 power state machine, as a pure function


def next_drive_state(state: DriveState, controlword: int, previous: int, *, quick_stop_option: int = 2,
                     fault_active: bool = False) -> DriveState:
    """The state a drive in ``state`` enters when it receives ``controlword`` (``previous``: the
    controlword before it, for the rising edge of bit 7). CiA 402 transitions 2–12, 15, 16:

    * fault reset (bit 7 rising): FAULT → SWITCH_ON_DISABLED (15) unless ``fault_active`` (the
      cause persists); bit 7 set never commands anything else;
    * disable voltage (bit 1 = 0): → SWITCH_ON_DISABLED (7, 9, 10, 12);
    * quick stop (bits 2, 1 = 0, 1): OPERATION_ENABLED → QUICK_STOP_ACTIVE (11); READY_TO_SWITCH_ON,
      SWITCHED_ON → SWITCH_ON_DISABLED (7, 10);
    * shutdown (…110): SWITCH_ON_DISABLED, SWITCHED_ON, OPERATION_ENABLED → READY_TO_SWITCH_ON (2, 6, 8);
    * switch on / disable operation (0111): READY_TO_SWITCH_ON → SWITCHED_ON (3), OPERATION_ENABLED
      → SWITCHED_ON (5);
    * enable operation (1111): SWITCHED_ON → OPERATION_ENABLED (4), READY_TO_SWITCH_ON → (3 + 4),
      QUICK_STOP_ACTIVE → OPERATION_ENABLED (16) when 0x605A is 5..8.

    FAULT and FAULT_REACTION_ACTIVE ignore every other command.
    """
    S = DriveState
    if state in (S.FAULT, S.FAULT_REACTION_ACTIVE):
        rising = bool(controlword & 0x80) and not previous & 0x80
        if state is S.FAULT and rising and not fault_active:
            return S.SWITCH_ON_DISABLED
        return state
    if controlword & 0x80:
        return state
    if state is S.NOT_READY_TO_SWITCH_ON:
        return state
    if not controlword & 0x02:  # disable voltage
        return S.SWITCH_ON_DISABLED
    if not controlword & 0x04:  # quick stop
        if state is S.OPERATION_ENABLED:
            return S.QUICK_STOP_ACTIVE
        if state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
            return S.SWITCH_ON_DISABLED
        return state
    if not controlword & 0x01:  # shutdown
        if state in (S.SWITCH_ON_DISABLED, S.SWITCHED_ON, S.OPERATION_ENABLED):
            return S.READY_TO_SWITCH_ON
        return state
    if not controlword & 0x08:  # switch on / disable operation
        if state in (S.READY_TO_SWITCH_ON, S.OPERATION_ENABLED):
            return S.SWITCHED_ON
        return state
    # enable operation
    if state in (S.READY_TO_SWITCH_ON, S.SWITCHED_ON):
        return S.OPERATION_ENABLED
    if state is S.QUICK_STOP_ACTIVE and 5 <= quick_stop_option <= 8:
        return S.OPERATION_ENABLED
    return state


def statusword_of(state: DriveState, *, following: bool = False) -> int:
    """The statusword a drive in ``state`` reports: the CiA 402 pattern, voltage enabled (bit 4)
    while powered, remote (bit 9: controlled over the bus), and in CST bit 12 when it follows
    the target torque."""
    sw = STATUSWORD_OF[state] | _SW_REMOTE
    if state in _POWERED:
        sw |= _SW_VOLTAGE_ENABLED
    if following:
        sw |= _SW_FOLLOWING
    return sw


def error_register_of(code: int) -> int:
    """The error register 0x1001 that goes with an EMCY error code (0 for 0x0000): generic (bit 0)
    plus current (0x2xxx, bit 1), voltage (0x3xxx, bit 2), temperature (0x4xxx, bit 3) or
    communication (0x8xxx, bit 4)."""
    if code == EMCY_NO_ERROR:
        return 0
    return 0x01 | {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10}.get(code >> 12, 0)


# ============================================================================================
# canopen glue: a network that sends through us, a local node without the wall-clock heartbeat


class _FrameNetwork(canopen.Network):
    """A canopen network that never connects: what canopen sends (SDO responses) goes to
    ``send`` as a :class:`Frame` (canopen's documented hook for a custom back end)."""

    def __init__(self, send: Callable[[Frame], None]) -> None:
        super().__init__()
        self._send_frame = send

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._send_frame(Frame(can_id, bytes(data)))


class _DriveNode(canopen.LocalNode):
    """canopen's local node (SDO server, data store, callbacks) without the NmtSlave hook on
    0x1017: its heartbeat is a wall-clock periodic task; ours runs on the injected clock."""

    def __init__(self, node_id: int, od: cod.ObjectDictionary, stored: Callable[[int, int], None]) -> None:
        super().__init__(node_id, od)
        self._write_callbacks.clear()
        self._stored = stored

    def set_data(self, index: int, subindex: int, data: bytes, check_writable: bool = False) -> None:
        super().set_data(index, subindex, data, check_writable)
        self._stored(index, subindex)  # after the store: the drive's value cache must not keep the old one


@dataclass(frozen=True, slots=True)
class _Pdo:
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
class _Consumer:
    """One heartbeat consumer entry of 0x1016."""

    node: int
    time: float  #: [s]
    last: float | None = None
    lost: bool = False


# ============================================================================================
# the drive


class SimDrive:
    """One simulated CiA 402 drive (see the module docstring); made by :class:`SimCanArm`.

    ``joint``: its index in the arm's world; the arm supplies q, q̇ and applies the torque.
    """

    def __init__(self, arm: SimCanArm, node: int, joint: int, scale: JointScale, config: DriveConfig,
                 period: float) -> None:
        self.arm = arm
        self.node = node
        self.joint = joint
        self.scale = scale
        self.config = config
        rated_mnm = round(scale.rated_torque / scale.gear_ratio * 1000.0)
        self.od = drive_object_dictionary(node, rated_mnm, period, config)
        self._cache: dict[tuple[int, int], int] = {}
        self._local = _DriveNode(node, self.od, self._forget)
        self._local.add_read_callback(self._on_read)  # type: ignore[no-untyped-call]
        self._local.add_write_callback(self._on_write)  # type: ignore[no-untyped-call]
        self._port: _Port | None = None
        self.nmt: NmtState = NmtState.BOOTUP
        self.state = DriveState.NOT_READY_TO_SWITCH_ON
        self._booted = False
        self._persistent_fault: int | None = None  #: an injected cause a fault reset cannot clear
        self.pdo_rejects = 0  #: RPDO values an object refused (not applied)
        self._reset_runtime()

    # ---------------------------------------------------------------- state of one power cycle

    def _reset_runtime(self) -> None:
        self._cw_prev = 0
        self._torque_applied = 0  #: ‰ over the period that ended at the last SYNC
        self._latched_target = 0  #: ‰ latched at the last SYNC for the coming period
        self._rpdo_buffer: dict[int, bytes] = {}
        self._tpdo_last: dict[int, bytes] = {}
        self._sync_count = 0
        self._reaction_due: float | None = None
        self._fault_code = EMCY_NO_ERROR
        self._reset_communication_runtime()

    def _reset_communication_runtime(self) -> None:
        self._pdos: dict[int, _Pdo] | None = None
        self._consumers: list[_Consumer] | None = None
        self._hb_next: float | None = None

    @property
    def port(self) -> _Port:
        if self._port is None:
            raise ConfigError(f"drive {self.node} is not attached to a bus: give its arm to SimCanDevices")
        return self._port

    # ---------------------------------------------------------------- object dictionary access

    def read(self, index: int, subindex: int = 0) -> int | str:
        """An object's current value, as the SDO server would upload it."""
        var = self.od.get_variable(index, subindex)
        if var is None:
            raise ConfigError(f"drive {self.node} has no object {index:#06x}:{subindex}")
        value = var.decode_raw(self._local.get_data(index, subindex))
        if isinstance(value, int | str):
            return value
        raise ConfigError(f"object {index:#06x}:{subindex} is neither an integer nor a string")

    def _int(self, index: int, subindex: int = 0) -> int:
        """An integer object's value; stored ones are cached until the next store (the cyclic
        path reads a few per SYNC), live ones are always fresh."""
        key = (index, subindex)
        if key in self._cache:
            return self._cache[key]
        value = self.read(index, subindex)
        if not isinstance(value, int):
            raise ConfigError(f"object {index:#06x}:{subindex} is not an integer")
        if index not in _LIVE:
            self._cache[key] = value
        return value

    def _forget(self, index: int, subindex: int) -> None:
        """After a store: drop what was derived from the old value."""
        self._cache.pop((index, subindex), None)
        if 0x1400 <= index <= 0x1BFF:
            self._pdos = None
        elif index == OD_CONSUMER_HEARTBEAT:
            self._consumers = None

    def _raw(self, index: int, subindex: int) -> bytes:
        """The bytes a PDO carries for an object; live ones packed directly (the cyclic path)."""
        live = self._on_read(index, subindex)
        if live is not None:
            return _PACK[index].pack(live)
        return self._local.get_data(index, subindex)

    def _on_read(self, index: int, subindex: int, od: cod.ODVariable | None = None) -> int | None:
        """Live values: what the drive measures or reports now."""
        if index == OD_STATUSWORD:
            return self.statusword
        if index == OD_POSITION_ACTUAL:
            return self.position_counts
        if index == OD_VELOCITY_ACTUAL:
            return self.velocity_counts
        if index == OD_TORQUE_ACTUAL:
            return self._torque_applied
        if index == OD_ERROR_CODE:
            return self._fault_code
        if index == OD_ERROR_REGISTER:
            return error_register_of(self._fault_code)
        if index == OD_MODES_DISPLAY:
            return self._int(OD_MODES_OF_OPERATION)  # a mode switch completes at once
        return None

    def _on_write(self, index: int, subindex: int, od: cod.ODVariable, data: bytes) -> None:
        """Checks every write (raising SdoAbortedError refuses it) and acts on the ones that do
        something; canopen stores the value after this returns."""
        value = od.decode_raw(bytes(data))
        if not isinstance(value, int):
            return
        if index == OD_CONTROLWORD:
            self._apply_controlword(value)
        elif index == OD_MODES_OF_OPERATION:
            if value not in (0, MODE_CST):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == OD_COMM_CYCLE_PERIOD:
            self.arm.set_period_us(value)
        elif index == OD_PRODUCER_HEARTBEAT:
            self._hb_next = None if value == 0 else self.port.now() + value / 1000.0
        elif index == OD_CONSUMER_HEARTBEAT and subindex >= 1:
            self._check_consumer(subindex, value)
        elif index == OD_ABORT_CONNECTION_OPTION:
            if not 0 <= value <= 3:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == OD_QUICK_STOP_OPTION:
            if not 0 <= value <= 8:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
        elif index == OD_SYNC_COB_ID:
            if value != SYNC_ID:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # the drives consume SYNC on 0x080 only
        elif index in (OD_RPDO1_COMM, OD_TPDO1_COMM, OD_TPDO2_COMM):
            self._check_pdo_comm(index, subindex, value)
        elif index in (OD_RPDO1_MAP, OD_TPDO1_MAP, OD_TPDO2_MAP):
            self._check_pdo_map(index, subindex, value)
        elif index == OD_INTERPOLATION_PERIOD and subindex == 2 and not -6 <= value <= 0:
            raise SdoAbortedError(ABORT_VALUE_RANGE)

    def _check_consumer(self, subindex: int, value: int) -> None:
        node, ms = value >> 16 & 0xFF, value & 0xFFFF
        if value >> 24 or (ms and not 1 <= node <= 127):
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        if ms:
            for sub in range(1, self.config.consumer_entries + 1):
                other = self._int(OD_CONSUMER_HEARTBEAT, sub)
                if sub != subindex and other & 0xFFFF and (other >> 16 & 0xFF) == node:
                    raise SdoAbortedError(ABORT_INCOMPATIBLE)  # one node watched twice

    def _check_pdo_comm(self, index: int, subindex: int, value: int) -> None:
        receive = index < OD_TPDO1_COMM
        old = self._int(index, 1)
        if subindex == 1:
            if value & PDO_EXTENDED or not 0x001 <= value & 0x1FFF_FFFF <= 0x7FF or value & 0x7FF in (NMT_ID, SYNC_ID):
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            if not old & PDO_INVALID and not value & PDO_INVALID and (old ^ value) & 0x7FF:
                raise SdoAbortedError(ABORT_VALUE_RANGE)  # bits 0-29 fixed while the PDO exists
            if not value & PDO_INVALID:
                mapping = self._mapping(index + 0x200)
                self._check_entries(mapping, receive)
        elif subindex == 2:
            allowed = (0 <= value <= 240 or value >= 254) if receive else 0 <= value <= 240
            if not allowed:
                raise SdoAbortedError(ABORT_VALUE_RANGE)

    def _mapping(self, map_index: int, count: int | None = None) -> tuple[PdoEntry, ...]:
        n = self._int(map_index, 0) if count is None else count
        out = []
        for sub in range(1, n + 1):
            v = self._int(map_index, sub)
            out.append((v >> 16, v >> 8 & 0xFF, v & 0xFF))
        return tuple(out)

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
        comm = index - 0x200  # 0x1600 → 0x1400, 0x1A0n → 0x180n
        if not self._int(comm, 1) & PDO_INVALID:
            raise SdoAbortedError(ABORT_DEVICE_STATE)  # CiA 301: make the PDO invalid first
        receive = index < OD_TPDO1_MAP
        if subindex == 0:
            if value > MAX_MAPPED:
                raise SdoAbortedError(ABORT_VALUE_RANGE)
            self._check_entries(self._mapping(index, value), receive)
        else:
            if self._int(index, 0) != 0:
                raise SdoAbortedError(ABORT_DEVICE_STATE)  # CiA 301: set sub 0 to 0 first
            entry = (value >> 16, value >> 8 & 0xFF, value & 0xFF)
            if value:
                self._check_entries([entry], receive)

    def pdos(self) -> dict[int, _Pdo]:
        """The PDOs as configured now, by communication parameter index."""
        if self._pdos is None:
            pdos = {}
            for comm in (OD_RPDO1_COMM, OD_TPDO1_COMM, OD_TPDO2_COMM):
                cob = self._int(comm, 1)
                number = 1 if comm == OD_RPDO1_COMM else comm - OD_TPDO1_COMM + 1
                pdos[comm] = _Pdo(number, cob & 0x7FF, not cob & PDO_INVALID, self._int(comm, 2),
                                  self._mapping(comm + 0x200))
            self._pdos = pdos
        return self._pdos

    def consumers(self) -> list[_Consumer]:
        if self._consumers is None:
            out = []
            for sub in range(1, self.config.consumer_entries + 1):
                v = self._int(OD_CONSUMER_HEARTBEAT, sub)
                if v & 0xFFFF:
                    out.append(_Consumer(v >> 16 & 0xFF, (v & 0xFFFF) / 1000.0))
            self._consumers = out
        return self._consumers

    # ---------------------------------------------------------------- what the drive reports

    @property
    def mode_display(self) -> int:
        """0x6061: the mode the drive runs in."""
        return self._int(OD_MODES_OF_OPERATION)

    @property
    def driven(self) -> bool:
        """Whether the drive applies its target torque: NMT operational, operation enabled, CST."""
        return (self.nmt is NmtState.OPERATIONAL and self.state is DriveState.OPERATION_ENABLED
                and self.mode_display == MODE_CST)

    @property
    def statusword(self) -> int:
        return statusword_of(self.state, following=self.driven)

    @property
    def position_counts(self) -> int:
        q = float(self.arm.world.plant.q[self.joint])
        return _clamp_int32(lambda: rad_to_counts(q, self.scale), q / self.scale.rad_per_count)

    @property
    def velocity_counts(self) -> int:
        qd = float(self.arm.world.plant.qd[self.joint])
        return _clamp_int32(lambda: rad_per_s_to_counts_per_s(qd, self.scale), qd / self.scale.rad_per_count)

    @property
    def fault_code(self) -> int:
        """The error code of the present fault (0x603F), 0 without one."""
        return self._fault_code

    def torque_command(self) -> int:
        """The torque [‰] to apply over the coming period: target + offset, clamped to INT16,
        when driven; else 0."""
        if not self.driven:
            return 0
        offset = self._int(OD_TORQUE_OFFSET)
        return max(INT16_MIN, min(INT16_MAX, self._latched_target + offset))

    # ---------------------------------------------------------------- NMT

    def boot(self, power: bool = True) -> None:
        """Power-up or reset: boot-up message, then pre-operational. With ``power`` (power-up,
        reset node) the power stage comes up in switch on disabled, or straight back in fault if
        an injected fault persists; a communication reset leaves it as it is."""
        now = self.port.now()
        self.nmt = NmtState.PRE_OPERATIONAL
        self._booted = True
        self.port.send(encode_heartbeat(self.node, NmtState.BOOTUP))
        ms = self._int(OD_PRODUCER_HEARTBEAT)
        self._hb_next = now + ms / 1000.0 if ms else None
        if power:
            self.state = DriveState.SWITCH_ON_DISABLED
            if self._persistent_fault is not None:
                self.fault(self._persistent_fault, persist=True)

    def on_nmt(self, command: NmtCommand) -> None:
        if not self._booted:
            return
        if command is not NmtCommand.START:
            self._rpdo_buffer.clear()  # leaving operational: what was not applied never will be
        if command is NmtCommand.START:
            self.nmt = NmtState.OPERATIONAL
            self._sync_count = 0
        elif command is NmtCommand.STOP:
            self.nmt = NmtState.STOPPED
        elif command is NmtCommand.PRE_OPERATIONAL:
            self.nmt = NmtState.PRE_OPERATIONAL
        elif command is NmtCommand.RESET_NODE:
            self._local.data_store.clear()
            self._cache.clear()
            self._reset_runtime()
            self.boot()
        elif command is NmtCommand.RESET_COMMUNICATION:
            for index in [i for i in self._local.data_store if 0x1000 <= i <= 0x1FFF]:
                del self._local.data_store[index]
            self._cache.clear()
            self._reset_communication_runtime()
            self.boot(power=False)

    # ---------------------------------------------------------------- SDO

    def on_sdo(self, frame: Frame) -> bool:
        """Serve an SDO request (False: ignored, the drive is stopped or not booted)."""
        if self.nmt not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            return False
        self._local.sdo.on_request(frame.can_id, bytearray(frame.data), self.port.now())  # type: ignore[no-untyped-call]
        return True

    # ---------------------------------------------------------------- the CiA 402 state machine

    def _apply_controlword(self, controlword: int) -> None:
        before = self.state
        option = self._int(OD_QUICK_STOP_OPTION)
        after = next_drive_state(before, controlword, self._cw_prev, quick_stop_option=option,
                                 fault_active=self._persistent_fault is not None)
        self._cw_prev = controlword
        if after is before:
            return
        if before is DriveState.FAULT:
            self._fault_code = EMCY_NO_ERROR
            self.emcy(EMCY_NO_ERROR)
        self.state = after
        if after is DriveState.QUICK_STOP_ACTIVE:
            if option == 0:
                self.state = DriveState.SWITCH_ON_DISABLED
            elif option <= 4:
                self._reaction_due = self.port.now() + self.arm.period
        log.debug("drive %d: %s → %s (controlword %#06x)", self.node, before.value, self.state.value, controlword)

    def fault(self, code: int, *, persist: bool = False) -> None:
        """Enter fault reaction active (→ fault at the next SYNC or after one period) and send an
        EMCY with ``code``; ``persist``: a fault reset does not clear it until the cause is gone
        (:meth:`clear_persistent_fault`)."""
        if persist:
            self._persistent_fault = code
        if self.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return
        self._fault_code = code
        self.state = DriveState.FAULT_REACTION_ACTIVE
        self._reaction_due = self.port.now() + self.arm.period
        self.emcy(code)
        log.info("drive %d: fault %#06x", self.node, code)

    def clear_persistent_fault(self) -> None:
        self._persistent_fault = None

    def emcy(self, code: int, register: int | None = None) -> None:
        """Send an EMCY (only in pre-operational and operational, CiA 301)."""
        if self.nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            reg = error_register_of(code) if register is None else register
            self.port.send(encode_emcy(self.node, code, reg))

    def _finish_reaction(self) -> None:
        self._reaction_due = None
        if self.state is DriveState.FAULT_REACTION_ACTIVE:
            self.state = DriveState.FAULT
        elif self.state is DriveState.QUICK_STOP_ACTIVE and self._int(OD_QUICK_STOP_OPTION) <= 4:
            self.state = DriveState.SWITCH_ON_DISABLED

    def _connection_lost(self, consumer: _Consumer) -> None:
        option = self._int(OD_ABORT_CONNECTION_OPTION)
        log.info("drive %d: heartbeat of node %d lost (reaction 0x6007 = %d)", self.node, consumer.node, option)
        if option == 1:
            self.fault(EMCY_HEARTBEAT)
            return
        self.emcy(EMCY_HEARTBEAT)
        if option == 2:
            self._apply_controlword(0x00)
        elif option == 3:
            self._apply_controlword(0x02)

    # ---------------------------------------------------------------- timers

    def tick(self, now: float) -> None:
        """Heartbeat producer, heartbeat consumer, the end of a fault or quick stop reaction."""
        if not self._booted:
            return
        if self._reaction_due is not None and now >= self._reaction_due:
            self._finish_reaction()
        if self._hb_next is not None and now >= self._hb_next:
            period = self._int(OD_PRODUCER_HEARTBEAT) / 1000.0
            if self.port.heartbeat_allowed(self.node):
                self.port.send(encode_heartbeat(self.node, self.nmt))
            self._hb_next += period
            if self._hb_next <= now:
                self._hb_next = now + period
        for consumer in self.consumers():
            if consumer.last is not None and not consumer.lost and now - consumer.last > consumer.time:
                consumer.lost = True
                self._connection_lost(consumer)

    def next_timer(self) -> float | None:
        """When :meth:`tick` next has something to do (clock time), or None."""
        due = [t for t in (self._reaction_due, self._hb_next) if t is not None]
        due += [c.last + c.time for c in self.consumers() if c.last is not None and not c.lost]
        return min(due) if due else None

    def on_heartbeat(self, node: int, now: float) -> None:
        for consumer in self.consumers():
            if consumer.node == node:
                consumer.last = now
                consumer.lost = False

    def watches(self, node: int) -> bool:
        return any(c.node == node for c in self.consumers())

    # ---------------------------------------------------------------- PDOs and SYNC

    def rpdo_ids(self) -> dict[int, _Pdo]:
        return {p.cob_id: p for comm, p in self.pdos().items() if comm < OD_TPDO1_COMM and p.valid}

    def on_rpdo(self, pdo: _Pdo, frame: Frame) -> bool:
        """Take an RPDO (False: not taken — not operational, or wrong length: EMCY 0x8210/0x8220)."""
        if self.nmt is not NmtState.OPERATIONAL:
            return False
        if frame.dlc != pdo.dlc:
            self.emcy(EMCY_PDO_LENGTH if frame.dlc < pdo.dlc else EMCY_PDO_LENGTH_EXCEEDED)
            return False
        if pdo.transmission >= 254:
            self._apply_rpdo(pdo, frame.data)
        else:
            self._rpdo_buffer[pdo.number] = frame.data
        return True

    def _apply_rpdo(self, pdo: _Pdo, data: bytes) -> None:
        offset = 0
        for index, sub, bits in pdo.entries:
            n = bits // 8
            try:
                self._local.set_data(index, sub, data[offset:offset + n])
            except SdoAbortedError as exc:  # a value the object refuses (e.g. an unsupported mode)
                self.pdo_rejects += 1
                log.warning("drive %d: RPDO%d value for %#06x:%d refused (%s)", self.node, pdo.number,
                            index, sub, exc)
            offset += n
        self._latched_target = self._int(OD_TARGET_TORQUE)

    def latch(self) -> None:
        """SYNC, step 2: end a reaction pending since before this SYNC (fault reaction → fault,
        quick stop → switch on disabled), then apply the RPDOs received since the last SYNC."""
        if self.nmt is not NmtState.OPERATIONAL:
            return
        if self._reaction_due is not None:
            self._finish_reaction()
        rpdos = {p.number: p for comm, p in self.pdos().items() if comm < OD_TPDO1_COMM}
        for number, data in sorted(self._rpdo_buffer.items()):
            self._apply_rpdo(rpdos[number], data)
        self._rpdo_buffer.clear()
        self._latched_target = self._int(OD_TARGET_TORQUE)

    def advanced(self, torque_permille: int) -> None:
        """The arm has advanced one period under ``torque_permille``: what 0x6077 reports."""
        self._torque_applied = torque_permille

    def transmit(self, seq: int) -> None:
        """SYNC, step 3: the TPDOs due at this SYNC, sampled now."""
        if self.nmt is not NmtState.OPERATIONAL:
            return
        self._sync_count += 1
        for comm, pdo in sorted(self.pdos().items()):
            if comm < OD_TPDO1_COMM or not pdo.valid:
                continue
            payload = b"".join(self._raw(index, sub)[:bits // 8] for index, sub, bits in pdo.entries)
            if pdo.transmission == 0:
                if self._tpdo_last.get(pdo.number) == payload:
                    continue
            elif self._sync_count % pdo.transmission:
                continue
            self._tpdo_last[pdo.number] = payload
            self.port.send_tpdo(self.node, pdo.number, Frame(pdo.cob_id, payload), seq)


def _clamp_int32(convert: Callable[[], int], raw: float) -> int:
    try:
        return convert()
    except FrameError:
        return INT32_MAX if raw > 0 else INT32_MIN


# ============================================================================================
# the arm


class SimCanArm:
    """The drives of one arm on a shared :class:`~nldamp.sim.world.SimWorld`, advanced in lockstep
    with SYNC (see the module docstring).

    nodes: the CANopen node id of each joint, in joint order; scales: one
    :class:`~nldamp.hal.can.codec.JointScale` per joint (or one for all); period [s]: the
    communication cycle period the drives ship with (0x1006), a whole number of plant steps;
    brakes: hold the whole arm while any joint is not driven (else undriven joints get zero torque).
    """

    def __init__(self, world: SimWorld, nodes: Sequence[int], scales: JointScale | Sequence[JointScale],
                 period: float = 1e-3, config: DriveConfig | None = None, brakes: bool = True) -> None:
        n = world.n_joints
        ids = list(nodes)
        if len(ids) != n:
            raise ConfigError(f"the arm has {n} joints: give one node id per joint, got {ids}")
        if len(set(ids)) != n or not all(isinstance(i, int) and 1 <= i <= 127 for i in ids):
            raise ConfigError(f"node ids must be distinct integers in 1..127, got {ids}")
        per_joint = [scales] * n if isinstance(scales, JointScale) else list(scales)
        if len(per_joint) != n:
            raise ConfigError(f"give one JointScale per joint ({n}), got {len(per_joint)}")
        self.world = world
        self.brakes = brakes
        self.period = float(period)
        if not (math.isfinite(self.period) and self.period > 0) or \
                self._period_steps(round(self.period * 1e6)) is None:
            raise ConfigError(f"period must be a whole number of plant steps of {world.plant.dt * 1e6:g} µs, "
                              f"got {period!r} s")
        self.config = config or DriveConfig()
        self.drives = [SimDrive(self, node, j, per_joint[j], self.config, self.period) for j, node in enumerate(ids)]
        self.syncs = 0
        self._ports: list[object] = []  #: the SimCanDevices of the buses the drives are on
        self._pending: dict[int, int] = {}  #: SYNCs received per port and not yet acted on
        self._deferred: list[Callable[[], None]] = []  #: what waits for the cycle in progress

    @property
    def steps_per_period(self) -> int:
        return round(self.period / self.world.plant.dt)

    def _period_steps(self, period_us: int) -> int | None:
        """Plant steps in a communication cycle period [µs], or None if not a whole number ≥ 1."""
        steps = period_us * 1e-6 / self.world.plant.dt
        return round(steps) if round(steps) >= 1 and abs(steps - round(steps)) <= 1e-6 else None

    def set_period_us(self, period_us: int) -> None:
        """A master wrote 0x1006: the world advances that much per SYNC from now on (0: not
        set, keep the period); refused unless a whole number of plant steps."""
        if period_us == 0:
            return
        if self._period_steps(period_us) is None:
            log.warning("communication cycle period %d µs refused: not a whole number of plant steps of %g µs",
                        period_us, self.world.plant.dt * 1e6)
            raise SdoAbortedError(ABORT_VALUE_RANGE)
        self.period = period_us * 1e-6

    def drive(self, node: int) -> SimDrive:
        for d in self.drives:
            if d.node == node:
                return d
        raise ConfigError(f"no drive with node id {node}: the arm has nodes {[d.node for d in self.drives]}")

    def attach(self, port: object) -> None:
        """A SimCanDevices serving some of these drives on its bus."""
        self._ports.append(port)
        self._pending[id(port)] = 0

    @property
    def mid_cycle(self) -> bool:
        """Some buses have had this cycle's SYNC, not all: the world has not advanced yet."""
        return any(v > 0 for v in self._pending.values())

    def after_cycle(self, action: Callable[[], None]) -> None:
        """Run ``action`` once the cycle in progress is done (at once if none is): an F/T request
        on another bus that overtook the last SYNC reads the world at that SYNC, as on one bus."""
        if self.mid_cycle:
            self._deferred.append(action)
        else:
            action()

    def on_sync(self, port: object, seq: int) -> None:
        """A SYNC on one bus; once every bus the drives are on has had it: advance, latch the
        RPDOs, send the TPDOs (module docstring). One bus: at once."""
        self._pending[id(port)] = self._pending.get(id(port), 0) + 1
        if min(self._pending.values()) == 0:
            return
        for key in self._pending:
            self._pending[key] -= 1
        self.syncs += 1
        torques = [d.torque_command() for d in self.drives]
        driven = [d.driven for d in self.drives]
        tau = np.array([permille_to_torque(pm, d.scale) for pm, d in zip(torques, self.drives, strict=True)])
        if all(driven):
            self.world.brake(False)
            self.world.set_torque(tau)
        elif self.brakes:
            self.world.brake(True)
            torques = [0] * len(torques)
        else:
            self.world.brake(False)
            self.world.set_torque(np.where(driven, tau, 0.0))
        plant = self.world.plant
        self.world.advance_to((plant.steps + self.steps_per_period) * plant.dt)
        for d, pm in zip(self.drives, torques, strict=True):
            d.advanced(pm)
        for d in self.drives:
            d.latch()
        for d in self.drives:
            d.transmit(seq)
        deferred, self._deferred = self._deferred, []
        for action in deferred:
            action()


# ============================================================================================
# the ATI sensor


def realistic_calibration(force_range: float = 290.0, torque_range: float = 10.0,
                          counts_per_force: int = 1_000_000, counts_per_torque: int = 1_000_000,
                          full_scale: float = 0.8, crosstalk: float = 0.02,
                          seed: int = 45) -> NDArray[np.float64]:
    """A calibration matrix (6×6, rows F_x..τ_z, columns SG0..SG5) of the shape a real one has.

    Three beams at 0°, 120°, 240°, two gauges each: an even gauge bends with the tangential force
    and τ_z, an odd one with F_z and the bending moments; a few per cent of cross-talk from a fixed
    seed. Gauges reach ``full_scale`` of INT16 at ``force_range`` [N] (F_z at twice that) and
    ``torque_range`` [N m]. Rounded to float32, as the sensor stores and sends it, so host and
    simulated sensor use exactly the same numbers.
    """
    angles = np.deg2rad([0.0, 120.0, 240.0])
    g_max = full_scale * INT16_MAX
    C = np.zeros((6, 6))  # gauges per unit wrench
    for i, a in enumerate(angles):
        C[2 * i] = [-math.sin(a) * g_max / force_range, math.cos(a) * g_max / force_range, 0.0,
                    0.0, 0.0, g_max / torque_range / 3.0]
        C[2 * i + 1] = [0.0, 0.0, g_max / (2 * force_range) / 3.0,
                        math.sin(a) * g_max / torque_range, -math.cos(a) * g_max / torque_range, 0.0]
    rng = np.random.default_rng(seed)
    C = C + crosstalk * rng.uniform(-1.0, 1.0, (6, 6)) * np.abs(C).max(axis=1, keepdims=True)
    counts = np.array([counts_per_force] * 3 + [counts_per_torque] * 3, dtype=float)
    M: NDArray[np.float64] = (counts[:, None] * np.linalg.inv(C)).astype(np.float32).astype(np.float64)
    return M


class SimAtiSensor:
    """An ATI Net CAN OEM sensor at CAN base ``base`` reading the world's sensor sample.

    Answers READ_SG (status + six gauges in two frames), READ_MATRIX rows, READ_SERIAL,
    SET_CALIBRATION (echo; an index ≥ ``calibrations`` sets "bad active calibration"),
    READ_COUNTS_PER_UNIT, READ_UNIT_CODES (N, N-m), READ_FIRMWARE; RESET selects calibration 0
    and answers nothing. The sample is :meth:`SimWorld.sensor_sample` — the plant's contact
    wrench at the tool pose through :func:`~nldamp.sim.sensor.sensor_reading`, with the world's
    :class:`~nldamp.sim.sensor.SensorModel` noise, bias, delay and dropout — turned into gauges by
    the inverse of the calibration (:func:`~nldamp.hal.can.codec.ati_wrench_to_gauges`). A lost
    sample (dropout, or the model's delay line still empty) gets no answer; a non-finite one
    (the world's ``nan`` fault) is sent as zero gauges with status "any error"; a saturated one
    carries the codec's saturation status.
    """

    def __init__(self, world: SimWorld, base: int = 0x68, matrix: ArrayLike | None = None,
                 counts_per_force: int = 1_000_000, counts_per_torque: int = 1_000_000,
                 serial: str = "FT-SIM01", firmware: tuple[int, int, int] = (2, 1, 0x0100),
                 calibrations: int = 1) -> None:
        self.world = world
        self.base = base
        ati_ids(base)  # validates the base
        M = realistic_calibration(counts_per_force=counts_per_force, counts_per_torque=counts_per_torque) \
            if matrix is None else np.asarray(matrix, dtype=np.float32).astype(np.float64)
        if M.shape != (6, 6) or not np.all(np.isfinite(M)) or abs(np.linalg.det(M)) < 1e-300:
            raise ConfigError(f"ATI calibration matrix must be 6×6, finite and invertible, got shape {M.shape}")
        self.matrix = M
        self.counts_per_force = counts_per_force
        self.counts_per_torque = counts_per_torque
        encode_ati_counts(base, counts_per_force, counts_per_torque)  # validates the counts
        encode_ati_serial(base, serial)
        encode_ati_firmware(base, *firmware)
        if not 1 <= calibrations <= 16:
            raise ConfigError(f"calibrations must be 1..16, got {calibrations!r}")
        self.serial = serial
        self.firmware = firmware
        self.calibrations = calibrations
        self.calibration = 0
        self.samples = 0
        # injected faults, set by SimCanDevices
        self.status_bits = 0
        self.status_count: int | None = None
        self.drop_count = 0
        self.bad_dlc_count = 0

    def gauges(self, values: ArrayLike) -> tuple[tuple[int, int, int, int, int, int], int]:
        """The raw gauges and status for a sensor-frame sample (6,) [N, N m]."""
        v = np.asarray(values, dtype=float)
        if not np.all(np.isfinite(v)):
            return (0, 0, 0, 0, 0, 0), ATI_STATUS_ANY_ERROR
        return _wrench_to_gauges(v, self.matrix, self.counts_per_force, self.counts_per_torque)

    def handle(self, frame: Frame) -> list[Frame]:
        """The answer frames to one request (FrameError: not a request this sensor answers)."""
        op, arg = decode_ati_request(frame, self.base)
        b = self.base
        if op is AtiOp.READ_SG:
            return self._sg()
        if op is AtiOp.READ_MATRIX:
            return list(encode_ati_matrix_row(b, self.matrix[int(arg or 0)].tolist()))
        if op is AtiOp.READ_SERIAL:
            return [encode_ati_serial(b, self.serial)]
        if op is AtiOp.SET_CALIBRATION:
            self.calibration = int(arg or 0)
            return [encode_ati_calibration(b, self.calibration)]
        if op is AtiOp.READ_COUNTS_PER_UNIT:
            return [encode_ati_counts(b, self.counts_per_force, self.counts_per_torque)]
        if op is AtiOp.READ_UNIT_CODES:
            return [encode_ati_units(b, "N", "N-m")]
        if op is AtiOp.READ_FIRMWARE:
            return [encode_ati_firmware(b, *self.firmware)]
        if op is AtiOp.RESET:
            self.calibration = 0
            return []
        raise FrameError(f"ATI request {frame}: opcode {op.name} is not answered by the simulated sensor")

    def _sg(self) -> list[Frame]:
        sample, _, _ = self.world.sensor_sample()
        self.samples += 1
        if self.drop_count > 0:
            self.drop_count -= 1
            return []
        if sample is None:
            return []
        gauges, status = self.gauges(sample)
        if self.calibration >= self.calibrations:
            status |= 1 << 6 | ATI_STATUS_ANY_ERROR  # bad active calibration
        if self.status_bits and (self.status_count is None or self.status_count > 0):
            status |= self.status_bits
            if self.status_count is not None:
                self.status_count -= 1
        even, odd = encode_ati_sg(self.base, status, gauges)
        if self.bad_dlc_count > 0:
            self.bad_dlc_count -= 1
            odd = Frame(odd.can_id, odd.data[:-1])
        return [even, odd]


# ============================================================================================
# fault injection

#: fault kinds and their parameters (``count``: how many events it affects, None: until cleared)
FAULT_KINDS: dict[str, str] = {
    "emcy": "node, code=0x2310, fault=True (the drive enters fault), persist=False (a fault reset "
            "fails until clear('emcy', node)); sent at once",
    "heartbeat_stop": "node, count=None: the drive withholds its next `count` heartbeats (None: until cleared)",
    "drop_tpdo": "node, count=1, pdo=None (1, 2 or None for both): the TPDOs of the next `count` SYNCs are not sent",
    "late_tpdo": "node, count=1, pdo=None, delay=None: the TPDOs of the next `count` SYNCs are held and sent "
                 "`delay` [s] later on the devices' clock, or (delay None) just before the next SYNC's TPDOs",
    "bad_dlc": "node, count=1, pdo=1, dlc=None (default: one byte short): the TPDO of the next `count` SYNCs "
               "is sent with a wrong DLC",
    "unknown_id": "count=1, can_id=0x1FF (TPDO1 of node 127), dlc=8: frames with an ID no device of the arm uses",
    "bus_error": "count=1, error='bus_off' | 'error_passive' | 'warning': python-can error frames "
                 "(SocketCAN error classes) sent on the bus",
    "reboot": "node: the drive resets by itself (boot-up, pre-operational, switch on disabled)",
    "ati_status": "count=None, bits=0x8010 (any error + power supply too high): status bits set in the next "
                  "`count` READ_SG answers",
    "ati_drop": "count=1: the next `count` READ_SG requests get no answer",
    "ati_bad_dlc": "count=1: the second READ_SG answer (SG1, SG3, SG5) of the next `count` requests is one byte short",
}

#: SocketCAN error classes (linux/can/error.h) of the bus_error fault: (can_id bits, data[1])
BUS_ERRORS = {"bus_off": (0x040, 0x00), "error_passive": (0x004, 0x30), "warning": (0x004, 0x0C)}


@dataclass
class _Injected:
    kind: str
    node: int | None
    remaining: int | None
    pdo: int | None = None
    delay: float | None = None
    dlc: int | None = None
    last_seq: int = -1

    def hits(self, node: int, pdo: int, seq: int) -> bool:
        """Whether this fault affects TPDO ``pdo`` of ``node`` at SYNC ``seq`` (counts SYNCs)."""
        if self.node != node or (self.pdo is not None and self.pdo != pdo):
            return False
        if seq == self.last_seq:
            return True
        if self.remaining is not None and self.remaining <= 0:
            return False
        if self.remaining is not None:
            self.remaining -= 1
        self.last_seq = seq
        return True


class SyncClock:
    """Device time that moves with SYNC only, one communication cycle period per SYNC: in a
    lockstep run across processes the devices' heartbeats and timeouts then count SYNC periods,
    as the master's lockstep clock does, whatever the machine's speed. (Without SYNC time stands
    still: a master that dies is noticed only by a real-time run.)"""

    def __init__(self) -> None:
        self.t = 0.0

    def now(self) -> float:
        return self.t

    def sleep_until(self, deadline: float) -> None:
        raise ConfigError("SyncClock moves with SYNC only: the devices never sleep on it")


@dataclass
class DeviceStats:
    """Counters of :class:`SimCanDevices` (what arrived and what became of it)."""

    received: int = 0
    sent: int = 0
    syncs: int = 0
    sdo_requests: int = 0
    rpdos: int = 0
    ati_requests: int = 0
    malformed: int = 0  #: wrong DLC or content: counted and dropped
    unknown_id: int = 0  #: an ID no simulated device uses: counted and dropped
    ignored: int = 0  #: valid, but not for the device's NMT state (e.g. RPDO in pre-operational)
    error_frames: int = 0
    send_errors: int = 0
    faults: list[str] = field(default_factory=list)  #: injected faults, as applied


class _Port(Protocol):
    """What a drive needs from the I/O side; :class:`SimCanDevices` is one."""

    def now(self) -> float: ...

    def send(self, frame: Frame) -> None: ...

    def send_tpdo(self, node: int, number: int, frame: Frame, seq: int) -> None: ...

    def heartbeat_allowed(self, node: int) -> bool: ...


def scenario_devices(bus: can.BusABC | Sequence[can.BusABC], scenario: Scenario | None = None, *,
                     nodes: Sequence[int] = (1, 2, 3), scales: JointScale | Sequence[JointScale] = EXAMPLE_SCALE,
                     period: float = 1e-3, ati_base: int | None = 0x68, sensor_model: SensorModel | None = None,
                     mounting: SensorMounting | None = None, tool: ToolLoad | None = None,
                     config: DriveConfig | None = None, clock: Clock | None = None, record: bool = False,
                     joint_buses: Sequence[int] | None = None, sensor_bus: int = 0) -> SimCanDevices:
    """The devices of a scenario's arm (default: the paper's study): its plant in a
    :class:`SimWorld` (recorded if ``record``), one drive per joint and, unless ``ati_base`` is
    None, the ATI sensor — what ``nldamp can-sim`` serves. Call :meth:`SimCanDevices.start` (or
    run it).

    On several buses (a list; ``joint_buses[j]`` and ``sensor_bus`` are indices into it) each bus
    gets its own SimCanDevices over the same arm; the first is returned, all are in its ``peers``
    (serve them together with :func:`serve`)."""
    buses = [bus] if isinstance(bus, can.BusABC) else list(bus)
    sc = scenario or Scenario()
    plant = Plant(sc.arm, sc.workpiece, sc.q0, dt=sc.plant_dt)
    world = SimWorld(plant, mounting, tool, sensor_model, record=record)
    arm = SimCanArm(world, nodes, scales, period, config)
    on = [0] * len(arm.drives) if joint_buses is None else list(joint_buses)
    if len(on) != len(arm.drives) or not all(0 <= b < len(buses) for b in [*on, sensor_bus]):
        raise ConfigError(f"joint_buses {on} and sensor_bus {sensor_bus} must index the {len(buses)} bus(es), "
                          f"one per joint")
    devices = []
    for i, b in enumerate(buses):
        here = [d.node for d, k in zip(arm.drives, on, strict=True) if k == i]
        sensor = SimAtiSensor(world, ati_base) if ati_base is not None and sensor_bus == i else None
        devices.append(SimCanDevices(b, arm if here else None, sensor, clock, nodes=here or None))
    for d in devices:
        d.peers = devices
    return devices[0]


def serve(devices: Sequence[SimCanDevices], stop: threading.Event, max_wait: float = 0.01) -> None:
    """Serve the devices of several buses from one thread until ``stop`` is set: an arm split
    over buses must not be stepped by two threads."""
    for d in devices:
        d.start()
    wait = max_wait / len(devices)
    while not stop.is_set():
        for d in devices:
            d.poll(wait)


# ============================================================================================
# the I/O side


class SimCanDevices:
    """The simulated devices of one bus: an arm's drives and/or an ATI sensor (see the module
    docstring). Nothing is sent before :meth:`start` (the boot-up messages).

    Deterministic stepping (tests): :meth:`process_pending` handles everything queued on the bus,
    then runs the timers at ``clock.now()``. A device process: :meth:`run` until a stop event, or
    :meth:`serving` for a background thread. Everything a frame causes happens in the thread that
    processes it; :meth:`inject` and :meth:`clear` may be called from any thread.
    """

    def __init__(self, bus: can.BusABC, arm: SimCanArm | None = None, sensor: SimAtiSensor | None = None,
                 clock: Clock | None = None, nodes: Sequence[int] | None = None) -> None:
        if arm is None and sensor is None:
            raise ConfigError("SimCanDevices needs an arm, a sensor or both")
        self.bus = bus
        self.arm = arm
        #: the arm's drives on this bus (``nodes``; default all): an arm split over buses has one
        #: SimCanDevices per bus, and advances once every bus has had its SYNC
        self.drives: list[SimDrive] = [] if arm is None else \
            (list(arm.drives) if nodes is None else [arm.drive(n) for n in nodes])
        self.sensor = sensor
        self.clock: Clock = clock or RealTimeClock()
        self.stats = DeviceStats()
        self.started = False
        self._network = _FrameNetwork(self.send)
        self._commands: queue.SimpleQueue[tuple[str, Callable[[], None]]] = queue.SimpleQueue()
        self._faults: list[_Injected] = []
        self._late: list[tuple[float | None, Frame]] = []
        self._seq = 0
        self.peers: list[SimCanDevices] = [self]  #: the devices of every bus of this arm
        if arm is not None:
            arm.attach(self)
            for d in self.drives:
                d._port = self
                self._network.add_node(d._local)
            if sensor is not None:
                taken = {i for d in self.drives for i in (SDO_REQUEST_BASE + d.node, SDO_RESPONSE_BASE + d.node,
                                                         TPDO1_BASE + d.node, TPDO2_BASE + d.node,
                                                         RPDO1_BASE + d.node, HEARTBEAT_BASE + d.node,
                                                         0x80 + d.node)}
                clash = sorted(taken & set(ati_ids(sensor.base)))
                if clash:
                    raise ConfigError(f"ATI base {sensor.base:#04x} occupies IDs {clash[0]:#05x}.. that drives use: "
                                      f"choose a base outside the CANopen ranges, e.g. 0x68")

    # ---------------------------------------------------------------- _Port

    def now(self) -> float:
        return self.clock.now()

    def send(self, frame: Frame) -> None:
        try:
            self.bus.send(to_message(frame))
            self.stats.sent += 1
        except can.CanError as exc:
            self.stats.send_errors += 1
            log.warning("could not send %s: %s", frame, exc)

    def send_tpdo(self, node: int, number: int, frame: Frame, seq: int) -> None:
        for f in self._faults:
            if f.kind == "drop_tpdo" and f.hits(node, number, seq):
                return
        for f in self._faults:
            if f.kind == "bad_dlc" and f.hits(node, number, seq):
                dlc = f.dlc if f.dlc is not None else max(0, frame.dlc - 1)
                frame = Frame(frame.can_id, (frame.data + bytes(8))[:dlc])
        for f in self._faults:
            if f.kind == "late_tpdo" and f.hits(node, number, seq):
                self._late.append((None if f.delay is None else self.now() + f.delay, frame))
                return
        self.send(frame)

    def heartbeat_allowed(self, node: int) -> bool:
        for f in self._faults:
            if f.kind == "heartbeat_stop" and f.node == node and (f.remaining is None or f.remaining > 0):
                if f.remaining is not None:
                    f.remaining -= 1
                return False
        return True

    # ---------------------------------------------------------------- running

    def start(self) -> None:
        """Power up: every drive sends its boot-up message and enters pre-operational."""
        if self.started:
            return
        self.started = True
        for d in self.drives:
            d.boot()

    def process_pending(self) -> int:
        """Handle every frame queued on the bus now, run the timers; returns the frames handled."""
        self.start()
        handled = 0
        while True:
            self._step()
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                break
            self._handle(msg)
            handled += 1
        self._step()
        return handled

    def poll(self, timeout: float) -> int:
        """Wait up to ``timeout`` [s] (less when a timer is due) for a frame, then handle it and
        everything behind it; returns the frames handled."""
        self.start()
        self._step()
        wait = timeout
        due = self.next_timer()
        if due is not None:
            wait = max(0.0, min(wait, due - self.now()))
        msg = self.bus.recv(timeout=wait)
        if msg is None:
            self._step()
            return 0
        self._handle(msg)
        return 1 + self.process_pending()

    def run(self, stop: threading.Event, max_wait: float = 0.01) -> None:
        """Serve the bus until ``stop`` is set (a device process's main loop)."""
        self.start()
        while not stop.is_set():
            self.poll(max_wait)

    @contextmanager
    def serving(self, max_wait: float = 0.002) -> Iterator[SimCanDevices]:
        """Run :meth:`run` in a background thread for the duration of the block."""
        stop = threading.Event()
        thread = threading.Thread(target=self.run, args=(stop, max_wait), name="sim-can-devices", daemon=True)
        thread.start()
        try:
            yield self
        finally:
            stop.set()
            thread.join(timeout=5.0)

    def next_timer(self) -> float | None:
        due = [t for t, _ in self._late if t is not None]
        due += [t for d in self.drives if (t := d.next_timer()) is not None]
        return min(due) if due else None

    def _step(self) -> None:
        """Injected faults, late frames due, drive timers."""
        while True:
            try:
                name, command = self._commands.get_nowait()
            except queue.Empty:
                break
            command()
            self.stats.faults.append(name)
        now = self.now()
        if self._late:
            due = [(t, f) for t, f in self._late if t is not None and now >= t]
            self._late = [(t, f) for t, f in self._late if t is None or now < t]
            for _, frame in due:
                self.send(frame)
        for d in self.drives:
            d.tick(now)

    # ---------------------------------------------------------------- receiving

    def _handle(self, msg: can.Message) -> None:
        self.stats.received += 1
        if msg.is_error_frame:
            self.stats.error_frames += 1
            return
        try:
            frame = from_message(msg)
        except FrameError as exc:
            self.stats.malformed += 1
            log.debug("dropped: %s", exc)
            return
        try:
            self._route(frame)
        except FrameError as exc:
            self.stats.malformed += 1
            log.debug("dropped: %s", exc)

    def _route(self, frame: Frame) -> None:
        cid = frame.can_id
        if self.sensor is not None and cid >> 4 == self.sensor.base:
            self.stats.ati_requests += 1
            sensor = self.sensor
            arm = next((p.arm for p in self.peers if p.arm is not None), None)

            def answer() -> None:
                try:
                    for reply in sensor.handle(frame):
                        self.send(reply)
                except FrameError as exc:
                    self.stats.malformed += 1
                    log.debug("dropped: %s", exc)

            if arm is None:
                answer()
            else:
                arm.after_cycle(answer)
            return
        arm = self.arm
        if arm is None:
            self.stats.unknown_id += 1
            return
        if cid == NMT_ID:
            nmt = decode_nmt(frame)
            for d in self.drives:
                if nmt.node in (0, d.node):
                    d.on_nmt(nmt.command)
            return
        if cid == SYNC_ID:
            decode_sync(frame)
            self.stats.syncs += 1
            self._seq += 1
            self._faults = [f for f in self._faults if f.remaining is None or f.remaining > 0]  # spent ones
            self._release_late_at_sync()
            if isinstance(self.clock, SyncClock):
                self.clock.t += arm.period
            arm.on_sync(self, self._seq)  # time passes for the world whatever the NMT states
            return
        taken = False
        for d in self.drives:
            if cid == SDO_REQUEST_BASE + d.node:
                if frame.dlc != 8:
                    raise FrameError(f"SDO request {frame} to node {d.node}: expected DLC 8, got {frame.dlc}")
                self.stats.sdo_requests += 1
                taken = True
                if not d.on_sdo(frame):
                    self.stats.ignored += 1
            elif cid in (rpdos := d.rpdo_ids()):
                self.stats.rpdos += 1
                taken = True
                if not d.on_rpdo(rpdos[cid], frame):
                    if d.nmt is NmtState.OPERATIONAL:
                        self.stats.malformed += 1
                    else:
                        self.stats.ignored += 1
        if taken:
            return
        if HEARTBEAT_BASE < cid <= HEARTBEAT_BASE + 127 and cid - HEARTBEAT_BASE not in {d.node for d in self.drives}:
            node = cid - HEARTBEAT_BASE
            decode_heartbeat(frame)  # another node's heartbeat (the master's): valid even if nobody watches it
            watchers = [d for d in self.drives if d.watches(node)]
            for d in watchers:
                d.on_heartbeat(node, self.now())
            if not watchers:
                self.stats.ignored += 1
            return
        self.stats.unknown_id += 1

    def _release_late_at_sync(self) -> None:
        held = [f for t, f in self._late if t is None]
        self._late = [(t, f) for t, f in self._late if t is not None]
        for frame in held:
            self.send(frame)

    # ---------------------------------------------------------------- fault injection

    def inject(self, kind: str, node: int | None = None, *, count: int | None = None, code: int | None = None,
               fault: bool = True, persist: bool = False, pdo: int | None = None, delay: float | None = None,
               dlc: int | None = None, can_id: int | None = None, bits: int | None = None,
               error: str = "bus_off") -> None:
        """Queue a fault (:data:`FAULT_KINDS`); it takes effect at the next processing step.

        Examples: ``inject("drop_tpdo", node=2, count=3)``, ``inject("emcy", node=1, code=0x4310)``,
        ``inject("heartbeat_stop", node=3)``, ``inject("ati_status", bits=0x8040, count=5)``.
        Parameters that do not belong to ``kind`` are refused (ConfigError), as are unknown nodes.
        """
        if kind not in FAULT_KINDS:
            raise ConfigError(f"unknown fault kind {kind!r}: choose one of {sorted(FAULT_KINDS)}")
        given = {k for k, v in (("code", code), ("pdo", pdo), ("delay", delay), ("dlc", dlc), ("can_id", can_id),
                                ("bits", bits)) if v is not None}
        given |= {k for k, v, d in (("fault", fault, True), ("persist", persist, False), ("error", error, "bus_off"))
                  if v != d}
        allowed = {"emcy": {"code", "fault", "persist"}, "drop_tpdo": {"pdo"}, "late_tpdo": {"pdo", "delay"},
                   "bad_dlc": {"pdo", "dlc"}, "unknown_id": {"can_id", "dlc"}, "bus_error": {"error"},
                   "ati_status": {"bits"}}.get(kind, set())
        if given - allowed:
            raise ConfigError(f"fault {kind!r} takes {sorted(allowed) or 'no parameters'} besides node and count, "
                              f"got {sorted(given - allowed)}")
        if count is not None and kind in ("emcy", "reboot"):
            raise ConfigError(f"fault {kind!r} happens once: it takes no count")
        if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
            raise ConfigError(f"count must be an integer ≥ 1 or None, got {count!r}")
        if pdo is not None and pdo not in (1, 2):
            raise ConfigError(f"pdo must be 1 (TPDO1), 2 (TPDO2) or None (both), got {pdo!r}")
        if delay is not None and not (math.isfinite(delay) and delay >= 0):
            raise ConfigError(f"delay must be ≥ 0 s, got {delay!r}")
        if dlc is not None and not 0 <= dlc <= 8:
            raise ConfigError(f"dlc must be 0..8, got {dlc!r}")
        if error not in BUS_ERRORS:
            raise ConfigError(f"error must be one of {sorted(BUS_ERRORS)}, got {error!r}")
        drive_kinds = {"emcy", "heartbeat_stop", "drop_tpdo", "late_tpdo", "bad_dlc", "reboot"}
        if kind in drive_kinds:
            if node is None or node not in {d.node for d in self.drives}:
                raise ConfigError(f"fault {kind!r} needs node= one of the drives on this bus "
                                  f"{[d.node for d in self.drives]}")
            drive = next(d for d in self.drives if d.node == node)
        elif node is not None:
            raise ConfigError(f"fault {kind!r} takes no node")
        elif kind.startswith("ati_") and self.sensor is None:
            raise ConfigError(f"fault {kind!r} needs a sensor on this bus")
        name = f"{kind}" + (f" node {node}" if node is not None else "")
        n = 1 if count is None else count

        def command() -> None:
            if kind == "emcy":
                c = EMCY_CONTINUOUS_OVERCURRENT if code is None else code
                if fault:
                    drive.fault(c, persist=persist)
                else:
                    drive.emcy(c)
            elif kind == "reboot":
                drive.on_nmt(NmtCommand.RESET_NODE)
            elif kind == "heartbeat_stop":
                self._faults.append(_Injected(kind, node, count))
            elif kind in ("drop_tpdo", "late_tpdo"):
                self._faults.append(_Injected(kind, node, n, pdo=pdo, delay=delay))
            elif kind == "bad_dlc":
                self._faults.append(_Injected(kind, node, n, pdo=1 if pdo is None else pdo, dlc=dlc))
            elif kind == "unknown_id":
                cid = 0x1FF if can_id is None else can_id
                for _ in range(n):
                    self.send(Frame(cid, bytes(range(0xA0, 0xA0 + (8 if dlc is None else dlc)))))
            elif kind == "bus_error":
                err_id, status = BUS_ERRORS[error]
                for _ in range(n):
                    self._send_error_frame(err_id, status)
            elif kind == "ati_status" and self.sensor is not None:
                self.sensor.status_bits = 0x8010 if bits is None else bits
                self.sensor.status_count = count
            elif kind == "ati_drop" and self.sensor is not None:
                self.sensor.drop_count += n
            elif kind == "ati_bad_dlc" and self.sensor is not None:
                self.sensor.bad_dlc_count += n

        self._commands.put((name, command))

    def clear(self, kind: str | None = None, node: int | None = None) -> None:
        """Queue the end of injected faults (all, or of one kind and/or node): TPDO and heartbeat
        faults stop, a persistent EMCY fault's cause goes away (a fault reset then clears it), the
        sensor's injected status bits, drops and bad DLCs end."""
        def command() -> None:
            self._faults = [f for f in self._faults if not ((kind is None or f.kind == kind)
                                                           and (node is None or f.node == node))]
            if kind in (None, "emcy"):
                for d in self.drives:
                    if node in (None, d.node):
                        d.clear_persistent_fault()
            if self.sensor is not None and node is None:
                if kind in (None, "ati_status"):
                    self.sensor.status_bits, self.sensor.status_count = 0, None
                if kind in (None, "ati_drop"):
                    self.sensor.drop_count = 0
                if kind in (None, "ati_bad_dlc"):
                    self.sensor.bad_dlc_count = 0

        self._commands.put((f"clear {kind or 'all'}", command))

    def _send_error_frame(self, err_id: int, status: int) -> None:
        """A SocketCAN-style error frame. The virtual bus delivers it to the other bus objects as
        a python-can error frame; a SocketCAN bus may refuse to send one (the kernel generates
        error frames, user space normally does not): then it is counted in send_errors and logged."""
        data = bytearray(8)
        data[1] = status
        msg = can.Message(arbitration_id=err_id, data=bytes(data), is_error_frame=True, is_extended_id=False)
        try:
            self.bus.send(msg)
            self.stats.sent += 1
        except (can.CanError, OSError, ValueError) as exc:
            self.stats.send_errors += 1
            log.warning("bus error frame not sent on %s: %s", self.bus.channel_info, exc)
