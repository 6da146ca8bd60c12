"""nldamp.sim.spatial_plant: the URDF arms' plant against Pinocchio, energy, the contact's action,
the planar plant as its special case, and refused inputs.

Arms: the UR5 and the Panda (fingers locked) from example-robot-data, and the paper's planar arm.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

pytest.importorskip("pinocchio")
pytest.importorskip("example_robot_data")

import example_robot_data as erd
import pinocchio as pin

from nldamp.errors import ConfigError, ModelError
from nldamp.model.planar import PAPER_ARM
from nldamp.model.spatial import SpatialArm
from nldamp.sim._aba import Chain
from nldamp.sim.contact import FlatWorkpiece
from nldamp.sim.plane_contact import PlaneContact
from nldamp.sim.plant import MAX_STEP, Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.spatial_plant import SpatialPlant

EPS = np.finfo(float).eps
PANDA_LOCK = ("panda_finger_joint1", "panda_finger_joint2")
Q0 = {"ur5": np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0]),
      "panda": np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4]),
      "planar": np.array(Scenario().q0)}


@pytest.fixture(scope="module")
def arms() -> dict[str, SpatialArm]:
    return {"ur5": SpatialArm.from_urdf(erd.load("ur5").urdf, "tool0", name="ur5"),
            "panda": SpatialArm.from_urdf(erd.load("panda").urdf, "panda_hand_tcp", lock=PANDA_LOCK, name="panda"),
            "planar": SpatialArm.from_planar(PAPER_ARM)}


NAMES = ["ur5", "panda", "planar"]


def _table(arm: SpatialArm, q0: np.ndarray, depth: float, **kw: float) -> PlaneContact:
    """A surface facing the tool's face at q0, ``depth`` [m] into it: the tool's face normal is the
    surface's inward normal (pressing flat)."""
    R, p = arm.tool_pose(q0)
    face = np.array(kw.pop("face", (1.0, 0.0, 0.0) if arm.name == "planar" else (0.0, 0.0, 1.0)))  # type: ignore[arg-type]
    n = R @ face
    return PlaneContact(tuple(p - depth * n), tuple(n), face=tuple(face), **kw)  # type: ignore[arg-type]


