"""Speed of nldamp's simulator and controller, beside Pinocchio and MuJoCo measured in the same run.

    python bench/speed.py [--rounds N] [--cpu N] [--json] [--out DIR]

Figures (each measured several times; "median" and "p99" are over the individual timed calls):

a. real-time factor of one paper scenario run (nonlinear damping, controller at 1 kHz): 1.5 s / wall;
b. Plant.advance(τ, 1000) alone: plant steps (0.1 ms RK4) per second;
c. ForceController.step alone at 1 kHz, replaying the inputs of a closed-loop run: µs per call;
d. Pinocchio's bare M, C+G, J calls for the same arm, and nldamp's closed-form PAPER_ARM.terms;
e. MuJoCo stepping the same arm (RK4, 0.1 ms, no contacts): mj_step in a Python loop and, as its
   best case, mujoco.rollout (optional: skipped with the reason if ``import mujoco`` fails).

The machine is noisy (2 shared cores), so compare the ratios printed beside each figure, not the
absolute values across runs; the figures are measured in interleaved rounds so that each ratio's
two sides see the same load. The garbage collector is off while a measurement runs, as it would
be in a real-time loop. Writes speed.md and speed.json to bench/out/ unless --out is given.
"""

from __future__ import annotations

import argparse
import gc
import json
import math
import os
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from _machine import cpu_name

from nldamp.control.controller import PRESETS, ForceController
from nldamp.control.position import inner_gains
from nldamp.model.base import ArmModel
from nldamp.model.planar import PAPER_ARM, planar_terms
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, periods, simulate

DEFAULT_OUT = Path(__file__).resolve().parent / "out"
RATE_HZ = 1000.0
LAW = "nonlinear_damping"
CHUNK = 1000                          #: plant / MuJoCo steps per timed call
QD0 = np.array([0.2, -0.1, 0.1])      #: start velocity of the stepping benchmarks [rad/s]
CONTROLLER_GOAL_US = 30.0
RTF_GOAL = 10.0


def _log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


@dataclass
class Figure:
    """One measured figure: per-call durations [s] and how to present them."""

    key: str
    label: str
    durations: np.ndarray        #: seconds per timed call
    per_call: float = 1.0        #: work units per timed call (steps, simulated seconds, …)
    kind: str = "us"             #: "us" (µs per call), "rate" (units per second)
    unit: str = "µs/call"

    def value(self, q: float) -> float:
        d = float(np.percentile(self.durations, q))
        return d * 1e6 / self.per_call if self.kind == "us" else self.per_call / d

    @property
    def median(self) -> float:
        return self.value(50)

    @property
    def p99(self) -> float:
        """The slow tail: the 99th percentile of call durations, in the figure's unit."""
        return self.value(99)

    def to_dict(self) -> dict[str, Any]:
        return {"label": self.label, "unit": self.unit, "median": self.median, "p99": self.p99,
                "calls": int(self.durations.size), "per_call": self.per_call}


def _timed(fn: Callable[..., object], inputs: Iterable[Sequence[Any]]) -> np.ndarray:
    """Duration [s] of each call fn(*args), GC off."""
    clock = time.perf_counter_ns
    out = []
    gc_was = gc.isenabled()
    gc.disable()
    try:
        for args in inputs:
            t0 = clock()
            fn(*args)
            out.append(clock() - t0)
    finally:
        if gc_was:
            gc.enable()
    return np.array(out, dtype=float) * 1e-9


def _timer_overhead() -> float:
    """Median cost of one perf_counter_ns pair [s], the floor under every per-call figure."""
    clock = time.perf_counter_ns
    d = []
    for _ in range(20_000):
        t0 = clock()
        d.append(clock() - t0)
    return float(np.median(d)) * 1e-9


@dataclass
class Case:
    """A benchmark: ``run`` does one round of timed calls and returns their durations [s]."""

    key: str
    label: str
    run: Callable[[], np.ndarray]
    per_call: float = 1.0
    kind: str = "us"
    unit: str = "µs/call"


