"""The reports of ``nldamp tune`` and ``nldamp stability``, built from a :class:`~nldamp.app.spec.RunSpec`
and printed by :mod:`nldamp.cli`.

- :func:`stability`: Assumption 2 (A_lin of eq. 22 Hurwitz) and the sampled loop's margins of the
  spec's law on its task's contact and inner gains (docs/stability.md).
- :func:`tune_report`: the sweeps of every family (:mod:`nldamp.app.tune`), the best of each within
  the overshoot allowed — refined by differential evolution —, the bang-bang bound, each best's
  margins and the ``nldamp simulate`` command that reproduces it (:func:`reproduce`); :func:`snippet`
  gives a law as a [controller] table for ``nldamp run --config``, :func:`write_tune` the files.
"""

from __future__ import annotations

import contextlib
import json
import math
import shlex
import time
from collections.abc import Callable, Iterator
from contextlib import AbstractContextManager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nldamp.app import plots, tune
from nldamp.app.spec import RunSpec
from nldamp.app.study import gains_dict
from nldamp.control.controller import PRESETS
from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import ForceMetrics
from nldamp.control.stability import Margins, margins
from nldamp.runtime.safety import SafetyLimits
from nldamp.sim.scenario import Scenario, periods, scenario_inner_gains

#: the preset each family of `nldamp tune` is given back as (its gains then override the preset's)
FAMILY_PRESET = {"linear": "low_damping", "nonlinear": "nonlinear_damping", "improved": "improved"}

#: a progress bar for a named stage, fed the fraction done (``nldamp tune`` draws them on stderr)
ProgressBars = Callable[[str], AbstractContextManager[tune.Progress]]


def law_margins(law: ForceLaw, scenario: Scenario, rate: float | None) -> Margins:
    """Assumption 2 and the sampled loop's margins of ``law`` on the scenario's contact and inner gains."""
    period, _ = periods(scenario, rate)
    inner = scenario_inner_gains(scenario, 1.0 / period).gains
    return margins(law, inner, (scenario.k_f, scenario.k_f, scenario.k_tau), period)


def stability(spec: RunSpec) -> Margins:
    """``nldamp stability``: the margins of the spec's law on its task, sampled at its rate (None: the plant's)."""
    return law_margins(spec.controller.law(), spec.scenario(), spec.loop.rate)


def family_gains(family: str, law: ForceLaw) -> dict[str, list[float]]:
    """The gains that say ``law`` as its family's preset (a linear law has no α, σ)."""
    return {k: v for k, v in gains_dict(law).items() if family != "linear" or k in ("ka", "kv")}


def reproduce(family: str, law: ForceLaw, scenario: Scenario, rate: float | None, config: str | None) -> str:
    """The `nldamp simulate` command that runs this law on this scenario (the task of ``config``, if given)."""
    flags = [f"--{k} {','.join(repr(x) for x in v) if len(set(v)) > 1 else repr(v[0])}"
             for k, v in family_gains(family, law).items()]
    task = ([f"--config {shlex.quote(config)}"] if config else
            [f"--force {scenario.force!r}", f"--gap {scenario.gap!r}", f"--tilt {scenario.tilt!r}",
             f"--stiffness {scenario.k_f!r}"])
    return " ".join(["nldamp simulate --controller", FAMILY_PRESET[family], *flags, *task,
                     f"--duration {scenario.duration!r}", *([f"--rate {rate!r}"] if rate else [])])


def snippet(family: str, law: ForceLaw) -> str:
    """A [controller] table the service accepts (nldamp run --config)."""
    lines = ["[controller]", f'preset = "{FAMILY_PRESET[family]}"']
    lines += [f"{k} = [{', '.join(repr(x) for x in v)}]" for k, v in family_gains(family, law).items()]
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class TuneOptions:
    """How `nldamp tune` searches: the overshoot allowed [%]; the grid (default or coarse); generations
    of differential evolution after the sweep (0: none); the damping range [N s/m] of the bang-bang
    bound (None: the paper's nonlinear controller's, K_Vp to K_Vp + α); processes (0: one per CPU);
    the seed of differential evolution."""

    max_overshoot: float = 5.0
    grid: str = "default"
    generations: int = 3
    bound_range: tuple[float, float] | None = None
    workers: int = 0
    seed: int = 0


@dataclass(frozen=True)
class Best:
    """A family's fastest law within the overshoot allowed, its metrics, and what found it."""

    law: ForceLaw
    metrics: ForceMetrics
    found_by: str  #: "grid" or "differential evolution"


@dataclass(frozen=True)
class TuneReport:
    """What `nldamp tune` found; ``payload`` is tune.json (and the ``--json`` output)."""

    options: TuneOptions
    scenario: Scenario
    sweeps: dict[str, tune.Sweep]  #: each family's grid
    presets: tune.Sweep  #: the paper's controllers, for the picture
    best: dict[str, Best]  #: the families with a law within the overshoot allowed (and the limits)
    bound: tune.Bound
    points: int  #: grid points swept
    wall_s: float  #: the sweep's wall time [s]
    workers: int
    payload: dict[str, Any]


