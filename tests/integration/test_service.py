"""The service: deploy/nldamp.service checked by systemd's own tooling, and the sd_notify protocol
of `nldamp run --until-stopped` against a real AF_UNIX datagram socket standing in for systemd."""

from __future__ import annotations

import contextlib
import json
import logging
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from nldamp.app.build import sim_session
from nldamp.control import PRESETS
from nldamp.runtime.journal import JournalHandler
from nldamp.runtime.notify import LoopNotifier, Notifier
from nldamp.runtime.safety import Fault, FaultCode
from nldamp.sim.scenario import Scenario
from tests.integration._journal import fields
from tests.integration._zenoh import ANY_PORT, REPO, wait_for

UNIT = REPO / "deploy" / "nldamp.service"
analyze = pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="needs systemd-analyze (systemd)")


def _unit_here(tmp_path: Path) -> Path:
    """The unit with ExecStart pointing at this checkout's nldamp (verify checks that it exists)."""
    nldamp = Path(sys.executable).with_name("nldamp")
    unit = tmp_path / "nldamp.service"
    unit.write_text(UNIT.read_text().replace("/opt/nldamp/venv/bin/nldamp", str(nldamp)))
    return unit


@analyze
def test_systemd_analyze_verify_accepts_the_unit_without_a_warning(tmp_path: Path) -> None:
    out = subprocess.run(["systemd-analyze", "verify", str(_unit_here(tmp_path))], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout == "" and out.stderr == "", out.stderr


@analyze
def test_the_units_exposure_is_3_or_lower(tmp_path: Path) -> None:
    out = subprocess.run(["systemd-analyze", "security", "--offline=yes", str(_unit_here(tmp_path))],
                         capture_output=True, text=True)
    level = re.search(r"Overall exposure level for nldamp\.service: ([0-9.]+)", out.stdout)
    assert level, out.stdout + out.stderr
    assert float(level.group(1)) <= 3.0, out.stdout


def _drain(sock: socket.socket, seconds: float) -> list[str]:
    """Every datagram that comes within ``seconds``."""
    got: list[str] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        with contextlib.suppress(TimeoutError):
            got.append(sock.recv(4096).decode())
    return got


def test_the_service_says_ready_pings_the_watchdog_and_says_stopping_on_sigterm(
        notify_socket: tuple[str, socket.socket]) -> None:
    path, sock = notify_socket
    # lockstep: the cycles run as fast as they can, deterministic; the pings are timed by the wall
    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "run", "--backend", "sim", "--until-stopped",
                             "--lockstep", "--ideal", "--json"], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE,
                            text=True, env={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "200000",
                                            "PATH": "/usr/bin:/bin", "HOME": str(Path.home())})
    try:
        got: list[str] = []
        deadline = time.monotonic() + 60
        while not any("READY=1" in m for m in got):  # start-up: imports, the numba cache, enabling
            assert time.monotonic() < deadline and proc.poll() is None, got
            got += _drain(sock, 0.2)
        assert "READY=1" in got[0] and "STATUS=running" in got[0]  # nothing before READY
        pings = [m for m in _drain(sock, 1.0) if m == "WATCHDOG=1"]
        assert len(pings) >= 3  # every half of the 200 ms interval, from the running loop
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        tail = _drain(sock, 0.2)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert any(m.startswith("STOPPING=1") for m in tail), tail
    assert '"cycles"' in out


def test_a_stalled_loop_stops_pinging_the_watchdog(notify_socket: tuple[str, socket.socket]) -> None:
    path, sock = notify_socket
    session = sim_session(Scenario(duration=60.0), PRESETS["nonlinear_damping"], 1000.0, lockstep=False,
                          ideal=True)
    notifier = Notifier(environ={"NOTIFY_SOCKET": path, "WATCHDOG_USEC": "100000"})
    session.loop.observer = LoopNotifier(notifier)
    stop = threading.Event()
    runner = threading.Thread(target=session.run, kwargs={"should_stop": stop.is_set})
    runner.start()
    try:
        wait_for(lambda: session.loop.report.cycles > 100, timeout=30)
        before = _drain(sock, 0.5)
        assert before.count("WATCHDOG=1") >= 3
        session.world.inject.add("hang")  # type: ignore[union-attr]  # the loop's next read never returns …
        _drain(sock, 0.1)  # (a ping sent just before it took hold)
        assert _drain(sock, 0.6) == []  # … and no ping comes
        session.world.inject.discard("hang")  # type: ignore[union-attr]
        assert _drain(sock, 0.5).count("WATCHDOG=1") >= 2  # the loop goes on, and so do the pings
    finally:
        session.world.inject.discard("hang")  # type: ignore[union-attr]
        stop.set()
        runner.join(timeout=30)
        session.close()
        notifier.close()


