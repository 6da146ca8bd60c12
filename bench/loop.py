"""The control loop at 1 kHz in real time, beside a bare Python 1 kHz loop measured in the same run.

    python bench/loop.py [--seconds D] [--ref-seconds R] [--rt | --no-rt] [--spin US] [--json] [--out DIR]

Runs, each in a fresh interpreter (multiprocessing, 'spawn'), so that no run inherits another's
state (imports, heap, real-time settings):

1. reference: a bare Python loop on absolute deadlines start + k·T (RealTimeClock.sleep_until: sleep
   to 150 µs before the deadline, then spin), GC off, an empty body — what Python itself can do here
   (docs/benchmarks.md, reference figures);
2. loop: the product loop, ``sim_session(Scenario(duration=D), PRESETS[law], 1000, lockstep=False,
   ideal=False).run()`` — the in-process simulator with a noisy sensor and the Kalman filter, in
   real time: the same ControlLoop a robot runs;
3. loop+rt (unless --no-rt): the same after ``configure_realtime(priority=80, cpu=1,
   lock_memory=True)`` (SCHED_FIFO for the control thread, pinned to one CPU, mlockall), and
   reference+rt, the bare loop under the same settings, as its own reference.

The references' R seconds are split into chunks run before, between and after the product runs, so
that they see the same spells of load from the shared host as the runs do.

Per run: period error (wake − deadline) and compute time (F/T chain + controller + supervisor, not
device I/O, as LoopReport measures it) at p50/p99/max, overruns, missed deadlines, faults, and
drift (cycles + missed slots against D·rate; the last cycle's time against start + slot·T; period
error in the last second against the first). Printed as markdown beside the goals (compute p50
≤ 40 µs and p99 ≤ 120 µs, period error p99 ≤ 100 µs, overruns ≤ 1 per 10 000 cycles, no drift); writes
loop.md, loop.json and loop.png (CDFs of period error and compute time, and their p99 per second over the
run) to bench/out/ unless --out is given. Progress goes to stderr; while a loop is measured the parent only
wakes once a second to advance the progress bar.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import gc
import json
import logging
import math
import multiprocessing as mp
import os
import subprocess
import sys
import time
import traceback
from pathlib import Path
from typing import Any

import numpy as np
from _machine import cpu_name
from tqdm import tqdm

DEFAULT_OUT = Path(__file__).resolve().parent / "out"
RATE_HZ = 1000.0
LAW = "nonlinear_damping"
#: issue 16's goals at 1 kHz in process (paper arm, real sensor)
COMPUTE_P50_GOAL_US = 40.0
COMPUTE_GOAL_US = 120.0
PERIOD_GOAL_US = 100.0
OVERRUNS_PER_10K_GOAL = 1.0
#: "no drift": the last cycle is within this of start + slot·T (+ its own period error) [µs], and
#: the median period error of the last second within DRIFT_P50_US of the first second's
DRIFT_BOOKKEEPING_US = 1.0
DRIFT_P50_US = 5.0
QUANTILES = (50.0, 90.0, 99.0, 99.9)
SPAWN_OVERHEAD_S = 3.0  #: rough cost of starting a child and importing nldamp, for the progress bar
COLORS = {"reference": "tab:gray", "reference+rt": "tab:olive", "loop": "tab:blue", "loop+rt": "tab:red"}


def _log(msg: str) -> None:
    tqdm.write(msg, file=sys.stderr)


def stats_us(x: np.ndarray) -> dict[str, Any]:
    """Percentiles of |x| [s] in µs (period errors are ≥ 0 anyway: the clock spins to the deadline)."""
    if x.size == 0:
        return {"n": 0, "p50": None, "p90": None, "p99": None, "p99.9": None, "max": None}
    a = np.abs(x) * 1e6
    out: dict[str, Any] = {"n": int(a.size)}
    for q in QUANTILES:
        out[f"p{q:g}"] = float(np.percentile(a, q))
    out["max"] = float(a.max())
    return out


def per_second_p99(x: np.ndarray, rate: float) -> list[float]:
    """p99 of |x| [µs] in each run of ``rate`` consecutive cycles (≈ one second)."""
    n = int(rate)
    return [float(np.percentile(np.abs(x[i:i + n]) * 1e6, 99)) for i in range(0, x.size - n + 1, n)]


def _cdf_sample(x: np.ndarray, points: int = 2000) -> list[float]:
    """|x| [µs] at evenly spaced quantiles plus the extremes: enough to draw a CDF."""
    a = np.sort(np.abs(x)) * 1e6
    if a.size > points:
        a = a[np.unique(np.concatenate([np.linspace(0, a.size - 1, points).astype(int),
                                        np.arange(max(0, a.size - 200), a.size)]))]
    return [float(v) for v in a]


# --- child processes -----------------------------------------------------------------------------

def reference_child(seconds: float, rate: float, rt: dict[str, Any] | None, spin: float | None) -> dict[str, Any]:
    """A bare loop on absolute deadlines, GC off, nothing in the body; the ControlLoop's own
    bookkeeping for overruns (a late cycle skips the slots already gone). With ``rt``, after
    configure_realtime(**rt); ``spin`` [s] overrides RealTimeClock's default."""
    from nldamp.clock import RealTimeClock
    from nldamp.runtime.realtime import configure_realtime

    notes = configure_realtime(**rt) if rt is not None else []
    clock = RealTimeClock() if spin is None else RealTimeClock(spin=spin)
    T = 1.0 / rate
    n = round(seconds * rate)
    errors: list[float] = []
    append = errors.append
    overruns = missed = 0
    gc.disable()
    t_wall = time.perf_counter()
    start = clock.now()
    slot = k = 0
    while k < n:
        deadline = start + slot * T
        clock.sleep_until(deadline)
        append(clock.now() - deadline)
        k += 1
        slot += 1
        now = clock.now()
        if now > start + slot * T:
            overruns += 1
            m = math.floor((now - start) / T) - slot
            missed += m
            slot += m
    wall = time.perf_counter() - t_wall
    gc.enable()
    return {"cycles": k, "overruns": overruns, "missed_deadlines": missed, "slots": slot, "wall_s": wall,
            "period_error": np.asarray(errors), "compute": np.zeros(0), "faults": [], "notes": notes,
            "sched": _sched_now(), "spin_us": clock.spin * 1e6}


