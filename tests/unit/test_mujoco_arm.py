"""bench/_mujoco_arm.py builds the same arm in MuJoCo as nldamp's closed-form PAPER_ARM.

The benchmark's MuJoCo figures are only a fair reference if MuJoCo steps the same dynamics:
M(q), C + G, the contact variant's forces and whole RK4 trajectories are compared here.
"""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

pytest.importorskip("mujoco", reason="mujoco is not installed: pip install -e '.[test]' brings it, "
                                     "to check the MuJoCo benchmark arm")

from nldamp.model.planar import PAPER_ARM

BENCH = Path(__file__).resolve().parents[2] / "bench"


def _load_bench_module() -> ModuleType:
    """bench/ is not a package: load _mujoco_arm.py from its path."""
    spec = importlib.util.spec_from_file_location("_mujoco_arm", BENCH / "_mujoco_arm.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("_mujoco_arm", module)
    spec.loader.exec_module(module)
    return module


mj_arm = _load_bench_module()


def test_mjcf_compiles_to_the_arm() -> None:
    model, _ = mj_arm.load()
    assert (model.nq, model.nv, model.nu) == (3, 3, 3)
    assert model.opt.timestep == pytest.approx(1e-4)
    assert model.opt.integrator == mj_arm.mujoco.mjtIntegrator.mjINT_RK4
    np.testing.assert_allclose(model.opt.gravity, [0.0, -9.81, 0.0])
    np.testing.assert_allclose(model.body_mass[1:], PAPER_ARM.masses)
    assert not np.any(model.dof_damping) and not np.any(model.dof_armature) and not np.any(model.dof_frictionloss)


def test_mass_matrix_and_bias_match_the_closed_form() -> None:
    chk = mj_arm.same_arm_check(samples=100, seed=3)
    assert chk["mass_matrix_max_rel"] < 1e-8    # only the 1e-9 kg m² body inertias differ
    assert chk["bias_max_rel"] < 1e-10


def test_mass_matrix_at_one_pose() -> None:
    model, data = mj_arm.load()
    q = np.array([0.3, 0.9, 0.6])
    np.testing.assert_allclose(mj_arm.mass_matrix(model, data, q), PAPER_ARM.terms(q, np.zeros(3)).mass,
                               rtol=0, atol=1e-8)


def test_contact_variant_matches_the_workpiece_law_in_contact() -> None:
    q0, tau, wp = mj_arm.contact_setup()
    model, data = mj_arm.load(workpiece=wp)
    rng = np.random.default_rng(7)
    for _ in range(20):
        q, qd = q0 + rng.normal(0.0, 2e-4, 3), rng.normal(0.0, 1.0, 3)
        t = PAPER_ARM.terms(q, qd)
        assert wp.penetration(t.pose) > 0.0
        data.qpos[:], data.qvel[:], data.ctrl[:3] = q, qd, tau
        mj_arm.mujoco.mj_forward(model, data)
        qdd = np.linalg.solve(t.mass, tau - t.coriolis - t.gravity - t.jacobian.T @ wp.wrench(t.pose))
        np.testing.assert_allclose(data.qacc, qdd, rtol=0, atol=1e-7)


def test_normal_spring_is_one_sided() -> None:
    q0, _, wp = mj_arm.contact_setup()
    model, data = mj_arm.load(workpiece=wp)
    rng = np.random.default_rng(8)
    depths = []
    for _ in range(40):
        data.qpos[:] = q0 + rng.normal(0.0, 5e-3, 3)
        mj_arm.mujoco.mj_forward(model, data)
        d = wp.penetration(PAPER_ARM.pose(np.array(data.qpos)))
        depths.append(d)
        assert data.actuator_length[3] == pytest.approx(d, abs=1e-12)
        assert data.actuator_force[3] == pytest.approx(-wp.k_f * max(d, 0.0), abs=1e-8)
    assert min(depths) < 0.0 < max(depths)      # both sides of the surface were visited


@pytest.mark.parametrize("contact", [False, True], ids=["free", "contact"])
def test_rk4_trajectory_matches_the_plant(contact: bool) -> None:
    assert mj_arm.trajectory_check(contact=contact, steps=2000) < 1e-9


def test_step_rates_are_positive_floats() -> None:
    rates = mj_arm.mujoco_step_rates(seconds=0.05)
    assert set(rates) == {"mj_step_loop_steps_per_s", "rollout_1thread_steps_per_s", "mj_step_nstep_steps_per_s"}
    assert all(isinstance(v, float) and v > 0 for v in rates.values())
