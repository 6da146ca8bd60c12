"""Real time over Zenoh beside the in-process loop: the acceptance bench of issue 16.

    python bench/zenoh_realtime.py [--runs N] [--rates 1000,500] [--duration S] [--no-rt] [--json FILE]

For each rate, N runs (default 3) of the paper scenario (0.5 s, exact sensor) through `nldamp run` — in process
(`--backend sim`, real time; "in-proc"), in process with each torque acting one period late ("in-proc+1",
bench/_inproc.py: the actuation the Zenoh simulator has, and the reference of its overshoot and settling) and
against `nldamp sim --realtime` (`--backend zenoh`: the simulator is the clock master, one torque per tick, applied
at the next one) — each printing the loop's figures: compute time and period
error (p50/p99), overruns and whole periods missed, overshoot, settling, faults; and for Zenoh the simulator's: the
response time (its state published → the command answering it arrived; the budget is one period), the ticks whose
command came too late, the ticks it woke late. Then, per rate and kind, the summary: runs completed without a fault,
faults by code, compute and response percentiles (the median over the runs of each run's p50 and p99, and their
range), overshoot and settling (median over the completed runs, Zenoh ÷ each in-process kind).

Beside the runs, in the same invocation so that their ratio is this machine's whatever its mood: a bare Zenoh
put/subscribe ping-pong between two Python processes (bench/_pingpong.py), once per rate, and the Zenoh path piece
by piece (bench/_path.py: timestamps on one monotonic clock in both processes): the simulator's state put → the
backend's state callback → the loop's wake-up → its joint read → its torque put → the simulator's torque callback.

Every process runs with ``--rt`` (unless --no-rt): the control thread, and the simulator's tick thread, at
SCHED_FIFO once they run — as the service runs (deploy/nldamp-*.toml) —, their imports and start-up at normal
priority. Not ``chrt -f 50`` on the whole bench: seconds of imports at real-time priority exhaust the kernel's
real-time budget (sched_rt_runtime_us, 95 % of each second), which then stops every real-time task for the rest of
the second — 25-43 ms, in the first cycles of a run (3 of 40 runs at 500 Hz here ended in a velocity-limit trip).
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from _machine import cpu_name

HERE = Path(__file__).parent
#: the path's pieces, (from, to) point of bench/_path.py
PIECES = [("sim_put", "sim_put_done", "the simulator's state put itself"),
          ("sim_put", "state_callback", "state put → backend callback"),
          ("state_callback", "state_callback_done", "backend callback (decode, clock tick)"),
          ("state_callback_done", "loop_wake", "callback done → loop awake"),
          ("loop_wake", "loop_read", "loop awake → joint read"),
          ("loop_read", "loop_put", "joint read → torque put (sensor, compute)"),
          ("loop_put", "loop_put_done", "the loop's torque put itself (encode, put)"),
          ("loop_put", "sim_torque", "torque put → simulator callback"),
          ("sim_put", "sim_torque", "response (state put → torque in)")]


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _nldamp(*args: str) -> list[str]:
    return [sys.executable, "-m", "nldamp.cli", *args]


def _json(text: str) -> dict[str, Any]:
    return json.loads(text[text.index("{"):text.rindex("}") + 1])


#: ``--rt`` for every process the bench starts, unless --no-rt
RT: list[str] = ["--rt"]


def run_inproc(rate: float, duration: float) -> dict[str, Any]:
    common = ["--ideal", "--duration", f"{duration:g}", "--rate", f"{rate:g}", "--json", *RT]
    out = subprocess.run(_nldamp("run", "--backend", "sim", *common), capture_output=True, text=True, check=False)
    return _json(out.stdout)


def run_inproc_delayed(rate: float, duration: float) -> dict[str, Any]:
    """In process, each torque acting one period late as over Zenoh (bench/_inproc.py)."""
    out = subprocess.run([sys.executable, str(HERE / "_inproc.py"), f"{rate:g}", f"{duration:g}", *RT],
                         capture_output=True, text=True, check=False)
    return _json(out.stdout)


def run_zenoh(rate: float, duration: float, tmp: Path) -> tuple[dict[str, Any], dict[str, Any], dict[str, Any]]:
    """One Zenoh run, both processes timed along the path: (the loop's JSON, the simulator's, the points)."""
    ep, rate_s = _endpoint(), f"{rate:g}"
    sim_points, run_points = tmp / "sim.json", tmp / "run.json"
    sim = subprocess.Popen([sys.executable, str(HERE / "_path.py"), str(sim_points), "sim", "--realtime",
                            "--rate", rate_s, "--ideal", "--listen", ep, *RT],
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                           env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert sim.stdout is not None and "ready" in sim.stdout.readline()
    try:
        out = subprocess.run([sys.executable, str(HERE / "_path.py"), str(run_points), "run", "--backend", "zenoh",
                              "--connect", ep, "--ideal", "--duration", f"{duration:g}", "--rate", rate_s, "--json",
                              *RT],
                             capture_output=True, text=True, check=False)
    finally:
        sim.send_signal(signal.SIGTERM)
        sim_out, _ = sim.communicate(timeout=30)
    points = {**json.loads(sim_points.read_text()), **json.loads(run_points.read_text())}
    return _json(out.stdout), json.loads(sim_out.splitlines()[-1]), points


def pingpong(n: int = 2000) -> np.ndarray:
    ep = _endpoint()
    pong = subprocess.Popen([sys.executable, str(HERE / "_pingpong.py"), "pong", ep], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert pong.stdout is not None and "ready" in pong.stdout.readline()
        out = subprocess.run([sys.executable, str(HERE / "_pingpong.py"), "ping", ep, str(n)], capture_output=True,
                             text=True, check=True)
        return np.array(json.loads(out.stdout))
    finally:
        pong.kill()
        pong.wait()


def pieces(points: dict[str, list[list[float]]]) -> dict[str, np.ndarray]:
    """Each piece's durations [s] over the ticks both of its ends saw (the first per tick)."""
    by: dict[str, dict[int, float]] = {}
    for name, marks in points.items():
        first: dict[int, float] = {}
        for k, t in marks:
            first.setdefault(int(k), t)
        by[name] = first
    out = {}
    for a, b, label in PIECES:
        ticks = sorted(set(by.get(a, {})) & set(by.get(b, {})))
        out[label] = np.array([by[b][k] - by[a][k] for k in ticks])
    return out


