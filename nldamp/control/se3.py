"""Compiled kernels of the SE(3) controller: SO(3)'s exp and log maps and the two task inverses.

All of them run inside the controller's one compiled call (:mod:`nldamp.control.spatial`); they allocate
only their small results.

- :func:`log3`: the exact log map of SO(3), θ u from R = exp(θ û), θ ∈ [0, π] — never Euler angles, so a
  rotation error is right at any size (also beyond π/2) and on the axis it is about.
- :func:`exp3`: Rodrigues' formula, exact at small angles (no 1 − cos θ cancellation).
- :func:`sr_inverse`: α = J_c⁻¹ b for a square task, singularity-robust by the law of
  :mod:`nldamp.control.computed_torque`: exact while σ_min(J_c) ≥ threshold, damped least squares below,
  λ² = λ_max² (1 − (σ_min/threshold)²).
- :func:`dyn_consistent_inverse`: α = J̄ (b − J_c α₀) + α₀ for a redundant arm, J̄ = M⁻¹ J_cᵀ (J_c M⁻¹ J_cᵀ)⁻¹ the
  dynamically consistent inverse, damped near singularities as J̄ = M⁻¹ J_cᵀ (J_c M⁻¹ J_cᵀ + λ² I)⁻¹.

Both take σ_min from the eigenvalues of an m × m Gram matrix and solve by LU or Cholesky, not by an SVD:
numba's SVD of a 6 × 6 matrix costs 12 µs here, a third of the controller's budget, the eigenvalues 4 µs.
"""

from __future__ import annotations

import math

import numpy as np

from nldamp._jit import jit
from nldamp.model.base import Mat, Vec

#: below this angle [rad] exp3 uses the series of sin θ/θ and (1 − cos θ)/θ² (exact to rounding there)
_SMALL_ANGLE = 1e-6
#: cos θ below this (θ > 2.5 rad) log3 takes the axis from R's symmetric part: sin θ is too small there
#: to carry it (its relative error grows as ε/sin θ)
_NEAR_PI_COS = -0.8


@jit
def log3(R: Mat) -> Vec:
    """θ u [rad] with R = exp(θ û), θ ∈ [0, π]; at θ = π exactly either sign of u is a valid answer."""
    s0, s1, s2 = 0.5 * (R[2, 1] - R[1, 2]), 0.5 * (R[0, 2] - R[2, 0]), 0.5 * (R[1, 0] - R[0, 1])  # sin θ u
    c = 0.5 * (R[0, 0] + R[1, 1] + R[2, 2] - 1.0)                                                   # cos θ
    sn = math.sqrt(s0 * s0 + s1 * s1 + s2 * s2)
    theta = math.atan2(sn, c)  # accurate at every θ, unlike acos near 0 and π
    out = np.empty(3)
    if c > _NEAR_PI_COS:
        k = theta / sn if sn > 0.0 else 1.0
        out[0], out[1], out[2] = k * s0, k * s1, k * s2
        return out
    # (R + Rᵀ)/2 − cos θ I = (1 − cos θ) u uᵀ: the column of the largest diagonal is u u_i, best conditioned
    i = 0
    for j in range(1, 3):
        if R[j, j] > R[i, i]:
            i = j
    b = np.empty(3)
    for j in range(3):
        b[j] = 0.5 * (R[j, i] + R[i, j]) - (c if j == i else 0.0)
    scale = math.sqrt(max(b[i], 0.0) * (1.0 - c))
    sign = 1.0 if b[0] * s0 + b[1] * s1 + b[2] * s2 >= 0.0 else -1.0  # u along sin θ u, θ ∈ [0, π]
    for j in range(3):
        out[j] = sign * theta * b[j] / scale
    return out


@jit
def exp3(w: Vec) -> Mat:
    """exp(ŵ) = I + (sin θ/θ) ŵ + ((1 − cos θ)/θ²) ŵ², θ = |w| [rad]."""
    theta = math.sqrt(w[0] * w[0] + w[1] * w[1] + w[2] * w[2])
    if theta < _SMALL_ANGLE:
        a, b = 1.0 - theta * theta / 6.0, 0.5 - theta * theta / 24.0
    else:
        half = math.sin(0.5 * theta) / (0.5 * theta)
        a, b = math.sin(theta) / theta, 0.5 * half * half  # (1 − cos θ)/θ² = ½ (sin(θ/2)/(θ/2))²
    W = np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])
    R: Mat = np.eye(3) + a * W + b * (W @ W)
    return R


@jit
def damping(s_min: float, threshold: float, lambda_max: float) -> float:
    """λ² of the damped inverse: 0 at σ_min ≥ threshold, fading in to λ_max² at σ_min = 0."""
    if s_min >= threshold:
        return 0.0
    return lambda_max**2 * (1.0 - (s_min / threshold) ** 2)


