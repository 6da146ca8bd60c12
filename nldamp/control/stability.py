"""Numerical stability checks of the closed loop, per task axis (the paper's Section III).

Each axis i is modelled as in eq. 22: contact stiffness k_i (k_f on x and y, k_τ on φ), the force
loop of eq. 12 with its damping frozen at c = K_Vp + ρ, and the inner loop of eq. 9 acting on a
double integrator (computed torque makes q̈ = α, so p̈_e = a). Two checks per axis and damping:

- continuous time: A_lin of eq. 22 (outer loop with p_e = p_r, Assumption 2) and the full
  4-state loop (p_e, ṗ_e, p_r, ṗ_r) must be Hurwitz;
- sampled at the control period T with zero-order hold and the exact force-loop step the
  controller uses: the 4-state transition matrix must have spectral radius < 1.

ρ(t) varies in [0, α]; a frozen-ρ check over that interval is necessary, not sufficient, for the
time-varying loop. :func:`margins` reports these checks with their margins, and the largest
eigenvalue of A_lin + A_linᵀ, which the paper's V = xᵀx needs ≤ 0 and which is > 0 whenever k ≠ K_Ap.

The argument that does hold for the time-varying ρ is an energy function per axis (docs/stability.md):
with the inner loop ideal and the unilateral contact F(p) = k max(0, p − p0), the outer loop
K_Ap p̈ + (K_Vp + ρ) ṗ = F_r − F(p) has :func:`energy` V with V̇ = −(K_Vp + ρ) ṗ² ≤ 0 for any ρ ≥ 0.
:func:`integrate_axis` integrates that reduced model for a ρ(p, ṗ) (:func:`paper_damping`,
:func:`improved_damping`) so V can be checked along trajectories.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.integrate import solve_ivp

from nldamp._validate import axis_vector, positive, whole
from nldamp.control.damping import ZERO_REFERENCE, rho_axis
from nldamp.control.force_loop import ForceLaw, exact_step
from nldamp.control.position import PositionGains
from nldamp.errors import ConfigError, NldampError
from nldamp.model.base import Mat, Vec


@dataclass(frozen=True)
class AxisStability:
    axis: int
    stiffness: float
    damping: float            #: c = K_Vp + ρ used
    outer_max_real: float     #: max Re λ(A_lin), < 0 when stable
    loop_max_real: float      #: max Re λ of the continuous 4-state loop
    sampled_radius: float     #: spectral radius of the sampled loop, < 1 when stable

    @property
    def stable(self) -> bool:
        return self.outer_max_real < 0 and self.loop_max_real < 0 and self.sampled_radius < 1


def outer_matrix(ka: float, c: float, k: float) -> Mat:
    """A_lin of eq. 22 for one axis, state (F_s, Ḟ_s)."""
    return np.array([[0.0, 1.0], [-k / ka, -c / ka]])


def loop_matrix(ka: float, c: float, k: float, kp: float, kd: float) -> Mat:
    """Continuous closed loop of one axis, state (p_e, ṗ_e, p_r, ṗ_r), F_s = k p_e."""
    ar = np.array([-k / ka, 0.0, 0.0, -c / ka])      # p̈_r = (−k p_e − c ṗ_r)/K_Ap (F_r dropped)
    ae = ar + np.array([-kp, -kd, kp, kd])            # p̈_e = p̈_r + K_Dp(ṗ_r − ṗ_e) + K_Pp(p_r − p_e)
    return np.array([[0, 1, 0, 0], ae, [0, 0, 0, 1], ar], dtype=float)


def sampled_matrix(ka: float, c: float, k: float, kp: float, kd: float, T: float) -> Mat:
    """One control period of the sampled loop (columns = images of the unit states)."""
    cols = []
    for x in np.eye(4):
        pe, ve, pr, vr = x
        u = -k * pe
        a = (u - c * vr) / ka + kd * (vr - ve) + kp * (pr - pe)
        pr1, vr1 = exact_step(pr, vr, u, c, ka, T)
        cols.append([pe + ve * T + 0.5 * a * T * T, ve + a * T, pr1, vr1])
    return np.array(cols).T


def check_axes(law: ForceLaw, inner: PositionGains, stiffness: tuple[float, ...], period: float,
               samples: int = 9) -> list[AxisStability]:
    """Check every axis at ``samples`` damping values c ∈ [K_Vp, K_Vp + α]."""
    out = []
    for i, k in enumerate(stiffness):
        ka, kv, alpha = law.ka[i], law.kv[i], law.damping.alpha[i]
        for c in np.linspace(kv, kv + alpha, samples if alpha > 0 else 1):
            lam_o = np.linalg.eigvals(outer_matrix(ka, c, k))
            lam_l = np.linalg.eigvals(loop_matrix(ka, c, k, inner.kp[i], inner.kd[i]))
            lam_s = np.linalg.eigvals(sampled_matrix(ka, c, k, inner.kp[i], inner.kd[i], period))
            out.append(AxisStability(i, k, float(c), float(lam_o.real.max()), float(lam_l.real.max()),
                                     float(np.abs(lam_s).max())))
    return out


# ---------------------------------------------------------------------------------------------
# Margins over the damping interval (Assumption 2, the sampled loop, the paper's V = xᵀx test)
# ---------------------------------------------------------------------------------------------


def decay_rate(m: float, c: float, k: float) -> float:
    """−max Re of the roots of m s² + c s + k [1/s], with m > 0 and c, k ≥ 0.

    In closed form, so a marginal case (c = 0 or k = 0: a root on the imaginary axis) gives
    exactly 0 instead of an eigen-solver's ±1e-14. The polynomial is Hurwitz iff the result is > 0.
    """
    disc = c * c - 4.0 * m * k
    if disc < 0.0:
        return c / (2.0 * m)
    root = math.sqrt(disc)
    # the slow root −(c − √disc)/(2m), written as −2k/(c + √disc) to avoid cancellation
    return 2.0 * k / (c + root) if c + root > 0.0 else 0.0


def paper_condition(ka: float, c: float, k: float) -> float:
    """Largest eigenvalue of A_lin + A_linᵀ (eq. 22, one axis) [1/s].

    Along ẋ = A_lin x, d(xᵀx)/dt = xᵀ(A_lin + A_linᵀ)x: the paper's V = xᵀx (eqs. 24, 25) can only
    decrease along every trajectory if this is ≤ 0. In closed form it is
    −c/K_A + √((c/K_A)² + (1 − k/K_A)²): > 0 whenever k ≠ K_A, 0 when k = K_A.
    """
    a, b = c / ka, 1.0 - k / ka
    return b * b / (math.hypot(a, b) + a) if b != 0.0 else 0.0  # = hypot(a, b) − a without cancellation


@dataclass(frozen=True)
class AxisMargins:
    """Stability margins of one task axis over the damping interval c ∈ [K_Vp, K_Vp + α].

    The decay rates and ζ are worst cases over ``c_values``; for A_lin and the continuous loop they
    are exact over the whole interval (the decay rate of K_A s² + c s + k rises up to critical
    damping and falls after it, so its minimum is at an end of the interval, and ζ and
    λ_max(A_lin + A_linᵀ) are monotonic in c); the sampled radius is the largest at the samples.
    """

    axis: int
    stiffness: float                 #: k [N/m, or N m/rad]
    ka: float                        #: K_Ap
    c_values: tuple[float, ...]      #: the damping values c = K_Vp + ρ checked
    hurwitz_at: tuple[bool, ...]     #: A_lin Hurwitz at each c (Assumption 2 with ρ frozen)
    radius_at: tuple[float, ...]     #: spectral radius of the sampled 4-state loop at each c
    outer_decay: float               #: worst −max Re λ(A_lin) [1/s]
    inner_decay: float               #: −max Re λ of the inner PD (eq. 10) [1/s]
    loop_decay: float                #: worst −max Re λ of the continuous 4-state loop [1/s]
    zeta_min: float                  #: smallest ζ = c / (2√(k K_A))
    sampled_radius: float            #: largest spectral radius of the sampled loop
    xtx_eig_max: float               #: largest eigenvalue of A_lin + A_linᵀ over c [1/s]

    @property
    def hurwitz(self) -> bool:
        """A_lin Hurwitz for every c checked (Assumption 2 for every frozen ρ ∈ [0, α])."""
        return all(self.hurwitz_at)

    @property
    def sampled_margin(self) -> float:
        """1 − r: how far the sampled loop is from the unit circle (< 0: unstable)."""
        return 1.0 - self.sampled_radius

    @property
    def xtx_proof_applies(self) -> bool:
        """True iff A_lin + A_linᵀ ≤ 0 for every c, the condition the paper's V = xᵀx needs."""
        return self.xtx_eig_max <= 0.0

    @property
    def stable(self) -> bool:
        return self.hurwitz and self.loop_decay > 0.0 and self.sampled_radius < 1.0

    def to_dict(self) -> dict[str, Any]:
        return {
            "axis": self.axis, "stiffness": self.stiffness, "ka": self.ka,
            "c_min": self.c_values[0], "c_max": self.c_values[-1], "c_values": list(self.c_values),
            "hurwitz": self.hurwitz, "hurwitz_at": list(self.hurwitz_at), "radius_at": list(self.radius_at),
            "outer_decay_per_s": self.outer_decay, "inner_decay_per_s": self.inner_decay,
            "loop_decay_per_s": self.loop_decay, "zeta_min": self.zeta_min,
            "sampled_radius": self.sampled_radius, "sampled_margin": self.sampled_margin,
            "xtx_eig_max_per_s": self.xtx_eig_max, "xtx_proof_applies": self.xtx_proof_applies,
            "stable": self.stable,
        }


