"""The ATI Net CAN OEM force/torque sensor protocol (also Schunk FTS), both sides: the requests the
host sends, the answers the sensor gives, and the conversion between raw gauges and a wrench.

Big-endian; CAN ID = (base << 4) | opcode (docs/can.md). The host side is
:func:`nldamp.hal.can.setup.read_ati` and the cyclic READ_SG of :mod:`nldamp.hal.can.master`, the
sensor side :class:`nldamp.sim.can.ati.SimAtiSensor`.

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
from collections.abc import Sequence
from enum import IntEnum
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nldamp._validate import positive
from nldamp.errors import ConfigError, FrameError
from nldamp.hal.can.frame import (
    INT16_MAX,
    INT16_MIN,
    U16_MAX,
    U32_MAX,
    Frame,
    FrameKind,
    check_int,
    expect_dlc,
    expect_id,
    malformed,
)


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
ATI_STATUS_BAD_CALIBRATION = 1 << 6
ATI_STATUS_CAN_BUS_ERROR = 1 << 14
ATI_STATUS_ANY_ERROR = 1 << 15

# unit codes of op 0x8 ([GRILO] utils.hpp ForceUnit / TorqueUnit): code → (name, factor to N or N m)
_FORCE_UNITS = {1: ("lbf", 4.4482216152605), 2: ("N", 1.0), 3: ("klbf", 4448.2216152605), 4: ("kN", 1000.0),
                5: ("kgf", 9.80665), 6: ("gf", 0.00980665)}
_TORQUE_UNITS = {1: ("lbf-in", 0.112984829027617), 2: ("lbf-ft", 1.3558179483314), 3: ("N-m", 1.0),
                 4: ("N-mm", 1e-3), 5: ("kgf-cm", 0.0980665), 6: ("kN-m", 1000.0)}
ATI_FORCE_UNITS = {code: name for code, (name, _) in _FORCE_UNITS.items()}
ATI_TORQUE_UNITS = {code: name for code, (name, _) in _TORQUE_UNITS.items()}
#: unit name → factor to N and to N m
FORCE_UNIT_SI = dict(_FORCE_UNITS.values())
TORQUE_UNIT_SI = dict(_TORQUE_UNITS.values())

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
    expect_id(f"ATI {name}", frame, ati_id(base, op))
    expect_dlc(f"ATI {name}", frame, (dlc,))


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
    return Frame(ati_id(base, op), bytes((check_int(f"ATI {op.name} argument", arg, 0, high),)))


def decode_ati_request(frame: Frame, base: int) -> tuple[AtiOp, int | None]:
    """(opcode, argument or None) of a request, for the simulated sensor."""
    if frame.can_id >> 4 != _check_base(base):
        raise malformed("ATI request", frame, f"expected an ID in {base << 4:#05x}..{(base << 4) | 0xF:#05x}")
    try:
        op = AtiOp(frame.can_id & 0xF)
    except ValueError:
        raise malformed("ATI request", frame, f"unknown opcode {frame.can_id & 0xF:#x}") from None
    if op not in _ATI_REQUEST_DLC:
        raise malformed("ATI request", frame, f"opcode {op.name} is not a request the product sends")
    expect_dlc(f"ATI {op.name} request", frame, (_ATI_REQUEST_DLC[op],))
    if frame.dlc == 0:
        return op, None
    high = 5 if op is AtiOp.READ_MATRIX else 15
    if frame.data[0] > high:
        raise malformed(f"ATI {op.name} request", frame, f"expected argument 0..{high}, got {frame.data[0]}")
    return op, frame.data[0]


def encode_ati_sg(base: int, status: int, gauges: Sequence[int]) -> tuple[Frame, Frame]:
    """The two answers to READ_SG: op 0x0 (status, SG0, SG2, SG4) and op 0x1 (SG1, SG3, SG5)."""
    if len(gauges) != 6:
        raise FrameError(f"ATI SG data needs 6 gauges, got {len(gauges)}")
    g = [check_int(f"gauge SG{i}", v, INT16_MIN, INT16_MAX) for i, v in enumerate(gauges)]
    st = check_int("ATI status", status, 0, U16_MAX)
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
        raise malformed("ATI matrix", frame, f"expected ID {ati_id(base, AtiOp.READ_MATRIX):#05x}.."
                    f"{ati_id(base, AtiOp.MATRIX_3):#05x}")
    expect_dlc("ATI matrix", frame, (8,))
    a, b = _ATI_FLOATS.unpack(frame.data)
    if not (math.isfinite(a) and math.isfinite(b)):
        raise malformed("ATI matrix", frame, f"expected finite float32 coefficients, got {a}, {b}")
    return k, (a, b)


def decode_ati_matrix_row(frames: Sequence[Frame], base: int) -> tuple[float, ...]:
    """The 6 coefficients of one calibration-matrix row from its three answers, in order."""
    if len(frames) != 3:
        raise FrameError(f"an ATI matrix row comes in 3 frames (op 0x2, 0x3, 0x4), got {len(frames)}")
    row: list[float] = []
    for want, frame in enumerate(frames):
        k, pair = decode_ati_matrix_part(frame, base)
        if k != want:
            raise malformed("ATI matrix", frame, f"expected part {want} (op {want + 2:#x}), got part {k}")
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
        raise malformed("ATI serial number", frame, "expected printable ASCII")
    return text.decode("ascii")


def encode_ati_calibration(base: int, index: int) -> Frame:
    """SET_CALIBRATION answer (the echo of the active calibration index 0..15)."""
    return Frame(ati_id(base, AtiOp.SET_CALIBRATION), bytes((check_int("ATI calibration index", index, 0, 15),)))


def decode_ati_calibration(frame: Frame, base: int) -> int:
    _ati_expect("active calibration", frame, base, AtiOp.SET_CALIBRATION, 1)
    if frame.data[0] > 15:
        raise malformed("ATI active calibration", frame, f"expected index 0..15, got {frame.data[0]}")
    return frame.data[0]


def encode_ati_counts(base: int, counts_per_force: int, counts_per_torque: int) -> Frame:
    """READ_COUNTS_PER_UNIT answer: U32 counts per force unit, U32 counts per torque unit."""
    return Frame(ati_id(base, AtiOp.READ_COUNTS_PER_UNIT),
                 _ATI_COUNTS.pack(check_int("counts per force", counts_per_force, 1, U32_MAX),
                                  check_int("counts per torque", counts_per_torque, 1, U32_MAX)))


def decode_ati_counts(frame: Frame, base: int) -> tuple[int, int]:
    """(counts per force unit, counts per torque unit), both > 0."""
    _ati_expect("counts per unit", frame, base, AtiOp.READ_COUNTS_PER_UNIT, 8)
    cpf, cpt = _ATI_COUNTS.unpack(frame.data)
    if cpf == 0 or cpt == 0:
        raise malformed("ATI counts per unit", frame, f"expected counts > 0, got {cpf} per force, {cpt} per torque")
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
        raise malformed("ATI unit codes", frame, f"expected force code 1..6 and torque code 1..6, got {f}, {t}")
    return ATI_FORCE_UNITS[f], ATI_TORQUE_UNITS[t]


def encode_ati_firmware(base: int, major: int, minor: int, build: int) -> Frame:
    return Frame(ati_id(base, AtiOp.READ_FIRMWARE),
                 _ATI_FIRMWARE.pack(check_int("firmware major", major, 0, 0xFF),
                                    check_int("firmware minor", minor, 0, 0xFF),
                                    check_int("firmware build", build, 0, U16_MAX)))


def decode_ati_firmware(frame: Frame, base: int) -> tuple[int, int, int]:
    """(major, minor, build)."""
    _ati_expect("firmware version", frame, base, AtiOp.READ_FIRMWARE, 4)
    major, minor, build = _ATI_FIRMWARE.unpack(frame.data)
    return major, minor, build


def ati_status_errors(status: int) -> list[str]:
    """The names of the status bits set (empty: healthy); reserved bits are named as such."""
    st = check_int("ATI status", status, 0, U16_MAX)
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
    by counts per torque ([TRI] GetCurrentForceTorque). Bias is the host's job (docs/can.md)."""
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


#: what a frame in the sensor's ID range is: opcode → {DLC: kind}; a request and its answer share
#: the opcode and differ by DLC
ATI_KINDS: dict[int, dict[int, FrameKind]] = {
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
