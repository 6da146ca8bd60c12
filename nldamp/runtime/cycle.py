"""The usual cycle of the planar arm in one compiled call: the loop's hot path (issue 16, the cycle's budget).

On the product's own configuration — the closed-form :class:`~nldamp.model.planar.PlanarArm`, the planar
:class:`~nldamp.control.controller.ForceController` and the :class:`~nldamp.ft.filters.WrenchKalman` (or, for the
ideal sensor, the :class:`~nldamp.ft.filters.PassThrough`) in the F/T chain — a cycle that goes as most do (force
control running, a fresh joint state, a new F/T sample every axis of which the filter's gate accepts, the wrench and
the torque within the limits) is one call of :func:`_planar_cycle`:
the model's terms and tool pose, the chain and the filter's step, the wrench check, the F_r ramp, the state
predicted over the actuation delay and the model there, eqs. 12, 9, 7 and 5, the torque check. It composes the very
kernels the general path calls one by one (``planar_terms``, ``_task_raw``, ``_kalman_step``, ``_ramp_step``,
``_control_kernel``, ``_torque_outside``), in the same order on the same numbers: a run is bit-identical either way
(tests/integration/test_compiled_cycle.py).

The call changes nothing unless the cycle is a usual one: it works on copies of the filter's state and returns a
code instead when an axis is rejected, the sample is not finite, a limit is hit or the inverse reports a bad
input; the loop then runs the general path (nldamp/runtime/loop.py), which handles each of those cases, from the
state as it was. Only when the code is 0 are the filter's state, the ramp and the force loop's reference advanced
and the outputs written, into arrays made once.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from nldamp._jit import jit
from nldamp.control.controller import ForceController, _control_kernel
from nldamp.ft.chain import WrenchChain, _task_raw
from nldamp.ft.filters import PassThrough, WrenchKalman, _kalman_step
from nldamp.ft.frames import _planar_tool_pose
from nldamp.model.base import Mat, Vec
from nldamp.model.planar import PlanarArm, planar_terms
from nldamp.runtime.ramp import _ramp_step
from nldamp.runtime.safety import SafetyLimits, _torque_outside
from nldamp.runtime.tasks import PlanarTask

#: what :func:`_planar_cycle` returns besides 0 (a usual cycle, done): the general path takes the cycle over
UNUSUAL_SAMPLE, OVER_LIMIT, BAD_INPUT, TORQUE = 1, 2, 3, 4


class PlanarCycle:
    """The compiled usual cycle of one loop's planar controller, chain and limits; :meth:`of` builds it where it
    applies. Its outputs (the arrays below) hold the last usual cycle's until the next one.

    What the kernel takes is packed once (each argument of a compiled call costs its dispatch, a tuple more than an
    array): the frozen parameters in one float array (:func:`_pack`), the outputs in one (views below)."""

    def __init__(self, controller: ForceController, chain: WrenchChain, filt: WrenchKalman | PassThrough,
                 limits: SafetyLimits, period: float, ramp_rate: float) -> None:
        model = controller.model
        assert isinstance(model, PlanarArm)
        n, m = model.n_joints, model.task_dim
        self.controller, self.chain, self.filter = controller, chain, filt
        mount, tool = chain.params.mounting, chain.params.tool
        if isinstance(filt, WrenchKalman):
            kalman, (T_f, q_f, r_f, gate) = 1.0, filt.kernel_constants
        else:  # the pass-through: its period for the rate (0: none, NaN), no gate
            kalman, T_f, q_f, r_f, gate = 0.0, filt.period or 0.0, np.zeros(m), np.zeros(m), 0.0
        self._consts = _pack(model.masses, model.lengths, model.gravity_accel,
                             mount.rotation, mount.offset, tool.mass, tool.com, tool.gravity,
                             kalman, T_f, q_f, r_f, gate, limits.max_force, limits.max_moment, limits.tau_max,
                             *controller.kernel_constants, period, ramp_rate)
        self._idx = np.array(chain.params.components, dtype=np.int64)
        self._out = np.zeros(6 * m + 2 * n + 1)
        views = np.split(self._out[:-1], np.cumsum([m, m, m, m, n, n, m]))
        self.raw, self.value, self.rate, self.d2 = views[:4]  #: the task wrench, filtered, its rate, gate distances
        self.tau, self.alpha = views[4:6]  #: the torque to write and the α it commands
        self.rho, self.p_r = views[6:]  #: ρ and the reference pose tracked this period

    @classmethod
    def of(cls, controller: object, chain: WrenchChain, limits: SafetyLimits, period: float,
           ramp_rate: float) -> PlanarCycle | None:
        """The compiled cycle for this configuration, or None where it does not apply (another model, controller
        or filter: those run the general path every cycle)."""
        filt = chain.filter
        if (type(controller) is not PlanarTask or type(controller.controller) is not ForceController
                or type(controller.model) is not PlanarArm or type(filt) not in (WrenchKalman, PassThrough)):
            return None
        assert isinstance(filt, WrenchKalman | PassThrough)
        return cls(controller.controller, chain, filt, limits, period, ramp_rate)

    @property
    def ready(self) -> bool:
        """The filter can take a usual step (the Kalman filter once a sample has initialised it)."""
        return not isinstance(self.filter, WrenchKalman) or self.filter.initialised

    @property
    def damped(self) -> bool:
        """The singularity-robust inverse was damped in the last usual cycle."""
        return bool(self._out[-1])

    def run(self, q: Vec, qd: Vec, values: Vec, f_ref: Vec, f_target: Vec, delay: int, acting: int, last: int,
            alphas: Mat, alpha_write: NDArray[np.int64]) -> int:
        """One usual cycle at joint state (q, q̇) with the raw F/T sample ``values``; ``f_ref``: the ramp's F_r,
        advanced in place towards ``f_target``; ``delay``: the periods to predict the state over (0: none),
        ``acting`` the write acting over the first, ``last`` the latest write, ``alphas`` and ``alpha_write`` the
        α of the latest writes and their numbers, as ControlLoop keeps them. 0 and the outputs written, or the
        code of why the general path must take the cycle (nothing changed)."""
        ctrl, filt = self.controller, self.filter
        p_r, v_r = ctrl.kernel_state()
        x, P, run = filt.arrays()
        code = _planar_cycle(q, qd, values, self._consts, self._idx, self.chain.kernel_bias(), x, P, run, p_r,
                             v_r, f_ref, f_target, delay, acting, last, alphas, alpha_write, self._out)
        if code == 0:
            filt.advanced()
            ctrl.advanced(self.value)
        return code


def _pack(*parts: object) -> Vec:
    """The frozen parameters as one float array, in :func:`_planar_cycle`'s order."""
    return np.concatenate([np.ravel(np.asarray(p, dtype=float)) for p in parts])


