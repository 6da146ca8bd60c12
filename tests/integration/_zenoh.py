"""What the Zenoh tests share: loopback endpoints nobody else can take, the scenario's world, the simulator served
in-process on a loopback session (:func:`serve`) or as a `nldamp sim` process (:func:`sim_process`), a router.

Ports: every listener here binds port 0 — the kernel hands it a port no other socket holds, and it holds it from
then on — and the port is read back from the kernel (:func:`listening_ports`: Zenoh's Python API names no listening
locator, and its admin space would have to be opened to every peer to say it). Nothing is picked first and bound
later, so nothing can be taken in between, by pytest-xdist's other workers or anyone else."""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import zenoh

from nldamp.hal.zenoh.session import loopback_config, open_session
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld
from nldamp.sim.zenoh_sim import ZenohSim

REPO = Path(__file__).resolve().parents[2]
ANY_PORT = "tcp/127.0.0.1:0"  #: listen here: the kernel picks the port (read back with :func:`bound`)
T = TypeVar("T")


def listening_ports(pid: int) -> set[int]:
    """The TCP ports process ``pid`` listens on at 127.0.0.1: its sockets (/proc/PID/fd) in LISTEN
    (/proc/PID/net/tcp, state 0A)."""
    inodes = set()
    for fd in Path(f"/proc/{pid}/fd").iterdir():
        try:
            target = os.readlink(fd)
        except OSError:  # (closed since the listing)
            continue
        if target.startswith("socket:["):
            inodes.add(target[len("socket:["):-1])
    ports = set()
    for line in Path(f"/proc/{pid}/net/tcp").read_text().splitlines()[1:]:
        local, state, inode = (f := line.split())[1], f[3], f[9]
        address, port = local.split(":")
        if state == "0A" and inode in inodes and address == "0100007F":
            ports.add(int(port, 16))
    return ports


def new_port(pid: int, before: set[int], timeout: float = 30.0) -> int:
    """The one port ``pid`` listens on that is not in ``before``, once it does (``timeout``: a bound on a hang)."""
    end = time.monotonic() + timeout
    while not (new := listening_ports(pid) - before):
        assert time.monotonic() < end, f"process {pid} listens on no new port"
        time.sleep(0.01)
    assert len(new) == 1, f"process {pid} listens on several new ports: {new}"
    return new.pop()


def bound(open_at: Callable[[str], T], scheme: str = "tcp") -> tuple[T, str]:
    """What ``open_at(endpoint)`` opens in this process listening on port 0 of 127.0.0.1, and its endpoint."""
    before = listening_ports(os.getpid())
    opened = open_at(f"{scheme}/127.0.0.1:0")
    return opened, f"{scheme}/127.0.0.1:{new_port(os.getpid(), before)}"


def own_endpoint(before: set[int], scheme: str = "tcp") -> str:
    """The endpoint this process started listening on (port 0, :data:`ANY_PORT`) since ``before``
    (:func:`listening_ports` then): a service served in-process, found from another thread."""
    return f"{scheme}/127.0.0.1:{new_port(os.getpid(), before)}"


def listen_session() -> tuple[zenoh.Session, str]:
    """A loopback peer session listening on a port of its own, and the endpoint to connect to."""
    return bound(lambda ep: open_session(listen=ep))


def process_endpoint(proc: subprocess.Popen[str], scheme: str = "tcp") -> str:
    """The endpoint a child started with a listen endpoint of port 0 (:data:`ANY_PORT`) is bound to."""
    return f"{scheme}/127.0.0.1:{new_port(proc.pid, set())}"


def zenoh_config(mode: str, **endpoints: str | list[str]) -> zenoh.Config:
    """A loopback config of ``mode`` (peer, client, router) with ``listen=`` / ``connect=`` endpoints."""
    cfg: dict[str, Any] = loopback_config()
    cfg["mode"] = mode
    for kind, eps in endpoints.items():
        cfg[kind] = {**cfg.get(kind, {}), "endpoints": [eps] if isinstance(eps, str) else eps}
    return zenoh.Config.from_json5(json.dumps(cfg))


def router() -> tuple[zenoh.Session, str]:
    """A Zenoh router (a zenohd's runtime) on loopback, and its endpoint: the nodes behind it connect as clients,
    and it routes between them."""
    return bound(lambda ep: zenoh.open(zenoh_config("router", listen=ep)))


def client(ep: str) -> zenoh.Session:
    """A client session of the router at ``ep``."""
    return zenoh.open(zenoh_config("client", connect=ep))


def make_world(sc: Scenario | None = None) -> SimWorld:
    """The scenario's plant with an exact sensor."""
    sc = sc or Scenario()
    return SimWorld(Plant(sc.arm, sc.workpiece, sc.q0, dt=sc.plant_dt), sensor=SensorModel())


@dataclass
class Server:
    """A lockstep simulator (the ZenohSim of `nldamp sim`) in this process, listening on ``endpoint``."""

    endpoint: str
    world: SimWorld
    sim: ZenohSim
    session: object

    def close(self) -> None:
        self.sim.close()
        self.session.close()  # type: ignore[attr-defined]


def serve(**options: Any) -> Server:
    """The scenario's world (:func:`make_world`) served on a fresh loopback endpoint (``options``: ZenohSim's)."""
    session, ep = listen_session()
    world = make_world()
    try:
        return Server(ep, world, ZenohSim(world, session, **options), session)
    except BaseException:
        session.close()  # type: ignore[no-untyped-call]
        raise


def sim_process(*extra: str, ideal: bool = True) -> tuple[subprocess.Popen[str], str]:
    """`nldamp sim --listen tcp/127.0.0.1:0 [--ideal] …` (not ideal: the real sensor, with its bias) once it says it
    is ready, and the endpoint it listens on."""
    exact = ["--ideal"] if ideal else []
    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "sim", "--listen", ANY_PORT, *exact, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "ready" in line, (line, proc.stderr.read() if proc.poll() is not None and proc.stderr else "")
    return proc, process_endpoint(proc)


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> None:
    """Poll ``cond`` until it holds; fail after ``timeout`` s (a bound on a hang, not a measurement)."""
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "not reached"
        time.sleep(0.005)