def measure(cases: list[Case], rounds: int) -> list[Figure]:
    """Warm every case up, then run them in ``rounds`` interleaved rounds.

    Interleaving puts every figure through the same spells of load from the shared host, so the
    ratios between figures stay meaningful when the absolute values drift.
    """
    for c in cases:
        c.run()  # warm-up: numba compiles (or loads its cache), caches fill; not recorded
    acc: dict[str, list[np.ndarray]] = {c.key: [] for c in cases}
    for r in range(rounds):
        _log(f"  round {r + 1}/{rounds}")
        for c in cases:
            acc[c.key].append(c.run())
    return [Figure(c.key, c.label, np.concatenate(acc[c.key]), c.per_call, c.kind, c.unit) for c in cases]


# --- a. real-time factor -------------------------------------------------------------------------

def rtf_case(runs: int) -> Case:
    scenario, law = Scenario(), PRESETS[LAW]
    return Case("rtf", f"real-time factor, Scenario() + {LAW} at {RATE_HZ:g} Hz "
                f"({scenario.duration:g} s simulated / wall)",
                lambda: _timed(lambda: simulate(scenario, law, RATE_HZ), [()] * runs),
                scenario.duration, "rate", "×")


# --- b. plant stepping ---------------------------------------------------------------------------

def plant_case(calls: int, steps: int, label: str = "") -> Case:
    scenario = Scenario()
    tau = PAPER_ARM.gravity(np.array(scenario.q0))

    def run() -> np.ndarray:
        # every call starts from the same state; the plants are built outside the timing
        plants = [(Plant(scenario.arm, scenario.workpiece, scenario.q0, QD0, dt=scenario.plant_dt),)
                  for _ in range(calls)]
        return _timed(lambda p: p.advance(tau, steps), plants)

    return Case(f"plant_{steps}", f"Plant.advance(τ, {steps}): 0.1 ms RK4 steps{label}", run, steps,
                "rate", "steps/s")


# --- c. controller -------------------------------------------------------------------------------

Inputs = list[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]


def record_inputs() -> tuple[Scenario, Inputs]:
    """(q, q̇, F_s, F_r) at every 1 kHz controller sample of the closed-loop paper scenario."""
    scenario = Scenario()
    law = PRESETS[LAW]
    period, steps = periods(scenario, RATE_HZ)
    ctrl = ForceController(scenario.arm, law, inner_gains(law.ka, scenario.k_f, RATE_HZ).gains, period)
    plant = Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt)
    ctrl.reset(plant.q, plant.qd)
    total = round(scenario.duration / scenario.plant_dt)
    f_ref = scenario.f_ref
    inputs = []
    while plant.steps < total:
        args = (plant.q.copy(), plant.qd.copy(), plant.wrench.copy(), f_ref)
        inputs.append(args)
        plant.advance(ctrl.step(*args).tau, min(steps, total - plant.steps))
    return scenario, inputs


def controller_case(scenario: Scenario, inputs: Inputs, model: ArmModel, key: str, label: str) -> Case:
    """One round replays the whole closed-loop run (1500 steps) from the controller's reset."""
    law = PRESETS[LAW]
    period, _ = periods(scenario, RATE_HZ)
    ctrl = ForceController(model, law, inner_gains(law.ka, scenario.k_f, RATE_HZ).gains, period)

    def run() -> np.ndarray:
        ctrl.reset(inputs[0][0], inputs[0][1])
        return _timed(ctrl.step, inputs)

    return Case(key, label, run)


# --- d. dynamics terms ---------------------------------------------------------------------------