@dataclass(frozen=True)
class Margins:
    """:func:`margins` of every axis, at one control period."""

    period: float                    #: control period T [s] of the sampled check
    axes: tuple[AxisMargins, ...]

    @property
    def stable(self) -> bool:
        return all(a.stable for a in self.axes)

    def to_dict(self) -> dict[str, Any]:
        return {"period_s": self.period, "stable": self.stable,
                "xtx_proof_applies": all(a.xtx_proof_applies for a in self.axes),
                "axes": [a.to_dict() for a in self.axes]}

    def describe(self) -> str:
        """A table, one row per axis, and what it means."""
        names = ("x", "y", "φ") if len(self.axes) == 3 else tuple(str(a.axis) for a in self.axes)
        head = (f"{'axis':<5}{'k':>9}{'c = K_Vp+ρ':>16}{'Hurwitz':>9}{'decay A_lin':>13}{'decay loop':>12}"
                f"{'ζ min':>8}{'r sampled':>11}{'1 − r':>10}{'λmax(A+Aᵀ)':>12}")
        rows = [f"{names[i]:<5}{a.stiffness:>9g}{f'[{a.c_values[0]:g}, {a.c_values[-1]:g}]':>16}"
                f"{'yes' if a.hurwitz else 'NO':>9}{a.outer_decay:>11.4g}/s{a.loop_decay:>10.4g}/s"
                f"{a.zeta_min:>8.3g}{a.sampled_radius:>11.6f}{a.sampled_margin:>10.2e}{a.xtx_eig_max:>12.4g}"
                for i, a in enumerate(self.axes)]
        lines = [f"stability margins per axis (sampled loop at T = {self.period:g} s)", head, *rows]
        for i, a in enumerate(self.axes):
            if not a.hurwitz:
                bad = [c for c, ok in zip(a.c_values, a.hurwitz_at, strict=True) if not ok]
                lines.append(f"axis {names[i]}: A_lin is not Hurwitz at c = {bad[0]:g} (Assumption 2 fails: "
                             "no damping); give K_Vp > 0")
            elif a.loop_decay <= 0.0:
                lines.append(f"axis {names[i]}: the inner position loop does not settle (K_Pp, K_Dp must be > 0)")
            if a.sampled_radius >= 1.0:
                lines.append(f"axis {names[i]}: the sampled loop diverges (r = {a.sampled_radius:.6f} ≥ 1): "
                             "raise the control rate or lower the inner gains")
        lines.append("all axes stable" if self.stable else "NOT STABLE")
        if not all(a.xtx_proof_applies for a in self.axes):
            lines.append("λmax(A+Aᵀ) > 0: the paper's V = xᵀx argument does not apply; the per-axis energy "
                         "argument does (docs/stability.md)")
        return "\n".join(lines)