@jit
def _take(a: Vec, at: int, k: int) -> tuple[Vec, int]:
    """a[at:at + k] (a contiguous copy) and the offset after it."""
    return np.ascontiguousarray(a[at:at + k]), at + k


@jit
def _unpack(consts: Vec, n: int, m: int) -> tuple[Vec, Vec, float, tuple[Mat, Vec, float, Vec, Vec], bool, float, Vec,
                                                Vec, float, float, float, Vec, Mat, Vec, float, float]:
    """:class:`PlanarCycle`'s packed parameters (:func:`_pack`'s order) for ``n`` joints and ``m`` task axes: the arm's
    masses, lengths and g; the chain's mounting and tool as :func:`_task_raw` takes them; the filter (Kalman or not,
    its period, q, r, gate); the limits (|F|, |τ|, τ per joint); the controller's gains and scalars; the loop's period
    and the ramp's rate."""
    masses, at = _take(consts, 0, n)
    lengths, at = _take(consts, at, n)
    g = consts[at]
    R_ts, at = _take(consts, at + 1, 9)
    p_ts, at = _take(consts, at, 3)
    tool_mass = consts[at]
    com, at = _take(consts, at + 1, 3)
    g_tool, at = _take(consts, at, 3)
    kalman, T_f = consts[at] != 0.0, consts[at + 1]
    q_f, at = _take(consts, at + 2, m)
    r_f, at = _take(consts, at, m)
    gate, max_force, max_moment = consts[at], consts[at + 1], consts[at + 2]
    tau_max, at = _take(consts, at + 3, n)
    gains, at = _take(consts, at, 7 * m)
    scalars, at = _take(consts, at, 4)
    return (masses, lengths, g, (R_ts.reshape((3, 3)), p_ts, tool_mass, com, g_tool), kalman, T_f, q_f, r_f, gate,
            max_force, max_moment, tau_max, gains.reshape((7, m)), scalars, consts[at], consts[at + 1])


