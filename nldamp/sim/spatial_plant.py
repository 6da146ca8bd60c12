"""The simulated plant in space: any URDF arm (a :class:`~nldamp.model.spatial.SpatialArm`) whose tool
may press on a flat workpiece (:class:`~nldamp.sim.plane_contact.PlaneContact`).

Eq. 1, M q̈ + C + G = τ − Jᵀ F_s, solved for q̈ by the articulated-body algorithm with the contact
reaction −F_s applied at the tool point (:mod:`nldamp.sim._aba`, compiled; equal to Pinocchio's
``aba`` to rounding), integrated by classic RK4 with a fixed step (0.1 ms by default) under τ held
over each :meth:`SpatialPlant.advance` call (zero-order hold from the controller).

Why RK4: it is what the planar plant (:mod:`nldamp.sim.plant`) uses, so the planar arm in this plant
compares like with like (tests/unit/test_spatial_plant.py: the same trajectory to rounding), and at
0.1 ms its error is far below what the study resolves (the contact's ω ≈ 100 rad/s: ωh = 0.01, an
energy error ≈ (ωh)⁶/72 per period of oscillation). A symplectic or implicit scheme would change the
planar results.

The same interface and error behaviour as :class:`~nldamp.sim.plant.Plant`: q, q̇, t, steps, the
contact wrench F_s (6,) (base axes, moment about the tool point), ``advance``, ``hold``; a bad
torque or step count is refused and a step that would leave the finite numbers is refused with the
state as it was.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike

from nldamp._jit import jit
from nldamp._validate import positive
from nldamp.errors import ConfigError, ModelError
from nldamp.model.base import Mat, Vec
from nldamp.model.spatial import SpatialArm
from nldamp.sim._aba import Chain, aba_into, workspace
from nldamp.sim.plane_contact import NO_CONTACT, PlaneContact
from nldamp.sim.plant import MAX_STEP, PlantSteps, joint_vector

__all__ = ["SpatialPlant"]


@jit
def _rk4(q0: Vec, qd0: Vec, tau: Vec, h: float, steps: int, cp: Vec, parent: np.ndarray, rot: Mat, pos: Mat,
         axis: Mat, prismatic: np.ndarray, armature: Vec, mass: Vec, com: Mat, inertia: Mat, gravity: Vec,
         tool_joint: int, tool_rot: Mat, tool_pos: Vec) -> tuple[Mat, Mat, Mat]:
    """``steps`` RK4 steps of size h of eq. 1; returns q, q̇ and F_s after each step."""
    n = q0.shape[0]
    out_q, out_qd, out_w = np.empty((steps, n)), np.empty((steps, n)), np.empty((steps, 6))
    work = workspace(n)
    kq, kv = np.empty((4, n)), np.empty((4, n))  # stage slopes of q and q̇
    q, qd = q0.copy(), qd0.copy()
    qs, qds, w = np.empty(n), np.empty(n), np.empty(6)
    frac = (0.0, 0.5, 0.5, 1.0)
    for s in range(steps):
        for st in range(4):
            for i in range(n):
                qs[i] = q[i] + frac[st] * h * (kq[st - 1, i] if st else 0.0)
                qds[i] = qd[i] + frac[st] * h * (kv[st - 1, i] if st else 0.0)
            aba_into(qs, qds, tau, cp, parent, rot, pos, axis, prismatic, armature, mass, com, inertia, gravity,
                     tool_joint, tool_rot, tool_pos, work, kv[st], w)
            if st == 0 and s > 0:  # the first stage is at the state after the previous step: its F_s
                out_w[s - 1] = w
            kq[st] = qds
        for i in range(n):
            q[i] += h / 6.0 * (kq[0, i] + 2.0 * kq[1, i] + 2.0 * kq[2, i] + kq[3, i])
            qd[i] += h / 6.0 * (kv[0, i] + 2.0 * kv[1, i] + 2.0 * kv[2, i] + kv[3, i])
        out_q[s] = q
        out_qd[s] = qd
    aba_into(q, qd, tau, cp, parent, rot, pos, axis, prismatic, armature, mass, com, inertia, gravity,
             tool_joint, tool_rot, tool_pos, work, kv[0], w)
    out_w[steps - 1] = w
    return out_q, out_qd, out_w


@jit
def _evaluate(q: Vec, qd: Vec, tau: Vec, cp: Vec, parent: np.ndarray, rot: Mat, pos: Mat, axis: Mat,
              prismatic: np.ndarray, armature: Vec, mass: Vec, com: Mat, inertia: Mat, gravity: Vec,
              tool_joint: int, tool_rot: Mat, tool_pos: Vec) -> tuple[Vec, Vec]:
    """(q̈, F_s) at one state under τ: the plant's wrench and the tests' window on the kernel."""
    n = q.shape[0]
    qdd, w = np.empty(n), np.empty(6)
    aba_into(q, qd, tau, cp, parent, rot, pos, axis, prismatic, armature, mass, com, inertia, gravity,
             tool_joint, tool_rot, tool_pos, workspace(n), qdd, w)
    return qdd, w


class SpatialPlant:
    """Arm + (optional) plane contact, advanced in fixed RK4 steps of ``dt`` [s] under a held torque."""

    def __init__(self, arm: SpatialArm, contact: PlaneContact | None, q0: ArrayLike,
                 qd0: ArrayLike | None = None, dt: float = MAX_STEP) -> None:
        self.arm = arm
        self.contact = contact
        self.dt = positive("dt", dt)
        if self.dt > MAX_STEP * (1 + 1e-9):
            raise ConfigError(f"plant step must be ≤ {MAX_STEP * 1e3:g} ms, got {dt * 1e3:g} ms")
        self._chain = Chain.from_model(arm.model, arm.tool_frame)
        self._args = self._chain.kernel_args()
        self._cp = NO_CONTACT.copy() if contact is None else contact.params()
        n = arm.n_joints
        self.q = joint_vector("q0", q0, n)
        self.qd = joint_vector("qd0", np.zeros(n) if qd0 is None else qd0, n)
        self.steps = 0
        self.wrench = self._wrench_at(self.q, self.qd)

    @property
    def t(self) -> float:
        return self.steps * self.dt

    def _wrench_at(self, q: Vec, qd: Vec) -> Vec:
        return _evaluate(q, qd, np.zeros_like(q), self._cp, *self._args)[1]

    def acceleration(self, tau: ArrayLike) -> Vec:
        """q̈ [rad/s²] of eq. 1 at the current state under τ [N m] (the contact included)."""
        return _evaluate(self.q, self.qd, self._torque(tau), self._cp, *self._args)[0]

    def tool_pose(self) -> tuple[Mat, Vec]:
        """(R_base_tool, p_base_tool [m]) of the current state."""
        return self.arm.tool_pose(self.q)

    def _torque(self, tau: ArrayLike) -> Vec:
        arr = np.ascontiguousarray(tau, dtype=float)
        if arr.shape != self.q.shape or not np.all(np.isfinite(arr)):
            raise ConfigError(f"torque must be {self.q.shape[0]} finite values, got {tau!r}")
        return arr

    def advance(self, tau: ArrayLike, steps: int) -> PlantSteps:
        """Hold τ [N m] for ``steps`` plant steps; return the samples after each (wrench (steps, 6))."""
        if int(steps) < 1:
            raise ConfigError(f"steps must be ≥ 1, got {steps!r}")
        tau = self._torque(tau)
        q, qd, w = _rk4(self.q, self.qd, tau, self.dt, int(steps), self._cp, *self._args)
        if not (np.all(np.isfinite(q[-1])) and np.all(np.isfinite(qd[-1])) and np.all(np.isfinite(w[-1]))):
            # the state stays as it was: NaN would propagate into every later read
            raise ModelError(f"the plant diverged under τ = {tau.tolist()} N m within {steps} steps from "
                             f"q = {self.q.tolist()}, q̇ = {self.qd.tolist()}: the step was not taken")
        t = (self.steps + 1 + np.arange(steps, dtype=float)) * self.dt
        self.steps += int(steps)
        self.q, self.qd, self.wrench = q[-1].copy(), qd[-1].copy(), w[-1].copy()
        return PlantSteps(t, q, qd, w)

    def hold(self, steps: int) -> PlantSteps:
        """Let ``steps`` plant steps pass with the joints braked: q fixed, q̇ = 0 (F_s then has no
        damping or friction part: the tool stands still)."""
        if int(steps) < 1:
            raise ConfigError(f"steps must be ≥ 1, got {steps!r}")
        self.qd = np.zeros_like(self.qd)
        self.wrench = self._wrench_at(self.q, self.qd)
        t = (self.steps + 1 + np.arange(steps, dtype=float)) * self.dt
        self.steps += int(steps)
        return PlantSteps(t, np.tile(self.q, (steps, 1)), np.zeros((steps, self.q.shape[0])),
                          np.tile(self.wrench, (steps, 1)))

