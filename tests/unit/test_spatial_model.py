"""The spatial model (nldamp/model/spatial.py) and the named robots (nldamp/model/robots.py), checked against
finite differences, against Pinocchio's own algorithms on fresh data, and against the planar arm's closed form."""

from __future__ import annotations

import importlib.util
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio")

import pinocchio as pin

from nldamp.errors import ConfigError, ModelError
from nldamp.model.planar import PAPER_ARM, PlanarArm
from nldamp.model.robots import PAPER_ARM_URDF, ROBOTS, RobotSpec, load_robot, robot_spec
from nldamp.model.spatial import SpatialArm

from ._support import random_arm

robots_extra = pytest.mark.skipif(importlib.util.find_spec("example_robot_data") is None,
                                  reason="needs the robots extra (example-robot-data)")


def _arm(name: str) -> SpatialArm:
    if name == "planar":
        return SpatialArm.from_planar(PAPER_ARM)
    if name == "planar5":
        return SpatialArm.from_planar(random_arm(50, 5))
    return load_robot(name)[0]


ARMS = ["ur5", "panda", "planar", "planar5"]
arms = pytest.mark.parametrize("name", ARMS)


def _states(arm: SpatialArm, seed: int, k: int) -> list[tuple[np.ndarray, np.ndarray]]:
    rng = np.random.default_rng(seed)
    n = arm.n_joints
    return [(rng.uniform(-np.pi, np.pi, n), rng.uniform(-2.0, 2.0, n)) for _ in range(k)]


# Central differences with h = 1e-5: truncation h²/6·|f'''| with |f'''| of a pose about its reach (≤ 2 m) for a
# joint-unit direction, ≈ 3e-11, and rounding ε·|f|/h ≈ 1e-11 (seen: ≤ 5e-11); 1e-8 leaves a margin of two orders
# while a wrong column, frame or sign is off by O(0.1). The log map's own error is O(h²) too (R₊R₋ᵀ is
# exp(2h ω̂ + O(h³))).
H, FD = 1e-5, 1e-8


def _log3(R: np.ndarray) -> np.ndarray:
    return np.asarray(pin.log3(R))


def _diff_pose(arm: SpatialArm, q: np.ndarray, d: np.ndarray) -> np.ndarray:
    """(ṗ; ω) along q̇ = d by central differences: translation, and the rotation through log(R₊ R₋ᵀ) / 2h."""
    (Rp, pp), (Rm, pm) = arm.tool_pose(q + H * d), arm.tool_pose(q - H * d)
    return np.concatenate([(pp - pm) / (2 * H), _log3(Rp @ Rm.T) / (2 * H)])


@arms
def test_jacobian_is_the_derivative_of_the_pose(name: str) -> None:
    arm = _arm(name)
    for q, _ in _states(arm, 1, 8):
        J = arm.terms(q, np.zeros(arm.n_joints)).jacobian
        assert J.shape == (6, arm.n_joints)
        fd = np.column_stack([_diff_pose(arm, q, e) for e in np.eye(arm.n_joints)])
        np.testing.assert_allclose(J, fd, rtol=0, atol=FD)


@arms
def test_jdot_qdot_is_the_derivative_of_j_qdot_at_zero_qdd(name: str) -> None:
    arm = _arm(name)
    for q, qd in _states(arm, 2, 8):
        jdqd = arm.terms(q, qd).jdot_qdot

        def j_qd(x: np.ndarray, qd: np.ndarray = qd) -> np.ndarray:
            return arm.terms(x, qd).jacobian @ qd

        # the same difference along q̇, of J q̇: its third derivative carries |q̇|⁴ (|q̇_i| ≤ 2, up to 7 joints), so
        # truncation reaches a few 1e-9 here (seen: ≤ 3e-9); 3e-7 keeps the margin of two orders
        np.testing.assert_allclose(jdqd, (j_qd(q + H * qd) - j_qd(q - H * qd)) / (2 * H), rtol=0, atol=30 * FD)


