"""Filters of the task wrench: the Kalman filter with its outlier gate, a first-order low-pass baseline and
a pass-through; one step per control period, pure computation."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from filterpy.common import Q_continuous_white_noise  # type: ignore[import-untyped]
from numpy.typing import ArrayLike, NDArray
from scipy.linalg import solve_discrete_are, solve_discrete_lyapunov
from scipy.special import ndtri

from nldamp._jit import jit
from nldamp._validate import axis_vector, positive
from nldamp.errors import ConfigError
from nldamp.model.base import Mat, Vec

#: Example per-axis noise std of a small 6-axis sensor sampled at 1 kHz, of the order given for
#: the ATI Mini45 (≈ 0.06 N force, ≈ 0.0013 N m torque). An example only: use your sensor's sheet.
EXAMPLE_NOISE_STD_TASK = (0.06, 0.06, 0.0013)
#: the default spectral density of the force's second derivative: noise gain ≈ 0.74 at 1 kHz,
#: passes impacts, stops spikes
DEFAULT_ACCEL_PSD = (1.0e6, 1.0e6, 1.0e3)


@dataclass(frozen=True, slots=True)
class FilterStep:
    """What one filter step returns.

    value, rate: the estimate and its time derivative per axis [N or N m, per second];
    accepted: every axis's measurement was used (passed the gate, or re-initialised the axis);
    d2: the innovation's squared Mahalanobis distance per axis (NaN for a non-finite sample or
    when the filter has no gate); reinit: some axis was re-initialised on this measurement.
    """

    value: Vec
    rate: Vec
    accepted: bool
    d2: Vec
    reinit: bool


class TaskFilter(Protocol):
    """The step interface both filters offer; one call per control period."""

    @property
    def dim(self) -> int: ...

    def step(self, z: Vec) -> FilterStep: ...

    def reset(self) -> None: ...


def _check_z(z: ArrayLike, n: int) -> Vec:
    arr = np.asarray(z, dtype=float)
    if arr.shape != (n,):
        raise ConfigError(f"filter measurement must have {n} values, got shape {arr.shape}")
    return arr


@dataclass(frozen=True, eq=False)
class KalmanParams:
    """Parameters of :class:`WrenchKalman`, in physical units.

    period: T [s]. noise_std: measurement noise std per axis [N or N m], as on a data sheet at the
    sampling rate (its length sets the number of axes); see :data:`EXAMPLE_NOISE_STD_TASK` and
    :func:`~nldamp.ft.frames.propagate_noise_std`. accel_psd: spectral density q of the force's second derivative,
    modelled as white noise [N²/s³ or (N m)²/s³] per axis (larger: faster tracking, more noise;
    the behaviour depends on q T³/σ², so keep q ∝ σ² across axes; :meth:`noise_gain` gives the
    resulting steady-state noise reduction);
    gate_probability: the χ²(1) quantile of the per-axis gate (0.999 → d² ≤ 10.83; 1.0 disables
    the gate). max_rejects: after this many consecutive rejections of an axis the next measurement
    re-initialises that axis (an impact is not locked out); each rejection holds the estimate
    for a period, so this is also the delay at an impact: on the paper's study 3 gives a peak
    error of ≈ 21 N, 1 gives ≈ 7 N, both rejecting single-sample spikes (bench/kalman.py).
    initial_rate_std: std of the rate at (re-)initialisation from a single sample [N/s or N m/s].
    """

    period: float
    noise_std: ArrayLike = EXAMPLE_NOISE_STD_TASK
    accel_psd: ArrayLike = DEFAULT_ACCEL_PSD
    gate_probability: float = 0.999
    max_rejects: int = 1
    initial_rate_std: ArrayLike = 1.0e3

    def __post_init__(self) -> None:
        positive("period", self.period)
        try:
            n = int(np.asarray(self.noise_std, dtype=float).size)
        except (TypeError, ValueError):
            raise ConfigError(f"noise_std must be numbers [N or N m], got {self.noise_std!r}") from None
        if n < 1:
            raise ConfigError("noise_std must give at least one axis, got none")
        for name in ("noise_std", "accel_psd", "initial_rate_std"):
            object.__setattr__(self, name, axis_vector(name, getattr(self, name), n, low=0.0, strict=True))
        p = float(self.gate_probability)
        if not (0.0 < p <= 1.0):
            raise ConfigError(f"gate_probability must be in (0, 1], got {self.gate_probability!r}")
        if isinstance(self.max_rejects, bool) or not isinstance(self.max_rejects, int | np.integer) \
                or self.max_rejects < 0:
            raise ConfigError(f"max_rejects must be an integer ≥ 0, got {self.max_rejects!r}")

    @property
    def dim(self) -> int:
        return int(np.asarray(self.noise_std).shape[0])

    @property
    def gate(self) -> float:
        """The d² threshold: the χ²(1) quantile at gate_probability (10.83 at 0.999)."""
        p = float(self.gate_probability)
        return math.inf if p >= 1.0 else float(ndtri(0.5 + 0.5 * p)) ** 2

    def model(self, axis: int) -> tuple[Mat, Mat, float]:
        """(F, Q, r) of one axis: state (f, ḟ), f̈ white with density q.

        F = [[1, T], [0, 1]], Q = q [[T³/3, T²/2], [T²/2, T]], r = σ².
        """
        T = self.period
        q = float(np.asarray(self.accel_psd)[axis])
        F = np.array([[1.0, T], [0.0, 1.0]])
        Q = np.asarray(Q_continuous_white_noise(dim=2, dt=T, spectral_density=q), dtype=float)
        return F, Q, float(np.asarray(self.noise_std)[axis]) ** 2

    def noise_gain(self) -> Vec:
        """Steady-state output std / input std per axis for white measurement noise (no gate).

        From the steady-state gain K (discrete Riccati equation) and the covariance of the
        closed loop x⁺ = (I − K H) F x + K z under z = white noise (Lyapunov equation).
        """
        out = np.empty(self.dim)
        H = np.array([[1.0, 0.0]])
        for i in range(self.dim):
            F, Q, r = self.model(i)
            P = solve_discrete_are(F.T, H.T, Q, np.array([[r]]))   # prior covariance
            K = P @ H.T / (H @ P @ H.T + r)
            A = (np.eye(2) - K @ H) @ F
            S = solve_discrete_lyapunov(A, K @ K.T)               # per unit input variance
            out[i] = math.sqrt(float(S[0, 0]))
        return out


class WrenchKalman:
    """Kalman filter of a task wrench: per axis a force and its rate, f̈ white noise.

    The model is filterpy's: per axis F = [[1, T], [0, 1]], Q from ``Q_continuous_white_noise``
    (:meth:`KalmanParams.model`), H = [1, 0], R = σ². The axes are independent and stacked in one
    state x = (f_1..f_n, ḟ_1..ḟ_n); each period runs filterpy's ``predict`` then ``update`` (Joseph
    form), transcribed for this block-diagonal model into one compiled call
    (:func:`_kalman_step`, checked against filterpy step by step in the tests): 1 µs instead of
    the ≈ 40 µs of the generic functions, which would take a fifth of the cycle budget.

    Gate: the innovation y_i = z_i − f_i of each axis is compared with its variance
    S_i = P_ii + σ_i²; if d²_i = y_i²/S_i exceeds the χ²(1) threshold the axis is not updated
    (predict only) and the step reports accepted=False. After ``max_rejects`` consecutive
    rejections of an axis, its next measurement re-initialises it — force and rate from a
    least-squares line through the rejected run and that measurement (so the rate of a ramp is not
    lost), with the matching covariance — and is accepted. A change that persists (an impact)
    is thus followed after max_rejects periods; a single spike is ignored.

    Non-finite input (NaN/Inf on any axis) is never used: the step predicts only and reports
    accepted=False, d2 = NaN; such samples are counted in :attr:`nonfinite` and do not count
    towards re-initialisation (nothing may be re-initialised on a NaN). Until the first finite
    sample initialises the filter, value and rate are NaN: there is no estimate, and the
    output must not be read as zero force (docs/architecture.md, the fault table).

    Counters: :attr:`rejections` and :attr:`reinits` per axis, :attr:`nonfinite` samples.
    """

    def __init__(self, params: KalmanParams) -> None:
        self.params = params
        self._n = params.dim
        self._q = np.array(params.accel_psd, dtype=float)
        self._r = np.asarray(params.noise_std, dtype=float) ** 2
        self._gate = params.gate
        #: what _kalman_cycle takes besides the state: (T, q, r, gate)
        self.kernel_constants = (float(params.period), self._q, self._r, self._gate)
        self.reset()

    @property
    def dim(self) -> int:
        return self._n

    def reset(self) -> None:
        """Forget the estimate and the counters; the next finite sample initialises the filter."""
        n = self._n
        self._x = np.full(2 * n, np.nan)
        self._P = np.eye(2 * n)
        self._initialised = False
        self._k = 0                                   # sample index, for the re-init line fit
        self._run = np.zeros(n, dtype=np.int64)       # consecutive rejections per axis
        self._run_z = np.empty((max(self.params.max_rejects, 1), n))
        self._run_k = np.empty((max(self.params.max_rejects, 1), n), dtype=np.int64)
        self.rejections = np.zeros(n, dtype=np.int64)
        self.reinits = np.zeros(n, dtype=np.int64)
        self.nonfinite = 0

    @property
    def state(self) -> tuple[Vec, Mat]:
        """(x, P): copies of the stacked state (f, ḟ) and its covariance."""
        return self._x.copy(), self._P.copy()

    def _init_axis(self, i: int, z: float, run: int) -> None:
        """Set axis i from the last ``run`` rejected samples and z (a line fit), or z alone."""
        n, T = self._n, self.params.period
        if run >= 1:
            ts = np.append(self._run_k[:run, i] - self._k, 0).astype(float) * T
            zs = np.append(self._run_z[:run, i], z)
            A = np.column_stack([np.ones(ts.shape[0]), ts])
            AtA_inv = np.linalg.inv(A.T @ A)
            coef = AtA_inv @ (A.T @ zs)
            cov = self._r[i] * AtA_inv
            f, fd = float(coef[0]), float(coef[1])
        else:
            f, fd = z, 0.0
            cov = np.diag([self._r[i], float(np.asarray(self.params.initial_rate_std)[i]) ** 2])
        P = self._P
        for j in (i, n + i):
            P[j, :] = 0.0
            P[:, j] = 0.0
        P[i, i], P[i, n + i], P[n + i, i], P[n + i, n + i] = cov[0, 0], cov[0, 1], cov[1, 0], cov[1, 1]
        self._x[i], self._x[n + i] = f, fd

    def step(self, z: ArrayLike) -> FilterStep:
        """One period: predict, gate each axis, update with the accepted axes."""
        n = self._n
        zv = _check_z(z, n)
        if not self._initialised:
            if not np.isfinite(zv).all():
                self.nonfinite += 1
                nan = np.full(n, np.nan)
                return FilterStep(nan, nan.copy(), False, nan.copy(), False)
            self._x = np.zeros(2 * n)
            self._P = np.zeros((2 * n, 2 * n))
            for i in range(n):
                self._init_axis(i, float(zv[i]), 0)
            self._initialised = True
            self._k += 1
            return FilterStep(self._x[:n].copy(), self._x[n:].copy(), True, np.zeros(n), False)

        # predict, gate and update in one compiled call with its results in new arrays (no Python temporaries)
        return self.finish(zv, *_kalman_cycle(*self.begin(), zv, self.kernel_constants))

    @property
    def initialised(self) -> bool:
        """A finite sample has initialised the estimate: a step is :meth:`begin`, the kernel, :meth:`finish`."""
        return self._initialised

    def begin(self) -> tuple[Vec, Mat, NDArray[np.int64]]:
        """Start a step of an initialised filter: the arrays :func:`_kalman_cycle` updates in place (x, P, the
        rejection runs); its constants are :attr:`kernel_constants`. Then :meth:`finish` with its results."""
        self.advanced()
        return self.arrays()

    def arrays(self) -> tuple[Vec, Mat, NDArray[np.int64]]:
        """The state a compiled step outside the filter updates in place (x, P, the rejection runs), for a step in
        which every axis is accepted (the loop's usual cycle, nldamp/runtime/cycle.py); then :meth:`advanced`."""
        return self._x, self._P, self._run

    def advanced(self) -> None:
        """Count a step done outside the filter on :meth:`arrays` (what :meth:`begin` counts)."""
        self._k += 1

    def finish(self, zv: Vec, value: Vec, rate: Vec, d2: Vec, ok: NDArray[np.bool_], accepted: bool,
               finite: bool) -> FilterStep:
        """The step's result from :func:`_kalman_cycle`'s (for the measurement zv): the counters, and the rejected
        axes' runs and re-initialisations."""
        n = self._n
        if not finite:
            self.nonfinite += 1
            return FilterStep(value, rate, False, d2, False)
        if accepted:
            return FilterStep(value, rate, True, d2, False)
        reinit = False
        # some axis was rejected (rare: a spike, or an impact)
        for a in np.flatnonzero(~ok).tolist():
            run = int(self._run[a])
            if run >= self.params.max_rejects:
                # the change persisted: follow it rather than lock it out (an impact)
                self._init_axis(a, float(zv[a]), run)
                self.reinits[a] += 1
                self._run[a] = 0
                ok[a] = reinit = True
            else:
                self._run_z[run, a] = zv[a]
                self._run_k[run, a] = self._k
                self._run[a] = run + 1
                self.rejections[a] += 1
        return FilterStep(self._x[:n].copy(), self._x[n:].copy(), bool(ok.all()), d2, reinit)


@jit
def _kalman_cycle(x: Vec, P: Mat, run: NDArray[np.int64], z: Vec,
                  constants: tuple[float, Vec, Vec, float]) -> tuple[Vec, Vec, Vec, NDArray[np.bool_], bool, bool]:
    """:func:`_kalman_step` into new arrays, the rejection runs of the accepted axes cleared: (value, rate, d2,
    ok, every axis accepted, z finite) — the filter's whole step unless an axis was rejected."""
    T, q, r, gate = constants
    n = z.shape[0]
    d2, ok = np.empty(n), np.empty(n, dtype=np.bool_)
    finite = _kalman_step(x, P, z, T, q, r, gate, d2, ok)
    accepted = finite
    if finite:
        for i in range(n):
            if ok[i]:
                run[i] = 0
            else:
                accepted = False
    return x[:n].copy(), x[n:].copy(), d2, ok, accepted, finite


@jit
def _kalman_step(x: Vec, P: Mat, z: Vec, T: float, q: Vec, r: Vec, gate: float, d2: Vec, ok: NDArray[np.bool_]) -> bool:
    """filterpy's ``predict(x, P, F, Q)`` then ``update(x, P, z, R, H)`` (Joseph form), per axis
    and only for the axes that pass the gate, written out for the block-diagonal model of
    :class:`WrenchKalman` (axis i: state rows i and n+i). Returns whether z was finite; if not,
    it predicts only. Same numbers as filterpy to rounding (tests/unit/test_kalman_filterpy.py),
    in 1 µs instead of 40: the loop's budget at 1 kHz is 200 µs for everything."""
    n = z.shape[0]
    finite = True
    for i in range(n):
        if not math.isfinite(z[i]):
            finite = False
    for i in range(n):
        j = n + i
        x[i] += T * x[j]                                   # x = F x
        a = P[i, i] + 2.0 * T * P[i, j] + T * T * P[j, j] + q[i] * T**3 / 3.0   # P = F P Fᵀ + Q
        b = P[i, j] + T * P[j, j] + q[i] * T * T / 2.0
        c = P[j, j] + q[i] * T
        if finite:
            y = z[i] - x[i]
            S = a + r[i]
            d2[i] = y * y / S
            ok[i] = d2[i] <= gate
        else:
            d2[i] = math.nan
            ok[i] = False
        if ok[i]:
            k0, k1 = a / S, b / S
            x[i] += k0 * y
            x[j] += k1 * y
            a, b, c = ((1.0 - k0) ** 2 * a + k0 * k0 * r[i], (1.0 - k0) * (b - k1 * a) + k0 * k1 * r[i],
                       c - 2.0 * k1 * b + k1 * k1 * a + k1 * k1 * r[i])
        P[i, i], P[i, j], P[j, i], P[j, j] = a, b, b, c
    return finite


@dataclass(frozen=True)
class LowPassParams:
    """First-order low-pass y' = (u − y)/τ: time constant tau [s], sampling period [s], axes."""

    tau: float
    period: float
    dim: int = 3

    def __post_init__(self) -> None:
        positive("tau", self.tau)
        positive("period", self.period)
        if isinstance(self.dim, bool) or not isinstance(self.dim, int) or self.dim < 1:
            raise ConfigError(f"dim must be an integer ≥ 1, got {self.dim!r}")

    @property
    def alpha(self) -> float:
        """α = 1 − e^{−T/τ}: the exact discretisation for an input held over each period."""
        return -math.expm1(-self.period / self.tau)

    def noise_gain(self) -> float:
        """Output std / input std for white input noise: √(α / (2 − α))."""
        a = self.alpha
        return math.sqrt(a / (2.0 - a))

    @classmethod
    def for_noise_gain(cls, gain: float, period: float, dim: int = 3) -> LowPassParams:
        """The τ whose :meth:`noise_gain` is ``gain`` (0 < gain < 1)."""
        if not (0.0 < gain < 1.0):
            raise ConfigError(f"noise gain must be in (0, 1), got {gain!r}")
        a = 2.0 * gain**2 / (1.0 + gain**2)
        return cls(-period / math.log1p(-a), period, dim)


class LowPass:
    """The baseline: y_k = y_{k−1} + α (u_k − y_{k−1}), the first sample initialises y.

    rate = (u_k − y_k)/τ, the output's derivative. No gate: every finite sample is accepted;
    a non-finite one is not used (y held, accepted=False), and before the first finite sample the
    output is NaN, as for :class:`WrenchKalman`.
    """

    def __init__(self, params: LowPassParams) -> None:
        self.params = params
        self._alpha = params.alpha
        self.reset()

    @property
    def dim(self) -> int:
        return self.params.dim

    def reset(self) -> None:
        self._y = np.full(self.params.dim, np.nan)
        self._rate = np.full(self.params.dim, np.nan)
        self._initialised = False
        self.nonfinite = 0

    def step(self, z: ArrayLike) -> FilterStep:
        zv = _check_z(z, self.params.dim)
        nan = np.full(self.params.dim, np.nan)
        if not np.isfinite(zv).all():
            self.nonfinite += 1
            return FilterStep(self._y.copy(), self._rate.copy(), False, nan, False)
        if not self._initialised:
            self._y = zv.copy()
            self._initialised = True
        else:
            self._y = self._y + self._alpha * (zv - self._y)
        self._rate = (zv - self._y) / self.params.tau
        return FilterStep(self._y.copy(), self._rate.copy(), True, nan, False)


#: the pass-through's covariance and rejection runs: none (PassThrough.arrays)
_NO_P, _NO_RUN = np.zeros((0, 0)), np.zeros(0, dtype=np.int64)


class PassThrough:
    """No filtering: value = the measurement (for ideal-sensor runs that must match the plain
    simulator sample for sample). rate: the backward difference if ``period`` [s] is given, else
    NaN (unknown, not zero). A non-finite sample is not used (value held, accepted=False), and
    before the first finite one the value is NaN, as for the other filters."""

    def __init__(self, dim: int, period: float | None = None) -> None:
        if isinstance(dim, bool) or not isinstance(dim, int) or dim < 1:
            raise ConfigError(f"dim must be an integer ≥ 1, got {dim!r}")
        self._dim = dim
        self._period = None if period is None else positive("period", period)
        self.reset()

    @property
    def dim(self) -> int:
        return self._dim

    def reset(self) -> None:
        self._x = np.full(2 * self._dim, np.nan)  #: (value, rate), updated in place
        self.nonfinite = 0

    @property
    def period(self) -> float | None:
        return self._period

    def arrays(self) -> tuple[Vec, Mat, NDArray[np.int64]]:
        """As :meth:`WrenchKalman.arrays`: the state (value, rate) a compiled step outside the filter updates in
        place (the loop's usual cycle, nldamp/runtime/cycle.py), and no covariance, no rejection runs."""
        return self._x, _NO_P, _NO_RUN

    def advanced(self) -> None:
        """As :meth:`WrenchKalman.advanced`: nothing to count."""

    def step(self, z: ArrayLike) -> FilterStep:
        n = self._dim
        zv = _check_z(z, n)
        nan = np.full(n, np.nan)
        y, rate = self._x[:n], self._x[n:]
        if not np.isfinite(zv).all():
            self.nonfinite += 1
            return FilterStep(y.copy(), rate.copy(), False, nan, False)
        if self._period is not None:
            rate[:] = (zv - y) / self._period      # NaN after the first sample only
        y[:] = zv
        return FilterStep(zv.copy(), rate.copy(), True, nan, False)
