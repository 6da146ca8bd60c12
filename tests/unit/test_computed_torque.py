"""Computed torque, eqs. 5 and 7, with the singularity-robust inverse of J."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import brentq

from nldamp.control.computed_torque import SingularityRobustInverse, computed_torque
from nldamp.errors import ConfigError
from nldamp.model.planar import PAPER_ARM, PlanarArm

from ._support import random_arm

INV = SingularityRobustInverse()


def _forward_qdd(arm: PlanarArm, q: np.ndarray, qd: np.ndarray, tau: np.ndarray,
                 f: np.ndarray) -> np.ndarray:
    """Eq. 1 solved for q̈: M q̈ = τ − C − G − Jᵀ F_s."""
    t = arm.terms(q, qd)
    return np.linalg.solve(t.mass, tau - t.coriolis - t.gravity - t.jacobian.T @ f)


def _sigma_min(arm: PlanarArm, q: np.ndarray) -> float:
    return float(np.linalg.svd(arm.jacobian(q), compute_uv=False)[-1])


def _regular_states(arm: PlanarArm, seed: int, count: int = 30):
    rng = np.random.default_rng(seed)
    n = arm.n_joints
    out = []
    while len(out) < count:
        q = rng.uniform(-np.pi, np.pi, n)
        if _sigma_min(arm, q) > 5 * INV.threshold:
            out.append((q, rng.uniform(-2.0, 2.0, n), rng.uniform(-20.0, 20.0, 3),
                        rng.uniform(-30.0, 30.0, 3)))
    return out


@pytest.mark.parametrize("arm", [PAPER_ARM, random_arm(33, 3)], ids=["paper3", "rand3"])
def test_linearises_away_from_singularities(arm: PlanarArm) -> None:
    for q, qd, a, f in _regular_states(arm, 1):
        terms = arm.terms(q, qd)
        cmd = computed_torque(terms, a, f, INV)
        assert cmd.damped is False
        qdd = _forward_qdd(arm, q, qd, cmd.tau, f)
        np.testing.assert_allclose(qdd, cmd.alpha, rtol=1e-9, atol=1e-9)          # eq. 6
        np.testing.assert_allclose(terms.jacobian @ qdd + terms.jdot_qdot, a, rtol=1e-9, atol=1e-9)


def test_redundant_arm_reaches_the_task_acceleration() -> None:
    # 4 joints for a 3-D task: α is the minimum-norm J⁺ (a − J̇ q̇) and the task is still met
    arm = random_arm(44, 4)
    for q, qd, a, f in _regular_states(arm, 2, 15):
        terms = arm.terms(q, qd)
        cmd = computed_torque(terms, a, f, INV)
        assert cmd.damped is False
        qdd = _forward_qdd(arm, q, qd, cmd.tau, f)
        np.testing.assert_allclose(qdd, cmd.alpha, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(terms.jacobian @ qdd + terms.jdot_qdot, a, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(cmd.alpha, np.linalg.pinv(terms.jacobian) @ (a - terms.jdot_qdot),
                                   rtol=1e-9, atol=1e-9)


def test_static_hold_is_gravity_plus_contact() -> None:
    q, qd = np.array([0.3, 0.9, 0.6]), np.zeros(3)
    terms = PAPER_ARM.terms(q, qd)
    f = np.array([3.0, -20.0, 0.5])
    cmd = computed_torque(terms, np.zeros(3), f, INV)
    np.testing.assert_allclose(cmd.alpha, 0.0, atol=1e-15)
    np.testing.assert_allclose(cmd.tau, terms.gravity + terms.jacobian.T @ f, rtol=1e-14)


@pytest.mark.parametrize("q2", [0.0, 1e-9, 1e-6, 1e-3, -1e-4])
def test_damped_near_a_singularity(q2: float) -> None:
    # stretched arm: det J = l1 l2 sin q2, so q2 ≈ 0 is singular whatever q1, q3
    q = np.array([0.4, q2, 0.0])
    qd = np.array([0.2, -0.1, 0.3])
    a = np.array([5.0, -3.0, 2.0])
    terms = PAPER_ARM.terms(q, qd)
    assert _sigma_min(PAPER_ARM, q) < INV.threshold
    cmd = computed_torque(terms, a, np.zeros(3), INV)
    assert cmd.damped is True
    assert np.all(np.isfinite(cmd.alpha))
    assert np.all(np.isfinite(cmd.tau))
    # with λ_max ≥ threshold/√2 every gain s/(s² + λ²) is at most 1/threshold
    b = a - terms.jdot_qdot
    assert np.linalg.norm(cmd.alpha) <= np.linalg.norm(b) / INV.threshold * (1 + 1e-12)
    # and q̈ = α still holds: only the task-space tracking is given up, not the linearisation
    np.testing.assert_allclose(_forward_qdd(PAPER_ARM, q, qd, cmd.tau, np.zeros(3)), cmd.alpha,
                               rtol=1e-8, atol=1e-8)
    if q2 != 0.0:
        exact = np.linalg.solve(terms.jacobian, b)
        assert np.linalg.norm(exact) > np.linalg.norm(cmd.alpha)


def test_damping_fades_in_continuously() -> None:
    # find q2 where σ_min(J) crosses the threshold; α must not jump there
    def gap(q2: float) -> float:
        return _sigma_min(PAPER_ARM, np.array([0.4, q2, 0.2])) - INV.threshold

    q2_star = brentq(gap, 1e-6, 0.5, xtol=1e-15)
    qd = np.array([0.2, -0.1, 0.3])
    a = np.array([5.0, -3.0, 2.0])
    cmds = [computed_torque(PAPER_ARM.terms(np.array([0.4, q2, 0.2]), qd), a, np.zeros(3), INV)
            for q2 in (q2_star * (1 - 1e-9), q2_star * (1 + 1e-9))]
    assert [c.damped for c in cmds] == [True, False]
    np.testing.assert_allclose(cmds[0].alpha, cmds[1].alpha, rtol=1e-6)


def test_solve_matches_inverse_and_pinv() -> None:
    rng = np.random.default_rng(5)
    J = rng.normal(size=(3, 3)) + 3 * np.eye(3)
    b = rng.normal(size=3)
    x, damped = INV.solve(J, b)
    assert damped is False
    np.testing.assert_allclose(x, np.linalg.solve(J, b), rtol=1e-12)
    Jw = rng.normal(size=(2, 4))
    xw, damped = INV.solve(Jw, b[:2])
    assert damped is False
    np.testing.assert_allclose(xw, np.linalg.pinv(Jw) @ b[:2], rtol=1e-12)


def test_damped_least_squares_formula() -> None:
    inv = SingularityRobustInverse(threshold=0.5, lambda_max=0.3)
    J = np.diag([2.0, 1.0, 0.1])
    b = np.array([1.0, 1.0, 1.0])
    x, damped = inv.solve(J, b)
    lam2 = 0.3**2 * (1 - (0.1 / 0.5) ** 2)
    assert damped is True
    np.testing.assert_allclose(x, [2 / (4 + lam2), 1 / (1 + lam2), 0.1 / (0.01 + lam2)], rtol=1e-12)


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"threshold": 0.0}, "threshold"),
    ({"threshold": -0.02}, "threshold"),
    ({"threshold": float("nan")}, "threshold"),
    ({"lambda_max": 0.0}, "lambda_max"),
    ({"lambda_max": -0.05}, "lambda_max"),
    ({"lambda_max": float("inf")}, "lambda_max"),
])
def test_inverse_rejects_non_positive_parameters(kwargs: dict[str, float], name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        SingularityRobustInverse(**kwargs)


def _jacobi_cases() -> list[np.ndarray]:
    """3 × n matrices, n = 3..7: random, rank-deficient to 1e-12..1e-1, with equal singular values, and zero."""
    rng = np.random.default_rng(7)
    cases = []
    for k in range(300):
        J = rng.normal(size=(3, 3 + k % 5))
        if k % 3 == 1:  # nearly singular: the regime the inverse damps in
            J[2] = 0.7 * J[0] + 0.2 * J[1] + rng.normal(size=J.shape[1]) * 10.0 ** rng.uniform(-12, -1)
        cases.append(J)
    cases += [np.eye(3), 2.0 * np.eye(3)[:, [2, 0, 1]], np.zeros((3, 3)), np.diag([1.0, 1e-9, 0.0])]
    return cases


def test_the_jacobi_svd_is_lapacks_to_rounding() -> None:
    """_svd_rows replaces np.linalg.svd on the controller's 3 × n Jacobian every cycle: the same singular values
    (descending, to 1e-14 of the largest), and a decomposition with orthonormal U and Vᵀ rows that rebuilds J."""
    from nldamp.control.computed_torque import _svd_rows
    for J in _jacobi_cases():
        U, s, Vt = _svd_rows(J)
        ref = np.linalg.svd(J, compute_uv=False)
        scale = max(ref[0], 1.0)
        assert np.all(np.diff(s) <= 0.0)
        np.testing.assert_allclose(s, ref, rtol=0, atol=1e-14 * scale)
        np.testing.assert_allclose(U * s @ Vt, J, rtol=0, atol=1e-14 * scale)
        np.testing.assert_allclose(U.T @ U, np.eye(3), rtol=0, atol=1e-14)
        rows = s > 0.0
        np.testing.assert_allclose(Vt[rows] @ Vt[rows].T, np.eye(int(rows.sum())), rtol=0, atol=1e-13)


def test_the_robust_inverse_on_jacobi_is_the_lapack_one() -> None:
    """The singularity-robust inverse from the Jacobi SVD against the same formula on LAPACK's SVD."""
    rng = np.random.default_rng(8)
    for J in _jacobi_cases():
        b = rng.normal(size=3)
        x, damped = INV.solve(J, b)
        U, s, Vt = np.linalg.svd(J, full_matrices=False)
        if s[-1] >= INV.threshold:
            ref, was = Vt.T @ ((U.T @ b) / s), False
        else:
            lam2 = INV.lambda_max**2 * (1.0 - (s[-1] / INV.threshold) ** 2)
            ref, was = Vt.T @ ((U.T @ b) * s / (s * s + lam2)), True
        assert damped == was
        np.testing.assert_allclose(x, ref, rtol=1e-9, atol=1e-12 * max(1.0, float(np.abs(ref).max())))