def terms_cases(inputs: Inputs, pin_arm: Any) -> tuple[list[Case], dict[str, float]]:
    """One round evaluates each model along the recorded trajectory's (q, q̇)."""
    qs = [(a[0], a[1]) for a in inputs]
    m_, l_, g = np.array(PAPER_ARM.masses), np.array(PAPER_ARM.lengths), PAPER_ARM.gravity_accel
    fns: list[tuple[str, str, Callable[..., object]]] = [
        ("planar_terms", "PAPER_ARM.terms(q, q̇): closed form (numba), all of M, C, G, J, J̇q̇, pose",
         PAPER_ARM.terms),
        ("planar_kernel", "planar_terms kernel alone (numba call, no wrapper)",
         lambda q, qd: planar_terms(q, qd, m_, l_, g)),
    ]
    checks: dict[str, float] = {}
    if pin_arm is not None:
        import pinocchio as pin

        model, data = pin_arm._model, pin_arm._data
        fid = model.getFrameId("tool")
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

        def pin_bare(q: np.ndarray, qd: np.ndarray) -> None:
            pin.crba(model, data, q)
            pin.nonLinearEffects(model, data, q, qd)
            pin.computeJointJacobians(model, data, q)

        def pin_frame(q: np.ndarray, qd: np.ndarray) -> None:
            pin.crba(model, data, q)
            pin.nonLinearEffects(model, data, q, qd)
            pin.computeFrameJacobian(model, data, q, fid, world)

        fns = [
            ("pin_bare", "Pinocchio crba + nonLinearEffects + computeJointJacobians (bare M, C+G, J)",
             pin_bare),
            ("pin_frame", "Pinocchio crba + nonLinearEffects + computeFrameJacobian(tool)", pin_frame),
            ("pin_arm_terms", "PinocchioArm.terms(q, q̇) (nldamp's wrapper, as the controller uses it)",
             pin_arm.terms),
            *fns,
        ]
        # the two models must be the same arm
        dm = dc = 0.0
        for q, qd in qs:
            M = pin.crba(model, data, q)
            M = np.triu(M) + np.triu(M, 1).T
            nle = pin.nonLinearEffects(model, data, q, qd)
            t = PAPER_ARM.terms(q, qd)
            dm = max(dm, float(np.max(np.abs(M - t.mass))))
            dc = max(dc, float(np.max(np.abs(nle - (t.coriolis + t.gravity)))))
        checks = {"pin_vs_planar_max_abs_dM": dm, "pin_vs_planar_max_abs_dCG": dc}
    cases = [Case(key, label, (lambda fn=fn: _timed(fn, qs))) for key, label, fn in fns]
    return cases, checks


# --- e. MuJoCo -----------------------------------------------------------------------------------

def mujoco_cases(calls: int) -> tuple[list[Case], dict[str, Any]]:
    """MuJoCo stepping the same arm from the same state under the same held τ as the plant."""
    import _mujoco_arm
    import mujoco

    scenario = Scenario()
    q0 = np.array(scenario.q0)
    m, d = _mujoco_arm.load(PAPER_ARM, scenario.plant_dt)  # the same arm: M at q0 and C+G at (q0, QD0)
    dM = float(np.max(np.abs(_mujoco_arm.mass_matrix(m, d, q0) - PAPER_ARM.mass_matrix(q0))))
    t = PAPER_ARM.terms(q0, QD0)
    dCG = float(np.max(np.abs(_mujoco_arm.bias(m, d, q0, QD0) - (t.coriolis + t.gravity))))
    info: dict[str, Any] = {"mujoco_version": mujoco.__version__, "mujoco_vs_planar_max_abs_dM_at_q0": dM,
                            "mujoco_vs_planar_max_abs_dCG": dCG}
    tau = PAPER_ARM.gravity(q0)

    def start() -> None:
        mujoco.mj_resetData(m, d)
        d.qpos[:] = q0
        d.qvel[:] = QD0
        d.ctrl[:] = tau

    def loop() -> None:
        step = mujoco.mj_step
        for _ in range(CHUNK):
            step(m, d)

    def nstep() -> None:
        mujoco.mj_step(m, d, CHUNK)

    def each_from_start(fn: Callable[[], None]) -> Callable[[], np.ndarray]:
        def run() -> np.ndarray:
            out = []
            for _ in range(calls):
                start()
                out.append(_timed(fn, [()]))
            return np.concatenate(out)
        return run

    cases = [
        Case("mujoco_loop", f"MuJoCo mj_step(model, data) in a Python loop ({CHUNK} calls)",
             each_from_start(loop), CHUNK, "rate", "steps/s"),
        Case("mujoco_nstep", f"MuJoCo mj_step(model, data, nstep={CHUNK}) (one call)",
             each_from_start(nstep), CHUNK, "rate", "steps/s"),
    ]
    try:
        from mujoco import rollout
    except ImportError as exc:
        info["rollout_skipped"] = f"mujoco.rollout unavailable: {exc}"
        return cases, info
    start()
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(m, spec))
    mujoco.mj_getState(m, d, state0, spec)
    ctrl = tau.reshape(1, 1, -1).copy()
    traj = np.empty((1, CHUNK, state0.size))
    sens = np.empty((1, CHUNK, m.nsensordata))

    def roll() -> None:
        rollout.rollout(m, d, state0[None], ctrl, nstep=CHUNK, state=traj, sensordata=sens)

    # rollout and the stepping loop must agree: same model, same start
    roll()
    start()
    loop()
    info["rollout_vs_loop_max_abs_dq"] = float(np.max(np.abs(traj[0, -1, 1:1 + m.nq] - d.qpos)))
    cases.append(Case("mujoco_rollout", f"MuJoCo mujoco.rollout(nstep={CHUNK}) (its best case)",
                      lambda: _timed(roll, [()] * calls), CHUNK, "rate", "steps/s"))
    return cases, info