def product_child(seconds: float, rate: float, law: str, seed: int, rt: dict[str, Any] | None,
                  spin: float | None) -> dict[str, Any]:
    """The product loop through sim_session in real time; with ``rt``, after configure_realtime;
    ``spin`` [s] overrides the spin of the session's RealTimeClock."""
    logging.basicConfig(level=logging.WARNING, format="  [child] %(levelname)s %(name)s: %(message)s")
    try:
        from nldamp.app.build import sim_session
        from nldamp.control.controller import PRESETS
        from nldamp.runtime.realtime import configure_realtime
        from nldamp.sim.scenario import Scenario

        session = sim_session(Scenario(duration=seconds), PRESETS[law], rate, lockstep=False, ideal=False, seed=seed)
        if spin is not None:
            session.clock.spin = spin  # type: ignore[attr-defined]  # the one clock of robot, sensor, loop
        notes = configure_realtime(**rt) if rt is not None else []
        t_wall = time.perf_counter()
        try:
            metrics = session.run()
        finally:
            wall = time.perf_counter() - t_wall
            session.close()
        loop = session.loop
        r = loop.report
        out: dict[str, Any] = {
            "cycles": r.cycles, "overruns": r.overruns, "missed_deadlines": r.missed_deadlines,
            "slots": r.cycles + r.missed_deadlines, "wall_s": wall,
            "period_error": r.period_error.values(), "compute": r.compute.values(),
            "faults": [f.to_dict() for f in r.faults], "ft_missing": r.ft_missing, "ft_rejected": r.ft_rejected,
            "damped_cycles": r.damped_cycles, "metrics": metrics.to_dict(), "notes": notes,
            "sched": _sched_now(), "spin_us": getattr(session.clock, "spin", math.nan) * 1e6,
        }
        # drift bookkeeping: the last cycle ran at start + (slots − 1)·T + its period error
        t_active = getattr(loop, "t_active", None)
        try:
            last = loop._history()[-1]
            t_last = float(last["t"])
        except (AttributeError, IndexError):
            t_last = None
        if t_active is not None and t_last is not None and r.cycles:
            expected = t_active + (out["slots"] - 1) / rate + float(out["period_error"][-1])
            out["last_cycle_offset_us"] = (t_last - expected) * 1e6
            out["loop_elapsed_s"] = t_last - t_active
        return out
    except Exception as exc:
        return {"error": f"{type(exc).__name__}: {exc}", "traceback": traceback.format_exc()}