@jit
def _cholesky(A: Mat) -> Mat:
    """L with A = L Lᵀ for symmetric positive definite A (its lower triangle is read)."""
    n = A.shape[0]
    L = np.zeros((n, n))
    for i in range(n):
        for j in range(i + 1):
            acc = A[i, j]
            for k in range(j):
                acc -= L[i, k] * L[j, k]
            L[i, j] = math.sqrt(acc) if i == j else acc / L[j, j]
    return L


@jit
def _lower_solve(L: Mat, B: Mat) -> Mat:
    """L⁻¹ B for lower-triangular L (forward substitution, column by column)."""
    n, k = B.shape
    X = np.empty((n, k))
    for c in range(k):
        for i in range(n):
            acc = B[i, c]
            for j in range(i):
                acc -= L[i, j] * X[j, c]
            X[i, c] = acc / L[i, i]
    return X


@jit
def _upper_t_solve(L: Mat, y: Vec) -> Vec:
    """L⁻ᵀ y for lower-triangular L (back substitution on Lᵀ)."""
    n = y.shape[0]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        acc = y[i]
        for j in range(i + 1, n):
            acc -= L[j, i] * x[j]
        x[i] = acc / L[i, i]
    return x


@jit
def _spd_solve(A: Mat, b: Vec) -> Vec:
    """A⁻¹ b for symmetric positive definite A."""
    L = _cholesky(A)
    return _upper_t_solve(L, _lower_solve(L, b.reshape((-1, 1)))[:, 0])


@jit
def _lu_solve(A0: Mat, b0: Vec) -> Vec:
    """A⁻¹ b by Gaussian elimination with partial pivoting (A square and regular)."""
    n = b0.shape[0]
    A, b = A0.copy(), b0.copy()
    for k in range(n):
        p = k
        for i in range(k + 1, n):
            if abs(A[i, k]) > abs(A[p, k]):
                p = i
        if p != k:
            for j in range(n):
                A[k, j], A[p, j] = A[p, j], A[k, j]
            b[k], b[p] = b[p], b[k]
        for i in range(k + 1, n):
            f = A[i, k] / A[k, k]
            for j in range(k + 1, n):
                A[i, j] -= f * A[k, j]
            b[i] -= f * b[k]
    x = np.empty(n)
    for i in range(n - 1, -1, -1):
        acc = b[i]
        for j in range(i + 1, n):
            acc -= A[i, j] * x[j]
        x[i] = acc / A[i, i]
    return x


@jit
def _sigma_min(A: Mat) -> float:
    """√ of the smallest eigenvalue of the Gram matrix A = B Bᵀ: σ_min(B), resolved down to about
    √ε σ_max(B) (≈ 1e-8 σ_max: far below any threshold)."""
    return math.sqrt(max(np.linalg.eigvalsh(A)[0], 0.0))


@jit
def sr_inverse(Jc: Mat, b: Vec, threshold: float, lambda_max: float) -> tuple[Vec, float, float]:
    """(α, σ_min(J_c), λ²) for a square J_c: α = J_c⁻¹ b while σ_min ≥ threshold, else the damped least
    squares J_cᵀ (J_c J_cᵀ + λ² I)⁻¹ b (= Σ σ_i/(σ_i² + λ²) v_i u_iᵀ b)."""
    m = b.shape[0]
    A = Jc @ Jc.T
    s_min = _sigma_min(A)
    lam2 = damping(s_min, threshold, lambda_max)
    if lam2 == 0.0:
        return _lu_solve(Jc, b), s_min, 0.0
    for i in range(m):
        A[i, i] += lam2
    return Jc.T @ _spd_solve(A, b), s_min, lam2


@jit
def dyn_consistent_inverse(Jc: Mat, M: Mat, b: Vec, alpha0: Vec, threshold: float,
                           lambda_max: float) -> tuple[Vec, float, float]:
    """(α, σ_min(Ĵ), λ²) with α = J̄ (b − J_c α₀) + α₀ — the task's b exactly (J_c α = b while undamped) and
    the posture α₀ in the null space, (I − J̄ J_c) α₀.

    With M = L Lᵀ and Ĵ = J_c L⁻ᵀ, Ĵ Ĵᵀ = J_c M⁻¹ J_cᵀ = Λ⁻¹ (the inverse operational-space inertia) and
    J̄ = M⁻¹ J_cᵀ (Λ⁻¹ + λ² I)⁻¹ = L⁻ᵀ Ĵᵀ (Ĵ Ĵᵀ + λ² I)⁻¹, exact at λ² = 0. σ_min(Ĵ)² is Λ⁻¹'s smallest
    eigenvalue and λ² is added to Λ⁻¹, in its units (1/kg on force rows, 1/(kg m²) on moment rows).
    """
    m = b.shape[0]
    L = _cholesky(M)
    X = _lower_solve(L, np.ascontiguousarray(Jc.T))  # Ĵᵀ = L⁻¹ J_cᵀ
    A = X.T @ X
    s_min = _sigma_min(A)
    lam2 = damping(s_min, threshold, lambda_max)
    for i in range(m):
        A[i, i] += lam2
    y = _spd_solve(A, b - Jc @ alpha0)
    return _upper_t_solve(L, X @ y) + alpha0, s_min, lam2
