"""``nldamp stability``: Assumption 2 and the sampled loop's margins for any gains."""

from __future__ import annotations

import argparse
import json

from nldamp.app.report import stability
from nldamp.app.spec import LoopSpec, RunSpec
from nldamp.cli.common import Subparsers, add_scenario_args, controller_spec, number, task_spec
from nldamp.control.controller import PRESETS


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "stability", help=summary,
        description="Per task axis, over the damping c = K_Vp + ρ ∈ [K_Vp, K_Vp + α]: A_lin of eq. 22 Hurwitz "
                    "(Assumption 2), the decay rates, the smallest damping ratio, the spectral radius of the "
                    "loop sampled at the control rate, and whether the paper's V = xᵀx proof applies "
                    "(docs/stability.md). Exit status 1 if not stable.")
    add_scenario_args(p, list(PRESETS), "nonlinear_damping")
    p.add_argument("--rate", type=number("rate [Hz]", 0.0), default=None, metavar="HZ",
                   help="control rate [Hz] of the sampled check (default: the plant rate)")
    p.add_argument("--json", action="store_true", help="print the margins as JSON")
    p.set_defaults(func=main)
    return p


def main(args: argparse.Namespace) -> int:
    spec = RunSpec(controller=controller_spec(args, args.controller), task=task_spec(args),
                   loop=LoopSpec(rate=args.rate))
    report = stability(spec)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(report.describe())
    return 0 if report.stable else 1
