"""The CAN protocol modules (nldamp.hal.can: frame, canopen301, cia402, ati, classify, scaling):
golden bytes written out by hand from CiA 301/402 and the ATI Net CAN OEM sources, round trips,
every DLC / ID / value error, the CiA 402 state machine and the ATI gauge ↔ wrench conversion."""

from __future__ import annotations

import math
import struct
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from nldamp.errors import BackendError, ConfigError, FrameError
from nldamp.hal.can.ati import (
    ATI_FORCE_UNITS,
    ATI_STATUS_ANY_ERROR,
    ATI_TORQUE_UNITS,
    AtiOp,
    AtiSample,
    ati_gauges_saturated,
    ati_gauges_to_wrench,
    ati_id,
    ati_ids,
    ati_status_errors,
    ati_wrench_to_gauges,
    decode_ati_calibration,
    decode_ati_counts,
    decode_ati_firmware,
    decode_ati_matrix_part,
    decode_ati_matrix_row,
    decode_ati_request,
    decode_ati_serial,
    decode_ati_sg,
    decode_ati_sg_even,
    decode_ati_sg_odd,
    decode_ati_units,
    encode_ati_calibration,
    encode_ati_counts,
    encode_ati_firmware,
    encode_ati_matrix_row,
    encode_ati_request,
    encode_ati_serial,
    encode_ati_sg,
    encode_ati_units,
)
from nldamp.hal.can.canopen301 import (
    Emcy,
    Heartbeat,
    Nmt,
    NmtCommand,
    NmtState,
    canopen_ids,
    cob_id,
    decode_emcy,
    decode_heartbeat,
    decode_nmt,
    decode_sync,
    encode_emcy,
    encode_heartbeat,
    encode_nmt,
    encode_sync,
    mapping_dlc,
)
from nldamp.hal.can.cia402 import (
    RPDO1_DLC,
    RPDO1_MAPPING,
    STATUSWORD_OF,
    TPDO1_DLC,
    TPDO1_MAPPING,
    TPDO2_DLC,
    TPDO2_MAPPING,
    TRANSITIONS,
    Command,
    DriveState,
    Rpdo1,
    Tpdo1,
    Tpdo2,
    command_of,
    decode_rpdo1,
    decode_tpdo1,
    decode_tpdo2,
    drive_state,
    encode_rpdo1,
    encode_tpdo1,
    encode_tpdo2,
    next_controlword,
    next_drive_state,
)
from nldamp.hal.can.classify import classify
from nldamp.hal.can.frame import Classified, Frame, FrameKind, from_message, to_message
from nldamp.hal.can.scaling import (
    JointScale,
    counts_per_s_to_rad_per_s,
    counts_to_rad,
    permille_to_torque,
    rad_per_s_to_counts_per_s,
    rad_to_counts,
    torque_to_permille,
)

BASE = 0x68  # ATI base → IDs 0x680..0x68F
NODES = (1, 2, 3)


def frame(text: str) -> Frame:
    """A frame from candump's compact form, e.g. '203#0F0006FF'."""
    ident, _, data = text.partition("#")
    return Frame(int(ident, 16), bytes.fromhex(data))


# ============================================================================================
# Frame and python-can


def test_frame_checks_id_and_length() -> None:
    assert frame("203#0F0006FF").dlc == 4
    assert str(frame("080#")) == "080#"
    assert Frame(0x123, bytearray(b"\x01")).data == b"\x01"
    assert type(Frame(np.int64(0x123)).can_id) is int
    with pytest.raises(FrameError, match="11-bit"):
        Frame(0x800)
    with pytest.raises(FrameError, match="11-bit"):
        Frame(-1)
    with pytest.raises(FrameError, match=r"0\.\.8 data bytes, got 9"):
        Frame(0x100, bytes(9))
    assert issubclass(FrameError, BackendError)


def test_python_can_round_trip() -> None:
    import can

    f = frame("203#0F0006FF")
    msg = to_message(f)
    assert (msg.arbitration_id, bytes(msg.data), msg.is_extended_id, msg.is_fd) == (0x203, f.data, False, False)
    assert from_message(msg) == f
    assert to_message(f, fd=True).is_fd
    with pytest.raises(FrameError, match="extended"):
        from_message(can.Message(arbitration_id=0x203, data=b"\x00", is_extended_id=True))
    with pytest.raises(FrameError, match="remote"):
        from_message(can.Message(arbitration_id=0x203, is_remote_frame=True, is_extended_id=False, dlc=4))
    with pytest.raises(FrameError, match="error frame"):
        from_message(can.Message(arbitration_id=0, is_error_frame=True, is_extended_id=False))
    with pytest.raises(FrameError, match=r"0\.\.8 data bytes, got 12"):
        from_message(can.Message(arbitration_id=0x203, data=bytes(12), is_fd=True, is_extended_id=False))


# ============================================================================================
# golden bytes: (frame as candump writes it, how to build it, how to read it, the value)

