"""``nldamp simulate``: the paper's study in simulation, every controller or one."""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from nldamp.app import spatial_build, spatial_study, study
from nldamp.app.config import load
from nldamp.app.spec import RunSpec
from nldamp.cli.common import Subparsers, add_scenario_args, controller_spec, defaults, number, study_spec, table
from nldamp.control.controller import PRESETS
from nldamp.errors import NldampError
from nldamp.model.robots import ROBOTS as ROBOT_NAMES
from nldamp.model.spatial import JointLimits
from nldamp.sim.scenario import SimResult
from nldamp.sim.spatial_scenario import MODES, SpatialResult, SpatialScenario, simulate_spatial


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
    p.add_argument("--robot", "--arm", choices=["paper", *(r for r in ROBOT_NAMES if r != "paper")], default="paper",
                   help="the arm: the paper's planar arm (default), or a UR5 or a Panda pressing on a table in "
                        "SE(3) (docs/se3.md; needs 'nldamp[robots]'; --rate defaults to 1000 Hz there); --arm, "
                        "as in nldamp run")
    p.add_argument("--variant", choices=list(MODES), default="A",
                   help="with --robot ur5|panda: A, the tool face parallel to the table; B, tilted by --tilt "
                        "[rad] to it, k_τ = 50 N m/rad and the in-plane moments controlled to 0 (default A)")
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="the arm ([robot]) and task ([task] force, gap, tilt, stiffness) of a service config; an "
                        "SE(3) arm's file ([robot] arm, any URDF) runs its table scenario under the file's limits")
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
    if args.robot != "paper":
        return _robot(args, names)
    config = None if args.config is None else load(args.config)
    if config is not None and config.spec.robot.arm != "paper":
        return _config_arm(args, names, config.spec)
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
    return _emit(args, results, study.write, study.payload, table)


def _robot(args: argparse.Namespace, names: list[str]) -> int:
    """``--robot ur5|panda``: the SE(3) study (nldamp.sim.spatial_scenario) with the paper's controllers."""
    given = defaults(add_parser)
    if args.config is not None:
        raise NldampError(f"--robot {args.robot} runs the fixed scenario of docs/se3.md; a config file's arm is its "
                          "[robot] arm: drop --config or --robot")
    tilt = {} if args.tilt == given["tilt"] else {"tilt": args.tilt}
    sc = spatial_study.scenario(args.robot, args.variant, gap=args.gap, force=args.force, k_f=args.stiffness,
                                duration=args.duration, **tilt)
    return _spatial(args, names, sc)


def _config_arm(args: argparse.Namespace, names: list[str], spec: RunSpec) -> int:
    """``--config FILE`` of an SE(3) arm (``[robot] arm``): its table scenario (variant A) at the file's task, under
    the file's limits (the URDF's unless narrowed); the duration, --rate (else the file's) and the gains of the
    flags, as for the planar arm."""
    given = defaults(add_parser)
    bad = [k for k in ("force", "gap", "tilt", "stiffness", "variant") if getattr(args, k) != given[k]]
    if bad:
        raise NldampError(f"with --config the file's [task] gives the task; drop "
                          f"{', '.join('--' + k for k in bad)}")
    sc = replace(spatial_build.arm_scenario(spec), duration=args.duration)
    lim = spatial_build.limits(spec, sc)
    sc.arm.limits = JointLimits(lim.q_min, lim.q_max, lim.qd_max, lim.tau_max)  # the file's arm: loaded for this run
    return _spatial(args, names, sc, spec.loop.rate)


def _spatial(args: argparse.Namespace, names: list[str], sc: SpatialScenario, rate_default: float | None = None) -> int:
    """The SE(3) study of ``sc`` under each controller of ``names``, at --rate (else ``rate_default``, else 1 kHz)."""
    rate = args.rate if args.rate is not None else rate_default or 1000.0
    results: dict[str, SpatialResult] = {}
    for name in names:
        if not args.json:
            print(f"simulating {name} on the {sc.name} …", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        results[name] = simulate_spatial(sc, controller_spec(args, name).law(6), rate)
        if not args.json:
            print(f"  {results[name].t[-1]:g} s simulated in {time.perf_counter() - t0:.2f} s (control at "
                  f"{rate:g} Hz)", file=sys.stderr)
    return _emit(args, results, spatial_study.write, spatial_study.payload, spatial_study.table)


def _emit(args: argparse.Namespace, results: Any, write: Callable[..., None], payload: Callable[[Any], Any],
          table: Callable[[Any], str]) -> int:
    """The results written to --out (by default unless --json) and printed: the table, or the JSON payload."""
    files = args.out is not None or not args.json
    out = Path(args.out or "nldamp-out")
    if files:
        write(results, out, figures=not args.no_plots)
    if args.json:
        print(json.dumps(payload(results), indent=2))
    else:
        print(table(results))
        if files:
            print(f"\nwrote CSV{'' if args.no_plots else ', PNG'} and metrics.json to {out}/")
    return 0