def margins(law: ForceLaw, inner: PositionGains, stiffness: ArrayLike, period: float,
            samples: int = 17) -> Margins:
    """Stability margins of every axis over c ∈ [K_Vp, K_Vp + α] (``samples`` values, ends included).

    Works for any gains: an unstable or marginal loop is reported (``stable`` False), not raised.
    Raises ConfigError for non-finite or negative gains, K_Ap or stiffness ≤ 0, or period ≤ 0.
    """
    n = law.n_axes
    ka = axis_vector("ka", law.ka, n, low=0.0, strict=True)
    kv = axis_vector("kv", law.kv, n, low=0.0)
    alpha = axis_vector("alpha", law.damping.alpha, n, low=0.0)
    kp = axis_vector("kp (inner)", inner.kp, n, low=0.0)
    kd = axis_vector("kd (inner)", inner.kd, n, low=0.0)
    ks = axis_vector("stiffness", stiffness, n, low=0.0, strict=True)
    T = positive("period", period)
    samples = whole("samples", samples, 2)
    axes = []
    for i in range(n):
        m, k, p, d = float(ka[i]), float(ks[i]), float(kp[i]), float(kd[i])
        cs = np.linspace(kv[i], kv[i] + alpha[i], samples).tolist() if alpha[i] > 0.0 else [float(kv[i])]
        outer = [decay_rate(m, c, k) for c in cs]
        # the 4-state loop is a cascade: e = p_r − p_e obeys eq. 10 alone and drives eq. 22 through
        # F_s = k (p_r − e), so its spectrum is that of A_lin and of s² + K_Dp s + K_Pp together
        inner_decay = decay_rate(1.0, d, p)
        radii = [_radius(sampled_matrix(m, c, k, p, d, T)) for c in cs]
        axes.append(AxisMargins(
            i, k, m, tuple(cs), tuple(r > 0.0 for r in outer), tuple(radii), min(outer), inner_decay,
            min(min(outer), inner_decay), cs[0] / (2.0 * math.sqrt(k * m)), max(radii),
            max(paper_condition(m, c, k) for c in cs)))
    return Margins(T, tuple(axes))