# --- report --------------------------------------------------------------------------------------

def _fmt(x: float | None) -> str:
    if x is None:
        return "—"
    if abs(x) >= 1000:
        return f"{x:,.0f}"
    return f"{x:.3g}" if abs(x) < 100 else f"{x:.0f}"


def ratios(f: dict[str, Figure]) -> list[dict[str, Any]]:
    """The figures against their references from the same run, with the goals from the brief.

    A row is left out when one of its figures was skipped (no Pinocchio or no MuJoCo).
    """
    out = []

    def add(name: str, goal: str, num: str, den: str | None = None) -> None:
        if num in f and (den is None or den in f):
            v = f[num].median if den is None else f[num].median / f[den].median
            out.append({"ratio": name, "value": v, "goal": goal, "met": _goal_met(v, goal)})

    add("plant steps/s ÷ MuJoCo mj_step loop steps/s", "≥ 1", "plant_1000", "mujoco_loop")
    add("plant steps/s ÷ MuJoCo rollout steps/s (its best case)", "≥ 1", "plant_1000", "mujoco_rollout")
    add("real-time factor at 1 kHz (simulated s ÷ wall s)", f"≥ {RTF_GOAL:g}", "rtf")
    add("controller step µs (median)", f"≤ {CONTROLLER_GOAL_US:g}", "controller")
    add("controller step µs ÷ Pinocchio bare M, C+G, J µs", "—", "controller", "pin_bare")
    add("PAPER_ARM.terms µs ÷ Pinocchio bare M, C+G, J µs", "—", "planar_terms", "pin_bare")
    add("PinocchioArm.terms µs ÷ Pinocchio bare M, C+G, J µs", "—", "pin_arm_terms", "pin_bare")
    add("controller (Pinocchio model) µs ÷ controller (closed form) µs", "—", "controller_pin", "controller")
    return out


def _goal_met(value: float, goal: str) -> bool | None:
    if goal.startswith("≥"):
        return value >= float(goal[1:])
    if goal.startswith("≤"):
        return value <= float(goal[1:])
    return None


def markdown(figs: list[Figure], rs: list[dict[str, Any]], notes: list[str]) -> str:
    lines = ["| figure | median | p99 (slow tail) | unit | calls |", "|---|---|---|---|---|"]
    for fg in figs:
        lines.append(f"| {fg.label} | {_fmt(fg.median)} | {_fmt(fg.p99)} | {fg.unit} | {fg.durations.size} |")
    lines += ["", "| ratio (medians, same run) | value | goal | met |", "|---|---|---|---|"]
    for r in rs:
        met = "—" if r["met"] is None else ("yes" if r["met"] else "**no**")
        lines.append(f"| {r['ratio']} | {_fmt(r['value'])} | {r['goal']} | {met} |")
    if notes:
        lines += [""] + [f"- {n}" for n in notes]
    return "\n".join(lines) + "\n"