def _qdd_reference(arm: SpatialArm, contact: PlaneContact | None, q: np.ndarray, qd: np.ndarray,
                   tau: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """M⁻¹(τ − nle − Jᵀ F_s) with F_s from the tool's pose and velocity by SpatialArm.terms: eq. 1 by
    another road than the plant's ABA."""
    t = arm.terms(q, qd)
    F = np.zeros(6) if contact is None else contact.wrench(t.rotation, t.position, t.jacobian[:3] @ qd)
    return np.linalg.solve(t.mass, tau - t.nle - t.jacobian.T @ F), F


def _state(rng: np.random.Generator, arm: SpatialArm) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    n = arm.n_joints
    lo, hi = np.maximum(arm.limits.q_min, -np.pi), np.minimum(arm.limits.q_max, np.pi)
    return rng.uniform(lo, hi), rng.uniform(-2.0, 2.0, n), rng.uniform(-20.0, 20.0, n)


@pytest.mark.parametrize("name", NAMES)
def test_aba_is_the_inverse_of_the_mass_matrix_and_pinocchios_aba(arms: dict[str, SpatialArm], name: str) -> None:
    arm = arms[name]
    rng = np.random.default_rng(1)
    model = arm.model
    data = model.createData()
    for _ in range(30):
        q, qd, tau = _state(rng, arm)
        plant = SpatialPlant(arm, None, q, qd)
        qdd = plant.acceleration(tau)
        ref, _ = _qdd_reference(arm, None, q, qd, tau)
        np.testing.assert_allclose(qdd, ref, rtol=0, atol=1e-9 * np.max(np.abs(ref)))
        pa = pin.aba(model, data, q, qd, tau)
        assert np.max(np.abs(qdd - pa)) <= 1e-12 * max(np.max(np.abs(pa)), 1.0)


@pytest.mark.parametrize("name", NAMES)
def test_the_contact_reaction_reaches_the_joints_as_jt_f(arms: dict[str, SpatialArm], name: str) -> None:
    """Near q0 in contact with a damped, rubbing, tilt-resisting table: the plant's q̈ is
    M⁻¹(τ − nle − Jᵀ F_s) and its wrench is the law's at the tool's pose and velocity."""
    arm = arms[name]
    contact = _table(arm, Q0[name], 0.01, k_f=2e4, d_f=50.0, k_tau=30.0, mu=0.4)
    rng = np.random.default_rng(2)
    model = arm.model
    data = model.createData()
    for _ in range(30):
        q, qd = Q0[name] + rng.normal(0.0, 0.002, arm.n_joints), rng.normal(0.0, 0.3, arm.n_joints)
        tau = rng.uniform(-20.0, 20.0, arm.n_joints)
        plant = SpatialPlant(arm, contact, q, qd)
        ref, F = _qdd_reference(arm, contact, q, qd, tau)
        assert np.any(F[:3]) and np.any(F[3:])
        np.testing.assert_allclose(plant.wrench, F, rtol=0, atol=1e-10 * np.max(np.abs(F)))
        np.testing.assert_allclose(plant.acceleration(tau), ref, rtol=0, atol=1e-9 * np.max(np.abs(ref)))
        # the same as Pinocchio's ABA with −F_s on the tool's joint, in that joint's frame
        pin.forwardKinematics(model, data, q)
        jid = model.frames[model.getFrameId(arm.tool_frame)].parentJoint
        _, p = arm.tool_pose(q)
        oMi = data.oMi[jid]
        fext = [pin.Force.Zero() for _ in range(model.njoints)]
        fext[jid] = oMi.actInv(pin.SE3(np.eye(3), p).act(pin.Force(-F[:3], -F[3:])))
        pa = pin.aba(model, data, q, qd, tau, fext)
        assert np.max(np.abs(plant.acceleration(tau) - pa)) <= 1e-12 * max(np.max(np.abs(pa)), 1.0)


def _energy(arm: SpatialArm, q: np.ndarray, qd: np.ndarray) -> np.ndarray:
    model = arm.model
    data = model.createData()
    return np.array([pin.computeKineticEnergy(model, data, a, b) + pin.computePotentialEnergy(model, data, a)
                     for a, b in zip(q, qd, strict=True)])


# Energy tolerance. RK4's local error is O(h⁵): for a motion whose fastest rate is λ [1/s], one step
# of size h errs by ≲ (λh)⁵/120 relative to the state's scale (the h⁵ Taylor remainder), so a smooth
# first integral E drifts by ≲ E_s (λh)⁵/120 per step and, adding up at worst linearly over T/h steps,
#     |ΔE| ≤ E_s T λ⁵ h⁴ / 120,
# E_s the energy in play (the largest kinetic energy of the run). Rounding adds ≲ 16 ε |E|max per step
# (the sums of the ABA and of E itself). λ: for the free arm, twice the largest joint speed reached
# (q changes at that rate; gravity's rate √(g/l) ≈ 6 s⁻¹ is below it); in contact, the highest
# natural frequency of the arm on the springs, √(max eig M⁻¹ Jᵀ K J), K = diag(k_f n nᵀ, k_τ P_n).
def _tolerance(T: float, lam: float, h: float, scale: float, size: float) -> float:
    return scale * T * lam**5 * h**4 / 120.0 + 16 * EPS * size * T / h


@pytest.mark.parametrize("name", NAMES)
def test_energy_is_conserved_without_input(arms: dict[str, SpatialArm], name: str) -> None:
    arm = arms[name]
    plant = SpatialPlant(arm, None, Q0[name], np.full(arm.n_joints, 0.5))
    run = plant.advance(np.zeros(arm.n_joints), 5000)  # 0.5 s, falling under gravity
    E = _energy(arm, run.q, run.qd)
    kinetic = E - _energy(arm, run.q, np.zeros_like(run.qd))
    lam = 2.0 * float(np.max(np.abs(run.qd)))
    tol = _tolerance(0.5, lam, MAX_STEP, float(np.max(kinetic)), float(np.max(np.abs(E))))
    assert np.max(kinetic) > 1.0  # it moved: the energy went somewhere
    assert np.max(np.abs(E - E[0])) <= tol


@pytest.mark.parametrize("name", NAMES)
def test_energy_is_conserved_on_the_springs(arms: dict[str, SpatialArm], name: str) -> None:
    """In contact (d_f = μ = 0) under a constant τ₀: E = T + V_g + ½k_f d² + ½k_τ|θ|² − τ₀·q is conserved
    (τ₀ is conservative, potential −τ₀·q); the tool stays on the surface the whole run."""
    arm = arms[name]
    q0 = Q0[name]
    k_f, k_tau = 1e4, 50.0
    contact = _table(arm, q0, 0.005, k_f=k_f, k_tau=k_tau)
    t0 = arm.terms(q0, np.zeros(arm.n_joints))
    tau0 = t0.nle + t0.jacobian.T @ contact.wrench(t0.rotation, t0.position, np.zeros(3))
    # the planar arm's 24 kg on the same spring: slower, or the tool slides off the surface within the run
    qd0 = np.random.default_rng(3).normal(0.0, 0.02 if name == "planar" else 0.2, arm.n_joints)
    run = SpatialPlant(arm, contact, q0, qd0).advance(tau0, 5000)
    depth, tilt = [], []
    for q in run.q:
        R, p = arm.tool_pose(q)
        depth.append(contact.penetration(p))
        tilt.append(contact.wrench(R, p, np.zeros(3))[3:] / k_tau)
    d, theta = np.array(depth), np.array(tilt)
    elastic = 0.5 * k_f * d**2 + 0.5 * k_tau * np.sum(theta**2, axis=1)
    E = _energy(arm, run.q, run.qd) + elastic - run.q @ tau0
    assert np.min(d) > 0.0  # never left the surface: no switching of the law within the run
    n = np.array(contact.normal)
    P = np.eye(3) - np.outer(n, n)
    K = np.zeros((6, 6))
    K[:3, :3], K[3:, 3:] = k_f * np.outer(n, n), k_tau * P
    lam = math.sqrt(float(np.max(np.real(np.linalg.eigvals(np.linalg.solve(t0.mass, t0.jacobian.T @ K @
                                                                          t0.jacobian))))))
    scale = float(np.max(E - _energy(arm, run.q, np.zeros_like(run.qd)) - elastic + run.q @ tau0)
                  + np.max(elastic))
    tol = _tolerance(0.5, lam, MAX_STEP, scale, float(np.max(np.abs(E))))
    assert np.ptp(elastic) > 1e6 * tol  # the springs take part: leaving them out would break the balance
    assert np.max(np.abs(E - E[0])) <= tol


@pytest.mark.parametrize("name", NAMES)
def test_samples_are_the_state_after_each_step(arms: dict[str, SpatialArm], name: str) -> None:
    """t, q, q̇ and F_s of every sample belong together; a run in pieces is the run in one."""
    arm = arms[name]
    contact = _table(arm, Q0[name], 0.003, d_f=30.0, k_tau=20.0, mu=0.3)
    tau = arm.gravity(Q0[name])
    qd0 = np.full(arm.n_joints, 0.2)
    whole = SpatialPlant(arm, contact, Q0[name], qd0)
    run = whole.advance(tau, 50)
    assert run.wrench.shape == (50, 6) and run.q.shape == (50, arm.n_joints)
    np.testing.assert_allclose(run.t, (1 + np.arange(50)) * MAX_STEP)
    for k in (0, 17, 49):
        probe = SpatialPlant(arm, contact, run.q[k], run.qd[k])
        np.testing.assert_array_equal(probe.wrench, run.wrench[k])
    pieces = SpatialPlant(arm, contact, Q0[name], qd0)
    for _ in range(5):
        pieces.advance(tau, 10)
    np.testing.assert_array_equal(pieces.q, whole.q)
    np.testing.assert_array_equal(pieces.wrench, whole.wrench)
    assert whole.steps == 50 and whole.t == pytest.approx(50 * MAX_STEP)
    R, p = whole.tool_pose()
    R2, p2 = arm.tool_pose(whole.q)
    np.testing.assert_array_equal(R, R2)
    np.testing.assert_array_equal(p, p2)
    assert whole.arm is arm


def test_the_planar_arm_in_space_is_the_planar_plant(arms: dict[str, SpatialArm]) -> None:
    """The scenario's arm pressing on its workpiece: SpatialPlant on the planar contact gives Plant's
    trajectory and wrench within rounding over 0.2 s."""
    sc = Scenario()
    q0 = np.array(sc.q0)
    t = PAPER_ARM.terms(q0, np.zeros(3))
    n = sc.normal
    wp = FlatWorkpiece(sc.workpiece.normal_angle, (float(t.pose[0] - 0.002 * n[0]), float(t.pose[1] - 0.002 * n[1])),
                       sc.k_f, sc.k_tau)
    tau = t.gravity + t.jacobian.T @ wp.wrench(t.pose) + np.array([0.3, -0.2, 0.1])
    qd0 = np.array([0.01, -0.02, 0.03])
    planar = Plant(PAPER_ARM, wp, q0, qd0).advance(tau, 2000)
    spatial = SpatialPlant(arms["planar"], PlaneContact.from_workpiece(wp), q0, qd0).advance(tau, 2000)
    assert np.all(planar.wrench[:, 0] != 0.0)  # in contact throughout
    np.testing.assert_allclose(spatial.q, planar.q, rtol=0, atol=1e-11)
    np.testing.assert_allclose(spatial.qd, planar.qd, rtol=0, atol=1e-9)
    np.testing.assert_allclose(spatial.wrench[:, [0, 1, 5]], planar.wrench, rtol=0, atol=1e-7)
    assert not np.any(spatial.wrench[:, 2:5])


def test_bad_inputs_are_refused_and_change_nothing(arms: dict[str, SpatialArm]) -> None:
    arm = arms["ur5"]
    q0 = Q0["ur5"]
    plant = SpatialPlant(arm, None, q0)
    plant.advance(arm.gravity(q0), 10)
    before = (plant.q.copy(), plant.qd.copy(), plant.wrench.copy(), plant.steps)
    for tau, steps in [(np.zeros(5), 1), (np.full(6, np.nan), 1), (np.array([np.inf, 0, 0, 0, 0, 0]), 1),
                       (np.zeros(6), 0), (np.zeros(6), -3)]:
        with pytest.raises(ConfigError):
            plant.advance(tau, steps)
    with pytest.raises(ConfigError):
        plant.acceleration(np.zeros(7))
    with pytest.raises(ConfigError):
        plant.hold(0)
    with pytest.raises(ModelError, match="diverged"):
        plant.advance(np.full(6, 1e200), 20)
    after = (plant.q, plant.qd, plant.wrench, plant.steps)
    for a, b in zip(before, after, strict=True):
        np.testing.assert_array_equal(a, b)
    for kw in [dict(dt=2 * MAX_STEP), dict(dt=0.0), dict(dt=math.nan)]:
        with pytest.raises(ConfigError):
            SpatialPlant(arm, None, q0, **kw)  # type: ignore[arg-type]
    for q, qd in [(q0[:5], None), (np.full(6, np.nan), None), (q0, np.zeros(7)), (q0, np.full(6, np.inf))]:
        with pytest.raises(ConfigError):
            SpatialPlant(arm, None, q, qd)


def test_hold_brakes_the_joints_and_the_wrench_is_the_resting_one(arms: dict[str, SpatialArm]) -> None:
    arm = arms["panda"]
    contact = _table(arm, Q0["panda"], 0.002, d_f=100.0, mu=0.5)
    plant = SpatialPlant(arm, contact, Q0["panda"], np.full(7, 0.3))
    moving = plant.wrench.copy()
    held = plant.hold(20)
    np.testing.assert_array_equal(held.q, np.tile(Q0["panda"], (20, 1)))
    assert not np.any(held.qd) and not np.any(plant.qd)
    resting = SpatialPlant(arm, contact, Q0["panda"]).wrench
    np.testing.assert_array_equal(held.wrench[-1], resting)
    assert not np.array_equal(moving, resting)  # damping and friction acted while it moved
    np.testing.assert_allclose(held.t, (1 + np.arange(20)) * MAX_STEP)


def test_joints_other_than_revolute_or_prismatic_are_refused() -> None:
    model = pin.Model()
    jid = model.addJoint(0, pin.JointModelTranslation(), pin.SE3.Identity(), "xyz")
    model.appendBodyToJoint(jid, pin.Inertia.FromSphere(1.0, 0.1), pin.SE3.Identity())
    model.addFrame(pin.Frame("tool", jid, pin.SE3.Identity(), pin.FrameType.OP_FRAME))
    with pytest.raises(ModelError, match="revolute and prismatic"):
        Chain.from_model(model, "tool")


def test_a_prismatic_joint_and_a_tree(arms: dict[str, SpatialArm]) -> None:
    """The Panda with its fingers free: two prismatic joints on the hand, a tree; ABA still M⁻¹(τ − nle)."""
    arm = SpatialArm.from_urdf(erd.load("panda").urdf, "panda_hand_tcp", name="panda9")
    rng = np.random.default_rng(4)
    data = arm.model.createData()
    for _ in range(10):
        q, qd, tau = _state(rng, arm)
        qdd = SpatialPlant(arm, None, q, qd).acceleration(tau)
        pa = pin.aba(arm.model, data, q, qd, tau)
        assert np.max(np.abs(qdd - pa)) <= 1e-12 * max(np.max(np.abs(pa)), 1.0)
