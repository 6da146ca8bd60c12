"""The innermost loop, eqs. 5 and 7: computed torque that makes q̈ = α, α = J⁻¹(a − J̇ q̇).

J⁻¹ is singularity-robust: the exact inverse while the smallest singular value σ_min of J stays
above ``threshold``, damped least squares below it (Nakamura & Hanafusa; Maciejewski & Klein) with
λ² = λ_max² (1 − (σ_min/threshold)²), so the damping fades in continuously and is zero away from
singularities. Whenever it is active the result says so: q̈ = α then no longer holds exactly.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nldamp._jit import jit
from nldamp._validate import positive
from nldamp.control.position import eq9
from nldamp.model.base import DynamicsTerms, Mat, Vec


@jit
def _svd_rows(J: Mat) -> tuple[Mat, Vec, Mat]:
    """(U, s, Vᵀ) of a J with no more rows than columns — ``np.linalg.svd(J, full_matrices=False)``, s descending
    — by one-sided Jacobi rotations of its rows (Hestenes): J = U A with U orthogonal, rotated until A's rows are
    orthogonal; s are their norms, Vᵀ's rows their directions. For the controller's 3 × n Jacobian every cycle:
    a few sweeps of plain arithmetic instead of LAPACK's call, its workspace and its checks (4 µs of a 3 × 3
    here), to the same accuracy (tests/unit/test_computed_torque.py holds it against LAPACK)."""
    m, n = J.shape
    A = np.ascontiguousarray(J).copy()
    U = np.eye(m)
    for _ in range(60):  # quadratic convergence: a handful of sweeps
        rotated = False
        for i in range(m - 1):
            for j in range(i + 1, m):
                alpha = beta = gamma = 0.0
                for k in range(n):
                    alpha += A[i, k] * A[i, k]
                    beta += A[j, k] * A[j, k]
                    gamma += A[i, k] * A[j, k]
                if gamma == 0.0 or abs(gamma) <= 1e-15 * math.sqrt(alpha * beta):
                    continue
                rotated = True
                zeta = (beta - alpha) / (2.0 * gamma)
                t = (1.0 if zeta >= 0.0 else -1.0) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                c = 1.0 / math.sqrt(1.0 + t * t)
                sn = c * t
                for k in range(n):
                    ai, aj = A[i, k], A[j, k]
                    A[i, k], A[j, k] = c * ai - sn * aj, sn * ai + c * aj
                for k in range(m):
                    ui, uj = U[k, i], U[k, j]
                    U[k, i], U[k, j] = c * ui - sn * uj, sn * ui + c * uj
        if not rotated:
            break
    norms = np.empty(m)
    for i in range(m):
        norms[i] = math.sqrt(np.dot(A[i], A[i]))
    order = np.argsort(-norms)
    s, Us, Vt = np.empty(m), np.empty((m, m)), np.zeros((m, n))
    for r in range(m):
        i = order[r]
        s[r] = norms[i]
        Us[:, r] = U[:, i]
        if norms[i] > 0.0:
            Vt[r] = A[i] / norms[i]
    return Us, s, Vt


@jit
def _sr_solve(J: Mat, b: Vec, threshold: float, lambda_max: float) -> tuple[Vec, bool]:
    if J.shape[0] <= J.shape[1]:
        U, s, Vt = _svd_rows(J)
        s_min = s[-1]
    else:  # more rows than joints: never full rank, always damped
        U, s, Vt = np.linalg.svd(np.ascontiguousarray(J), full_matrices=False)
        s_min = 0.0
    if s_min >= threshold:
        return Vt.T @ ((U.T @ b) / s), False
    lam2 = lambda_max**2 * (1.0 - (s_min / threshold) ** 2)
    return Vt.T @ ((U.T @ b) * s / (s * s + lam2)), True


@dataclass(frozen=True)
class SingularityRobustInverse:
    """Damped least squares near singularities: threshold on σ_min(J), λ_max the largest damping.

    Units are those of J (m per rad on the translational rows of a planar arm, 1 on φ).
    """

    threshold: float = 0.02
    lambda_max: float = 0.05

    def __post_init__(self) -> None:
        positive("threshold", self.threshold)
        positive("lambda_max", self.lambda_max)

    def solve(self, J: Mat, b: Vec) -> tuple[Vec, bool]:
        """x ≈ J⁻¹ b (J⁺ b if J is not square) and whether damping was applied."""
        x, damped = _sr_solve(J, b, self.threshold, self.lambda_max)
        return x, damped


@dataclass(frozen=True, slots=True)
class TorqueCommand:
    tau: Vec            #: joint torques [N m], eq. 5
    alpha: Vec          #: joint acceleration command α [rad/s²], eq. 7
    damped: bool        #: the singularity-robust inverse damped J⁻¹ this cycle


def computed_torque(terms: DynamicsTerms, a: Vec, f_meas: Vec,
                    inverse: SingularityRobustInverse) -> TorqueCommand:
    """τ = M α + C + G + Jᵀ F_s (eq. 5) with α = J⁻¹ (a − J̇ q̇) (eq. 7).

    ``a`` is the task acceleration command of eq. 9 and ``f_meas`` the measured wrench F_s in the
    base frame, in task coordinates (F_x, F_y, τ_z).
    """
    tau, alpha, damped = _torque_kernel(terms.mass, terms.coriolis, terms.gravity, terms.jacobian,
                                        terms.jdot_qdot, a, f_meas, inverse.threshold, inverse.lambda_max)
    return TorqueCommand(tau, alpha, damped)


@jit
def _torque_kernel(M: Mat, C: Vec, G: Vec, J: Mat, jdqd: Vec, a: Vec, f: Vec, threshold: float,
                   lambda_max: float) -> tuple[Vec, Vec, bool]:
    alpha, damped = _sr_solve(J, a - jdqd, threshold, lambda_max)
    return M @ alpha + C + G + J.T @ f, alpha, damped


@jit
def inner_loops(terms: tuple[Vec, Mat, Vec, Mat, Vec, Vec], qd: Vec, p_r: Vec, v_r: Vec, a_r: Vec,
                kp: Vec, kd: Vec, f: Vec, threshold: float, lambda_max: float) -> tuple[Vec, Vec, bool]:
    """Eq. 9 then eqs. 7 and 5 in one compiled call: (τ, α, damped) from the reference and the
    model terms (pose, J, J̇q̇, M, C, G) — the controller's hot path."""
    pose, J, jdqd, M, C, G = terms
    a = eq9(kp, kd, p_r, v_r, a_r, pose, J @ qd)
    return _torque_kernel(M, C, G, J, jdqd, a, f, threshold, lambda_max)