GOLDEN: dict[str, tuple[str, Callable[[], Frame], Callable[[Frame], Any], Any]] = {
    # NMT: command specifier, node
    "nmt-start-3": ("000#0103", lambda: encode_nmt(NmtCommand.START, 3), decode_nmt,
                    Nmt(NmtCommand.START, 3)),
    "nmt-reset-comm-all": ("000#8200", lambda: encode_nmt(NmtCommand.RESET_COMMUNICATION), decode_nmt,
                           Nmt(NmtCommand.RESET_COMMUNICATION, 0)),
    "nmt-preop-127": ("000#807F", lambda: encode_nmt(NmtCommand.PRE_OPERATIONAL, 127), decode_nmt,
                      Nmt(NmtCommand.PRE_OPERATIONAL, 127)),
    # SYNC: empty, or a counter
    "sync": ("080#", encode_sync, decode_sync, None),
    "sync-counter-240": ("080#F0", lambda: encode_sync(240), decode_sync, 240),
    # heartbeat 0x700 + node, one state byte
    "hb-3-operational": ("703#05", lambda: encode_heartbeat(3, NmtState.OPERATIONAL), decode_heartbeat,
                         Heartbeat(3, NmtState.OPERATIONAL)),
    "hb-127-preop": ("77F#7F", lambda: encode_heartbeat(127, NmtState.PRE_OPERATIONAL), decode_heartbeat,
                     Heartbeat(127, NmtState.PRE_OPERATIONAL)),
    "hb-1-bootup": ("701#00", lambda: encode_heartbeat(1, NmtState.BOOTUP), decode_heartbeat,
                    Heartbeat(1, NmtState.BOOTUP)),
    # EMCY 0x080 + node: code 0x2310 (continuous over-current) LE, register 0x03, 5 manufacturer bytes
    "emcy-3": ("083#1023030102030405", lambda: encode_emcy(3, 0x2310, 0x03, b"\x01\x02\x03\x04\x05"),
               decode_emcy, Emcy(3, 0x2310, 0x03, b"\x01\x02\x03\x04\x05")),
    "emcy-reset-2": ("082#0000000000000000", lambda: encode_emcy(2, 0), decode_emcy, Emcy(2, 0, 0)),
    # RPDO1 0x200 + node: controlword 0x000F, target torque −250 ‰ = 0xFF06 → 06 FF
    "rpdo1-3": ("203#0F0006FF", lambda: encode_rpdo1(3, 0x000F, -250), decode_rpdo1, Rpdo1(3, 0x0F, -250)),
    # fault reset 0x0080, torque +1000 ‰ = 0x03E8 → E8 03
    "rpdo1-1-fault-reset": ("201#8000E803", lambda: encode_rpdo1(1, 0x0080, 1000), decode_rpdo1,
                            Rpdo1(1, 0x80, 1000)),
    # TPDO1 0x180 + node: statusword 0x1237, torque actual −32768 ‰ = 0x8000
    "tpdo1-3": ("183#37120080", lambda: encode_tpdo1(3, 0x1237, -32768), decode_tpdo1,
                Tpdo1(3, 0x1237, -32768)),
    # TPDO2 0x280 + node: position −100000 = 0xFFFE7960, velocity 123456 = 0x0001E240, both LE
    "tpdo2-5": ("285#6079FEFF40E20100", lambda: encode_tpdo2(5, -100000, 123456), decode_tpdo2,
                Tpdo2(5, -100000, 123456)),
    # ATI, big-endian, ID = 0x68 << 4 | op. SG: status 0, SG0 1000, SG2 −2, SG4 0x1234 | SG1 −1000,
    # SG3 32767, SG5 −32768
    "ati-sg-even": ("680#000003E8FFFE1234", lambda: encode_ati_sg(BASE, 0, [1000, -1000, -2, 32767, 0x1234,
                                                                           -32768])[0],
                    lambda f: decode_ati_sg_even(f, BASE), (0, (1000, -2, 0x1234))),
    "ati-sg-odd": ("681#FC187FFF8000", lambda: encode_ati_sg(BASE, 0, [1000, -1000, -2, 32767, 0x1234,
                                                                       -32768])[1],
                   lambda f: decode_ati_sg_odd(f, BASE), (-1000, 32767, -32768)),
    # matrix row: 1.0 = 3F800000, −2.5 = C0200000, 0.5 = 3F000000, 0.0, 100.0 = 42C80000, −0.125 = BE000000
    "ati-matrix-0": ("682#3F800000C0200000", lambda: encode_ati_matrix_row(BASE, [1, -2.5, 0.5, 0, 100, -0.125])[0],
                     lambda f: decode_ati_matrix_part(f, BASE), (0, (1.0, -2.5))),
    "ati-matrix-1": ("683#3F00000000000000", lambda: encode_ati_matrix_row(BASE, [1, -2.5, 0.5, 0, 100, -0.125])[1],
                     lambda f: decode_ati_matrix_part(f, BASE), (1, (0.5, 0.0))),
    "ati-matrix-2": ("684#42C80000BE000000", lambda: encode_ati_matrix_row(BASE, [1, -2.5, 0.5, 0, 100, -0.125])[2],
                     lambda f: decode_ati_matrix_part(f, BASE), (2, (100.0, -0.125))),
    "ati-serial": ("685#4654313233343500", lambda: encode_ati_serial(BASE, "FT12345"),
                   lambda f: decode_ati_serial(f, BASE), "FT12345"),
    "ati-calibration": ("686#03", lambda: encode_ati_calibration(BASE, 3),
                        lambda f: decode_ati_calibration(f, BASE), 3),
    # counts per force 1,000,000 = 0x000F4240, per torque 1000 = 0x000003E8
    "ati-counts": ("687#000F4240000003E8", lambda: encode_ati_counts(BASE, 1_000_000, 1000),
                   lambda f: decode_ati_counts(f, BASE), (1_000_000, 1000)),
    "ati-units": ("688#0203", lambda: encode_ati_units(BASE, "N", "N-m"),
                  lambda f: decode_ati_units(f, BASE), ("N", "N-m")),
    "ati-firmware": ("68F#03080102", lambda: encode_ati_firmware(BASE, 3, 8, 0x0102),
                     lambda f: decode_ati_firmware(f, BASE), (3, 8, 0x0102)),
}


@pytest.mark.parametrize("name", list(GOLDEN))
def test_golden_bytes(name: str) -> None:
    text, encode, decode, value = GOLDEN[name]
    assert str(encode()) == text
    assert decode(frame(text)) == value