def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--rounds", type=int, default=16,
                    help="interleaved measurement rounds (default 16); one round = 2 scenario runs, "
                         "60 + 600 plant calls, one replay of the 1500-step run per controller and "
                         "model, 10 MuJoCo calls per mode")
    ap.add_argument("--cpu", type=int, default=None, help="pin this process to one CPU (Linux)")
    ap.add_argument("--json", action="store_true", help="print the figures as JSON instead of tables")
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT, help="output directory (default bench/out)")
    args = ap.parse_args(argv)
    rounds = max(1, args.rounds)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)
    if args.cpu is not None:
        os.sched_setaffinity(0, {args.cpu})
    t_start = time.perf_counter()
    load0 = os.getloadavg()
    notes: list[str] = []
    info: dict[str, Any] = {}

    _log("setting up (recording the closed-loop inputs, building the reference models) …")
    scenario, inputs = record_inputs()
    cases = [rtf_case(2), plant_case(60, CHUNK),
             plant_case(600, 10, " (the 1 kHz pattern: one call per control period)"),
             controller_case(scenario, inputs, PAPER_ARM, "controller",
                             f"ForceController.step at {RATE_HZ:g} Hz (closed-form model)")]
    try:
        from nldamp.model.pinocchio_arm import PinocchioArm

        pin_arm: Any = PinocchioArm.from_planar(PAPER_ARM)
    except Exception as exc:  # Pinocchio is optional for nldamp
        pin_arm = None
        notes.append(f"Pinocchio reference skipped: {type(exc).__name__}: {exc}")
    if pin_arm is not None:
        cases.append(controller_case(scenario, inputs, pin_arm, "controller_pin",
                                     f"ForceController.step at {RATE_HZ:g} Hz (PinocchioArm model)"))
    term_cases, checks = terms_cases(inputs, pin_arm)
    cases += term_cases
    info.update(checks)
    try:
        import mujoco  # noqa: F401
    except ImportError as exc:
        notes.append(f"MuJoCo reference skipped: import mujoco failed ({exc})")
    else:
        mj_cases, mj_info = mujoco_cases(10)
        cases += mj_cases
        info.update(mj_info)
        notes.append(f"MuJoCo {mj_info['mujoco_version']} model = the same arm: max |M_mujoco − "
                     f"PAPER_ARM.mass_matrix| at q0 = {mj_info['mujoco_vs_planar_max_abs_dM_at_q0']:.2e} "
                     f"kg m² (_mujoco_arm.INERTIA per body), max |Δ(C+G)| at (q0, {QD0.tolist()}) = "
                     f"{mj_info['mujoco_vs_planar_max_abs_dCG']:.2e} N m; rollout vs mj_step loop after "
                     f"{CHUNK} steps: max |Δq| = {mj_info.get('rollout_vs_loop_max_abs_dq', math.nan):.1e}")
        if "rollout_skipped" in mj_info:
            notes.append(mj_info["rollout_skipped"])
    if checks:
        notes.append(f"Pinocchio model = the same arm: max |ΔM| = {checks['pin_vs_planar_max_abs_dM']:.1e}, "
                     f"max |Δ(C+G)| = {checks['pin_vs_planar_max_abs_dCG']:.1e} over the recorded trajectory")

    _log(f"measuring {len(cases)} figures in {rounds} interleaved rounds …")
    figs = measure(cases, rounds)

    overhead = _timer_overhead()
    notes.append(f"timer floor: one perf_counter_ns pair costs {overhead * 1e6:.3f} µs (included in µs/call)")
    notes.append("docs/benchmarks.md reference figures for this machine: Pinocchio M, C+G, J ≈ 4 µs; a naive numpy "
                 "version ≈ 150 µs; MuJoCo RK4 0.1 ms ≈ 110,000 steps/s on one core")
    wall = time.perf_counter() - t_start
    load1 = os.getloadavg()
    notes.append(f"load average {load0[0]:.2f} at start, {load1[0]:.2f} at end; {os.cpu_count()} CPUs "
                 f"({cpu_name()}); {rounds} rounds; whole benchmark {wall:.1f} s")

    rs = ratios({fg.key: fg for fg in figs})
    env: dict[str, Any] = {"python": sys.version.split()[0], "numpy": np.__version__, "cpu": cpu_name(),
                           "cpus": os.cpu_count(), "loadavg_start": load0[0], "loadavg_end": load1[0]}
    for mod in ("numba", "pinocchio", "mujoco"):
        try:
            env[mod] = __import__(mod).__version__
        except ImportError:
            env[mod] = None
    payload = {"figures": {fg.key: fg.to_dict() for fg in figs}, "ratios": rs, "checks": info,
               "notes": notes, "env": env, "rounds": rounds, "timer_overhead_s": overhead,
               "wall_time_s": wall}
    table = markdown(figs, rs, notes)
    (out / "speed.md").write_text(table)
    (out / "speed.json").write_text(json.dumps(payload, indent=2, ensure_ascii=False) + "\n")
    if args.json:
        print(json.dumps(payload, indent=2, ensure_ascii=False))
    else:
        print(table)
        print(f"wrote {out / 'speed.md'}, {out / 'speed.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
