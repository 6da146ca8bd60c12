"""``nldamp monitor``: a live view of the telemetry of one robot or many, and its recording."""

from __future__ import annotations

import argparse
import contextlib
import json
import signal
import threading
import time

from nldamp.cli.common import Subparsers, add_zenoh_args, number
from nldamp.errors import NldampError
from nldamp.hal.zenoh.session import DEFAULT_ENDPOINT, open_session, wait_for_peer
from nldamp.hal.zenoh.wire import key
from nldamp.remote.monitor import Monitor
from nldamp.remote.recording import Recorder


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "monitor", help=summary,
        description="A live terminal view of force vs reference, ρ, the F/T status, the loop's timing and "
                    "faults for one robot (--robot ID) or every robot reachable (default; through a zenohd "
                    "router for many). --record FILE.mcap writes every message to an MCAP file (JSON with a "
                    "schema, the encoding Foxglove reads) that survives the monitor being killed. Runs until "
                    "SIGTERM/SIGINT or --duration; without a terminal (or --plain) prints a JSON summary "
                    "every second.")
    add_zenoh_args(p, "--connect", "the robot's --zenoh-listen or a router (default tcp/127.0.0.1:7447)", robot="*")
    p.add_argument("--record", default=None, metavar="FILE.mcap", help="record every message to this file")
    p.add_argument("--duration", type=number("duration [s]", 0.0), default=None, metavar="S",
                   help="stop after this many seconds")
    p.add_argument("--plain", action="store_true", help="JSON lines instead of the live table")
    p.add_argument("--wait", type=number("wait [s]", 0.0, strict=False), default=5.0, metavar="S",
                   help="how long the --connect endpoint may take to answer at start (default 5 s): nothing "
                        "there by then is an error (exit 2), not an empty view")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    try:
        from rich.console import Console  # extra monitor
        from rich.live import Live  # extra monitor
    except ImportError:
        raise NldampError("nldamp monitor needs rich: pip install 'nldamp[monitor]'") from None
    if args.robot != "*":
        key(args.robot, "telemetry")  # a plain key segment, or a clear error
    connect = args.connect or (None if args.zenoh_config else DEFAULT_ENDPOINT)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    end = None if args.duration is None else time.monotonic() + args.duration
    with contextlib.ExitStack() as undo:  # closed in reverse: the monitor, the file, the session
        session = open_session(connect=connect, config_file=args.zenoh_config)
        undo.callback(session.close)
        if connect is not None and not wait_for_peer(session, args.wait):  # before a file is made
            raise NldampError(f"nothing answers at {connect} after {args.wait:g} s: is the robot running "
                              f"(nldamp run --zenoh-listen {connect}), or the router? --wait S waits longer")
        recorder = Recorder(args.record) if args.record else None
        if recorder is not None:
            undo.callback(recorder.close)
        monitor = Monitor(session, args.robot, recorder)
        undo.callback(monitor.close)
        console = Console()
        print(f"monitor: robot {args.robot} via {connect or args.zenoh_config}"
              + (f", recording to {args.record}" if args.record else "") + ": ready", flush=True)
        if console.is_terminal and not args.plain:
            with Live(monitor.table(), console=console, refresh_per_second=4) as view:
                while not stop.wait(0.25) and (end is None or time.monotonic() < end):
                    monitor.flush()
                    view.update(monitor.table())
        else:
            ticks = 0
            while not stop.wait(0.25) and (end is None or time.monotonic() < end):
                monitor.flush()
                ticks += 1
                if ticks % 4 == 0:
                    print(json.dumps(monitor.summary()), flush=True)
    print(json.dumps({"robots": monitor.summary(), "recorded": recorder.messages if recorder else 0}), flush=True)
    return 0