def _p(a: np.ndarray) -> str:
    if not a.size:
        return "   —   /   —  "
    return f"{np.percentile(a * 1e6, 50):6.0f} / {np.percentile(a * 1e6, 99):6.0f}"


def line(kind: str, loop: dict[str, Any], sim: dict[str, Any] | None) -> str:
    c, p = loop["compute_us"], loop["period_error_us"]
    faults = ",".join(f["code"] for f in loop["faults"]) or "-"
    m = loop["metrics"]
    settling = "  —  " if m["settling_time_s"] is None else f"{m['settling_time_s'] * 1e3:5.1f}"
    text = (f"  {kind:<7} compute {c['p50']:5.0f}/{c['p99']:5.0f} µs  period error {p['p50']:5.0f}/{p['p99']:5.0f} µs  "
            f"overruns {loop['overruns']:3d}  overshoot {m['overshoot_pct'] or 0:5.0f} %  settling {settling} ms  "
            f"faults {faults}")
    if sim is not None:
        r = sim.get("response_us", {"p50": float("nan"), "p99": float("nan")})
        text += (f"\n          simulator: response {r['p50']:5.0f}/{r['p99']:5.0f} µs, ticks missed {sim['missed']}"
                 f" of {loop['cycles']} cycles, late ticks {sim['late_ticks']}")
    return text


def summary(kind: str, runs: list[tuple[dict[str, Any], dict[str, Any] | None]]) -> dict[str, Any]:
    done = [loop for loop, _ in runs if not loop["faults"]]
    faults = collections.Counter(f["code"] for loop, _ in runs for f in loop["faults"])
    out: dict[str, Any] = {"completed": len(done), "runs": len(runs), "faults": dict(faults)}
    for key in ("compute_us", "period_error_us"):
        out[key] = {q: [loop[key][q] for loop, _ in runs] for q in ("p50", "p99")}
    responses = [sim["response_us"] for _, sim in runs if sim is not None and "response_us" in sim]
    if responses:
        out["response_us"] = {q: [r[q] for r in responses] for q in ("p50", "p99")}
    for key in ("overshoot_pct", "settling_time_s"):
        values = [loop["metrics"][key] for loop in done if loop["metrics"][key] is not None]
        out[key] = float(np.median(values)) if values else None
    print(f"  {kind}: {out['completed']}/{out['runs']} completed, faults {dict(faults) or '-'}")
    for key in ("compute_us", "period_error_us", "response_us"):
        if key in out:
            p50, p99 = np.array(out[key]["p50"]), np.array(out[key]["p99"])
            print(f"    {key:<16} p50 {np.median(p50):6.0f} ({p50.min():.0f}–{p50.max():.0f})   "
                  f"p99 {np.median(p99):6.0f} ({p99.min():.0f}–{p99.max():.0f})")
    return out


