"""Stability of the force loop (the paper's Section III): margins, the failure of V = xᵀx, the energy argument."""

from __future__ import annotations

import json
import math
from collections.abc import Callable

import numpy as np
import pytest
from scipy.linalg import expm

from nldamp.control import damping as damping_module
from nldamp.control.controller import PRESETS
from nldamp.control.damping import NonlinearDamping, rho_axis
from nldamp.control.force_loop import ForceLaw
from nldamp.control.position import PositionGains, inner_gains
from nldamp.control.stability import (
    AxisDamping,
    contact_force,
    decay_rate,
    energy,
    force_rate,
    improved_damping,
    integrate_axis,
    largest_rise,
    loop_matrix,
    margins,
    outer_matrix,
    paper_condition,
    paper_damping,
    projected_energy,
)
from nldamp.errors import ConfigError

STIFFNESS = (10_000.0, 10_000.0, 50.0)
PERIOD = 1e-4
INNER = inner_gains(1.0, 10_000.0, 10_000.0).gains  # K_Pp = 250 000, K_Dp = 1000: ω_p = 500 rad/s
PAPER = {name: PRESETS[name] for name in ("high_damping", "low_damping", "nonlinear_damping")}

#: the energy may rise by this much (relative to V(0)) from the integrator's error alone (rtol = 1e-10)
TOLERANCE = 1e-9


def slow_root(ka: float, c: float, k: float) -> float:
    """−max Re of the roots of K_A s² + c s + k, by numpy's polynomial roots (independent of decay_rate)."""
    return float(-np.roots([ka, c, k]).real.max())


# --- margins ------------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(PAPER))
def test_margins_of_the_paper_controllers(name: str) -> None:
    law = PAPER[name]
    report = margins(law, INNER, STIFFNESS, PERIOD)
    assert report.stable and len(report.axes) == 3
    c_lo, c_hi = float(law.kv[0]), float(law.kv[0] + law.damping.alpha[0])
    for axis, k in zip(report.axes, STIFFNESS, strict=True):
        assert axis.hurwitz and all(axis.hurwitz_at)
        assert axis.c_values[0] == c_lo and axis.c_values[-1] == c_hi
        expected = min(slow_root(1.0, c_lo, k), slow_root(1.0, c_hi, k))
        assert axis.outer_decay == pytest.approx(expected, rel=1e-9)
        assert axis.inner_decay == pytest.approx(500.0, rel=1e-9)  # (s + 500)², faster than the force loop
        assert axis.loop_decay == pytest.approx(expected, rel=1e-9)
        assert axis.zeta_min == pytest.approx(c_lo / (2.0 * math.sqrt(k)), rel=1e-12)
        assert 0.99 < axis.sampled_radius < 1.0 and axis.sampled_margin > 0.0
        assert axis.xtx_eig_max > 0.0 and not axis.xtx_proof_applies


def test_margins_by_hand() -> None:
    """Roots of s² + c s + k worked out: x, y (k = 10⁴) underdamped at c = 20 and 150, overdamped at 420;
    φ (k = 50) overdamped everywhere, slowest at the largest c."""
    got = {name: [(a.outer_decay, a.zeta_min) for a in margins(law, INNER, STIFFNESS, PERIOD).axes]
           for name, law in PAPER.items()}
    assert got["high_damping"][0] == pytest.approx((75.0, 0.75))
    assert got["low_damping"][0] == pytest.approx((10.0, 0.1))
    assert got["nonlinear_damping"][0] == pytest.approx((10.0, 0.1))  # c = 420 decays at 25.3/s, c = 20 at 10/s
    assert got["high_damping"][2] == pytest.approx(((150 - math.sqrt(150**2 - 200)) / 2, 150 / (2 * math.sqrt(50))))
    assert got["low_damping"][2] == pytest.approx(((20 - math.sqrt(200)) / 2, 20 / (2 * math.sqrt(50))))
    assert got["nonlinear_damping"][2][0] == pytest.approx((420 - math.sqrt(420**2 - 200)) / 2)
    assert got["nonlinear_damping"][2][0] == pytest.approx(0.11907, rel=1e-4)


