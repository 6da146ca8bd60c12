"""The outer force loop of eq. 12, discretised exactly over each control period.

K_Ap p̈_r + (K_Vp + ρ) ṗ_r = F_r − F_s, per axis. Over one period T the controller holds
u = F_r − F_s and c = K_Vp + ρ (both sampled at the period's start), and the state (p_r, ṗ_r)
is advanced by the closed-form solution of K p̈ + c ṗ = u. With z = c T / K:

    ṗ_r(T) = ṗ_r e^{−z} + (u/K) T φ₁(z),       φ₁(z) = (1 − e^{−z}) / z
    p_r(T) = p_r + ṗ_r T φ₁(z) + (u/K) T² φ₂(z),  φ₂(z) = (z − 1 + e^{−z}) / z²

This matters: at 1 kHz the impact crosses the Gaussian window of ρ within one or two samples, and
an Euler step moves the nonlinear controller's overshoot by tens of percent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from nldamp._jit import jit
from nldamp._validate import axis_vector
from nldamp.control.damping import NonlinearDamping, rho_axis, rho_predicted_axis
from nldamp.errors import ConfigError
from nldamp.model.base import Mat, Vec

_SERIES_BELOW = 1e-3  # below this z the series of φ₁, φ₂ is exact to rounding


@jit
def exact_step(p: float, v: float, u: float, c: float, ka: float, T: float) -> tuple[float, float]:
    """(p, ṗ) after time T [s] of K p̈ + c ṗ = u with constant u, c ≥ 0 and K > 0."""
    z = c * T / ka
    if z < _SERIES_BELOW:
        phi1 = 1.0 - z / 2 + z * z / 6 - z**3 / 24
        phi2 = 0.5 - z / 6 + z * z / 24 - z**3 / 120
    else:
        em1 = math.expm1(-z)
        phi1 = -em1 / z
        phi2 = (z + em1) / (z * z)
    b = u / ka
    return p + v * T * phi1 + b * T * T * phi2, v * (1.0 - z * phi1) + b * T * phi1  # e^{−z} = 1 − z φ₁


@jit
def _step_kernel(p: Vec, v: Vec, f_ref: Vec, f_meas: Vec, f_rate: Vec, gains: Mat, predictive: bool,
                 T: float) -> Mat:
    """Rows of the result: p̈_r, ρ, p_r and ṗ_r at the next sample; ``gains`` rows: K_Ap, K_Vp, α, σ, h.
    ``predictive``: ρ of the improved law (on F_s + h Ḟ_s), else the paper's."""
    out = np.empty((4, p.shape[0]))
    for i in range(p.shape[0]):
        ka, kv, alpha, sigma = gains[0, i], gains[1, i], gains[2, i], gains[3, i]
        if predictive:
            rho = rho_predicted_axis(f_ref[i], f_meas[i], f_rate[i], alpha, sigma, gains[4, i])
        else:
            rho = rho_axis(f_ref[i], f_meas[i], alpha, sigma)
        c = kv + rho
        u = f_ref[i] - f_meas[i]
        out[0, i] = (u - c * v[i]) / ka
        out[1, i] = rho
        out[2, i], out[3, i] = exact_step(p[i], v[i], u, c, ka, T)
    return out


@dataclass(frozen=True)
class ForceLaw:
    """Gains of eq. 12, per task axis (x, y, φ).

    ka: K_Ap [kg, or kg m² on φ] > 0 — the virtual mass of the reference.
    kv: K_Vp [N s/m, or N m s/rad] ≥ 0 — the linear damping.
    damping: the nonlinear ρ (eqs. 14/15, or the improved law when it has a horizon);
    ``NonlinearDamping.off()`` for the linear eq. 11.
    """

    ka: Vec
    kv: Vec
    damping: NonlinearDamping = field(default_factory=NonlinearDamping.off)
    _packed: Mat = field(init=False, repr=False, compare=False)

    @classmethod
    def make(cls, ka: ArrayLike, kv: ArrayLike, alpha: ArrayLike = 0.0, sigma: ArrayLike = 1.0,
             n: int = 3, horizon: ArrayLike | None = None) -> ForceLaw:
        return cls(axis_vector("ka", ka, n, low=0.0, strict=True), axis_vector("kv", kv, n, low=0.0),
                   NonlinearDamping.make(alpha, sigma, n, horizon))

    def __post_init__(self) -> None:
        if not (self.ka.shape == self.kv.shape == self.damping.alpha.shape):
            raise ConfigError(f"ka, kv and the damping need one value per axis, got "
                              f"{self.ka.shape}, {self.kv.shape}, {self.damping.alpha.shape}")
        d = self.damping
        if d.horizon is not None and d.horizon.shape != self.ka.shape:
            raise ConfigError(f"the horizon needs one value per axis, got {d.horizon.shape}")
        h = np.zeros_like(self.ka) if d.horizon is None else d.horizon
        packed = np.array([self.ka, self.kv, d.alpha, d.sigma, h])
        packed.setflags(write=False)
        object.__setattr__(self, "_packed", packed)

    @property
    def n_axes(self) -> int:
        return int(self.ka.shape[0])

    @property
    def is_linear(self) -> bool:
        return not np.any(self.damping.alpha > 0.0)


@dataclass(frozen=True, slots=True)
class ForceLoopStep:
    """One period of eq. 12: the reference to track now and the state at the next sample."""

    p_r: Vec       #: reference pose now [m, m, rad]
    v_r: Vec       #: its rate now
    a_r: Vec       #: p̈_r now, = (F_r − F_s − (K_Vp + ρ) ṗ_r) / K_Ap
    rho: Vec       #: ρ now
    p_next: Vec    #: p_r at the next sample
    v_next: Vec    #: ṗ_r at the next sample


def force_loop_step(law: ForceLaw, p_r: Vec, v_r: Vec, f_ref: Vec, f_meas: Vec, T: float,
                    f_rate: Vec | None = None) -> ForceLoopStep:
    """Sample eq. 12 at the start of a period of T [s] and advance it exactly to the period's end.
    ``f_rate`` (Ḟ_s) is needed by the improved law only."""
    predictive = law.damping.predictive
    if predictive and f_rate is None:
        raise ConfigError("the improved law damps on the predicted force: give Ḟ_s (f_rate)")
    rate = f_meas if f_rate is None else f_rate  # unread by the paper's law
    a_r, rho, p_next, v_next = _step_kernel(p_r, v_r, f_ref, f_meas, rate, law._packed, predictive, T)
    return ForceLoopStep(p_r, v_r, a_r, rho, p_next, v_next)
