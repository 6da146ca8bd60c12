"""Tuning on a scenario: Pareto fronts of (settling time, overshoot), the bang-bang bound, auto-tuning.

Everything runs through the batch simulator (:mod:`nldamp.sim.batch`): one batch holds every grid
point of every family, so a sweep costs one simulated run of the batch.

- Families: linear (eq. 11) over (K_Ap, K_Vp); the paper's nonlinear damping over (K_Vp, α, σ) with
  K_Ap = 1; the improved law over (K_Vp, α, σ, h).
- The bound: within a damping range [c_min, c_max], the bang-bang schedule (c_min, then one switch
  to c_max) taken as the fastest response without overshoot; the switch time is found by sweeping
  it. ``nldamp tune`` draws it for the paper's range [K_Vp, K_Vp + α] = [20, 420] (``--bound-range``).
  Measured, it limits that range's controllers, but not every range (docs/tuning.md#the-papers-claim-measured).
- Auto-tune: the best grid points of a family seed scipy's differential evolution, whose every
  generation is one batch; the objective is the settling time, with a penalty above the overshoot
  the user allows or outside the robot's limits (joint torque and speed, contact force and moment).
"""

from __future__ import annotations

import itertools
import math
import multiprocessing as mp
import os
import queue
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import differential_evolution

from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import ForceMetrics
from nldamp.errors import ConfigError
from nldamp.model.base import Mat, Vec
from nldamp.runtime.safety import SafetyLimits
from nldamp.sim.batch import BatchResult, LawBatch, simulate_batch
from nldamp.sim.scenario import Scenario, periods, simulate

FAMILIES = ("linear", "nonlinear", "improved")
Mask = NDArray[np.bool_]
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
    """One family's grid points with their metrics; ``ok``: within the robot's limits."""

    family: str
    laws: list[ForceLaw]
    metrics: list[ForceMetrics | None]
    settling: Vec
    overshoot: Vec
    ok: Mask

    def front(self) -> list[int]:
        """Indices of the Pareto-optimal points within the limits, by settling time."""
        return pareto_front(np.where(self.ok, self.settling, np.nan), self.overshoot)

    def best(self, max_overshoot: float) -> int | None:
        """The fastest settling point within the overshoot allowed and the limits."""
        fit = np.flatnonzero(np.isfinite(self.settling) & (self.overshoot <= max_overshoot) & self.ok)
        return None if fit.size == 0 else int(fit[np.argmin(self.settling[fit])])


def within(result: BatchResult, limits: SafetyLimits | None) -> Mask:
    """Members that no limit of nldamp.runtime.safety would stop: joint torque (the loop clips it, but
    a response tuned through a clip is not the one simulated) and speed, contact force and moment."""
    if limits is None:
        return np.isfinite(result.overshoot_pct)
    peak = np.array([math.inf if m is None else m.peak_force_n for m in result.metrics])
    with np.errstate(invalid="ignore"):
        return np.asarray((result.max_torque <= limits.tau_max).all(axis=1)
                          & (result.max_speed <= limits.qd_max).all(axis=1)
                          & (peak <= limits.max_force) & (result.max_moment <= limits.max_moment))


def pareto_front(settling: Vec, overshoot: Vec) -> list[int]:
    """Indices of the points not dominated in (settling, overshoot), both minimised, by settling time."""
    idx = [i for i in np.lexsort((overshoot, settling)) if np.isfinite(settling[i]) and np.isfinite(overshoot[i])]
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
    bounds = np.linspace(0, n, workers + 1).astype(int)
    ctx = mp.get_context("spawn")  # no fork of a process with threads
    progress_queue = ctx.Queue()
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(progress_queue, os.getpid())) as pool:
        futures = [pool.submit(_worker, scenario, laws.take(slice(a, b)), rate_hz, w)
                   for w, (a, b) in enumerate(itertools.pairwise(bounds))]
        done = np.zeros(workers)
        while not all(f.done() for f in futures):
            try:
                w, frac = progress_queue.get(timeout=0.2)
            except queue.Empty:
                continue
            done[w] = frac
            if progress is not None:
                progress(float(done.mean()))
        return BatchResult.concat([f.result() for f in futures])