ATI_REQUESTS = {
    "680#": (AtiOp.READ_SG, None),
    "682#02": (AtiOp.READ_MATRIX, 2),
    "685#": (AtiOp.READ_SERIAL, None),
    "686#00": (AtiOp.SET_CALIBRATION, 0),
    "687#": (AtiOp.READ_COUNTS_PER_UNIT, None),
    "688#": (AtiOp.READ_UNIT_CODES, None),
    "68C#": (AtiOp.RESET, None),
    "68F#": (AtiOp.READ_FIRMWARE, None),
}


@pytest.mark.parametrize("text", list(ATI_REQUESTS))
def test_ati_request_golden(text: str) -> None:
    op, arg = ATI_REQUESTS[text]
    assert str(encode_ati_request(BASE, op, arg)) == text
    assert decode_ati_request(frame(text), BASE) == (op, arg)


def test_ati_request_errors() -> None:
    with pytest.raises(FrameError, match=r"needs an argument 0\.\.5"):
        encode_ati_request(BASE, AtiOp.READ_MATRIX)
    with pytest.raises(FrameError, match=r"0\.\.5, got 6"):
        encode_ati_request(BASE, AtiOp.READ_MATRIX, 6)
    with pytest.raises(FrameError, match="takes no argument"):
        encode_ati_request(BASE, AtiOp.READ_SG, 1)
    with pytest.raises(FrameError, match="not a request the product sends"):
        encode_ati_request(BASE, AtiOp.SET_BAUD_RATE)
    with pytest.raises(FrameError, match="expected DLC 1, got 0"):
        decode_ati_request(frame("682#"), BASE)
    with pytest.raises(FrameError, match=r"expected argument 0\.\.15, got 16"):
        decode_ati_request(frame("686#10"), BASE)
    with pytest.raises(FrameError, match="unknown opcode 0xa"):
        decode_ati_request(frame("68A#"), BASE)
    with pytest.raises(FrameError, match=r"expected an ID in 0x680\.\.0x68f"):
        decode_ati_request(frame("690#"), BASE)
    with pytest.raises(ConfigError, match=r"0x00\.\.0x7F"):
        ati_id(0x80, AtiOp.READ_SG)


def test_ati_sg_and_matrix_row_decoders() -> None:
    first, second = encode_ati_sg(BASE, 0x8001, [1, 2, 3, 4, 5, 6])
    assert decode_ati_sg(first, second, BASE) == AtiSample(0x8001, (1, 2, 3, 4, 5, 6))
    with pytest.raises(FrameError, match="expected ID 0x681"):
        decode_ati_sg(first, first, BASE)
    row = (1.0, -2.5, 0.5, 0.0, 100.0, -0.125)
    frames = encode_ati_matrix_row(BASE, row)
    assert decode_ati_matrix_row(frames, BASE) == row
    with pytest.raises(FrameError, match="expected part 0"):
        decode_ati_matrix_row(frames[::-1], BASE)
    with pytest.raises(FrameError, match="3 frames"):
        decode_ati_matrix_row(frames[:2], BASE)
    with pytest.raises(FrameError, match="6 finite numbers"):
        encode_ati_matrix_row(BASE, [1, 2, 3, 4, 5, math.nan])
    with pytest.raises(FrameError, match="float32"):
        encode_ati_matrix_row(BASE, [1e39, 2, 3, 4, 5, 6])


# ============================================================================================
# every decoder refuses a wrong DLC and a wrong ID, naming the expected and the actual one

DECODERS: dict[str, tuple[Callable[[Frame], Any], str, int]] = {
    # name: (decoder, a good frame, another ID the decoder must refuse)
    "nmt": (decode_nmt, "000#0103", 0x001),
    "sync": (decode_sync, "080#01", 0x081),
    "heartbeat": (decode_heartbeat, "703#05", 0x603),
    "emcy": (decode_emcy, "083#1023030102030405", 0x183),
    "rpdo1": (decode_rpdo1, "203#0F0006FF", 0x303),
    "tpdo1": (decode_tpdo1, "183#37120080", 0x383),
    "tpdo2": (decode_tpdo2, "285#6079FEFF40E20100", 0x385),
    "ati-sg-even": (lambda f: decode_ati_sg_even(f, BASE), "680#000003E8FFFE1234", 0x681),
    "ati-sg-odd": (lambda f: decode_ati_sg_odd(f, BASE), "681#FC187FFF8000", 0x680),
    "ati-matrix": (lambda f: decode_ati_matrix_part(f, BASE), "682#3F800000C0200000", 0x685),
    "ati-serial": (lambda f: decode_ati_serial(f, BASE), "685#4654313233343500", 0x686),
    "ati-calibration": (lambda f: decode_ati_calibration(f, BASE), "686#03", 0x687),
    "ati-counts": (lambda f: decode_ati_counts(f, BASE), "687#000F4240000003E8", 0x688),
    "ati-units": (lambda f: decode_ati_units(f, BASE), "688#0203", 0x689),
    "ati-firmware": (lambda f: decode_ati_firmware(f, BASE), "68F#03080102", 0x68E),
}


@pytest.mark.parametrize("name", list(DECODERS))
def test_decoders_refuse_wrong_dlc(name: str) -> None:
    decode, text, _ = DECODERS[name]
    good = frame(text)
    decode(good)
    allowed = {0, 1} if name == "sync" else {good.dlc}
    for dlc in range(9):
        if dlc in allowed:
            continue
        bad = Frame(good.can_id, (good.data + bytes(8))[:dlc])
        with pytest.raises(FrameError, match=rf"expected DLC .*got {dlc}") as info:
            decode(bad)
        assert str(bad) in str(info.value)  # the message names the frame


@pytest.mark.parametrize("name", list(DECODERS))
def test_decoders_refuse_wrong_id(name: str) -> None:
    decode, text, other = DECODERS[name]
    with pytest.raises(FrameError, match="expected ID"):
        decode(Frame(other, frame(text).data))


