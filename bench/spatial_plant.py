"""Real-time factor of the spatial plant (the Panda, 0.1 ms RK4) beside MuJoCo stepping the same URDF.

    python bench/spatial_plant.py [--robot panda|ur5] [--rounds N] [--json]

Figures, all as real-time factors (simulated s per wall s, one thread, τ held):

a. nldamp's SpatialPlant.advance(τ, HORIZON) (compiled ABA + RK4): free (τ = G(q0), from q̇0 = QD0)
   and in contact with a table pressed with 20 N (the normal spring, k_f = 10⁴ N/m; the same law
   MuJoCo is given) and, beside it, with the full law (d_f, k_τ, μ: the cost of friction and couple);
b. the simple version for reference: a Python loop of RK4 over ``pin.aba`` (τ − Jᵀ F_s, the
   contact from ``PlaneContact.wrench``), over SHORT steps;
c. MuJoCo on the same URDF (bench/_mujoco_urdf.py: inertias as written, RK4, 0.1 ms, contacts off,
   the table as a site-transmission spring): mj_step in a Python loop and mj_step(nstep) in one
   call (its bare C cost), free and in contact.

The machine is noisy (2 shared cores): the figures are measured in interleaved rounds and the best
of each kept, so that each ratio's two sides see the same load; compare the ratios, not the
absolute values across runs. The garbage collector is off while a measurement runs.
"""

from __future__ import annotations

import argparse
import gc
import json
import time
from collections.abc import Callable

import _mujoco_urdf as mju
import mujoco
import numpy as np
import pinocchio as pin
from _machine import cpu_name

from nldamp.model.base import Vec
from nldamp.model.spatial import SpatialArm
from nldamp.sim.plane_contact import PlaneContact
from nldamp.sim.plant import MAX_STEP
from nldamp.sim.spatial_plant import SpatialPlant

HORIZON = 10_000        #: steps per timed run of the compiled plant and MuJoCo (1 s simulated)
SHORT = 1_000           #: steps per timed run of the Python pin.aba loop
PRESS = 20.0            #: the table's normal force at q0 [N]
GOAL = 10.0             #: the issue's real-time factor goal


def table(arm: SpatialArm, q0: Vec, full: bool = False) -> PlaneContact:
    """A table under the tool (the tool's z axis is its face's normal at q0) pressed with PRESS N."""
    R, p = arm.tool_pose(q0)
    n = R[:, 2]
    extra = {"d_f": 50.0, "k_tau": 30.0, "mu": 0.3} if full else {}
    return PlaneContact(tuple(p - PRESS / 1e4 * n), tuple(n), k_f=1e4, **extra)  # type: ignore[arg-type]


def holding_torque(arm: SpatialArm, q0: Vec, contact: PlaneContact | None) -> Vec:
    t = arm.terms(q0, np.zeros(arm.n_joints))
    return t.nle if contact is None else t.nle + t.jacobian.T @ contact.wrench(t.rotation, t.position, np.zeros(3))


def pin_rk4(arm: SpatialArm, contact: PlaneContact | None, q: Vec, qd: Vec, tau: Vec, steps: int) -> Vec:
    """The simple plant: RK4 in Python over pin.aba, the contact's Jᵀ F_s subtracted from τ."""
    model, data = arm.model, arm.model.createData()
    fid = model.getFrameId(arm.tool_frame)
    world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED

    def accel(q: Vec, qd: Vec) -> Vec:
        if contact is None:
            return pin.aba(model, data, q, qd, tau)
        pin.forwardKinematics(model, data, q, qd)
        frame = pin.updateFramePlacement(model, data, fid)
        v = pin.getFrameVelocity(model, data, fid, world).linear
        F = contact.wrench(frame.rotation, frame.translation, v)
        if F[0] or F[1] or F[2]:
            J = pin.computeFrameJacobian(model, data, q, fid, world)
            return pin.aba(model, data, q, qd, tau - J.T @ F)
        return pin.aba(model, data, q, qd, tau)

    h = MAX_STEP
    for _ in range(steps):
        a1 = accel(q, qd)
        a2 = accel(q + 0.5 * h * qd, qd + 0.5 * h * a1)
        v2 = qd + 0.5 * h * a1
        a3 = accel(q + 0.5 * h * v2, qd + 0.5 * h * a2)
        v3 = qd + 0.5 * h * a2
        a4 = accel(q + h * v3, qd + h * a3)
        v4 = qd + h * a3
        q = q + h / 6.0 * (qd + 2.0 * v2 + 2.0 * v3 + v4)
        qd = qd + h / 6.0 * (a1 + 2.0 * a2 + 2.0 * a3 + a4)
    return q


