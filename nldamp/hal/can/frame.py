"""The CAN wire codec: every frame the product sends or accepts, as pure functions (no I/O).

A :class:`Frame` is an 11-bit ID and 0–8 data bytes. ``encode_*`` builds one from values and
``decode_*`` turns one back into values; only :func:`to_message` / :func:`from_message` know
python-can (imported lazily), as python-can's socketcan backend keeps ``build_can_frame`` /
``dissect_can_frame`` apart from the socket. Every decoder checks the ID, the DLC and the value
ranges first and raises :class:`~nldamp.errors.FrameError` naming the frame, what was expected
and what arrived: nothing malformed is ever decoded into a value (DESIGN §5, "malformed frame").

What is on the wire (DESIGN §4):

* CANopen (CiA 301), little-endian: NMT (0x000), SYNC (0x080), EMCY (0x080 + node), heartbeat
  (0x700 + node), SDO (0x580/0x600 + node, setup only, classified but not decoded here).
* CiA 402 cyclic synchronous torque (CST) process data with the PDO mapping the backend
  configures (:data:`RPDO1_MAPPING`, :data:`TPDO1_MAPPING`, :data:`TPDO2_MAPPING`; the SDO
  configuration step and the simulated drives use the same tables):
  RPDO1 (0x200 + node) controlword + target torque, TPDO1 (0x180 + node) statusword + torque
  actual, TPDO2 (0x280 + node) position actual + velocity actual.
* ATI Net CAN OEM F/T protocol (also Schunk FTS), big-endian, CAN ID = (base << 4) | opcode.

Opcode sources (ATI's manual 9610-05-1030 is the primary reference; these three independent
drivers agree on every opcode and payload used here):

* [KIT] KITrobotics/ati_force_torque, ``common/include/ati_force_torque/ati_force_torque_hw_can.h``
  (opcode ``#define``s) and ``common/src/ati_force_torque_hw_can.cpp`` (payload byte order);
* [TRI] ToyotaResearchInstitute/tri_hardware_drivers, ``ati_netcanoem_ft_driver``
  (``OPCODE`` and ``STATUS_CODE_BITMASK`` enums, and the exact response DLCs it checks);
* [GRILO] griloHBG/ati-netcanoem-cpp, ``utils.hpp`` (``OpCode`` enum with payload comments, unit
  codes, status bit table) and ``NetCANOEM_FTSensor.cpp``.
"""

from __future__ import annotations

import math
import struct
from collections.abc import Collection, Sequence
from dataclasses import dataclass
from enum import Enum, IntEnum
from typing import NamedTuple

import can
import numpy as np
from numpy.typing import ArrayLike, NDArray

from nldamp._validate import positive
from nldamp.errors import ConfigError, FrameError

INT16_MIN, INT16_MAX = -0x8000, 0x7FFF
INT32_MIN, INT32_MAX = -0x8000_0000, 0x7FFF_FFFF
U16_MAX, U32_MAX = 0xFFFF, 0xFFFF_FFFF

# ============================================================================================
# frames


@dataclass(frozen=True, slots=True)
class Frame:
    """One classic CAN data frame: an 11-bit standard ID and 0–8 data bytes (DLC = len(data))."""

    can_id: int
    data: bytes = b""

    def __post_init__(self) -> None:
        if not isinstance(self.data, bytes):
            object.__setattr__(self, "data", bytes(self.data))
        if isinstance(self.can_id, np.integer):
            object.__setattr__(self, "can_id", int(self.can_id))
        if not isinstance(self.can_id, int) or not 0 <= self.can_id <= 0x7FF:
            raise FrameError(f"CAN ID must be an 11-bit standard ID 0x000..0x7FF, got {self.can_id!r}")
        if len(self.data) > 8:
            raise FrameError(f"frame {self.can_id:#05x}: a classic CAN frame carries 0..8 data bytes, "
                             f"got {len(self.data)}")

    @property
    def dlc(self) -> int:
        """Data length code: the number of data bytes."""
        return len(self.data)

    def __str__(self) -> str:
        """candump's compact form, e.g. ``203#0F0006FF``."""
        return f"{self.can_id:03X}#{self.data.hex().upper()}"


def to_message(frame: Frame, *, fd: bool = False) -> can.Message:
    """The python-can message of ``frame`` (standard ID; ``fd``: sent as a CAN FD frame with
    bit-rate switch, same payload)."""
    return can.Message(arbitration_id=frame.can_id, data=frame.data, is_extended_id=False,
                       is_fd=fd, bitrate_switch=fd)


def from_message(msg: can.Message) -> Frame:
    """The :class:`Frame` of a received python-can message; error, remote, extended-ID and
    longer-than-8-byte frames are malformed for this product and raise :class:`FrameError`."""
    ident = f"{msg.arbitration_id:#x}"
    if msg.is_error_frame:
        raise FrameError(f"CAN error frame received (ID {ident}): not a data frame")
    if msg.is_remote_frame:
        raise FrameError(f"remote frame {ident}: the product uses no remote frames")
    if msg.is_extended_id:
        raise FrameError(f"extended (29-bit) ID {ident}: the product uses 11-bit IDs only")
    data = bytes(msg.data)
    if len(data) > 8:
        raise FrameError(f"frame {ident}: expected 0..8 data bytes, got {len(data)}")
    if msg.dlc != len(data):
        raise FrameError(f"frame {ident}: DLC {msg.dlc} but {len(data)} data bytes")
    return Frame(msg.arbitration_id, data)


def _fail(name: str, frame: Frame, what: str) -> FrameError:
    return FrameError(f"{name} {frame}: {what}")


def _expect_dlc(name: str, frame: Frame, dlcs: tuple[int, ...]) -> None:
    if frame.dlc not in dlcs:
        want = " or ".join(str(d) for d in dlcs)
        raise _fail(name, frame, f"expected DLC {want}, got {frame.dlc}")


def _expect_id(name: str, frame: Frame, can_id: int) -> None:
    if frame.can_id != can_id:
        raise _fail(name, frame, f"expected ID {can_id:#05x}, got {frame.can_id:#05x}")


def _node_of(name: str, frame: Frame, base: int) -> int:
    node = frame.can_id - base
    if not 1 <= node <= 127:
        raise _fail(name, frame, f"expected ID {base:#05x} + node (node 1..127), got {frame.can_id:#05x}")
    return node


def _check_node(node: int, *, allow_zero: bool = False) -> int:
    low = 0 if allow_zero else 1
    if not isinstance(node, int) or not low <= node <= 127:
        raise FrameError(f"CANopen node id must be {low}..127, got {node!r}")
    return node


