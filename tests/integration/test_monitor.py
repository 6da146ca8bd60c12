"""`nldamp monitor` and `nldamp plot` on real Zenoh sessions (loopback only): the live view of many
robots through a router, MCAP recordings that survive the monitor being killed and read back, the
plots of a recording."""

from __future__ import annotations

import json
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from nldamp.app.build import sim_session
from nldamp.control import PRESETS
from nldamp.errors import ConfigError
from nldamp.hal.zenoh.session import open_session
from nldamp.remote.monitor import Monitor
from nldamp.remote.recording import read_recording
from nldamp.remote.telemetry import TelemetryPublisher, decode_telemetry, encode_telemetry, fault_key
from nldamp.runtime.safety import Fault, FaultCode, SafetyLimits
from nldamp.sim.scenario import Scenario
from tests.integration._zenoh import REPO, bound, listen_session


@pytest.fixture(scope="module")
def rows() -> list[np.void]:
    """The telemetry rows of a lockstep run of the paper scenario (0.3 s, 1 kHz)."""
    got: list[np.void] = []
    session = sim_session(Scenario(duration=0.3), PRESETS["nonlinear_damping"], 1000.0, ideal=True)
    session.loop.observer = lambda row: got.append(row.copy())
    session.run()
    return got


def _monitor(ep: str, *extra: str) -> subprocess.Popen[str]:
    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "monitor", "--connect", ep, "--plain", *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO)
    assert proc.stdout is not None
    assert "ready" in proc.stdout.readline()
    return proc


def _publish_until_seen(proc: subprocess.Popen[str], pub: TelemetryPublisher, rows: list[np.void]) -> int:
    """Publish the rows (again and again) until the monitor's summary shows samples; how many went out."""
    assert proc.stdout is not None
    sent = 0
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline:
        for row in rows:
            pub(row)
            sent += 1
            time.sleep(0.0005)
        line = proc.stdout.readline()  # one summary per second
        if json.loads(line).get("arm", {}).get("samples", 0) > 0:
            return sent
    raise AssertionError("the monitor never saw a sample")


@pytest.fixture
def publisher() -> Iterator[tuple[str, zenoh.Session]]:
    z, ep = listen_session()
    yield ep, z
    z.close()  # type: ignore[no-untyped-call]


def test_a_recording_survives_the_monitor_being_killed_and_reads_back(
        tmp_path: Path, rows: list[np.void], publisher: tuple[str, zenoh.Session]) -> None:
    ep, z = publisher
    path = tmp_path / "killed.mcap"
    proc = _monitor(ep, "--record", str(path))
    pub = TelemetryPublisher(z, "arm")
    try:
        _publish_until_seen(proc, pub, rows)
        last = rows[-1].copy()
        last["cycle"] = 999_999
        pub(last)  # one more sample, then silence: the monitor's periodic flush writes it
        time.sleep(1.0)
    finally:
        proc.kill()
        proc.wait(timeout=10)
        pub.close()
    rec = read_recording(path)
    assert not rec.complete  # no footer: the monitor never got to close it
    arm = rec.robots["arm"]
    assert arm.cycle[-1] == 999_999
    # what was recorded is what was published: the same cycle's values, NaN kept as NaN
    by_cycle = {int(r["cycle"]): decode_telemetry(encode_telemetry(r)) for r in rows}
    i = len(arm.cycle) // 2
    sent = by_cycle[int(arm.cycle[i])]
    assert arm.t[i] == sent["t"]
    for name in ("q", "f_meas", "f_ref", "rho", "tau"):
        np.testing.assert_array_equal(arm.arrays[name][i], sent[name])


