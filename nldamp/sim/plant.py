"""The simulated plant: a planar point-mass arm in contact with a flat workpiece.

Eq. 1, M q̈ + C + G = τ − Jᵀ F_s, with F_s from :mod:`nldamp.sim.contact`, integrated by classic
RK4 with a fixed step (0.1 ms by default). τ is held constant over each call of :meth:`Plant.advance`
(zero-order hold from the controller). The inner loop is compiled with numba: one 0.1 ms step
costs about a microsecond, so a simulation runs far faster than real time.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import ArrayLike

from nldamp._jit import jit
from nldamp._validate import positive
from nldamp.errors import ConfigError, ModelError
from nldamp.model.base import Mat, Vec
from nldamp.model.planar import PlanarArm, terms_into, workspace
from nldamp.sim.contact import FlatWorkpiece, contact_wrench

#: the largest plant step the study allows [s]
MAX_STEP = 1e-4


@jit
def _cholesky_solve(M: Mat, b: Vec, L: Mat, x: Vec) -> None:
    """x = M⁻¹ b for symmetric positive definite M, in place (L is scratch)."""
    n = b.shape[0]
    for i in range(n):
        for j in range(i + 1):
            acc = M[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = np.sqrt(acc) if i == j else acc / L[j, j]
    for i in range(n):
        acc = b[i]
        for k in range(i):
            acc -= L[i, k] * x[k]
        x[i] = acc / L[i, i]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for k in range(i + 1, n):
            acc -= L[k, i] * x[k]
        x[i] = acc / L[i, i]


@jit
def _rk4(q0: Vec, qd0: Vec, tau: Vec, h: float, steps: int, m: Vec, lengths: Vec, g: float,
         cp: Vec) -> tuple[Mat, Mat, Mat]:
    """``steps`` RK4 steps of size h of eq. 1; returns q, q̇ and F_s after each step."""
    n = q0.shape[0]
    out_q, out_qd, out_w = np.empty((steps, n)), np.empty((steps, n)), np.empty((steps, 3))
    work = workspace(n)
    pose, J, jdqd = np.empty(3), np.empty((3, n)), np.empty(3)
    M, C, G, L = np.empty((n, n)), np.empty(n), np.empty(n), np.empty((n, n))
    rhs = np.empty(n)
    kq, kv = np.empty((4, n)), np.empty((4, n))  # stage slopes of q and q̇
    q, qd = q0.copy(), qd0.copy()
    qs, qds = np.empty(n), np.empty(n)             # stage state
    frac = (0.0, 0.5, 0.5, 1.0)
    for s in range(steps):
        for st in range(4):
            for i in range(n):
                qs[i] = q[i] + frac[st] * h * (kq[st - 1, i] if st else 0.0)
                qds[i] = qd[i] + frac[st] * h * (kv[st - 1, i] if st else 0.0)
            terms_into(qs, qds, m, lengths, g, work, pose, J, jdqd, M, C, G)
            fx, fy, tz = contact_wrench(pose[0], pose[1], pose[2], cp)
            for i in range(n):
                rhs[i] = tau[i] - C[i] - G[i] - (J[0, i] * fx + J[1, i] * fy + J[2, i] * tz)
            _cholesky_solve(M, rhs, L, kv[st])
            kq[st] = qds
        for i in range(n):
            q[i] += h / 6.0 * (kq[0, i] + 2.0 * kq[1, i] + 2.0 * kq[2, i] + kq[3, i])
            qd[i] += h / 6.0 * (kv[0, i] + 2.0 * kv[1, i] + 2.0 * kv[2, i] + kv[3, i])
        terms_into(q, qd, m, lengths, g, work, pose, J, jdqd, M, C, G)
        out_w[s, 0], out_w[s, 1], out_w[s, 2] = contact_wrench(pose[0], pose[1], pose[2], cp)
        out_q[s] = q
        out_qd[s] = qd
    return out_q, out_qd, out_w


class WrenchSensor(Protocol):
    """What the controller's F/T sensor reports, given the true contact wrench at time t.

    The hook where sensor noise, bias, delay and dropouts are modelled.
    """

    def measure(self, t: float, wrench: Vec) -> Vec: ...


class IdealSensor:
    """The controller sees the plant's contact wrench exactly."""

    def measure(self, t: float, wrench: Vec) -> Vec:
        return wrench