def _radius(m: Mat) -> float:
    if not np.all(np.isfinite(m)):
        return math.inf
    return float(np.abs(np.linalg.eigvals(m)).max())


# ---------------------------------------------------------------------------------------------
# The energy argument, per axis, and its numerical check (docs/stability.md)
# ---------------------------------------------------------------------------------------------

#: ρ as a function of one axis' state (p [m or rad], ṗ [m/s or rad/s]) → [N s/m, or N m s/rad]
AxisDamping = Callable[[float, float], float]


def contact_force(p: ArrayLike, k: ArrayLike, p0: ArrayLike) -> Vec:
    """F(p) = k max(0, p − p0): the unilateral contact of eqs. 2–4 along one axis [N, or N m]."""
    return np.asarray(np.asarray(k, dtype=float) * np.maximum(0.0, np.asarray(p, dtype=float) - p0), dtype=float)


def force_rate(p: float, v: float, k: float, p0: float) -> float:
    """Ḟ along the motion, k ṗ in contact and 0 outside: the right derivative d⁺F(p(t))/dt.

    At the surface (p = p0) the contact is counted as engaged when ṗ > 0 (the tool is entering),
    so the rate is the one the motion is about to see.
    """
    return k * v if p > p0 or (p == p0 and v > 0.0) else 0.0


