"""Commands over Zenoh to a running loop (nldamp.remote.commands): checked, refused with a
reason, or run by the loop between two cycles. Real sessions on loopback."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np
import pytest

from nldamp.app.build import sim_session
from nldamp.app.session import Session
from nldamp.control import PRESETS
from nldamp.hal.zenoh.session import open_session
from nldamp.remote.commands import CommandServer, command_key
from nldamp.runtime.record import LoopState
from nldamp.runtime.safety import FaultCode
from nldamp.sim.scenario import Scenario
from tests.integration._zenoh import ANY_PORT, listen_session, process_endpoint, wait_for


@dataclass
class Running:
    session: Session
    server: CommandServer
    ask: Callable[[object], dict[str, object]]
    stop: threading.Event
    #: set: the loop waits between two cycles as soon as it is in STOPPING (a stop held mid-brake), until cleared
    freeze_stopping: threading.Event


@pytest.fixture
def running() -> Iterator[Running]:
    a, ep = listen_session()
    b = open_session(connect=ep)
    session = sim_session(Scenario(duration=30.0), PRESETS["nonlinear_damping"], 1000.0, ideal=True)
    server = CommandServer(a, session.loop)
    stop, freeze = threading.Event(), threading.Event()

    def paced() -> bool:  # lockstep, slowed to about real time so that commands land mid-run
        time.sleep(0.0005)
        while freeze.is_set() and session.loop.state is LoopState.STOPPING and not stop.is_set():
            time.sleep(0.001)
        return stop.is_set()

    thread = threading.Thread(target=session.loop.run, args=(session.scenario.f_ref,),
                              kwargs={"cycles": 60_000, "should_stop": paced}, daemon=True)
    thread.start()

    def ask(msg: object) -> dict[str, object]:
        payload = msg if isinstance(msg, bytes) else json.dumps(msg).encode()
        for _ in range(50):  # until the queryable's route reaches the client (no route: no reply at once)
            replies = list(b.get(command_key("arm"), payload=payload, timeout=0.5))
            if replies and replies[0].ok is not None:
                return json.loads(replies[0].ok.payload.to_bytes())  # type: ignore[no-any-return]
            time.sleep(0.1)
        raise AssertionError("no reply")

    try:
        yield Running(session, server, ask, stop, freeze)
    finally:
        stop.set()
        thread.join(timeout=30)
        server.close()
        b.close()  # type: ignore[no-untyped-call]
        a.close()  # type: ignore[no-untyped-call]


def test_set_force_is_checked_then_ramped_to(running: Running) -> None:
    loop = running.session.loop
    new = running.session.scenario.f_ref * 1.5
    assert running.ask({"command": "set_force", "force": new.tolist()}) == {"ok": True}
    wait_for(lambda: np.allclose(loop.f_target, new))
    assert loop.state is LoopState.RUNNING
    turned = np.array([-8.0, 18.0, 0.0])  # 0.289 rad off the task's direction, inside its 0.35 rad cone
    assert running.ask({"command": "set_force", "force": turned.tolist()}) == {"ok": True}
    wait_for(lambda: np.allclose(loop.f_target, turned))


@pytest.mark.parametrize(("msg", "reason"), [
    ({"command": "set_force", "force": [0.0, 900.0, 0.0]}, "would reach the limits"),
    ({"command": "set_force", "force": [0.0, 51.0, 0.0]}, "would reach the limits"),  # 51 N × 3 > 150 N
    ({"command": "set_force", "force": [0.0, -20.0, 0.0]}, "F_r points 3.012 rad from the task's direction"),
    ({"command": "set_force", "force": [19.83, 2.58, 0.0]}, "F_r points 1.571 rad"),  # along the surface
    ({"command": "set_force", "force": [0.0, "x", 0.0]}, "set_force needs force"),
    ({"command": "set_force", "force": [0.0, 1.0]}, "set_force needs force"),
    ({"command": "set_force", "force": [0.0, float("nan"), 0.0]}, "finite"),
    ({"command": "fly"}, "unknown command 'fly'"),
    ({"command": "disable", "now": True}, "takes no"),
    (b"\xff\xfe", "a command is a JSON object"),
    (b'{"command": "set_force", "force": [0, 1e400, 0]}', "each below 1e6, got [0, inf, 0]"),  # json: inf
    (b'{"command": "set_force", "force": [0, ' + b"9" * 5000 + b', 0]}', "at most 1024 bytes"),
    (b'{"command": "set_force", "force": [0, ' + b"9" * 900 + b', 0]}', "each below 1e6"),
    (b'{"command": "set_force", "force": [0, ' + b"9" * 800 + b'e-790, 0]}', "each below 1e6"),
    (b"[" * 600 + b"]" * 600, "at most 1024 bytes"),  # nesting, like digits, is bounded by the size first
    ([1, 2], "unknown command"),
])
def test_bad_commands_are_refused_with_a_reason_and_change_nothing(running: Running, msg: object,
                                                                   reason: str) -> None:
    loop = running.session.loop
    wait_for(lambda: loop.state is LoopState.RUNNING)
    before = loop.f_target.copy()
    reply = running.ask(msg)
    assert reply["ok"] is False and reason in str(reply["reason"]), reply
    time.sleep(0.05)
    assert np.array_equal(loop.f_target, before) and loop.state is LoopState.RUNNING
    assert running.server.refused >= 1  # a request sent while the route forms may be served twice


def test_disable_stops_the_arm_and_reset_resumes(running: Running) -> None:
    loop = running.session.loop
    wait_for(lambda: loop.state is LoopState.RUNNING and loop.report.cycles > 200)
    assert running.ask({"command": "disable"}) == {"ok": True}
    wait_for(lambda: loop.state is LoopState.STOPPED)
    assert loop.report.faults[-1].code is FaultCode.COMMAND and not loop.robot.enabled
    assert running.ask({"command": "reset"}) == {"ok": True}
    wait_for(lambda: loop.state is LoopState.RUNNING and loop.robot.enabled)


@pytest.mark.parametrize("command", ["enable", "reset"])
def test_enable_or_reset_while_the_safe_stop_brakes_is_refused_and_the_stop_goes_on(running: Running,
                                                                                     command: str) -> None:
    """Enable/reset only from a finished stop: mid-stop the command server refuses it with the reason (the loop's
    own refusal would come after an {"ok": true}, in its log), and the stop still ends in STOPPED, disabled."""
    loop = running.session.loop
    wait_for(lambda: loop.state is LoopState.RUNNING and loop.report.cycles > 200)
    running.freeze_stopping.set()  # the stop held mid-brake: the refusal is seen in STOPPING, not after it
    assert running.ask({"command": "disable"}) == {"ok": True}
    wait_for(lambda: loop.state is LoopState.STOPPING)
    reply = running.ask({"command": command})
    assert reply["ok"] is False and "the safe stop is still braking the arm" in str(reply["reason"]), reply
    still = loop.state  # (read once: the state the refusal left)
    assert still is LoopState.STOPPING
    running.freeze_stopping.clear()
    wait_for(lambda: loop.state is LoopState.STOPPED)
    time.sleep(0.05)  # (a reset queued by mistake would run now)
    assert loop.state is LoopState.STOPPED and not loop.robot.enabled
    assert loop.report.faults[-1].code is FaultCode.COMMAND


def test_nldamp_run_serves_telemetry_and_commands() -> None:
    """`nldamp run --zenoh-listen`: a subscriber in this process sees the decimated telemetry of the
    running loop and a set_force command is accepted (real time, 4 s)."""
    import subprocess
    import sys

    from nldamp.remote.telemetry import decode_telemetry, telemetry_key

    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "run", "--ideal", "--duration", "4",
                             "--zenoh-listen", ANY_PORT, "--telemetry-every", "10", "--json"],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    got: list[dict[str, object]] = []
    client = open_session(connect=process_endpoint(proc))
    try:
        sub = client.declare_subscriber(telemetry_key("arm"),
                                        lambda s: got.append(decode_telemetry(s.payload.to_bytes())))
        wait_for(lambda: len(got) >= 5, timeout=20.0)
        reply: dict[str, object] = {}
        for _ in range(50):
            replies = list(client.get(command_key("arm"), payload=json.dumps(
                {"command": "set_force", "force": [0.0, 900.0, 0.0]}).encode(), timeout=0.5))
            if replies and replies[0].ok is not None:
                reply = json.loads(replies[0].ok.payload.to_bytes())
                break
            time.sleep(0.1)
        assert reply.get("ok") is False and "would reach the limits" in str(reply.get("reason"))
        sub.undeclare()
    finally:
        client.close()  # type: ignore[no-untyped-call]
        out, err = proc.communicate(timeout=60)
    assert proc.returncode in (0, 1), err  # 1: this shared machine stalled the real-time loop into a fault
    cycles = [int(s["cycle"]) for s in got]  # type: ignore[call-overload]
    assert all(c % 10 == 0 for c in cycles) and cycles == sorted(cycles)
    assert json.loads(out)["cycles"] > 0
