"""CANopen (CiA 301), both sides: NMT, SYNC, EMCY, heartbeat, the COB-IDs, the PDO and SDO mechanics.

Little-endian on the wire: NMT (0x000), SYNC (0x080), EMCY (0x080 + node), heartbeat (0x700 +
node), SDO (0x580/0x600 + node; the transfers are the ``canopen`` package's, on both sides), the
PDOs at their default COB-IDs (0x180/0x200/0x280 + node; their content is the drive profile's,
:mod:`.cia402`). The master (:mod:`nldamp.hal.can.setup`, :mod:`nldamp.hal.can.master`) and the
simulated drives (:mod:`nldamp.sim.can`) use the same names, tables and codes from here
(docs/can.md).
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass
from enum import IntEnum

from nldamp.errors import ConfigError, FrameError
from nldamp.hal.can.frame import (
    U16_MAX,
    Frame,
    FrameKind,
    check_int,
    expect_dlc,
    expect_id,
    malformed,
)

# ============================================================================================
# COB-IDs

NMT_ID = 0x000
SYNC_ID = 0x080
EMCY_BASE = 0x080
TPDO1_BASE = 0x180
RPDO1_BASE = 0x200
TPDO2_BASE = 0x280
SDO_RESPONSE_BASE = 0x580  #: drive → master (SDO server transmit)
SDO_REQUEST_BASE = 0x600  #: master → drive (SDO server receive)
HEARTBEAT_BASE = 0x700

#: the per-node kinds by their COB-ID base
COB_KIND = {EMCY_BASE: FrameKind.EMCY, TPDO1_BASE: FrameKind.TPDO1, RPDO1_BASE: FrameKind.RPDO1,
            TPDO2_BASE: FrameKind.TPDO2, SDO_RESPONSE_BASE: FrameKind.SDO_RESPONSE,
            SDO_REQUEST_BASE: FrameKind.SDO_REQUEST, HEARTBEAT_BASE: FrameKind.HEARTBEAT}
_KIND_BASE = {kind: base for base, kind in COB_KIND.items()}


def check_node(node: int, *, allow_zero: bool = False) -> int:
    """A CANopen node id 1..127 (0 too with ``allow_zero``: NMT to every node)."""
    low = 0 if allow_zero else 1
    if not isinstance(node, int) or not low <= node <= 127:
        raise FrameError(f"CANopen node id must be {low}..127, got {node!r}")
    return node


def node_of(name: str, frame: Frame, base: int) -> int:
    """The node of a per-node frame whose COB-ID is ``base`` + node."""
    node = frame.can_id - base
    if not 1 <= node <= 127:
        raise malformed(name, frame, f"expected ID {base:#05x} + node (node 1..127), got {frame.can_id:#05x}")
    return node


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
    return _KIND_BASE[kind] + check_node(node)


def canopen_ids(node: int) -> dict[int, FrameKind]:
    """Every COB-ID the product uses for ``node``: EMCY, TPDO1, TPDO2, RPDO1, SDO, heartbeat."""
    return {cob_id(kind, node): kind for kind in _KIND_BASE}


# ============================================================================================
# communication objects of the object dictionary (0x1000..0x1FFF)

OD_DEVICE_TYPE = 0x1000
OD_ERROR_REGISTER = 0x1001
OD_SYNC_COB_ID = 0x1005
OD_COMM_CYCLE_PERIOD = 0x1006  #: SYNC period [µs]
OD_DEVICE_NAME = 0x1008
OD_SOFTWARE_VERSION = 0x100A
OD_EMCY_COB_ID = 0x1014
OD_CONSUMER_HEARTBEAT = 0x1016
OD_PRODUCER_HEARTBEAT = 0x1017
OD_IDENTITY = 0x1018
OD_RPDO1_COMM, OD_RPDO1_MAP = 0x1400, 0x1600
OD_TPDO1_COMM, OD_TPDO1_MAP = 0x1800, 0x1A00
OD_TPDO2_COMM, OD_TPDO2_MAP = 0x1801, 0x1A01
#: the PDOs a drive may ship enabled that the product does not use: RPDO2..4, TPDO3..4
OD_UNUSED_PDO_COMMS = (0x1401, 0x1402, 0x1403, 0x1802, 0x1803)
MAP_OFFSET = 0x200  #: a PDO's mapping parameter is at its communication parameter + 0x200

# ============================================================================================
# PDO mechanics

PdoEntry = tuple[int, int, int]
"""One PDO mapping entry: (object index, subindex, length [bits])."""

PDO_INVALID = 1 << 31  #: COB-ID bit 31: the PDO does not exist
PDO_NO_RTR = 1 << 30  #: COB-ID bit 30: no remote transmission request
PDO_EXTENDED = 1 << 29  #: COB-ID bit 29: 29-bit identifier (not supported)
MAX_MAPPED = 8  #: mapping entries per PDO

#: transmission type of the product's PDOs (0x1400/0x1800 subindex 2): synchronous, every SYNC —
#: the drives sample their TPDOs at SYNC and apply an RPDO at the SYNC after it arrives
PDO_TRANSMISSION_SYNC = 1


def mapping_dlc(mapping: Sequence[PdoEntry]) -> int:
    """Bytes a PDO with this mapping carries."""
    return sum(bits for _, _, bits in mapping) // 8


def map_value(entry: PdoEntry) -> int:
    """The U32 of a mapping entry as the mapping parameter stores it: index, subindex, bits."""
    index, sub, bits = entry
    return index << 16 | sub << 8 | bits


def map_entry(value: int) -> PdoEntry:
    """The inverse of :func:`map_value`."""
    return value >> 16, value >> 8 & 0xFF, value & 0xFF


# ============================================================================================
# SDO abort codes

ABORT_NO_OBJECT = 0x0602_0000
ABORT_CANNOT_MAP = 0x0604_0041
ABORT_PDO_LENGTH = 0x0604_0042
ABORT_INCOMPATIBLE = 0x0604_0043
ABORT_VALUE_RANGE = 0x0609_0030
ABORT_DEVICE_STATE = 0x0800_0022

# ============================================================================================
# NMT, SYNC, heartbeat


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


def encode_nmt(command: NmtCommand, node: int = 0) -> Frame:
    """NMT ``command`` to ``node`` (0 = all nodes)."""
    return Frame(NMT_ID, bytes((NmtCommand(command), check_node(node, allow_zero=True))))


def decode_nmt(frame: Frame) -> Nmt:
    expect_id("NMT", frame, NMT_ID)
    expect_dlc("NMT", frame, (2,))
    cs, node = frame.data
    try:
        command = NmtCommand(cs)
    except ValueError:
        known = ", ".join(f"{c.value:#04x}" for c in NmtCommand)
        raise malformed("NMT", frame, f"expected a command specifier in {{{known}}}, got {cs:#04x}") from None
    if node > 127:
        raise malformed("NMT", frame, f"expected node 0..127, got {node}")
    return Nmt(command, node)


def encode_sync(counter: int | None = None) -> Frame:
    """SYNC: no data, or one counter byte 1..240 (when 0x1019 enables the counter)."""
    if counter is None:
        return Frame(SYNC_ID)
    return Frame(SYNC_ID, bytes((check_int("SYNC counter", counter, 1, 240),)))


def decode_sync(frame: Frame) -> int | None:
    """The SYNC counter, or None for a SYNC without counter."""
    expect_id("SYNC", frame, SYNC_ID)
    expect_dlc("SYNC", frame, (0, 1))
    if frame.dlc == 0:
        return None
    counter = frame.data[0]
    if not 1 <= counter <= 240:
        raise malformed("SYNC", frame, f"expected counter 1..240, got {counter}")
    return counter


def encode_heartbeat(node: int, state: NmtState) -> Frame:
    return Frame(HEARTBEAT_BASE + check_node(node), bytes((NmtState(state),)))


def decode_heartbeat(frame: Frame) -> Heartbeat:
    node = node_of("heartbeat", frame, HEARTBEAT_BASE)
    expect_dlc("heartbeat", frame, (1,))
    try:
        state = NmtState(frame.data[0])
    except ValueError:
        known = ", ".join(f"{s.value:#04x}" for s in NmtState)
        raise malformed("heartbeat", frame, f"expected a state in {{{known}}}, got {frame.data[0]:#04x}") from None
    return Heartbeat(node, state)


# ============================================================================================
# EMCY

EMCY_NO_ERROR = 0x0000  #: error reset / no error
EMCY_HEARTBEAT = 0x8130  #: life guard or heartbeat error
EMCY_PDO_LENGTH = 0x8210  #: PDO not processed due to length error
EMCY_PDO_LENGTH_EXCEEDED = 0x8220

_EMCY = struct.Struct("<HB5s")


@dataclass(frozen=True, slots=True)
class Emcy:
    """An emergency message: error code 0x0000 means error reset / no error."""

    node: int
    code: int
    register: int
    manufacturer: bytes = bytes(5)

    @property
    def is_reset(self) -> bool:
        return self.code == EMCY_NO_ERROR


def error_register_of(code: int) -> int:
    """The error register 0x1001 that goes with an EMCY error code (0 for 0x0000): generic (bit 0)
    plus current (0x2xxx, bit 1), voltage (0x3xxx, bit 2), temperature (0x4xxx, bit 3) or
    communication (0x8xxx, bit 4)."""
    if code == EMCY_NO_ERROR:
        return 0
    return 0x01 | {0x2: 0x02, 0x3: 0x04, 0x4: 0x08, 0x8: 0x10}.get(code >> 12, 0)


def encode_emcy(node: int, code: int, register: int = 0, manufacturer: bytes = bytes(5)) -> Frame:
    if len(manufacturer) != 5:
        raise FrameError(f"EMCY manufacturer-specific field must be 5 bytes, got {len(manufacturer)}")
    return Frame(EMCY_BASE + check_node(node),
                 _EMCY.pack(check_int("EMCY error code", code, 0, U16_MAX),
                            check_int("EMCY error register", register, 0, 0xFF), bytes(manufacturer)))


def decode_emcy(frame: Frame) -> Emcy:
    node = node_of("EMCY", frame, EMCY_BASE)
    expect_dlc("EMCY", frame, (8,))
    code, register, manufacturer = _EMCY.unpack(frame.data)
    return Emcy(node, code, register, manufacturer)
