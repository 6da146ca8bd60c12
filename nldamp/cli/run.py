"""``nldamp run``: the control loop on a backend, from flags or a config file (the service)."""

from __future__ import annotations

import argparse
import json

from nldamp.app.config import load
from nldamp.app.service import RunOutcome, serve
from nldamp.app.spec import BackendSpec, CanSpec, LoopSpec, RobotSpec, RunSpec, TelemetrySpec, ZenohSpec
from nldamp.cli.common import (
    Subparsers,
    add_arm_arg,
    add_backend_arg,
    add_can_args,
    add_scenario_args,
    add_zenoh_args,
    checked,
    controller_spec,
    defaults,
    number,
    one_int,
    table,
    task_spec,
)
from nldamp.control.controller import PRESETS
from nldamp.errors import NldampError
from nldamp.hal.zenoh.session import check_loopback


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "run", help=summary,
        description="Run the paper's scenario through the ControlLoop — the loop that drives a robot — "
                    "on a backend, in real time (default) or lockstep, and print loop statistics, the "
                    "force metrics and any fault. Exit status 1 if the run ended with a fault latched, or a lost "
                    "device or peer ended it (0 if a reset had cleared the fault).")
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="everything below from a TOML file (`nldamp config example`), checked before anything "
                        "starts; SIGHUP reloads what can change live (telemetry rate, log level)")
    add_backend_arg(p, "device backend: sim (default), the in-process simulator; can, CiA 402 drives and an "
                       "ATI sensor on SocketCAN (e.g. served by `nldamp can-sim`); zenoh, the simulator "
                       "process `nldamp sim`")
    add_scenario_args(p, list(PRESETS), "nonlinear_damping")
    add_arm_arg(p)
    p.add_argument("--rate", type=number("rate [Hz]", 0.0), default=1000.0, metavar="HZ",
                   help="control rate [Hz] (default 1000)")
    p.add_argument("--lockstep", action="store_true",
                   help="simulated time, as fast as possible (deterministic) instead of real time")
    p.add_argument("--ideal", action="store_true",
                   help="exact sensor, no filter, stepped F_r: the settings of `nldamp simulate --rate`, "
                        "which a lockstep run then reproduces (default: a real sensor — noise, a bias tared "
                        "at start, one sample late — the Kalman filter, F_r ramped)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    p.add_argument("--until-stopped", action="store_true",
                   help="run until SIGTERM or a lost device or peer (a service), not the scenario's --duration; "
                        "other faults stay latched until a reset over Zenoh; memory stays flat (no trace); "
                        "with NOTIFY_SOCKET "
                        "set (systemd, Type=notify) READY=1 at the first running cycle, WATCHDOG=1 from "
                        "the cycles (WatchdogSec=), STOPPING=1 on SIGTERM")
    p.add_argument("--rt", action="store_true",
                   help="ask for SCHED_FIFO, mlockall (and --cpu affinity); refusals are reported")
    p.add_argument("--cpu", type=int, default=None, help="with --rt: pin the control thread to this CPU")
    p.add_argument("--state-dir", default=None, metavar="DIR",
                   help="where each fault's record (its last cycles too) is kept, in DIR/faults/ (`nldamp plot` "
                        "draws one); default $STATE_DIRECTORY (systemd's StateDirectory=), else "
                        "$XDG_STATE_HOME/nldamp or ~/.local/state/nldamp; checked writable before anything starts")
    p.add_argument("--json", action="store_true",
                   help='print {"cycles", "overruns", "period_error_us", "compute_us", "metrics", "faults"} '
                        '(and "bus", the frame counters, with --backend can)')
    p.add_argument("--zenoh-listen", default=None, metavar="ENDPOINT",
                   help="serve telemetry and commands over Zenoh at this loopback endpoint "
                        "(nldamp/v1/<robot>/telemetry and .../cmd)")
    p.add_argument("--telemetry", action="store_true",
                   help="serve telemetry and commands through --zenoh-config (a router, deploy/zenoh)")
    p.add_argument("--telemetry-every", type=one_int("telemetry decimation"), default=10, metavar="N",
                   help="with --zenoh-listen or --telemetry: publish every N-th cycle (default 10)")
    add_zenoh_args(p, "--connect", "--backend zenoh: the simulator's Zenoh endpoint (default tcp/127.0.0.1:7447)")
    can = p.add_argument_group("--backend can")
    add_can_args(can)
    can.add_argument("--bitrate", type=number("bitrate [bit/s]", 0.0), default=1_000_000, metavar="BIT/S",
                     help="nominal bit rate of the bus(es), for the bus plan (default 1000000)")
    can.add_argument("--response-timeout", type=number("response timeout [s]", 0.0), default=None,
                     metavar="S", help="how long a cycle waits for TPDOs and F/T answers after SYNC (default: "
                                       "half a period; 1 s with --lockstep)")
    can.add_argument("--allow-overload", action="store_true",
                     help="run even if the bus plan's load is above 90 %%")
    p.set_defaults(func=main)
    return p


