"""Many force laws on one scenario at once: :func:`~nldamp.sim.scenario.simulate`, vectorised over the batch.

The same plant (eq. 1 of the planar point-mass arm, classic RK4 at the scenario's step, the torque
held over each control period), the same controller (the exact force-loop step of eq. 12, eq. 9,
eqs. 7 and 5 with the singularity-robust inverse, Ḟ_s by backward difference for the improved law)
and the same metrics (:mod:`nldamp.control.metrics`, accumulated sample by sample so that no trace is
kept). Each member of the batch is one force law; every quantity is a numpy row over the members,
so one numpy call advances them all. Results equal the single run's to rounding (tests/unit/test_batch.py).

A member may also follow a damping *schedule* instead of a law: ρ = 0 until ``switch`` seconds, α after
— the bang-bang bound of ``nldamp tune``.

Written for 3-joint arms (a square task Jacobian, inverted in closed form); members whose Jacobian
comes near a singularity go through the controller's own damped inverse.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from nldamp.control.computed_torque import SingularityRobustInverse, _sr_solve
from nldamp.control.damping import ZERO_REFERENCE
from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import SETTLING_BAND, ForceMetrics
from nldamp.errors import ConfigError
from nldamp.model.base import Mat, Vec
from nldamp.sim.scenario import Scenario, periods, scenario_inner_gains

Rows = list[Vec]  #: one numpy row over the batch per component


@dataclass(frozen=True)
class LawBatch:
    """Gains of B force laws, arrays of shape (B, 3) over the axes (x, y, φ).

    horizon: the improved law's h where a member uses it, NaN where it uses the paper's ρ;
    switch: (B,) the time [s] at which a scheduled member's ρ jumps from 0 to α, NaN where ρ follows a law.
    """

    ka: Mat
    kv: Mat
    alpha: Mat
    sigma: Mat
    horizon: Mat
    switch: Vec

    @classmethod
    def of(cls, laws: Sequence[ForceLaw], switch: Sequence[float] | None = None) -> LawBatch:
        if not laws:
            raise ConfigError("a batch needs at least one force law")
        if any(law.n_axes != 3 for law in laws):
            raise ConfigError("the batch simulator runs laws of 3 task axes (x, y, φ)")
        nan = np.full(3, np.nan)
        sw = np.full(len(laws), np.nan) if switch is None else np.array(switch, dtype=float)
        if sw.shape != (len(laws),) or np.any(sw < 0):
            raise ConfigError(f"switch must be one time ≥ 0 (or NaN) per law, got {switch!r}")
        return cls(np.array([law.ka for law in laws]), np.array([law.kv for law in laws]),
                   np.array([law.damping.alpha for law in laws]), np.array([law.damping.sigma for law in laws]),
                   np.array([nan if law.damping.horizon is None else law.damping.horizon for law in laws]), sw)

    def __len__(self) -> int:
        return int(self.ka.shape[0])

    def take(self, idx: slice | Vec) -> LawBatch:
        return LawBatch(self.ka[idx], self.kv[idx], self.alpha[idx], self.sigma[idx], self.horizon[idx],
                        self.switch[idx])


@dataclass(frozen=True)
class BatchResult:
    """Metrics of every member; a member that diverged has ``None`` and NaN in the arrays.

    The peaks are what a robot's limits (nldamp.runtime.safety) check: joint torque commanded and
    joint speed per joint, contact moment |τ_z|; the contact force's peak is in the metrics.
    """

    metrics: list[ForceMetrics | None]
    overshoot_pct: Vec     #: (B,)
    settling_time_s: Vec   #: (B,), NaN where the response ends outside the band (or diverged)
    plant_steps: int       #: plant steps per member
    max_torque: Mat        #: (B, n) largest |τ_j| commanded [N m]
    max_speed: Mat         #: (B, n) largest |q̇_j| [rad/s]
    max_moment: Vec        #: (B,) largest |τ_z| of the contact [N m]

    @staticmethod
    def concat(parts: Sequence[BatchResult]) -> BatchResult:
        return BatchResult([m for p in parts for m in p.metrics], np.concatenate([p.overshoot_pct for p in parts]),
                           np.concatenate([p.settling_time_s for p in parts]), parts[0].plant_steps,
                           *(np.concatenate([getattr(p, k) for p in parts])
                             for k in ("max_torque", "max_speed", "max_moment")))


class _Arm:
    """Constants of the planar point-mass arm for the vectorised terms (see nldamp.model.planar).

    With θ the absolute link angles, ω their rates, μ_j = Σ_{i≥j} m_i and W_ab = μ_max(a,b) l_a l_b:
    M_kr = Σ_{a≥k, b≥r} W_ab cos(θ_a − θ_b), C_k = Σ_{a≥k} Σ_b W_ab sin(θ_a − θ_b) ω_b²,
    G_k = g Σ_{j≥k} μ_j l_j cos θ_j, J = (−Σ_{j≥k} l_j sin θ_j, Σ_{j≥k} l_j cos θ_j, 1): constant
    matrices times rows of cos θ, sin θ and their products over the link pairs a < b.
    """

    def __init__(self, scenario: Scenario) -> None:
        arm = scenario.arm
        n = arm.n_joints
        if n != 3:
            raise ConfigError(f"the batch simulator is written for 3-joint arms, got {n} joints")
        lengths, m = np.array(arm.lengths), np.array(arm.masses)
        mu = np.cumsum(m[::-1])[::-1]
        W = mu[np.maximum.outer(np.arange(n), np.arange(n))] * np.outer(lengths, lengths)
        upper = np.triu(np.ones((n, n)))  # row k sums j ≥ k
        self.lengths2 = np.concatenate([lengths, lengths])[:, None]
        #: rows Jx, Jy, G from the rows (l cos θ, l sin θ)
        self.jg = np.block([[np.zeros((n, n)), -upper], [upper, np.zeros((n, n))],
                            [arm.gravity_accel * upper * mu, np.zeros((n, n))]])
        a, b = np.triu_indices(n, 1)  # the link pairs a < b
        self.pair_a, self.pair_b = a, b
        #: rows (cos θ_a cos θ_b, sin θ_a sin θ_b) and (sin θ_a cos θ_b, cos θ_a sin θ_b) from (cos θ; sin θ)
        self.cc_idx = (np.concatenate([a, a + n]), np.concatenate([b, b + n]))
        self.sc_idx = (np.concatenate([a + n, a]), np.concatenate([b, b + n]))
        self.w_idx = (np.concatenate([np.arange(a.size)] * 2), np.concatenate([b, a]))
        ge = np.greater_equal.outer(np.arange(n), np.arange(n))  # [a, k]: a ≥ k
        #: M (rows k·n + r) = diagonal part + coefficients × cos(θ_a − θ_b) over the pairs
        both = ge[:, :, None, None] & ge[None, None]  # [a, k, b, r]: a ≥ k and b ≥ r
        full = np.einsum("akbr,ab->krab", both, W)
        self.mass0 = np.einsum("krjj->kr", full).reshape(n * n, 1)
        self.mass = (full[:, :, a, b] + full[:, :, b, a]).reshape(n * n, a.size)
        #: C = coefficients × (sin(θ_a − θ_b) ω_b², sin(θ_a − θ_b) ω_a²) over the pairs
        self.bias = np.concatenate([ge[a].T * W[a, b], -(ge[b].T * W[a, b])], axis=1)
        nx, ny, px, py, phin, kf, ktau = scenario.workpiece.params()
        self.nx, self.ny, self.px, self.py, self.phin, self.kf, self.ktau = nx, ny, px, py, phin, kf, ktau


@dataclass
class _Terms:
    x: Vec
    y: Vec
    phi: Vec
    Jx: Mat     #: (3, B)
    Jy: Mat
    jdx: Vec
    jdy: Vec
    M: Mat      #: (9, B), row k·3 + r
    C: Mat      #: (3, B)
    G: Mat


def _terms(arm: _Arm, q: Mat, qd: Mat) -> _Terms:
    """(pose, J, J̇q̇, M, C, G) of the tool for every member; the closed form of nldamp.model.planar."""
    B = q.shape[1]
    th, om = np.empty((3, B)), np.empty((3, B))
    th[0], om[0] = q[0], qd[0]
    np.add(th[0], q[1], out=th[1])
    np.add(th[1], q[2], out=th[2])
    np.add(om[0], qd[1], out=om[1])
    np.add(om[1], qd[2], out=om[2])
    trig = np.empty((6, B))
    np.cos(th, out=trig[:3])
    np.sin(th, out=trig[3:])
    lcs = arm.lengths2 * trig                      # (l cos θ; l sin θ)
    jg = arm.jg @ lcs
    w2 = om * om
    jd = (lcs.reshape(2, 3, B) * w2).sum(axis=1)
    cc = trig[arm.cc_idx[0]] * trig[arm.cc_idx[1]]
    sc = trig[arm.sc_idx[0]] * trig[arm.sc_idx[1]]
    npair = arm.pair_a.size
    cd = cc[:npair] + cc[npair:]                     # cos(θ_a − θ_b)
    sd = sc[:npair] - sc[npair:]                     # sin(θ_a − θ_b)
    Jy = jg[3:6]
    return _Terms(Jy[0], -jg[0], th[2], jg[:3], Jy, -jd[0], -jd[1], arm.mass0 + arm.mass @ cd,
                  arm.bias @ (sd[arm.w_idx[0]] * w2[arm.w_idx[1]]), jg[6:])


def _contact(arm: _Arm, t: _Terms) -> tuple[Vec, Vec, Vec]:
    """(F_x, F_y, τ_z) of the unilateral springs of nldamp.sim.contact for every member."""
    d = arm.nx * (t.x - arm.px) + arm.ny * (t.y - arm.py)
    touching = d > 0.0
    push = arm.kf * np.where(touching, d, 0.0)
    return push * arm.nx, push * arm.ny, np.where(touching, arm.ktau * (t.phi - arm.phin), 0.0)


def _accel(t: _Terms, tau: Mat, f: tuple[Vec, Vec, Vec], out: Mat) -> None:
    """q̈ = M⁻¹ (τ − C − G − Jᵀ F_s), eq. 1, by the Cholesky factorisation the plant uses, into ``out``."""
    fx, fy, tz = f
    b = tau - t.C - t.G - (t.Jx * fx + t.Jy * fy + tz)
    m00, m10, m11, m20, m21, m22 = t.M[0], t.M[3], t.M[4], t.M[6], t.M[7], t.M[8]
    l00 = np.sqrt(m00)
    l10 = m10 / l00
    l20 = m20 / l00
    l11 = np.sqrt(m11 - l10 * l10)
    l21 = (m21 - l20 * l10) / l11
    l22 = np.sqrt(m22 - l20 * l20 - l21 * l21)
    y0 = b[0] / l00
    y1 = (b[1] - l10 * y0) / l11
    y2 = (b[2] - l20 * y0 - l21 * y1) / l22
    np.divide(y2, l22, out=out[2])
    np.divide(y1 - l21 * out[2], l11, out=out[1])
    np.divide(y0 - l10 * out[1] - l20 * out[2], l00, out=out[0])


def _exact_step(p: Mat, v: Mat, u: Mat, c: Mat, ka: Mat, T: float) -> tuple[Mat, Mat]:
    """nldamp.control.force_loop.exact_step on arrays."""
    z = c * T / ka
    series = z < 1e-3
    if series.any():
        zs = np.where(series, 1.0, z)
        em1 = np.expm1(-zs)
        z2 = z * z
        phi1 = np.where(series, 1.0 - z / 2 + z2 / 6 - z2 * z / 24, -em1 / zs)
        phi2 = np.where(series, 0.5 - z / 6 + z2 / 24 - z2 * z / 120, (zs + em1) / (zs * zs))
    else:
        em1 = np.expm1(-z)
        phi1 = -em1 / z
        phi2 = (z + em1) / (z * z)
    b = u / ka
    return p + v * T * phi1 + b * T * T * phi2, v * (1.0 - z * phi1) + b * T * phi1


def _solve_task(J: tuple[Mat, Mat], r: tuple[Vec, Vec, Vec], inverse: SingularityRobustInverse) -> Rows:
    """α = J⁻¹ r with J = [Jx; Jy; 1 1 1], by Cramer's rule where σ_min(J) ≥ the threshold for sure
    (σ_min ≥ 2|det J| / ‖J‖_F²); the other members through the controller's own damped inverse."""
    (a0, a1, a2), (b0, b1, b2) = J
    r0, r1, r2 = r
    det = a0 * (b1 - b2) - a1 * (b0 - b2) + a2 * (b0 - b1)
    x0 = (r0 * (b1 - b2) - a1 * (r1 - b2 * r2) + a2 * (r1 - b1 * r2)) / det
    x1 = (a0 * (r1 - b2 * r2) - r0 * (b0 - b2) + a2 * (b0 * r2 - r1)) / det
    x2 = (a0 * (b1 * r2 - r1) - a1 * (b0 * r2 - r1) + r0 * (b0 - b1)) / det
    frob = a0 * a0 + a1 * a1 + a2 * a2 + b0 * b0 + b1 * b1 + b2 * b2 + 3.0
    near = 2.0 * np.abs(det) < inverse.threshold * frob  # False where a diverged member is NaN
    if np.any(near):
        for i in np.flatnonzero(near):
            Ji = np.array([[a0[i], a1[i], a2[i]], [b0[i], b1[i], b2[i]], [1.0, 1.0, 1.0]])
            xi, _ = _sr_solve(Ji, np.array([r0[i], r1[i], r2[i]]), inverse.threshold, inverse.lambda_max)
            x0[i], x1[i], x2[i] = xi
    return [x0, x1, x2]