BAD_VALUES = {
    "nmt-command": (decode_nmt, "000#0303", "command specifier"),
    "nmt-node": (decode_nmt, "000#0180", "node 0..127, got 128"),
    "sync-counter-0": (decode_sync, "080#00", "counter 1..240, got 0"),
    "sync-counter-241": (decode_sync, "080#F1", "counter 1..240, got 241"),
    "heartbeat-state": (decode_heartbeat, "703#03", "expected a state"),
    "node-0": (decode_rpdo1, "200#0F000000", r"node 1\.\.127"),
    "matrix-nan": (lambda f: decode_ati_matrix_part(f, BASE), "682#7FC000003F800000", "finite"),
    "serial-ascii": (lambda f: decode_ati_serial(f, BASE), "685#46FF000000000000", "ASCII"),
    "calibration-16": (lambda f: decode_ati_calibration(f, BASE), "686#10", "0..15, got 16"),
    "counts-zero": (lambda f: decode_ati_counts(f, BASE), "687#00000000000003E8", "counts > 0"),
    "units-code": (lambda f: decode_ati_units(f, BASE), "688#0907", "code 1..6"),
}


@pytest.mark.parametrize("name", list(BAD_VALUES))
def test_bad_values_are_never_decoded(name: str) -> None:
    decode, text, message = BAD_VALUES[name]
    with pytest.raises(FrameError, match=message):
        decode(frame(text))


@pytest.mark.parametrize(("encode", "message"), [
    (lambda: encode_rpdo1(3, 0x0F, 40000), r"target torque \[‰\] must be an integer in -32768..32767, got 40000"),
    (lambda: encode_rpdo1(3, 0x10000, 0), "controlword"),
    (lambda: encode_rpdo1(0, 0x0F, 0), r"node id must be 1\.\.127, got 0"),
    (lambda: encode_rpdo1(128, 0x0F, 0), r"node id must be 1\.\.127, got 128"),
    (lambda: encode_rpdo1(3, 0x0F, 1.5), "target torque"),
    (lambda: encode_tpdo2(3, 2**31, 0), "position"),
    (lambda: encode_sync(0), "SYNC counter"),
    (lambda: encode_emcy(3, 0x1000, 0, b"\x00"), "5 bytes"),
    (lambda: encode_ati_sg(BASE, 0, [0] * 5), "6 gauges"),
    (lambda: encode_ati_sg(BASE, 0, [0, 0, 0, 0, 0, 40000]), "SG5"),
    (lambda: encode_ati_serial(BASE, "TOO-LONG-1"), "up to 8"),
    (lambda: encode_ati_units(BASE, "N", "Nm"), "torque unit"),
    (lambda: encode_ati_counts(BASE, 0, 1), "counts per force"),
])
def test_encoders_refuse_out_of_range_values(encode: Callable[[], Frame], message: str) -> None:
    with pytest.raises(FrameError, match=message):
        encode()


# ============================================================================================
# round trips

node = st.integers(1, 127)
u16 = st.integers(0, 0xFFFF)
i16 = st.integers(-0x8000, 0x7FFF)
i32 = st.integers(-(2**31), 2**31 - 1)


@given(node, u16, i16)
def test_rpdo1_tpdo1_round_trip(n: int, word: int, torque: int) -> None:
    assert decode_rpdo1(encode_rpdo1(n, word, torque)) == Rpdo1(n, word, torque)
    assert decode_tpdo1(encode_tpdo1(n, word, torque)) == Tpdo1(n, word, torque)


@given(node, i32, i32)
def test_tpdo2_round_trip(n: int, position: int, velocity: int) -> None:
    assert decode_tpdo2(encode_tpdo2(n, position, velocity)) == Tpdo2(n, position, velocity)


@given(node, st.sampled_from(NmtState), u16, st.integers(0, 255), st.binary(min_size=5, max_size=5))
def test_heartbeat_emcy_round_trip(n: int, state: NmtState, code: int, reg: int, mfr: bytes) -> None:
    assert decode_heartbeat(encode_heartbeat(n, state)) == Heartbeat(n, state)
    emcy = decode_emcy(encode_emcy(n, code, reg, mfr))
    assert emcy == Emcy(n, code, reg, mfr)
    assert emcy.is_reset == (code == 0)


@given(st.sampled_from(NmtCommand), st.integers(0, 127), st.none() | st.integers(1, 240))
def test_nmt_sync_round_trip(cmd: NmtCommand, n: int, counter: int | None) -> None:
    assert decode_nmt(encode_nmt(cmd, n)) == Nmt(cmd, n)
    assert decode_sync(encode_sync(counter)) == counter


@given(st.integers(0, 0xFFFF), st.lists(i16, min_size=6, max_size=6), st.integers(0, 0x7F))
def test_ati_sg_round_trip(status: int, gauges: list[int], base: int) -> None:
    a, b = encode_ati_sg(base, status, gauges)
    assert decode_ati_sg(a, b, base) == AtiSample(status, tuple(gauges))  # type: ignore[arg-type]


f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)


@given(st.lists(f32, min_size=6, max_size=6), st.integers(0, 5))
def test_ati_matrix_round_trip(row: list[float], axis: int) -> None:
    assert decode_ati_request(encode_ati_request(BASE, AtiOp.READ_MATRIX, axis), BASE) == (AtiOp.READ_MATRIX, axis)
    assert decode_ati_matrix_row(encode_ati_matrix_row(BASE, row), BASE) == tuple(row)


@given(st.text(alphabet=st.characters(min_codepoint=0x21, max_codepoint=0x7E), max_size=8),
       st.integers(1, 2**32 - 1), st.integers(1, 2**32 - 1), st.integers(0, 15),
       st.sampled_from(sorted(ATI_FORCE_UNITS.values())), st.sampled_from(sorted(ATI_TORQUE_UNITS.values())))
