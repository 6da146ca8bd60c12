"""The nldamp command: one module per sub-command, only the chosen one imported."""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Iterable, Sequence

from nldamp.errors import NldampError, RunAborted

#: every command: the module holding its parser (``add_parser(subparsers, help)``) and its
#: ``main(args)``, and its line in ``nldamp --help``. Only the chosen command's module is imported
#: (importlib, by name): all of them together import scipy, python-can, Zenoh, the simulators and
#: the F/T filters — ~4 s against ~0.1 s for ``nldamp --help`` and ~1 s for most commands alone.
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("nldamp.cli.simulate", "run the paper's study (Section IV) in simulation"),
    "run": ("nldamp.cli.run", "run the control loop on a backend"),
    "tune": ("nldamp.cli.tune", "Pareto fronts, the bang-bang bound and auto-tuned gains for a task"),
    "stability": ("nldamp.cli.stability", "check Assumption 2 and the sampled loop for any gains, with margins"),
    "config": ("nldamp.cli.config", "check a config file, or write an example"),
    "sim": ("nldamp.cli.sim", "serve the simulated arm over Zenoh (lockstep or real time)"),
    "monitor": ("nldamp.cli.monitor", "watch the telemetry of one robot or many, and record it"),
    "plot": ("nldamp.cli.plot", "turn a recording into PNGs"),
    "can-sim": ("nldamp.cli.can_sim", "serve simulated CiA 402 drives and an ATI sensor on a CAN bus"),
}


def build_parser(full: Iterable[str] = COMMANDS) -> argparse.ArgumentParser:
    """The parser of ``nldamp``: every command in ``full`` with its options, the others by name and help line."""
    parser = argparse.ArgumentParser(prog="nldamp", description="Robot force control with nonlinear damping.")
    sub = parser.add_subparsers(dest="command", required=True)
    wanted = set(full)
    for name, (module, summary) in COMMANDS.items():
        if name in wanted:
            importlib.import_module(module).add_parser(sub, summary)
        else:
            sub.add_parser(name, help=summary)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    chosen = next((a for a in argv if not a.startswith("-")), None)  # (nldamp's own options take no value)
    args = build_parser([chosen] if chosen else []).parse_args(argv)
    try:
        return int(args.func(args))
    except NldampError as exc:
        print(f"nldamp: error: {exc}", file=sys.stderr)
        return 1 if isinstance(exc, RunAborted) else 2  # (1: a fault latched at the end; 2: refused, nothing ran)
