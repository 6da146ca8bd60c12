"""The closed-form planar arm, tested by its properties (docs/architecture.md, the style): analytic derivatives
against finite differences, M symmetric positive definite, Ṁ − 2C_m skew-symmetric, G the
gradient of the potential energy, and energy conserved without input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from nldamp.errors import ConfigError
from nldamp.model.base import ArmModel
from nldamp.model.planar import PAPER_ARM, PlanarArm
from nldamp.sim.contact import FlatWorkpiece
from nldamp.sim.plant import Plant

from ._support import ARMS, central_diff, directional_diff, random_arm

arm_params = pytest.mark.parametrize("arm", list(ARMS.values()), ids=list(ARMS))


def _states(arm: PlanarArm, seed: int, count: int = 20) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    n = arm.n_joints
    return [(rng.uniform(-np.pi, np.pi, n), rng.uniform(-3.0, 3.0, n)) for _ in range(count)]


def _potential(arm: PlanarArm, q: np.ndarray) -> float:
    """V = Σ m_i g y_i, from the mass positions (rows 1.. of joint_positions)."""
    y = arm.joint_positions(q)[1:, 1]
    return float(np.dot(arm.masses, y) * arm.gravity_accel)


def _energy(arm: PlanarArm, q: np.ndarray, qd: np.ndarray) -> tuple[float, float]:
    """(kinetic, potential) energy [J]."""
    return 0.5 * float(qd @ arm.mass_matrix(q) @ qd), _potential(arm, q)


# --- kinematics --------------------------------------------------------------------------------

@arm_params
def test_implements_arm_model(arm: PlanarArm) -> None:
    assert isinstance(arm, ArmModel)
    assert arm.task_dim == 3
    assert arm.n_joints == len(arm.masses)


def test_paper_arm_pose_closed_form() -> None:
    q = np.array([0.3, 0.9, 0.6])
    th = np.cumsum(q)
    x = np.dot(PAPER_ARM.lengths, np.cos(th))
    y = np.dot(PAPER_ARM.lengths, np.sin(th))
    np.testing.assert_allclose(PAPER_ARM.pose(q), [x, y, 1.8], rtol=0, atol=1e-14)
    np.testing.assert_allclose(PAPER_ARM.pose(np.zeros(3)), [2.4, 0.0, 0.0], atol=1e-15)
    assert PAPER_ARM.reach == pytest.approx(2.4)


@arm_params
def test_joint_positions_end_at_the_tool(arm: PlanarArm) -> None:
    for q, _ in _states(arm, 1, 5):
        pts = arm.joint_positions(q)
        assert pts.shape == (arm.n_joints + 1, 2)
        np.testing.assert_array_equal(pts[0], [0.0, 0.0])
        np.testing.assert_allclose(np.linalg.norm(np.diff(pts, axis=0), axis=1), arm.lengths, rtol=1e-13)
        np.testing.assert_allclose(pts[-1], arm.pose(q)[:2], atol=1e-14)


@arm_params
def test_jacobian_matches_finite_differences(arm: PlanarArm) -> None:
    for q, _ in _states(arm, 2):
        fd = central_diff(arm.pose, q)
        np.testing.assert_allclose(arm.jacobian(q), fd, rtol=1e-7, atol=1e-8)


@arm_params
def test_jdot_qdot_is_the_time_derivative_of_j_qdot(arm: PlanarArm) -> None:
    # d/dt (J(q) q̇) along q(t) = q + t q̇ (q̈ = 0) is J̇ q̇
    for q, qd in _states(arm, 3):
        fd = directional_diff(lambda x, qd=qd: arm.jacobian(x) @ qd, q, qd)
        np.testing.assert_allclose(arm.jdot_qdot(q, qd), fd, rtol=1e-6, atol=1e-7)
        # and it is the second derivative of the pose along the same straight line in joint space
        h = 1e-4
        fd2 = (arm.pose(q + h * qd) - 2 * arm.pose(q) + arm.pose(q - h * qd)) / h**2
        np.testing.assert_allclose(arm.jdot_qdot(q, qd), fd2, rtol=1e-5, atol=1e-5)


@arm_params
def test_jdot_qdot_is_quadratic_in_qdot(arm: PlanarArm) -> None:
    for q, qd in _states(arm, 4, 5):
        np.testing.assert_allclose(arm.jdot_qdot(q, 3.0 * qd), 9.0 * arm.jdot_qdot(q, qd), rtol=1e-12,
                                   atol=1e-12)
        np.testing.assert_array_equal(arm.jdot_qdot(q, np.zeros(arm.n_joints)), np.zeros(3))


# --- inertia -----------------------------------------------------------------------------------

@settings(max_examples=200, deadline=None, database=None, derandomize=True)
@given(data=st.data())
def test_mass_matrix_symmetric_positive_definite(data: st.DataObject) -> None:
    arm = data.draw(st.sampled_from(list(ARMS.values())))
    q = np.array(data.draw(st.lists(st.floats(-2 * np.pi, 2 * np.pi), min_size=arm.n_joints,
                                    max_size=arm.n_joints)))
    M = arm.mass_matrix(q)
    np.testing.assert_array_equal(M, M.T)
    assert np.linalg.eigvalsh(M).min() > 0.0
    # Cholesky succeeds only for positive definite matrices
    np.linalg.cholesky(M)


@arm_params
def test_mass_matrix_is_the_kinetic_energy_of_the_point_masses(arm: PlanarArm) -> None:
    # M = Σ m_i J_iᵀ J_i with J_i from finite differences of the mass positions: an independent check
    for q, _ in _states(arm, 5, 10):
        Jm = central_diff(lambda x: arm.joint_positions(x)[1:], q)  # (N, 2, N)
        M_fd = np.einsum("i,iak,iar->kr", np.asarray(arm.masses), Jm, Jm)
        np.testing.assert_allclose(arm.mass_matrix(q), M_fd, rtol=1e-7, atol=1e-7)


@arm_params
def test_mass_matrix_depends_only_on_relative_angles(arm: PlanarArm) -> None:
    # rotating the whole arm about the base (q1 += c) changes nothing in M
    for q, _ in _states(arm, 6, 5):
        shifted = q.copy()
        shifted[0] += 1.234
        np.testing.assert_allclose(arm.mass_matrix(shifted), arm.mass_matrix(q), rtol=1e-12, atol=1e-12)


# --- Coriolis ----------------------------------------------------------------------------------

@arm_params
def test_mdot_minus_2c_is_skew_symmetric(arm: PlanarArm) -> None:
    for q, qd in _states(arm, 7):
        Mdot = directional_diff(arm.mass_matrix, q, qd)
        S = Mdot - 2.0 * arm.coriolis_matrix(q, qd)
        scale = np.abs(Mdot).max() + 1.0
        np.testing.assert_allclose(S + S.T, 0.0, atol=1e-7 * scale)


@arm_params
def test_coriolis_matrix_times_qdot_is_coriolis(arm: PlanarArm) -> None:
    for q, qd in _states(arm, 8):
        np.testing.assert_allclose(arm.coriolis_matrix(q, qd) @ qd, arm.coriolis(q, qd), rtol=1e-12,
                                   atol=1e-12)


@arm_params
def test_coriolis_follows_from_lagrange(arm: PlanarArm) -> None:
    # Euler–Lagrange: C(q, q̇) = Ṁ q̇ − ½ ∂(q̇ᵀ M q̇)/∂q, with M differentiated numerically
    for q, qd in _states(arm, 9):
        Mdot = directional_diff(arm.mass_matrix, q, qd)
        dT = central_diff(lambda x, qd=qd: qd @ arm.mass_matrix(x) @ qd, q)
        expected = Mdot @ qd - 0.5 * dT
        np.testing.assert_allclose(arm.coriolis(q, qd), expected, rtol=1e-6, atol=1e-6)


@arm_params
def test_coriolis_quadratic_and_zero_at_rest(arm: PlanarArm) -> None:
    for q, qd in _states(arm, 10, 5):
        np.testing.assert_allclose(arm.coriolis(q, -2.0 * qd), 4.0 * arm.coriolis(q, qd), rtol=1e-12,
                                   atol=1e-11)
        np.testing.assert_array_equal(arm.coriolis(q, np.zeros(arm.n_joints)), np.zeros(arm.n_joints))


# --- gravity -----------------------------------------------------------------------------------

@arm_params
def test_gravity_is_the_gradient_of_potential_energy(arm: PlanarArm) -> None:
    # V (≤ V_max, every mass at full reach) is off by about an ulp, so the central difference by ~eps V_max / h
    # (h = 1e-6, central_diff's; up to 1.1 of that seen): allow 8; the truncation h² |V'''| / 6 is far below
    v_max = arm.gravity_accel * float(np.dot(arm.masses, np.cumsum(arm.lengths)))
    atol = 8 * np.finfo(float).eps * v_max / 1e-6
    for q, _ in _states(arm, 11):
        grad = central_diff(lambda x: _potential(arm, x), q)
        np.testing.assert_allclose(arm.gravity(q), grad, rtol=1e-7, atol=atol)


def test_gravity_of_horizontal_paper_arm() -> None:
    # stretched along +x: joint k carries the moment of every mass beyond it
    g = PAPER_ARM.gravity_accel
    expected = g * np.array([10 * 1.0 + 8 * 1.8 + 6 * 2.4, 8 * 0.8 + 6 * 1.4, 6 * 0.6])
    np.testing.assert_allclose(PAPER_ARM.gravity(np.zeros(3)), expected, rtol=1e-13)
    np.testing.assert_allclose(PAPER_ARM.gravity(np.array([np.pi / 2, 0.0, 0.0])), 0.0, atol=1e-12)


def test_zero_gravity_arm_has_no_gravity_torque() -> None:
    arm = PlanarArm(masses=(1.0, 2.0), lengths=(0.5, 0.5), gravity_accel=0.0)
    np.testing.assert_array_equal(arm.gravity(np.array([0.3, -0.2])), np.zeros(2))


@arm_params
def test_terms_agree_with_the_single_methods(arm: PlanarArm) -> None:
    q, qd = _states(arm, 12, 1)[0]
    t = arm.terms(q, qd)
    np.testing.assert_array_equal(t.pose, arm.pose(q))
    np.testing.assert_array_equal(t.jacobian, arm.jacobian(q))
    np.testing.assert_array_equal(t.jdot_qdot, arm.jdot_qdot(q, qd))
    np.testing.assert_array_equal(t.mass, arm.mass_matrix(q))
    np.testing.assert_array_equal(t.coriolis, arm.coriolis(q, qd))
    np.testing.assert_array_equal(t.gravity, arm.gravity(q))


# --- energy ------------------------------------------------------------------------------------

@arm_params
def test_kinetic_energy_conserved_under_gravity_compensation(arm: PlanarArm) -> None:
    # τ = G(q) and no contact: M q̈ + C = 0, so ½ q̇ᵀ M q̇ is a constant of the motion
    n = arm.n_joints

    def rhs(_t: float, x: np.ndarray) -> np.ndarray:
        q, qd = x[:n], x[n:]
        t = arm.terms(q, qd)
        tau = arm.gravity(q)
        return np.concatenate([qd, np.linalg.solve(t.mass, tau - t.coriolis - t.gravity)])

    rng = np.random.default_rng(13)
    x0 = np.concatenate([rng.uniform(-1.0, 1.0, n), rng.uniform(-1.5, 1.5, n)])
    sol = solve_ivp(rhs, (0.0, 2.0), x0, method="DOP853", rtol=1e-10, atol=1e-12, dense_output=False,
                    t_eval=np.linspace(0.0, 2.0, 41))
    assert sol.success
    T = np.array([_energy(arm, sol.y[:n, k], sol.y[n:, k])[0] for k in range(sol.t.size)])
    # the motion is not trivial: the joints really moved
    assert np.ptp(sol.y[:n], axis=1).max() > 0.5
    assert np.abs(T - T[0]).max() <= 1e-8 * T[0]


@pytest.mark.parametrize("arm", [PAPER_ARM, random_arm(44, 4)], ids=["paper3", "rand4"])
def test_plant_conserves_total_energy_without_input(arm: PlanarArm) -> None:
    # the real simulator, τ = 0 held for 1 s, the workpiece far away: the arm swings under gravity
    far = FlatWorkpiece(normal_angle=0.0, point=(100.0, 0.0))
    q0 = np.linspace(0.3, 0.9, arm.n_joints)
    plant = Plant(arm, far, q0)
    samples = plant.advance(np.zeros(arm.n_joints), 10_000)
    assert samples.t[-1] == pytest.approx(1.0)
    np.testing.assert_array_equal(samples.wrench, 0.0)
    E0 = sum(_energy(arm, q0, np.zeros(arm.n_joints)))
    idx = np.arange(0, 10_000, 50)
    parts = np.array([_energy(arm, samples.q[k], samples.qd[k]) for k in idx])
    E = parts.sum(axis=1)
    scale = parts[:, 0].max()  # the energy exchanged between T and V
    assert scale > 10.0  # it really fell
    assert np.abs(E - E0).max() < 1e-6 * scale


# --- validation --------------------------------------------------------------------------------

@pytest.mark.parametrize(("masses", "lengths"), [
    ((1.0, 2.0), (1.0,)),
    ((1.0,), (1.0, 2.0)),
    ((), ()),
    ((1.0, -2.0), (1.0, 1.0)),
    ((1.0, 0.0), (1.0, 1.0)),
    ((1.0, 2.0), (1.0, -0.5)),
    ((1.0, float("nan")), (1.0, 1.0)),
    ((1.0, 2.0), (1.0, float("inf"))),
])
def test_invalid_arm_raises_config_error(masses: tuple[float, ...], lengths: tuple[float, ...]) -> None:
    with pytest.raises(ConfigError):
        PlanarArm(masses=masses, lengths=lengths)


def test_config_error_names_the_parameter() -> None:
    with pytest.raises(ConfigError, match="masses"):
        PlanarArm(masses=(1.0, -2.0), lengths=(1.0, 1.0))
    with pytest.raises(ConfigError, match="lengths"):
        PlanarArm(masses=(1.0, 2.0), lengths=(1.0, 0.0))
    with pytest.raises(ConfigError, match="gravity_accel"):
        PlanarArm(masses=(1.0,), lengths=(1.0,), gravity_accel=float("nan"))


@pytest.mark.parametrize("bad", [np.zeros(2), np.zeros(4), np.zeros((3, 1)), np.zeros((1, 3)), 0.5])
def test_wrong_q_shape_raises_config_error(bad: np.ndarray) -> None:
    good = np.zeros(3)
    for call in (lambda: PAPER_ARM.pose(bad), lambda: PAPER_ARM.jacobian(bad),
                 lambda: PAPER_ARM.mass_matrix(bad), lambda: PAPER_ARM.gravity(bad),
                 lambda: PAPER_ARM.terms(bad, good), lambda: PAPER_ARM.terms(good, bad),
                 lambda: PAPER_ARM.coriolis_matrix(bad, good), lambda: PAPER_ARM.joint_positions(bad)):
        with pytest.raises(ConfigError, match="3 joint values"):
            call()
