"""Tuning on a scenario: Pareto fronts of (settling time, overshoot), the bang-bang bound, auto-tuning.

Everything runs through the batch simulator (:mod:`nldamp.sim.batch`): one batch holds every grid
point of every family, so a sweep costs one simulated run of the batch.

- Families: linear (eq. 11) over (K_Ap, K_Vp); the paper's nonlinear damping over (K_Vp, α, σ) with
  K_Ap = 1; the improved law over (K_Vp, α, σ, h).
- The bound: within a damping range [c_min, c_max], the bang-bang schedule (c_min, then one switch
  to c_max) is the fastest response without overshoot; the switch time is found by sweeping it.
  ``nldamp tune`` draws it for the paper's range [K_Vp, K_Vp + α] = [20, 420] (``--bound-range``).
- Auto-tune: the best grid points of a family seed scipy's differential evolution, whose every
  generation is one batch; the objective is the settling time, with a penalty above the overshoot
  the user allows.
"""

from __future__ import annotations

import itertools
import math
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import ForceMetrics
from nldamp.errors import ConfigError
from nldamp.model.base import Mat, Vec
from nldamp.sim.batch import BatchResult, LawBatch, simulate_batch
from nldamp.sim.scenario import Scenario, periods, simulate

FAMILIES = ("linear", "nonlinear", "improved")
Progress = Callable[[float], None]


@dataclass(frozen=True)
class Grid:
    """Axes of the sweeps (values per axis gain, the same on x, y and φ)."""

    ka: Vec          #: linear family: K_Ap
    kv_linear: Vec   #: linear family: K_Vp
    kv: Vec          #: nonlinear families: K_Vp
    alpha: Vec
    sigma: Vec
    horizon: Vec     #: improved family: h [s]

    @classmethod
    def default(cls) -> Grid:
        """1000 points of the paper's law, 288 linear, 1000 improved."""
        g = np.geomspace
        return cls(g(0.01, 4.0, 12), g(5.0, 400.0, 24), g(5.0, 160.0, 10), g(25.0, 1600.0, 10), g(0.05, 2.0, 10),
                   g(5e-4, 1e-2, 5))

    @classmethod
    def coarse(cls) -> Grid:
        """A few points per axis, for a quick look (and the tests)."""
        g = np.geomspace
        return cls(g(0.5, 2.0, 3), g(20.0, 300.0, 5), g(10.0, 80.0, 3), g(100.0, 800.0, 3), g(0.1, 0.9, 3),
                   g(1e-3, 5e-3, 2))

    def laws(self, family: str) -> list[ForceLaw]:
        if family == "linear":
            return [ForceLaw.make(ka, kv) for ka in self.ka for kv in self.kv_linear]
        if family == "nonlinear":
            return [ForceLaw.make(1.0, kv, a, s) for kv in self.kv for a in self.alpha for s in self.sigma]
        if family == "improved":
            return [ForceLaw.make(1.0, kv, a, s, horizon=h) for kv in self.kv[::2] for a in self.alpha
                    for s in self.sigma[::3] for h in self.horizon]
        raise ConfigError(f"unknown family {family!r}; choose one of {', '.join(FAMILIES)}")


@dataclass(frozen=True)
class Sweep:
    """One family's grid points with their metrics."""

    family: str
    laws: list[ForceLaw]
    metrics: list[ForceMetrics | None]
    settling: Vec
    overshoot: Vec

    def front(self) -> list[int]:
        """Indices of the Pareto-optimal points (no other is as fast with as little overshoot), by settling time."""
        return pareto_front(self.settling, self.overshoot)

    def best(self, max_overshoot: float) -> int | None:
        """The fastest settling point within the overshoot allowed."""
        ok = np.flatnonzero(np.isfinite(self.settling) & (self.overshoot <= max_overshoot))
        return None if ok.size == 0 else int(ok[np.argmin(self.settling[ok])])


def pareto_front(settling: Vec, overshoot: Vec) -> list[int]:
    """Indices of the points not dominated in (settling, overshoot), both minimised, by settling time."""
    idx = [i for i in np.argsort(settling, kind="stable") if np.isfinite(settling[i]) and np.isfinite(overshoot[i])]
    front, low = [], math.inf
    for i in idx:
        if overshoot[i] < low:
            front.append(int(i))
            low = float(overshoot[i])
    return front