@contextlib.contextmanager
def no_progress(_: str) -> Iterator[tune.Progress]:
    yield lambda _frac: None


def _search(scenario: Scenario, rate: float | None, limits: SafetyLimits | None, options: TuneOptions,
            workers: int, progress: ProgressBars) -> tuple[dict[str, tune.Sweep], tune.Sweep, dict[str, Best], float]:
    """The sweep of every family (and the presets), each family's best on the grid, refined by
    differential evolution where it finds faster; and the sweep's wall time [s]."""
    grid = tune.Grid.coarse() if options.grid == "coarse" else tune.Grid.default()
    t0 = time.perf_counter()
    with progress("sweep") as bar:
        sweeps = tune.sweep(scenario, grid, rate_hz=rate, workers=workers, progress=bar,
                            extra={"presets": list(PRESETS.values())}, limits=limits)
    wall = time.perf_counter() - t0
    presets = sweeps.pop("presets")
    best: dict[str, Best] = {}
    for fam, sw in sweeps.items():
        i = sw.best(options.max_overshoot)
        if i is not None and (m := sw.metrics[i]) is not None:
            best[fam] = Best(sw.laws[i], m, "grid")
    if options.generations:
        for fam in ("nonlinear", "improved"):
            with progress(f"auto-tune {fam}") as bar:
                law, found = tune.autotune(scenario, fam, options.max_overshoot, sweeps[fam], options.generations,
                                           rate, workers, options.seed, bar, limits)
            old = best.get(fam)
            if (found is not None and found.settling_time_s is not None
                    and (old is None or found.settling_time_s < (old.metrics.settling_time_s or math.inf))):
                best[fam] = Best(law, found, "differential evolution")
    return sweeps, presets, best, wall


def tune_report(spec: RunSpec, options: TuneOptions, config: str | None = None,
                progress: ProgressBars = no_progress) -> TuneReport:
    """`nldamp tune` on the spec's arm and task at its rate (None: the plant's), keeping its limits (if
    any); ``config``: the file the spec came from (the reproducing commands then say ``--config``)."""
    scenario, rate = spec.scenario(), spec.loop.rate
    limits = None if spec.limits is None else spec.limits.safety_limits(scenario.arm.n_joints)
    workers = options.workers or tune.default_workers()
    sweeps, presets, best, wall = _search(scenario, rate, limits, options, workers, progress)
    paper = PRESETS["nonlinear_damping"]
    c_min, c_max = options.bound_range or (float(paper.kv[0]), float(paper.kv[0] + paper.damping.alpha[0]))
    with progress("bang-bang bound") as bar:
        bound = tune.bang_bang(scenario, c_min, c_max, rate, workers=workers, progress=bar)
    points = sum(len(s.laws) for s in sweeps.values())
    members = points + len(presets.laws)
    payload: dict[str, Any] = {
        "scenario": {**scenario.to_dict(), "rate_hz": rate}, "max_overshoot_pct": options.max_overshoot,
        "limits": None if limits is None else {"tau_max": limits.tau_max.tolist(), "qd_max": limits.qd_max.tolist(),
                                               "max_force": limits.max_force, "max_moment": limits.max_moment},
        "sweep": {"points": points, "wall_s": round(wall, 2), "workers": workers,
                  "plant_steps_per_s": round(members * round(scenario.duration / scenario.plant_dt) / wall)}}
    for fam in tune.FAMILIES:
        if fam in best:
            b = best[fam]
            report = law_margins(b.law, scenario, rate)
            payload[fam] = {"gains": gains_dict(b.law), "metrics": b.metrics.to_dict(), "found_by": b.found_by,
                            "simulate": reproduce(fam, b.law, scenario, rate, config),
                            "stability": {"stable": report.stable,
                                          "outer_decay_per_s": min(a.outer_decay for a in report.axes),
                                          "zeta_min": min(a.zeta_min for a in report.axes),
                                          "sampled_margin": min(a.sampled_margin for a in report.axes)}}
        else:
            payload[fam] = None
    payload["bound"] = {"c_min": bound.c_min, "c_max": bound.c_max,
                        "switch_s": None if bound.best is None else float(bound.switch[bound.best]),
                        "metrics": None if bound.metrics is None else bound.metrics.to_dict()}
    return TuneReport(options, scenario, sweeps, presets, best, bound, points, wall, workers, payload)


def write_tune(report: TuneReport, out: Path) -> None:
    """pareto.png (every family's front, the bound, the bests and the presets) and tune.json into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    marks = {f"{f}, best": (b.metrics.settling_time_s or math.nan, b.metrics.overshoot_pct)
             for f, b in report.best.items()}
    for name, s, o in zip(PRESETS, report.presets.settling, report.presets.overshoot, strict=True):
        marks[name] = (s, o)
    sc = report.scenario
    plots.pareto(report.sweeps, report.bound, marks, out / "pareto.png",
                 f"{report.points} controllers, F_r = {sc.force:g} N, gap {sc.gap:g} m, k_f = {sc.k_f:g} N/m; "
                 f"★ fastest with overshoot ≤ {report.options.max_overshoot:g} %, ◆ presets")
    (out / "tune.json").write_text(json.dumps(report.payload, indent=2) + "\n")
