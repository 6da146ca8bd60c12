"""deploy/zenoh: the router config with mTLS and access control, loaded by a real Zenoh router (the
zenoh library is zenohd's runtime; only the listen endpoint and the certificate paths are replaced),
certificates made by deploy/zenoh/make-certs.sh. Each role can do what it needs and nothing else."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import zenoh

from nldamp.app.build import sim_session
from nldamp.app.session import Session
from nldamp.control import PRESETS
from nldamp.hal.zenoh.wire import step_key
from nldamp.remote.commands import CommandServer, command_key
from nldamp.remote.telemetry import TelemetryPublisher, decode_telemetry, fault_key, telemetry_key
from nldamp.runtime.safety import Fault, SafetyLimits
from nldamp.sim.scenario import Scenario
from tests.integration._zenoh import REPO, bound

DEPLOY = REPO / "deploy" / "zenoh"
ROLES = ("robot.nldamp", "sim.nldamp", "monitor.nldamp", "operator.nldamp", "intruder.nldamp")

pytestmark = pytest.mark.skipif(shutil.which("openssl") is None, reason="make-certs.sh needs openssl")


def _config(path: Path, **values: object) -> zenoh.Config:
    cfg = zenoh.Config.from_file(str(path))
    for key, value in values.items():
        cfg.insert_json5(key, json.dumps(value))
    return cfg


def _tls(ca: Path, cert: Path, key: Path, side: str) -> dict[str, object]:
    """The certificate paths of deploy/zenoh's configs, replaced; ``side`` listen or connect."""
    tls = "transport/link/tls/"
    return {tls + "root_ca_certificate": str(ca), tls + f"{side}_certificate": str(cert),
            tls + f"{side}_private_key": str(key)}


@dataclass
class Cell:
    port: int
    certs: Path
    sessions: list[zenoh.Session]

    def config(self, name: str) -> zenoh.Config:
        """deploy/zenoh/client.json5 with ``name``'s certificate, for this cell's router."""
        return _config(DEPLOY / "client.json5", **{
            "connect/endpoints": [f"tls/localhost:{self.port}"],
            **_tls(self.certs / "ca.pem", self.certs / f"{name}.pem", self.certs / f"{name}.key", "connect")})

    def node(self, name: str) -> zenoh.Session:
        z = zenoh.open(self.config(name))
        self.sessions.append(z)
        return z


@pytest.fixture(scope="module")
def cell(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Cell]:
    certs = tmp_path_factory.mktemp("certs")
    subprocess.run([str(DEPLOY / "make-certs.sh"), str(certs), "localhost", *ROLES], check=True,
                   capture_output=True)
    router, ep = bound(lambda listen: zenoh.open(_config(DEPLOY / "router.json5", **{
        "listen/endpoints": [listen],
        **_tls(certs / "ca.pem", certs / "router.pem", certs / "router.key", "listen")})), scheme="tls")
    port = int(ep.rsplit(":", 1)[1])
    c = Cell(port, certs, [])
    yield c
    for z in c.sessions:
        z.close()  # type: ignore[no-untyped-call]
    router.close()  # type: ignore[no-untyped-call]


@pytest.fixture(scope="module")
def robot(cell: Cell) -> Iterator[tuple[Session, TelemetryPublisher, CommandServer]]:
    z = cell.node("robot.nldamp")
    session = sim_session(Scenario(duration=0.05), PRESETS["nonlinear_damping"], 1000.0, ideal=True)
    rows: list[np.void] = []
    session.loop.observer = lambda row: rows.append(row.copy())
    session.run()
    pub = TelemetryPublisher(z, "arm")
    server = CommandServer(z, session.loop, "arm")
    pub.rows = rows  # type: ignore[attr-defined]
    yield session, pub, server
    server.close()
    pub.close()


def _received(cell: Cell, name: str, robot: tuple[Session, TelemetryPublisher, CommandServer],
              wait: float) -> int:
    z = cell.node(name)
    got: list[bytes] = []
    sub = z.declare_subscriber(telemetry_key("arm"), lambda s: got.append(s.payload.to_bytes()))
    _, pub, _ = robot
    end = time.monotonic() + wait
    while time.monotonic() < end and not got:
        for row in pub.rows:  # type: ignore[attr-defined]
            pub(row)
        time.sleep(0.05)
    sub.undeclare()  # type: ignore[no-untyped-call]
    return len(got)