def report(summaries: dict[str, dict[str, Any]], ping: np.ndarray, path: dict[str, list[np.ndarray]]) -> None:
    zenoh = summaries["zenoh"]
    for key, unit in (("overshoot_pct", "%"), ("settling_time_s", "s")):
        b = zenoh[key]
        parts = []
        for kind in ("in-proc", "in-proc+1"):
            a = summaries[kind][key]
            parts.append(f"÷ {kind} ({a if a is None else f'{a:.4g}'}) {f'{b / a:.2f}' if a and b else '—'}")
        print(f"  {key:<16} Zenoh {b if b is None else f'{b:.4g}'} {unit}: " + ", ".join(parts)
              + " (goal: within 10 % of the run with the same actuation, in-proc+1)")
    print(f"  bare ping-pong (two Python processes, this run): p50/p99 {_p(ping)} µs")
    base = float(np.median(ping)) if ping.size else float("nan")
    print("  the Zenoh path, every run's ticks pooled, p50 / p99 µs (p50 ÷ ping-pong p50):")
    for label, parts in path.items():
        a = np.concatenate(parts) if parts else np.array([])
        ratio = f"{np.median(a) / base:5.2f}×" if a.size else "  —  "
        print(f"    {label:<44} {_p(a)}   {ratio}")
    print(f"  goal at 1 kHz: response p50 ≤ 400, p99 ≤ 800 µs, p50 ≤ 1.5× the ping-pong's ({1.5 * base * 1e6:.0f} µs)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--rates", default="1000,500")
    ap.add_argument("--duration", type=float, default=0.5)
    ap.add_argument("--no-rt", action="store_true", help="every process at normal priority (no --rt)")
    ap.add_argument("--json", metavar="FILE", help="also write the summaries there")
    args = ap.parse_args()
    if args.no_rt:
        RT.clear()
    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs, load {os.getloadavg()[0]:.1f}; figures p50/p99")
    summaries = {}
    with tempfile.TemporaryDirectory() as tmp:
        for rate in (float(r) for r in args.rates.split(",")):
            print(f"{rate:g} Hz (period {1e6 / rate:.0f} µs), paper scenario {args.duration:g} s, exact sensor")
            ping = pingpong()
            runs: dict[str, list[tuple[dict[str, Any], dict[str, Any] | None]]] = {
                "in-proc": [], "in-proc+1": [], "zenoh": []}
            path: dict[str, list[np.ndarray]] = collections.defaultdict(list)
            for _ in range(args.runs):
                loop = run_inproc(rate, args.duration)
                runs["in-proc"].append((loop, None))
                print(line("in-proc", loop, None), flush=True)
                loop = run_inproc_delayed(rate, args.duration)
                runs["in-proc+1"].append((loop, None))
                print(line("in-proc+1", loop, None), flush=True)
                zloop, sim, points = run_zenoh(rate, args.duration, Path(tmp))
                runs["zenoh"].append((zloop, sim))
                for label, a in pieces(points).items():
                    path[label].append(a)
                print(line("zenoh", zloop, sim), flush=True)
            print(f"summary at {rate:g} Hz")
            kinds = {kind: summary(kind, kind_runs) for kind, kind_runs in runs.items()}
            report(kinds, ping, path)
            summaries[f"{rate:g}"] = {**kinds, "pingpong_us": {"p50": float(np.median(ping) * 1e6),
                                                               "p99": float(np.percentile(ping, 99) * 1e6)}}
    if args.json:
        Path(args.json).write_text(json.dumps(summaries, indent=1))


if __name__ == "__main__":
    main()
