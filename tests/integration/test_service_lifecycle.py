"""The run's lifecycle (docs/service.md, what ends a run): a service's resident size stays flat; SIGTERM leaves at
once; a device or peer lost ends the run (exit 1) as soon as the drives are disabled, while every other fault stays
latched until a reset — and a fault a reset has cleared is no exit 1. The safe state and each backend's close are
observed on the other side: the simulator sees DISABLE, the CAN drives quick stop or disable voltage, then SYNC and
NMT reset communication (python-can's virtual bus, in-process).

Every wait is on a condition (READY=1 on the notify socket, a telemetry state, the process's CPU time); a timeout
only bounds a hang."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest
import zenoh

from nldamp.app.build import sim_session
from nldamp.app.devices import CanDevices
from nldamp.app.service import RunOutcome, serve
from nldamp.cli import build_parser
from nldamp.cli.run import run_spec
from nldamp.control import PRESETS
from nldamp.hal.can.cia402 import Command
from nldamp.hal.zenoh.session import open_session
from nldamp.hal.zenoh.wire import Op, State, Step
from nldamp.remote.commands import command_key
from nldamp.remote.telemetry import decode_telemetry, telemetry_key
from nldamp.sim.scenario import Scenario
from nldamp.sim.world import SimWorld
from nldamp.sim.zenoh_sim import ZenohSim
from tests.integration._can import assert_closed
from tests.integration._zenoh import (
    ANY_PORT,
    REPO,
    listen_session,
    listening_ports,
    make_world,
    own_endpoint,
    process_endpoint,
    sim_process,
    wait_for,
)


def _wait_ready(sock: socket.socket, alive: Callable[[], bool], timeout: float = 120.0) -> None:
    """Until READY=1 (the loop's first running cycle: backends open, drives enabled)."""
    end = time.monotonic() + timeout
    while True:
        assert time.monotonic() < end and alive(), "no READY=1"
        with contextlib.suppress(TimeoutError):
            if "READY=1" in sock.recv(4096).decode():
                return


def _nldamp(*args: str, notify_path: str) -> subprocess.Popen[str]:
    return subprocess.Popen([sys.executable, "-m", "nldamp.cli", *args], cwd=REPO, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, env={**os.environ, "NOTIFY_SOCKET": notify_path})


# ============================================================================================
# memory: a service runs for months


def _rss(pid: int) -> int:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


def _cpu(pid: int) -> float:
    """The process's CPU time (user + system) [s]."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


WORK = 3.0  #: CPU seconds of the lockstep loop per window (≈ 7000 cycles here)
SLACK = 256 * 1024  #: what a bounded process may still move by in a window (allocator arenas, pages)


def _flat(pids: list[int], work_pid: int, alive: Callable[[], bool]) -> list[list[int]]:
    """VmRSS of each of ``pids`` at READY and after each of two windows of WORK CPU seconds of ``work_pid``."""
    marks = [[_rss(p) for p in pids]]
    for _ in range(2):
        target = _cpu(work_pid) + WORK
        end = time.monotonic() + 120  # a bound on a hang
        while _cpu(work_pid) < target:
            assert alive() and time.monotonic() < end
            time.sleep(0.05)
        marks.append([_rss(p) for p in pids])
    return marks


@pytest.mark.parametrize("backend", ["sim", "zenoh"])
def test_a_service_run_keeps_its_resident_size_flat(notify_socket: tuple[str, socket.socket], backend: str) -> None:
    """The measure: VmRSS growth over two windows of equal *work* — CPU time of the process, which a lockstep loop
    turns into cycles at one rate whatever the machine's load (wall time would not) — one after the other, after
    READY. Memory that grows with the cycles grows as much in the second window as in the first; bounded memory
    may settle in the first, not in the second: the second may grow by at most a quarter of the first, or SLACK.
    The traces this replaced grew 10 MB per window (the plant's) and 1.5 MB (the measured force's, alone), well
    above both bounds; now the first window moves by 64 kB at most and the second by nothing. Over Zenoh (the
    measured force's trace grew 110 kB/s at 500 Hz) the controller and the simulator process are both measured."""
    path, sock = notify_socket
    sim = None
    if backend == "zenoh":
        sim, ep = sim_process()
        proc = _nldamp("run", "--backend", "zenoh", "--connect", ep, "--until-stopped", "--lockstep", "--ideal",
                       "--json", notify_path=path)
    else:
        proc = _nldamp("run", "--until-stopped", "--lockstep", "--json", notify_path=path)
    try:
        _wait_ready(sock, lambda: proc.poll() is None)
        pids = [proc.pid] + ([sim.pid] if sim else [])
        marks = _flat(pids, proc.pid, lambda: proc.poll() is None and (sim is None or sim.poll() is None))
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        if sim is not None:
            sim.kill()
            sim.communicate()
    assert proc.returncode == 0, err
    for i, who in enumerate(["controller", "simulator"][:len(marks[0])]):
        first, second = marks[1][i] - marks[0][i], marks[2][i] - marks[1][i]
        assert second <= max(SLACK, first / 4), \
            f"{who}: VmRSS {[m[i] / 1e6 for m in marks]} MB: {second / 1e6:.2f} MB per window"
    assert json.loads(out)["metrics"]["contact_time_s"] is not None  # the metrics, measured without a trace


# ============================================================================================
# SIGTERM leaves at once


def test_a_run_stopped_early_does_not_simulate_the_rest_of_its_duration() -> None:
    """SIGTERM to `nldamp run --duration 600` (the sim backend): the plant is not advanced through the other
    599 s before the process can leave (it was: 13.8 s of simulation with nobody at the controls)."""
    session = sim_session(Scenario(duration=600.0), PRESETS["nonlinear_damping"], 1000.0, ideal=True)
    metrics = session.run(should_stop=lambda: session.loop.report.cycles >= 300)  # what SIGTERM does
    session.close()
    assert session.loop.report.cycles == 300
    assert session.world is not None
    assert session.world.t == pytest.approx(session.loop.t_active + 0.3, abs=1e-9)
    assert metrics.contact_time_s is not None  # the metrics of what ran


class _Recording(ZenohSim):
    """The lockstep simulator, keeping each request's op."""

    def __init__(self, world: SimWorld, session: object) -> None:
        self.ops: list[Op] = []
        super().__init__(world, session)  # type: ignore[arg-type]

    def apply(self, step: Step) -> State:
        self.ops.append(step.op)
        return super().apply(step)


def test_sigterm_leaves_at_once_and_the_simulator_sees_disable(notify_socket: tuple[str, socket.socket]) -> None:
    path, sock = notify_socket
    z, ep = listen_session()
    sim = _Recording(make_world(), z)
    proc = _nldamp("run", "--backend", "zenoh", "--connect", ep, "--lockstep", "--ideal", "--until-stopped",
                   "--json", notify_path=path)
    try:
        _wait_ready(sock, lambda: proc.poll() is None)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
        sim.close()
        z.close()  # type: ignore[no-untyped-call]
    assert proc.returncode == 0, err
    assert Op.ENABLE in sim.ops and sim.ops[-1] is Op.DISABLE, sim.ops[-5:]  # the last word: brakes on
    assert json.loads(out)["faults"] == []


# ============================================================================================
# a device or peer lost ends the run; every other fault waits for a reset


def test_a_killed_simulator_ends_the_run_within_a_few_periods_with_exit_1(
        notify_socket: tuple[str, socket.socket]) -> None:
    """The simulator's `kill -9` in a real-time run of 30 s: PEER_LOST, and the run ends at once (it went on,
    with no device, for the rest of its duration: 42.6 s)."""
    path, sock = notify_socket
    simulator, ep = sim_process("--realtime", "--rate", "500")
    proc = _nldamp("run", "--backend", "zenoh", "--connect", ep, "--rate", "500", "--ideal", "--duration", "30",
                   "--json", notify_path=path)
    try:
        _wait_ready(sock, lambda: proc.poll() is None)
        simulator.kill()
        simulator.wait(timeout=10)
        out, err = proc.communicate(timeout=90)  # a bound on a hang
    finally:
        proc.kill()
        simulator.kill()
    assert proc.returncode == 1, err
    report = json.loads(out)
    lost = [f for f in report["faults"] if f["code"] == "peer_lost"]
    assert len(lost) == 1, report["faults"]
    assert report["cycles"] - lost[0]["cycle"] <= 3  # within a few periods of the latch
    assert "the run ends" in err


@contextlib.contextmanager
def _telemetry(ep: str) -> Iterator[tuple[zenoh.Session, list[str]]]:
    """A client of the run's Zenoh endpoint, and the loop state of every telemetry sample it publishes."""
    client = open_session(connect=ep)
    states: list[str] = []
    sub = client.declare_subscriber(telemetry_key("arm"),
                                    lambda s: states.append(decode_telemetry(s.payload.to_bytes())["state"]))
    try:
        yield client, states
    finally:
        sub.undeclare()  # type: ignore[no-untyped-call]
        client.close()  # type: ignore[no-untyped-call]


def _ask(client: zenoh.Session, msg: dict[str, object]) -> None:
    for _ in range(50):  # until the queryable's route reaches the client
        replies = list(client.get(command_key("arm"), payload=json.dumps(msg).encode(), timeout=0.5))
        if replies and replies[0].ok is not None:
            assert json.loads(replies[0].ok.payload.to_bytes()) == {"ok": True}
            return
        time.sleep(0.1)
    raise AssertionError("no reply")


@pytest.mark.parametrize(("enable", "code"), [(True, 0), (False, 1)])
def test_sigterm_after_a_disable_and_enable_exits_0(notify_socket: tuple[str, socket.socket], enable: bool,
                                                    code: int) -> None:
    """The fault a disable latched, an enable (a reset) cleared: the run ends with none latched, exit 0 (it exited
    1); without the enable the fault is latched still: exit 1."""
    path, sock = notify_socket
    proc = _nldamp("run", "--until-stopped", "--lockstep", "--ideal", "--zenoh-listen", ANY_PORT, "--json",
                   notify_path=path)
    try:
        _wait_ready(sock, lambda: proc.poll() is None)
        ep = process_endpoint(proc)
        with _telemetry(ep) as (client, states):
            wait_for(lambda: "running" in states, timeout=30)
            _ask(client, {"command": "disable"})
            wait_for(lambda: states[-1] == "stopped", timeout=30)
            if enable:
                _ask(client, {"command": "enable"})
                wait_for(lambda: states[-1] == "running", timeout=30)
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=60)
    finally:
        proc.kill()
    assert proc.returncode == code, err
    # recorded all the same (a request sent while the route forms may be served twice: two disables)
    assert {f["code"] for f in json.loads(out)["faults"]} == {"command"}


# ============================================================================================
# the CAN backend in-process: what the drives see at the end


def _frames(monitor: can.BusABC) -> list[can.Message]:
    got = []
    while (msg := monitor.recv(0.0)) is not None:
        got.append(msg)
    return got


@contextlib.contextmanager
def _can_service(notify_socket: tuple[str, socket.socket], monkeypatch: pytest.MonkeyPatch, *extra: str) -> Iterator[
        tuple[CanDevices, can.BusABC, Callable[[Callable[[], None], float], RunOutcome]]]:
    """`nldamp run --backend can --until-stopped` against the simulated devices served from a thread (as `nldamp
    can-sim`), lockstep at 500 Hz on a virtual bus; a monitor on the bus sees every frame. The third is
    ``run(action, grace)``: serve() here, ``action`` in a thread, which then sends SIGTERM unless serve() has
    returned within ``grace`` seconds (0: at once; else a bound on a run that does not end by itself)."""
    ch = uuid.uuid4().hex[:15]  # a channel name is at most 15 characters (can.channels)
    spec = run_spec(build_parser().parse_args(["run", "--backend", "can", "--interface", "virtual", "--channel", ch,
                                               "--rate", "500", "--lockstep", "--ideal", "--until-stopped", *extra]))
    devices = CanDevices.open(spec, 1 / 500)
    monitor = can.Bus(interface="virtual", channel=ch)
    stop = threading.Event()
    thread = threading.Thread(target=devices.serve, args=(stop, None, lambda: None), daemon=True)
    thread.start()
    notify_path, sock = notify_socket
    monkeypatch.setenv("NOTIFY_SOCKET", notify_path)
    previous = signal.signal(signal.SIGTERM, lambda *_: None)  # a SIGTERM after serve() returns: not pytest's end

    def run(action: Callable[[], None], grace: float) -> RunOutcome:
        done = threading.Event()
        errors: list[BaseException] = []

        def helper() -> None:
            try:
                _wait_ready(sock, lambda: not done.is_set())
                action()
            except BaseException as exc:  # reported by the test's thread
                errors.append(exc)
            finally:
                if not done.wait(grace):
                    os.kill(os.getpid(), signal.SIGTERM)

        thread = threading.Thread(target=helper, daemon=True)
        thread.start()
        try:
            outcome = serve(spec)
        finally:
            done.set()
            thread.join(timeout=30)
        if errors:
            raise errors[0]
        return outcome

    try:
        yield devices, monitor, run
    finally:
        signal.signal(signal.SIGTERM, previous)
        stop.set()
        thread.join(timeout=10)
        monitor.shutdown()


def test_a_lost_drive_ends_the_run_after_quick_stop_then_nmt_reset(notify_socket: tuple[str, socket.socket],
                                                                   monkeypatch: pytest.MonkeyPatch) -> None:
    """A drive's heartbeat stops (a drive gone): no reset can bring it back, the service run ends (systemd starts a
    new one, which sets the drives up again) — it cycled on, latched, with nobody able to clear it."""
    with _can_service(notify_socket, monkeypatch) as (devices, monitor, run):
        outcome = run(lambda: devices.peers[0].inject("heartbeat_stop", node=3), 30.0)
        frames = _frames(monitor)
    assert outcome.fault is not None and outcome.fault.values["kind"] == "heartbeat_lost", outcome.fault
    assert outcome.report.cycles - outcome.fault.cycle <= 3  # within a few periods of the latch
    assert_closed(frames, Command.QUICK_STOP)  # the latch's quick stop stays: no disable voltage after it


def test_a_drive_fault_latches_the_service_until_a_reset_then_sigterm_disables(
        notify_socket: tuple[str, socket.socket], monkeypatch: pytest.MonkeyPatch) -> None:
    """An EMCY: the service stays up with the arm stopped until a reset over Zenoh, then runs on; SIGTERM: disable
    voltage, SYNC, NMT reset communication, and no fault latched (exit 0)."""
    before = listening_ports(os.getpid())
    with _can_service(notify_socket, monkeypatch, "--zenoh-listen", ANY_PORT) as (devices, monitor, run):
        def fault_then_reset() -> None:
            with _telemetry(own_endpoint(before)) as (client, states):
                wait_for(lambda: "running" in states, timeout=30)
                devices.peers[0].inject("emcy", node=2)
                wait_for(lambda: "stopped" in states, timeout=30)
                n = len(states)
                wait_for(lambda: len(states) > n + 50, timeout=30)  # still cycling, and nothing clears it
                assert set(states[n:]) == {"stopped"}
                _ask(client, {"command": "reset"})
                wait_for(lambda: states[-1] == "running", timeout=30)

        outcome = run(fault_then_reset, 0.0)
        frames = _frames(monitor)
    assert [(f.code, f.values.get("kind")) for f in outcome.report.faults] == [("backend", "emcy")]
    assert outcome.fault is None  # cleared: `nldamp run` exits 0
    assert_closed(frames, Command.DISABLE_VOLTAGE)
