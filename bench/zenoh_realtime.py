"""Real time over Zenoh: the control loop on the simulator's ticks, beside the in-process loop.

    python bench/zenoh_realtime.py [--runs N] [--rates 1000,500]

For each rate, N runs (default 3) of the paper scenario (0.5 s, exact sensor) through
`nldamp run` — in process (`--backend sim`, real time) and against `nldamp sim --realtime`
(`--backend zenoh`, the simulator is the clock master, one torque per tick applied at the next
one) — each printing the loop's figures: compute time and period error (p50, p99), overruns, the
faults; and for Zenoh the simulator's: the response time (its state published → the command
answering it arrived; the budget is one period), the ticks whose command came too late (the
previous torque went on), the ticks it woke late. Both kinds run in the same invocation, so
their ratio is this machine's, whatever its mood.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
from typing import Any

from _machine import cpu_name


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _nldamp(*args: str) -> list[str]:
    return [sys.executable, "-m", "nldamp.cli", *args]


def run(backend: str, rate: float) -> tuple[dict[str, Any], dict[str, Any] | None]:
    common = ["--ideal", "--duration", "0.5", "--rate", f"{rate:g}", "--json"]
    if backend == "sim":
        out = subprocess.run(_nldamp("run", "--backend", "sim", *common), capture_output=True, text=True, check=False)
        return json.loads(out.stdout), None
    ep = _endpoint()
    sim = subprocess.Popen(_nldamp("sim", "--realtime", "--rate", f"{rate:g}", "--ideal", "--listen", ep),
                           stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True,
                           env={**os.environ, "PYTHONUNBUFFERED": "1"})
    assert sim.stdout is not None and "ready" in sim.stdout.readline()
    try:
        out = subprocess.run(_nldamp("run", "--backend", "zenoh", "--connect", ep, *common),
                             capture_output=True, text=True, check=False)
    finally:
        sim.send_signal(signal.SIGTERM)
        sim_out, _ = sim.communicate(timeout=30)
    return json.loads(out.stdout), json.loads(sim_out.splitlines()[-1])


def line(kind: str, loop: dict[str, Any], sim: dict[str, Any] | None) -> str:
    c, p = loop["compute_us"], loop["period_error_us"]
    faults = ",".join(f["code"] for f in loop["faults"]) or "-"
    m = loop["metrics"]
    text = (f"  {kind:<7} compute {c['p50']:5.0f}/{c['p99']:5.0f} µs  period error {p['p50']:5.0f}/{p['p99']:5.0f} µs  "
            f"overruns {loop['overruns']:3d}  overshoot {m['overshoot_pct'] or 0:5.0f} %  faults {faults}")
    if sim is not None:
        r = sim.get("response_us", {"p50": float("nan"), "p99": float("nan")})
        text += (f"\n          simulator: response {r['p50']:5.0f}/{r['p99']:5.0f} µs, ticks missed {sim['missed']}"
                 f" of {loop['cycles']} cycles, late ticks {sim['late_ticks']}")
    return text


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--runs", type=int, default=3)
    ap.add_argument("--rates", default="1000,500")
    args = ap.parse_args()
    print(f"machine: {cpu_name()}, {os.cpu_count()} CPUs; figures p50/p99")
    for rate in (float(r) for r in args.rates.split(",")):
        print(f"{rate:g} Hz (period {1e6 / rate:.0f} µs), paper scenario 0.5 s, exact sensor")
        for i in range(args.runs):
            for backend in ("sim", "zenoh"):
                loop, sim = run(backend, rate)
                print(line("in-proc" if backend == "sim" else "zenoh", loop, sim), flush=True)
            if i + 1 < args.runs:
                print("  --")


if __name__ == "__main__":
    main()