def test_decay_rate_against_numpy_roots() -> None:
    rng = np.random.default_rng(7)
    for _ in range(300):
        m, c, k = rng.uniform(0.1, 10.0), rng.uniform(0.0, 500.0), 10.0 ** rng.uniform(0.0, 5.0)
        assert decay_rate(m, c, k) == pytest.approx(slow_root(m, c, k), rel=1e-6, abs=1e-9)
    # marginal cases are exactly 0, not an eigen-solver's ±1e-14
    assert decay_rate(1.0, 0.0, 1e4) == 0.0
    assert decay_rate(1.0, 20.0, 0.0) == 0.0
    assert decay_rate(1.0, 0.0, 0.0) == 0.0


def test_the_continuous_loop_is_the_outer_loop_and_the_inner_pd() -> None:
    """The spectrum ``margins`` uses for the 4-state loop: λ(loop_matrix) = λ(A_lin) ∪ roots of s² + K_Dp s + K_Pp."""
    rng = np.random.default_rng(11)
    for _ in range(50):
        ka, c, k = rng.uniform(0.2, 5.0), rng.uniform(0.0, 400.0), 10.0 ** rng.uniform(1.0, 4.5)
        kp, kd = 10.0 ** rng.uniform(2.0, 6.0), 10.0 ** rng.uniform(1.0, 3.5)
        lam = np.sort_complex(np.linalg.eigvals(loop_matrix(ka, c, k, kp, kd)))
        parts = np.sort_complex(np.concatenate([np.linalg.eigvals(outer_matrix(ka, c, k)), np.roots([1.0, kd, kp])]))
        assert np.allclose(lam, parts, rtol=1e-5, atol=1e-5 * np.abs(parts).max())


def test_an_undamped_loop_is_reported_not_raised() -> None:
    report = margins(ForceLaw.make(1.0, 0.0), INNER, STIFFNESS, PERIOD)  # K_Vp = 0, α = 0
    assert not report.stable
    for axis in report.axes:
        assert not axis.hurwitz and axis.hurwitz_at == (False,)
        assert axis.outer_decay == 0.0 and axis.loop_decay == 0.0 and axis.zeta_min == 0.0
    assert "not Hurwitz" in report.describe() and "NOT STABLE" in report.describe()
    json.dumps(report.to_dict(), allow_nan=False)


def test_nonlinear_damping_does_not_rescue_a_zero_linear_damping() -> None:
    """K_Vp = 0 with α > 0: ρ can be ~0 away from F_r, so the frozen-ρ check fails at c = 0 only."""
    report = margins(ForceLaw.make(1.0, 0.0, alpha=400.0, sigma=0.3), INNER, STIFFNESS, PERIOD, samples=5)
    for axis in report.axes:
        assert axis.hurwitz_at == (False, True, True, True, True) and not axis.hurwitz
    assert not report.stable


def test_a_missing_inner_loop_and_a_diverging_sampled_loop_are_reported() -> None:
    no_inner = margins(PAPER["low_damping"], PositionGains(np.zeros(3), np.zeros(3)), STIFFNESS, PERIOD)
    assert all(a.hurwitz and a.loop_decay == 0.0 and not a.stable for a in no_inner.axes)
    # ω_p = 500 rad/s at 200 Hz (ω_p T = 2.5): the sampled loop diverges though A_lin is Hurwitz
    fast = margins(PAPER["low_damping"], inner_gains(1.0, 10_000.0).gains, STIFFNESS, 1.0 / 200.0)
    assert all(a.hurwitz and a.sampled_radius > 1.0 and a.sampled_margin < 0.0 for a in fast.axes)
    assert "diverges" in fast.describe()


def test_to_dict_is_plain_json_and_describe_is_a_table() -> None:
    report = margins(PAPER["nonlinear_damping"], INNER, STIFFNESS, PERIOD, samples=9)
    d = json.loads(json.dumps(report.to_dict(), allow_nan=False))
    assert d["stable"] is True and d["xtx_proof_applies"] is False and d["period_s"] == PERIOD
    ax = d["axes"][2]
    assert ax["c_values"] == pytest.approx(np.linspace(20.0, 420.0, 9).tolist())
    assert ax["outer_decay_per_s"] == pytest.approx(report.axes[2].outer_decay)
    assert ax["sampled_margin"] == pytest.approx(1.0 - ax["sampled_radius"])
    assert type(ax["hurwitz"]) is bool and type(ax["radius_at"][0]) is float
    text = report.describe()
    assert text.count("\n") >= 4 and "all axes stable" in text
    assert all(row in text for row in ("\nx ", "\ny ", "\nφ "))