def test_ati_setup_round_trip(serial: str, cpf: int, cpt: int, cal: int, fu: str, tu: str) -> None:
    assert decode_ati_serial(encode_ati_serial(BASE, serial), BASE) == serial
    assert decode_ati_counts(encode_ati_counts(BASE, cpf, cpt), BASE) == (cpf, cpt)
    assert decode_ati_calibration(encode_ati_calibration(BASE, cal), BASE) == cal
    assert decode_ati_units(encode_ati_units(BASE, fu, tu), BASE) == (fu, tu)


# ============================================================================================
# PDO mapping: one table for the SDO configuration, the protocol modules and the simulated drives


def test_pdo_mapping_matches_the_codec() -> None:
    assert RPDO1_MAPPING == ((0x6040, 0, 16), (0x6071, 0, 16))
    assert TPDO1_MAPPING == ((0x6041, 0, 16), (0x6077, 0, 16))
    assert TPDO2_MAPPING == ((0x6064, 0, 32), (0x606C, 0, 32))
    assert (RPDO1_DLC, TPDO1_DLC, TPDO2_DLC) == (4, 4, 8)
    assert encode_rpdo1(1, 0, 0).dlc == mapping_dlc(RPDO1_MAPPING)
    assert encode_tpdo1(1, 0, 0).dlc == mapping_dlc(TPDO1_MAPPING)
    assert encode_tpdo2(1, 0, 0).dlc == mapping_dlc(TPDO2_MAPPING)


# ============================================================================================
# CiA 402 state machine

STATUSWORDS = [
    (0x0000, DriveState.NOT_READY_TO_SWITCH_ON), (0x0020, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x0040, DriveState.SWITCH_ON_DISABLED), (0x0250, DriveState.SWITCH_ON_DISABLED),
    (0x0021, DriveState.READY_TO_SWITCH_ON), (0x0231, DriveState.READY_TO_SWITCH_ON),
    (0x0023, DriveState.SWITCHED_ON), (0x0233, DriveState.SWITCHED_ON),
    (0x0027, DriveState.OPERATION_ENABLED), (0x1637, DriveState.OPERATION_ENABLED),
    (0x0007, DriveState.QUICK_STOP_ACTIVE), (0x0217, DriveState.QUICK_STOP_ACTIVE),
    (0x000F, DriveState.FAULT_REACTION_ACTIVE), (0x022F, DriveState.FAULT_REACTION_ACTIVE),
    (0x0008, DriveState.FAULT), (0x0228, DriveState.FAULT),
]


@pytest.mark.parametrize(("sw", "state"), STATUSWORDS, ids=[f"{sw:#06x}" for sw, _ in STATUSWORDS])
def test_statusword_decodes_each_state(sw: int, state: DriveState) -> None:
    assert drive_state(sw) is state
    assert drive_state(STATUSWORD_OF[state]) is state


def test_statusword_patterns_are_disjoint_and_undefined_ones_raise() -> None:
    masks = [(0x4F, 0x00), (0x4F, 0x40), (0x6F, 0x21), (0x6F, 0x23), (0x6F, 0x27), (0x6F, 0x07), (0x4F, 0x0F),
             (0x4F, 0x08)]
    undefined = 0
    for sw in range(0x10000):
        matches = sum(sw & m == v for m, v in masks)
        assert matches <= 1
        if matches == 0:
            undefined += 1
            with pytest.raises(FrameError, match="matches no CiA 402 state"):
                drive_state(sw)
    assert undefined > 0
    with pytest.raises(FrameError, match="statusword"):
        drive_state(0x10000)


def _drive(state: DriveState, cw: int, prev: int) -> DriveState:
    """A CiA 402 drive's power state machine (transitions 1–16, without the optional 3+4 and 16)."""
    S = DriveState
    if state is S.FAULT:
        return S.SWITCH_ON_DISABLED if cw & 0x80 and not prev & 0x80 else S.FAULT
    if state is S.FAULT_REACTION_ACTIVE:
        return S.FAULT
    if state is S.NOT_READY_TO_SWITCH_ON:
        return S.SWITCH_ON_DISABLED
    disable_voltage = cw & 0x82 == 0x00
    quick_stop = cw & 0x86 == 0x02
    shutdown = cw & 0x87 == 0x06
    switch_on = cw & 0x8F == 0x07
    enable = cw & 0x8F == 0x0F
    if state is S.QUICK_STOP_ACTIVE:
        return S.SWITCH_ON_DISABLED if disable_voltage else state
    if disable_voltage or (quick_stop and state is not S.OPERATION_ENABLED):
        return S.SWITCH_ON_DISABLED
    if state is S.SWITCH_ON_DISABLED:
        return S.READY_TO_SWITCH_ON if shutdown else state
    if state is S.READY_TO_SWITCH_ON:
        return S.SWITCHED_ON if switch_on else state
    if state is S.SWITCHED_ON:
        return S.OPERATION_ENABLED if enable else S.READY_TO_SWITCH_ON if shutdown else state
    # operation enabled
    if quick_stop:
        return S.QUICK_STOP_ACTIVE
    return S.SWITCHED_ON if switch_on else S.READY_TO_SWITCH_ON if shutdown else state


def _walk(state: DriveState, target: DriveState, steps: int, stuck_in_fault: bool = False) -> tuple[
        list[DriveState], list[int]]:
    states, words, prev = [state], [], 0x00
    for _ in range(steps):
        cw = next_controlword(state, target, prev)
        nxt = _drive(state, cw, prev)
        state = DriveState.FAULT if stuck_in_fault and state is DriveState.FAULT else nxt
        states.append(state)
        words.append(cw)
        prev = cw
    return states, words


