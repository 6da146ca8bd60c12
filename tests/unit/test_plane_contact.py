"""nldamp.sim.plane_contact: the spatial contact law, its planar special case and its checks."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nldamp.errors import ConfigError
from nldamp.sim.contact import FlatWorkpiece
from nldamp.sim.plane_contact import PlaneContact

EPS = np.finfo(float).eps


def _rot_z(phi: float) -> np.ndarray:
    c, s = math.cos(phi), math.sin(phi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _rotvec(axis: np.ndarray, angle: float) -> np.ndarray:
    """Rodrigues, for building tool rotations."""
    k = axis / np.linalg.norm(axis)
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * K @ K


@pytest.mark.parametrize("phi_n", [1.7, -2.9, 0.0, 0.4])
def test_the_planar_contact_is_the_special_case(phi_n: float) -> None:
    """face (1, 0, 0), normal in the xy plane, a rotation about z: (F_x, F_y) bit for bit, τ_z = k_τ(φ − φ_n)
    to the rounding of φ − φ_n itself, and nothing out of the plane."""
    wp = FlatWorkpiece(phi_n, (0.3, 1.2), 10_000.0, 50.0)
    pc = PlaneContact.from_workpiece(wp)
    assert pc.face == (1.0, 0.0, 0.0)
    rng = np.random.default_rng(11)
    touching = 0
    for _ in range(2000):
        phi = phi_n + rng.uniform(-3.0, 3.0)  # |φ − φ_n| < π: the rotation vector's range
        x, y = 0.3 + rng.uniform(-0.01, 0.01), 1.2 + rng.uniform(-0.01, 0.01)
        planar = wp.wrench(np.array([x, y, phi]))
        ours = pc.wrench(_rot_z(phi), [x, y, 0.0], [0.0, 0.0, 0.0])
        assert ours[0] == planar[0] and ours[1] == planar[1]
        assert ours[2] == ours[3] == ours[4] == 0.0
        assert abs(ours[5] - planar[2]) <= 4 * EPS * wp.k_tau * max(abs(phi), abs(phi_n), 1.0)
        touching += planar[0] != 0.0
        assert pc.penetration([x, y, 0.0]) == pytest.approx(wp.penetration(np.array([x, y, phi])), abs=1e-15)
    assert 500 < touching < 1500


def test_no_contact_no_force_and_the_normal_force_never_pulls() -> None:
    pc = PlaneContact((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), k_f=1e4, d_f=100.0, k_tau=50.0, mu=0.5)
    tilted = _rotvec(np.array([1.0, 0.0, 0.0]), 0.3) @ np.diag([1.0, -1.0, -1.0])
    assert not np.any(pc.wrench(tilted, [0.0, 0.0, 1e-3], [0.1, 0.0, -1.0]))       # above the surface
    assert not np.any(pc.wrench(tilted, [0.0, 0.0, 0.0], [0.1, 0.0, -1.0]))        # on it, d = 0
    # 1 mm deep but leaving at 1 m/s: k_f d + d_f ḋ = 10 − 100 < 0, clipped, so no force and no friction;
    # the face still touches (d > 0), so the couple stays, as the planar law's τ_z (eq. 4) does
    w = pc.wrench(tilted, [0.0, 0.0, -1e-3], [0.1, 0.0, 1.0])
    assert not np.any(w[:3])
    np.testing.assert_allclose(w[3:], [50.0 * 0.3, 0.0, 0.0], atol=1e-12)
    # entering: the damping adds
    w = pc.wrench(np.diag([1.0, -1.0, -1.0]), [0.0, 0.0, -1e-3], [0.0, 0.0, -0.1])
    np.testing.assert_allclose(w, [0.0, 0.0, -(10.0 + 10.0), 0.0, 0.0, 0.0], atol=1e-12)


def test_force_along_n_friction_along_the_sliding_and_only_the_couple_as_moment() -> None:
    n = np.array([0.3, -0.5, 0.8])
    n /= np.linalg.norm(n)
    pc = PlaneContact((0.1, 0.2, 0.3), tuple(n), k_f=2e4, k_tau=40.0, face=(0.0, 0.0, 1.0), mu=0.4, v_eps=1e-3)
    rng = np.random.default_rng(5)
    for _ in range(200):
        d = rng.uniform(1e-4, 5e-3)
        t1 = np.cross(n, rng.normal(size=3))
        p = np.array(pc.point) + d * n + t1 * 0.05 / np.linalg.norm(t1)  # slid along the surface: same d
        v = rng.normal(size=3)
        # a tool whose face is tilted from n by ≤ 0.5 rad about an in-plane axis
        R0 = _rotvec(np.cross([0.0, 0.0, 1.0], n), math.acos(n[2]))             # face → n
        axis = np.cross(n, rng.normal(size=3))
        R = _rotvec(axis, rng.uniform(0.0, 0.5)) @ R0 @ _rotvec(np.array([0.0, 0.0, 1.0]), rng.uniform(-3, 3))
        w = pc.wrench(R, p, v)
        F, tau = w[:3], w[3:]
        fn = pc.k_f * d
        assert F @ n == pytest.approx(fn, rel=1e-12)
        vt = v - (v @ n) * n
        np.testing.assert_allclose(F - fn * n, pc.mu * fn * vt / math.sqrt(vt @ vt + pc.v_eps**2), atol=1e-10)
        assert (F - fn * n) @ vt > 0.0  # the tool drags the workpiece along: on the arm, −F opposes the sliding
        a = R @ np.array(pc.face)
        angle = math.acos(np.clip(a @ n, -1.0, 1.0))
        assert np.linalg.norm(tau) == pytest.approx(pc.k_tau * angle, rel=1e-9, abs=1e-12)
        assert abs(tau @ n) < 1e-12 * pc.k_tau                   # in-plane: no spin about n
        if angle > 1e-6:  # the couple turns a back onto n: θ is the rotation n → a
            np.testing.assert_allclose(_rotvec(tau, angle) @ n, a, atol=1e-9)
        # the moment is about the tool point: moving the workpiece's point changes nothing in τ
        moved = PlaneContact(tuple(np.array(pc.point) + 0.3 * np.cross(n, [1.0, 0.0, 0.0])), pc.normal,
                             k_f=pc.k_f, k_tau=pc.k_tau, mu=pc.mu)
        np.testing.assert_allclose(moved.wrench(R, p, v), w, atol=1e-9)


def test_the_face_turned_away_is_a_half_turn_about_an_in_plane_axis() -> None:
    pc = PlaneContact((0.0, 0.0, 0.0), (0.0, 0.0, -1.0), k_tau=10.0)
    w = pc.wrench(np.eye(3), [0.0, 0.0, -1e-3], [0.0, 0.0, 0.0])  # a = +z = −n
    assert np.linalg.norm(w[3:]) == pytest.approx(10.0 * math.pi)
    assert w[5] == 0.0


def test_normalised_and_validated() -> None:
    pc = PlaneContact((0, 0, 0), (0, 0, -2), face=(3, 0, 0))
    assert pc.normal == (0.0, 0.0, -1.0) and pc.face == (1.0, 0.0, 0.0)
    assert pc.penetration([1.0, 2.0, -0.25]) == 0.25
    bad = [dict(normal=(0, 0, 0)), dict(normal=(0, math.nan, 1)), dict(point=(0, 0, math.inf)),
           dict(point=(0, 0)), dict(face=(0, 0, 0)), dict(k_f=0.0), dict(k_f=-1.0), dict(d_f=-1.0),
           dict(k_tau=-1.0), dict(mu=-0.1), dict(mu=math.nan), dict(v_eps=0.0), dict(normal="up")]
    for kw in bad:
        args = {"point": (0, 0, 0), "normal": (0, 0, 1)} | kw
        with pytest.raises(ConfigError):
            PlaneContact(**args)  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        pc.wrench(np.eye(2), [0, 0, 0], [0, 0, 0])
    with pytest.raises(ConfigError):
        pc.wrench(np.eye(3), [0, 0, math.nan], [0, 0, 0])
    with pytest.raises(ConfigError):
        pc.penetration([0, 0])