def _law(ka: float = 1.0, kv: float = 20.0, alpha: float = 0.0) -> ForceLaw:
    """A law built without ForceLaw.make's validation, as a caller could."""
    vec = np.full(3, 1.0)
    return ForceLaw(ka * vec, kv * vec, NonlinearDamping(alpha * vec, vec))


@pytest.mark.parametrize(("law", "inner", "stiffness", "period", "samples", "match"), [
    (_law(kv=-1.0), INNER, STIFFNESS, PERIOD, 9, "kv must be >= 0"),
    (_law(ka=0.0), INNER, STIFFNESS, PERIOD, 9, "ka must be > 0"),
    (_law(alpha=math.nan), INNER, STIFFNESS, PERIOD, 9, "alpha must be finite"),
    (PAPER["low_damping"], PositionGains(np.full(3, -1.0), np.ones(3)), STIFFNESS, PERIOD, 9, "kp"),
    (PAPER["low_damping"], PositionGains(np.ones(3), np.full(3, math.inf)), STIFFNESS, PERIOD, 9, "kd"),
    (PAPER["low_damping"], INNER, (1e4, 1e4, 0.0), PERIOD, 9, "stiffness must be > 0"),
    (PAPER["low_damping"], INNER, (1e4, math.nan, 50.0), PERIOD, 9, "stiffness must be finite"),
    (PAPER["low_damping"], INNER, (1e4, 1e4), PERIOD, 9, "stiffness must be a number or 3 numbers"),
    (PAPER["low_damping"], INNER, STIFFNESS, -1e-3, 9, "period must be > 0"),
    (PAPER["low_damping"], INNER, STIFFNESS, math.nan, 9, "period must be > 0"),
    (PAPER["low_damping"], INNER, STIFFNESS, PERIOD, 1, "samples must be a whole number"),
])
def test_bad_inputs_are_refused(law: ForceLaw, inner: PositionGains, stiffness: tuple[float, ...], period: float,
                                samples: int, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        margins(law, inner, stiffness, period, samples)


# --- why the paper's V = xᵀx does not work ------------------------------------------------------


def test_paper_condition_is_the_largest_eigenvalue_of_the_symmetric_part() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        ka, c, k = rng.uniform(0.1, 10.0), rng.uniform(0.0, 500.0), 10.0 ** rng.uniform(-1.0, 5.0)
        a = outer_matrix(ka, c, k)
        lam = float(np.linalg.eigvalsh(a + a.T).max())
        assert paper_condition(ka, c, k) == pytest.approx(lam, rel=1e-9, abs=1e-9 * max(1.0, k / ka))
        assert paper_condition(ka, c, k) > 0.0  # k ≠ K_A almost surely


@pytest.mark.parametrize(("ka", "c"), [(1.0, 20.0), (1.0, 420.0), (2.5, 0.0), (0.3, 150.0)])
def test_paper_condition_holds_only_when_k_equals_ka(ka: float, c: float) -> None:
    assert paper_condition(ka, c, ka) == 0.0
    a = outer_matrix(ka, c, ka)
    assert np.linalg.eigvalsh(a + a.T).max() <= 1e-12
    for k in (0.5 * ka, 0.99 * ka, 1.01 * ka, 10_000.0):
        assert paper_condition(ka, c, k) > 0.0


@pytest.mark.parametrize(("c", "k", "growth"), [(20.0, 1e4, 5000.0), (150.0, 1e4, 1000.0), (420.0, 1e4, 300.0),
                                                (20.0, 50.0, 4.0)])
def test_xtx_grows_along_a_trajectory_of_a_hurwitz_a_lin(c: float, k: float, growth: float) -> None:
    """x = (F_s − F_r, Ḟ_s) from a 1 N force error at rest: xᵀx rises ~k/K_A-fold, though x → 0."""
    a = outer_matrix(1.0, c, k)
    assert decay_rate(1.0, c, k) > 0.0  # Hurwitz: Assumption 2 holds
    ts = np.linspace(0.0, 0.2, 2001)
    xs = np.array([expm(a * t) @ np.array([1.0, 0.0]) for t in ts])
    xtx = np.einsum("ij,ij->i", xs, xs)
    assert xtx.max() > growth * xtx[0]
    assert np.linalg.norm(expm(a * 40.0 / decay_rate(1.0, c, k)) @ np.array([1.0, 0.0])) < 1e-6
    # on the eigenvector of the positive eigenvalue xᵀx starts rising at once, at that rate
    lam, vec = np.linalg.eigh(a + a.T)
    x0 = vec[:, -1]
    assert x0 @ (a + a.T) @ x0 == pytest.approx(paper_condition(1.0, c, k), rel=1e-9)
    dt = 1e-7
    x1 = expm(a * dt) @ x0
    # a forward difference: its error dt·x0ᵀ(A² + 2AᵀA + A²ᵀ)x0/2 is at most 2 dt ‖A‖² (rounding, ~eps/dt, is far below)
    assert (x1 @ x1 - 1.0) / dt == pytest.approx(lam[-1], rel=2.0 * dt * np.linalg.norm(a, 2) ** 2 / lam[-1])


def test_xtx_does_not_grow_when_k_equals_ka() -> None:
    a = outer_matrix(1.0, 3.0, 1.0)
    xs = np.array([expm(a * t) @ np.array([1.0, 0.0]) for t in np.linspace(0.0, 10.0, 1001)])
    assert np.all(np.diff(np.einsum("ij,ij->i", xs, xs)) <= 1e-15)



def test_the_energy_is_the_quadratic_form_that_works_for_every_c() -> None:
    """In contact, V = xᵀPx with x = (F_s − F_r, Ḟ_s), P = diag(1/(2k), K_A/(2k²)); PA + AᵀP = diag(0, −c/k²) ≤ 0
    for every c ≥ 0: one Lyapunov function for all frozen ρ. P ∝ I only when k = K_A."""
    rng = np.random.default_rng(21)
    for _ in range(100):
        ka, c, k = rng.uniform(0.2, 5.0), rng.uniform(0.0, 500.0), 10.0 ** rng.uniform(1.0, 4.5)
        a = outer_matrix(ka, c, k)
        P = np.diag([1.0 / (2 * k), ka / (2 * k * k)])
        assert P @ a + a.T @ P == pytest.approx(np.diag([0.0, -c / k**2]), abs=1e-12 / k)
        p0, d, v = 0.01, rng.uniform(0.0, 0.01), rng.uniform(-1.0, 1.0)
        x = np.array([k * d - 20.0, k * v])
        assert float(energy(p0 + d, v, ka, k, p0, 20.0)) == pytest.approx(x @ P @ x, rel=1e-9)

# --- the energy function ------------------------------------------------------------------------


def test_energy_is_the_textbook_form_and_vanishes_at_the_equilibrium() -> None:
    rng = np.random.default_rng(5)
    p0, k, ka, fr = 0.03, 8000.0, 1.7, 25.0
    p = p0 + rng.uniform(-0.05, 0.02, 500)
    v = rng.uniform(-1.0, 1.0, 500)

    def u(x: np.ndarray) -> np.ndarray:
        return 0.5 * k * np.maximum(0.0, x - p0) ** 2 - fr * x

    p_star = p0 + fr / k
    textbook = 0.5 * ka * v**2 + u(p) - u(np.array(p_star))
    assert energy(p, v, ka, k, p0, fr) == pytest.approx(textbook, rel=1e-9, abs=1e-12)
    assert np.all(energy(p, v, ka, k, p0, fr) >= 0.0)
    assert float(energy(p_star, 0.0, ka, k, p0, fr)) == pytest.approx(0.0, abs=1e-15)
    assert energy(p.reshape(20, 25), v.reshape(20, 25), ka, k, p0, fr).shape == (20, 25)
    # F_r = 0: no energy anywhere off the surface at rest, only the spring's inside it
    assert np.all(energy(p0 - np.linspace(0.0, 1.0, 11), 0.0, ka, k, p0, 0.0) == 0.0)
    assert float(energy(p0 + 0.01, 0.0, ka, k, p0, 0.0)) == pytest.approx(0.5 * k * 1e-4)


@pytest.mark.parametrize("f_ref", [20.0, 0.0])
def test_energy_derivative_along_the_model_is_minus_c_v_squared(f_ref: float) -> None:
    """V̇ = ∇V · (ṗ, p̈) = −(K_V + ρ) ṗ², on both sides of the surface (a sign error in V breaks this)."""
    rng = np.random.default_rng(8)
    ka, k, p0, h = 1.3, 6000.0, -0.02, 1e-7
    for _ in range(200):
        p, v, c = p0 + rng.uniform(-0.02, 0.02), rng.uniform(-1.0, 1.0), rng.uniform(0.0, 500.0)
        if abs(p - p0) < 1e-5:
            continue
        acc = (f_ref - float(contact_force(p, k, p0)) - c * v) / ka
        rate = (float(energy(p + h * v, v + h * acc, ka, k, p0, f_ref))
                - float(energy(p - h * v, v - h * acc, ka, k, p0, f_ref))) / (2 * h)
        assert rate == pytest.approx(-c * v * v, rel=1e-5, abs=1e-6)


@pytest.mark.parametrize(("ka", "k", "f_ref", "match"), [(1.0, 1e4, -20.0, "f_ref"), (0.0, 1e4, 20.0, "ka"),
                                                         (1.0, -1.0, 20.0, "k must"), (1.0, math.nan, 20.0, "k must")])
def test_energy_refuses_bad_parameters(ka: float, k: float, f_ref: float, match: str) -> None:
    with pytest.raises(ConfigError, match=match):
        energy(0.0, 0.0, ka, k, 0.0, f_ref)


def test_projected_energy_along_the_normal() -> None:
    n = np.array([math.cos(0.4), math.sin(0.4)])
    point = np.array([0.5, 0.7])
    s = np.linspace(-0.05, 0.01, 7)
    tangent = np.array([-n[1], n[0]])
    p = np.column_stack([point + np.outer(s, n) + 0.3 * tangent, np.zeros(7)])
    v = np.column_stack([np.outer(np.full(7, 0.2), n) + np.outer(np.full(7, 5.0), tangent), np.zeros(7)])
    got = projected_energy(p, v, n, point, 1.0, 1e4, 20.0)
    assert got == pytest.approx(energy(s, 0.2, 1.0, 1e4, 0.0, 20.0), rel=1e-9)
    with pytest.raises(ConfigError, match="unit vector"):
        projected_energy(p, v, 2 * n, point, 1.0, 1e4, 20.0)


# --- the two damping laws as functions of the axis state ----------------------------------------


def test_paper_damping_is_eq14_on_the_contact_force() -> None:
    rho = paper_damping(400.0, 0.3, 20.0, 1e4, 0.05)
    for p in (0.0, 0.05, 0.0515, 0.052, 0.06):
        for v in (-1.0, 0.0, 1.0):  # independent of ṗ
            assert rho(p, v) == rho_axis(20.0, 1e4 * max(0.0, p - 0.05), 400.0, 0.3)
    assert rho(0.052, 0.0) == 400.0  # F = F_r


def test_improved_damping_full_at_or_past_the_reference_gaussian_below() -> None:
    alpha, sigma, fr, k, p0, h = 400.0, 0.3, 20.0, 1e4, 0.05, 0.003
    rho = improved_damping(alpha, sigma, fr, k, p0, h)
    assert rho(0.0, 0.0) == pytest.approx(alpha * math.exp(-0.5 / sigma**2))   # free, F̂ = 0
    assert rho(0.0, 5.0) == rho(0.0, 0.0)                                      # free: Ḟ = 0, whatever ṗ
    # in contact, 10 N and rising at 1 m/s: F̂ = 10 + 0.003·10⁴ = 40 N ≥ F_r → full damping
    assert rho(0.051, 1.0) == alpha
    # 10 N and falling at 0.1 m/s: F̂ = 7 N, below F_r → Gaussian at 7 N
    assert rho(0.051, -0.1) == pytest.approx(alpha * math.exp(-0.5 * ((7.0 - fr) / (sigma * fr)) ** 2))
    # past the reference at rest (30 N): full damping, not the Gaussian's tail
    assert rho(0.053, 0.0) == alpha
    # F_r = 0: eq. 15 on F̂
    zero = improved_damping(alpha, 2.0, 0.0, k, p0, h)
    assert zero(0.0501, 0.1) == pytest.approx(alpha * math.exp(-0.5 * ((1.0 + 3.0) / 2.0) ** 2))
    assert zero(0.0, 0.0) == alpha


def test_force_rate_is_the_rate_the_motion_is_about_to_see() -> None:
    assert force_rate(0.06, 0.5, 1e4, 0.05) == 5000.0
    assert force_rate(0.04, 0.5, 1e4, 0.05) == 0.0
    assert force_rate(0.05, 0.5, 1e4, 0.05) == 5000.0  # on the surface, entering
    assert force_rate(0.05, -0.5, 1e4, 0.05) == 0.0    # on the surface, leaving


def test_improved_damping_agrees_with_the_controllers_law() -> None:
    """Two independent implementations of ρ̃: this module's and the controller's (nldamp.control.damping)."""
    theirs = damping_module.rho_predicted_axis
    rng = np.random.default_rng(13)
    for _ in range(500):
        fr = float(rng.choice([0.0, rng.uniform(1.0, 50.0)]))
        alpha, sigma, h, k, p0 = rng.uniform(0, 800), rng.uniform(0.05, 2.0), rng.uniform(0, 0.01), 1e4, 0.0
        p, v = rng.uniform(-0.002, 0.01), rng.uniform(-1.0, 1.0)
        ours = improved_damping(alpha, sigma, fr, k, p0, h)(p, v)
        assert ours == pytest.approx(theirs(fr, k * max(0.0, p), force_rate(p, v, k, p0), alpha, sigma, h), rel=1e-12)


def test_damping_laws_refuse_bad_parameters() -> None:
    with pytest.raises(ConfigError, match="alpha"):
        paper_damping(-1.0, 0.3, 20.0, 1e4, 0.0)
    with pytest.raises(ConfigError, match="sigma"):
        improved_damping(400.0, 0.0, 20.0, 1e4, 0.0, 0.003)
    with pytest.raises(ConfigError, match="horizon"):
        improved_damping(400.0, 0.3, 20.0, 1e4, 0.0, -0.003)


# --- the energy along reduced-model trajectories ------------------------------------------------


def test_the_reduced_model_in_contact_is_a_lin() -> None:
    """Linear damping, staying in contact: (F − F_r, Ḟ) follows ẋ = A_lin x, as eq. 22 says."""
    ka, c, k, p0, fr = 1.0, 400.0, 1e4, 0.05, 20.0
    run = integrate_axis(ka, c, k, p0, fr, lambda p, v: 0.0, p0 + 0.004, 0.0, 0.5, points=501)
    assert run.crossings == 0
    x0 = np.array([k * 0.004 - fr, 0.0])
    want = np.array([expm(outer_matrix(ka, c, k) * t) @ x0 for t in run.t])
    # DOP853 promises each step's local error, not the global one: compare at what its steps add up to
    # (the k = 1e4 scale included), with 4× slack for the dense output and A_lin's transient growth
    tol_p, tol_v = run.error_bound()
    assert np.abs(run.force - fr - want[:, 0]).max() <= 4.0 * k * tol_p
    assert np.abs(k * run.v - want[:, 1]).max() <= 4.0 * k * tol_v


def test_the_reduced_model_in_free_space_reaches_terminal_velocity() -> None:
    ka, c, fr = 2.0, 50.0, 10.0
    run = integrate_axis(ka, c, 1e4, 10.0, fr, lambda p, v: 0.0, 0.0, 1.0, 0.4, points=401)
    assert run.crossings == 0 and np.all(run.force == 0.0)
    # DOP853 promises its steps' local errors, summed (AxisRun.error_bound), not rtol: 4× slack as in the test above
    tol_v = 4.0 * run.error_bound()[1]
    assert run.v == pytest.approx(fr / c + (1.0 - fr / c) * np.exp(-c * run.t / ka), abs=tol_v)


LawMaker = Callable[[float, float, float, float, float, float], AxisDamping]
LAWS: dict[str, LawMaker] = {
    "paper": lambda alpha, sigma, fr, k, p0, h: paper_damping(alpha, sigma, fr, k, p0),
    "improved": improved_damping,
}


def random_axis(rng: np.random.Generator, f_ref: float, start: str) -> dict[str, float]:
    """Gains, surface and start of one axis; free starts approach the surface."""
    ka, k = rng.uniform(0.5, 3.0), 10.0 ** rng.uniform(3.0, 4.5)
    kv, alpha, sigma = rng.uniform(5.0, 150.0), rng.uniform(0.0, 800.0), rng.uniform(0.1, 1.0)
    p0, h = rng.uniform(-0.1, 0.1), rng.uniform(0.0, 0.01)
    v_start = rng.uniform(0.05, 1.0)
    if start == "free":  # the gap: up to 5 cm pushed by F_r; without F_r, less than the coasting distance
        gap = rng.uniform(0.001, 0.05) if f_ref > 0 else rng.uniform(0.1, 0.5) * ka * v_start / (kv + alpha)
        p_start = p0 - gap
    else:
        p_start, v_start = p0 + rng.uniform(0.0, 0.01), rng.uniform(-1.0, 1.0)
    return {"ka": ka, "k": k, "kv": kv, "alpha": alpha, "sigma": sigma, "p0": p0, "h": h,
            "p_start": p_start, "v_start": v_start}


def duration_for(a: dict[str, float], f_ref: float) -> float:
    """Long enough to settle: 20 time constants of the slowest mode near the equilibrium, plus the approach."""
    slow = min(decay_rate(a["ka"], a["kv"], a["k"]), decay_rate(a["ka"], a["kv"] + a["alpha"], a["k"]))
    if f_ref == 0:
        slow = min(slow, a["kv"] / a["ka"])  # at rest off the surface, only the velocity decays
    approach = (0.05 * (a["kv"] + a["alpha"]) / f_ref if f_ref > 0 else 0.0) + a["ka"] / a["kv"]
    return 20.0 / slow + 3.0 * approach


CASES = [(law, f_ref, start) for law in LAWS for f_ref in (20.0, 0.0) for start in ("free", "contact")]


@pytest.mark.parametrize(("law", "f_ref", "start"), CASES)
def test_energy_never_increases_and_the_force_converges(law: str, f_ref: float, start: str) -> None:
    rng = np.random.default_rng([17, list(LAWS).index(law), int(f_ref), len(start)])
    for _ in range(6):
        fr = f_ref * rng.uniform(0.1, 2.5)
        a = random_axis(rng, fr, start)
        rho = LAWS[law](a["alpha"], a["sigma"], fr, a["k"], a["p0"], a["h"])
        run = integrate_axis(a["ka"], a["kv"], a["k"], a["p0"], fr, rho, a["p_start"], a["v_start"],
                             duration_for(a, fr))
        assert run.energy[0] > 0.0
        assert run.largest_rise < TOLERANCE, a
        assert run.energy[-1] < 1e-8 * run.energy[0], a
        assert run.force[-1] == pytest.approx(fr, abs=1e-3 * max(fr, 1.0)), a
        if start == "free":
            assert run.crossings >= 1, a  # it did reach the surface
        if fr > 0:
            assert run.p[-1] == pytest.approx(a["p0"] + fr / a["k"], abs=1e-6)
        # V is bounded by its start: the force never exceeds F_r + √(2 k V(0))
        assert run.force.max() <= fr + math.sqrt(2 * a["k"] * run.energy[0]) * (1 + 1e-9)


def test_the_paper_study_axis_energy() -> None:
    """The paper's normal axis from rest 5 cm away: V(0) = F_r·gap + F_r²/(2k); both laws dissipate it."""
    for law in LAWS.values():
        rho = law(400.0, 0.3, 20.0, 1e4, 0.05, 0.003)
        run = integrate_axis(1.0, 20.0, 1e4, 0.05, 20.0, rho, 0.0, 0.0, 1.5)
        assert run.energy[0] == pytest.approx(20.0 * 0.05 + 400.0 / 2e4)
        assert run.crossings == 1 and run.largest_rise < TOLERANCE
        # F = k (p − p0): the integrator's bound on p, times k = 1e4, with the slack of the eq. 22 test
        assert run.force[-1] == pytest.approx(20.0, abs=4.0 * 1e4 * run.error_bound()[0])


@pytest.mark.parametrize("law", list(LAWS))
def test_the_check_sees_a_wrong_sign_in_rho(law: str) -> None:
    """Positive control: damping −ρ with α > K_V injects energy, and the check reports the rise."""
    rho = LAWS[law](400.0, 0.3, 20.0, 1e4, 0.05, 0.003)
    run = integrate_axis(1.0, 20.0, 1e4, 0.05, 20.0, lambda p, v: -rho(p, v), 0.0, 0.0, 0.3)
    assert run.largest_rise > 1e-3


def test_largest_rise() -> None:
    assert largest_rise([4.0, 3.0, 3.0, 1.0]) == 0.0
    assert largest_rise([4.0, 3.0, 3.5, 3.0, 3.4]) == pytest.approx(0.5 / 4.0)
    assert largest_rise([4.0, 1.0, 1.1, 1.0, 1.2, 1.3]) == pytest.approx(0.3 / 4.0)  # rises that add up count
    with pytest.raises(ConfigError):
        largest_rise([])
