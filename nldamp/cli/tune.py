"""``nldamp tune``: Pareto fronts, the bang-bang bound and auto-tuned gains for a task."""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from nldamp.app import tune
from nldamp.app.report import FAMILY_PRESET, TuneOptions, TuneReport, snippet, tune_report, write_tune
from nldamp.app.spec import RunSpec
from nldamp.cli.common import Subparsers, add_task_args, count, defaults, number, study_spec, table
from nldamp.control.metrics import ForceMetrics


def _range(text: str) -> tuple[float, float]:
    """argparse type: LO,HI with 0 ≤ LO < HI."""
    parts = text.split(",")
    lo, hi = (number("damping [N s/m]", 0.0, strict=False)(p) for p in parts) if len(parts) == 2 else (1.0, 0.0)
    if not lo < hi:
        raise argparse.ArgumentTypeError(f"a damping range is LO,HI with 0 ≤ LO < HI, got {text!r}")
    return lo, hi


def add_parser(subparsers: Subparsers[argparse.ArgumentParser], summary: str) -> argparse.ArgumentParser:
    p = subparsers.add_parser(
        "tune", help=summary,
        description="Sweep linear (K_Ap, K_Vp), nonlinear (K_Vp, α, σ) and improved (K_Vp, α, σ, h) controllers on "
                    "the scenario at once (the batch simulator), find the bang-bang bound, refine the best with "
                    "differential evolution, and print the fastest gains within the overshoot allowed, as "
                    "`nldamp simulate` flags and as a [controller] table for `nldamp run --config`. "
                    "Exit status 3 if the chosen law has no gains within the overshoot.")
    p.add_argument("--max-overshoot", type=number("max overshoot [%]", 0.0, strict=False), default=5.0,
                   metavar="PCT", help="the overshoot allowed [%%] (default 5)")
    p.add_argument("--config", default=None, metavar="FILE.toml",
                   help="a service config: the arm ([robot]), the task ([task] force, gap, tilt, stiffness), the "
                        "control rate ([loop] rate, unless --rate) and the limits the gains must keep ([limits])")
    add_task_args(p)
    p.add_argument("--rate", type=number("rate [Hz]", 0.0), default=None, metavar="HZ",
                   help="control rate [Hz] (default: --config's, else the plant rate as `nldamp simulate`)")
    p.add_argument("--grid", choices=["default", "coarse"], default="default",
                   help="default: 1000 nonlinear, 288 linear, 1000 improved points; coarse: a quick look")
    p.add_argument("--generations", type=count("generations"), default=3, metavar="N",
                   help="generations of differential evolution after the sweep (0: the sweep alone; default 3)")
    p.add_argument("--bound-range", type=_range, default=None, metavar="LO,HI",
                   help="the damping range [N s/m] of the bang-bang bound (default: the paper's nonlinear "
                        "controller's, K_Vp to K_Vp + α = 20,420)")
    p.add_argument("--law", choices=list(FAMILY_PRESET), default="improved",
                   help="whose gains to print as a config table (default improved)")
    p.add_argument("--workers", type=count("workers"), default=0, metavar="N",
                   help="processes (default 0: one per CPU)")
    p.add_argument("--seed", type=int, default=0, help="seed of differential evolution")
    p.add_argument("--out", metavar="DIR", default=None, help="write pareto.png and tune.json there")
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=main)
    return p


@contextlib.contextmanager
def _bar(desc: str) -> Iterator[tune.Progress]:
    """A progress bar on stderr (tqdm; silent when stderr is not a terminal)."""
    with tqdm(total=1000, desc=desc, unit="‰", file=sys.stderr, disable=None, leave=False) as bar:
        def update(frac: float) -> None:
            bar.update(max(0, round(frac * 1000) - bar.n))

        yield update


def tune_spec(args: argparse.Namespace) -> tuple[RunSpec, str | None]:
    """The arm, task, rate and limits to tune for, and the config file they came from (if any): the
    flags, or the file's with its [loop] rate unless --rate."""
    spec, config = study_spec(args, defaults(add_parser))
    if config is None:
        return spec, None
    rate = args.rate if args.rate is not None else config.spec.loop.rate
    return replace(spec, loop=replace(spec.loop, rate=rate)), config.source


def _print(report: TuneReport, law: str, limited: bool) -> int:
    best, o = report.best, report.options
    rows: dict[str, ForceMetrics] = {fam: b.metrics for fam, b in best.items()}
    if report.bound.metrics is not None:
        rows["bound"] = report.bound.metrics
    print(f"{report.points} controllers swept in {report.wall_s:.1f} s ({report.workers} processes); "
          f"best with overshoot ≤ {o.max_overshoot:g} %:")
    print(table(rows))
    for fam, b in best.items():
        print(f"\n{fam} ({b.found_by}): {report.payload[fam]['simulate']}")
    if law not in best:
        print(f"\nno {law} controller found within {o.max_overshoot:g} % overshoot"
              + (" and the limits of --config" if limited else ""), file=sys.stderr)
        return 3
    print(f"\n# for the service (nldamp run --config), the {law} gains:\n" + snippet(law, best[law].law), end="")
    return 0


def main(args: argparse.Namespace) -> int:
    spec, source = tune_spec(args)
    options = TuneOptions(args.max_overshoot, args.grid, args.generations, args.bound_range, args.workers, args.seed)
    report = tune_report(spec, options, source, _bar)
    if args.out is not None:
        write_tune(report, Path(args.out))
    if args.json:
        print(json.dumps(report.payload, indent=2))
        return 0 if args.law in report.best else 3
    return _print(report, args.law, spec.limits is not None)