def test_a_closed_recording_is_complete_with_its_faults_and_plots(
        tmp_path: Path, rows: list[np.void], publisher: tuple[str, zenoh.Session]) -> None:
    ep, z = publisher
    path = tmp_path / "clean.mcap"
    proc = _monitor(ep, "--record", str(path))
    faults: list[Fault] = []
    pub = TelemetryPublisher(z, "arm", faults=faults)
    try:
        _publish_until_seen(proc, pub, rows)
        faults.append(Fault(FaultCode.FORCE_LIMIT, "contact force 160 N above the limit 150 N", 0.2, 200,
                            values={"wrench": [160.0, 0.0, 0.0]}))
        pub(rows[-1])  # the next cycle publishes the fault, whatever the decimation
        time.sleep(0.5)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
        pub.close()
    assert proc.returncode == 0, err
    summary = json.loads(out.splitlines()[-1])
    assert summary["robots"]["arm"]["faults"] == ["force_limit"]
    rec = read_recording(path)
    assert rec.complete
    arm = rec.robots["arm"]
    assert summary["recorded"] == arm.t.size + len(arm.faults)
    assert arm.faults[0]["code"] == "force_limit" and arm.faults[0]["values"]["wrench"] == [160.0, 0.0, 0.0]
    plot = subprocess.run([sys.executable, "-m", "nldamp.cli", "plot", str(path), "--out", str(tmp_path / "png")],
                          capture_output=True, text=True, cwd=REPO)
    assert plot.returncode == 0, plot.stderr
    png = tmp_path / "png" / "arm.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_file_that_is_not_a_recording_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap file at all")
    with pytest.raises(ConfigError, match="not a readable MCAP"):
        read_recording(bad)
    with pytest.raises(ConfigError, match="no recording"):
        read_recording(tmp_path / "missing.mcap")
    plot = subprocess.run([sys.executable, "-m", "nldamp.cli", "plot", str(bad)], capture_output=True, text=True,
                          cwd=REPO)
    assert plot.returncode == 2 and "not a readable MCAP" in plot.stderr


def _config(mode: str, **endpoints: str) -> zenoh.Config:
    cfg = {"mode": mode, "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
           **{k: {"endpoints": [v]} for k, v in endpoints.items()}}
    if "listen" not in endpoints:
        cfg["listen"] = {"endpoints": []}
    return zenoh.Config.from_json5(json.dumps(cfg))


def test_one_monitor_sees_many_robots_through_a_router(rows: list[np.void]) -> None:
    router, ep = bound(lambda listen: zenoh.open(_config("router", listen=listen)))
    robots = {name: zenoh.open(_config("client", connect=ep)) for name in ("left", "right")}
    watcher = zenoh.open(_config("client", connect=ep))
    monitor = Monitor(watcher)
    pubs = {name: TelemetryPublisher(z, name, decimation=2) for name, z in robots.items()}
    try:
        deadline = time.monotonic() + 20
        while set(monitor.summary()) != {"left", "right"}:
            assert time.monotonic() < deadline, monitor.summary()
            for row in rows[:20]:
                for pub in pubs.values():
                    pub(row)
            time.sleep(0.05)
        from rich.console import Console

        console = Console(record=True, width=250)
        console.print(monitor.table())
        text = console.export_text()
        for name, view in monitor.summary().items():
            assert view["samples"] > 0 and view["state"] == "running"
            line = next(ln for ln in text.splitlines() if name in ln)
            assert "running" in line and "fresh" in line  # its state and F/T status, on its own row
    finally:
        monitor.close()
        for pub in pubs.values():
            pub.close()
        for z in (watcher, *robots.values(), router):
            z.close()  # type: ignore[no-untyped-call]


