"""Every fault's record — code, time, joint, values and the last cycles of the ring buffer — kept where it outlives
the process: the journal (a socket bound like journald's), a file in the state directory, ``…/fault`` for the
monitors, a later one too. Real runs: the fault is the loop's, never one built for the test, except where the
journal's handling of a record too big for a datagram is the point."""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from nldamp.app.build import sim_session
from nldamp.app.service import serve
from nldamp.app.spec import BackendSpec, LoopSpec, RunSpec, TaskSpec, TelemetrySpec
from nldamp.cli import main
from nldamp.control import PRESETS
from nldamp.hal.zenoh.session import open_session
from nldamp.remote.commands import command_key
from nldamp.remote.recording import read_recording
from nldamp.runtime.faultlog import FaultArchive, FaultFollower, state_directory
from nldamp.runtime.journal import JournalHandler
from nldamp.runtime.record import from_columns
from nldamp.runtime.safety import Fault, FaultCode
from nldamp.sim.scenario import Scenario
from tests.integration._journal import Journal
from tests.integration._zenoh import ANY_PORT, REPO, listening_ports, own_endpoint, wait_for


def _same_rows(got: np.ndarray, want: np.ndarray) -> None:
    assert got.dtype == want.dtype and got.shape == want.shape and want.shape[0] > 0
    for name in want.dtype.names or ():
        np.testing.assert_array_equal(got[name], want[name], err_msg=name)  # NaN where NaN


