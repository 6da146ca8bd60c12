"""`nldamp plot` on damaged input: every kind of damage to a recording or a fault record is refused with what is
wrong (exit 2), never a traceback, a partial plot or a silently shortened recording; a recording cut short by a
killed recorder still reads; a bad --out is an error too. The recordings are written by the real Recorder from the
telemetry of a real run."""

from __future__ import annotations

import json
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from nldamp.app.build import sim_session
from nldamp.cli import main
from nldamp.control import PRESETS
from nldamp.remote.recording import Recorder, read_recording
from nldamp.remote.telemetry import decode_telemetry, encode_telemetry
from nldamp.runtime.faultlog import FaultArchive
from nldamp.runtime.safety import Fault, FaultCode
from nldamp.sim.scenario import Scenario

Message = dict[str, Any]


@pytest.fixture(scope="module")
def run() -> tuple[list[Message], np.ndarray]:
    """The decoded telemetry of a lockstep run (0.2 s, 1 kHz), every 10th cycle, and its last 150 cycle rows."""
    session = sim_session(Scenario(duration=0.2), PRESETS["nonlinear_damping"], 1000.0, ideal=True)
    rows: list[np.void] = []
    session.loop.observer = lambda row: rows.append(row.copy())
    session.run()
    return [decode_telemetry(encode_telemetry(r)) for r in rows[9::10]], np.array(rows[-150:])


def _record(path: Path, messages: list[Message], close: bool = True) -> Path:
    rec = Recorder(path)
    for i, m in enumerate(messages):
        rec.telemetry("arm", m, stamp=1.0 + i * 0.01)
    rec.fault("arm", {"code": "force_limit", "message": "contact force 31 N above the limit 30 N", "t": 0.1,
                      "cycle": 100, "joint": None, "values": {}}, stamp=2.0)
    if close:
        rec.close()
    else:
        rec.flush()  # what a killed recorder leaves: every message, no summary or footer
    return path


def _plot(capsys: pytest.CaptureFixture[str], path: Path, out: Path) -> tuple[int, str]:
    code = main(["plot", str(path), "--out", str(out)])
    return code, capsys.readouterr().err