def test_a_fault_before_any_telemetry_does_not_blind_the_monitor(rows: list[np.void],
                                                                 publisher: tuple[str, zenoh.Session]) -> None:
    ep, z = publisher
    watcher = open_session(connect=ep)
    monitor = Monitor(watcher)
    faults: list[Fault] = []
    pub = TelemetryPublisher(z, "arm", decimation=10, faults=faults)
    try:
        faults += [Fault(FaultCode.JOINT_STALE, "joint state is 4.0 ms old", 0.01, 10),
                   Fault(FaultCode.COMMAND, "disable [commanded]", 0.02, 20)]  # markup-like text too
        pub(rows[0])  # the next cycle publishes them
        deadline = time.monotonic() + 20
        while len(monitor.summary().get("arm", {}).get("faults", [])) < 2:  # the faults alone first: put again
            assert time.monotonic() < deadline  # (as the publisher did) until the route exists
            for f in faults:
                z.put(fault_key("arm"), f.record_json)
            time.sleep(0.05)
        assert monitor.summary()["arm"]["samples"] == 0
        assert monitor.summary()["arm"]["faults"] == ["joint_stale", "command"]  # each once, however often it came
        while monitor.summary()["arm"]["samples"] < 5:  # then the telemetry: counted, not lost
            assert time.monotonic() < deadline, monitor.summary()
            for row in rows[:50]:
                pub(row)
            time.sleep(0.05)
        from rich.console import Console

        console = Console(record=True, width=250)
        console.print(monitor.table())
        assert "disable [commanded]" in console.export_text()
    finally:
        monitor.close()
        pub.close()
        watcher.close()  # type: ignore[no-untyped-call]


def test_a_monitor_that_connects_after_a_fault_is_told_the_latched_one(publisher: tuple[str, zenoh.Session]) -> None:
    ep, z = publisher
    session = sim_session(Scenario(duration=0.3), PRESETS["nonlinear_damping"], 1000.0, ideal=True,
                          limits=SafetyLimits.make(3, max_force=30.0, overshoot_margin=0.0))  # trips at the 58 N impact
    rows: list[np.void] = []
    session.loop.observer = lambda row: rows.append(row.copy())
    session.run()
    (fault,) = session.loop.report.faults
    stopped = rows[-1]
    assert stopped["state"] == "stopping"  # (the safe stop takes up to 1 s; latched from its first cycle)
    faults: list[Fault] = []
    pub = TelemetryPublisher(z, "arm", decimation=1_000_000, faults=faults)  # (no telemetry: the fault alone)
    watcher = open_session(connect=ep)
    try:
        faults.append(fault)
        pub(stopped)  # published to nobody; latched
        monitor = Monitor(watcher)  # comes later, and asks
        deadline = time.monotonic() + 20
        while monitor.summary().get("arm", {}).get("faults") != ["force_limit"]:
            assert time.monotonic() < deadline, monitor.summary()
            time.sleep(0.02)
        monitor.close()
        assert fault.history is not None  # the whole record came, the cycles before the fault too
        assert monitor.robots["arm"].faults[0]["history"]["cycle"] == fault.history["cycle"].tolist()
        replies = list(watcher.get(fault_key("arm"), timeout=5.0))
        assert len(replies) == 1 and json.loads(replies[0].ok.payload.to_bytes())["cycle"] == fault.cycle
        pub(rows[0])  # as after a reset: running again, nothing latched
        assert list(watcher.get(fault_key("arm"), timeout=5.0)) == []
    finally:
        pub.close()
        watcher.close()  # type: ignore[no-untyped-call]


def test_a_monitor_pointed_at_a_dead_endpoint_exits_2_and_says_so(tmp_path: Path) -> None:
    held = socket.socket()  # bound, never listening: nothing answers there, and nobody else can take the port
    held.bind(("127.0.0.1", 0))
    ep = f"tcp/127.0.0.1:{held.getsockname()[1]}"
    with held:
        got = subprocess.run([sys.executable, "-m", "nldamp.cli", "monitor", "--connect", ep, "--plain", "--wait",
                              "0.5", "--duration", "2", "--record", str(tmp_path / "none.mcap")],
                             capture_output=True, text=True, cwd=REPO, timeout=60)
    assert got.returncode == 2 and f"nothing answers at {ep} after 0.5 s" in got.stderr, got.stderr
    assert not (tmp_path / "none.mcap").exists()  # no file made for a view that never was