def test_next_controlword_walks_to_operation_enabled() -> None:
    S = DriveState
    states, words = _walk(S.SWITCH_ON_DISABLED, S.OPERATION_ENABLED, 4)
    assert words == [0x06, 0x07, 0x0F, 0x0F]
    assert states == [S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON, S.OPERATION_ENABLED,
                      S.OPERATION_ENABLED]
    states, words = _walk(S.NOT_READY_TO_SWITCH_ON, S.OPERATION_ENABLED, 5)
    assert states[-1] is S.OPERATION_ENABLED and words[0] == 0x00


def test_next_controlword_resets_a_fault_on_a_rising_edge() -> None:
    S = DriveState
    states, words = _walk(S.FAULT, S.OPERATION_ENABLED, 4)
    assert words == [0x80, 0x06, 0x07, 0x0F]
    assert states[-1] is S.OPERATION_ENABLED
    # a persisting fault is retried on every other cycle: bit 7 falls and rises again
    states, words = _walk(S.FAULT, S.OPERATION_ENABLED, 6, stuck_in_fault=True)
    assert words == [0x80, 0x00, 0x80, 0x00, 0x80, 0x00]
    assert states[-1] is S.FAULT
    # fault reaction: wait with 0x00 (the drive enters FAULT itself), then reset
    states, words = _walk(S.FAULT_REACTION_ACTIVE, S.OPERATION_ENABLED, 6)
    assert words[:2] == [0x00, 0x80] and states[-1] is S.OPERATION_ENABLED


def test_next_controlword_toward_disabled_and_quick_stop() -> None:
    S = DriveState
    for state in S:
        assert next_controlword(state, S.SWITCH_ON_DISABLED) == Command.DISABLE_VOLTAGE
    states, words = _walk(S.OPERATION_ENABLED, S.SWITCH_ON_DISABLED, 1)
    assert states[-1] is S.SWITCH_ON_DISABLED
    states, words = _walk(S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, 3)
    assert words == [0x02, 0x02, 0x02] and states[-1] is S.QUICK_STOP_ACTIVE
    assert next_controlword(S.SWITCHED_ON, S.QUICK_STOP_ACTIVE) == 0x00
    # from quick stop active, going back to operation passes through switch on disabled
    states, _ = _walk(S.QUICK_STOP_ACTIVE, S.OPERATION_ENABLED, 4)
    assert states == [S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, S.READY_TO_SWITCH_ON, S.SWITCHED_ON,
                      S.OPERATION_ENABLED]
    with pytest.raises(ConfigError, match="target must be"):
        next_controlword(S.FAULT, S.SWITCHED_ON)


def test_one_transition_table_for_master_and_drive() -> None:
    """The controlword the master sends for a command is read back as that command by the drive,
    and every step of the master's walk is a transition of the table the drive applies."""
    for t in TRANSITIONS:
        assert command_of(t.command, 0x00) is t.command
        assert next_drive_state(t.source, t.command, 0x00, quick_stop_option=6) is t.target
    S = DriveState
    for state in S:
        for target in (S.OPERATION_ENABLED, S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED):
            cw = next_controlword(state, target)
            after = next_drive_state(state, cw, 0x00)
            step = [t for t in TRANSITIONS if t.source is state and t.command == cw]
            assert after is state or (len(step) == 1 and not step[0].optional and after is step[0].target)


# ============================================================================================
# ATI gauges ↔ wrench

# An ATI-Mini45-like calibration in SI (rows Fx..Tz [N or N m per gauge count], columns SG0..SG5):
# the usual pattern (F_z on the even gauges, F_x on SG3/SG5, F_y on SG1/SG3/SG5), ≈ ±600 N F_x,y,
# ±1170 N F_z and ±15..27 N m full scale at ±32767 counts on every gauge, condition number ≈ 78.
MATRIX_SI = np.array([
    [0.00013, -0.00004, 0.00021, -0.00890, -0.00016, 0.00880],
    [-0.00029, 0.01020, 0.00006, -0.00510, 0.00014, -0.00505],
    [0.01180, 0.00012, 0.01175, -0.00008, 0.01190, 0.00021],
    [-0.000004, 0.000020, -0.000350, -0.000011, 0.000342, -0.000009],
    [0.000398, -0.000007, -0.000196, 0.000012, -0.000203, -0.000004],
    [0.000006, -0.000152, 0.000003, -0.000149, 0.000002, -0.000155],
])
CPF, CPT = 1_000_000, 500_000  # counts per N and per N m (different, so the row scaling is tested)
# the matrix the sensor sends: counts of wrench per gauge count, as float32 on the wire
MATRIX_WIRE = np.array([np.float32(x) for x in (np.diag([CPF] * 3 + [CPT] * 3) @ MATRIX_SI).ravel()],
                       dtype=float).reshape(6, 6)


def test_gauges_to_wrench_by_hand() -> None:
    w = ati_gauges_to_wrench([1, 2, 3, 4, 5, 6], 2 * np.eye(6), 2, 4)
    np.testing.assert_allclose(w, [1, 2, 3, 2, 2.5, 3])
    with pytest.raises(ConfigError, match="6×6"):
        ati_gauges_to_wrench([0] * 6, np.eye(5), 1, 1)
    with pytest.raises(ConfigError, match="counts per torque must be > 0"):
        ati_gauges_to_wrench([0] * 6, np.eye(6), 1, 0)
    with pytest.raises(ConfigError, match="6 numbers"):
        ati_gauges_to_wrench([0] * 5, np.eye(6), 1, 1)
    with pytest.raises(ConfigError, match="singular"):
        ati_wrench_to_gauges([0] * 6, np.zeros((6, 6)), 1, 1)


def test_calibration_matrix_survives_the_wire() -> None:
    rows = [decode_ati_matrix_row(encode_ati_matrix_row(BASE, MATRIX_WIRE[r]), BASE) for r in range(6)]
    np.testing.assert_array_equal(np.array(rows), MATRIX_WIRE)