def _run(scenario: Scenario, laws: LawBatch, rate_hz: float | None, workers: int,
         progress: Progress | None) -> BatchResult:
    """The batch, split over ``workers`` processes (numpy runs one core per process)."""
    n = len(laws)
    workers = max(1, min(workers, n // 64 or 1))
    if workers == 1:
        return simulate_batch(scenario, laws, rate_hz, progress)
    import multiprocessing as mp
    from concurrent.futures import ProcessPoolExecutor

    bounds = np.linspace(0, n, workers + 1).astype(int)
    ctx = mp.get_context("spawn")  # no fork of a process with threads
    with mp.Manager() as manager, ProcessPoolExecutor(workers, mp_context=ctx) as pool:
        queue = manager.Queue()
        futures = [pool.submit(_worker, scenario, laws.take(slice(a, b)), rate_hz, queue, w)
                   for w, (a, b) in enumerate(itertools.pairwise(bounds))]
        done = np.zeros(workers)
        while not all(f.done() for f in futures):
            try:
                w, frac = queue.get(timeout=0.2)
            except Exception:  # queue.Empty through the manager's proxy
                continue
            done[w] = frac
            if progress is not None:
                progress(float(done.mean()))
        parts = [f.result() for f in futures]
    return BatchResult([m for p in parts for m in p.metrics], np.concatenate([p.overshoot_pct for p in parts]),
                       np.concatenate([p.settling_time_s for p in parts]), parts[0].plant_steps)


def _worker(scenario: Scenario, laws: LawBatch, rate_hz: float | None, queue: Any, w: int) -> BatchResult:
    return simulate_batch(scenario, laws, rate_hz, lambda frac: queue.put((w, frac)))


def default_workers() -> int:
    return len(os.sched_getaffinity(0))


@dataclass(frozen=True)
class Bound:
    """The bang-bang schedule over [c_min, c_max]: switch times swept and the fastest without overshoot."""

    c_min: float
    c_max: float
    switch: Vec
    settling: Vec
    overshoot: Vec
    best: int | None        #: index of the fastest overshoot-free switch
    metrics: ForceMetrics | None


def sweep(scenario: Scenario, grid: Grid, families: Sequence[str] = FAMILIES, rate_hz: float | None = None,
          workers: int = 1, progress: Progress | None = None,
          extra: dict[str, list[ForceLaw]] | None = None) -> dict[str, Sweep]:
    """Every family's grid, and the ``extra`` laws under their names, in one batch."""
    laws: list[ForceLaw] = []
    spans: dict[str, tuple[int, int]] = {}
    for fam, fl in [*((f, grid.laws(f)) for f in families), *(extra or {}).items()]:
        spans[fam] = (len(laws), len(laws) + len(fl))
        laws += fl
    res = _run(scenario, LawBatch.of(laws), rate_hz, workers, progress)
    return {fam: Sweep(fam, laws[a:b], res.metrics[a:b], res.settling_time_s[a:b], res.overshoot_pct[a:b])
            for fam, (a, b) in spans.items()}


def bang_bang(scenario: Scenario, c_min: float, c_max: float, rate_hz: float | None = None, switches: int = 120,
              workers: int = 1, progress: Progress | None = None) -> Bound:
    """The bound for a damping in [c_min, c_max]: ``switches`` switch times over the first third of the
    run, then every control sample around the overshoot-free ones found (the best switch is sharp: the
    state must land on c_max's fast eigenvector), so the schedule found is the best of its kind at
    the control rate."""
    if not 0 <= c_min < c_max:
        raise ConfigError(f"the bound needs 0 ≤ c_min < c_max, got [{c_min}, {c_max}]")
    period, _ = periods(scenario, rate_hz)
    coarse = np.linspace(0.0, scenario.duration / 3, switches)
    law = ForceLaw.make(1.0, c_min, c_max - c_min, 1.0)

    def run(sw: Vec, part: int) -> Bound:
        def step(frac: float) -> None:
            if progress is not None:
                progress((part + frac) / 2)

        r = _run(scenario, LawBatch.of([law] * sw.size, sw.tolist()), rate_hz, workers, step)
        return _bound(c_min, c_max, sw, r.settling_time_s, r.overshoot_pct, r.metrics)

    first = run(coarse, 0)
    free = np.flatnonzero(np.isfinite(first.settling) & (first.overshoot <= 0.0))
    if first.best is None:
        return first
    spacing = coarse[1] - coarse[0]
    lo, hi = coarse[first.best] - 2 * spacing, coarse[free.max()] + 2 * spacing
    fine = np.arange(max(0.0, math.floor(lo / period)), math.ceil(hi / period) + 1) * period
    second = run(fine, 1)
    if second.best is None or second.settling[second.best] > first.settling[first.best]:
        return first
    return second


def _bound(c_min: float, c_max: float, switch: Vec, settling: Vec, overshoot: Vec,
           metrics: Sequence[ForceMetrics | None]) -> Bound:
    free = np.flatnonzero(np.isfinite(settling) & (overshoot <= 0.0))
    best = None if free.size == 0 else int(free[np.argmin(settling[free])])
    return Bound(c_min, c_max, switch, settling, overshoot, best, None if best is None else metrics[best])


#: the bounds of differential evolution per family: K_Vp, α, σ (and h)
SEARCH_BOUNDS = {"nonlinear": [(1.0, 300.0), (0.0, 3000.0), (0.02, 3.0)],
                 "improved": [(1.0, 300.0), (0.0, 3000.0), (0.02, 3.0), (0.0, 0.02)]}


def law_of(family: str, x: Sequence[float]) -> ForceLaw:
    if family == "nonlinear":
        return ForceLaw.make(1.0, x[0], x[1], x[2])
    if family == "improved":
        return ForceLaw.make(1.0, x[0], x[1], x[2], horizon=x[3])
    raise ConfigError(f"auto-tune searches the nonlinear or improved law, not {family!r}")


def params_of(family: str, law: ForceLaw) -> list[float]:
    p = [float(law.kv[0]), float(law.damping.alpha[0]), float(law.damping.sigma[0])]
    if family == "improved" and law.damping.horizon is not None:
        p.append(float(law.damping.horizon[0]))
    return p


def autotune(scenario: Scenario, family: str, max_overshoot: float, start: Sweep, generations: int,
             rate_hz: float | None = None, workers: int = 1, seed: int = 0,
             progress: Progress | None = None) -> tuple[ForceLaw, ForceMetrics | None]:
    """Refine ``start``'s best points with differential evolution (scipy.optimize), one batch per generation.

    Minimises the settling time subject to overshoot ≤ ``max_overshoot`` [%] (a penalty of 1 s plus
    the excess in % per 100 above it; 10 s for a response that never settles or diverges).
    """
    from scipy.optimize import differential_evolution

    bounds = SEARCH_BOUNDS[family]
    order = np.argsort(np.where(np.isfinite(start.settling), start.settling, np.inf)
                       + np.where(start.overshoot > max_overshoot, 1.0 + start.overshoot / 100.0, 0.0))
    size = min(max(16, 5 * len(bounds)), len(order))
    init = np.array([params_of(family, start.laws[i]) for i in order[:size]], dtype=float)
    init = np.clip(init, [b[0] for b in bounds], [b[1] for b in bounds])
    calls = [0]
    total = (generations + 1) * size

    def objective(x: Mat) -> Vec:
        laws = [law_of(family, col) for col in x.T]
        base = calls[0]

        def step(frac: float) -> None:
            if progress is not None:
                progress(min(1.0, (base + frac * len(laws)) / total))

        res = _run(scenario, LawBatch.of(laws), rate_hz, workers, step)
        calls[0] += len(laws)
        return _penalised(res.settling_time_s, res.overshoot_pct, max_overshoot)

    result = differential_evolution(objective, bounds, init=init, maxiter=generations, popsize=size,
                                    vectorized=True, updating="deferred", polish=False, seed=seed, tol=0.0)
    law = law_of(family, result.x)
    metrics = simulate(scenario, law, rate_hz).metrics  # what `nldamp simulate` will print
    if progress is not None:
        progress(1.0)
    return law, metrics


def _penalised(settling: Vec, overshoot: Vec, max_overshoot: float) -> Vec:
    cost = np.where(np.isfinite(settling), settling, 10.0)
    excess = np.maximum(np.nan_to_num(overshoot, nan=1e6) - max_overshoot, 0.0)
    return np.asarray(cost + np.where(excess > 0, 1.0 + excess / 100.0, 0.0))
