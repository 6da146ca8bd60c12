"""Transient metrics of a force response, on the normal force F_n = n·F_xy against |F_r|.

Definitions (sampled at every plant step, t[0] = 0):
- contact_time_s: first instant F_n > 0.
- rise_time_s: from the first sample with F_n ≥ 10 % of |F_r| to the first with F_n ≥ 90 %.
- overshoot_pct: 100·(max F_n − |F_r|)/|F_r|, at least 0.   peak_force_n: max F_n.
- settling_time_s: the instant after which F_n stays within ±2 % of |F_r| — the sample after
  the last one outside the band; None if the response ends outside it.
- contact_losses: transitions from touching (F_n > 0) to not touching after the first contact.
- final_force_n, final_torque_nm: F_n and τ_z at the last sample.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from nldamp._validate import positive
from nldamp.errors import ConfigError
from nldamp.model.base import Vec

SETTLING_BAND = 0.02
METRIC_NAMES = ("contact_time_s", "rise_time_s", "overshoot_pct", "peak_force_n", "settling_time_s",
                "contact_losses", "final_force_n", "final_torque_nm")


@dataclass(frozen=True)
class ForceMetrics:
    contact_time_s: float | None
    rise_time_s: float | None
    overshoot_pct: float
    peak_force_n: float
    settling_time_s: float | None
    contact_losses: int
    final_force_n: float
    final_torque_nm: float

    def to_dict(self) -> dict[str, float | int | None]:
        return asdict(self)


def _first(mask: np.ndarray) -> int | None:
    idx = int(np.argmax(mask))
    return idx if mask[idx] else None


def force_metrics(t: Vec, f_n: Vec, f_ref: float, tau_z: Vec, band: float = SETTLING_BAND) -> ForceMetrics:
    """Metrics of the sampled normal force ``f_n`` [N] at times ``t`` [s] for a reference |F_r| [N]."""
    t, f_n, tau_z = (np.asarray(a, dtype=float) for a in (t, f_n, tau_z))
    if not (t.ndim == 1 and t.shape == f_n.shape == tau_z.shape and t.size > 0):
        raise ConfigError("t, f_n and tau_z must be 1-D of one length, got "
                          f"{t.shape}, {f_n.shape}, {tau_z.shape}")
    ref = positive("|F_r|", abs(f_ref))
    touching = f_n > 0.0
    i_contact = _first(touching)
    i10, i90 = _first(f_n >= 0.1 * ref), _first(f_n >= 0.9 * ref)
    outside = np.abs(f_n - ref) > band * ref
    if outside[-1]:
        settling = None
    else:
        last_out = _first(outside[::-1])
        settling = float(t[0] if last_out is None else t[t.size - last_out])
    losses = 0
    if i_contact is not None:
        tc = touching[i_contact:]
        losses = int(np.count_nonzero(tc[:-1] & ~tc[1:]))
    peak = float(np.max(f_n))
    return ForceMetrics(
        contact_time_s=None if i_contact is None else float(t[i_contact]),
        rise_time_s=None if i10 is None or i90 is None else float(t[i90] - t[i10]),
        overshoot_pct=max(0.0, 100.0 * (peak - ref) / ref),
        peak_force_n=peak,
        settling_time_s=settling,
        contact_losses=losses,
        final_force_n=float(f_n[-1]),
        final_torque_nm=float(tau_z[-1]),
    )


class StreamingMetrics:
    """:func:`force_metrics` of samples that come one at a time, in constant memory (a service runs for
    months: no trace is kept). :meth:`result` gives what ``force_metrics`` gives on every sample added,
    with the times shifted by ``t0``."""

    def __init__(self, f_ref: float, band: float = SETTLING_BAND) -> None:
        self.ref = positive("|F_r|", abs(f_ref))
        self.band = band
        self.n = 0
        self._t_contact = self._t10 = self._t90 = math.nan
        self._settled = math.nan  #: the time of the sample after the last one outside the band (or of the first)
        self._outside = False  #: the latest sample is outside the band
        self._touching = False
        self._losses = 0
        self._peak = -math.inf
        self._f = self._tau = math.nan

    def add(self, t: float, f_n: float, tau_z: float) -> None:
        """One sample, in time order: the normal force [N] and τ_z [N m] at time t [s]."""
        ref = self.ref
        if self.n == 0:
            self._settled = t
        self.n += 1
        touching = f_n > 0.0
        if touching and math.isnan(self._t_contact):
            self._t_contact = t
        elif self._touching and not touching:
            self._losses += 1
        self._touching = touching
        if f_n >= 0.1 * ref and math.isnan(self._t10):
            self._t10 = t
        if f_n >= 0.9 * ref and math.isnan(self._t90):
            self._t90 = t
        outside = abs(f_n - ref) > self.band * ref
        if self._outside and not outside:
            self._settled = t
        self._outside = outside
        self._peak = max(self._peak, f_n)
        self._f, self._tau = f_n, tau_z

    def result(self, t0: float = 0.0) -> ForceMetrics:
        """The metrics so far, times from ``t0`` [s]; ConfigError before the first sample."""
        if self.n == 0:
            raise ConfigError("no sample yet: no metrics")

        def at(t: float) -> float | None:
            return None if math.isnan(t) else t - t0

        t10, t90 = at(self._t10), at(self._t90)
        return ForceMetrics(
            contact_time_s=at(self._t_contact),
            rise_time_s=None if t10 is None or t90 is None else t90 - t10,
            overshoot_pct=max(0.0, 100.0 * (self._peak - self.ref) / self.ref),
            peak_force_n=self._peak,
            settling_time_s=None if self._outside else self._settled - t0,
            contact_losses=self._losses,
            final_force_n=self._f,
            final_torque_nm=self._tau,
        )