def _sched_now() -> str:
    try:
        policy = os.sched_getscheduler(0)
        names = {os.SCHED_OTHER: "SCHED_OTHER", os.SCHED_FIFO: "SCHED_FIFO", os.SCHED_RR: "SCHED_RR"}
        return f"{names.get(policy, policy)} prio {os.sched_getparam(0).sched_priority}, " \
               f"CPUs {sorted(os.sched_getaffinity(0))}"
    except (AttributeError, OSError):
        return "unknown"


def run_child(pool_ctx: Any, bar: tqdm, planned: float, fn: Any, *args: Any) -> dict[str, Any]:
    """Run fn(*args) in a fresh spawned interpreter; advance the bar once a second meanwhile."""
    t0 = time.perf_counter()
    done_before = bar.n

    def advance(to: float) -> None:  # the bar shows seconds of the plan, never past its total
        step = min(planned, to) - (bar.n - done_before)
        if step > 0:
            bar.update(step)

    with cf.ProcessPoolExecutor(max_workers=1, mp_context=pool_ctx) as ex:
        fut = ex.submit(fn, *args)
        while True:
            try:
                res: dict[str, Any] = fut.result(timeout=1.0)
                break
            except cf.TimeoutError:
                advance(time.perf_counter() - t0)
    advance(planned)
    res["child_wall_s"] = time.perf_counter() - t0
    return res


def _join(parts: list[dict[str, Any]]) -> dict[str, Any]:
    """The chunks of a reference run as one run (their cycles end to end)."""
    first = parts[0]
    return {"cycles": sum(p["cycles"] for p in parts), "overruns": sum(p["overruns"] for p in parts),
            "missed_deadlines": sum(p["missed_deadlines"] for p in parts),
            "slots": sum(p["slots"] for p in parts), "wall_s": sum(p["wall_s"] for p in parts),
            "period_error": np.concatenate([p["period_error"] for p in parts]), "compute": np.zeros(0),
            "faults": [], "notes": first["notes"], "sched": first["sched"], "spin_us": first["spin_us"],
            "chunks": [{"cycles": p["cycles"], "overruns": p["overruns"], **stats_us(p["period_error"])}
                       for p in parts]}


# --- summary -------------------------------------------------------------------------------------

