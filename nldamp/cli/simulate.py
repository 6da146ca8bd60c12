"""``nldamp simulate``: the paper's study in simulation, every controller or one."""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from nldamp.app import study
from nldamp.cli.common import Subparsers, add_scenario_args, controller_spec, defaults, number, study_spec, table
from nldamp.control.controller import PRESETS
from nldamp.sim.scenario import SimResult


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "simulate", help=summary,
        description="Simulate the paper's scenario: a 3-link planar arm approaches a flat workpiece and "
                    "presses on it with F_r = 20 N along its normal. Writes CSV time series, PNGs of "
                    "F_x, F_y, τ_z (Figs. 5–7) and arm snapshots (Figs. 3–4), and prints the metrics.")
    add_scenario_args(p, [*PRESETS, "all"], "all")
    p.add_argument("--rate", type=number("rate [Hz]", 0.0), default=None, metavar="HZ",
                   help="control rate [Hz], a divisor of the 10 kHz plant rate (default: the plant "
                        "rate, i.e. the paper's continuous-time study); e.g. 1000 or 500 as on a CAN bus")
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="the arm ([robot]) and task ([task] force, gap, tilt, stiffness) of a service config")
    p.add_argument("--out", metavar="DIR", default=None,
                   help="output directory (default ./nldamp-out; with --json, files are written only "
                        "if --out is given)")
    p.add_argument("--json", action="store_true", help="print only the scenario and metrics as JSON")
    p.add_argument("--no-plots", action="store_true", help="write CSV and metrics only")
    p.set_defaults(func=main)
    return p


def _progress(result: SimResult, seconds: float) -> str:
    damped = int(np.count_nonzero(result.ctrl["damped"]))
    return (f"  {result.scenario.duration:g} s simulated in {seconds:.2f} s (control at {result.rate_hz:g} Hz; "
            f"{result.inner.describe()}"
            + (f"; near a singularity J⁻¹ was damped in {damped} cycles" if damped else "") + ")")


def main(args: argparse.Namespace) -> int:
    names = list(PRESETS) if args.controller == "all" else [args.controller]
    task, _ = study_spec(args, defaults(add_parser))
    specs = {name: replace(task, controller=controller_spec(args, name)) for name in names}
    results: dict[str, SimResult] = {}
    for name, spec in specs.items():
        if not args.json:
            print(f"simulating {name} …", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        results[name] = study.simulate_spec(spec)
        if not args.json:
            print(_progress(results[name], time.perf_counter() - t0), file=sys.stderr)
    write = args.out is not None or not args.json
    out = Path(args.out or "nldamp-out")
    if write:
        study.write(results, out, figures=not args.no_plots)
    if args.json:
        print(json.dumps(study.payload(results), indent=2))
    else:
        print(table(results))
        if write:
            print(f"\nwrote CSV{'' if args.no_plots else ', PNG'} and metrics.json to {out}/")
    return 0