def _flip(path: Path, inside: bytes, to: bytes) -> None:
    """Change one byte of the message in the middle of the file: the first byte of ``inside`` after it."""
    data = bytearray(path.read_bytes())
    i = data.index(inside, len(data) // 2)
    assert data[i:i + 1] != to
    data[i:i + 1] = to
    path.write_bytes(bytes(data))


def test_an_intact_recording_plots(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                   capsys: pytest.CaptureFixture[str]) -> None:
    code, err = _plot(capsys, _record(tmp_path / "good.mcap", run[0]), tmp_path / "png")
    assert code == 0, err
    assert (tmp_path / "png" / "arm.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_flipped_byte_in_a_complete_recording_fails_its_crc(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    path = _record(tmp_path / "flipped.mcap", run[0])
    _flip(path, b'"cycle": 1', b"5")  # still JSON, still a number: only the data section's CRC can tell
    code, err = _plot(capsys, path, tmp_path / "png")
    assert code == 2 and "is damaged (its MCAP records: CRCValidationError" in err, err
    assert not (tmp_path / "png").exists()


def test_a_flipped_byte_in_a_cut_recording_is_damage_not_its_end(tmp_path: Path,
                                                                 run: tuple[list[Message], np.ndarray],
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = _record(tmp_path / "killed.mcap", run[0], close=False)
    _flip(path, b", ", b";")  # the JSON of one message broken; before, the rest was dropped as a torn tail
    code, err = _plot(capsys, path, tmp_path / "png")
    assert code == 2 and "is damaged (message" in err and "on /nldamp/arm/telemetry" in err, err


def _damaged(run: list[Message], change: Callable[[Message], None]) -> list[Message]:
    messages = [dict(m) for m in run]
    change(messages[len(messages) // 2])
    return messages


@pytest.mark.parametrize(("change", "says"), [
    (lambda m: m.pop("t"), "missing t"),
    (lambda m: m.pop("f_meas"), "missing f_meas"),
    (lambda m: m.update(q=m["q"][:2]), "q is not 3 numbers (as many as the joints before)"),  # ragged
    (lambda m: m.update(f_ref=[*m["f_ref"], 1.0]), "f_ref is not 3 numbers"),
    (lambda m: m.update(tau=["1", 2.0, 3.0]), "tau is not 3 numbers"),
    (lambda m: m.update(cycle="ten"), "cycle or t is not a number"),
    (lambda m: m.update(state="exploded"), "state 'exploded'"),
], ids=["no t", "no f_meas", "ragged q", "long f_ref", "a string in tau", "cycle a string", "unknown state"])
def test_a_message_missing_a_field_or_misshapen_is_refused(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                                           capsys: pytest.CaptureFixture[str],
                                                           change: Callable[[Message], None], says: str) -> None:
    path = _record(tmp_path / "bad.mcap", _damaged(run[0], change))
    code, err = _plot(capsys, path, tmp_path / "png")
    assert code == 2 and "is damaged (message" in err and says in err, err


def test_a_fault_message_without_its_code_is_refused(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                                     capsys: pytest.CaptureFixture[str]) -> None:
    rec = Recorder(tmp_path / "fault.mcap")
    rec.telemetry("arm", run[0][0])
    rec.fault("arm", {"message": "no code", "t": 0.1})
    rec.close()
    code, err = _plot(capsys, tmp_path / "fault.mcap", tmp_path / "png")
    assert code == 2 and "on /nldamp/arm/fault: a fault needs code and message" in err, err


def test_a_recording_cut_inside_its_last_record_still_reads(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                                            capsys: pytest.CaptureFixture[str]) -> None:
    path = _record(tmp_path / "torn.mcap", run[0], close=False)
    whole = len(read_recording(path).robots["arm"].t)
    path.write_bytes(path.read_bytes()[:-5])  # the fault record half written when the recorder died
    rec = read_recording(path)
    assert not rec.complete and len(rec.robots["arm"].t) == whole and rec.robots["arm"].faults == []
    code, err = _plot(capsys, path, tmp_path / "png")
    assert code == 0 and "has no footer" in err, err


def test_a_complete_recording_cut_short_is_damage(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    path = _record(tmp_path / "cut.mcap", run[0])
    data = path.read_bytes()
    i = data.index(b'"cycle": ', len(data) // 2)
    path.write_bytes(data[:i] + data[i + 40:])  # 40 bytes of a message gone, the file's end intact
    code, err = _plot(capsys, path, tmp_path / "png")
    assert code == 2 and "is damaged" in err, err


def test_a_bad_out_is_an_error_not_a_traceback(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                               capsys: pytest.CaptureFixture[str]) -> None:
    path = _record(tmp_path / "good.mcap", run[0])
    (tmp_path / "a_file").write_text("")
    code, err = _plot(capsys, path, tmp_path / "a_file")
    assert code == 2 and f"cannot write the plots to '{tmp_path / 'a_file'}'" in err, err
    code, err = _plot(capsys, path, tmp_path / "a_file" / "below")
    assert code == 2 and "cannot write the plots" in err, err


def _fault_file(tmp_path: Path, history: np.ndarray) -> Path:
    fault = Fault(FaultCode.FORCE_LIMIT, "contact force 31 N above the limit 30 N", float(history["t"][-1]) + 1e-3,
                  int(history["cycle"][-1]) + 1, values={"wrench": [0.0, 31.0, 0.0]}, history=history)
    return FaultArchive(tmp_path / "faults", "arm").keep(fault)


def test_a_fault_record_plots_as_the_cycles_before_its_fault(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    history = run[1]
    rec = read_recording(_fault_file(tmp_path, history))
    arm = rec.robots["arm"]
    np.testing.assert_array_equal(arm.t, history["t"])
    np.testing.assert_array_equal(arm.arrays["f_raw"], history["f_raw"])  # NaN kept as NaN
    assert arm.faults[0]["code"] == "force_limit" and arm.faults[0]["values"] == {"wrench": [0.0, 31.0, 0.0]}
    code, err = _plot(capsys, _fault_file(tmp_path, history), tmp_path / "png")
    assert code == 0, err
    assert (tmp_path / "png" / "arm.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.parametrize(("change", "says"), [
    (lambda d: d["history"].pop("tau"), "history: missing tau"),
    (lambda d: d["history"]["q"][3].pop(), "history.q: expected 3 values per cycle"),  # ragged
    (lambda d: d["history"]["t"].pop(), "history.t: expected"),
    (lambda d: d["history"]["ft"].__setitem__(0, "freshest"), "history.ft: 'freshest' is not one of"),
    (lambda d: d.pop("code"), "a fault needs code and message"),
    (lambda d: d.update(robot="a/b"), "robot id must be one key segment"),
    (lambda d: d.update(format="something else"), "not a version 1 nldamp.fault record"),
], ids=["no tau", "ragged q", "short t", "unknown ft", "no code", "a robot with a slash", "not a fault record"])
def test_a_damaged_fault_record_is_refused(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                           capsys: pytest.CaptureFixture[str], change: Callable[[Any], None],
                                           says: str) -> None:
    path = _fault_file(tmp_path, run[1])
    record = json.loads(path.read_bytes())
    change(record)
    path.write_text(json.dumps(record))
    code, err = _plot(capsys, path, tmp_path / "png")
    assert code == 2 and "is damaged" in err and says in err, err


def test_a_fault_record_with_a_flipped_byte_is_refused(tmp_path: Path, run: tuple[list[Message], np.ndarray],
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    path = _fault_file(tmp_path, run[1])
    _flip(path, b"]", b"}")
    code, err = _plot(capsys, path, tmp_path / "png")
    assert code == 2 and "is damaged (its JSON" in err, err