def summarize(name: str, raw: dict[str, Any], rate: float, seconds: float | None) -> dict[str, Any]:
    if "error" in raw:
        return {"run": name, "error": raw["error"], "traceback": raw.get("traceback")}
    pe, cp = raw["period_error"], raw["compute"]
    n1 = int(rate)
    s: dict[str, Any] = {
        "run": name, "cycles": raw["cycles"], "overruns": raw["overruns"],
        "missed_deadlines": raw["missed_deadlines"], "slots": raw["slots"], "wall_s": raw["wall_s"],
        "period_error_us": stats_us(pe), "compute_us": stats_us(cp), "faults": raw["faults"],
        "notes": raw.get("notes", []),
        "period_error_first_s_us": stats_us(pe[:n1]), "period_error_last_s_us": stats_us(pe[-n1:]),
        "period_error_p99_per_s_us": per_second_p99(pe, rate),
        "compute_p99_per_s_us": per_second_p99(cp, rate) if cp.size else [],
    }
    for key in ("ft_missing", "ft_rejected", "damped_cycles", "metrics", "sched", "spin_us",
                "last_cycle_offset_us", "loop_elapsed_s", "chunks"):
        if key in raw:
            s[key] = raw[key]
    if seconds is not None:
        s["expected_cycles"] = round(seconds * rate)
    if raw["faults"]:
        first = raw["faults"][0]["cycle"]
        s["force_control_cycles"] = max(0, first - 1)
        s["compute_before_fault_us"] = stats_us(cp[:max(0, first - 1)])
        s["compute_after_fault_us"] = stats_us(cp[max(0, first - 1):])
    s["drift"] = drift(s)
    return s


def drift(s: dict[str, Any]) -> dict[str, Any]:
    """No drift: the deadlines stay start + slot·T (the last cycle lands where its slot says),
    and the period error does not grow from the first second to the last."""
    first, last = s["period_error_first_s_us"]["p50"], s["period_error_last_s_us"]["p50"]
    d_p50 = None if first is None or last is None else last - first
    off = s.get("last_cycle_offset_us")
    ok = d_p50 is not None and abs(d_p50) <= DRIFT_P50_US and (off is None or abs(off) <= DRIFT_BOOKKEEPING_US)
    return {"p50_last_minus_first_us": d_p50, "last_cycle_offset_us": off, "met": bool(ok)}


def goals(s: dict[str, Any]) -> list[dict[str, Any]]:
    if "error" in s:
        return []
    c50, c99, p99 = s["compute_us"]["p50"], s["compute_us"]["p99"], s["period_error_us"]["p99"]
    per_10k = 1e4 * s["overruns"] / s["cycles"] if s.get("cycles") else None
    return [
        {"goal": f"compute p50 ≤ {COMPUTE_P50_GOAL_US:g} µs", "value": c50,
         "met": c50 is not None and c50 <= COMPUTE_P50_GOAL_US},
        {"goal": f"compute p99 ≤ {COMPUTE_GOAL_US:g} µs", "value": c99,
         "met": c99 is not None and c99 <= COMPUTE_GOAL_US},
        {"goal": f"period error p99 ≤ {PERIOD_GOAL_US:g} µs", "value": p99,
         "met": p99 is not None and p99 <= PERIOD_GOAL_US},
        {"goal": f"overruns ≤ {OVERRUNS_PER_10K_GOAL:g} per 10 000 cycles", "value": per_10k,
         "met": per_10k is not None and per_10k <= OVERRUNS_PER_10K_GOAL},
        {"goal": "no drift", "value": s["drift"]["p50_last_minus_first_us"], "met": s["drift"]["met"]},
    ]


def _fmt(x: Any, digits: int = 3) -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "**no**"
    if isinstance(x, int):
        return f"{x:,}"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    return f"{x:.{digits}g}" if abs(x) < 100 else f"{x:.0f}"


