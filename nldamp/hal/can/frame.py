"""CAN frames: what every protocol module of :mod:`nldamp.hal.can` encodes and decodes; pure, no I/O.

A :class:`Frame` is an 11-bit ID and 0–8 data bytes. The protocol modules turn values into
frames and back, by standard: :mod:`.canopen301` (NMT, SYNC, EMCY, heartbeat, PDO and SDO
mechanics), :mod:`.cia402` (the drive profile: objects, process data, the state machine),
:mod:`nldamp.hal.can.ati` (the ATI Net CAN OEM F/T sensor); :mod:`.classify` names a received frame. Only
:func:`to_message` / :func:`from_message` and the error frames here know python-can, as
python-can's socketcan backend keeps ``build_can_frame`` / ``dissect_can_frame`` apart from the
socket.

Every decoder checks the ID, the DLC and the value ranges first and raises
:class:`~nldamp.errors.FrameError` naming the frame, what was expected and what arrived: nothing
malformed is ever decoded into a value (docs/architecture.md, fault table: "malformed frame").
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import NamedTuple

import can
import numpy as np

from nldamp.errors import FrameError

INT16_MIN, INT16_MAX = -0x8000, 0x7FFF
INT32_MIN, INT32_MAX = -0x8000_0000, 0x7FFF_FFFF
U16_MAX, U32_MAX = 0xFFFF, 0xFFFF_FFFF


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


# ============================================================================================
# SocketCAN error frames (linux/can/error.h): the error class is in the ID, details in the data

CAN_ERR_CRTL = 0x004  #: controller problems; data[1] says which (CAN_ERR_CRTL_*)
CAN_ERR_BUSOFF = 0x040  #: the controller went bus-off
CAN_ERR_CRTL_RX_WARNING = 0x04
CAN_ERR_CRTL_TX_WARNING = 0x08
CAN_ERR_CRTL_RX_PASSIVE = 0x10
CAN_ERR_CRTL_TX_PASSIVE = 0x20

#: the bus errors the product tells apart: (error class in the ID, controller status data[1])
BUS_ERRORS = {"bus_off": (CAN_ERR_BUSOFF, 0x00),
              "error_passive": (CAN_ERR_CRTL, CAN_ERR_CRTL_RX_PASSIVE | CAN_ERR_CRTL_TX_PASSIVE),
              "warning": (CAN_ERR_CRTL, CAN_ERR_CRTL_RX_WARNING | CAN_ERR_CRTL_TX_WARNING)}


def error_message(error: str) -> can.Message:
    """A python-can error frame of one of :data:`BUS_ERRORS`, as SocketCAN delivers it."""
    if error not in BUS_ERRORS:
        raise FrameError(f"bus error must be one of {sorted(BUS_ERRORS)}, got {error!r}")
    err_id, status = BUS_ERRORS[error]
    data = bytearray(8)
    data[1] = status
    return can.Message(arbitration_id=err_id, data=bytes(data), is_error_frame=True, is_extended_id=False)


def is_bus_off(msg: can.Message) -> bool:
    """Whether an error frame reports bus-off."""
    return bool(msg.is_error_frame and msg.arbitration_id & CAN_ERR_BUSOFF)


# ============================================================================================
# what a frame is


class FrameKind(Enum):
    """Every kind of frame on the product's buses (CANopen and ATI); :mod:`.classify` tells them apart."""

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


# ============================================================================================
# checks shared by the protocol modules


def malformed(name: str, frame: Frame, what: str) -> FrameError:
    """The error of a frame ``name`` that is not what it must be."""
    return FrameError(f"{name} {frame}: {what}")


def expect_dlc(name: str, frame: Frame, dlcs: tuple[int, ...]) -> None:
    if frame.dlc not in dlcs:
        want = " or ".join(str(d) for d in dlcs)
        raise malformed(name, frame, f"expected DLC {want}, got {frame.dlc}")


def expect_id(name: str, frame: Frame, can_id: int) -> None:
    if frame.can_id != can_id:
        raise malformed(name, frame, f"expected ID {can_id:#05x}, got {frame.can_id:#05x}")


def check_int(name: str, value: int, low: int, high: int) -> int:
    """``value`` as an int if it is an integer (not a bool) in low..high, else FrameError."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or not low <= value <= high:
        raise FrameError(f"{name} must be an integer in {low}..{high}, got {value!r}")
    return int(value)
