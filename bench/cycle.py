"""Where one control cycle's time goes: the loop's pieces timed in place, beside references from the same run.

    python bench/cycle.py [--arm paper|ur5|panda] [--cycles N] [--ideal] [--json]

Builds the run ``nldamp run --backend sim --lockstep`` builds (the in-process simulator, the real sensor and the
Kalman filter unless --ideal) through :func:`nldamp.app.build.open_session`, runs it into contact, then runs N
cycles in lockstep with each piece of the cycle wrapped by a timer (time.perf_counter_ns): the joint read and the
F/T read (device I/O: the in-process world integrates inside them), the model's evaluation, the F/T chain (and
its filter), the controller's step, the supervisor's checks, the torque write, the ring buffer's row and the
whole cycle, and "compute" as the loop itself measures it (LoopReport.compute: chain, controller, supervisor).

Lockstep, so no sleeping core loses its caches between cycles: the figures are the cycle's own cost, the floor
of a real-time run's. The references are measured in the same run and interleaved with it, and every piece is
also printed as a ratio to them: the timer around an empty function (what the wrapper itself costs, already
subtracted from each piece) and one small numpy call (``np.add(a, b, out=c)`` on 3 floats). Wall times move with
the shared host's load; the ratios much less. For load-independent figures run the same session under
``valgrind --tool=callgrind`` (docs/benchmarks.md gives the instruction counts per cycle).
"""

from __future__ import annotations

import argparse
import json
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from nldamp.app.build import open_session
from nldamp.app.spec import BackendSpec, LoopSpec, RobotSpec, RunSpec, TaskSpec
from nldamp.runtime import loop as loop_module


class Timer:
    """Nanoseconds per call of one piece, each call kept (for the median and p99)."""

    def __init__(self) -> None:
        self.ns: list[int] = []

    def wrap(self, fn: Callable[..., Any]) -> Callable[..., Any]:
        ns, clock = self.ns, time.perf_counter_ns

        def timed(*args: Any, **kwargs: Any) -> Any:
            t0 = clock()
            try:
                return fn(*args, **kwargs)
            finally:
                ns.append(clock() - t0)
        return timed


def _instrument(session: Any) -> dict[str, Timer]:
    """Timers around the pieces of one cycle (instance attributes shadow the methods; the loop module's names of
    the check functions are replaced, which is what the loop calls)."""
    loop = session.loop
    timers: dict[str, Timer] = {}

    def on(name: str, obj: Any, attr: str) -> None:
        t = timers[name] = Timer()
        setattr(obj, attr, t.wrap(getattr(obj, attr)))

    on("cycle (all of it)", loop, "_one_cycle")
    if loop._fast is not None:
        on("the compiled usual cycle (PlanarCycle.run)", loop._fast, "run")
    on("joint read (+ world)", loop.robot, "read")
    on("F/T read (+ world)", loop.sensor, "read")
    on("model evaluate", loop.controller, "evaluate")
    on("F/T chain.process", loop.chain, "process")
    on("  of which filter.step (when not fused)", loop.chain.filter, "step")
    on("controller.step", loop.controller, "step")
    for fn in ("check_state", "check_wrench", "torque_problems", "saturated"):
        if hasattr(loop_module, fn):  # saturated: before torque_problems took its place
            on(f"check: {fn}", loop_module, fn)
    on("torque write", loop, "_write")
    on("ring buffer row (_finish)", loop, "_finish")
    return timers


def _references(timers: dict[str, Timer]) -> None:
    """One call each of the references, interleaved with the cycles (so they see the same load)."""
    a, b, c = np.ones(3), np.ones(3), np.empty(3)
    timers["ref: timer around an empty function"].wrap(_empty)()
    t0 = time.perf_counter_ns()
    np.add(a, b, out=c)
    timers["ref: one numpy call"].ns.append(time.perf_counter_ns() - t0)


def _empty() -> None:
    return None


def measure(arm: str, cycles: int, ideal: bool, general: bool = False) -> dict[str, Any]:
    spec = RunSpec(robot=RobotSpec(arm=arm), backend=BackendSpec(ideal=ideal),
                   task=TaskSpec(duration=1.0 + cycles / 1000.0), loop=LoopSpec(rate=1000.0, lockstep=True))
    session = open_session(spec)
    loop = session.loop
    if general:  # every cycle on the general path, as before the compiled usual cycle (the same numbers)
        loop._fast = None
    f_ref = session.scenario.f_ref
    loop.run(f_ref, cycles=400)  # into contact, every kernel loaded
    timers = _instrument(session)
    timers["ref: timer around an empty function"] = Timer()
    timers["ref: one numpy call"] = Timer()
    before = loop.report.cycles
    for _ in range(cycles // 100):
        loop.run(f_ref, cycles=100)
        for _ in range(100):
            _references(timers)
    if loop.report.faults:
        raise SystemExit(f"the run faulted: {[f.to_dict() for f in loop.report.faults]}")
    compute = loop.report.compute.values()[-(loop.report.cycles - before):] * 1e9
    session.close()
    wrapper = float(np.median(timers["ref: timer around an empty function"].ns))
    numpy_call = float(np.median(timers["ref: one numpy call"].ns))
    rows: dict[str, dict[str, float]] = {}
    for name, t in timers.items():
        if not t.ns:  # not called in the cycle (the Kalman filter's step runs inside the chain's kernel)
            continue
        x = np.asarray(t.ns, dtype=float)
        if not name.startswith("ref:"):
            x = x - wrapper
        rows[name] = {"calls_per_cycle": len(t.ns) / cycles if not name.startswith("ref:") else 1.0,
                      "p50_us": float(np.median(x)) / 1e3, "p99_us": float(np.percentile(x, 99)) / 1e3}
    rows["compute (LoopReport)"] = {"calls_per_cycle": 1.0, "p50_us": float(np.median(compute)) / 1e3,
                                    "p99_us": float(np.percentile(compute, 99)) / 1e3}
    for r in rows.values():
        r["per_numpy_call"] = r["p50_us"] * 1e3 / numpy_call
    return {"arm": arm, "cycles": cycles, "ideal": ideal, "general": general, "rows": rows,
            "compiled_cycles": loop.report.compiled_cycles, "all_cycles": loop.report.cycles}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--arm", default="paper", choices=("paper", "ur5", "panda"))
    ap.add_argument("--cycles", type=int, default=5000)
    ap.add_argument("--ideal", action="store_true", help="the ideal sensor (no noise, no filter)")
    ap.add_argument("--general", action="store_true",
                    help="every cycle on the general path (LoopConfig.compiled_cycle off): the pieces one by one")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    out = measure(args.arm, args.cycles, args.ideal, args.general)
    if args.json:
        print(json.dumps(out, indent=1))
        return
    print(f"arm {out['arm']}, {out['cycles']} lockstep cycles at 1 kHz in contact, "
          f"{'ideal sensor' if out['ideal'] else 'real sensor + Kalman filter'}; wrapper cost subtracted; "
          f"{out['compiled_cycles']} of {out['all_cycles']} cycles compiled\n")
    print("| piece | calls/cycle | p50 [µs] | p99 [µs] | p50 ÷ one numpy call |")
    print("|---|---|---|---|---|")
    for name, r in out["rows"].items():
        print(f"| {name} | {r['calls_per_cycle']:.2f} | {r['p50_us']:.2f} | {r['p99_us']:.2f} | "
              f"{r['per_numpy_call']:.1f} |")


if __name__ == "__main__":
    main()