def run_spec(args: argparse.Namespace) -> RunSpec:
    """The run the flags say."""
    if args.backend != "can" and args.channel:
        raise NldampError("--channel belongs to --backend can")
    if args.backend != "zenoh" and args.connect:
        raise NldampError("--connect belongs to --backend zenoh")
    if args.backend == "can" and not args.channel:
        raise NldampError("--backend can needs --channel (the arm's bus, e.g. can0 or vcan0)")
    if args.telemetry and not args.zenoh_config:
        raise NldampError("--telemetry publishes through --zenoh-config (a router); on loopback use --zenoh-listen")
    if args.zenoh_listen and not args.zenoh_config:  # refused here, before any device is opened
        check_loopback("--zenoh-listen", args.zenoh_listen)
    can = CanSpec(args.interface, tuple(args.channel.split(",")) if args.channel else CanSpec.channels,
                  args.bitrate, args.nodes, args.joint_buses, args.sensor_bus, args.ati_base, args.response_timeout,
                  args.allow_overload)
    return checked(RunSpec(robot=RobotSpec(id=args.robot, arm=args.arm),
                           backend=BackendSpec(args.backend, args.ideal, args.seed),
                           zenoh=ZenohSpec(args.connect, args.zenoh_config), can=can,
                           controller=controller_spec(args, args.controller),
                           task=task_spec(args, until_stopped=args.until_stopped),
                           loop=LoopSpec(args.rate, args.lockstep, args.rt, args.cpu),
                           telemetry=TelemetrySpec(bool(args.zenoh_listen or args.telemetry), args.zenoh_listen,
                                                   args.telemetry_every)))


def _print(spec: RunSpec, outcome: RunOutcome) -> None:
    report, s = outcome.report, outcome.report.summary()
    sensor = "ideal sensor" if spec.backend.ideal else "real sensor + Kalman filter"
    print(f"backend {spec.backend.kind}, {'lockstep' if spec.loop.lockstep else 'real time'} at "
          f"{spec.loop.rate:g} Hz, controller {spec.controller.preset}, {sensor}")
    print(f"cycles {s['cycles']}, overruns {s['overruns']}, F/T samples missing {report.ft_missing}, "
          f"rejected {report.ft_rejected}")
    for key in ("period_error_us", "compute_us"):
        v = s[key]
        print(f"{key:>16}: p50 {v['p50']:.1f}  p99 {v['p99']:.1f}  max {v['max']:.1f}")
    if outcome.bus is not None:
        print("bus: " + ", ".join(f"{k} {v}" for k, v in outcome.bus.items()))
    print(table({spec.controller.preset: outcome.metrics}))
    for f in report.faults:
        print(f"FAULT {f.code} at t = {f.t:.4f} s: {f.message}")
    if report.faults and outcome.fault is None:
        print("(cleared by a reset: the run ended with none latched)")
    for path in outcome.fault_files:
        print(f"fault record: {path}")


def main(args: argparse.Namespace) -> int:
    config = None
    if args.config:  # the file's options, and no other beside it but --json and --state-dir (where outputs go)
        given = defaults(add_parser)
        extra = sorted(k for k, v in vars(args).items()
                       if k not in ("command", "config", "json", "state_dir") and v != given[k])
        if extra:
            flags = ", ".join("--" + x.replace("_", "-") for x in extra)
            raise NldampError(f"with --config the file says it all; drop {flags}")
        config = load(args.config)
        spec = config.spec
    else:
        spec = run_spec(args)
    outcome = serve(spec, config, args.state_dir)
    if args.json:
        print(json.dumps(outcome.to_dict(), indent=2))
    else:
        _print(spec, outcome)
    return 0 if outcome.fault is None else 1
