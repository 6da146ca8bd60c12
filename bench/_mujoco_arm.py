"""The paper's planar arm in MuJoCo, as the reference for the batch simulator's stepping speed.

    python bench/_mujoco_arm.py [--seconds S]     # prints the same-arm check and the step rates

Modelled (:func:`mjcf`): three hinges about z; link i carries a body of mass m_i at its distal
end with a diagonal inertia of INERTIA = 1e-9 kg m² (MuJoCo needs a positive definite inertia;
this adds ≤ 3e-9 kg m² to M(q), whose smallest diagonal entry is m_3 l_3² = 2.16 kg m², so M
matches the closed-form point-mass model to ~1e-9 relative); gravity (0, −9.81, 0); no joint
damping, armature, friction or limits; contacts disabled; classic RK4 at the plant's 0.1 ms step;
τ through motors of gear 1 whose ctrl is held between steps (the plant's zero-order hold).

Contact: the headline figures are the free arm (no workpiece: nothing the tool touches). Given
a ``workpiece``, :func:`mjcf` adds the flat workpiece of nldamp.sim.contact without MuJoCo's
collision pipeline (whose soft contact is an acceleration-level constraint, not a k_f·d
spring): the normal spring is a ``general`` actuator on a site transmission (tool site against
a reference site on the surface, gear = n, so its length is the penetration d) with affine
bias −k_f·d and forcerange (−∞, 0], i.e. exactly F = k_f·d·n while d > 0 and nothing otherwise;
τ_z = k_τ(φ − φ_n) is a fixed tendon φ = q1 + q2 + q3 with stiffness k_τ and springlength φ_n.
Not modelled: the tendon spring acts also when the tool is off the surface (ours only while
d > 0), so the variant is faithful while in contact only. Its cost does not depend on the state.

Rates (:func:`mujoco_step_rates`), all in plant steps per second on one thread: (a) mj_step in a
Python loop, (b) mujoco.rollout on the calling thread (C loop, state recorded every step), (c)
mj_step(model, data, nstep) in one call (C loop, nothing recorded): MuJoCo's bare cost of one
RK4 step of this arm, the fairest single-trajectory reference.
"""

from __future__ import annotations

import argparse
import gc
import time
from collections.abc import Callable

import mujoco
import numpy as np
from mujoco import rollout

from nldamp.model.base import Mat, Vec
from nldamp.model.planar import PAPER_ARM, PlanarArm
from nldamp.sim.contact import FlatWorkpiece
from nldamp.sim.plant import MAX_STEP, Plant
from nldamp.sim.scenario import Scenario

INERTIA = 1e-9                          #: diagonal inertia of each point-mass body [kg m²]
QD0 = np.array([0.2, -0.1, 0.1])        #: start velocity of the free arm [rad/s]
CONTACT_QD0 = 0.1 * QD0                 #: start velocity in contact: stays on the surface for 0.2 s
HORIZON = 20_000                        #: steps per timed run (2 s simulated at 0.1 ms)


def mjcf(arm: PlanarArm = PAPER_ARM, dt: float = MAX_STEP, workpiece: FlatWorkpiece | None = None) -> str:
    """The arm (and optionally the workpiece contact) in MJCF; see the module docstring."""
    n = arm.n_joints
    inner = ""
    for i in range(n - 1, -1, -1):
        pos = 0.0 if i == 0 else arm.lengths[i - 1]
        tool = f'<site name="tool" pos="{arm.lengths[i]!r} 0 0"/>' if i == n - 1 else ""
        inner = (f'<body name="link{i + 1}" pos="{pos!r} 0 0">'
                 f'<joint name="q{i + 1}" type="hinge" axis="0 0 1"/>'
                 f'<inertial pos="{arm.lengths[i]!r} 0 0" mass="{arm.masses[i]!r}" '
                 f'diaginertia="{INERTIA!r} {INERTIA!r} {INERTIA!r}"/>{tool}{inner}</body>')
    actuators = "".join(f'<motor joint="q{i + 1}" gear="1"/>' for i in range(n))
    world = tendons = ""
    if workpiece is not None:
        (nx, ny), (px, py) = (float(c) for c in workpiece.normal), workpiece.point
        world = f'<site name="surface" pos="{px!r} {py!r} 0"/>'
        actuators += (f'<general name="normal_spring" site="tool" refsite="surface" '
                      f'gear="{nx!r} {ny!r} 0 0 0 0" gainprm="0" biastype="affine" '
                      f'biasprm="0 {-workpiece.k_f!r} 0" forcelimited="true" forcerange="-1e12 0"/>')
        joints = "".join(f'<joint joint="q{i + 1}" coef="1"/>' for i in range(n))
        tendons = (f'<tendon><fixed name="phi" stiffness="{workpiece.k_tau!r}" '
                   f'springlength="{workpiece.normal_angle!r}">{joints}</fixed></tendon>')
    return (f'<mujoco model="paper_arm"><option timestep="{dt!r}" integrator="RK4" '
            f'gravity="0 {-arm.gravity_accel!r} 0"><flag contact="disable"/></option>'
            f"<worldbody>{world}{inner}</worldbody>{tendons}<actuator>{actuators}</actuator></mujoco>")