@dataclass(frozen=True, slots=True)
class PlantSteps:
    """Samples of the plant after each step of one :meth:`Plant.advance` call."""

    t: Vec          #: [s]
    q: Mat          #: [rad]
    qd: Mat         #: [rad/s]
    wrench: Mat     #: F_s = (F_x, F_y, τ_z) [N, N, N m]


class Plant:
    """Arm + workpiece, advanced in fixed RK4 steps of ``dt`` [s] under a held torque."""

    def __init__(self, arm: PlanarArm, workpiece: FlatWorkpiece, q0: ArrayLike,
                 qd0: ArrayLike | None = None, dt: float = MAX_STEP) -> None:
        self.arm = arm
        self.workpiece = workpiece
        self.dt = positive("dt", dt)
        if self.dt > MAX_STEP * (1 + 1e-9):
            raise ConfigError(f"plant step must be ≤ {MAX_STEP * 1e3:g} ms, got {dt * 1e3:g} ms")
        n = arm.n_joints
        self._m = np.array(arm.masses)
        self._l = np.array(arm.lengths)
        self._cp = workpiece.params()
        self.q = joint_vector("q0", q0, n)
        self.qd = joint_vector("qd0", np.zeros(n) if qd0 is None else qd0, n)
        self.steps = 0
        self.wrench = workpiece.wrench(arm.pose(self.q))

    @property
    def t(self) -> float:
        return self.steps * self.dt

    def advance(self, tau: Vec, steps: int) -> PlantSteps:
        """Hold τ [N m] for ``steps`` plant steps; return the samples after each."""
        if int(steps) < 1:
            raise ConfigError(f"steps must be ≥ 1, got {steps!r}")
        tau = np.ascontiguousarray(tau, dtype=float)
        if tau.shape != self.q.shape or not np.all(np.isfinite(tau)):
            raise ConfigError(f"torque must be {self.q.shape[0]} finite values, got {tau!r}")
        q, qd, w = _rk4(self.q, self.qd, tau, self.dt, steps, self._m, self._l,
                        self.arm.gravity_accel, self._cp)
        if not (np.all(np.isfinite(q[-1])) and np.all(np.isfinite(qd[-1])) and np.all(np.isfinite(w[-1]))):
            # the state stays as it was: a plant that has left the finite numbers cannot come back
            # (NaN propagates), and would answer every later read with NaN
            raise ModelError(f"the plant diverged under τ = {tau.tolist()} N m within {steps} steps from "
                             f"q = {self.q.tolist()}, q̇ = {self.qd.tolist()}: the step was not taken")
        t = (self.steps + 1 + np.arange(steps, dtype=float)) * self.dt
        self.steps += steps
        self.q, self.qd, self.wrench = q[-1].copy(), qd[-1].copy(), w[-1].copy()
        return PlantSteps(t, q, qd, w)


    def hold(self, steps: int) -> PlantSteps:
        """Let ``steps`` plant steps pass with the joints braked: q fixed, q̇ = 0."""
        if int(steps) < 1:
            raise ConfigError(f"steps must be ≥ 1, got {steps!r}")
        self.qd = np.zeros_like(self.qd)
        t = (self.steps + 1 + np.arange(steps, dtype=float)) * self.dt
        self.steps += steps
        return PlantSteps(t, np.tile(self.q, (steps, 1)), np.zeros((steps, self.q.shape[0])),
                          np.tile(self.wrench, (steps, 1)))


def joint_vector(name: str, value: ArrayLike, n: int) -> Vec:
    """``value`` as n finite joint values (ConfigError naming ``name`` if not)."""
    arr = np.array(value, dtype=float)
    if arr.shape != (n,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be {n} finite joint values, got {value!r}")
    return arr