def test_faults_reach_the_journal_with_their_code_joint_and_values(tmp_path: Path) -> None:
    path = str(tmp_path / "journal")
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    sock.bind(path)
    sock.settimeout(5.0)
    handler = JournalHandler(address=path)
    log = logging.getLogger("nldamp.runtime.safety")
    log.addHandler(handler)
    try:
        Fault(FaultCode.TORQUE_LIMIT, "joint 2 torque saturated\nfor 40 cycles", 1.25, 1250, joint=1,
              values={"tau": [1.0, 2.0, float("nan")]}).log()
        got = fields(sock.recv(65536))
    finally:
        log.removeHandler(handler)
        handler.close()
        sock.close()
    assert got["PRIORITY"] == "3" and got["SYSLOG_IDENTIFIER"] == "nldamp"
    assert "torque saturated\nfor 40 cycles" in got["MESSAGE"]  # the binary-safe form for a newline
    assert got["NLDAMP_FAULT_CODE"] == "torque_limit" and got["NLDAMP_JOINT"] == "1"
    assert json.loads(got["NLDAMP_VALUES"]) == {"tau": [1.0, 2.0, None]}  # plain JSON: NaN as null


@pytest.mark.parametrize("bus", ["can0", "can1"])
def test_the_network_files_bring_up_the_bus_at_the_plans_bit_rate_with_bus_off_restart(bus: str) -> None:
    import configparser

    from nldamp.cli import build_parser

    ini = configparser.ConfigParser(strict=True, interpolation=None)
    ini.optionxform = str  # type: ignore[assignment,method-assign]  # systemd's keys are case-sensitive
    ini.read_string((REPO / "deploy" / f"80-{bus}.network").read_text())
    assert ini["Match"]["Name"] == bus
    rate = ini["CAN"]["BitRate"]
    bits = float(rate[:-1]) * {"K": 1e3, "M": 1e6}[rate[-1]] if rate[-1] in "KM" else float(rate)
    default = build_parser().parse_args(["run"]).bitrate  # what the bus plan assumes
    assert bits == default
    assert ini["CAN"]["RestartSec"].endswith("ms") and int(ini["CAN"]["RestartSec"][:-2]) > 0


def _policies(pid: int) -> dict[str, list[int]]:
    """The process's threads by scheduling policy: fifo or other."""
    out: dict[str, list[int]] = {}
    for task in Path(f"/proc/{pid}/task").iterdir():
        with contextlib.suppress(ProcessLookupError):  # (a thread that just ended)
            policy = os.sched_getscheduler(int(task.name)) & ~os.SCHED_RESET_ON_FORK
            out.setdefault("fifo" if policy == os.SCHED_FIFO else "other", []).append(int(task.name))
    return out


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or LimitRTPRIO (the unit's)")
def test_only_the_control_thread_runs_at_real_time_priority(tmp_path: Path) -> None:
    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "run", "--backend", "sim", "--until-stopped",
                             "--ideal", "--rt", "--zenoh-listen", ANY_PORT], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        policies: dict[str, list[int]] = {}
        deadline = time.monotonic() + 60
        while "fifo" not in policies:  # once the loop runs: its thread has asked for SCHED_FIFO
            assert time.monotonic() < deadline and proc.poll() is None, "the loop never asked for SCHED_FIFO"
            time.sleep(0.2)
            policies = _policies(proc.pid)
        time.sleep(1.0)  # threads started after it (RESET_ON_FORK: they must not inherit it)
        policies = _policies(proc.pid)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert policies["fifo"] == [proc.pid]  # the main (control) thread alone …
    assert len(policies["other"]) >= 3  # … not Zenoh's runtime threads, nor the rest


@pytest.mark.skipif(os.geteuid() != 0, reason="SCHED_FIFO needs root or LimitRTPRIO (the unit's)")
def test_only_the_simulators_tick_thread_runs_at_real_time_priority() -> None:
    """`nldamp sim --realtime --rt`: the tick thread at SCHED_FIFO once it runs (the imports and the start-up at
    normal priority: bench/zenoh_realtime.py), the main thread and Zenoh's at normal priority."""
    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "sim", "--realtime", "--rt", "--listen", ANY_PORT],
                            cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and "ready" in proc.stdout.readline()
        policies: dict[str, list[int]] = {}
        deadline = time.monotonic() + 60
        while "fifo" not in policies:
            assert time.monotonic() < deadline and proc.poll() is None, "the tick thread never asked for SCHED_FIFO"
            time.sleep(0.2)
            policies = _policies(proc.pid)
        proc.send_signal(signal.SIGTERM)
        proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert len(policies["fifo"]) == 1 and policies["fifo"] != [proc.pid]  # one thread, not the main one …
    assert proc.pid in policies["other"] and len(policies["other"]) >= 3  # … nor Zenoh's