def load(arm: PlanarArm = PAPER_ARM, dt: float = MAX_STEP,
         workpiece: FlatWorkpiece | None = None) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """Compiled model and a fresh data of :func:`mjcf`."""
    model = mujoco.MjModel.from_xml_string(mjcf(arm, dt, workpiece))
    return model, mujoco.MjData(model)


def mass_matrix(model: mujoco.MjModel, data: mujoco.MjData, q: Vec) -> Mat:
    """MuJoCo's dense M(q) (mj_forward, then mj_fullM); leaves data at (q, q̇ = 0)."""
    data.qpos[:], data.qvel[:] = q, 0.0
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)  # MuJoCo ≥ 3.4 signature (m, d, dst)
    return M


def bias(model: mujoco.MjModel, data: mujoco.MjData, q: Vec, qd: Vec) -> Vec:
    """MuJoCo's qfrc_bias = C(q, q̇) + G(q) at (q, q̇)."""
    data.qpos[:], data.qvel[:] = q, qd
    mujoco.mj_forward(model, data)
    return np.array(data.qfrc_bias)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """max |a − b| / max |b|: relative to the size of the reference, not entry by entry."""
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def same_arm_check(arm: PlanarArm = PAPER_ARM, samples: int = 200, seed: int = 0) -> dict[str, float]:
    """Max relative differences of M and C + G, MuJoCo against ``arm.terms``, at random (q, q̇)
    with q ∈ [−π, π]³ and q̇ ∈ [−3, 3]³ rad/s."""
    model, data = load(arm)
    rng = np.random.default_rng(seed)
    dM = dCG = 0.0
    for _ in range(samples):
        q, qd = rng.uniform(-np.pi, np.pi, arm.n_joints), rng.uniform(-3.0, 3.0, arm.n_joints)
        t = arm.terms(q, qd)
        dM = max(dM, _rel(mass_matrix(model, data, q), t.mass))
        dCG = max(dCG, _rel(bias(model, data, q, qd), t.coriolis + t.gravity))
    return {"mass_matrix_max_rel": dM, "bias_max_rel": dCG}


def contact_setup(press: float | None = None) -> tuple[Vec, Vec, FlatWorkpiece]:
    """(q0, τ, workpiece): the scenario's q0 and surface normal, the surface moved so that the
    tool presses on it with ``press`` N (default: the scenario's 20 N), τ = G + Jᵀ F_s at q0."""
    sc = Scenario()
    q0 = np.array(sc.q0)
    t = sc.arm.terms(q0, np.zeros(sc.arm.n_joints))
    n = sc.normal
    depth = (sc.force if press is None else press) / sc.k_f
    wp = FlatWorkpiece(sc.workpiece.normal_angle, (float(t.pose[0] - depth * n[0]), float(t.pose[1] - depth * n[1])),
                       sc.k_f, sc.k_tau)
    return q0, t.gravity + t.jacobian.T @ wp.wrench(t.pose), wp


def trajectory_check(contact: bool = False, steps: int = 2000) -> float:
    """Max |Δq| [rad] between MuJoCo and nldamp's Plant after ``steps`` RK4 steps from the same
    start under the same held τ: the free arm from (q0, QD0) under G(q0), or with ``contact``
    the arm pressing on the workpiece of :func:`contact_setup` from (q0, CONTACT_QD0)."""
    q0, tau, wp = contact_setup()
    mj_wp: FlatWorkpiece | None = wp
    qd0 = CONTACT_QD0
    if not contact:  # nldamp's plant needs a workpiece: put it out of reach
        tau, wp, mj_wp, qd0 = PAPER_ARM.gravity(q0), FlatWorkpiece(0.0, (100.0, 0.0)), None, QD0
    model, data = load(workpiece=mj_wp)
    data.qpos[:], data.qvel[:], data.ctrl[:PAPER_ARM.n_joints] = q0, qd0, tau
    mujoco.mj_step(model, data, steps)
    ours = Plant(PAPER_ARM, wp, q0, qd0).advance(tau, steps)
    return float(np.max(np.abs(ours.q[-1] - data.qpos)))


def _best_rate(run: Callable[[], float], steps: int, budget: float, min_repeats: int = 3) -> float:
    """Steps per second of the fastest of repeated ``run`` calls (each returns its own seconds)
    after one warm-up call, repeating until ``budget`` seconds have passed; gc off meanwhile."""
    run()
    best, spent, repeats = float("inf"), 0.0, 0
    gc_was_on = gc.isenabled()
    gc.disable()
    try:
        while repeats < min_repeats or spent < budget:
            dt = run()
            best, spent, repeats = min(best, dt), spent + dt, repeats + 1
    finally:
        if gc_was_on:
            gc.enable()
    return steps / best