def energy(p: ArrayLike, v: ArrayLike, ka: ArrayLike, k: ArrayLike, p0: ArrayLike, f_ref: ArrayLike) -> Vec:
    """The per-axis energy V = ½ K_A ṗ² + U(p) − U(p*), U(p) = ½ k max(0, p − p0)² − F_r p.

    Computed in the equal, cancellation-free form V = ½ K_A ṗ² + (F(p) − F_r)²/(2k) + F_r max(0, p0 − p):
    kinetic energy of the reference, spring energy of the force error, and the work F_r still has to
    do over the gap. V ≥ 0, = 0 exactly at rest with F = F_r, and along K_A p̈ + c ṗ = F_r − F(p) it
    obeys V̇ = −c ṗ². Vectorised (numpy broadcasting over every argument); F_r ≥ 0 (the surface lies
    on the positive side of the axis; mirror p → −p for the other side).
    """
    ka_a, k_a, fr = (np.asarray(x, dtype=float) for x in (ka, k, f_ref))
    p_a, v_a, p0_a = (np.asarray(x, dtype=float) for x in (p, v, p0))
    _check_axis(ka_a, k_a, fr)
    if not (np.all(np.isfinite(p0_a))):
        raise ConfigError(f"p0 must be finite, got {p0!r}")
    err = contact_force(p_a, k_a, p0_a) - fr
    return np.asarray(0.5 * ka_a * v_a * v_a + err * err / (2.0 * k_a) + fr * np.maximum(0.0, p0_a - p_a),
                      dtype=float)


def projected_energy(p: ArrayLike, v: ArrayLike, normal: ArrayLike, point: ArrayLike, ka: float, k: float,
                     f_ref: float) -> Vec:
    """:func:`energy` of planar task poses along a surface normal (the paper's Assumption 1).

    p, v: (N, ≥ 2) task poses and rates in the base frame (only x, y are used), e.g. a controller's
    p_r, ṗ_r; normal: the inward unit normal n; point: a point of the surface [m]; f_ref: |F_r| along
    n [N]. The axis is p·n, with the surface at p0 = point·n.
    """
    n = np.asarray(normal, dtype=float)
    if n.shape != (2,) or not math.isclose(float(n @ n), 1.0, rel_tol=1e-9):
        raise ConfigError(f"normal must be a 2-D unit vector, got {normal!r}")
    p_xy, v_xy = np.asarray(p, dtype=float)[:, :2], np.asarray(v, dtype=float)[:, :2]
    return energy(p_xy @ n, v_xy @ n, ka, k, float(np.asarray(point, dtype=float) @ n), f_ref)


def _check_axis(ka: ArrayLike, k: ArrayLike, f_ref: ArrayLike) -> None:
    for name, value, strict in (("ka", ka, True), ("k", k, True), ("f_ref", f_ref, False)):
        a = np.asarray(value, dtype=float)
        if not np.all(np.isfinite(a)) or np.any(a <= 0.0 if strict else a < 0.0):
            raise ConfigError(f"{name} must be finite and {'> 0' if strict else '≥ 0'}, got {value!r}"
                              + (" (the model's surface is on the positive side: mirror the axis, p → −p)"
                                 if name == "f_ref" else ""))


def paper_damping(alpha: float, sigma: float, f_ref: float, k: float, p0: float) -> AxisDamping:
    """ρ(p, ṗ) of eq. 14 (eq. 15 where F_r = 0) with F_s = F(p): the controller's own ``rho_axis``."""
    alpha, sigma, k = _nonneg("alpha", alpha), positive("sigma", sigma), positive("k", k)

    def rho(p: float, v: float) -> float:
        return float(rho_axis(f_ref, k * max(0.0, p - p0), alpha, sigma))

    return rho


