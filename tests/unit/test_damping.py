"""The nonlinear damping ρ of eqs. 14 and 15."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from nldamp.control.damping import NonlinearDamping, rho, rho_axis
from nldamp.errors import ConfigError

HALF = math.exp(-0.5)
EPS = float(np.finfo(float).eps)
magnitudes = st.floats(1e-3, 1e3)
nonzero_forces = st.one_of(magnitudes, magnitudes.map(lambda f: -f))
forces = st.one_of(st.just(0.0), nonzero_forces)
alphas = st.floats(0.0, 1e3)
sigmas = st.floats(1e-2, 10.0)
hyp = settings(max_examples=150, deadline=None, database=None, derandomize=True)


@pytest.mark.parametrize(("f_ref", "alpha", "sigma"), [(20.0, 400.0, 0.3), (-20.0, 400.0, 0.3),
                                                       (3.0, 7.5, 1.0), (1e-4, 2.0, 0.05)])
def test_eq14_peak_and_width(f_ref: float, alpha: float, sigma: float) -> None:
    assert rho_axis(f_ref, f_ref, alpha, sigma) == pytest.approx(alpha, rel=1e-15)
    for side in (1.0, -1.0):
        f_s = f_ref * (1.0 + side * sigma)
        assert rho_axis(f_ref, f_s, alpha, sigma) == pytest.approx(alpha * HALF, rel=1e-12)
        # two widths out: e^{−2}
        f_s2 = f_ref * (1.0 + 2.0 * side * sigma)
        assert rho_axis(f_ref, f_s2, alpha, sigma) == pytest.approx(alpha * math.exp(-2.0), rel=1e-12)


def test_paper_values_at_contact_onset() -> None:
    # α = 400, σ = 0.3, F_r = 20 N: at F_s = 0 the added damping is 400 e^{−1/(2·0.09)}
    assert rho_axis(20.0, 0.0, 400.0, 0.3) == pytest.approx(400.0 * math.exp(-1.0 / 0.18), rel=1e-13)


@pytest.mark.parametrize("sigma", [0.3, 2.0, 50.0])
def test_eq15_on_an_axis_with_zero_reference(sigma: float) -> None:
    alpha = 400.0
    assert rho_axis(0.0, 0.0, alpha, sigma) == alpha
    # the width is σ itself [N], not σ·F_r (which would be 0)
    for f_s in (sigma, -sigma):
        assert rho_axis(0.0, f_s, alpha, sigma) == pytest.approx(alpha * HALF, rel=1e-13)
    assert rho_axis(0.0, 3 * sigma, alpha, sigma) == pytest.approx(alpha * math.exp(-4.5), rel=1e-12)


@hyp
@given(f_ref=forces, delta=st.floats(0.0, 1e3), alpha=alphas, sigma=sigmas)
def test_symmetric_about_the_reference(f_ref: float, delta: float, alpha: float, sigma: float) -> None:
    above = rho_axis(f_ref, f_ref + delta, alpha, sigma)
    below = rho_axis(f_ref, f_ref - delta, alpha, sigma)
    assert above == pytest.approx(below, rel=1e-9, abs=1e-300)


@hyp
@given(f_ref=forces, f_s=forces, alpha=alphas, sigma=sigmas)
def test_odd_symmetry_and_bounds(f_ref: float, f_s: float, alpha: float, sigma: float) -> None:
    r = rho_axis(f_ref, f_s, alpha, sigma)
    assert rho_axis(-f_ref, -f_s, alpha, sigma) == pytest.approx(r, rel=1e-15, abs=0.0)
    assert 0.0 <= r <= alpha


@hyp
@given(f_ref=nonzero_forces, f_s=forces, scale=st.floats(1e-2, 1e2), alpha=alphas, sigma=sigmas)
def test_eq14_is_scale_invariant(f_ref: float, f_s: float, scale: float, alpha: float,
                                 sigma: float) -> None:
    # σ relative to F_r: scaling both forces leaves ρ unchanged (the paper's reason for σ·F_r)
    assert rho_axis(scale * f_ref, scale * f_s, alpha, sigma) == pytest.approx(
        rho_axis(f_ref, f_s, alpha, sigma), rel=1e-9, abs=1e-250)


@hyp
@given(f_ref=nonzero_forces, f_s=forces, alpha=alphas, sigma=sigmas)
def test_matches_eq14_formula(f_ref: float, f_s: float, alpha: float, sigma: float) -> None:
    x = (f_s - f_ref) ** 2 / (2.0 * (sigma * f_ref) ** 2)
    expected = alpha * math.exp(-x)
    # the two orders of operations round the exponent by a few ulp of x, which exp turns into a relative error
    # of x·eps (≈ 1e-13 near underflow, x ≈ 700; measured ≤ 2 eps·(1 + x)): 8× slack
    assert rho_axis(f_ref, f_s, alpha, sigma) == pytest.approx(expected, rel=16 * EPS * (1.0 + x), abs=1e-300)


def test_finite_for_a_subnormal_reference() -> None:
    r = rho_axis(5e-324, 0.0, 400.0, 0.3)
    assert math.isfinite(r)
    assert 0.0 <= r <= 400.0


def test_decreases_away_from_the_reference() -> None:
    f_s = np.linspace(20.0, 60.0, 200)
    r = np.array([rho_axis(20.0, f, 400.0, 0.3) for f in f_s])
    assert np.all(np.diff(r) < 0.0)


def test_per_axis_vector_form() -> None:
    nd = NonlinearDamping.make(alpha=[400.0, 100.0, 5.0], sigma=[0.3, 0.5, 2.0])
    f_ref = np.array([20.0, -10.0, 0.0])
    f_s = np.array([26.0, -10.0, 2.0])
    expected = [400.0 * HALF, 100.0, 5.0 * HALF]
    np.testing.assert_allclose(nd.rho(f_ref, f_s), expected, rtol=1e-13)
    np.testing.assert_allclose(rho(f_ref, f_s, nd.alpha, nd.sigma), expected, rtol=1e-13)


def test_make_broadcasts_and_freezes() -> None:
    nd = NonlinearDamping.make(400.0, 0.3)
    np.testing.assert_array_equal(nd.alpha, [400.0] * 3)
    np.testing.assert_array_equal(nd.sigma, [0.3] * 3)
    with pytest.raises(ValueError, match="read-only"):
        nd.alpha[0] = 1.0
    assert NonlinearDamping.make(1.0, 1.0, n=6).alpha.shape == (6,)


def test_off_is_zero_everywhere() -> None:
    off = NonlinearDamping.off()
    np.testing.assert_array_equal(off.rho(np.array([20.0, 0.0, -3.0]), np.array([20.0, 0.0, 1.0])), 0.0)


@pytest.mark.parametrize(("alpha", "sigma", "name"), [
    (400.0, 0.0, "sigma"),
    (400.0, -0.3, "sigma"),
    (400.0, [0.3, 0.0, 0.3], "sigma"),
    (400.0, float("nan"), "sigma"),
    (400.0, float("inf"), "sigma"),
    (-1.0, 0.3, "alpha"),
    ([400.0, -1e-9, 400.0], 0.3, "alpha"),
    (float("nan"), 0.3, "alpha"),
    ([1.0, 2.0], 0.3, "alpha"),
])
def test_make_rejects_bad_parameters(alpha: object, sigma: object, name: str) -> None:
    with pytest.raises(ConfigError, match=name):
        NonlinearDamping.make(alpha, sigma)


def test_alpha_zero_is_allowed() -> None:
    assert NonlinearDamping.make(0.0, 0.3).rho(np.full(3, 20.0), np.full(3, 20.0)).tolist() == [0.0] * 3


# The improved law: eq. 14/15 at the predicted force F̂ = F_s + h Ḟ_s, full α at or past the reference.

@pytest.mark.parametrize("f_ref", [20.0, -20.0])
def test_improved_law_is_full_damping_once_the_predicted_force_reaches_the_reference(f_ref: float) -> None:
    from nldamp.control.damping import rho_predicted_axis

    alpha, sigma, h = 400.0, 0.3, 0.003
    # at first contact the paper's ρ is nearly off; the prediction (8000 N/s · 3 ms = 24 N) turns it full on
    assert rho_axis(f_ref, 0.0, alpha, sigma) < 0.01 * alpha
    assert rho_predicted_axis(f_ref, 0.0, 8000.0 * math.copysign(1, f_ref), alpha, sigma, h) == alpha
    # past the reference it stays on, where the paper's bump falls off again
    assert rho_predicted_axis(f_ref, 3 * f_ref, 0.0, alpha, sigma, h) == alpha
    assert rho_axis(f_ref, 3 * f_ref, alpha, sigma) < 0.01 * alpha
    # below the reference it is eq. 14 at F̂
    assert rho_predicted_axis(f_ref, 0.5 * f_ref, 1000.0 * math.copysign(1, f_ref), alpha, sigma, h) == \
        pytest.approx(rho_axis(f_ref, 0.5 * f_ref + h * 1000.0 * math.copysign(1, f_ref), alpha, sigma), rel=1e-15)


def test_improved_law_on_a_zero_reference_is_eq15_at_the_predicted_force() -> None:
    from nldamp.control.damping import rho_predicted_axis

    assert rho_predicted_axis(0.0, 1.0, 100.0, 400.0, 2.0, 0.01) == pytest.approx(rho_axis(0.0, 2.0, 400.0, 2.0))


@hyp
@given(f_ref=forces, f_s=forces, rate=st.floats(-1e5, 1e5), alpha=alphas, sigma=sigmas, h=st.floats(0.0, 0.05))
def test_improved_law_stays_within_zero_and_alpha(f_ref: float, f_s: float, rate: float, alpha: float, sigma: float,
                                                  h: float) -> None:
    from nldamp.control.damping import rho_predicted_axis

    assert 0.0 <= rho_predicted_axis(f_ref, f_s, rate, alpha, sigma, h) <= alpha


def test_improved_law_needs_the_force_rate() -> None:
    law = NonlinearDamping.make(400.0, 0.3, horizon=0.003)
    assert law.predictive and not NonlinearDamping.make(400.0, 0.3).predictive
    with pytest.raises(ConfigError, match="f_rate"):
        law.rho(np.full(3, 20.0), np.zeros(3))
    assert np.all(law.rho(np.full(3, 20.0), np.zeros(3), np.full(3, 1e4)) == 400.0)
    with pytest.raises(ConfigError, match="horizon"):
        NonlinearDamping.make(400.0, 0.3, horizon=-1.0)
