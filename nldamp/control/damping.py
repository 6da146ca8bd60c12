"""The nonlinear damping ρ of eqs. 13–15, a Gaussian bump centred on the reference force, and ours.

The paper's ρ is nearly off when the tool first touches (400·e^{−1/(2·0.3²)} ≈ 1.5 of α = 400 in its
study): the impact passes through at the low linear damping. The improved law (``horizon`` set)
evaluates the bump at the force predicted ``h`` seconds ahead, F̂ = F_s + h Ḟ_s, and keeps the full
α once F̂ reaches the reference: damping arrives with the impact instead of after it. Both stay in
[0, α], which is all the stability argument needs (docs/stability.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from nldamp._jit import jit
from nldamp._validate import axis_vector
from nldamp.errors import ConfigError
from nldamp.model.base import Vec


@dataclass(frozen=True)
class NonlinearDamping:
    """Per-axis parameters of ρ.

    alpha: damping added when F_s = F_r [N s/m, or N m s/rad on a rotational axis], ≥ 0.
    sigma: width of the bump, > 0 — relative to |F_r| where F_r ≠ 0 (eq. 14), absolute [N or N m]
    where F_r = 0 (eq. 15).

    horizon: prediction horizon h [s] ≥ 0 of the improved law (:func:`rho_predicted_axis`); None for
    the paper's law.
    """

    alpha: Vec
    sigma: Vec
    horizon: Vec | None = None

    @classmethod
    def make(cls, alpha: ArrayLike, sigma: ArrayLike, n: int = 3,
             horizon: ArrayLike | None = None) -> NonlinearDamping:
        return cls(axis_vector("alpha", alpha, n, low=0.0), axis_vector("sigma", sigma, n, low=0.0, strict=True),
                   None if horizon is None else axis_vector("horizon", horizon, n, low=0.0))

    @property
    def predictive(self) -> bool:
        """The improved law (damping on the predicted force), not the paper's."""
        return self.horizon is not None

    @classmethod
    def off(cls, n: int = 3) -> NonlinearDamping:
        """ρ ≡ 0: the purely linear controller of eq. 11."""
        return cls.make(0.0, 1.0, n)

    def rho(self, f_ref: Vec, f_meas: Vec, f_rate: Vec | None = None) -> Vec:
        """ρ_i(F_ri, F_si) of eq. 14, or eq. 15 on axes where F_ri = 0; for the improved law
        ρ̃_i(F_ri, F_si, Ḟ_si) (``f_rate`` required)."""
        f_ref, f_meas = np.asarray(f_ref, dtype=float), np.asarray(f_meas, dtype=float)
        if self.horizon is None:
            return np.asarray(rho(f_ref, f_meas, self.alpha, self.sigma))
        if f_rate is None:
            raise ConfigError("the improved law damps on the predicted force: give Ḟ_s (f_rate)")
        return np.array([rho_predicted_axis(f_ref[i], f_meas[i], float(f_rate[i]), self.alpha[i], self.sigma[i],
                                            self.horizon[i]) for i in range(f_ref.shape[0])])


#: |F_r| at or below this [N, N m] counts as zero (eq. 15): 20·cos(π/2) is 1.2e-15, not a reference
ZERO_REFERENCE = 1e-9


@jit
def rho_axis(f_ref: float, f_meas: float, alpha: float, sigma: float) -> float:
    """ρ_i = α_i exp(−(F_si − F_ri)² / (2 (σ_i F_ri)²)) (eq. 14), or α_i exp(−F_si² / (2 σ_i²))
    where F_ri = 0 (eq. 15)."""
    width = sigma if abs(f_ref) <= ZERO_REFERENCE else sigma * f_ref
    dev = (f_meas - f_ref) / width  # f_meas / σ where F_ri = 0
    return alpha * math.exp(-0.5 * dev * dev)


@jit
def rho_predicted_axis(f_ref: float, f_meas: float, f_rate: float, alpha: float, sigma: float,
                       horizon: float) -> float:
    """ρ̃_i of the improved law: eq. 14 (or 15) at the predicted force F̂_i = F_si + h_i Ḟ_si, and the
    full α_i once F̂_i is at or past a non-zero reference (one-sided: the bump never falls off while
    the force is still rising through F_ri)."""
    f_hat = f_meas + horizon * f_rate
    if abs(f_ref) > ZERO_REFERENCE and (f_hat - f_ref) * f_ref >= 0.0:
        return alpha
    return rho_axis(f_ref, f_hat, alpha, sigma)


@jit
def rho(f_ref: Vec, f_meas: Vec, alpha: Vec, sigma: Vec) -> Vec:
    """ρ of eqs. 13–15 on every axis; see :func:`rho_axis`."""
    out = np.empty(f_ref.shape[0])
    for i in range(out.shape[0]):
        out[i] = rho_axis(f_ref[i], f_meas[i], alpha[i], sigma[i])
    return out
