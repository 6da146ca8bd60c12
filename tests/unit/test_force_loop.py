"""The outer force loop of eq. 12 and its exact discretisation over one control period."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from nldamp.control.damping import NonlinearDamping
from nldamp.control.force_loop import ForceLaw, exact_step, force_loop_step
from nldamp.errors import ConfigError

Z_SWITCH = 1e-3  # where exact_step changes from the series to expm1
RTOL, ATOL = 1e-12, 1e-15  # DOP853's tolerances for the reference solution


def _ode_reference(p: float, v: float, u: float, c: float, ka: float,
                   T: float) -> tuple[float, float, float, float]:
    """(p, ṗ) at T by DOP853, and what it promises for each: steps · (rtol · max|y| + atol), the local
    errors of its steps summed (as AxisRun.error_bound; an estimate, not a strict bound)."""
    sol = solve_ivp(lambda _t, x: [x[1], (u - c * x[1]) / ka], (0.0, T), [p, v], method="DOP853",
                    rtol=RTOL, atol=ATOL)
    assert sol.success
    steps = sol.t.size - 1
    tol_p, tol_v = (steps * (RTOL * float(np.max(np.abs(y))) + ATOL) for y in sol.y)
    return float(sol.y[0, -1]), float(sol.y[1, -1]), tol_p, tol_v


def _series_reference(p: float, v: float, u: float, c: float, ka: float, T: float) -> tuple[float, float]:
    """The same closed form with φ₁, φ₂ summed to 30 terms: exact to rounding for z ≲ 1."""
    z = c * T / ka
    phi1 = sum((-z) ** k / math.factorial(k + 1) for k in range(30))
    phi2 = sum((-z) ** k / math.factorial(k + 2) for k in range(30))
    b = u / ka
    return p + v * T * phi1 + b * T * T * phi2, v * math.exp(-z) + b * T * phi1


CASES = [
    # (p, v, u, c, ka, T)
    (0.0, 0.0, 20.0, 0.0, 1.0, 1e-3),        # c = 0: pure double integrator
    (0.3, -0.2, 5.0, 0.0, 2.0, 0.5),
    (0.0, 0.1, 20.0, 1e-6, 1.0, 1e-3),       # tiny c, deep in the series branch
    (0.1, 0.5, -3.0, 0.999, 1.0, 1e-3),      # z just below the switch
    (0.1, 0.5, -3.0, 1.001, 1.0, 1e-3),      # z just above it
    (0.0, 0.0, 20.0, 20.0, 1.0, 1e-3),       # the paper's low-damping gain at 1 kHz
    (0.0, 0.2, 20.0, 420.0, 1.0, 1e-3),      # low damping + α
    (-1.0, 2.0, 7.0, 150.0, 1.0, 0.05),      # z = 7.5
    (0.0, 1.0, 0.0, 3.0, 0.2, 2.0),          # z = 30: velocity all but gone
    (0.5, -1.0, 100.0, 50.0, 5.0, 0.1),      # z = 1
]


@pytest.mark.parametrize(("p", "v", "u", "c", "ka", "T"), CASES)
def test_exact_step_matches_ode_solution(p: float, v: float, u: float, c: float, ka: float,
                                         T: float) -> None:
    got = exact_step(p, v, u, c, ka, T)
    ref_p, ref_v, tol_p, tol_v = _ode_reference(p, v, u, c, ka, T)
    # at what DOP853's steps add up to (the closed form's rounding is far below it), with 4× slack as in
    # test_stability: rtol · |p| per step, not a fraction of the change over the step
    assert abs(got[0] - ref_p) <= 4.0 * tol_p
    assert abs(got[1] - ref_v) <= 4.0 * tol_v


def test_zero_damping_is_the_double_integrator() -> None:
    p, v, u, ka, T = 0.3, -0.2, 5.0, 2.0, 0.5
    got = exact_step(p, v, u, 0.0, ka, T)
    assert got[0] == pytest.approx(p + v * T + 0.5 * u / ka * T * T, rel=1e-15)
    assert got[1] == pytest.approx(v + u / ka * T, rel=1e-15)


def test_steady_velocity_is_u_over_c() -> None:
    # after many time constants ṗ → u/c, whatever it started at
    _, v = exact_step(0.0, -5.0, 20.0, 150.0, 1.0, 1.0)
    assert v == pytest.approx(20.0 / 150.0, rel=1e-14)


@pytest.mark.parametrize("rel", [1e-12, 1e-9, 1e-6, 1e-3])
def test_continuous_across_the_series_switch(rel: float) -> None:
    ka, T, p, v, u = 1.3, 1e-3, 0.0, 0.7, 20.0
    results = []
    for side in (-1.0, 1.0):
        c = Z_SWITCH * (1.0 + side * rel) * ka / T
        got = exact_step(p, v, u, c, ka, T)
        ref = _series_reference(p, v, u, c, ka, T)
        assert got[0] == pytest.approx(ref[0], rel=1e-12)
        assert got[1] == pytest.approx(ref[1], rel=1e-12)
        results.append(got)
    # the two branches meet: the jump across the switch is no larger than the slope allows
    (p_lo, v_lo), (p_hi, v_hi) = results
    dz = 2 * rel * Z_SWITCH
    assert abs(p_hi - p_lo) <= (1e-12 + dz) * abs(p_lo)
    assert abs(v_hi - v_lo) <= (1e-12 + dz) * abs(v_lo)


def test_dense_sweep_around_the_switch_agrees_with_series() -> None:
    ka, T, v, u = 1.0, 1e-3, 0.4, 20.0
    for z in np.geomspace(1e-5, 1e-1, 301):
        got = exact_step(0.0, v, u, z * ka / T, ka, T)
        ref = _series_reference(0.0, v, u, z * ka / T, ka, T)
        assert got[0] == pytest.approx(ref[0], rel=2e-12), z
        assert got[1] == pytest.approx(ref[1], rel=2e-12), z


def test_steps_compose() -> None:
    # the system is time invariant with u, c held: N steps of T = one step of N·T
    p, v, u, c, ka, T, N = 0.1, 0.3, 20.0, 420.0, 1.0, 1e-3, 250
    pn, vn = p, v
    for _ in range(N):
        pn, vn = exact_step(pn, vn, u, c, ka, T)
    p1, v1 = exact_step(p, v, u, c, ka, N * T)
    assert pn == pytest.approx(p1, rel=1e-11)
    assert vn == pytest.approx(v1, rel=1e-11)


# --- ForceLaw ----------------------------------------------------------------------------------

def test_make_broadcasts_and_reports() -> None:
    law = ForceLaw.make(ka=1.0, kv=20.0, alpha=400.0, sigma=0.3)
    assert law.n_axes == 3
    np.testing.assert_array_equal(law.ka, [1.0] * 3)
    np.testing.assert_array_equal(law.kv, [20.0] * 3)
    np.testing.assert_array_equal(law.damping.alpha, [400.0] * 3)
    assert not law.is_linear
    assert ForceLaw.make(ka=1.0, kv=150.0).is_linear
    assert ForceLaw.make(ka=[1.0, 2.0], kv=[3.0, 4.0], n=2).n_axes == 2


@pytest.mark.parametrize(("kwargs", "name"), [
    ({"ka": 0.0, "kv": 20.0}, "ka"),
    ({"ka": -1.0, "kv": 20.0}, "ka"),
    ({"ka": float("nan"), "kv": 20.0}, "ka"),
    ({"ka": [1.0, 1.0, 0.0], "kv": 20.0}, "ka"),
    ({"ka": 1.0, "kv": -0.1}, "kv"),
    ({"ka": 1.0, "kv": float("inf")}, "kv"),
    ({"ka": 1.0, "kv": [1.0, 2.0]}, "kv"),
    ({"ka": 1.0, "kv": 20.0, "alpha": -400.0}, "alpha"),
    ({"ka": 1.0, "kv": 20.0, "sigma": 0.0}, "sigma"),
    ({"ka": 1.0, "kv": 20.0, "sigma": -0.3}, "sigma"),
])
def test_make_rejects_bad_gains(kwargs: dict[str, object], name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        ForceLaw.make(**kwargs)


def test_zero_linear_damping_is_allowed() -> None:
    assert ForceLaw.make(ka=1.0, kv=0.0).kv.tolist() == [0.0] * 3


def test_axis_count_mismatch_raises() -> None:
    with pytest.raises(ConfigError, match="one value per axis"):
        ForceLaw(np.ones(3), np.ones(2))
    with pytest.raises(ConfigError, match="one value per axis"):
        ForceLaw(np.ones(3), np.ones(3), NonlinearDamping.make(400.0, 0.3, n=6))


# --- one period of eq. 12 ----------------------------------------------------------------------

def _law() -> ForceLaw:
    return ForceLaw.make(ka=[1.0, 2.0, 0.5], kv=[20.0, 150.0, 5.0], alpha=[400.0, 100.0, 10.0],
                         sigma=[0.3, 0.5, 1.0])


def test_force_loop_step_samples_eq12() -> None:
    law = _law()
    p = np.array([1.0, 1.5, 1.8])
    v = np.array([0.1, -0.2, 0.05])
    f_ref = np.array([12.0, -16.0, 0.0])
    f_s = np.array([8.0, -15.0, 0.4])
    out = force_loop_step(law, p, v, f_ref, f_s, 1e-3)
    rho = law.damping.rho(f_ref, f_s)
    np.testing.assert_allclose(out.rho, rho, rtol=1e-15)
    np.testing.assert_allclose(out.a_r, (f_ref - f_s - (law.kv + rho) * v) / law.ka, rtol=1e-14)
    np.testing.assert_array_equal(out.p_r, p)
    np.testing.assert_array_equal(out.v_r, v)
    for i in range(3):
        pe, ve = exact_step(p[i], v[i], f_ref[i] - f_s[i], law.kv[i] + rho[i], law.ka[i], 1e-3)
        assert out.p_next[i] == pe
        assert out.v_next[i] == ve
    # and that is the solution of eq. 12 with ρ held
    for i in range(3):
        ref_p, ref_v, tol_p, tol_v = _ode_reference(p[i], v[i], f_ref[i] - f_s[i], law.kv[i] + rho[i], law.ka[i],
                                                    1e-3)
        # DOP853's promise is relative to p ≈ 1.5, not to its change of 1e-4 over the period: at its steps' sum
        assert abs(out.p_next[i] - ref_p) <= 4.0 * tol_p
        assert abs(out.v_next[i] - ref_v) <= 4.0 * tol_v


def test_force_loop_step_leaves_inputs_alone() -> None:
    p, v = np.array([1.0, 2.0, 3.0]), np.array([0.1, 0.2, 0.3])
    force_loop_step(_law(), p, v, np.full(3, 5.0), np.zeros(3), 1e-3)
    np.testing.assert_array_equal(p, [1.0, 2.0, 3.0])
    np.testing.assert_array_equal(v, [0.1, 0.2, 0.3])


def test_n_steps_equal_one_long_step_under_constant_force() -> None:
    law = _law()
    f_ref = np.array([12.0, -16.0, 0.0])
    f_s = np.array([8.0, -15.0, 0.4])
    p0 = np.array([1.0, 1.5, 1.8])
    v0 = np.array([0.1, -0.2, 0.05])
    T, N = 1e-3, 400
    p, v = p0.copy(), v0.copy()
    for _ in range(N):
        s = force_loop_step(law, p, v, f_ref, f_s, T)
        p, v = s.p_next, s.v_next
    long = force_loop_step(law, p0, v0, f_ref, f_s, N * T)
    # each step adds twice onto p ≈ 1.8, rounding by ≤ ½ ulp each: N steps drift by ≤ N·eps·max|p|, whatever
    # the change (the increments' own rounding is far below); 4× slack
    drift = 4.0 * N * np.finfo(float).eps * max(float(np.abs(p0).max()), float(np.abs(p).max()))
    np.testing.assert_allclose(p - p0, long.p_next - p0, rtol=0, atol=drift)
    np.testing.assert_allclose(v, long.v_next, rtol=1e-10)


def test_at_equilibrium_nothing_moves() -> None:
    law = _law()
    f = np.array([12.0, -16.0, 0.0])
    p = np.array([1.0, 1.5, 1.8])
    out = force_loop_step(law, p, np.zeros(3), f, f, 1e-3)
    np.testing.assert_array_equal(out.a_r, 0.0)
    np.testing.assert_array_equal(out.p_next, p)
    np.testing.assert_array_equal(out.v_next, 0.0)
    np.testing.assert_allclose(out.rho, law.damping.alpha, rtol=1e-15)