def _check_int(name: str, value: int, low: int, high: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not low <= value <= high:
        raise FrameError(f"{name} must be an integer in {low}..{high}, got {value!r}")
    return int(value)


# ============================================================================================
# CANopen identifiers, object dictionary entries and the PDO mapping

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
SDO_RESPONSE_BASE = 0x580  #: drive → master (SDO server transmit)
SDO_REQUEST_BASE = 0x600  #: master → drive (SDO server receive)
HEARTBEAT_BASE = 0x700

# CiA 402 / CiA 301 object dictionary indices the backend touches (DESIGN §4)
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_MODES_OF_OPERATION = 0x6060
OD_TARGET_TORQUE = 0x6071
OD_RATED_TORQUE = 0x6076  #: motor rated torque [mN m]; 1000 ‰ of target/actual torque
OD_TORQUE_ACTUAL = 0x6077
OD_POSITION_ACTUAL = 0x6064
OD_VELOCITY_ACTUAL = 0x606C
OD_TORQUE_OFFSET = 0x60B2
OD_INTERPOLATION_PERIOD = 0x60C2
OD_ABORT_CONNECTION_OPTION = 0x6007  #: the drive's reaction to a lost master heartbeat
OD_COMM_CYCLE_PERIOD = 0x1006  #: SYNC period [µs]
OD_CONSUMER_HEARTBEAT = 0x1016
OD_PRODUCER_HEARTBEAT = 0x1017
MODE_CST = 10  #: 0x6060 value of cyclic synchronous torque mode

PdoEntry = tuple[int, int, int]
"""One PDO mapping entry: (object index, subindex, length [bits])."""

#: RPDO1 (master → drive): controlword U16, target torque INT16 [‰ of rated torque] — 4 bytes
RPDO1_MAPPING: tuple[PdoEntry, ...] = ((OD_CONTROLWORD, 0, 16), (OD_TARGET_TORQUE, 0, 16))
#: TPDO1 (drive → master, sampled at SYNC): statusword U16, torque actual INT16 [‰] — 4 bytes
TPDO1_MAPPING: tuple[PdoEntry, ...] = ((OD_STATUSWORD, 0, 16), (OD_TORQUE_ACTUAL, 0, 16))
#: TPDO2 (drive → master, sampled at SYNC): position actual INT32 [counts], velocity actual INT32
#: [counts/s] — 8 bytes
TPDO2_MAPPING: tuple[PdoEntry, ...] = ((OD_POSITION_ACTUAL, 0, 32), (OD_VELOCITY_ACTUAL, 0, 32))


#: transmission type of all three PDOs (0x1400/0x1800 subindex 2): synchronous, every SYNC — the
#: drives sample their TPDOs at SYNC and apply an RPDO at the SYNC after it arrives
PDO_TRANSMISSION_SYNC = 1


def mapping_dlc(mapping: Sequence[PdoEntry]) -> int:
    """Bytes a PDO with this mapping carries."""
    return sum(bits for _, _, bits in mapping) // 8


def interpolation_period(period: float) -> tuple[int, int]:
    """0x60C2 (value U8, index INT8) for ``period`` [s]: period = value · 10^index, the largest
    index that represents it exactly (1 ms → (1, −3), 500 µs → (5, −4))."""
    for exponent in range(0, -7, -1):
        value = period / 10.0**exponent
        if 1 <= round(value) <= 255 and abs(value - round(value)) < 1e-6 * max(1.0, value):
            return round(value), exponent
    raise ConfigError(f"period {period!r} s is not a whole number of µs up to 255 s: cannot be written as "
                      f"0x60C2 value · 10^index")


_RPDO1 = struct.Struct("<Hh")
_TPDO1 = struct.Struct("<Hh")
_TPDO2 = struct.Struct("<ii")
_EMCY = struct.Struct("<HB5s")
RPDO1_DLC = mapping_dlc(RPDO1_MAPPING)
TPDO1_DLC = mapping_dlc(TPDO1_MAPPING)
TPDO2_DLC = mapping_dlc(TPDO2_MAPPING)


# ============================================================================================
# NMT, SYNC, heartbeat, EMCY


class NmtCommand(IntEnum):
    """NMT command specifier (byte 0 of the frame on 0x000)."""

    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81
    RESET_COMMUNICATION = 0x82


class NmtState(IntEnum):
    """The state byte of a heartbeat."""

    BOOTUP = 0x00
    STOPPED = 0x04
    OPERATIONAL = 0x05
    PRE_OPERATIONAL = 0x7F


@dataclass(frozen=True, slots=True)
class Nmt:
    """An NMT command to ``node`` (0: every node)."""

    command: NmtCommand
    node: int


@dataclass(frozen=True, slots=True)
class Heartbeat:
    node: int
    state: NmtState


@dataclass(frozen=True, slots=True)
class Emcy:
    """An emergency message: error code 0x0000 means error reset / no error."""

    node: int
    code: int
    register: int
    manufacturer: bytes = bytes(5)

    @property
    def is_reset(self) -> bool:
        return self.code == 0


def encode_nmt(command: NmtCommand, node: int = 0) -> Frame:
    """NMT ``command`` to ``node`` (0 = all nodes)."""
    return Frame(NMT_ID, bytes((NmtCommand(command), _check_node(node, allow_zero=True))))


def decode_nmt(frame: Frame) -> Nmt:
    _expect_id("NMT", frame, NMT_ID)
    _expect_dlc("NMT", frame, (2,))
    cs, node = frame.data
    try:
        command = NmtCommand(cs)
    except ValueError:
        known = ", ".join(f"{c.value:#04x}" for c in NmtCommand)
        raise _fail("NMT", frame, f"expected a command specifier in {{{known}}}, got {cs:#04x}") from None
    if node > 127:
        raise _fail("NMT", frame, f"expected node 0..127, got {node}")
    return Nmt(command, node)


def encode_sync(counter: int | None = None) -> Frame:
    """SYNC: no data, or one counter byte 1..240 (when 0x1019 enables the counter)."""
    if counter is None:
        return Frame(SYNC_ID)
    return Frame(SYNC_ID, bytes((_check_int("SYNC counter", counter, 1, 240),)))


def decode_sync(frame: Frame) -> int | None:
    """The SYNC counter, or None for a SYNC without counter."""
    _expect_id("SYNC", frame, SYNC_ID)
    _expect_dlc("SYNC", frame, (0, 1))
    if frame.dlc == 0:
        return None
    counter = frame.data[0]
    if not 1 <= counter <= 240:
        raise _fail("SYNC", frame, f"expected counter 1..240, got {counter}")
    return counter


def encode_heartbeat(node: int, state: NmtState) -> Frame:
    return Frame(HEARTBEAT_BASE + _check_node(node), bytes((NmtState(state),)))


def decode_heartbeat(frame: Frame) -> Heartbeat:
    node = _node_of("heartbeat", frame, HEARTBEAT_BASE)
    _expect_dlc("heartbeat", frame, (1,))
    try:
        state = NmtState(frame.data[0])
    except ValueError:
        known = ", ".join(f"{s.value:#04x}" for s in NmtState)
        raise _fail("heartbeat", frame, f"expected a state in {{{known}}}, got {frame.data[0]:#04x}") from None
    return Heartbeat(node, state)


def encode_emcy(node: int, code: int, register: int = 0, manufacturer: bytes = bytes(5)) -> Frame:
    if len(manufacturer) != 5:
        raise FrameError(f"EMCY manufacturer-specific field must be 5 bytes, got {len(manufacturer)}")
    return Frame(EMCY_BASE + _check_node(node),
                 _EMCY.pack(_check_int("EMCY error code", code, 0, U16_MAX),
                            _check_int("EMCY error register", register, 0, 0xFF), bytes(manufacturer)))


def decode_emcy(frame: Frame) -> Emcy:
    node = _node_of("EMCY", frame, EMCY_BASE)
    _expect_dlc("EMCY", frame, (8,))
    code, register, manufacturer = _EMCY.unpack(frame.data)
    return Emcy(node, code, register, manufacturer)


# ============================================================================================
# CiA 402 CST process data


@dataclass(frozen=True, slots=True)
class Rpdo1:
    """Master → drive: controlword (0x6040) and target torque (0x6071) [‰ of rated torque]."""

    node: int
    controlword: int
    target_torque: int


@dataclass(frozen=True, slots=True)
class Tpdo1:
    """Drive → master: statusword (0x6041) and torque actual (0x6077) [‰ of rated torque]."""

    node: int
    statusword: int
    torque_actual: int


@dataclass(frozen=True, slots=True)
class Tpdo2:
    """Drive → master: position actual (0x6064) [counts], velocity actual (0x606C) [counts/s]."""

    node: int
    position: int
    velocity: int


def encode_rpdo1(node: int, controlword: int, target_torque: int) -> Frame:
    return Frame(RPDO1_BASE + _check_node(node),
                 _RPDO1.pack(_check_int("controlword", controlword, 0, U16_MAX),
                             _check_int("target torque [‰]", target_torque, INT16_MIN, INT16_MAX)))


def decode_rpdo1(frame: Frame) -> Rpdo1:
    node = _node_of("RPDO1", frame, RPDO1_BASE)
    _expect_dlc("RPDO1", frame, (RPDO1_DLC,))
    return Rpdo1(node, *_RPDO1.unpack(frame.data))


def encode_tpdo1(node: int, statusword: int, torque_actual: int) -> Frame:
    return Frame(TPDO1_BASE + _check_node(node),
                 _TPDO1.pack(_check_int("statusword", statusword, 0, U16_MAX),
                             _check_int("torque actual [‰]", torque_actual, INT16_MIN, INT16_MAX)))


def decode_tpdo1(frame: Frame) -> Tpdo1:
    node = _node_of("TPDO1", frame, TPDO1_BASE)
    _expect_dlc("TPDO1", frame, (TPDO1_DLC,))
    return Tpdo1(node, *_TPDO1.unpack(frame.data))


def encode_tpdo2(node: int, position: int, velocity: int) -> Frame:
    return Frame(TPDO2_BASE + _check_node(node),
                 _TPDO2.pack(_check_int("position actual [counts]", position, INT32_MIN, INT32_MAX),
                             _check_int("velocity actual [counts/s]", velocity, INT32_MIN, INT32_MAX)))


def decode_tpdo2(frame: Frame) -> Tpdo2:
    node = _node_of("TPDO2", frame, TPDO2_BASE)
    _expect_dlc("TPDO2", frame, (TPDO2_DLC,))
    return Tpdo2(node, *_TPDO2.unpack(frame.data))


# ============================================================================================
# CiA 402 state machine

CW_DISABLE_VOLTAGE = 0x00
CW_QUICK_STOP = 0x02
CW_SHUTDOWN = 0x06
CW_SWITCH_ON = 0x07
CW_ENABLE_OPERATION = 0x0F
CW_FAULT_RESET = 0x80  #: bit 7; acts on its rising edge


class DriveState(Enum):
    """The CiA 402 power state machine, decoded from the statusword by :func:`drive_state`."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value, state): the standard CiA 402 statusword patterns (DESIGN §4); disjoint
_STATE_PATTERNS = (
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)

#: a statusword per state (the pattern's value, other bits clear), e.g. for the simulated drives
STATUSWORD_OF = {state: value for _, value, state in _STATE_PATTERNS}


def drive_state(statusword: int) -> DriveState:
    """The CiA 402 state a statusword reports; a pattern that is no state raises FrameError."""
    sw = _check_int("statusword", statusword, 0, U16_MAX)
    for mask, value, state in _STATE_PATTERNS:
        if sw & mask == value:
            return state
    raise FrameError(f"statusword {sw:#06x} matches no CiA 402 state (bits 0-3, 5, 6 = "
                     f"{sw & 0x6F:#04x}); the drive reports an undefined state")


def next_controlword(state: DriveState, target: DriveState, previous: int = CW_DISABLE_VOLTAGE) -> int:
    """The controlword that moves a drive in ``state`` one step toward ``target``.

    ``target`` is one of

    * OPERATION_ENABLED: switch on disabled → Shutdown (0x06) → ready to switch on → Switch on
      (0x07) → switched on → Enable operation (0x0F) → operation enabled (held with 0x0F). A fault
      is reset by a rising edge of bit 7: Fault reset (0x80) when ``previous`` (the controlword
      sent last) had bit 7 clear, else 0x00 to re-arm the edge, so a persisting fault is retried
      every other cycle. Quick stop active goes back through switch on disabled (Disable voltage).
      The caller owns the fault latch (DESIGN §5): it asks for OPERATION_ENABLED from FAULT only
      on an explicit reset.
    * QUICK_STOP_ACTIVE: Quick stop (0x02) from operation enabled, held while the drive ramps down
      (0x605A decides where it ends); Disable voltage from every other state.
    * SWITCH_ON_DISABLED: Disable voltage (0x00) from every state (transitions 7, 9, 10, 12).
    """
    if target is DriveState.SWITCH_ON_DISABLED:
        return CW_DISABLE_VOLTAGE
    if target is DriveState.QUICK_STOP_ACTIVE:
        if state in (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE):
            return CW_QUICK_STOP
        return CW_DISABLE_VOLTAGE
    if target is not DriveState.OPERATION_ENABLED:
        raise ConfigError(f"next_controlword target must be OPERATION_ENABLED, QUICK_STOP_ACTIVE or "
                          f"SWITCH_ON_DISABLED, got {target}")
    return {
        DriveState.NOT_READY_TO_SWITCH_ON: CW_DISABLE_VOLTAGE,  # the drive leaves it by itself
        DriveState.SWITCH_ON_DISABLED: CW_SHUTDOWN,
        DriveState.READY_TO_SWITCH_ON: CW_SWITCH_ON,
        DriveState.SWITCHED_ON: CW_ENABLE_OPERATION,
        DriveState.OPERATION_ENABLED: CW_ENABLE_OPERATION,
        DriveState.QUICK_STOP_ACTIVE: CW_DISABLE_VOLTAGE,
        DriveState.FAULT_REACTION_ACTIVE: CW_DISABLE_VOLTAGE,  # wait; the drive enters FAULT itself
        DriveState.FAULT: CW_DISABLE_VOLTAGE if previous & CW_FAULT_RESET else CW_FAULT_RESET,
    }[state]


# ============================================================================================
# ATI Net CAN OEM F/T sensor


class AtiOp(IntEnum):
    """ATI Net CAN OEM opcodes (the low 4 bits of the CAN ID). All three sources agree.

    A request and its (first) response share the opcode; requests are told apart by their DLC.
    """

    READ_SG = 0x0  #: req DLC 0 → op 0x0: status U16, SG0, SG2, SG4 INT16 [KIT, TRI, GRILO]
    SG_ODD = 0x1  #: 2nd response to READ_SG: SG1, SG3, SG5 INT16, DLC 6 [TRI checks 6; KIT, GRILO]
    READ_MATRIX = 0x2  #: req DLC 1 = row (0 Fx .. 5 Tz) → 0x2, 0x3, 0x4: two float32 each [all]
    MATRIX_2 = 0x3  #: matrix row, columns SG2, SG3 [TRI READ_MATRIX_ROW_B, GRILO Matrix_ans2]
    MATRIX_3 = 0x4  #: matrix row, columns SG4, SG5 [TRI READ_MATRIX_ROW_C, GRILO Matrix_ans3]
    READ_SERIAL = 0x5  #: req DLC 0 → 8 ASCII bytes [KIT READ_SERIALNR, TRI, GRILO]
    SET_CALIBRATION = 0x6  #: req DLC 1 = index 0..15 → echo, DLC 1 [KIT SET_CALIB, TRI, GRILO]
    READ_COUNTS_PER_UNIT = 0x7  #: req DLC 0 → counts/force U32, counts/torque U32 [all]
    READ_UNIT_CODES = 0x8  #: req DLC 0 → force unit U8, torque unit U8 [KIT, TRI, GRILO]
    READ_DIAGNOSTIC_ADC = 0x9  #: req DLC 1 = index → U16 [all]; not used by the product
    RESET = 0xC  #: req DLC 0, no response [KIT, TRI, GRILO]
    SET_BASE_ID = 0xD  #: not used by the product [KIT, TRI]
    SET_BAUD_RATE = 0xE  #: not used by the product [KIT, TRI]
    READ_FIRMWARE = 0xF  #: req DLC 0 → major U8, minor U8, build U16 [KIT, TRI, GRILO]


#: ATI status word bits ([TRI] STATUS_CODE_BITMASK, [GRILO] utils.hpp Status table; bits 9, 10
#: and 13 are reserved). None is a saturation flag: see :func:`ati_wrench_to_gauges`.
ATI_STATUS_BITS = {
    0: "watchdog reset",
    1: "DAC/ADC check result too high",
    2: "DAC/ADC check result too low",
    3: "artificial analog ground out of range",
    4: "power supply too high",
    5: "power supply too low",
    6: "bad active calibration",
    7: "EEPROM failure",
    8: "configuration invalid",
    11: "sensor temperature too high",
    12: "sensor temperature too low",
    14: "CAN bus error",
    15: "any error",
}
ATI_STATUS_CAN_BUS_ERROR = 1 << 14
ATI_STATUS_ANY_ERROR = 1 << 15

#: unit codes of op 0x8 ([GRILO] utils.hpp ForceUnit / TorqueUnit)
ATI_FORCE_UNITS = {1: "lbf", 2: "N", 3: "klbf", 4: "kN", 5: "kgf", 6: "gf"}
ATI_TORQUE_UNITS = {1: "lbf-in", 2: "lbf-ft", 3: "N-m", 4: "N-mm", 5: "kgf-cm", 6: "kN-m"}

_ATI_SG_A = struct.Struct(">Hhhh")
_ATI_SG_B = struct.Struct(">hhh")
_ATI_FLOATS = struct.Struct(">ff")
_ATI_COUNTS = struct.Struct(">II")
_ATI_UNITS = struct.Struct(">BB")
_ATI_FIRMWARE = struct.Struct(">BBH")

# requests the product sends: opcode → DLC of the request (READ_MATRIX and SET_CALIBRATION carry
# one argument byte, the others none)
_ATI_REQUEST_DLC = {AtiOp.READ_SG: 0, AtiOp.READ_MATRIX: 1, AtiOp.READ_SERIAL: 0, AtiOp.SET_CALIBRATION: 1,
                    AtiOp.READ_COUNTS_PER_UNIT: 0, AtiOp.READ_UNIT_CODES: 0, AtiOp.RESET: 0,
                    AtiOp.READ_FIRMWARE: 0}


class AtiSample(NamedTuple):
    """One READ_SG answer: the status word and the six raw gauges SG0..SG5 [counts]."""

    status: int
    gauges: tuple[int, int, int, int, int, int]


def _check_base(base: int) -> int:
    if isinstance(base, bool) or not isinstance(base, int) or not 0 <= base <= 0x7F:
        raise ConfigError(f"ATI base ID must be 0x00..0x7F (7 bits; CAN ID = base << 4 | opcode), "
                          f"got {base!r}; e.g. 0x68 keeps it clear of the CANopen IDs")
    return base


def ati_id(base: int, op: AtiOp) -> int:
    """CAN ID (base << 4) | opcode."""
    return (_check_base(base) << 4) | AtiOp(op)


def ati_ids(base: int) -> range:
    """All 16 CAN IDs the sensor at ``base`` occupies."""
    start = _check_base(base) << 4
    return range(start, start + 16)


def _ati_expect(name: str, frame: Frame, base: int, op: AtiOp, dlc: int) -> None:
    _expect_id(f"ATI {name}", frame, ati_id(base, op))
    _expect_dlc(f"ATI {name}", frame, (dlc,))


def encode_ati_request(base: int, op: AtiOp, arg: int | None = None) -> Frame:
    """A request to the sensor: READ_MATRIX takes the row (0 Fx … 5 Tz), SET_CALIBRATION the
    calibration index (0..15); the other requests take no argument."""
    op = AtiOp(op)
    if op not in _ATI_REQUEST_DLC:
        raise FrameError(f"ATI opcode {op.name} ({op.value:#x}) is not a request the product sends")
    if _ATI_REQUEST_DLC[op] == 0:
        if arg is not None:
            raise FrameError(f"ATI {op.name} takes no argument, got {arg!r}")
        return Frame(ati_id(base, op))
    high = 5 if op is AtiOp.READ_MATRIX else 15
    if arg is None:
        raise FrameError(f"ATI {op.name} needs an argument 0..{high}")
    return Frame(ati_id(base, op), bytes((_check_int(f"ATI {op.name} argument", arg, 0, high),)))


def decode_ati_request(frame: Frame, base: int) -> tuple[AtiOp, int | None]:
    """(opcode, argument or None) of a request, for the simulated sensor."""
    if frame.can_id >> 4 != _check_base(base):
        raise _fail("ATI request", frame, f"expected an ID in {base << 4:#05x}..{(base << 4) | 0xF:#05x}")
    try:
        op = AtiOp(frame.can_id & 0xF)
    except ValueError:
        raise _fail("ATI request", frame, f"unknown opcode {frame.can_id & 0xF:#x}") from None
    if op not in _ATI_REQUEST_DLC:
        raise _fail("ATI request", frame, f"opcode {op.name} is not a request the product sends")
    _expect_dlc(f"ATI {op.name} request", frame, (_ATI_REQUEST_DLC[op],))
    if frame.dlc == 0:
        return op, None
    high = 5 if op is AtiOp.READ_MATRIX else 15
    if frame.data[0] > high:
        raise _fail(f"ATI {op.name} request", frame, f"expected argument 0..{high}, got {frame.data[0]}")
    return op, frame.data[0]


def encode_ati_sg(base: int, status: int, gauges: Sequence[int]) -> tuple[Frame, Frame]:
    """The two answers to READ_SG: op 0x0 (status, SG0, SG2, SG4) and op 0x1 (SG1, SG3, SG5)."""
    if len(gauges) != 6:
        raise FrameError(f"ATI SG data needs 6 gauges, got {len(gauges)}")
    g = [_check_int(f"gauge SG{i}", v, INT16_MIN, INT16_MAX) for i, v in enumerate(gauges)]
    st = _check_int("ATI status", status, 0, U16_MAX)
    return (Frame(ati_id(base, AtiOp.READ_SG), _ATI_SG_A.pack(st, g[0], g[2], g[4])),
            Frame(ati_id(base, AtiOp.SG_ODD), _ATI_SG_B.pack(g[1], g[3], g[5])))


def decode_ati_sg_even(frame: Frame, base: int) -> tuple[int, tuple[int, int, int]]:
    """First READ_SG answer (op 0x0, DLC 8): (status, (SG0, SG2, SG4))."""
    _ati_expect("SG data (status, SG0, SG2, SG4)", frame, base, AtiOp.READ_SG, 8)
    status, g0, g2, g4 = _ATI_SG_A.unpack(frame.data)
    return status, (g0, g2, g4)


def decode_ati_sg_odd(frame: Frame, base: int) -> tuple[int, int, int]:
    """Second READ_SG answer (op 0x1, DLC 6): (SG1, SG3, SG5)."""
    _ati_expect("SG data (SG1, SG3, SG5)", frame, base, AtiOp.SG_ODD, 6)
    g1, g3, g5 = _ATI_SG_B.unpack(frame.data)
    return g1, g3, g5


def join_ati_gauges(status: int, even: Sequence[int], odd: Sequence[int]) -> AtiSample:
    """Interleave (SG0, SG2, SG4) and (SG1, SG3, SG5) into SG0..SG5."""
    return AtiSample(status, (even[0], odd[0], even[1], odd[1], even[2], odd[2]))


def decode_ati_sg(first: Frame, second: Frame, base: int) -> AtiSample:
    """Both READ_SG answers, in the order the sensor sends them."""
    status, even = decode_ati_sg_even(first, base)
    return join_ati_gauges(status, even, decode_ati_sg_odd(second, base))


_MATRIX_OPS = (AtiOp.READ_MATRIX, AtiOp.MATRIX_2, AtiOp.MATRIX_3)


def encode_ati_matrix_row(base: int, row: Sequence[float]) -> tuple[Frame, Frame, Frame]:
    """The three answers to READ_MATRIX: float32 pairs (SG0, SG1), (SG2, SG3), (SG4, SG5)."""
    values = [float(v) for v in row]
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        raise FrameError(f"an ATI matrix row is 6 finite numbers, got {row!r}")
    try:
        parts = [_ATI_FLOATS.pack(values[2 * k], values[2 * k + 1]) for k in range(3)]
    except OverflowError:
        raise FrameError(f"ATI matrix row {values} does not fit float32") from None
    return (Frame(ati_id(base, _MATRIX_OPS[0]), parts[0]), Frame(ati_id(base, _MATRIX_OPS[1]), parts[1]),
            Frame(ati_id(base, _MATRIX_OPS[2]), parts[2]))


def decode_ati_matrix_part(frame: Frame, base: int) -> tuple[int, tuple[float, float]]:
    """One READ_MATRIX answer: (part k = 0, 1, 2 for op 0x2, 0x3, 0x4; columns 2k, 2k + 1)."""
    op = frame.can_id & 0xF
    k = op - AtiOp.READ_MATRIX
    if frame.can_id >> 4 != _check_base(base) or not 0 <= k <= 2:
        raise _fail("ATI matrix", frame, f"expected ID {ati_id(base, AtiOp.READ_MATRIX):#05x}.."
                    f"{ati_id(base, AtiOp.MATRIX_3):#05x}")
    _expect_dlc("ATI matrix", frame, (8,))
    a, b = _ATI_FLOATS.unpack(frame.data)
    if not (math.isfinite(a) and math.isfinite(b)):
        raise _fail("ATI matrix", frame, f"expected finite float32 coefficients, got {a}, {b}")
    return k, (a, b)


def decode_ati_matrix_row(frames: Sequence[Frame], base: int) -> tuple[float, ...]:
    """The 6 coefficients of one calibration-matrix row from its three answers, in order."""
    if len(frames) != 3:
        raise FrameError(f"an ATI matrix row comes in 3 frames (op 0x2, 0x3, 0x4), got {len(frames)}")
    row: list[float] = []
    for want, frame in enumerate(frames):
        k, pair = decode_ati_matrix_part(frame, base)
        if k != want:
            raise _fail("ATI matrix", frame, f"expected part {want} (op {want + 2:#x}), got part {k}")
        row.extend(pair)
    return tuple(row)


def encode_ati_serial(base: int, serial: str) -> Frame:
    """READ_SERIAL answer: up to 8 printable ASCII characters, NUL-padded to 8 bytes."""
    if len(serial) > 8 or not (serial.isascii() and serial.isprintable()):
        raise FrameError(f"ATI serial number is up to 8 printable ASCII characters, got {serial!r}")
    return Frame(ati_id(base, AtiOp.READ_SERIAL), serial.encode("ascii").ljust(8, b"\0"))


def decode_ati_serial(frame: Frame, base: int) -> str:
    """The serial number (trailing NULs and spaces dropped)."""
    _ati_expect("serial number", frame, base, AtiOp.READ_SERIAL, 8)
    text = frame.data.rstrip(b"\0 ")
    if not all(0x20 <= c < 0x7F for c in text):
        raise _fail("ATI serial number", frame, "expected printable ASCII")
    return text.decode("ascii")


def encode_ati_calibration(base: int, index: int) -> Frame:
    """SET_CALIBRATION answer (the echo of the active calibration index 0..15)."""
    return Frame(ati_id(base, AtiOp.SET_CALIBRATION), bytes((_check_int("ATI calibration index", index, 0, 15),)))


def decode_ati_calibration(frame: Frame, base: int) -> int:
    _ati_expect("active calibration", frame, base, AtiOp.SET_CALIBRATION, 1)
    if frame.data[0] > 15:
        raise _fail("ATI active calibration", frame, f"expected index 0..15, got {frame.data[0]}")
    return frame.data[0]


def encode_ati_counts(base: int, counts_per_force: int, counts_per_torque: int) -> Frame:
    """READ_COUNTS_PER_UNIT answer: U32 counts per force unit, U32 counts per torque unit."""
    return Frame(ati_id(base, AtiOp.READ_COUNTS_PER_UNIT),
                 _ATI_COUNTS.pack(_check_int("counts per force", counts_per_force, 1, U32_MAX),
                                  _check_int("counts per torque", counts_per_torque, 1, U32_MAX)))


def decode_ati_counts(frame: Frame, base: int) -> tuple[int, int]:
    """(counts per force unit, counts per torque unit), both > 0."""
    _ati_expect("counts per unit", frame, base, AtiOp.READ_COUNTS_PER_UNIT, 8)
    cpf, cpt = _ATI_COUNTS.unpack(frame.data)
    if cpf == 0 or cpt == 0:
        raise _fail("ATI counts per unit", frame, f"expected counts > 0, got {cpf} per force, {cpt} per torque")
    return cpf, cpt


def encode_ati_units(base: int, force_unit: str, torque_unit: str) -> Frame:
    """READ_UNIT_CODES answer for unit names of :data:`ATI_FORCE_UNITS` / :data:`ATI_TORQUE_UNITS`."""
    codes = []
    for name, table, value in (("force", ATI_FORCE_UNITS, force_unit), ("torque", ATI_TORQUE_UNITS, torque_unit)):
        code = next((c for c, n in table.items() if n == value), None)
        if code is None:
            raise FrameError(f"ATI {name} unit must be one of {sorted(table.values())}, got {value!r}")
        codes.append(code)
    return Frame(ati_id(base, AtiOp.READ_UNIT_CODES), _ATI_UNITS.pack(*codes))


def decode_ati_units(frame: Frame, base: int) -> tuple[str, str]:
    """(force unit, torque unit) names, e.g. ("N", "N-m")."""
    _ati_expect("unit codes", frame, base, AtiOp.READ_UNIT_CODES, 2)
    f, t = _ATI_UNITS.unpack(frame.data)
    if f not in ATI_FORCE_UNITS or t not in ATI_TORQUE_UNITS:
        raise _fail("ATI unit codes", frame, f"expected force code 1..6 and torque code 1..6, got {f}, {t}")
    return ATI_FORCE_UNITS[f], ATI_TORQUE_UNITS[t]


def encode_ati_firmware(base: int, major: int, minor: int, build: int) -> Frame:
    return Frame(ati_id(base, AtiOp.READ_FIRMWARE),
                 _ATI_FIRMWARE.pack(_check_int("firmware major", major, 0, 0xFF),
                                    _check_int("firmware minor", minor, 0, 0xFF),
                                    _check_int("firmware build", build, 0, U16_MAX)))


def decode_ati_firmware(frame: Frame, base: int) -> tuple[int, int, int]:
    """(major, minor, build)."""
    _ati_expect("firmware version", frame, base, AtiOp.READ_FIRMWARE, 4)
    major, minor, build = _ATI_FIRMWARE.unpack(frame.data)
    return major, minor, build


def ati_status_errors(status: int) -> list[str]:
    """The names of the status bits set (empty: healthy); reserved bits are named as such."""
    st = _check_int("ATI status", status, 0, U16_MAX)
    return [ATI_STATUS_BITS.get(bit, f"reserved bit {bit}") for bit in range(16) if st >> bit & 1]


def _ati_calibration(matrix: ArrayLike, counts_per_force: float,
                     counts_per_torque: float) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    M = np.asarray(matrix, dtype=float)
    if M.shape != (6, 6) or not np.all(np.isfinite(M)):
        raise ConfigError(f"ATI calibration matrix must be 6×6 finite (rows Fx..Tz, columns SG0..SG5), "
                          f"got shape {M.shape}")
    cpf = positive("ATI counts per force", counts_per_force)
    cpt = positive("ATI counts per torque", counts_per_torque)
    return M, np.array([cpf, cpf, cpf, cpt, cpt, cpt])


def ati_gauges_to_wrench(gauges: ArrayLike, matrix: ArrayLike, counts_per_force: float,
                         counts_per_torque: float) -> NDArray[np.float64]:
    """Wrench (F_x, F_y, F_z [force unit], τ_x, τ_y, τ_z [torque unit]) in the sensor frame from
    raw gauges SG0..SG5: (matrix @ gauges) / counts, force rows by counts per force, torque rows
    by counts per torque ([TRI] GetCurrentForceTorque). Bias is the host's job (DESIGN §4)."""
    M, counts = _ati_calibration(matrix, counts_per_force, counts_per_torque)
    g = np.asarray(gauges, dtype=float)
    if g.shape != (6,):
        raise ConfigError(f"ATI gauges must be 6 numbers SG0..SG5, got shape {g.shape}")
    out: NDArray[np.float64] = (M @ g) / counts
    return out


#: the raw gauge range; a gauge at either end is saturated (see :func:`ati_wrench_to_gauges`)
ATI_GAUGE_LIMITS = (INT16_MIN, INT16_MAX)


def ati_gauges_saturated(gauges: Sequence[int]) -> bool:
    """Whether any raw gauge sits at an end of the INT16 range."""
    return any(g <= INT16_MIN or g >= INT16_MAX for g in gauges)


def ati_wrench_to_gauges(wrench: ArrayLike, matrix: ArrayLike, counts_per_force: float,
                         counts_per_torque: float) -> tuple[tuple[int, int, int, int, int, int], int]:
    """The inverse of :func:`ati_gauges_to_wrench`, for the simulated sensor: the nearest INT16
    gauges and the status word to send.

    Gauges beyond the INT16 range saturate at its ends. The status table of the sources has no
    saturation bit, so the simulated sensor flags a saturated sample with bit 15 ("any error"),
    and :func:`ati_gauges_saturated` lets the host detect one from the gauges themselves.
    """
    M, counts = _ati_calibration(matrix, counts_per_force, counts_per_torque)
    w = np.asarray(wrench, dtype=float)
    if w.shape != (6,) or not np.all(np.isfinite(w)):
        raise ConfigError(f"wrench must be 6 finite numbers, got {np.asarray(wrench).tolist()}")
    try:
        g = np.rint(np.linalg.solve(M, w * counts))
    except np.linalg.LinAlgError:
        raise ConfigError("ATI calibration matrix is singular: no gauges reproduce a wrench") from None
    saturated = bool(np.any((g < INT16_MIN) | (g > INT16_MAX)))
    gi = np.clip(g, INT16_MIN, INT16_MAX).astype(int)
    gauges = (int(gi[0]), int(gi[1]), int(gi[2]), int(gi[3]), int(gi[4]), int(gi[5]))
    return gauges, ATI_STATUS_ANY_ERROR if saturated else 0


# ============================================================================================
# classification


class FrameKind(Enum):
    NMT = "NMT"
    SYNC = "SYNC"
    EMCY = "EMCY"
    TPDO1 = "TPDO1"
    TPDO2 = "TPDO2"
    RPDO1 = "RPDO1"
    SDO_RESPONSE = "SDO response"
    SDO_REQUEST = "SDO request"
    HEARTBEAT = "heartbeat"
    ATI_SG_REQUEST = "ATI read SG request"
    ATI_SG_EVEN = "ATI SG data (status, SG0, SG2, SG4)"
    ATI_SG_ODD = "ATI SG data (SG1, SG3, SG5)"
    ATI_MATRIX_REQUEST = "ATI read matrix request"
    ATI_MATRIX = "ATI matrix row part"
    ATI_SERIAL_REQUEST = "ATI read serial request"
    ATI_SERIAL = "ATI serial number"
    ATI_CALIBRATION = "ATI set/echo active calibration"
    ATI_COUNTS_REQUEST = "ATI read counts per unit request"
    ATI_COUNTS = "ATI counts per unit"
    ATI_UNITS_REQUEST = "ATI read unit codes request"
    ATI_UNITS = "ATI unit codes"
    ATI_RESET = "ATI reset"
    ATI_FIRMWARE_REQUEST = "ATI read firmware request"
    ATI_FIRMWARE = "ATI firmware version"


class Classified(NamedTuple):
    """What a frame is; ``node`` is the CANopen node for per-node kinds, else None."""

    kind: FrameKind
    node: int | None


#: DLCs each kind may have
KIND_DLC: dict[FrameKind, tuple[int, ...]] = {
    FrameKind.NMT: (2,), FrameKind.SYNC: (0, 1), FrameKind.EMCY: (8,), FrameKind.TPDO1: (TPDO1_DLC,),
    FrameKind.TPDO2: (TPDO2_DLC,), FrameKind.RPDO1: (RPDO1_DLC,), FrameKind.SDO_RESPONSE: (8,),
    FrameKind.SDO_REQUEST: (8,), FrameKind.HEARTBEAT: (1,),
    FrameKind.ATI_SG_REQUEST: (0,), FrameKind.ATI_SG_EVEN: (8,), FrameKind.ATI_SG_ODD: (6,),
    FrameKind.ATI_MATRIX_REQUEST: (1,), FrameKind.ATI_MATRIX: (8,), FrameKind.ATI_SERIAL_REQUEST: (0,),
    FrameKind.ATI_SERIAL: (8,), FrameKind.ATI_CALIBRATION: (1,), FrameKind.ATI_COUNTS_REQUEST: (0,),
    FrameKind.ATI_COUNTS: (8,), FrameKind.ATI_UNITS_REQUEST: (0,), FrameKind.ATI_UNITS: (2,),
    FrameKind.ATI_RESET: (0,), FrameKind.ATI_FIRMWARE_REQUEST: (0,), FrameKind.ATI_FIRMWARE: (4,),
}

_COB_KIND = {EMCY_BASE: FrameKind.EMCY, TPDO1_BASE: FrameKind.TPDO1, RPDO1_BASE: FrameKind.RPDO1,
             TPDO2_BASE: FrameKind.TPDO2, SDO_RESPONSE_BASE: FrameKind.SDO_RESPONSE,
             SDO_REQUEST_BASE: FrameKind.SDO_REQUEST, HEARTBEAT_BASE: FrameKind.HEARTBEAT}
_KIND_BASE = {kind: base for base, kind in _COB_KIND.items()}

# ATI opcode → {DLC: kind}; request and answer share an opcode and differ by DLC
_ATI_KIND: dict[int, dict[int, FrameKind]] = {
    AtiOp.READ_SG: {0: FrameKind.ATI_SG_REQUEST, 8: FrameKind.ATI_SG_EVEN},
    AtiOp.SG_ODD: {6: FrameKind.ATI_SG_ODD},
    AtiOp.READ_MATRIX: {1: FrameKind.ATI_MATRIX_REQUEST, 8: FrameKind.ATI_MATRIX},
    AtiOp.MATRIX_2: {8: FrameKind.ATI_MATRIX},
    AtiOp.MATRIX_3: {8: FrameKind.ATI_MATRIX},
    AtiOp.READ_SERIAL: {0: FrameKind.ATI_SERIAL_REQUEST, 8: FrameKind.ATI_SERIAL},
    AtiOp.SET_CALIBRATION: {1: FrameKind.ATI_CALIBRATION},
    AtiOp.READ_COUNTS_PER_UNIT: {0: FrameKind.ATI_COUNTS_REQUEST, 8: FrameKind.ATI_COUNTS},
    AtiOp.READ_UNIT_CODES: {0: FrameKind.ATI_UNITS_REQUEST, 2: FrameKind.ATI_UNITS},
    AtiOp.RESET: {0: FrameKind.ATI_RESET},
    AtiOp.READ_FIRMWARE: {0: FrameKind.ATI_FIRMWARE_REQUEST, 4: FrameKind.ATI_FIRMWARE},
}


def cob_id(kind: FrameKind, node: int | None = None) -> int:
    """The COB-ID of a CANopen kind (NMT and SYNC take no node; the others need one)."""
    if kind is FrameKind.NMT:
        return NMT_ID
    if kind is FrameKind.SYNC:
        return SYNC_ID
    if kind not in _KIND_BASE:
        raise ConfigError(f"{kind.value} is not a CANopen frame kind")
    if node is None:
        raise ConfigError(f"{kind.value} needs a node id")
    return _KIND_BASE[kind] + _check_node(node)


def canopen_ids(node: int) -> dict[int, FrameKind]:
    """Every COB-ID the product uses for ``node``: EMCY, TPDO1, TPDO2, RPDO1, SDO, heartbeat."""
    return {cob_id(kind, node): kind for kind in _KIND_BASE}


def classify(frame: Frame, nodes: Collection[int], ati_base: int | None = None, *,
             master_node: int | None = None) -> Classified:
    """Name the kind and node of a received frame, or raise FrameError (unknown ID, wrong DLC).

    ``nodes``: the drives on this bus; ``ati_base``: the F/T sensor's base on this bus (None: no
    sensor); ``master_node``: our own node id, whose heartbeat the simulated drives receive. The
    ATI range is checked first: the bus plan refuses a base that overlaps a node's IDs. Values are
    not checked here; the matching ``decode_*`` does that.
    """
    cid = frame.can_id
    if ati_base is not None and cid >> 4 == ati_base:
        op = cid & 0xF
        by_dlc = _ATI_KIND.get(op)
        if by_dlc is None:
            raise _fail("ATI", frame, f"opcode {op:#x} is not one the product uses "
                        f"(uses {', '.join(f'{o:#x}' for o in sorted(_ATI_KIND))})")
        ati_kind = by_dlc.get(frame.dlc)
        if ati_kind is None:
            names = " / ".join(f"{k.value} DLC {d}" for d, k in by_dlc.items())
            raise _fail("ATI", frame, f"opcode {op:#x} expects {names}, got DLC {frame.dlc}")
        return Classified(ati_kind, None)
    node: int | None
    if cid == NMT_ID:
        kind, node = FrameKind.NMT, None
    elif cid == SYNC_ID:
        kind, node = FrameKind.SYNC, None
    else:
        node = cid & 0x7F
        found = _COB_KIND.get(cid & 0x780)
        known = node in nodes or (found is FrameKind.HEARTBEAT and node == master_node)
        if found is None or node == 0 or not known:
            sensor = f", ATI sensor at base {ati_base:#04x}" if ati_base is not None else ""
            raise FrameError(f"unknown ID {cid:#05x} ({frame}): not NMT, SYNC or the EMCY/PDO/SDO/"
                             f"heartbeat of nodes {sorted(nodes)}{sensor}")
        kind = found
    dlcs = KIND_DLC[kind]
    if frame.dlc not in dlcs:
        want = " or ".join(str(d) for d in dlcs)
        who = f" of node {node}" if node is not None else ""
        raise _fail(kind.value + who, frame, f"expected DLC {want}, got {frame.dlc}")
    return Classified(kind, node)


# ============================================================================================
# scaling between drive units and SI at the joint


@dataclass(frozen=True, slots=True)
class JointScale:
    """How one drive's units map to the joint.

    rated_torque [N m]: the joint torque at 1000 ‰ — the motor rated torque 0x6076 [mN m] / 1000
    × the gear ratio (× efficiency) when the drive reports motor torque; counts_per_rev: encoder
    counts per motor revolution; gear_ratio: motor revolutions per joint revolution; direction:
    +1, or −1 when positive joint motion and torque are negative on the drive; offset [rad]: the
    joint angle at position count 0.
    """

    rated_torque: float
    counts_per_rev: float
    gear_ratio: float = 1.0
    direction: int = 1
    offset: float = 0.0

    def __post_init__(self) -> None:
        object.__setattr__(self, "rated_torque", positive("rated_torque [N m]", self.rated_torque))
        object.__setattr__(self, "counts_per_rev", positive("counts_per_rev", self.counts_per_rev))
        object.__setattr__(self, "gear_ratio", positive("gear_ratio", self.gear_ratio))
        if self.direction not in (1, -1):
            raise ConfigError(f"direction must be +1 or -1, got {self.direction!r}")
        if not math.isfinite(self.offset):
            raise ConfigError(f"offset [rad] must be finite, got {self.offset!r}")

    @property
    def rad_per_count(self) -> float:
        """Joint angle per encoder count [rad]: 2π / (counts per rev × gear ratio)."""
        return 2.0 * math.pi / (self.counts_per_rev * self.gear_ratio)


def torque_to_permille(tau: float, scale: JointScale, *, limit: int = INT16_MAX) -> int:
    """Target torque [‰ of rated] for a joint torque ``tau`` [N m], rounded and clamped to
    ±``limit`` (≤ INT16; e.g. the drive's max torque 0x6072). A non-finite torque is never
    turned into a command: FrameError."""
    if not math.isfinite(tau):
        raise FrameError(f"torque command must be finite, got {tau!r}")
    lim = _check_int("torque limit [‰]", limit, 0, INT16_MAX)
    pm = round(scale.direction * tau / scale.rated_torque * 1000.0)
    return max(-lim, min(lim, pm))


def permille_to_torque(permille: int, scale: JointScale) -> float:
    """Joint torque [N m] of a drive torque [‰ of rated]."""
    return scale.direction * permille * scale.rated_torque / 1000.0


def counts_to_rad(counts: int, scale: JointScale) -> float:
    """Joint angle [rad] of a position actual [counts]."""
    return scale.direction * counts * scale.rad_per_count + scale.offset


def rad_to_counts(q: float, scale: JointScale) -> int:
    """Position [counts] of a joint angle [rad], rounded; beyond INT32 raises FrameError."""
    if not math.isfinite(q):
        raise FrameError(f"joint angle must be finite, got {q!r}")
    return _check_int("position [counts]", round(scale.direction * (q - scale.offset) / scale.rad_per_count),
                      INT32_MIN, INT32_MAX)


def counts_per_s_to_rad_per_s(velocity: int, scale: JointScale) -> float:
    """Joint velocity [rad/s] of a velocity actual [counts/s]."""
    return scale.direction * velocity * scale.rad_per_count


def rad_per_s_to_counts_per_s(qd: float, scale: JointScale) -> int:
    """Velocity [counts/s] of a joint velocity [rad/s], rounded; beyond INT32 raises FrameError."""
    if not math.isfinite(qd):
        raise FrameError(f"joint velocity must be finite, got {qd!r}")
    return _check_int("velocity [counts/s]", round(scale.direction * qd / scale.rad_per_count),
                      INT32_MIN, INT32_MAX)