@arms
def test_mass_nle_and_gravity_are_pinocchios(name: str) -> None:
    arm = _arm(name)
    data = arm.model.createData()  # fresh data: nothing shared with the arm's own
    zero = np.zeros(arm.n_joints)
    for q, qd in _states(arm, 3, 10):
        t = arm.terms(q, qd)
        assert np.array_equal(t.mass, t.mass.T)
        assert np.linalg.eigvalsh(t.mass).min() > 0.0
        M = pin.crba(arm.model, data, q)
        np.testing.assert_allclose(t.mass, np.triu(M) + np.triu(M, 1).T, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(t.nle, pin.rnea(arm.model, data, q, qd, zero), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(arm.gravity(q), pin.rnea(arm.model, data, q, zero, zero), rtol=1e-12, atol=1e-12)
        R, p = arm.tool_pose(q)
        np.testing.assert_array_equal(R, t.rotation)
        np.testing.assert_array_equal(p, t.position)


@pytest.mark.parametrize("planar", [PAPER_ARM, random_arm(30, 3), random_arm(50, 5)], ids=["paper", "r3", "r5"])
def test_the_planar_arm_in_space_is_the_closed_form(planar: PlanarArm) -> None:
    arm = SpatialArm.from_planar(planar)
    tol = {"rtol": 1e-9, "atol": 1e-9}
    for q, qd in _states(arm, 4, 30):
        s, c = arm.terms(q, qd), planar.terms(q, qd)
        yaw = np.arctan2(s.rotation[1, 0], s.rotation[0, 0])
        np.testing.assert_allclose(s.position, [c.pose[0], c.pose[1], 0.0], **tol)
        assert abs(np.remainder(yaw - c.pose[2] + np.pi, 2 * np.pi) - np.pi) < 1e-9
        np.testing.assert_allclose(s.rotation[:, 2], [0.0, 0.0, 1.0], **tol)  # the tool turns about z only
        np.testing.assert_allclose(s.jacobian[[0, 1, 5]], c.jacobian, **tol)
        np.testing.assert_allclose(s.jacobian[[2, 3, 4]], 0.0, **tol)
        np.testing.assert_allclose(s.jdot_qdot[[0, 1, 5]], c.jdot_qdot, **tol)
        np.testing.assert_allclose(s.mass, c.mass, **tol)
        np.testing.assert_allclose(s.nle, c.coriolis + c.gravity, **tol)
        np.testing.assert_allclose(arm.gravity(q), c.gravity, **tol)


def test_the_paper_arm_urdf_is_the_paper_arm() -> None:
    # the shipped URDF, loaded with the planar gravity (0, −9.81, 0): the "check of truth" input of issue 15
    assert PAPER_ARM_URDF.is_file()
    urdf = SpatialArm.from_urdf(str(PAPER_ARM_URDF), "tool", gravity=(0.0, -9.81, 0.0))
    ref = SpatialArm.from_planar(PAPER_ARM)
    named, q0 = load_robot("paper")
    assert q0.tolist() == [0.3, 0.9, 0.6]
    tol = {"rtol": 1e-9, "atol": 1e-9}
    for q, qd in _states(ref, 5, 30):
        a, b, c = urdf.terms(q, qd), ref.terms(q, qd), named.terms(q, qd)
        for got in (a, c):
            for field in ("rotation", "position", "jacobian", "jdot_qdot", "mass", "nle"):
                np.testing.assert_allclose(getattr(got, field), getattr(b, field), **tol, err_msg=field)
    np.testing.assert_allclose(urdf.limits.tau_max, 1000.0)


# -------------------------------------------------------------------- refusals

_ZERO = 'ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"'


def _urdf(tmp_path: Path, joints: str, links: int = 2) -> str:
    body = "".join(f'<link name="l{i}"><inertial><origin xyz="1 0 0"/><mass value="1"/><inertia {_ZERO}/>'
                   f'</inertial></link>' for i in range(1, links + 1))
    path = tmp_path / "arm.urdf"
    path.write_text(f'<?xml version="1.0"?>\n<robot name="t"><link name="base"/>{body}{joints}</robot>\n')
    return str(path)


def _joint(name: str, kind: str, parent: str, child: str, limit: str = "") -> str:
    return (f'<joint name="{name}" type="{kind}"><parent link="{parent}"/><child link="{child}"/>'
            f'<origin xyz="1 0 0"/><axis xyz="0 0 1"/>{limit}</joint>')


LIMIT = '<limit lower="-1" upper="1" effort="5" velocity="2"/>'


def test_a_continuous_joint_is_refused_by_name(tmp_path: Path) -> None:
    path = _urdf(tmp_path, _joint("j1", "revolute", "base", "l1", LIMIT) + _joint("spin", "continuous", "l1", "l2"))
    with pytest.raises(ModelError, match=r"\['spin'\].*continuous"):
        SpatialArm.from_urdf(path, "l2")


def test_bad_files_frames_locks_and_gravity_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ModelError, match=r"cannot load URDF .*nope\.urdf.*no such file"):
        SpatialArm.from_urdf(str(tmp_path / "nope.urdf"), "tool")
    (tmp_path / "bad.urdf").write_text("<robot>")
    with pytest.raises(ModelError, match="cannot load URDF"):
        SpatialArm.from_urdf(str(tmp_path / "bad.urdf"), "tool")
    path = _urdf(tmp_path, _joint("j1", "revolute", "base", "l1", LIMIT) + _joint("j2", "revolute", "l1", "l2", LIMIT))
    assert SpatialArm.from_urdf(path, "l2").n_joints == 2
    with pytest.raises(ModelError, match="tool frame 'tcp' not in the model"):
        SpatialArm.from_urdf(path, "tcp")
    with pytest.raises(ModelError, match="joint 'j9' to lock is not a joint of the model"):
        SpatialArm.from_urdf(path, "l2", lock=("j9",))
    # the base is joint 0 of every Pinocchio model: Pinocchio locks nothing and says nothing
    with pytest.raises(ModelError, match="joint 'universe' to lock is not a joint"):
        SpatialArm.from_urdf(path, "l2", lock=("universe",))
    with pytest.raises(ModelError, match="joint 'j2' to lock is named twice"):
        SpatialArm.from_urdf(path, "l2", lock=("j2", "j2"))
    assert SpatialArm.from_urdf(path, "l2", lock=("j2",)).n_joints == 1
    for g in ((0.0, -9.81), (0.0, float("nan"), 0.0)):
        with pytest.raises(ConfigError, match="gravity must be 3 finite values"):
            SpatialArm.from_urdf(path, "l2", gravity=g)


@pytest.mark.parametrize("method", ["terms", "tool_pose", "gravity", "points"])
def test_wrong_q_shapes_are_refused(method: str) -> None:
    arm = SpatialArm.from_planar(PAPER_ARM)
    call: Callable[[np.ndarray], object] = (
        (lambda q: arm.terms(q, np.zeros(3))) if method == "terms" else getattr(arm, method))
    for bad in (np.zeros(2), np.zeros(4), np.zeros((3, 1)), np.float64(0.0)):
        with pytest.raises(ConfigError, match=r"q: expected 3 joint values, got shape"):
            call(bad)
    with pytest.raises(ConfigError, match=r"qd: expected 3 joint values, got shape \(2,\)"):
        arm.terms(np.zeros(3), np.zeros(2))


# -------------------------------------------------------------------- limits

@robots_extra
def test_the_urdf_limits_reach_the_arm() -> None:
    ur5, panda = load_robot("ur5")[0], load_robot("panda")[0]
    assert ur5.limits.tau_max.tolist() == [150.0] * 3 + [28.0] * 3
    assert panda.limits.tau_max.tolist() == [87.0] * 4 + [12.0] * 3
    assert panda.limits.q_max[3] == pytest.approx(-0.0698)  # joint 4 never straightens: a negative upper limit
    assert np.all(panda.limits.q_min < panda.limits.q_max) and np.all(np.isfinite(panda.limits.qd_max))


def test_limits_are_inf_where_the_urdf_gives_none(tmp_path: Path) -> None:
    # j1: a slide of [0, 0.5] m (a zero bound is a bound) without effort or speed; j2: no range at all
    path = _urdf(tmp_path, _joint("j1", "prismatic", "base", "l1", '<limit lower="0" upper="0.5" effort="0" '
                                  'velocity="0"/>') + _joint("j2", "revolute", "l1", "l2", '<limit effort="7" '
                                                             'velocity="2"/>'))
    lim = SpatialArm.from_urdf(path, "l2").limits
    assert lim.q_min.tolist() == [0.0, -np.inf]
    assert lim.q_max.tolist() == [0.5, np.inf]
    assert lim.qd_max.tolist() == [np.inf, 2.0]
    assert lim.tau_max.tolist() == [np.inf, 7.0]


# -------------------------------------------------------------------- the named robots

@robots_extra
@pytest.mark.parametrize(("name", "n"), [("ur5", 6), ("panda", 7)])
def test_the_named_robots_load_with_the_tool_down_at_q0(name: str, n: int) -> None:
    arm, q0 = load_robot(name)
    assert arm.n_joints == n and q0.shape == (n,) and arm.name == name
    assert arm.tool_frame == ROBOTS[name].tool_frame
    R, p = arm.tool_pose(q0)
    np.testing.assert_allclose(R[:, 2], [0.0, 0.0, -1.0], atol=1e-9)  # tool z = −base z
    assert p[2] > 0.3  # above the base, in reach of a table in front of it
    print(f"{name}: tool point at q0 = {np.round(p, 4).tolist()} m")


def test_unknown_robots_are_refused_with_the_choices() -> None:
    for bad in ("ur10", "", "UR5"):
        with pytest.raises(ConfigError, match=r"unknown robot .*: choose one of panda, paper, ur5"):
            load_robot(bad)
    assert robot_spec("paper") is ROBOTS["paper"]


def test_a_missing_example_robot_data_is_refused_with_the_install_hint(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setitem(sys.modules, "example_robot_data", None)  # import then raises ImportError
    with pytest.raises(ModelError, match=r"pip install 'nldamp\[robots\]'"):
        load_robot("ur5")
    assert load_robot("paper")[0].n_joints == 3  # nldamp's own URDF needs no extra


@robots_extra
def test_a_spec_out_of_step_with_its_urdf_is_refused() -> None:
    spec = RobotSpec("short", "example-robot-data", ROBOTS["ur5"].urdf, "tool0", q0=(0.0,) * 5)
    with pytest.raises(ModelError, match="q0 has 5 values for 6 joints"):
        spec.load()
    gone = RobotSpec("gone", "example-robot-data", "ur_description/urdf/nope.urdf", "tool0", q0=(0.0,) * 6)
    with pytest.raises(ModelError, match=r"nope\.urdf is not in the installed example-robot-data"):
        gone.load()
