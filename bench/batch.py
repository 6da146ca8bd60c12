"""The batch simulator's throughput beside MuJoCo's single-thread stepping of the same arm, in one run.

    python bench/batch.py [--sizes 256,1024,4096] [--seconds S] [--sweep] [--json]

Figures, all in plant steps per second (one step = 0.1 ms of RK4 on the 3-link arm):

a. ``simulate_batch`` in one process for each batch size B (members × steps / wall), each member a
   different nonlinear-damping law: the controller (eq. 12 → 9 → 7, 5) runs every step, the contact
   and the metrics too — more work per step than b–d do;
b. the same with the members split over every CPU (processes, as ``nldamp tune`` runs): the aggregate;
c. MuJoCo stepping the same arm (bench/_mujoco_arm.py: RK4 0.1 ms, torque held, no contact, no
   controller): mj_step in a Python loop, one mj_step(nstep) call, mujoco.rollout in one thread;
d. the single run's compiled plant (``Plant.advance``) as the in-house reference.

With --sweep, also the wall time of the 1,000-point sweep of ``nldamp tune`` (the paper's law over
K_Vp × α × σ = 10 × 10 × 10 on the paper's scenario, 1.5 s each). The machine is noisy (2 shared
cores): read the ratios, measured in the same run, rather than the absolute figures.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import _mujoco_arm
import numpy as np
from _machine import cpu_name

from nldamp.app import tune
from nldamp.control.force_loop import ForceLaw
from nldamp.sim.batch import LawBatch, simulate_batch
from nldamp.sim.scenario import Scenario


def batch_rate(B: int, seconds: float, workers: int = 1) -> float:
    """Plant steps per second of B members over ``seconds`` of simulated time (contact included)."""
    rng = np.random.default_rng(B)
    laws = [ForceLaw.make(1.0, rng.uniform(10, 150), rng.uniform(0, 1000), rng.uniform(0.05, 2)) for _ in range(B)]
    scenario = Scenario(duration=seconds)
    simulate_batch(Scenario(duration=0.001), LawBatch.of(laws[:2]))  # warm up
    t0 = time.perf_counter()
    result = tune._run(scenario, LawBatch.of(laws), None, workers, None)
    wall = time.perf_counter() - t0
    return B * result.plant_steps / wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--sizes", default="256,1024,4096", help="batch sizes of figure a")
    ap.add_argument("--seconds", type=float, default=0.15, help="simulated time per member [s] (default 0.15)")
    ap.add_argument("--sweep", action="store_true", help="time the 1,000-point sweep too")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cpus = len(os.sched_getaffinity(0))
    sizes = [int(x) for x in args.sizes.split(",")]
    out: dict[str, object] = {"cpu": cpu_name(), "cpus": cpus, "load_start": os.getloadavg()[0]}
    single = {B: batch_rate(B, args.seconds) for B in sizes}
    big = max(sizes)
    aggregate = batch_rate(big * cpus, args.seconds, workers=cpus)
    mj = _mujoco_arm.mujoco_step_rates(2.0)
    plant = _mujoco_arm.plant_step_rate(0.5)
    out.update({"batch_one_process": single, "batch_aggregate": {"members": big * cpus, "workers": cpus,
                                                                 "steps_per_s": aggregate},
                "mujoco": mj, "plant_advance_steps_per_s": plant})
    if args.sweep:
        grid = tune.Grid.default()
        t0 = time.perf_counter()
        sweep = tune.sweep(Scenario(), grid, families=["nonlinear"], workers=cpus)["nonlinear"]
        wall = time.perf_counter() - t0
        out["sweep_1000"] = {"points": len(sweep.laws), "wall_s": wall, "workers": cpus,
                             "settled": int(np.isfinite(sweep.settling).sum())}
    out["load_end"] = os.getloadavg()[0]
    if args.json:
        print(json.dumps(out, indent=2))
        return
    best_mj = max(mj.values())
    print(f"plant steps per second, {out['cpu']}, {cpus} CPUs, {args.seconds:g} s simulated per member\n")
    print("| what | steps/s | ÷ MuJoCo mj_step loop | ÷ MuJoCo best (C loop) |")
    print("|---|---|---|---|")
    loop = mj["mj_step_loop_steps_per_s"]
    for B, r in single.items():
        print(f"| a. batch, B = {B}, one process | {r:,.0f} | {r / loop:.1f} | {r / best_mj:.1f} |")
    print(f"| b. batch, B = {big * cpus} over {cpus} processes | {aggregate:,.0f} | {aggregate / loop:.1f} | "
          f"{aggregate / best_mj:.1f} |")
    for k, v in mj.items():
        print(f"| c. MuJoCo {k.removesuffix('_steps_per_s')} | {v:,.0f} | {v / loop:.2f} | {v / best_mj:.2f} |")
    print(f"| d. Plant.advance (numba, one arm) | {plant:,.0f} | {plant / loop:.1f} | {plant / best_mj:.1f} |")
    if "sweep_1000" in out:
        s = out["sweep_1000"]
        assert isinstance(s, dict)
        print(f"\n1,000-point sweep of the paper's law (1.5 s each, {s['workers']} processes): {s['wall_s']:.1f} s "
              f"wall, {s['settled']} of them settle")
    print(f"\nload average {out['load_start']:.2f} at start, {out['load_end']:.2f} at end")


if __name__ == "__main__":
    main()
