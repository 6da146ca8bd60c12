"""Speed of the SE(3) force controller on the UR5 and the Panda, beside Pinocchio's bare calls in the same run.

    python bench/spatial_control.py [--rounds N] [--cpu N] [--json] [--out DIR]

Figures, per arm (median and p99 over the individual timed calls):

a. SpatialForceController.step, the model evaluation included (terms=None): µs per call — the issue's goal is
   ≤ 40 µs. The UR5 with z FORCE and the other five axes POSITION (a square task); the Panda the same with a
   null-space posture (the dynamically consistent inverse). The paper's nonlinear-damping law at 1 kHz.
b. SpatialArm.terms(q, q̇) alone (what the step spends in Pinocchio and its wrapper).
c. Pinocchio's bare crba + nonLinearEffects + computeFrameJacobian(tool) for the same arm: the floor any
   Python controller on Pinocchio stands on.

Each round replays the same 1000 states (a smooth motion about q0 with a varying wrench) through every figure;
the rounds interleave the figures so that each ratio's two sides see the same load (bench/speed.py's method,
whose helpers this reuses). Writes spatial_control.md and .json to bench/out/ unless --out is given.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
from _machine import cpu_name
from speed import Case, Figure, _fmt, _goal_met, _log, _timed, _timer_overhead, measure

from nldamp.control.controller import PRESETS
from nldamp.control.force_loop import ForceLaw
from nldamp.control.position import inner_gains
from nldamp.control.spatial import AxisMode, PostureTask, SpatialForceController
from nldamp.model.robots import load_robot
from nldamp.model.spatial import SpatialArm

DEFAULT_OUT = Path(__file__).resolve().parent / "out"
RATE_HZ = 1000.0
LAW = "nonlinear_damping"
STATES = 1000
GOAL_US = 40.0
MODES = [AxisMode.POSITION, AxisMode.POSITION, AxisMode.FORCE] + [AxisMode.POSITION] * 3

Inputs = list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def states(arm: SpatialArm, q0: np.ndarray) -> Inputs:
    """(q, q̇, F_s, F_r): every joint swinging 0.1 rad about q0 at its own frequency, a wrench rising to 20 N."""
    n = arm.n_joints
    t = np.arange(STATES) / RATE_HZ
    w = 2 * np.pi * (0.5 + 0.1 * np.arange(n))
    f_ref = np.array([0.0, 0.0, 20.0, 0.0, 0.0, 0.0])
    out = []
    for ti in t:
        q, qd = q0 + 0.1 * np.sin(w * ti), 0.1 * w * np.cos(w * ti)
        f = np.array([0.5, -0.3, 20.0 * (1 - np.exp(-5 * ti)), 0.02, -0.01, 0.005])
        out.append((q, qd, f, f_ref))
    return out


def arm_cases(name: str) -> list[Case]:
    arm, q0 = load_robot(name)
    import pinocchio as pin  # extra pinocchio

    p = PRESETS[LAW]  # its gains are the same on every axis: the same on all six
    law = ForceLaw.make(p.ka[0], p.kv[0], p.damping.alpha[0], p.damping.sigma[0], n=6)
    inner = inner_gains(law.ka, 10_000.0, RATE_HZ, n=6).gains
    posture = PostureTask.make(q0, 25.0, 10.0) if arm.n_joints > 6 else None
    ctrl = SpatialForceController(arm, law, inner, 1.0 / RATE_HZ, MODES, posture=posture)
    inputs = states(arm, q0)
    qs = [(a[0], a[1]) for a in inputs]
    model, data = arm.model, arm.model.createData()
    fid = model.getFrameId(arm.tool_frame)
    world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def pin_bare(q: np.ndarray, qd: np.ndarray) -> None:
        pin.crba(model, data, q)
        pin.nonLinearEffects(model, data, q, qd)
        pin.computeFrameJacobian(model, data, q, fid, world)

    def run_ctrl() -> np.ndarray:
        ctrl.reset(inputs[0][0], np.zeros(arm.n_joints))
        return _timed(ctrl.step, inputs)

    task = "6 task rows, posture in the null space" if posture else "6 task rows"
    return [
        Case(f"{name}_step", f"{name}: SpatialForceController.step at {RATE_HZ:g} Hz, model included ({task})",
             run_ctrl),
        Case(f"{name}_terms", f"{name}: SpatialArm.terms(q, q̇)", lambda: _timed(arm.terms, qs)),
        Case(f"{name}_pin", f"{name}: Pinocchio crba + nonLinearEffects + computeFrameJacobian (bare)",
             lambda: _timed(pin_bare, qs)),
    ]


def ratios(f: dict[str, Figure]) -> list[dict[str, Any]]:
    out = []
    for name in ("ur5", "panda"):
        for label, num, den, goal in (
                (f"{name}: step µs (median)", f"{name}_step", None, f"≤ {GOAL_US:g}"),
                (f"{name}: step µs ÷ Pinocchio bare µs", f"{name}_step", f"{name}_pin", "—"),
                (f"{name}: SpatialArm.terms µs ÷ Pinocchio bare µs", f"{name}_terms", f"{name}_pin", "—"),
                (f"{name}: step µs − terms µs (the controller's own work)", f"{name}_step", f"-{name}_terms", "—")):
            if num not in f:
                continue
            if den is None:
                v = f[num].median
            elif den.startswith("-"):
                v = f[num].median - f[den[1:]].median
            else:
                v = f[num].median / f[den].median
            out.append({"ratio": label, "value": v, "goal": goal, "met": _goal_met(v, goal)})
    return out


def markdown(figs: list[Figure], rs: list[dict[str, Any]], notes: list[str]) -> str:
    lines = ["| figure | median | p99 (slow tail) | unit | calls |", "|---|---|---|---|---|"]
    for fg in figs:
        lines.append(f"| {fg.label} | {_fmt(fg.median)} | {_fmt(fg.p99)} | {fg.unit} | {fg.durations.size} |")
    lines += ["", "| ratio (medians, same run) | value | goal | met |", "|---|---|---|---|"]
    for r in rs:
        met = "—" if r["met"] is None else ("yes" if r["met"] else "**no**")
        lines.append(f"| {r['ratio']} | {_fmt(r['value'])} | {r['goal']} | {met} |")
    lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=10, help=f"interleaved rounds of {STATES} calls (default 10)")
    ap.add_argument("--cpu", type=int, default=None, help="pin this process to one CPU (Linux)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON instead of tables")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (default bench/out)")
    args = ap.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    load0, t0 = os.getloadavg(), time.perf_counter()
    _log("setting up the UR5 and the Panda …")
    cases = arm_cases("ur5") + arm_cases("panda")
    _log(f"measuring {len(cases)} figures in {args.rounds} interleaved rounds …")
    figs = measure(cases, max(1, args.rounds))
    by_key = {fg.key: fg for fg in figs}
    rs = ratios(by_key)
    notes = [f"CPU: {cpu_name()}; load average {load0[0]:.2f} at the start, {os.getloadavg()[0]:.2f} at the end; "
             f"timer overhead {_timer_overhead() * 1e9:.0f} ns per call (included); GC off while timing; "
             f"{time.perf_counter() - t0:.0f} s in all"]
    report = {"figures": [fg.to_dict() | {"key": fg.key} for fg in figs], "ratios": rs, "notes": notes}
    (args.out / "spatial_control.json").write_text(json.dumps(report, indent=2))
    md = markdown(figs, rs, notes)
    (args.out / "spatial_control.md").write_text(md)
    print(json.dumps(report, indent=2) if args.json else md)
    return 0


if __name__ == "__main__":
    sys.exit(main())