class _Metrics:
    """The metrics of nldamp.control.metrics accumulated one plant sample at a time."""

    def __init__(self, B: int, ref: float) -> None:
        self.ref = ref
        none = np.full(B, -1)
        self.contact, self.i10, self.i90, self.last_out = none.copy(), none.copy(), none.copy(), none.copy()
        self.peak = np.full(B, -np.inf)
        self.losses = np.zeros(B, dtype=int)
        self.touching = np.zeros(B, dtype=bool)
        self.f_n = np.zeros(B)
        self.tau_z = np.zeros(B)

    def add(self, k: int, f_n: Vec, tau_z: Vec) -> None:
        ref = self.ref
        touching = f_n > 0.0
        self.losses += self.touching & ~touching
        self.touching = touching
        for first, hit in ((self.contact, touching), (self.i10, f_n >= 0.1 * ref), (self.i90, f_n >= 0.9 * ref)):
            first[(first < 0) & hit] = k
        self.last_out[np.abs(f_n - ref) > SETTLING_BAND * ref] = k
        np.maximum(self.peak, f_n, out=self.peak)
        self.f_n, self.tau_z = f_n, tau_z

    def result(self, dt: float, last: int, diverged: Vec) -> list[ForceMetrics | None]:
        out: list[ForceMetrics | None] = []
        ref = self.ref
        for i in range(self.peak.shape[0]):
            if diverged[i]:
                out.append(None)
                continue
            lo = self.last_out[i]
            settling = None if lo == last else (0.0 if lo < 0 else (lo + 1) * dt)
            rise = None if self.i10[i] < 0 or self.i90[i] < 0 else float(self.i90[i] * dt - self.i10[i] * dt)
            peak = float(self.peak[i])
            out.append(ForceMetrics(None if self.contact[i] < 0 else float(self.contact[i] * dt), rise,
                                    max(0.0, 100.0 * (peak - ref) / ref), peak, settling, int(self.losses[i]),
                                    float(self.f_n[i]), float(self.tau_z[i])))
        return out