# rounding each gauge to an integer moves axis i by at most Σ_j |M_ij| / 2 / counts_i
ROUNDING_BOUND = np.abs(MATRIX_WIRE).sum(axis=1) / 2 / np.array([CPF] * 3 + [CPT] * 3)


@given(st.lists(st.floats(-100, 100), min_size=3, max_size=3), st.lists(st.floats(-2, 2), min_size=3, max_size=3))
def test_wrench_gauges_round_trip(force: list[float], torque: list[float]) -> None:
    wrench = np.array(force + torque)
    gauges, status = ati_wrench_to_gauges(wrench, MATRIX_WIRE, CPF, CPT)
    assert status == 0 and not ati_gauges_saturated(gauges)
    first, second = encode_ati_sg(BASE, status, gauges)
    sample = decode_ati_sg(first, second, BASE)
    back = ati_gauges_to_wrench(sample.gauges, MATRIX_WIRE, CPF, CPT)
    assert np.all(np.abs(back - wrench) <= ROUNDING_BOUND * (1 + 1e-9))


def test_wrench_to_gauges_saturates_and_flags() -> None:
    gauges, status = ati_wrench_to_gauges([0, 0, 5000, 0, 0, 0], MATRIX_WIRE, CPF, CPT)
    assert ati_gauges_saturated(gauges)
    assert all(-32768 <= g <= 32767 for g in gauges)
    assert status == ATI_STATUS_ANY_ERROR
    assert ati_status_errors(status) == ["any error"]
    with pytest.raises(ConfigError, match="finite"):
        ati_wrench_to_gauges([0, 0, math.inf, 0, 0, 0], MATRIX_WIRE, CPF, CPT)


def test_ati_status_errors() -> None:
    assert ati_status_errors(0) == []
    assert ati_status_errors(0xC000) == ["CAN bus error", "any error"]
    assert ati_status_errors(0x8041) == ["watchdog reset", "bad active calibration", "any error"]
    assert ati_status_errors(1 << 9) == ["reserved bit 9"]
    assert len(ati_status_errors(0xFFFF)) == 16
    with pytest.raises(FrameError, match="ATI status"):
        ati_status_errors(0x10000)


# ============================================================================================
# classification

CLASSIFIED = [
    ("000#0103", FrameKind.NMT, None), ("080#", FrameKind.SYNC, None), ("080#05", FrameKind.SYNC, None),
    ("083#1023030102030405", FrameKind.EMCY, 3), ("181#00000000", FrameKind.TPDO1, 1),
    ("282#0000000000000000", FrameKind.TPDO2, 2), ("203#0F0006FF", FrameKind.RPDO1, 3),
    ("581#4B41600000000000", FrameKind.SDO_RESPONSE, 1), ("602#4041600000000000", FrameKind.SDO_REQUEST, 2),
    ("703#05", FrameKind.HEARTBEAT, 3), ("77F#05", FrameKind.HEARTBEAT, 127),
    ("680#", FrameKind.ATI_SG_REQUEST, None), ("680#000003E8FFFE1234", FrameKind.ATI_SG_EVEN, None),
    ("681#FC187FFF8000", FrameKind.ATI_SG_ODD, None), ("682#01", FrameKind.ATI_MATRIX_REQUEST, None),
    ("682#3F800000C0200000", FrameKind.ATI_MATRIX, None), ("684#3F800000C0200000", FrameKind.ATI_MATRIX, None),
    ("685#", FrameKind.ATI_SERIAL_REQUEST, None), ("685#4654313233343500", FrameKind.ATI_SERIAL, None),
    ("686#00", FrameKind.ATI_CALIBRATION, None), ("687#", FrameKind.ATI_COUNTS_REQUEST, None),
    ("687#000F4240000003E8", FrameKind.ATI_COUNTS, None), ("688#", FrameKind.ATI_UNITS_REQUEST, None),
    ("688#0203", FrameKind.ATI_UNITS, None), ("68C#", FrameKind.ATI_RESET, None),
    ("68F#", FrameKind.ATI_FIRMWARE_REQUEST, None), ("68F#03080102", FrameKind.ATI_FIRMWARE, None),
]


@pytest.mark.parametrize(("text", "kind", "node"), CLASSIFIED, ids=[t for t, _, _ in CLASSIFIED])
def test_classify(text: str, kind: FrameKind, node: int | None) -> None:
    assert classify(frame(text), NODES, BASE, master_node=127) == Classified(kind, node)


@pytest.mark.parametrize(("text", "message"), [
    ("204#0F0006FF", "unknown ID 0x204"),  # node 4 is not on this bus
    ("381#0000", "unknown ID 0x381"),  # TPDO3: not mapped by the backend
    ("100#000000000000", "unknown ID 0x100"),  # TIME: not used
    ("700#05", "unknown ID 0x700"),  # node 0
    ("77F#05", "unknown ID 0x77f"),  # master heartbeat when the master is not named
    ("68A#", r"opcode 0xa is not one the product uses"),
    ("68D#01", r"opcode 0xd is not one the product uses"),
    ("203#0F0006", "RPDO1 of node 3 203#0F0006: expected DLC 4, got 3"),
    ("283#00000000", "TPDO2 of node 3 283#00000000: expected DLC 8, got 4"),
    ("080#0102", "expected DLC 0 or 1, got 2"),
    ("703#", "heartbeat of node 3 703#: expected DLC 1, got 0"),
    ("000#01", "NMT 000#01: expected DLC 2, got 1"),
    ("681#FC187FFF800000", "expects ATI SG data .* DLC 6, got DLC 7"),
    ("680#0000", "opcode 0x0 expects ATI read SG request DLC 0 / ATI SG data .* DLC 8, got DLC 2"),
])
def test_classify_refuses(text: str, message: str) -> None:
    with pytest.raises(FrameError, match=message):
        classify(frame(text), NODES, BASE)


