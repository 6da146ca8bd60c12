"""``nldamp sim``: the simulated arm served over Zenoh, lockstep or in real time."""

from __future__ import annotations

import argparse
import json
import signal
import threading

from nldamp.app.devices import ZenohDevices
from nldamp.app.spec import RobotSpec, ZenohSpec
from nldamp.cli.common import Subparsers, add_arm_arg, add_device_args, add_zenoh_args, device_spec, number


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "sim", help=summary,
        description="The paper's arm in its own process. Lockstep (default): a Zenoh queryable that steps "
                    "the plant to each request's time under the torque it carries and answers with the joint "
                    "state and the F/T sample (`nldamp run --backend zenoh --lockstep` drives it). --realtime: "
                    "the plant advances with the wall clock and is the clock master: every tick (--rate) it "
                    "publishes the state and applies the latest torque command for the next period; when "
                    "commands stop for --hold-after the arm holds a safe torque (gravity, damping) until "
                    "enabled again (`nldamp run --backend zenoh`). A "
                    "liveliness token in both. Loopback only unless --zenoh-config says otherwise. Runs until "
                    "SIGTERM/SIGINT, then prints its counters as JSON.")
    p.add_argument("--realtime", action="store_true", help="advance with the wall clock and publish the state")
    p.add_argument("--rate", type=number("rate [Hz]", 0.0), default=1000.0, metavar="HZ",
                   help="with --realtime: state samples per second (default 1000)")
    p.add_argument("--hold-after", type=number("hold-after [s]", 0.0), default=0.1, metavar="S",
                   help="with --realtime: hold the safe torque after this long without a command (default 0.1, "
                        "as a CiA 402 drive's 3 missed heartbeats of 50 ms)")
    p.add_argument("--rt", action="store_true",
                   help="with --realtime: SCHED_FIFO for the tick thread, once it runs (as `nldamp run --rt` for the "
                        "control thread; refusals are reported)")
    add_zenoh_args(p, "--listen", "where to listen (default tcp/127.0.0.1:7447)")
    add_device_args(p)
    add_arm_arg(p)
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    spec = device_spec(args, robot=RobotSpec(id=args.robot, arm=args.arm), zenoh=ZenohSpec(config=args.zenoh_config))
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    devices = ZenohDevices.open(spec, args.listen, args.rate if args.realtime else None, args.hold_after, args.rt)
    mode = f"real time at {args.rate:g} Hz" if args.realtime else "lockstep"
    joints = devices.sim.world.n_joints
    arm = "" if args.arm == "paper" else f", the {args.arm}"
    print(f"sim: robot {args.robot!r} ({joints} joints{arm}) on {devices.where}, {mode}: ready", flush=True)
    print(json.dumps(devices.serve(stop)), flush=True)
    return 0
