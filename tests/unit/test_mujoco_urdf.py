"""bench/_mujoco_urdf.py puts the UR5 and the Panda in MuJoCo with Pinocchio's dynamics.

The spatial benchmark's MuJoCo figures (bench/spatial_plant.py) are only a fair reference if MuJoCo
steps the same arm: M(q) and C + G against Pinocchio at random states, the contact variant's
accelerations and a whole RK4 trajectory against nldamp's SpatialPlant.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="mujoco is not installed: pip install -e '.[test]' brings it")
pytest.importorskip("pinocchio")
pytest.importorskip("example_robot_data")

import example_robot_data as erd

from nldamp.model.spatial import SpatialArm
from nldamp.sim.plane_contact import PlaneContact
from nldamp.sim.plant import MAX_STEP
from nldamp.sim.spatial_plant import SpatialPlant

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _load_bench_module() -> ModuleType:
    """bench/ is not a package: load _mujoco_urdf.py from its path."""
    spec = importlib.util.spec_from_file_location("_mujoco_urdf", BENCH / "_mujoco_urdf.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("_mujoco_urdf", module)
    spec.loader.exec_module(module)
    return module


mj = _load_bench_module()
Robot = tuple[SpatialArm, str, tuple[str, ...], np.ndarray]
ROBOTS = ["ur5", "panda"]


@pytest.fixture(scope="module", params=ROBOTS)
def robot(request: pytest.FixtureRequest) -> Robot:
    return mj.robot(request.param)


def _press(arm: SpatialArm, q0: np.ndarray, force: float) -> PlaneContact:
    """A table under the tool (its face, the tool's z, pointing down at q0) pressed with ``force`` N."""
    R, p = arm.tool_pose(q0)
    n = R[:, 2]
    return PlaneContact(tuple(p - force / 1e4 * n), tuple(n), k_f=1e4)


def test_the_urdf_compiles_to_the_arm(robot: Robot) -> None:
    arm, path, lock, _ = robot
    model, _ = mj.load(arm, path, lock)
    n = arm.n_joints
    assert (model.nq, model.nv, model.nu) == (n, n, 0)
    assert model.opt.timestep == pytest.approx(MAX_STEP)
    assert model.opt.integrator == mj.mujoco.mjtIntegrator.mjINT_RK4
    np.testing.assert_allclose(model.opt.gravity, [0.0, 0.0, -9.81])
    assert not np.any(model.dof_damping) and not np.any(model.dof_armature) and not np.any(model.dof_frictionloss)
    assert not np.any(model.jnt_limited) and not np.any(model.jnt_stiffness)
    assert model.ngeom == 0  # visual and collision geometry gone: no mesh read, no inertia from geometry
    # every link's mass is there: Pinocchio's bodies (the base's on joint 0, locked links merged) are MuJoCo's
    pin_mass = sum(arm.model.inertias[j].mass for j in range(arm.model.njoints))
    assert model.body_mass.sum() == pytest.approx(pin_mass, rel=1e-12)


def test_mass_matrix_and_bias_match_pinocchio(robot: Robot) -> None:
    arm, path, lock, _ = robot
    chk = mj.same_arm_check(arm, path, lock, samples=60, seed=3)
    # measured ~2e-15 for both arms: the URDF's inertias are kept exactly (a balanced or geometry-derived
    # inertia, or a lost link, differs by far more than 1e-10)
    assert chk["mass_matrix_max_rel"] < 1e-10
    assert chk["bias_max_rel"] < 1e-10


def test_locking_is_pinocchios_reduced_model() -> None:
    """Unlocked, the Panda has its 9 joints in MuJoCo as in Pinocchio; locked, 7 (fingers fixed at 0)."""
    arm9 = SpatialArm.from_urdf(erd.load("panda").urdf, "panda_hand_tcp")
    assert mj.load(arm9, erd.load("panda").urdf)[0].nv == 9
    chk = mj.same_arm_check(arm9, erd.load("panda").urdf, samples=20, seed=4)
    assert chk["mass_matrix_max_rel"] < 1e-10 and chk["bias_max_rel"] < 1e-10
    with pytest.raises(ValueError, match="not in the URDF"):
        mj.urdf_text(erd.load("panda").urdf, ["no_such_joint"])


def test_the_contact_variant_is_the_plants_contact(robot: Robot) -> None:
    """Pressing on the table near q0: MuJoCo's q̈ with its spring actuator = the SpatialPlant's."""
    arm, path, lock, q0 = robot
    contact = _press(arm, q0, 20.0)
    model, data = mj.load(arm, path, lock, contact=contact)
    rng = np.random.default_rng(7)
    n = arm.n_joints
    touching = 0
    for _ in range(30):
        q, qd = q0 + rng.normal(0.0, 2e-3, n), rng.normal(0.0, 0.5, n)
        tau = rng.uniform(-10.0, 10.0, n)
        plant = SpatialPlant(arm, contact, q, qd)
        touching += plant.wrench[2] != 0.0
        data.qpos[:], data.qvel[:], data.qfrc_applied[:] = q, qd, tau
        mj.mujoco.mj_forward(model, data)
        ours = plant.acceleration(tau)
        np.testing.assert_allclose(data.qacc, ours, rtol=0, atol=1e-9 * np.max(np.abs(ours)))
    assert 5 < touching < 30  # both sides of the surface were tried


def test_rk4_trajectories_agree_in_contact(robot: Robot) -> None:
    """0.2 s pressing 20 N from a small velocity under the holding torque: the same RK4 trajectory."""
    arm, path, lock, q0 = robot
    contact = _press(arm, q0, 20.0)
    n = arm.n_joints
    t = arm.terms(q0, np.zeros(n))
    tau = t.nle + t.jacobian.T @ contact.wrench(t.rotation, t.position, np.zeros(3))
    qd0 = np.random.default_rng(9).normal(0.0, 0.05, n)
    model, data = mj.load(arm, path, lock, contact=contact)
    data.qpos[:], data.qvel[:], data.qfrc_applied[:] = q0, qd0, tau
    mj.mujoco.mj_step(model, data, 2000)
    run = SpatialPlant(arm, contact, q0, qd0).advance(tau, 2000)
    assert np.all(run.wrench[:, 2] != 0.0)
    np.testing.assert_allclose(data.qpos, run.q[-1], rtol=0, atol=1e-10)
    np.testing.assert_allclose(data.qvel, run.qd[-1], rtol=0, atol=1e-8)
