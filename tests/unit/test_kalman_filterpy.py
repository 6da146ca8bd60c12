"""The compiled Kalman step is filterpy's predict/update, to rounding."""

from __future__ import annotations

import numpy as np
from filterpy.kalman import predict, update
from scipy.linalg import block_diag

from nldamp.ft.filters import KalmanParams, WrenchKalman


def _stacked(params: KalmanParams) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The stacked (f_1..f_n, ḟ_1..ḟ_n) model from filterpy's per-axis F and Q."""
    n = params.dim
    models = [params.model(i) for i in range(n)]
    # block_diag orders the state (f_1, ḟ_1, f_2, …); reorder to (f_1..f_n, ḟ_1..ḟ_n)
    order = np.argsort(np.array([[i, n + i] for i in range(n)]).ravel())
    F = block_diag(*[m[0] for m in models])[np.ix_(order, order)]
    Q = block_diag(*[m[1] for m in models])[np.ix_(order, order)]
    R = np.diag([m[2] for m in models])
    H = np.hstack([np.eye(n), np.zeros((n, n))])
    return F, Q, R, H


def test_every_step_matches_filterpy_when_all_samples_pass_the_gate() -> None:
    params = KalmanParams(period=1e-3, noise_std=(0.06, 0.06, 0.0013), accel_psd=(1e6, 3e5, 1e3),
                          gate_probability=1.0)
    kf = WrenchKalman(params)
    rng = np.random.default_rng(3)
    t = np.arange(400) * 1e-3
    truth = np.column_stack([20 * np.sin(30 * t), 5 * t, 0.1 * np.cos(10 * t)])
    zs = truth + rng.normal(0, [0.06, 0.06, 0.0013], truth.shape)
    kf.step(zs[0])
    x, P = kf.state
    F, Q, R, H = _stacked(params)
    # Both round the update's terms, which are of the prior's size, and the update cancels them (the first takes
    # the rate variance from initial_rate_std² = 1e6 to ≈ 4): P is off by ~eps·prior, the gain and so x by
    # eps·(prior/posterior) of their scale; the filter carries that on, hence running maxima; 8× slack.
    eps = np.finfo(float).eps
    prior_scale, x_scale, loss = np.zeros(2 * params.dim), np.zeros(2 * params.dim), 1.0
    for z in zs[1:]:
        x, P = predict(x, P, F, Q)
        prior = np.diag(P)
        x, P = update(x, P, z, R, H)
        prior_scale = np.maximum(prior_scale, prior)
        loss = max(loss, float(np.max(prior / np.diag(P))))
        x_scale = np.maximum(x_scale, np.abs(x))
        out = kf.step(z)
        assert out.accepted
        xk, Pk = kf.state
        np.testing.assert_array_less(np.abs(xk - x), 8 * eps * loss * x_scale)
        np.testing.assert_array_less(np.abs(Pk - P), 8 * eps * np.sqrt(np.outer(prior_scale, prior_scale)))


def test_a_rejected_axis_is_predicted_only_as_filterpy_predict() -> None:
    params = KalmanParams(period=1e-3)
    kf = WrenchKalman(params)
    for _ in range(50):
        kf.step(np.array([1.0, 2.0, 0.01]))
    x0, P0 = kf.state
    F, Q, R, H = _stacked(params)
    out = kf.step(np.array([1.0, 2.0 + 100.0, 0.01]))  # a spike on F_y only
    assert not out.accepted
    xp, Pp = predict(x0, P0, F, Q)
    x, P = kf.state
    n = 3
    # F_y (rows 1 and 4) only predicted; the other axes updated as filterpy would with z
    np.testing.assert_allclose(x[[1, n + 1]], xp[[1, n + 1]], rtol=1e-12)
    np.testing.assert_allclose(P[np.ix_([1, n + 1], [1, n + 1])], Pp[np.ix_([1, n + 1], [1, n + 1])], rtol=1e-12)
    keep = [0, 2]
    xu, Pu = update(xp, Pp, np.array([1.0, 0.01]), R[np.ix_(keep, keep)], H[keep])
    rows = [0, 2, n, n + 2]
    np.testing.assert_allclose(x[rows], xu[rows], rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(P[np.ix_(rows, rows)], Pu[np.ix_(rows, rows)], rtol=1e-10, atol=1e-15)
