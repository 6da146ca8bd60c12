"""``nldamp can-sim``: simulated CiA 402 drives and an ATI sensor on CAN buses, for any master."""

from __future__ import annotations

import argparse
import json
import os
import signal
import threading

from nldamp.app.config import load
from nldamp.app.devices import CanDevices
from nldamp.app.spec import CanSpec, LoopSpec, RunSpec
from nldamp.cli.common import Subparsers, add_can_args, add_device_args, defaults, device_spec, number
from nldamp.errors import ConfigError, NldampError
from nldamp.sim.can.faults import Fault, parse_fault


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "can-sim", help=summary,
        description="The paper's arm as CAN devices in their own process: one CiA 402 drive per joint "
                    "(NMT, SDO, CST state machine, PDOs on SYNC, heartbeat, EMCY) and an ATI Net CAN OEM "
                    "sensor, answering any master — `nldamp run --backend can`, canopen, can-utils. The plant "
                    "advances one period on every SYNC. Runs until SIGTERM/SIGINT (or --duration), then "
                    "prints its frame counters as JSON.")
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="serve the robot a `nldamp run --config` file describes (backend.kind = can): its joints' "
                        "drives (node, bus, scale), its sensor and tool, its task's start pose and workpiece, on "
                        "its buses, at its rate, lockstep if it says so; no other option beside it but --duration")
    add_can_args(p)
    p.add_argument("--rate", type=number("rate [Hz]", 0.0), default=500.0, metavar="HZ",
                   help="the SYNC rate the drives ship with (the master writes its own, 0x1006; default 500)")
    p.add_argument("--lockstep", action="store_true",
                   help="device time moves with SYNC only (heartbeats and timeouts in SYNC periods): "
                        "pair with `nldamp run --lockstep` for a deterministic run on any machine")
    add_device_args(p)
    p.add_argument("--duration", type=number("duration [s]", 0.0), default=None, metavar="S",
                   help="stop after this much device time [s]")
    p.add_argument("--inject", type=_injection, action="append", default=[], metavar="AT:KIND[:K=V,...]",
                   help="for tests: a fault of nldamp.sim.can.faults at device time AT [s] — the first SYNC at or "
                        "after it, before it is answered: in lockstep the same cycle every run — e.g. 0.3:emcy:node=2,"
                        "code=0x2310; or AT:kill, the process SIGKILLs itself (the devices fall silent); repeatable")
    p.set_defaults(func=main)
    return p


def _injection(text: str) -> tuple[float, Fault | None]:
    """``AT:KIND[:K=V,...]`` → (device time, the fault; None: kill)."""
    at, _, fault = text.partition(":")
    try:
        return number("--inject time [s]", 0.0, strict=False)(at), None if fault == "kill" else parse_fault(fault)
    except (ConfigError, argparse.ArgumentTypeError) as exc:
        raise argparse.ArgumentTypeError(f"--inject {text!r}: {exc} (AT:KIND[:K=V,...], e.g. 0.3:emcy:node=2 or "
                                         f"0.5:kill)") from None


def _schedule(devices: CanDevices, at: float, fault: Fault | None) -> None:
    """On the bus of the fault's node (the kill: the first with drives, which has SYNC)."""
    if fault is None:
        peer = next(p for p in devices.peers if p.drives)
        peer.faults.schedule(at, "kill", lambda: os.kill(os.getpid(), signal.SIGKILL))
        return
    refusals = []
    for peer in devices.peers:
        try:
            peer.faults.inject(fault, at)
        except ConfigError as exc:
            refusals.append(str(exc))
        else:
            return
    raise ConfigError(f"--inject {fault.kind}: {'; '.join(refusals)}")


def _spec(args: argparse.Namespace) -> RunSpec:
    """The devices the flags, or the --config file, describe."""
    if args.config is None:
        can = CanSpec(args.interface, tuple((args.channel or "vcan0").split(",")), nodes=args.nodes,
                      joint_buses=args.joint_buses, sensor_bus=args.sensor_bus, ati_base=args.ati_base)
        return device_spec(args, can=can, loop=LoopSpec(rate=args.rate, lockstep=args.lockstep))
    given = defaults(add_parser)
    extra = sorted(k for k, v in vars(args).items() if k not in ("command", "config", "duration", "inject")
                   and v != given[k])
    if extra:
        raise NldampError(f"with --config the file describes the devices; drop "
                          f"{', '.join('--' + x.replace('_', '-') for x in extra)}")
    spec = load(args.config).spec
    if spec.backend.kind != "can":
        raise NldampError(f"{args.config}: backend.kind is {spec.backend.kind!r}: can-sim serves a robot on CAN "
                          f"(backend.kind = \"can\")")
    return spec


def main(args: argparse.Namespace) -> int:
    spec = _spec(args)
    rate = spec.loop.rate or 500.0
    period = 1.0 / rate
    devices = CanDevices.open(spec, period)
    try:
        for at, fault in args.inject:
            _schedule(devices, at, fault)
    except ConfigError:
        for b in devices.buses:
            b.shutdown()
        raise
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())

    def ready() -> None:
        names = " and ".join(b.channel_info for b in devices.buses)
        c = spec.can
        print(f"can-sim: {len(c.nodes)} CiA 402 drives (nodes {list(c.nodes)}) and an ATI sensor at base "
              f"{c.ati_base:#04x} on {names}, "
              f"{'lockstep (time moves with SYNC)' if spec.loop.lockstep else 'real time'}, period "
              f"{period * 1e3:g} ms: ready", flush=True)

    print(json.dumps(devices.serve(stop, args.duration, ready)), flush=True)
    return 0