def _timed(fn: Callable[[], None]) -> float:
    gc_was_on = gc.isenabled()
    gc.disable()
    try:
        t0 = time.perf_counter()
        fn()
        return time.perf_counter() - t0
    finally:
        if gc_was_on:
            gc.enable()


def runs(robot: str) -> dict[str, tuple[Callable[[], None], int]]:
    """Each figure's timed call and its number of plant steps."""
    arm, path, lock, q0 = mju.robot(robot)
    qd0 = np.full(arm.n_joints, 0.02)
    out: dict[str, tuple[Callable[[], None], int]] = {}
    for label, contact in (("free", None), ("contact", table(arm, q0)), ("contact_full_law", table(arm, q0, True))):
        tau = holding_torque(arm, q0, contact)
        plant = SpatialPlant(arm, contact, q0, qd0)

        def ours(plant: SpatialPlant = plant, tau: Vec = tau) -> None:
            plant.q, plant.qd = q0.copy(), qd0.copy()
            plant.advance(tau, HORIZON)

        out[f"nldamp_{label}"] = (ours, HORIZON)
        if label == "contact_full_law":
            continue

        def simple(contact: PlaneContact | None = contact, tau: Vec = tau) -> None:
            pin_rk4(arm, contact, q0.copy(), qd0.copy(), tau, SHORT)

        out[f"pin_aba_python_{label}"] = (simple, SHORT)
        model, data = mju.load(arm, path, lock, contact=contact)

        def reset(model: mujoco.MjModel = model, data: mujoco.MjData = data, tau: Vec = tau) -> None:
            mujoco.mj_resetData(model, data)
            data.qpos[:], data.qvel[:], data.qfrc_applied[:] = q0, qd0, tau

        def loop(model: mujoco.MjModel = model, data: mujoco.MjData = data,
                 reset: Callable[[], None] = reset) -> None:
            reset()
            step = mujoco.mj_step
            for _ in range(HORIZON):
                step(model, data)

        def nstep(model: mujoco.MjModel = model, data: mujoco.MjData = data,
                  reset: Callable[[], None] = reset) -> None:
            reset()
            mujoco.mj_step(model, data, HORIZON)

        out[f"mujoco_loop_{label}"] = (loop, HORIZON)
        out[f"mujoco_nstep_{label}"] = (nstep, HORIZON)
    return out


def measure(robot: str, rounds: int) -> dict[str, float]:
    """Real-time factor of each figure: the best of ``rounds`` interleaved rounds (after a warm-up)."""
    todo = runs(robot)
    for fn, _ in todo.values():
        fn()  # warm-up: compiles and fills caches
    best = dict.fromkeys(todo, float("inf"))
    for _ in range(rounds):
        for key, (fn, _) in todo.items():
            best[key] = min(best[key], _timed(fn))
    return {key: steps * MAX_STEP / best[key] for key, (_, steps) in todo.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--robot", choices=("panda", "ur5"), default="panda")
    ap.add_argument("--rounds", type=int, default=5)
    ap.add_argument("--json", action="store_true", help="print the figures as JSON only")
    args = ap.parse_args()
    rtf = measure(args.robot, args.rounds)
    if args.json:
        print(json.dumps({"robot": args.robot, "mujoco": mujoco.__version__, "real_time_factor": rtf}, indent=2))
        return
    print(f"{args.robot}: dt {MAX_STEP * 1e3:g} ms, RK4, one thread; MuJoCo {mujoco.__version__} on {cpu_name()}; "
          f"best of {args.rounds} interleaved rounds")
    for key, value in rtf.items():
        print(f"  {key:32s} real-time factor {value:8.2f}   ({1e6 * MAX_STEP / value:6.2f} µs/step)")
    for label in ("free", "contact"):
        ours = rtf[f"nldamp_{label}"]
        print(f"  {label}: nldamp ÷ MuJoCo mj_step loop {ours / rtf[f'mujoco_loop_{label}']:.2f}, "
              f"÷ mj_step(nstep) {ours / rtf[f'mujoco_nstep_{label}']:.2f}, "
              f"÷ Python pin.aba loop {ours / rtf[f'pin_aba_python_{label}']:.1f}; "
              f"goal ≥ {GOAL:g}× real time: {'met' if ours >= GOAL else 'NOT met'}")


if __name__ == "__main__":
    main()