def markdown(rows: list[dict[str, Any]], ratios: list[dict[str, Any]], notes: list[str],
             seconds: float, rate: float) -> str:
    lines = ["| run | cycles | missed | overruns | faults | period err p50 µs | p99 | max | "
             "compute p50 µs | p99 | max |", "|---|---|---|---|---|---|---|---|---|---|---|"]
    for s in rows:
        if "error" in s:
            lines.append(f"| {s['run']} | failed: {s['error']} |" + " |" * 9)
            continue
        pe, cp = s["period_error_us"], s["compute_us"]
        comp = (("—", "—", "—") if s["run"].startswith("reference")
                else (_fmt(cp["p50"]), _fmt(cp["p99"]), _fmt(cp["max"])))
        faults = ", ".join(f"{f['code']}@{f['cycle']}" for f in s["faults"]) or "0"
        lines.append(f"| {s['run']} | {s['cycles']:,} | {s['missed_deadlines']:,} | {s['overruns']:,} | {faults} | "
                     f"{_fmt(pe['p50'])} | {_fmt(pe['p99'])} | {_fmt(pe['max'])} | {' | '.join(comp)} |")
    prod = [s for s in rows if not s["run"].startswith("reference") and "error" not in s]
    if prod:
        lines += ["", "| goal | " + " | ".join(f"{s['run']} | met" for s in prod) + " |",
                  "|---|" + "---|---|" * len(prod)]
        table = [goals(s) for s in prod]
        for i, g in enumerate(table[0]):
            cells = []
            for gs in table:
                v = gs[i]["value"]
                shown = ("Δp50 " + _fmt(v) + " µs") if gs[i]["goal"] == "no drift" else _fmt(v)
                cells.append(f"{shown} | {_fmt(gs[i]['met'])}")
            lines.append(f"| {g['goal']} | " + " | ".join(cells) + " |")
    if ratios:
        lines += ["", "| ratio (same run) | value |", "|---|---|"]
        lines += [f"| {r['ratio']} | {_fmt(r['value'])} |" for r in ratios]
    lines += ["", f"Drift (D = {seconds:g} s at {rate:g} Hz: {round(seconds * rate):,} slots):", "",
              "| run | cycles | missed | cycles + missed | wall s | last cycle − (start + slot·T + its error) µs | "
              "period err p50 / p99 µs, first s | last s |", "|---|---|---|---|---|---|---|---|"]
    for s in rows:
        if "error" in s:
            continue
        f1, l1 = s["period_error_first_s_us"], s["period_error_last_s_us"]
        lines.append(f"| {s['run']} | {s['cycles']:,} | {s['missed_deadlines']:,} | {s['slots']:,} | "
                     f"{s['wall_s']:.2f} | {_fmt(s.get('last_cycle_offset_us'))} | "
                     f"{_fmt(f1['p50'])} / {_fmt(f1['p99'])} | {_fmt(l1['p50'])} / {_fmt(l1['p99'])} |")
    for s in rows:
        if "error" in s:
            continue
        head = f"**{s['run']}**: {s.get('sched', '')}"
        if s in prod:
            head += (f"; F/T samples missing {s.get('ft_missing')}, rejected {s.get('ft_rejected')}; "
                     f"damped cycles {s.get('damped_cycles')}")
        lines += ["", head]
        if s.get("notes"):
            lines.append("configure_realtime: " + "; ".join(s["notes"]))
        for f in s["faults"]:
            lines.append(f"- FAULT {f['code']} at cycle {f['cycle']} (t = {f['t']:.4f} s): {f['message']}")
        if s["faults"]:
            b, a = s["compute_before_fault_us"], s["compute_after_fault_us"]
            lines.append(f"- force control ran {s['force_control_cycles']:,} cycles: compute before the fault "
                         f"p50 {_fmt(b['p50'])} / p99 {_fmt(b['p99'])} / max {_fmt(b['max'])} µs; after it "
                         f"(safe stop, then drives off: no controller step) p50 {_fmt(a['p50'])} / "
                         f"p99 {_fmt(a['p99'])} / max {_fmt(a['max'])} µs")
        m = s.get("metrics") or {}
        if m:
            lines.append("- metrics: " + ", ".join(f"{k} {_fmt(v, 4)}" for k, v in m.items()))
    for s in rows:
        if "error" in s and s.get("traceback"):
            lines += ["", f"{s['run']} failed:", "", "```", s["traceback"].rstrip(), "```"]
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def plot(raws: dict[str, dict[str, Any]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(16, 4.5), constrained_layout=True)
    ax_pe, ax_cp, ax_t = axes
    floor = 1e-2  # µs: |error| below 10 ns is drawn at 10 ns (log axis)
    for name, raw in raws.items():
        if "error" in raw:
            continue
        color = COLORS.get(name)
        for ax, key in ((ax_pe, "period_error"), (ax_cp, "compute")):
            x = raw[key]
            if x.size == 0:
                continue
            a = np.maximum(np.sort(np.abs(x)) * 1e6, floor)
            above = 1.0 - np.arange(a.size) / a.size  # share of cycles ≥ a[i]
            ax.step(a, above, where="post", color=color, label=f"{name} (n={a.size:,})")
        pe_s = per_second_p99(raw["period_error"], RATE_HZ)
        ax_t.plot(np.arange(len(pe_s)) + 0.5, np.maximum(pe_s, floor), ".-", color=color, ms=3,
                  label=f"{name}: period error")
        if raw["compute"].size:
            cp_s = per_second_p99(raw["compute"], RATE_HZ)
            ax_t.plot(np.arange(len(cp_s)) + 0.5, cp_s, ".--", color=color, ms=3, label=f"{name}: compute")
        for f in raw["faults"][:1]:
            ax_t.axvline(f["cycle"] / RATE_HZ, color=color, lw=0.8, alpha=0.6)
            ax_t.annotate(f"{f['code']}", (f["cycle"] / RATE_HZ, 0.98), xycoords=("data", "axes fraction"),
                          rotation=90, va="top", fontsize=7, color=color)
    ax_pe.axvline(PERIOD_GOAL_US, color="k", ls=":", label=f"goal p99 ≤ {PERIOD_GOAL_US:g} µs")
    ax_cp.axvline(COMPUTE_GOAL_US, color="k", ls=":", label=f"goal p99 ≤ {COMPUTE_GOAL_US:g} µs")
    for ax, title in ((ax_pe, "period error |wake − deadline|"), (ax_cp, "compute per cycle (no device I/O)")):
        ax.set_xscale("log")
        ax.set_yscale("log")
        ax.set_xlabel("µs")
        ax.set_ylabel("share of cycles ≥ x (1 − CDF)")
        ax.axhline(0.01, color="k", lw=0.5, alpha=0.5)
        ax.annotate("p99", (1.0, 0.01), xycoords=("axes fraction", "data"), ha="right", va="bottom", fontsize=7)
        ax.set_title(title)
        ax.grid(True, which="both", alpha=0.3)
        ax.legend(fontsize=8, loc="lower left")
    ax_t.set_yscale("log")
    ax_t.set_xlabel("cycle / rate [s] (references: chunks end to end; |: first fault)")
    ax_t.set_ylabel("p99 in each second [µs]")
    ax_t.set_title("p99 per second over the run")
    ax_t.grid(True, which="both", alpha=0.3)
    ax_t.legend(fontsize=8)
    fig.suptitle(f"ControlLoop at {RATE_HZ:g} Hz in real time vs a bare Python loop")
    fig.savefig(path, dpi=120)
    plt.close(fig)



def _tree() -> str:
    """The commit and the files changed in the working tree, for reading results across runs."""
    root = Path(__file__).resolve().parent.parent
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=root, capture_output=True, text=True,
                              timeout=10, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=root,
                               capture_output=True, text=True, timeout=10, check=True).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    changed = [line[3:] for line in dirty if line.strip()]
    return head + (f" + changes to {', '.join(changed)}" if changed else "")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=60.0, help="duration D of each product-loop run (default 60 s)")
    ap.add_argument("--ref-seconds", type=float, default=10.0,
                    help="total duration of the bare reference loop, in chunks between the runs (default 10 s)")
    ap.add_argument("--rt", action=argparse.BooleanOptionalAction, default=True,
                    help="also run the loop after configure_realtime (SCHED_FIFO, CPU pinning, mlockall; default on)")
    ap.add_argument("--rt-cpu", type=int, default=1, help="CPU the real-time runs are pinned to (default 1)")
    ap.add_argument("--rt-priority", type=int, default=80, help="SCHED_FIFO priority of the real-time run")
    ap.add_argument("--spin", type=float, default=None,
                    help="RealTimeClock spin [µs] for every run (default: the package's, 150 µs)")
    ap.add_argument("--law", default=LAW, help=f"controller preset (default {LAW})")
    ap.add_argument("--seed", type=int, default=0, help="sensor noise seed")
    ap.add_argument("--json", action="store_true", help="print the results as JSON instead of tables")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (default bench/out)")
    args = ap.parse_args(argv)
    if args.seconds < 2 or args.ref_seconds <= 0:
        ap.error("--seconds must be ≥ 2 (first and last second are compared) and --ref-seconds > 0")
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    tqdm.monitor_interval = 0  # no tqdm monitor thread waking up in the parent
    ctx = mp.get_context("spawn")
    t_start = time.perf_counter()
    load0 = os.getloadavg()

    rt_opts = {"priority": args.rt_priority, "cpu": args.rt_cpu, "lock_memory": True}
    spin = None if args.spin is None else args.spin * 1e-6
    runs = ["loop", "loop+rt"] if args.rt else ["loop"]
    refs = ["reference", "reference+rt"] if args.rt else ["reference"]
    slots = len(runs) + 1  # reference chunks before, between and after the runs
    chunk = args.ref_seconds / (slots * len(refs))
    ref_planned = chunk + SPAWN_OVERHEAD_S  # seconds of the progress bar per child
    run_planned = args.seconds + 2 * SPAWN_OVERHEAD_S  # + session set-up
    total = ref_planned * slots * len(refs) + run_planned * len(runs)
    raws: dict[str, dict[str, Any]] = {}
    ref_parts: dict[str, list[dict[str, Any]]] = {r: [] for r in refs}
    with tqdm(total=total, unit="s", desc="loop bench", file=sys.stderr,
              bar_format="{l_bar}{bar}| {n:.0f}/{total:.0f} planned s [{elapsed}<{remaining}]") as bar:

        def reference(i: int) -> None:
            for name in refs:
                rt = rt_opts if name.endswith("+rt") else None
                _log(f"{name} chunk {i + 1}/{slots}: bare {RATE_HZ:g} Hz loop for {chunk:.3g} s"
                     f"{' after configure_realtime(' + str(rt) + ')' if rt else ''} …")
                part = run_child(ctx, bar, ref_planned, reference_child, chunk, RATE_HZ, rt, spin)
                if "error" in part:
                    raise RuntimeError(f"{name} chunk failed: {part['error']}\n{part.get('traceback', '')}")
                ref_parts[name].append(part)

        for i, name in enumerate(runs):
            reference(i)
            rt = rt_opts if name.endswith("+rt") else None
            _log(f"{name}: sim_session(Scenario(duration={args.seconds:g}), {args.law}, {RATE_HZ:g} Hz, real "
                 f"time, noisy sensor + Kalman){' after configure_realtime(' + str(rt) + ')' if rt else ''} "
                 f"for {args.seconds:g} s …")
            raws[name] = r = run_child(ctx, bar, run_planned, product_child, args.seconds, RATE_HZ, args.law,
                                       args.seed, rt, spin)
            if "error" in r:
                _log(f"  {name} failed: {r['error']}")
            else:
                _log(f"  {name}: {r['cycles']:,} cycles, {r['overruns']} overruns, "
                     f"{len(r['faults'])} faults, compute p99 {stats_us(r['compute'])['p99']:.1f} µs, "
                     f"period error p99 {stats_us(r['period_error'])['p99']:.1f} µs")
                for note in r.get("notes", []):
                    _log(f"  configure_realtime: {note}")
        reference(len(runs))

    raws = {**{name: _join(parts) for name, parts in ref_parts.items()}, **raws}
    rows = [summarize(name, raw, RATE_HZ, None if name.startswith("reference") else args.seconds)
            for name, raw in raws.items()]
    for s in rows:
        if s["run"].startswith("reference"):  # its drift columns span its chunks: not one run
            s["drift"]["note"] = "first second of the first chunk vs last second of the last chunk"
    by = {s["run"]: s for s in rows}

    def ratio(num: str, den: str, q: str) -> None:
        if num in by and den in by and "error" not in by[num]:
            a, b = by[num]["period_error_us"][q], by[den]["period_error_us"][q]
            ratios.append({"ratio": f"{num} period-error {q} ÷ {den} {q}", "value": a / b if b else None})

    ratios: list[dict[str, Any]] = []
    for q in ("p99", "p50"):
        ratio("loop", "reference", q)
        ratio("loop+rt", "reference", q)
        ratio("loop+rt", "reference+rt", q)
    wall = time.perf_counter() - t_start
    load1 = os.getloadavg()
    notes = [
        "docs/benchmarks.md reference figure for this machine: a bare Python 1 kHz loop (sleep to 150 µs before the "
        "deadline, then spin; GC off) within 0.3 µs of its deadlines at p99, with rare 1.5 ms outliers",
        *(f"{name} chunks (p99 µs each, in order; interleaved with the runs): "
          + ", ".join(_fmt(c["p99"]) for c in raws[name]["chunks"]) for name in refs),
        f"RealTimeClock spin (sleep until this long before the deadline, then busy-wait): "
        f"{raws['reference']['spin_us']:g} µs" + (" (--spin)" if spin is not None else " (the default)"),
        "period error is |wake − deadline| at the start of each cycle; after an overrun the loop runs the "
        "slot already begun at once, so each overrun also shows up as one late start (up to 1 period)",
        "the loop runs round(D·rate) cycles; missed slots (deadlines skipped after an overrun) lengthen the "
        "run by missed·T, which is not drift: the deadlines stay start + slot·T",
        f"load average {load0[0]:.2f} at start, {load1[0]:.2f} at end; {os.cpu_count()} CPUs ({cpu_name()}); "
        f"Python {sys.version.split()[0]}, numpy {np.__version__}; tree {_tree()}; whole benchmark {wall:.0f} s",
    ]
    md = markdown(rows, ratios, notes, args.seconds, RATE_HZ)
    png = out / "loop.png"
    plot(raws, png)
    payload = {"rate_hz": RATE_HZ, "seconds": args.seconds, "ref_seconds": args.ref_seconds, "law": args.law,
               "seed": args.seed, "rt": rt_opts if args.rt else None, "runs": rows,
               "goals": {s["run"]: goals(s) for s in rows if not s["run"].startswith("reference")},
               "ratios": ratios, "notes": notes,
               "cdf_us": {name: {k: _cdf_sample(raw[k]) for k in ("period_error", "compute") if raw[k].size}
                          for name, raw in raws.items() if "error" not in raw},
               "env": {"python": sys.version.split()[0], "numpy": np.__version__, "cpu": cpu_name(),
                       "cpus": os.cpu_count(), "loadavg_start": load0[0], "loadavg_end": load1[0],
                       "tree": _tree()},
               "wall_time_s": wall}
    (out / "loop.md").write_text(md)
    (out / "loop.json").write_text(json.dumps(payload, indent=2, ensure_ascii=False) + "\n")
    if args.json:
        print(json.dumps(payload, indent=2, ensure_ascii=False))
    else:
        print(md)
        print(f"wrote {out / 'loop.md'}, {out / 'loop.json'}, {png}")
    return 0 if all("error" not in s for s in rows) else 1


if __name__ == "__main__":
    raise SystemExit(main())
