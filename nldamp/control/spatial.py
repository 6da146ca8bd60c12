"""The paper's force controller on any arm in SE(3): eq. 12 → eq. 9 → eqs. 7 and 5 per task axis.

The task has six axes, x, y, z, rx, ry, rz, of a task frame fixed in the base (:class:`TaskFrame`, R_base_task);
each is FORCE (eq. 12 with the nonlinear damping of eqs. 14/15 or the improved law, then eq. 9), POSITION (eq. 9
holds the pose reference) or FREE (not controlled: its row is dropped from the task, as z, rx and ry of a
planar arm). Twists and wrenches are (linear; angular) at the tool point, base axes (:mod:`nldamp.model.spatial`);
T = blockdiag(R_taskᵀ, R_taskᵀ) takes them to task axes.

One period, from the samples q, q̇, F_s (base axes) and F_r (task axes):

1. eq. 12 on every FORCE axis i, in task axes, advanced exactly over the period
   (:func:`~nldamp.control.force_loop.force_loop_step`): K_Ap p̈_ri + (K_Vp + ρ_i) ṗ_ri = F_ri − (T F_s)_i. On a
   translational axis its state is the reference coordinate (R_taskᵀ p_r)_i; on a rotational one the period's
   increment Δθ_i is applied on SO(3), R_r ← exp(R_task Δθ) R_r (Δθ zero on the other axes). A POSITION or FREE
   axis keeps its reference, ṗ_ri = p̈_ri = 0.
2. the errors on SE(3), task axes: e_p = R_taskᵀ (p_r − p_e), e_R = R_taskᵀ log3(R_r R_eᵀ) (the exact log map,
   never Euler angles), and eq. 9 per axis: a = a_r + K_Dp (v_r − v_e) + K_Pp e, v_e = T J q̇.
3. eqs. 7 and 5 on the rows c of the non-FREE axes, J_c = (T J)_c: α = J_c⁻¹ (a_c − (T J̇q̇)_c) — singularity-robust
   (:func:`~nldamp.control.se3.sr_inverse`) — and τ = M α + C + G + Jᵀ F_s. An arm with more joints than task
   rows (the Panda) takes the dynamically consistent inverse J̄ (:func:`~nldamp.control.se3.dyn_consistent_inverse`)
   and a null-space :class:`PostureTask`: α = J̄ (a_c − (T J̇q̇)_c) + (I − J̄ J_c) α₀, so J_c α is the task's.

Steps 1–3 run as one compiled call. ``SpatialForceController`` on ``SpatialArm.from_planar(PAPER_ARM)`` with x, y,
rz FORCE and z, rx, ry FREE is the planar :class:`~nldamp.control.controller.ForceController` (docs/spatial.md).
"""

from __future__ import annotations

import enum
import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike

from nldamp._jit import jit
from nldamp._validate import axis_vector, positive
from nldamp.control.computed_torque import SingularityRobustInverse
from nldamp.control.force_loop import ForceLaw, _step_kernel
from nldamp.control.position import PositionGains
from nldamp.control.se3 import dyn_consistent_inverse, exp3, log3, sr_inverse
from nldamp.errors import ConfigError
from nldamp.model.base import Mat, Vec
from nldamp.model.spatial import SpatialArm, SpatialTerms

__all__ = ["AXES", "AxisMode", "PostureTask", "SpatialForceController", "SpatialOutput", "TaskFrame"]

#: the task axes, in the order of every 6-vector here
AXES = ("x", "y", "z", "rx", "ry", "rz")
#: |RᵀR − I| and |det R − 1| a task frame's rotation may show (a rotation typed or computed in floats)
_ROTATION_TOL = 1e-9


class AxisMode(enum.Enum):
    """What the controller does on one task axis."""

    FORCE = "force"        #: eq. 12 moves the reference so that the measured force follows F_r, then eq. 9
    POSITION = "position"  #: eq. 9 holds the reference pose
    FREE = "free"          #: not controlled: the row is dropped from the task