def _command(cell: Cell, name: str, tries: int) -> list[dict[str, object]]:
    z = cell.node(name)
    # 10 N along the paper task's direction, into the workpiece (a command must point there)
    msg = json.dumps({"command": "set_force", "force": [-1.29, 9.92, 0.0]}).encode()
    for _ in range(tries):  # until the route exists (an empty reply list at once while it does not)
        replies = [json.loads(r.ok.payload.to_bytes()) for r in z.get(command_key("arm"), payload=msg, timeout=1.0)
                   if r.ok is not None]
        if replies:
            return replies
        time.sleep(0.1)
    return []


def test_a_monitor_and_an_operator_read_the_robots_telemetry(cell: Cell, robot: tuple) -> None:
    assert _received(cell, "monitor.nldamp", robot, wait=20.0) > 0
    assert _received(cell, "operator.nldamp", robot, wait=20.0) > 0


def test_an_operator_may_command_the_robot_and_a_monitor_may_not(cell: Cell, robot: tuple) -> None:
    _, _, server = robot
    assert _command(cell, "operator.nldamp", tries=100) == [{"ok": True}]
    accepted = server.accepted
    assert _command(cell, "monitor.nldamp", tries=10) == []  # denied at the router: never reaches the robot
    assert server.accepted == accepted


def test_a_certificate_the_policies_do_not_name_gets_nothing(cell: Cell, robot: tuple) -> None:
    assert _received(cell, "intruder.nldamp", robot, wait=3.0) == 0
    assert _command(cell, "intruder.nldamp", tries=10) == []


def test_a_monitor_and_an_operator_that_come_after_a_fault_are_told_the_latched_one(cell: Cell) -> None:
    session = sim_session(Scenario(duration=0.15), PRESETS["nonlinear_damping"], 1000.0, ideal=True,
                          limits=SafetyLimits.make(3, max_force=30.0, overshoot_margin=0.0))  # trips at the 58 N impact
    rows: list[np.void] = []
    session.loop.observer = lambda row: rows.append(row.copy())
    session.run()
    faults: list[Fault] = []
    pub = TelemetryPublisher(cell.node("robot.nldamp"), "faulted", faults=faults)
    faults += session.loop.report.faults
    pub(rows[-1])  # stopping: latched
    try:
        for name, answered in (("monitor.nldamp", True), ("operator.nldamp", True), ("intruder.nldamp", False)):
            asker = cell.node(name)
            replies: list[bytes] = []
            for _ in range(100 if answered else 10):  # until the route exists, if it may
                replies = [r.ok.payload.to_bytes() for r in asker.get(fault_key("faulted"), timeout=1.0) if r.ok]
                if replies:
                    break
                time.sleep(0.1)
            assert [json.loads(r)["code"] for r in replies] == (["force_limit"] if answered else []), name
    finally:
        pub.close()


def test_a_monitor_cannot_publish_telemetry(cell: Cell) -> None:
    reader, fake, real = cell.node("operator.nldamp"), cell.node("monitor.nldamp"), cell.node("robot.nldamp")
    got: list[bytes] = []
    sub = reader.declare_subscriber(telemetry_key("ghost"), lambda s: got.append(s.payload.to_bytes()))
    for _ in range(40):
        fake.put(telemetry_key("ghost"), b"fake")
        real.put(telemetry_key("ghost"), b"real")  # the same key from a robot: it does arrive
        time.sleep(0.05)
    sub.undeclare()  # type: ignore[no-untyped-call]
    assert b"real" in got and b"fake" not in got


def test_a_robot_cannot_pose_as_a_simulator(cell: Cell) -> None:
    driver = cell.node("robot.nldamp")
    for name, robot in (("robot.nldamp", "fake"), ("sim.nldamp", "real")):
        server = cell.node(name)
        q = server.declare_queryable(step_key(robot), lambda query: query.reply(query.key_expr, b"state"))
        replies: list[bytes] = []
        for _ in range(20 if name == "sim.nldamp" else 10):  # until the route exists, if it may
            replies = [r.ok.payload.to_bytes() for r in driver.get(step_key(robot), timeout=1.0) if r.ok]
            if replies:
                break
            time.sleep(0.1)
        q.undeclare()  # type: ignore[no-untyped-call]
        assert replies == ([b"state"] if name == "sim.nldamp" else []), name