def _rates(workpiece: FlatWorkpiece | None, q0: Vec, qd0: Vec, tau: Vec, budget: float) -> dict[str, float]:
    model, data = load(workpiece=workpiece)
    ctrl = np.zeros(model.nu)
    ctrl[:tau.size] = tau  # the contact actuator, if any, takes no control

    def reset() -> None:
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = q0, qd0, ctrl

    def loop() -> float:
        reset()
        step = mujoco.mj_step
        t0 = time.perf_counter()
        for _ in range(HORIZON):
            step(model, data)
        return time.perf_counter() - t0

    def nstep() -> float:
        reset()
        t0 = time.perf_counter()
        mujoco.mj_step(model, data, HORIZON)
        return time.perf_counter() - t0

    reset()
    spec = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty((1, mujoco.mj_stateSize(model, spec)))
    mujoco.mj_getState(model, data, state0[0], spec)
    controls = np.tile(ctrl, (1, HORIZON, 1))                  # (nbatch, nstep, nu): τ held
    states = np.empty((1, HORIZON, state0.shape[1]))
    sensors = np.empty((1, HORIZON, model.nsensordata))
    roller = rollout.Rollout(nthread=0)                         # 0: runs on the calling thread

    def roll() -> float:
        t0 = time.perf_counter()
        roller.rollout(model, data, state0, controls, nstep=HORIZON, state=states, sensordata=sensors)
        return time.perf_counter() - t0

    try:
        return {"mj_step_loop_steps_per_s": _best_rate(loop, HORIZON, budget),
                "rollout_1thread_steps_per_s": _best_rate(roll, HORIZON, budget),
                "mj_step_nstep_steps_per_s": _best_rate(nstep, HORIZON, budget)}
    finally:
        roller.close()


def mujoco_step_rates(seconds: float = 2.0, contact: bool = False) -> dict[str, float]:
    """MuJoCo plant steps per second of the arm, one thread, dt 0.1 ms, RK4, τ held.

    Keys (values in steps/s): ``mj_step_loop_steps_per_s`` (a: Python loop of mj_step),
    ``rollout_1thread_steps_per_s`` (b: mujoco.rollout over HORIZON steps, on the calling
    thread), ``mj_step_nstep_steps_per_s`` (c: one mj_step(nstep=HORIZON) call). The free arm
    starts at the scenario's q0 with q̇ = QD0 under the gravity-holding torque G(q0). With
    ``contact``, the same three with a ``contact_`` prefix are added: the arm pressing 20 N on
    the workpiece (see :func:`contact_setup`). ``seconds`` is the total timing budget, roughly.
    """
    q0, tau_c, wp = contact_setup()
    budget = seconds / (6 if contact else 3)
    rates = _rates(None, q0, QD0, PAPER_ARM.gravity(q0), budget)
    if contact:
        rates |= {f"contact_{k}": v for k, v in _rates(wp, q0, CONTACT_QD0, tau_c, budget).items()}
    return rates


def plant_step_rate(seconds: float = 0.5) -> float:
    """Same-run reference: nldamp's Plant.advance (numba RK4, one parameter set, contact law
    included) pressing on the workpiece of :func:`contact_setup`, steps/s."""
    q0, tau, wp = contact_setup()
    plant = Plant(PAPER_ARM, wp, q0, CONTACT_QD0)

    def run() -> float:
        plant.q, plant.qd = q0.copy(), CONTACT_QD0.copy()
        t0 = time.perf_counter()
        plant.advance(tau, HORIZON)
        return time.perf_counter() - t0

    return _best_rate(run, HORIZON, seconds)


def main() -> None:
    from _machine import cpu_name  # a sibling in bench/, on sys.path when run as a script

    ap = argparse.ArgumentParser(description=__doc__.split("\n", 1)[0])
    ap.add_argument("--seconds", type=float, default=2.0, help="timing budget of the MuJoCo rates [s]")
    args = ap.parse_args()
    print(f"MuJoCo {mujoco.__version__} on {cpu_name()}; dt {MAX_STEP * 1e3:g} ms, RK4, one thread")
    chk = same_arm_check()
    print(f"same arm, 200 random (q, q̇): M max rel diff {chk['mass_matrix_max_rel']:.2e}, "
          f"C+G (qfrc_bias) max rel diff {chk['bias_max_rel']:.2e}")
    print(f"trajectory vs nldamp Plant after 2000 steps: free max |Δq| {trajectory_check():.2e} rad, "
          f"in contact {trajectory_check(contact=True):.2e} rad")
    ref = plant_step_rate()
    print(f"reference: nldamp Plant.advance({HORIZON}) {ref:,.0f} steps/s (same run)")
    for key, rate in mujoco_step_rates(args.seconds, contact=True).items():
        print(f"  {key:40s} {rate:12,.0f}   plant ÷ this = {ref / rate:.2f}")


if __name__ == "__main__":
    main()