def simulate_batch(scenario: Scenario, laws: LawBatch, rate_hz: float | None = None,
                   progress: Callable[[float], None] | None = None,
                   inverse: SingularityRobustInverse | None = None) -> BatchResult:
    """Run every member of ``laws`` on ``scenario`` at ``rate_hz`` (default the plant rate), as
    :func:`~nldamp.sim.scenario.simulate` with its default inner gains, model and exact sensor.

    ``progress`` is called with the fraction done (0–1) a hundred times over the run.
    """
    # One function on purpose (105 lines): the step loop below is the controller, the plant and the metrics of
    # every member sharing ~40 arrays of state; split into helpers, those would travel as arguments at every
    # plant step, and the loop reads as the single run's cycle (nldamp.sim.scenario.simulate) it must equal.
    arm = _Arm(scenario)
    period, steps = periods(scenario, rate_hz)
    inner = scenario_inner_gains(scenario, 1.0 / period).gains
    inverse = inverse or SingularityRobustInverse()
    dt = scenario.plant_dt
    total = round(scenario.duration / dt)
    B = len(laws)
    kp, kd = inner.kp[:, None], inner.kd[:, None]
    ka, kv, alpha = laws.ka.T.copy(), laws.kv.T.copy(), laws.alpha.T.copy()
    f_ref = scenario.f_ref[:, None] + np.zeros((3, B))
    zero_ref = np.abs(scenario.f_ref) <= ZERO_REFERENCE
    width = laws.sigma.T * np.where(zero_ref, 1.0, scenario.f_ref)[:, None]
    predictive = ~np.isnan(laws.horizon.T)
    horizon = np.where(predictive, laws.horizon.T, 0.0)
    any_predictive = bool(predictive.any())
    saturate = predictive & ~zero_ref[:, None]
    scheduled = ~np.isnan(laws.switch)
    any_scheduled = bool(scheduled.any())
    switch = np.where(scheduled, laws.switch, np.inf)
    normal = scenario.normal

    q0 = np.array(scenario.q0, dtype=float)
    X = np.zeros((6, B))  # (q; q̇) of every member
    X[:3] = q0[:, None]
    diverged = np.zeros(B, dtype=bool)
    t = _terms(arm, X[:3], X[3:])
    f = _contact(arm, t)
    metrics = _Metrics(B, scenario.force)
    metrics.add(0, f[0] * normal[0] + f[1] * normal[1], f[2])
    p_r = np.array([t.x, t.y, t.phi])
    v_r = np.zeros((3, B))
    f_prev = np.array(f)
    tau = np.zeros((3, B))
    max_tau, max_qd, max_tz = np.zeros((3, B)), np.zeros((3, B)), np.zeros(B)
    K = np.empty((4, 6, B))  # RK4 stage slopes of (q; q̇)
    h = dt
    tick = max(1, total // 100)
    with np.errstate(all="ignore"):
        for k in range(total):
            if k % steps == 0:
                f_meas = np.array(f)
                # eq. 12 over one period, exactly (force_loop.exact_step), ρ of each member's law
                f_hat = f_meas
                if any_predictive:
                    f_rate = (f_meas - f_prev) / period if k else np.zeros((3, B))
                    f_hat = f_meas + horizon * f_rate
                dev = (f_hat - f_ref) / width
                rho = alpha * np.exp(-0.5 * dev * dev)
                if any_predictive:
                    rho = np.where(saturate & ((f_hat - f_ref) * f_ref >= 0.0), alpha, rho)
                if any_scheduled:
                    rho = np.where(scheduled, np.where(k * dt >= switch, alpha, 0.0), rho)
                f_prev = f_meas
                c = kv + rho
                u = f_ref - f_meas
                a_r = (u - c * v_r) / ka
                qd = X[3:]
                p_e = np.array([t.x, t.y, t.phi])
                v_e = np.array([(t.Jx * qd).sum(axis=0), (t.Jy * qd).sum(axis=0), qd.sum(axis=0)])
                a = a_r + kd * (v_r - v_e) + kp * (p_r - p_e)  # eq. 9
                acc = _solve_task((t.Jx, t.Jy), (a[0] - t.jdx, a[1] - t.jdy, a[2]), inverse)  # eq. 7
                tau = ((t.M.reshape(3, 3, B) * acc).sum(axis=1) + t.C + t.G  # eq. 5
                       + t.Jx * f_meas[0] + t.Jy * f_meas[1] + f_meas[2])
                p_r, v_r = _exact_step(p_r, v_r, u, c, ka, period)
                np.maximum(max_tau, np.abs(tau), out=max_tau)
            # one RK4 step of eq. 1 under the held torque; stage 1 at the state the controller saw
            K[0, :3] = X[3:]
            _accel(t, tau, f, K[0, 3:])
            for st, frac in ((1, 0.5), (2, 0.5), (3, 1.0)):
                Xs = X + (frac * h) * K[st - 1]
                ts = _terms(arm, Xs[:3], Xs[3:])
                K[st, :3] = Xs[3:]
                _accel(ts, tau, _contact(arm, ts), K[st, 3:])
            X += (h / 6.0) * (K[0] + 2.0 * K[1] + 2.0 * K[2] + K[3])
            t = _terms(arm, X[:3], X[3:])
            f = _contact(arm, t)
            metrics.add(k + 1, f[0] * normal[0] + f[1] * normal[1], f[2])
            np.maximum(max_qd, np.abs(X[3:]), out=max_qd)
            np.maximum(max_tz, np.abs(f[2]), out=max_tz)
            if (k + 1) % steps == 0 or k + 1 == total:
                bad = ~np.isfinite(X.sum(axis=0))
                if bad.any():  # as the single run's "diverged" error: out of the race, kept harmless
                    diverged |= bad
                    X[:3, bad], X[3:, bad] = q0[:, None], 0.0
                    t = _terms(arm, X[:3], X[3:])
                    f = _contact(arm, t)
                    p_r[:, bad], v_r[:, bad] = np.array([t.x, t.y, t.phi])[:, bad], 0.0
                    f_prev[:, bad] = 0.0
            if progress is not None and (k + 1) % tick == 0:
                progress((k + 1) / total)
    results = metrics.result(dt, total, diverged)
    nan = math.nan
    overshoot = np.array([nan if m is None else m.overshoot_pct for m in results])
    settling = np.array([nan if m is None or m.settling_time_s is None else m.settling_time_s for m in results])
    bad = diverged[None, :]
    return BatchResult(results, overshoot, settling, total, np.where(bad, np.nan, max_tau).T,
                       np.where(bad, np.nan, max_qd).T, np.where(diverged, np.nan, max_tz))