_progress: Any = None   # in a worker: the queue its progress goes to
_parent = 0             # in a worker: the process that started it


def _init_worker(progress: Any, parent: int) -> None:
    global _progress, _parent
    _progress, _parent = progress, parent


def _worker(scenario: Scenario, laws: LawBatch, rate_hz: float | None, w: int) -> BatchResult:
    def report(frac: float) -> None:
        if os.getppid() != _parent:  # the tune was killed: no one waits for this batch
            os._exit(1)
        _progress.put((w, frac))

    return simulate_batch(scenario, laws, rate_hz, report)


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
          workers: int = 1, progress: Progress | None = None, extra: dict[str, list[ForceLaw]] | None = None,
          limits: SafetyLimits | None = None) -> dict[str, Sweep]:
    """Every family's grid, and the ``extra`` laws under their names, in one batch."""
    laws: list[ForceLaw] = []
    spans: dict[str, tuple[int, int]] = {}
    for fam, fl in [*((f, grid.laws(f)) for f in families), *(extra or {}).items()]:
        spans[fam] = (len(laws), len(laws) + len(fl))
        laws += fl
    res = _run(scenario, LawBatch.of(laws), rate_hz, workers, progress)
    ok = within(res, limits)
    return {fam: Sweep(fam, laws[a:b], res.metrics[a:b], res.settling_time_s[a:b], res.overshoot_pct[a:b], ok[a:b])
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
             rate_hz: float | None = None, workers: int = 1, seed: int = 0, progress: Progress | None = None,
             limits: SafetyLimits | None = None) -> tuple[ForceLaw, ForceMetrics | None]:
    """Refine ``start``'s best points with differential evolution (scipy.optimize), one batch per generation.

    Minimises the settling time subject to overshoot ≤ ``max_overshoot`` [%] and the ``limits`` (see
    :func:`_cost`). Returns the best law and its metrics from :func:`~nldamp.sim.scenario.simulate`
    (what `nldamp simulate` prints), None if it stays outside the spec.
    """
    bounds = SEARCH_BOUNDS[family]
    order = np.argsort(_cost(start.settling, start.overshoot, start.ok, max_overshoot, scenario.duration),
                       kind="stable")
    size = min(max(16, 5 * len(bounds)), len(order))
    init = np.array([params_of(family, start.laws[i]) for i in order[:size]], dtype=float)
    init = np.clip(init, [b[0] for b in bounds], [b[1] for b in bounds])
    calls = [0]
    total = (generations + 1) * size
    fits: dict[tuple[float, ...], bool] = {}

    def objective(x: Mat) -> Vec:
        laws = [law_of(family, col) for col in x.T]
        base = calls[0]

        def step(frac: float) -> None:
            if progress is not None:
                progress(min(1.0, (base + frac * len(laws)) / total))

        res = _run(scenario, LawBatch.of(laws), rate_hz, workers, step)
        calls[0] += len(laws)
        ok = within(res, limits)
        cost = _cost(res.settling_time_s, res.overshoot_pct, ok, max_overshoot, scenario.duration)
        for col, c in zip(x.T, cost, strict=True):
            fits[tuple(col)] = bool(c < scenario.duration)
        return cost

    result = differential_evolution(objective, bounds, init=init, maxiter=generations, popsize=size,
                                    vectorized=True, updating="deferred", polish=False, seed=seed, tol=0.0)
    law = law_of(family, result.x)
    if progress is not None:
        progress(1.0)
    if not fits.get(tuple(result.x), False):
        return law, None
    return law, simulate(scenario, law, rate_hz).metrics  # what `nldamp simulate` will print


def _cost(settling: Vec, overshoot: Vec, ok: Mask, max_overshoot: float, duration: float) -> Vec:
    """The settling time where the spec is met, else more than the duration (so any member within the
    spec beats any outside it): 2× the duration if it never settles, + the duration and the excess
    overshoot in % per 100 if it overshoots too much or leaves the limits."""
    cost = np.where(np.isfinite(settling), settling, 2.0 * duration)
    excess = np.maximum(np.nan_to_num(overshoot, nan=1e6) - max_overshoot, 0.0)
    out_of_spec = (excess > 0) | ~ok
    return np.asarray(cost + np.where(out_of_spec, duration + excess / 100.0, 0.0))
