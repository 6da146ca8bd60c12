"""The complete force controller: eq. 12 → eq. 9 → eqs. 7 and 5, one call per control period.

The same object runs in unit tests, in the simulator and on a robot: it sees only joint state,
the measured wrench and the force reference, and returns joint torques.

Within a period the order is: sample q, q̇, F_s → ρ, p̈_r from the force-loop state (p_r, ṗ_r)
at the period's start → a (eq. 9) → τ (eqs. 7, 5), held for the period → advance (p_r, ṗ_r)
exactly to the next sample (see :mod:`nldamp.control.force_loop`). Eq. 9 and eqs. 7, 5 run as
one compiled call (:func:`~nldamp.control.computed_torque.inner_loops`), the same math as
:func:`~nldamp.control.position.task_accel` and :func:`~nldamp.control.computed_torque.computed_torque`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nldamp._jit import jit
from nldamp._validate import positive
from nldamp.control.computed_torque import SingularityRobustInverse, inner_loops
from nldamp.control.force_loop import ForceLaw, _step_kernel
from nldamp.control.position import PositionGains
from nldamp.errors import ConfigError
from nldamp.model.base import ArmModel, DynamicsTerms, Mat, Vec

#: The paper's three controllers (Section IV.A): K_Ap = I; K_Vp = 150 I or 20 I; α = 400, σ = 0.3;
#: and ours with the same gains (``nldamp tune`` finds better ones for a task).
PRESETS: dict[str, ForceLaw] = {
    "high_damping": ForceLaw.make(ka=1.0, kv=150.0),
    "low_damping": ForceLaw.make(ka=1.0, kv=20.0),
    "nonlinear_damping": ForceLaw.make(ka=1.0, kv=20.0, alpha=400.0, sigma=0.3),
    # ours: the paper's gains, damping on the force predicted h = 10 ms ahead (nldamp.control.damping)
    "improved": ForceLaw.make(ka=1.0, kv=20.0, alpha=400.0, sigma=0.3, horizon=0.01),
}


def preset(name: str) -> ForceLaw:
    try:
        return PRESETS[name]
    except KeyError:
        raise ConfigError(f"unknown controller {name!r}; choose one of {', '.join(PRESETS)}") from None


@dataclass(frozen=True, slots=True)
class ControlOutput:
    """What one control period decided, for the actuators and for logging."""

    tau: Vec       #: joint torques [N m] to hold for the period
    p_r: Vec       #: reference pose tracked this period [m, m, rad]
    v_r: Vec       #: its rate
    a_r: Vec       #: its acceleration (feed-forward of eq. 9)
    rho: Vec       #: nonlinear damping ρ per axis
    p_e: Vec       #: measured tool pose
    damped: bool   #: the singularity-robust inverse was active
    alpha: Vec | None = None   #: the joint acceleration α the torque commands (q̈ = α on the model)
    f_rate: Vec | None = None  #: Ḟ_s as the F/T filter estimated it, when the caller had it


class ForceController:
    """Nonlinear-damping force control of an arm (eqs. 5, 7, 9, 12), sampled every ``period`` s.

    Call :meth:`reset` with the current joint state before the first :meth:`step` (bumpless:
    p_r = p_e, ṗ_r = 0); then :meth:`step` once per period.
    """

    def __init__(self, model: ArmModel, law: ForceLaw, inner: PositionGains, period: float,
                 inverse: SingularityRobustInverse | None = None) -> None:
        n = model.task_dim
        if law.n_axes != n or inner.kp.shape[0] != n:
            raise ConfigError(f"gains must have {n} axes (the model's task), got force law "
                              f"{law.n_axes} and position gains {inner.kp.shape[0]}")
        self.model = model
        self.law = law
        self.inner = inner
        self.period = positive("period", period)
        self.inverse = inverse or SingularityRobustInverse()
        self._n = n
        self._p_r: Vec | None = None
        self._v_r = np.zeros(n)
        self._f_prev: Vec | None = None  # F_s of the previous period: Ḟ_s by backward difference
        # what the kernel takes every period, packed once (the law, gains and inverse are frozen): each argument
        # of a compiled call costs its dispatch time. Rows: K_Ap, K_Vp, α, σ, h (the law's), K_p, K_d.
        self._gains = np.vstack([law._packed, self.inner.kp, self.inner.kd])
        self._scalars = np.array([self.period, self.inverse.threshold, self.inverse.lambda_max,
                                  float(law.damping.predictive)])

    @property
    def active(self) -> bool:
        return self._p_r is not None

    def reset(self, q: Vec, qd: Vec) -> None:
        """Bumpless start: the reference starts where the tool is, at rest."""
        self._p_r = np.array(self.model.pose(q), dtype=float)
        self._v_r = np.zeros(self.model.task_dim)
        self._f_prev = None

    @property
    def kernel_constants(self) -> tuple[Mat, Vec]:
        """What :func:`_control_kernel` takes of the frozen law, gains and inverse: (gains, scalars)."""
        return self._gains, self._scalars

    def kernel_state(self) -> tuple[Vec, Vec]:
        """(p_r, ṗ_r): the force loop's state, for a compiled step outside (the loop's usual cycle,
        nldamp/runtime/cycle.py) that advances it in place; then :meth:`advanced`. Only after :meth:`reset`."""
        assert self._p_r is not None
        return self._p_r, self._v_r

    def advanced(self, f_meas: Vec) -> None:
        """A step done outside on :meth:`kernel_state` with the measured wrench ``f_meas``: kept, as :meth:`step`
        keeps it, for the backward difference of F_s (a copy: the caller's array is reused)."""
        self._f_prev = f_meas.copy()

    def step(self, q: Vec, qd: Vec, f_meas: Vec, f_ref: Vec, terms: DynamicsTerms | None = None,
             f_rate: Vec | None = None) -> ControlOutput:
        """One control period from joint state q [rad], q̇ [rad/s], the measured wrench F_s and
        the reference F_r, both (F_x, F_y, τ_z) in the base frame [N, N, N m].

        ``terms``: the model evaluated at (q, q̇) if the caller already has it (saves a call).
        ``f_rate``: the filtered Ḟ_s [N/s, N m/s]; the paper's law does not use it, the improved law
        does — without it (None, or NaN where the filter has no rate, as an ideal sensor's
        pass-through), the backward difference of F_s over the period (0 on the first step).
        It is passed through to the output for logging."""
        if self._p_r is None:
            raise ConfigError("ForceController.step before reset(q, qd): the reference is undefined")
        f_meas, f_ref = _task_array("f_meas", f_meas, self._n), _task_array("f_ref", f_ref, self._n)
        t = terms if terms is not None else self.model.terms(q, qd)
        rate = f_rate
        if self.law.damping.predictive and (rate is None or not np.all(np.isfinite(rate))):
            diff = np.zeros(self._n) if self._f_prev is None else (f_meas - self._f_prev) / self.period
            rate = diff if rate is None else np.where(np.isfinite(rate), rate, diff)
        p_r, v_r = self._p_r, self._v_r
        bad, tau, alpha, damped, fl = _control_kernel(
            p_r, v_r, f_ref, f_meas, f_meas if rate is None else rate, self._gains, self._scalars, t.pose,
            t.jacobian, t.jdot_qdot, t.mass, t.coriolis, t.gravity, np.asarray(qd, dtype=float))
        if bad:  # checked in the kernel (the kernels index without bounds checks: the shapes were checked above)
            name, value = ("f_meas", f_meas) if bad == 1 else ("f_ref", f_ref)
            raise ConfigError(f"{name} must be {self._n} finite values (F_x, F_y, τ_z), got {value!r}")
        self._f_prev = f_meas
        a_r, rho, self._p_r, self._v_r = fl
        return ControlOutput(tau, p_r, v_r, a_r, rho, t.pose, damped, alpha, f_rate)


@jit
def _control_kernel(p_r: Vec, v_r: Vec, f_ref: Vec, f_meas: Vec, f_rate: Vec, gains: Mat, scalars: Vec, pose: Vec,
                    J: Mat, jdqd: Vec, M: Mat, C: Vec, G: Vec, qd: Vec) -> tuple[int, Vec, Vec, bool, Mat]:
    """One period in one compiled call: eq. 12 (:func:`~nldamp.control.force_loop.force_loop_step`'s kernel, rows
    p̈_r, ρ, p_r and ṗ_r at the next sample), then eqs. 9, 7 and 5 (:func:`inner_loops`): (0, τ, α, damped, rows);
    (1 or 2, …) and nothing computed if F_s or F_r is not finite (F·F not finite: an entry is, or it overflows).
    ``gains``: ForceController's rows; ``scalars``: T, the inverse's threshold and λ_max, the law predictive (1)."""
    n = f_meas.shape[0]
    for code, v in ((1, f_meas), (2, f_ref)):
        if not math.isfinite(np.dot(v, v)):
            return code, np.empty(0), np.empty(0), False, np.empty((4, n))
    T, threshold, lambda_max, predictive = scalars[0], scalars[1], scalars[2], scalars[3] != 0.0
    fl = _step_kernel(p_r, v_r, f_ref, f_meas, f_rate, gains[:5], predictive, T)
    tau, alpha, damped = inner_loops((pose, J, jdqd, M, C, G), qd, p_r, v_r, fl[0], gains[5], gains[6], f_meas,
                                     threshold, lambda_max)
    return 0, tau, alpha, damped, fl


def _task_array(name: str, value: Vec, n: int) -> Vec:
    """The kernels index without bounds checks: refuse anything but n floats (their finiteness the kernel checks)."""
    v = np.asarray(value, dtype=float)
    if v.shape != (n,):
        raise ConfigError(f"{name} must be {n} finite values (F_x, F_y, τ_z), got {value!r}")
    return v
