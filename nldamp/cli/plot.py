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
                              description="One PNG per robot of an MCAP recording (`nldamp monitor --record`) or of "
                                          "a fault record (`nldamp run` keeps one per fault in its state directory): "
                                          "force vs reference, ρ, joint torques, loop timing, faults marked. A "
                                          "damaged file is refused with what is wrong (exit 2).")
    p.add_argument("file", metavar="FILE", help="FILE.mcap, or a fault record FILE.json")
    p.add_argument("--out", default=None, metavar="DIR", help="where the PNGs go (default: FILE without its suffix)")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    recording = read_recording(args.file)  # every message checked: damage is an error, never a partial plot
    if not any(r.t.size for r in recording.robots.values()):
        raise NldampError(f"{args.file} holds no telemetry")
    out = Path(args.out) if args.out else Path(args.file).with_suffix("")
    try:
        paths = recording_plots(recording, out)
    except OSError as exc:  # --out a file, not writable, a disk full
        raise NldampError(f"cannot write the plots to {str(out)!r}: {exc.strerror or exc}") from None
    for path in paths:
        print(path)
    if not recording.complete:
        print(f"note: {args.file} has no footer (its recorder was killed): every flushed message was read",
              file=sys.stderr)
    return 0