@jit
def _planar_cycle(q: Vec, qd: Vec, values: Vec, consts: Vec, idx: NDArray[np.int64], bias: Vec, x: Vec, P: Mat,
                  run: NDArray[np.int64], p_r: Vec, v_r: Vec, f_ref: Vec, f_target: Vec, delay: int, acting: int,
                  last: int, alphas: Mat, alpha_write: NDArray[np.int64], out: Vec) -> int:
    """See :class:`PlanarCycle`: 0 with every state advanced and the outputs written, else the code of what is
    unusual and nothing changed. The steps and their order are the general path's (ControlLoop._one_cycle)."""
    n, m = q.shape[0], idx.shape[0]
    if values.shape[0] != 6:
        return BAD_INPUT
    (masses, lengths, g, tool, kalman, T_f, q_f, r_f, gate, max_force, max_moment, tau_max, gains, scalars, T,
     ramp_rate) = _unpack(consts, n, m)
    # the model at the measured state and the tool pose (PlanarTask.evaluate), the sample to the task wrench and
    # the filter's step on copies of its state (WrenchChain.process)
    pose, J, jdqd, M, C, G = planar_terms(q, qd, masses, lengths, g)
    R, _ = _planar_tool_pose(pose[0], pose[1], pose[2])
    raw = _task_raw(values, bias, R, tool, idx)
    x_next, P_next = x.copy(), P.copy()
    d2, ok = np.empty(m), np.empty(m, dtype=np.bool_)
    if kalman:
        if not _kalman_step(x_next, P_next, raw, T_f, q_f, r_f, gate, d2, ok) or not ok.all():
            return UNUSUAL_SAMPLE
    elif not _pass_through(x_next, raw, T_f, d2):
        return UNUSUAL_SAMPLE
    # the supervisor's wrench check (check_wrench, planar)
    if np.hypot(raw[0], raw[1]) > max_force or abs(raw[2]) > max_moment:
        return OVER_LIMIT
    # the F_r ramp (RateLimiter.step)
    f_r = f_target.copy() if math.isinf(ramp_rate) else _ramp_step(f_ref, f_target, ramp_rate, T)
    # the state the torque will meet, over the actuation delay (ControlLoop._predicted), and the model there
    if delay > 0:
        q, qd = q.copy(), qd.copy()
        for ahead in range(acting, acting + delay):
            w = min(ahead, last)
            i = w % alphas.shape[0]
            use = w > 0 and alpha_write[i] == w
            for k in range(n):
                a = alphas[i, k] if use else 0.0
                q[k] = q[k] + T * qd[k] + 0.5 * T * T * a
                qd[k] = qd[k] + T * a
        pose, J, jdqd, M, C, G = planar_terms(q, qd, masses, lengths, g)
    # eqs. 12, 9, 7, 5 (ForceController.step) and the torque checks (torque_problems)
    f_meas, f_rate = x_next[:m], x_next[m:]
    if scalars[3] != 0.0 and not np.isfinite(f_rate).all():
        return BAD_INPUT  # the improved law on a sensor without a rate: the general path's backward difference
    bad, tau, alpha, damped, fl = _control_kernel(p_r, v_r, f_r, f_meas, f_rate, gains, scalars, pose, J, jdqd, M,
                                                  C, G, qd)
    if bad:
        return BAD_INPUT
    not_finite, saturated = _torque_outside(tau, tau_max)
    if not_finite >= 0 or saturated >= 0:
        return TORQUE
    # a usual cycle: commit, and the outputs (raw, value, rate, d2, τ, α, ρ, p_r now, damped)
    x[:] = x_next
    P[:] = P_next
    run[:] = 0
    f_ref[:] = f_r
    at = 0
    for v in (raw, f_meas, f_rate, d2):
        out[at:at + m] = v
        at += m
    out[at:at + n], out[at + n:at + 2 * n] = tau, alpha
    at += 2 * n
    out[at:at + m], out[at + m:at + 2 * m] = fl[1], p_r
    out[-1] = 1.0 if damped else 0.0
    p_r[:] = fl[2]
    v_r[:] = fl[3]
    return 0


@jit
def _pass_through(x: Vec, z: Vec, period: float, d2: Vec) -> bool:
    """:class:`~nldamp.ft.filters.PassThrough`'s step on its state x = (value, rate), in place: False for a sample
    that is not finite (nothing changed)."""
    m = z.shape[0]
    for i in range(m):
        if not math.isfinite(z[i]):
            return False
    for i in range(m):
        if period > 0.0:
            x[m + i] = (z[i] - x[i]) / period
        x[i] = z[i]
        d2[i] = math.nan
    return True
