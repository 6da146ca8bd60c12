"""``nldamp plot``: a recording (`nldamp monitor --record`) as PNGs."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from nldamp.app.plots import recording_plots
from nldamp.cli.common import Subparsers
from nldamp.errors import NldampError
from nldamp.remote.recording import read_recording


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser("plot", help=summary,
                              description="One PNG per robot of an MCAP recording (`nldamp monitor --record`): "
                                          "force vs reference, ρ, joint torques, loop timing, faults marked.")
    p.add_argument("file", metavar="FILE.mcap")
    p.add_argument("--out", default=None, metavar="DIR", help="where the PNGs go (default: FILE without .mcap)")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    recording = read_recording(args.file)
    if not recording.robots:
        raise NldampError(f"{args.file} holds no telemetry")
    out = Path(args.out) if args.out else Path(args.file).with_suffix("")
    for path in recording_plots(recording, out):
        print(path)
    if not recording.complete:
        print(f"note: {args.file} has no footer (its recorder was killed): every flushed message was read",
              file=sys.stderr)
    return 0
