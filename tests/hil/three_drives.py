"""The robot whose drives differ (tests/integration/three_drives.py) as two processes on vcan0, built
from Python: the CLI takes no per-joint description yet.

``python -m tests.hil.three_drives devices --channel vcan0`` serves the simulated devices of the
description (lockstep: their time moves with SYNC) until SIGTERM, prints ``ready`` once they are
up and their frame counters as JSON at the end, as ``nldamp can-sim`` does;
``python -m tests.hil.three_drives run --channel vcan0 --duration 0.5`` runs the paper scenario
over them with the CAN backend of the same description, in lockstep, and prints what
``nldamp run --json`` prints (cycles, faults, metrics, the master's frame counters).
"""

from __future__ import annotations

import argparse
import json
import signal
import sys
import threading

import can

from nldamp.app.build import backend_session
from nldamp.clock import LockstepClock, SyncClock
from nldamp.control import PRESETS
from nldamp.hal.can.backend import CanBackend
from nldamp.sim.can.devices import config_devices, serve
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from tests.integration.three_drives import CHAIN, MOUNTING, RATE, TOOL, robot_config


def devices(channel: str) -> int:
    bus = can.Bus(interface="socketcan", channel=channel)
    try:
        first = config_devices(bus, robot_config(), Scenario(), sensor_model=SensorModel(), mounting=MOUNTING,
                               tool=TOOL, clock=SyncClock())
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
        thread = threading.Thread(target=serve, args=(first.peers, stop, 0.01), name="three-drives")
        thread.start()
        print(f"three drives on {channel}: ready", flush=True)
        while not stop.wait(0.1):
            pass
        thread.join(timeout=5.0)
        print(json.dumps({f"bus{i}": d.stats.__dict__ for i, d in enumerate(first.peers)}), flush=True)
        return 0
    finally:
        bus.shutdown()


def run(channel: str, duration: float) -> int:
    sc = Scenario(duration=duration)
    clock = LockstepClock()
    robot, sensor = CanBackend.open(config=robot_config(), clock=clock, interface="socketcan", channel=channel)
    try:
        session = backend_session(sc, PRESETS["nonlinear_damping"], robot, sensor, clock, RATE, ideal=True,
                                  chain=CHAIN)
    except BaseException:
        robot.close()
        sensor.close()
        raise
    try:
        metrics = session.run()
    finally:
        session.close()  # the safe state: drives disabled, backends closed
    report = session.loop.report
    print(json.dumps({**report.summary(), "metrics": metrics.to_dict(), "bus": robot.master.stats.to_dict()}))
    return 0 if not report.faults else 1


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m tests.hil.three_drives", description=__doc__.split("\n")[0])
    p.add_argument("role", choices=("devices", "run"))
    p.add_argument("--channel", default="vcan0")
    p.add_argument("--duration", type=float, default=0.5)
    args = p.parse_args(argv)
    return devices(args.channel) if args.role == "devices" else run(args.channel, args.duration)


if __name__ == "__main__":
    sys.exit(main())