def test_canopen_ids_and_cob_id() -> None:
    assert canopen_ids(3) == {0x083: FrameKind.EMCY, 0x183: FrameKind.TPDO1, 0x203: FrameKind.RPDO1,
                                0x283: FrameKind.TPDO2, 0x583: FrameKind.SDO_RESPONSE, 0x603: FrameKind.SDO_REQUEST,
                                0x703: FrameKind.HEARTBEAT}
    assert cob_id(FrameKind.SYNC) == 0x080 and cob_id(FrameKind.NMT) == 0x000
    assert list(ati_ids(0x68)) == list(range(0x680, 0x690))
    with pytest.raises(ConfigError, match="needs a node id"):
        cob_id(FrameKind.RPDO1)
    with pytest.raises(ConfigError, match="not a CANopen frame kind"):
        cob_id(FrameKind.ATI_SG_EVEN, 1)


# ============================================================================================
# scaling

# joint side: 2 N m at 1000 ‰; 4096 counts per motor rev through a 100:1 gear
SCALE = JointScale(rated_torque=2.0, counts_per_rev=4096, gear_ratio=100.0, direction=1, offset=0.25)
FLIPPED = JointScale(rated_torque=2.0, counts_per_rev=4096, gear_ratio=100.0, direction=-1, offset=-1.0)


def test_scaling_by_hand() -> None:
    assert torque_to_permille(1.0, SCALE) == 500
    assert torque_to_permille(1.0, FLIPPED) == -500
    assert torque_to_permille(-0.5, SCALE) == -250
    assert permille_to_torque(-250, SCALE) == -0.5
    assert torque_to_permille(1e6, SCALE) == 32767 and torque_to_permille(-1e6, SCALE) == -32767
    assert torque_to_permille(5.0, SCALE, limit=2000) == 2000
    assert counts_to_rad(409_600, SCALE) == pytest.approx(2 * math.pi + 0.25)
    assert counts_to_rad(409_600, FLIPPED) == pytest.approx(-2 * math.pi - 1.0)
    assert rad_to_counts(0.25 + math.pi, SCALE) == 204_800
    assert counts_per_s_to_rad_per_s(409_600, SCALE) == pytest.approx(2 * math.pi)
    assert rad_per_s_to_counts_per_s(-2 * math.pi, FLIPPED) == 409_600
    assert struct.pack("<h", torque_to_permille(-0.5, SCALE)) == b"\x06\xff"


def test_scaling_refuses_bad_values() -> None:
    for bad in (math.nan, math.inf):
        with pytest.raises(FrameError, match="finite"):
            torque_to_permille(bad, SCALE)
        with pytest.raises(FrameError, match="finite"):
            rad_to_counts(bad, SCALE)
        with pytest.raises(FrameError, match="finite"):
            rad_per_s_to_counts_per_s(bad, SCALE)
    with pytest.raises(FrameError, match="position"):
        rad_to_counts(1e6, SCALE)
    with pytest.raises(ConfigError, match="rated_torque"):
        JointScale(rated_torque=0.0, counts_per_rev=4096)
    with pytest.raises(ConfigError, match="direction must be"):
        JointScale(rated_torque=1.0, counts_per_rev=4096, direction=2)
    with pytest.raises(ConfigError, match="gear_ratio"):
        JointScale(rated_torque=1.0, counts_per_rev=4096, gear_ratio=-5)
    with pytest.raises(ConfigError, match="offset"):
        JointScale(rated_torque=1.0, counts_per_rev=4096, offset=math.nan)
    with pytest.raises(ConfigError, match="direction must be"):
        JointScale(rated_torque=1.0, counts_per_rev=4096, direction=True)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="offset"):
        JointScale(rated_torque=1.0, counts_per_rev=4096, offset="0.1")  # type: ignore[arg-type]


def test_scale_reports_the_motor_rated_torque_of_its_joint() -> None:
    assert JointScale(rated_torque=300.0, counts_per_rev=2**17, gear_ratio=100.0).motor_rated_torque_mnm == 3000
    assert JointScale(rated_torque=50.0, counts_per_rev=4096, gear_ratio=160.0).motor_rated_torque_mnm == 312


scales = st.builds(JointScale, rated_torque=st.floats(0.01, 500), counts_per_rev=st.integers(1, 2**20),
                   gear_ratio=st.floats(1, 200), direction=st.sampled_from([1, -1]), offset=st.floats(-4, 4))


@given(scales, i32)
def test_counts_round_trip(scale: JointScale, counts: int) -> None:
    assert rad_to_counts(counts_to_rad(counts, scale), scale) == counts
    assert rad_per_s_to_counts_per_s(counts_per_s_to_rad_per_s(counts, scale), scale) == counts


@given(scales, st.floats(-1, 1))
def test_angle_and_torque_round_trip(scale: JointScale, fraction: float) -> None:
    q = fraction * min(100.0, 0.8 * 2**31 * scale.rad_per_count)  # an angle whose counts fit INT32 (offset ≤ 4 rad)
    # half a count from rounding, plus the float ops' ≤ 2 ulp of |q| + |offset|, which can be 2e9 counts: 4× slack
    float_ops = 8 * np.finfo(float).eps * (abs(q) + abs(scale.offset))
    assert abs(counts_to_rad(rad_to_counts(q, scale), scale) - q) <= scale.rad_per_count / 2 + float_ops
    tau = fraction * 30 * scale.rated_torque  # within ±30,000 ‰: not clamped
    pm = torque_to_permille(tau, scale)
    assert abs(permille_to_torque(pm, scale) - tau) <= scale.rated_torque / 2000 * (1 + 1e-9)
    assert torque_to_permille(permille_to_torque(pm, scale), scale) == pm