def improved_damping(alpha: float, sigma: float, f_ref: float, k: float, p0: float,
                     horizon: float) -> AxisDamping:
    """ρ̃(p, ṗ) = α g(F̂) of the improved law, on the predicted force F̂ = F(p) + h Ḟ, Ḟ = :func:`force_rate`.

    g = 1 at or past the reference ((F̂ − F_r)·sign F_r ≥ 0, full damping), else
    exp(−(F̂ − F_r)²/(2(σ F_r)²)); where F_r = 0, g = exp(−F̂²/(2σ²)). ``horizon`` h ≥ 0 [s].
    """
    alpha, sigma, k = _nonneg("alpha", alpha), positive("sigma", sigma), positive("k", k)
    h = _nonneg("horizon", horizon)
    zero = abs(f_ref) <= ZERO_REFERENCE

    def rho(p: float, v: float) -> float:
        f_hat = k * max(0.0, p - p0) + h * force_rate(p, v, k, p0)
        if zero:
            return alpha * math.exp(-0.5 * (f_hat / sigma) ** 2)
        dev = f_hat - f_ref
        if dev * f_ref >= 0.0:
            return alpha
        return alpha * math.exp(-0.5 * (dev / (sigma * f_ref)) ** 2)

    return rho


@dataclass(frozen=True)
class AxisRun:
    """One trajectory of the reduced axis model, at the integrator's steps (segment ends included)."""

    t: Vec         #: [s]
    p: Vec         #: p = p_r = p_e [m, or rad]
    v: Vec         #: ṗ
    energy: Vec    #: V(p, ṗ) of :func:`energy`
    force: Vec     #: F(p) = k max(0, p − p0)
    crossings: int  #: times the surface p = p0 was crossed
    steps: int      #: accepted integrator steps over all segments (each adds at most rtol·|y| + atol of local error)
    rtol: float     #: the integrator's relative tolerance
    atol: float     #: the integrator's absolute tolerance

    @property
    def largest_rise(self) -> float:
        """:func:`largest_rise` of the energy."""
        return largest_rise(self.energy)

    def error_bound(self) -> tuple[float, float]:
        """What the integrator promises for (p, ṗ): the local errors of all steps, summed.

        Each accepted step commits at most rtol·|y| + atol per component (scipy's error norm ≤ 1);
        a stable axis does not grow them, so the global error is of the order of their sum,
        ``steps`` · (rtol · max|y| + atol). Not a strict bound: the dense output adds its own
        interpolation error and a non-normal A_lin a transient growth — compare with some slack.
        """
        def bound(y: Vec) -> float:
            return self.steps * (self.rtol * float(np.max(np.abs(y))) + self.atol)

        return bound(self.p), bound(self.v)


def largest_rise(values: ArrayLike) -> float:
    """The largest increase of a sequence over any interval, max_j (V_j − min_{i≤j} V_i), relative to V_0.

    0 for a non-increasing sequence; many small rises that add up count as their sum.
    """
    v = np.asarray(values, dtype=float)
    if v.ndim != 1 or v.size == 0:
        raise ConfigError(f"largest_rise needs a non-empty 1-D sequence, got shape {v.shape}")
    rise = float(np.max(v - np.minimum.accumulate(v)))
    return rise / abs(float(v[0])) if v[0] != 0.0 else rise


#: contact changes one trajectory may have before it is refused as chattering
MAX_CROSSINGS = 10_000