@dataclass(frozen=True)
class TaskFrame:
    """The task axes' orientation in the base frame, R_base_task (3 × 3, a rotation); the base by default."""

    rotation: Mat = field(default_factory=lambda: np.eye(3))

    def __post_init__(self) -> None:
        R = np.array(self.rotation, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ConfigError(f"the task frame's rotation must be 3 × 3 finite values, got {self.rotation!r}")
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > _ROTATION_TOL or abs(float(np.linalg.det(R)) - 1.0) > _ROTATION_TOL:
            raise ConfigError(f"the task frame's rotation is not a rotation (|RᵀR − I| = {err:.3g}, det R = "
                              f"{float(np.linalg.det(R)):.6g}): give an orthonormal, right-handed R_base_task")
        R.setflags(write=False)
        object.__setattr__(self, "rotation", R)

    @classmethod
    def z_along(cls, normal: ArrayLike, x_hint: ArrayLike = (1.0, 0.0, 0.0)) -> TaskFrame:
        """The frame whose z is ``normal`` (base axes, e.g. a workpiece's inward normal) and whose x is
        ``x_hint`` made perpendicular to it."""
        z = np.asarray(normal, dtype=float)
        h = np.asarray(x_hint, dtype=float)
        if z.shape != (3,) or h.shape != (3,) or not (np.all(np.isfinite(z)) and np.all(np.isfinite(h))):
            raise ConfigError(f"normal and x_hint must be 3 finite values, got {normal!r}, {x_hint!r}")
        nz = float(np.linalg.norm(z))
        if nz == 0.0:
            raise ConfigError("the task frame's normal must not be zero")
        z = z / nz
        x = h - (h @ z) * z
        nx = float(np.linalg.norm(x))
        if nx < 1e-6 * max(float(np.linalg.norm(h)), 1e-300):
            raise ConfigError(f"x_hint {h.tolist()} is parallel to the normal {z.tolist()}: give another")
        x = x / nx
        return cls(np.column_stack([x, np.cross(z, x), z]))


@dataclass(frozen=True)
class PostureTask:
    """The null-space posture of a redundant arm: α₀ = kp (q0 − q) − kd q̇, per joint.

    q0 [rad]; kp [1/s²] ≥ 0, kd [1/s] ≥ 0, a number or one per joint.
    """

    q0: Vec
    kp: Vec
    kd: Vec

    @classmethod
    def make(cls, q0: ArrayLike, kp: ArrayLike, kd: ArrayLike) -> PostureTask:
        q = np.asarray(q0, dtype=float)
        if q.ndim != 1 or q.size == 0:
            raise ConfigError(f"the posture q0 must be one angle per joint, got {q0!r}")
        n = q.shape[0]
        return cls(axis_vector("posture q0", q, n), axis_vector("posture kp", kp, n, low=0.0),
                   axis_vector("posture kd", kd, n, low=0.0))


class SpatialOutput:
    """What one control period decided, for the actuators and for logging. 6-vectors are in task axes.

    The arrays are views of the one buffer the step filled (slicing them all up front cost more than the
    step's arithmetic); the controller keeps its state in other rows of it.
    """

    __slots__ = ("_buf", "_n", "damped", "damping", "sigma_min")

    def __init__(self, buf: Mat, n: int, sigma_min: float, damping: float) -> None:
        self._buf, self._n = buf, n
        self.sigma_min = sigma_min  #: smallest singular value of J_c (square task) or of J_c L⁻ᵀ (redundant arm)
        self.damping = damping      #: λ² of the singularity-robust inverse this period (0 = exact)
        self.damped = damping > 0.0  #: q̈ = α no longer holds exactly

    @property
    def tau(self) -> Vec:
        """Joint torques [N m] to hold for the period, eq. 5."""
        return self._buf[_TAU, :self._n]

    @property
    def alpha(self) -> Vec:
        """Joint acceleration α [rad/s²], eq. 7 (q̈ = α on the model while undamped)."""
        return self._buf[_ALPHA, :self._n]

    @property
    def p_r(self) -> Vec:
        """Reference position tracked this period, base frame [m]."""
        return self._buf[_PR, :3]

    @property
    def R_r(self) -> Mat:  # noqa: N802 - R for a rotation, as everywhere in the docs
        """Reference orientation R_base_ref tracked this period."""
        return self._buf[_R:_R + 3, :3]

    @property
    def v_r(self) -> Vec:
        """Reference rate [m/s, rad/s]."""
        return self._buf[_VR, :6]

    @property
    def a_r(self) -> Vec:
        """Reference acceleration, the feed-forward of eq. 9 [m/s², rad/s²]."""
        return self._buf[_AR, :6]

    @property
    def rho(self) -> Vec:
        """Nonlinear damping ρ per axis (0 where not FORCE)."""
        return self._buf[_RHO, :6]

    @property
    def error(self) -> Vec:
        """(e_p, e_R) [m, rad], the pose error eq. 9 acts on (on FREE rows: the drift it does not act on)."""
        return self._buf[_ERR, :6]

    def __repr__(self) -> str:
        return (f"SpatialOutput(tau={self.tau.tolist()}, error={self.error.tolist()}, rho={self.rho.tolist()}, "
                f"sigma_min={self.sigma_min:.4g}, damping={self.damping:.3g})")


# rows of the buffer one step fills, width max(n, 6) (the step's outputs are views of it)
_TAU, _ALPHA, _VR, _AR, _RHO, _ERR, _PR, _P_NEXT, _V_NEXT, _R, _R_NEXT, _ROWS = 0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 12, 15
# rows of the packed parameters (width 6): K_Pp, K_Dp, FORCE mask, task-row mask, the ForceLaw (5 rows), R_task,
# and the scalars T, threshold, λ_max, predictive, posture
_KP, _KD, _FORCE, _ROW, _LAW, _RT, _SCALARS = 0, 1, 2, 3, 4, 9, 12


@jit
def _to_task(Rt: Mat, v: Vec, out: Vec) -> None:
    """out = T v for a 6-vector v in base axes: R_taskᵀ on its linear and on its angular half."""
    for k in (0, 3):
        for i in range(3):
            out[k + i] = Rt[0, i] * v[k] + Rt[1, i] * v[k + 1] + Rt[2, i] * v[k + 2]


@jit
def _matmul3(A: Mat, B: Mat, transpose_b: bool) -> Mat:
    """A B (or A Bᵀ) of 3 × 3 matrices of any memory layout, without a BLAS call."""
    C = np.empty((3, 3))
    for i in range(3):
        for j in range(3):
            acc = 0.0
            for k in range(3):
                acc += A[i, k] * (B[j, k] if transpose_b else B[k, j])
            C[i, j] = acc
    return C


@jit
def _inputs_status(q: Vec, qd: Vec, f_meas: Vec, f_ref: Vec, force: Vec) -> int:
    """0, or the key in :data:`_REFUSED` of the first input the kernel must not run on."""
    for j in range(q.shape[0]):
        if not math.isfinite(q[j]):
            return 1
        if not math.isfinite(qd[j]):
            return 2
    for i in range(6):
        if not math.isfinite(f_meas[i]):
            return 3
        if not math.isfinite(f_ref[i]):
            return 4
    for i in range(6):
        if force[i] == 0.0 and f_ref[i] != 0.0:
            return 5
    return 0


@jit
def _reference(prev: Mat, f_ref: Vec, f_meas: Vec, f_rate: Vec, params: Mat, out: Mat) -> None:
    """Step 1: this sample's reference (v_r, a_r, ρ) and the next one (p, ṗ, R_r) into ``out``."""
    Rt = params[_RT:_RT + 3]
    fs, fr = np.empty(6), np.empty(6)
    _to_task(Rt, f_meas, fs)
    _to_task(Rt, f_rate, fr)
    sc = params[_SCALARS]
    fl = _step_kernel(prev[_P_NEXT, :6], prev[_V_NEXT, :6], f_ref, fs, fr, params[_LAW:_LAW + 5], sc[3] != 0.0,
                      sc[0])  # rows p̈_r, ρ, p_r and ṗ_r at the next sample
    for i in range(6):
        out[_VR, i] = prev[_V_NEXT, i]
        if params[_FORCE, i] != 0.0:
            out[_AR, i], out[_RHO, i], out[_P_NEXT, i], out[_V_NEXT, i] = fl[0, i], fl[1, i], fl[2, i], fl[3, i]
        else:
            out[_AR, i] = out[_RHO, i] = out[_V_NEXT, i] = 0.0
            out[_P_NEXT, i] = prev[_P_NEXT, i]
    for i in range(3):
        out[_PR, i] = Rt[i, 0] * prev[_P_NEXT, 0] + Rt[i, 1] * prev[_P_NEXT, 1] + Rt[i, 2] * prev[_P_NEXT, 2]
        for j in range(3):
            out[_R + i, j] = prev[_R_NEXT + i, j]
    # a rotational axis's state is the period's increment Δθ (it starts from 0): applied on SO(3)
    R_r = prev[_R_NEXT:_R_NEXT + 3, :3]
    w = np.zeros(3)
    for i in range(3):
        w[i] = Rt[i, 0] * out[_P_NEXT, 3] + Rt[i, 1] * out[_P_NEXT, 4] + Rt[i, 2] * out[_P_NEXT, 5]
    R_next = _matmul3(exp3(w), R_r, False) if w[0] != 0.0 or w[1] != 0.0 or w[2] != 0.0 else R_r
    for i in range(3):
        out[_P_NEXT, 3 + i] = 0.0
        for j in range(3):
            out[_R_NEXT + i, j] = R_next[i, j]


@jit
def _task_rows(R_e: Mat, p_e: Vec, J: Mat, jdqd: Vec, qd: Vec, params: Mat, prev: Mat,
               out: Mat) -> tuple[Mat, Vec]:
    """Step 2 and eq. 9: the SE(3) errors into ``out``; J_c and b = a_c − (T J̇q̇)_c on the task rows."""
    n = qd.shape[0]
    Rt = params[_RT:_RT + 3]
    rot = log3(_matmul3(out[_R:_R + 3, :3], R_e, True))  # log3(R_r R_eᵀ), base axes
    for i in range(3):
        out[_ERR, i] = prev[_P_NEXT, i] - (Rt[0, i] * p_e[0] + Rt[1, i] * p_e[1] + Rt[2, i] * p_e[2])
        out[_ERR, 3 + i] = Rt[0, i] * rot[0] + Rt[1, i] * rot[1] + Rt[2, i] * rot[2]
    jd = np.empty(6)
    _to_task(Rt, jdqd, jd)
    m = 0
    for i in range(6):
        m += params[_ROW, i] != 0.0
    Jc, b = np.empty((m, n)), np.empty(m)
    r = 0
    for i in range(6):
        if params[_ROW, i] == 0.0:
            continue
        k = 3 * (i // 3)
        ve = 0.0
        for j in range(n):
            Jc[r, j] = Rt[0, i - k] * J[k, j] + Rt[1, i - k] * J[k + 1, j] + Rt[2, i - k] * J[k + 2, j]
            ve += Jc[r, j] * qd[j]
        b[r] = out[_AR, i] + params[_KD, i] * (out[_VR, i] - ve) + params[_KP, i] * out[_ERR, i] - jd[i]
        r += 1
    return Jc, b


@jit
def _spatial_step(R_e: Mat, p_e: Vec, J: Mat, jdqd: Vec, M: Mat, nle: Vec, q: Vec, qd: Vec, f_meas: Vec,
                  f_ref: Vec, f_rate: Vec, params: Mat, posture: Mat, prev: Mat, out: Mat) -> tuple[int, float, float]:
    """One period (the module docstring's steps 1–3) from the previous step's buffer ``prev`` into ``out``
    (rows :data:`_TAU` …); ``posture`` rows q0, kp, kd. Returns a status (:data:`_REFUSED`; ``out`` is
    unwritten unless 0), σ_min and λ²."""
    n = q.shape[0]
    status = _inputs_status(q, qd, f_meas, f_ref, params[_FORCE])
    if status != 0:
        return status, 0.0, 0.0
    _reference(prev, f_ref, f_meas, f_rate, params, out)
    Jc, b = _task_rows(R_e, p_e, J, jdqd, qd, params, prev, out)
    sc = params[_SCALARS]
    if Jc.shape[0] == n:
        alpha, s_min, lam2 = sr_inverse(Jc, b, sc[1], sc[2])
    else:
        alpha0 = np.zeros(n)
        if sc[4] != 0.0:
            for j in range(n):
                alpha0[j] = posture[1, j] * (posture[0, j] - q[j]) - posture[2, j] * qd[j]
        alpha, s_min, lam2 = dyn_consistent_inverse(Jc, np.ascontiguousarray(M), b, alpha0, sc[1], sc[2])
    for j in range(n):  # eq. 5: τ = M α + C + G + Jᵀ F_s
        acc = nle[j]
        for k in range(n):
            acc += M[j, k] * alpha[k]
        for k in range(6):
            acc += J[k, j] * f_meas[k]
        out[_TAU, j] = acc
        out[_ALPHA, j] = alpha[j]
    return 0, s_min, lam2


#: what a non-zero status of the kernel refused
_REFUSED = {1: "q must be finite joint values", 2: "qd must be finite joint values",
            3: "f_meas must be 6 finite values (F_x, F_y, F_z, τ_x, τ_y, τ_z, base axes)",
            4: "f_ref must be 6 finite values (forces, moments, task axes)",
            5: "f_ref must be 0 on every axis that is not FORCE"}


class SpatialForceController:
    """Nonlinear-damping force control of an arm in SE(3) (eqs. 5, 7, 9, 12), sampled every ``period`` s.

    ``law`` and ``inner``: six axes (x, y, z, rx, ry, rz of the task frame; K_Ap in kg or kg m², K_Vp in N s/m or
    N m s/rad); ``modes``: one :class:`AxisMode` per axis. ``posture``: the null-space task of an arm with more
    joints than task rows (refused where there is no null space); without it the self-motion is left to
    the smallest M-norm α, undamped. ``inverse``: threshold on σ_min and λ_max, in the units of J_c for a square
    task [m/rad on translation rows, 1 on rotation rows] and of Ĵ = J_c L⁻ᵀ for a redundant arm
    (:func:`~nldamp.control.se3.dyn_consistent_inverse`). Call :meth:`reset` before the first :meth:`step`.
    """

    def __init__(self, model: SpatialArm, law: ForceLaw, inner: PositionGains, period: float,
                 modes: Sequence[AxisMode | str], task: TaskFrame | None = None, posture: PostureTask | None = None,
                 inverse: SingularityRobustInverse | None = None) -> None:
        if law.n_axes != 6 or inner.kp.shape[0] != 6:
            raise ConfigError(f"gains must have 6 axes ({', '.join(AXES)}), got force law {law.n_axes} and "
                              f"position gains {inner.kp.shape[0]}")
        self.modes = _modes(modes)
        n, rows = model.n_joints, sum(m is not AxisMode.FREE for m in self.modes)
        if rows == 0:
            raise ConfigError("every axis is FREE: nothing to control")
        if rows > n:
            raise ConfigError(f"{rows} task rows but the arm has {n} joints: set the axes it cannot move FREE")
        if posture is not None and rows == n:
            raise ConfigError(f"a posture task needs a redundant arm: {n} joints for {rows} task rows leave no "
                              "null space")
        if posture is not None and posture.q0.shape != (n,):
            raise ConfigError(f"the posture needs {n} joint values, got {posture.q0.shape[0]}")
        self.model, self.law, self.inner = model, law, inner
        self.period = positive("period", period)
        self.task = task or TaskFrame()
        self.posture = posture
        self.inverse = inverse or SingularityRobustInverse()
        self._n, self._width = n, max(n, 6)
        params = np.zeros((_SCALARS + 1, 6))
        params[_KP], params[_KD] = inner.kp, inner.kd
        params[_FORCE] = [m is AxisMode.FORCE for m in self.modes]
        params[_ROW] = [m is not AxisMode.FREE for m in self.modes]
        params[_LAW:_LAW + 5] = law._packed
        params[_RT:_RT + 3, :3] = self.task.rotation
        params[_SCALARS, :5] = (self.period, self.inverse.threshold, self.inverse.lambda_max,
                                law.damping.predictive, posture is not None)
        params.setflags(write=False)
        self._params = params
        self._posture = np.zeros((3, n)) if posture is None else np.array([posture.q0, posture.kp, posture.kd])
        self._posture.setflags(write=False)
        self._prev: Mat | None = None  # the last step's buffer: the reference state at the next sample
        self._f_prev: Vec | None = None  # F_s of the previous period: Ḟ_s by backward difference

    @property
    def active(self) -> bool:
        return self._prev is not None

    def reset(self, q: Vec, qd: Vec) -> None:
        """Bumpless start: the reference is the tool's pose now, at rest."""
        R, p = self.model.tool_pose(_joints("q", q, self._n))
        _joints("qd", qd, self._n)
        prev = np.zeros((_ROWS, self._width))
        prev[_P_NEXT, :3] = self.task.rotation.T @ p
        prev[_R_NEXT:_R_NEXT + 3, :3] = R
        self._prev, self._f_prev = prev, None

    def step(self, q: Vec, qd: Vec, f_meas: Vec, f_ref: Vec, terms: SpatialTerms | None = None,
             f_rate: Vec | None = None) -> SpatialOutput:
        """One control period from q [rad], q̇ [rad/s], the measured wrench F_s (base axes) [N, N m] and the
        reference F_r (task axes: forces, moments) [N, N m], 0 on every axis that is not FORCE.

        ``terms``: the model at (q, q̇) if the caller has it. ``f_rate``: the filtered Ḟ_s, base axes [N/s, N m/s],
        read by the improved law only — where it is missing (None, or NaN entries as an ideal sensor's
        pass-through), the backward difference of F_s over the period (0 on the first step).
        A refused input raises ConfigError and changes nothing."""
        if self._prev is None:
            raise ConfigError("SpatialForceController.step before reset(q, qd): the reference is undefined")
        n = self._n
        q, qd = _shaped("q", q, n), _shaped("qd", qd, n)
        f_meas, f_ref = _shaped("f_meas", f_meas, 6), _shaped("f_ref", f_ref, 6)
        rate = self._rate(f_meas, f_rate)
        t = self.model.terms(q, qd) if terms is None else _checked_terms(terms, n)
        out = np.empty((_ROWS, self._width))
        status, s_min, lam2 = _spatial_step(t.rotation, t.position, t.jacobian, t.jdot_qdot, t.mass, t.nle, q, qd,
                                            f_meas, f_ref, rate, self._params, self._posture, self._prev, out)
        if status != 0:
            modes = ", ".join(f"{a} {m.value}" for a, m in zip(AXES, self.modes, strict=True))
            raise ConfigError(f"{_REFUSED[status]} ({modes}); got q = {q.tolist()}, qd = {qd.tolist()}, "
                              f"f_meas = {f_meas.tolist()}, f_ref = {f_ref.tolist()}: the step was not taken")
        self._prev, self._f_prev = out, f_meas.copy()  # the caller may reuse its array
        return SpatialOutput(out, n, s_min, lam2)

    def _rate(self, f_meas: Vec, f_rate: Vec | None) -> Vec:
        """Ḟ_s for the improved law (base axes); F_s for the paper's, which does not read it."""
        if not self.law.damping.predictive:
            return f_meas
        if f_rate is not None:
            f_rate = _shaped("f_rate", f_rate, 6)
            if np.all(np.isfinite(f_rate)):
                return f_rate
        diff = np.zeros(6) if self._f_prev is None else (f_meas - self._f_prev) / self.period
        return diff if f_rate is None else np.where(np.isfinite(f_rate), f_rate, diff)


def _modes(modes: Sequence[AxisMode | str]) -> tuple[AxisMode, ...]:
    try:
        out = tuple(AxisMode(m) for m in modes)
    except (ValueError, TypeError):
        raise ConfigError(f"modes must be {', '.join(m.value for m in AxisMode)} per axis, got {modes!r}") from None
    if len(out) != 6:
        raise ConfigError(f"modes needs one mode per axis ({', '.join(AXES)}), got {len(out)}")
    return out


def _shaped(name: str, value: Vec, n: int) -> Vec:
    """The kernel indexes without bounds checks: refuse any other shape (it checks finiteness itself)."""
    v = np.asarray(value, dtype=float)
    if v.shape != (n,):
        raise ConfigError(f"{name} must be {n} values, got shape {v.shape}")
    return v


def _joints(name: str, value: Vec, n: int) -> Vec:
    v = _shaped(name, value, n)
    if not math.isfinite(v @ v):  # v·v is finite iff every entry is (or overflows)
        raise ConfigError(f"{name} must be {n} finite joint values, got {value!r}")
    return v


def _checked_terms(t: SpatialTerms, n: int) -> SpatialTerms:
    if t.jacobian.shape != (6, n) or t.mass.shape != (n, n) or t.nle.shape != (n,) or t.rotation.shape != (3, 3) \
            or t.position.shape != (3,) or t.jdot_qdot.shape != (6,):
        raise ConfigError(f"terms do not belong to a {n}-joint arm: J {t.jacobian.shape}, M {t.mass.shape}")
    return t
