"""What the Zenoh tests share: a free loopback endpoint, the scenario's world, the simulator served in-process on a
loopback session (:func:`serve`) or as a `nldamp sim` process (:func:`sim_process`)."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from nldamp.hal.zenoh.session import open_session
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld
from nldamp.sim.zenoh_sim import ZenohSim

REPO = Path(__file__).resolve().parents[2]


def endpoint() -> str:
    """A loopback TCP endpoint on a port free right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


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


def serve() -> Server:
    """The scenario's world (:func:`make_world`) served on a fresh loopback endpoint."""
    ep = endpoint()
    session = open_session(listen=ep)
    world = make_world()
    return Server(ep, world, ZenohSim(world, session), session)


def sim_process(ep: str, *extra: str, ideal: bool = True) -> subprocess.Popen[str]:
    """`nldamp sim --listen EP [--ideal] …` (not ideal: the real sensor, with its bias), returned once it says it
    is ready."""
    exact = ["--ideal"] if ideal else []
    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "sim", "--listen", ep, *exact, *extra],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=REPO,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert proc.stdout is not None
    line = proc.stdout.readline()
    assert "ready" in line, (line, proc.stderr.read() if proc.poll() is not None and proc.stderr else "")
    return proc


def wait_for(cond: Callable[[], bool], timeout: float = 10.0) -> None:
    """Poll ``cond`` until it holds; fail after ``timeout`` s (a bound on a hang, not a measurement)."""
    end = time.monotonic() + timeout
    while not cond():
        assert time.monotonic() < end, "not reached"
        time.sleep(0.005)