def integrate_axis(ka: float, kv: float, k: float, p0: float, f_ref: float, rho: AxisDamping,
                   p_start: float, v_start: float, duration: float, *, points: int = 20_000,
                   rtol: float = 1e-10, atol: float = 1e-13) -> AxisRun:
    """Integrate one axis of the reduced model K_A p̈ + (K_V + ρ(p, ṗ)) ṗ = F_r − k max(0, p − p0).

    This is eq. 12 with the inner loop ideal (p_e = p_r = p, Section III) and the contact of
    eqs. 2–4. scipy's DOP853 with tolerances ``rtol``/``atol``; the contact kink at p = p0 is
    resolved by an event: each segment (in contact or free) is integrated on its own smooth
    right-hand side and restarted exactly at the surface. The run is sampled from the dense output
    on ``points`` uniform times over [0, duration], plus every surface crossing.
    """
    _check_axis(ka, k, f_ref)
    kv = _nonneg("kv", kv)
    duration = positive("duration", duration)
    if not all(map(math.isfinite, (p0, p_start, v_start))):
        raise ConfigError(f"p0, p_start and v_start must be finite, got {p0!r}, {p_start!r}, {v_start!r}")
    grid = np.linspace(0.0, duration, whole("points", points, 2))
    t0, y = 0.0, np.array([p_start, v_start], dtype=float)
    ts, ys = [np.zeros(1)], [y[:, None]]
    crossings = steps = 0
    # on the surface the motion decides: entering (ṗ > 0, or at rest and pushed in by F_r > 0)
    engaged = bool(y[0] > p0 or (y[0] == p0 and (y[1] > 0.0 or (y[1] == 0.0 and f_ref > 0.0))))
    while True:
        stiff = k if engaged else 0.0

        def rhs(t: float, s: Vec, stiff: float = stiff) -> list[float]:
            p, v = float(s[0]), float(s[1])
            return [v, (f_ref - stiff * (p - p0) - (kv + rho(p, v)) * v) / ka]

        def surface(t: float, s: Vec) -> float:
            return float(s[0] - p0)

        surface.terminal = True  # type: ignore[attr-defined]
        surface.direction = -1.0 if engaged else 1.0  # type: ignore[attr-defined]
        sol = solve_ivp(rhs, (t0, duration), y, method="DOP853", rtol=rtol, atol=atol, events=surface,
                        dense_output=True)
        if not sol.success:
            raise NldampError(f"integration failed at t = {sol.t[-1]:.6g} s: {sol.message}")
        steps += sol.t.size - 1
        t_end = float(sol.t[-1])
        inside = grid[(grid > t0) & (grid < t_end)]
        ts.append(np.append(inside, t_end))
        dense = sol.sol(inside) if inside.size else np.empty((2, 0))  # OdeSolution refuses an empty t
        ys.append(np.column_stack([dense, sol.y[:, -1]]))
        if sol.status != 1:
            break
        crossings += 1
        if crossings > MAX_CROSSINGS:
            raise NldampError(f"more than {MAX_CROSSINGS} contact changes by t = {sol.t[-1]:.6g} s: the "
                              "trajectory chatters on the surface; raise K_Vp or shorten the duration")
        # sol's last sample is the event itself. Restart on the other side, one ulp off the surface:
        # the new segment's event then fires only on a real crossing, also when the tool grazes the
        # surface (ṗ ≈ 0 there, of either sign by rounding) instead of crossing it
        engaged = not engaged
        t0 = float(sol.t_events[0][0])
        y = np.array([np.nextafter(p0, math.inf if engaged else -math.inf), sol.y_events[0][0][1]])
    t, s = np.concatenate(ts), np.concatenate(ys, axis=1)
    return AxisRun(t, s[0], s[1], energy(s[0], s[1], ka, k, p0, f_ref), contact_force(s[0], k, p0), crossings,
                   steps, rtol, atol)


def _nonneg(name: str, value: float) -> float:
    """A finite scalar ≥ 0."""
    v = float(value)
    if not math.isfinite(v) or v < 0.0:
        raise ConfigError(f"{name} must be finite and ≥ 0, got {value!r}")
    return v