def _monitor(ep: str, *extra: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "monitor", "--connect", ep, "--plain", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    assert proc.stdout is not None
    line = proc.stdout.readline()  # (it waits for the service's endpoint to answer)
    assert "ready" in line, line + (proc.stderr.read() if proc.stderr else "")
    return proc


def _summary_until(proc: subprocess.Popen[str], cond: Callable[[dict[str, Any]], bool]) -> dict[str, Any]:
    """The monitor's summaries (one a second) until one meets ``cond`` (a bound of 60 s on a hang)."""
    assert proc.stdout is not None
    end = time.monotonic() + 60
    while time.monotonic() < end:
        line = proc.stdout.readline()
        assert line, f"the monitor ended: {proc.stderr.read() if proc.stderr else ''}"
        summary: dict[str, Any] = json.loads(line)
        if cond(summary):
            return summary
    raise AssertionError("not reached")


def _disable(ep: str) -> None:
    """The `disable` command, as an operator sends it: the loop's own safe stop, a COMMAND fault."""
    z = open_session(connect=ep)
    try:
        for _ in range(100):  # until the queryable's route reaches this session
            replies = list(z.get(command_key("arm"), payload=b'{"command": "disable"}', timeout=0.5))
            if replies and replies[0].ok is not None:
                assert json.loads(replies[0].ok.payload.to_bytes()) == {"ok": True}
                return
            time.sleep(0.1)
        raise AssertionError("no reply to disable")
    finally:
        z.close()  # type: ignore[no-untyped-call]


def _watch(before: set[int], tmp_path: Path, journal: Journal, seen: dict[str, Any], done: threading.Event) -> None:
    """The operator's side, while the service runs in the main thread (listening on a port it was given by the
    kernel, found as the one this process listens on since ``before``): a monitor recording from the start, the
    fault commanded, the journal and the state directory read, a monitor that connects after the fault; then
    SIGTERM, until the service has stopped (it may not have installed its handler yet)."""
    try:
        ep = own_endpoint(before)
        early = _monitor(ep, "--record", str(tmp_path / "early.mcap"), "--wait", "60")
        try:
            _summary_until(early, lambda s: s.get("arm", {}).get("samples", 0) > 0)
            _disable(ep)
            seen["journal"] = journal.find("NLDAMP_FAULT_CODE", "command")
            wait_for(lambda: any((tmp_path / "state" / "faults").glob("*.json")), timeout=20)
            _summary_until(early, lambda s: s["arm"]["faults"] == ["command"])
            late = subprocess.run([sys.executable, "-m", "nldamp.cli", "monitor", "--connect", ep, "--plain",
                                   "--record", str(tmp_path / "late.mcap"), "--duration", "2"],
                                  capture_output=True, text=True, cwd=REPO, timeout=60)
            seen["late"] = (late.returncode, late.stdout, late.stderr)
        finally:
            early.send_signal(signal.SIGTERM)
            out, err = early.communicate(timeout=30)
            seen["early"] = (early.returncode, out, err)
    except BaseException as exc:
        seen["error"] = exc
    finally:
        while not done.wait(0.2):
            os.kill(os.getpid(), signal.SIGTERM)


def test_a_fault_of_a_running_service_reaches_the_journal_its_state_file_and_every_monitor(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("STATE_DIRECTORY", str(tmp_path / "state"))  # what systemd's StateDirectory= sets
    journal = Journal(tmp_path / "journal")
    handler = JournalHandler(address=journal.path)
    logging.getLogger().addHandler(handler)
    before = listening_ports(os.getpid())
    spec = RunSpec(backend=BackendSpec(ideal=True), task=TaskSpec(until_stopped=True), loop=LoopSpec(lockstep=True),
                   telemetry=TelemetrySpec(enabled=True, listen=ANY_PORT, every=10))
    seen: dict[str, Any] = {}
    done = threading.Event()
    previous = signal.signal(signal.SIGTERM, lambda *_: None)  # one that comes after the service: harmless
    watcher = threading.Thread(target=_watch, args=(before, tmp_path, journal, seen, done))
    watcher.start()
    try:
        outcome = serve(spec)
    finally:
        done.set()
        watcher.join(timeout=120)
        signal.signal(signal.SIGTERM, previous)
        logging.getLogger().removeHandler(handler)
        handler.close()
        journal.close()
    assert "error" not in seen, seen.get("error")
    fault = outcome.report.faults[-1]
    assert [f.code for f in outcome.report.faults] == [FaultCode.COMMAND] and fault.history is not None
    want = fault.history  # the loop's ring buffer when it raised the fault
    # the journal: structured fields, and the cycles
    got = seen["journal"]
    assert got["NLDAMP_FAULT_CYCLE"] == str(fault.cycle) and float(got["NLDAMP_FAULT_T"]) == fault.t
    assert got["PRIORITY"] == "3" and "disable commanded" in got["MESSAGE"]
    _same_rows(from_columns(json.loads(got["NLDAMP_HISTORY"])), want)
    # the state directory: one file, which plot reads
    assert len(outcome.fault_files) == 1 and outcome.fault_files[0].parent == tmp_path / "state" / "faults"
    kept = read_recording(outcome.fault_files[0])
    assert kept.robots["arm"].faults[0]["cycle"] == fault.cycle
    np.testing.assert_array_equal(kept.robots["arm"].arrays["tau"], want["tau"])
    # the monitors: the one there at the fault, and the one that came after it
    for name in ("early", "late"):
        code, out, err = seen[name]
        assert code == 0, err
        assert json.loads(out.splitlines()[-1])["robots"]["arm"]["faults"] == ["command"], name
        faults = read_recording(tmp_path / f"{name}.mcap").robots["arm"].faults
        assert len(faults) == 1 and faults[0]["code"] == "command" and faults[0]["cycle"] == fault.cycle, name
        _same_rows(from_columns(faults[0]["history"]), want)


def test_a_record_too_big_for_a_datagram_goes_to_the_journal_in_a_sealed_memfd(tmp_path: Path) -> None:
    session = sim_session(Scenario(duration=2.1), PRESETS["nonlinear_damping"], 1000.0, ideal=True)
    rows: list[np.void] = []
    session.loop.observer = lambda row: rows.append(row.copy())
    session.run()
    history = np.array(rows[-2048:])  # a ring buffer of 2048 cycles: 1.3 MB of JSON, above a datagram's 208 kB
    journal = Journal(tmp_path / "journal")
    handler = JournalHandler(address=journal.path)
    log = logging.getLogger("nldamp.runtime.safety")
    log.addHandler(handler)
    try:
        Fault(FaultCode.TORQUE_LIMIT, "joint 2 torque saturated", 2.1, 2100, joint=1, history=history).log()
        got = journal.find("NLDAMP_FAULT_CODE", "torque_limit")
    finally:
        log.removeHandler(handler)
        handler.close()
        journal.close()
    assert journal.memfds == 1 and handler.dropped == 0
    assert got["NLDAMP_JOINT"] == "1" and got["NLDAMP_FAULT_CYCLE"] == "2100"
    _same_rows(from_columns(json.loads(got["NLDAMP_HISTORY"])), history)


def test_the_fault_of_a_loop_that_aborts_after_its_last_cycle_is_kept_too(tmp_path: Path) -> None:
    session = sim_session(Scenario(duration=0.3), PRESETS["nonlinear_damping"], 1000.0, ideal=True)
    archive = FaultArchive(tmp_path / "faults", "arm")
    follower = FaultFollower(session.loop.report.faults, archive.keep, "test-faults")

    def observe(row: np.void) -> None:
        follower(row)
        if row["cycle"] == 50:
            raise RuntimeError("a bug in an observer")

    session.loop.observer = observe
    with pytest.raises(RuntimeError, match="a bug"):
        session.run()
    follower.close()  # as the service does on its way out
    assert [p.name.split("-")[2] for p in archive.written] == ["internal"]
    fault = session.loop.report.faults[-1]
    kept = read_recording(archive.written[0]).robots["arm"]
    assert kept.faults[0]["message"] == fault.message and kept.cycle[-1] == 50  # up to the cycle that raised


def test_a_state_directory_that_cannot_be_written_is_refused_before_anything_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    (tmp_path / "a_file").write_text("")
    assert main(["run", "--lockstep", "--ideal", "--state-dir", str(tmp_path / "a_file")]) == 2
    out, err = capsys.readouterr()
    assert f"fault records cannot be kept in '{tmp_path / 'a_file' / 'faults'}'" in err and out == ""


def test_the_state_directory_is_systemds_under_the_unit_else_the_users() -> None:
    unit = (REPO / "deploy" / "nldamp.service").read_text()
    assert "StateDirectory=nldamp\n" in unit  # systemd makes /var/lib/nldamp and says so in $STATE_DIRECTORY
    assert state_directory({"STATE_DIRECTORY": "/var/lib/nldamp"}) == Path("/var/lib/nldamp")
    assert state_directory({"STATE_DIRECTORY": "/var/lib/nldamp:/var/lib/other"}) == Path("/var/lib/nldamp")
    assert state_directory({"XDG_STATE_HOME": "/home/op/.state"}) == Path("/home/op/.state/nldamp")
    assert state_directory({}) == Path.home() / ".local" / "state" / "nldamp"