@pytest.mark.parametrize("mode", [[], ["--realtime", "--rate", "500"]], ids=["lockstep", "realtime"])
def test_a_run_through_the_router_with_the_robot_and_simulator_certificates(
        cell: Cell, tmp_path: Path, mode: list[str]) -> None:
    files = {}
    for name in ("robot.nldamp", "sim.nldamp"):
        files[name] = tmp_path / f"{name}.json5"
        files[name].write_text(str(cell.config(name)))
    got: list[bytes] = []  # and a monitor reads the run's telemetry through the router
    watcher = cell.node("monitor.nldamp")
    sub = watcher.declare_subscriber(telemetry_key("arm"), lambda s: got.append(s.payload.to_bytes()))
    sim = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "sim", "--ideal", "--zenoh-config",
                            str(files["sim.nldamp"]), *mode], stdout=subprocess.PIPE, text=True, cwd=REPO)
    run_mode = ["--rate", "500"] if mode else ["--lockstep"]
    try:
        assert sim.stdout is not None and "ready" in sim.stdout.readline()
        run = subprocess.run([sys.executable, "-m", "nldamp.cli", "run", "--backend", "zenoh", *run_mode,
                              "--ideal", "--duration", "0.2", "--json", "--zenoh-config", str(files["robot.nldamp"]),
                              "--telemetry", "--telemetry-every", "1"],
                             capture_output=True, text=True, cwd=REPO, timeout=120)
    finally:
        sim.terminate()
        out, _ = sim.communicate(timeout=30)
    report = json.loads(run.stdout)
    assert report["cycles"] == (100 if mode else 200)
    if mode and run.returncode == 1:
        # real time through a TLS router is at this machine's edge (docs/benchmarks.md): a safe stop may follow
        # commands that missed their ticks, never a run that kept to them
        assert json.loads(out.splitlines()[-1])["missed"] > 0, report["faults"]
    else:
        assert run.returncode == 0, run.stderr
        assert report["faults"] == []
    time.sleep(0.5)
    sub.undeclare()  # type: ignore[no-untyped-call]
    assert got and decode_telemetry(got[-1])["cycle"] > 0


def test_a_second_simulator_for_the_same_robot_is_refused_through_the_router(cell: Cell, tmp_path: Path) -> None:
    cfg = tmp_path / "sim.json5"
    cfg.write_text(str(cell.config("sim.nldamp")))
    command = [sys.executable, "-m", "nldamp.cli", "sim", "--ideal", "--zenoh-config", str(cfg)]
    first = subprocess.Popen(command, stdout=subprocess.PIPE, text=True, cwd=REPO)
    try:
        assert first.stdout is not None and "ready" in first.stdout.readline()
        # the hostile user's two `nldamp sim` behind a router: the second sees the first's token, and says so
        second = subprocess.run(command, capture_output=True, text=True, cwd=REPO, timeout=60)
        assert second.returncode == 2 and "robot 'arm' is already served by a simulator" in second.stderr, second
    finally:
        first.terminate()
        first.communicate(timeout=30)
    assert first.returncode == 0


def test_a_node_without_a_certificate_of_the_cell_cannot_connect(cell: Cell, tmp_path: Path) -> None:
    other = tmp_path / "other"
    subprocess.run([str(DEPLOY / "make-certs.sh"), str(other), "localhost", "robot.nldamp"], check=True,
                   capture_output=True)  # a valid-looking robot certificate from another CA
    cfg = _config(DEPLOY / "client.json5", **{
        "connect/endpoints": [f"tls/localhost:{cell.port}"], "connect/timeout_ms": 2000,
        "connect/exit_on_failure": True,
        **_tls(cell.certs / "ca.pem", other / "robot.nldamp.pem", other / "robot.nldamp.key", "connect")})
    with pytest.raises(zenoh.ZError):
        zenoh.open(cfg).close()
