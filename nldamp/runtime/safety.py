"""The safety supervisor: limits, fault records and the safe stop (docs/architecture.md, the fault table).

A fault is latched: once raised, the loop stops the arm and stays stopped until an explicit
reset. The safe stop never jumps: it blends the last commanded torque into gravity compensation
plus joint damping, τ_safe = G(q) − D q̇, over ``stop_ramp`` seconds, always clipped to the torque
limit; once the arm has come to rest the drives are disabled (a stop category 1).
"""

from __future__ import annotations

import enum
import functools
import json
import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from nldamp._jit import jit
from nldamp._validate import axis_vector, nonnegative, positive
from nldamp.errors import ConfigError
from nldamp.model.base import ArmModel, Vec
from nldamp.runtime.record import columns_json, jsonable

log = logging.getLogger(__name__)


class FaultCode(enum.StrEnum):
    FT_MISSING = "ft_missing"            #: no new F/T sample for more than the allowed periods
    FT_INVALID = "ft_invalid"            #: NaN/Inf or malformed F/T samples persist
    FT_REJECTED = "ft_rejected"          #: the filter's gate keeps rejecting samples
    JOINT_STALE = "joint_stale"          #: joint state too old or unreadable
    JOINT_RANGE = "joint_range"          #: a joint outside its position limits
    VELOCITY_LIMIT = "velocity_limit"
    TORQUE_LIMIT = "torque_limit"        #: the torque command stayed saturated too long
    FORCE_LIMIT = "force_limit"          #: contact force or moment above the limit
    OVERRUN_STREAK = "overrun_streak"    #: the loop missed its deadline too many times in a row
    COMMAND_LATE_STREAK = "command_late_streak"  #: the device applied too many commands in a row a tick late
    BACKEND = "backend"                  #: a device reported a failure (EMCY, bus-off, heartbeat…)
    PEER_LOST = "peer_lost"              #: the simulator or another peer process disappeared
    COMMAND = "command"                  #: a stop was commanded (disable over Zenoh, …)
    INTERNAL = "internal"                #: the loop itself raised: drives disabled at once


@dataclass(frozen=True)
class Fault:
    """What went wrong, when, and the cycles before it."""

    code: FaultCode
    message: str
    t: float                       #: loop time [s]
    cycle: int
    joint: int | None = None
    values: dict[str, Any] = field(default_factory=dict)
    history: np.ndarray | None = field(default=None, repr=False)  #: last cycles, oldest first

    def to_dict(self) -> dict[str, Any]:
        """The fault without its history (a run's summary): plain JSON values."""
        out: dict[str, Any] = jsonable({"code": str(self.code), "message": self.message, "t": self.t,
                                        "cycle": self.cycle, "joint": self.joint, "values": self.values,
                                        "history_cycles": 0 if self.history is None else int(self.history.shape[0])})
        return out

    @functools.cached_property
    def history_json(self) -> str:
        """The history as JSON columns (:func:`~nldamp.runtime.record.to_columns`; ``null`` if none), encoded once
        for every place that keeps the record — by their threads, never the control thread: it takes ms."""
        return "null" if self.history is None else columns_json(self.history)

    @functools.cached_property
    def record_json(self) -> bytes:
        """The whole record as JSON: :meth:`to_dict` and ``"history"``, the columns of the last cycles — what the
        journal, the fault file and ``…/fault`` keep (:mod:`nldamp.runtime.faultlog`)."""
        head = json.dumps(self.to_dict(), allow_nan=False, default=str)
        return f'{head[:-1]}, "history": {self.history_json}}}'.encode()

    def log(self) -> None:
        """Log it (cheap: the journal handler encodes the history in its own thread)."""
        log.error("fault %s at t=%.4f s (cycle %d): %s", self.code, self.t, self.cycle, self.message,
                  extra={"fault_code": str(self.code), "joint": self.joint, "values": self.values,
                         "fault_t": self.t, "fault_cycle": self.cycle, "fault": self})


#: how far a force law may overshoot F_r at impact, as a fraction of |F_r|, before it settles: a
#: reference is refused unless |F_r| (1 + margin) stays within the force limit. The paper's
#: nonlinear controller overshoots by 1.2 (ideal sensor) to 1.9 (a real one) in its study, 58 N
#: for 20 N (docs/study.md): 2 keeps that reference inside the default 150 N with room to spare.
OVERSHOOT_MARGIN = 2.0
#: how far [rad] a new force reference may turn from the task's direction (the workpiece's normal):
#: about the friction cone of a dry steel contact (μ ≈ 0.36), outside which the tool would slide
DIRECTION_CONE = 0.35


@dataclass(frozen=True)
class SafetyLimits:
    """Limits checked every cycle; any violation is a latched fault and a safe stop.

    Per joint: q_min/q_max [rad], qd_max [rad/s], tau_max [N m]; task: max_force on |F| [N] and max_moment on
    |τ| [N m] (a planar task's |F_xy| and |τ_z|); stop_damping D [N m s/rad] and stop_ramp [s] shape the stop;
    the drives are disabled once every joint is slower than rest_speed [rad/s], or at the latest
    stop_timeout [s] after the fault (a stop of bounded duration). A torque command above tau_max
    is clipped to it, as a drive saturates; saturation lasting longer than saturation_time [s] is
    a fault (the paper's law asks for kN m for a millisecond or two at impact, which is clipped).
    A force reference must leave overshoot_margin × |F_r| below the force and moment limits
    (:data:`OVERSHOOT_MARGIN`) and point within direction_cone [rad] of the task's direction
    (:data:`DIRECTION_CONE`, :meth:`reference_problem`).
    """

    q_min: Vec
    q_max: Vec
    qd_max: Vec
    tau_max: Vec
    max_force: float = 150.0
    max_moment: float = 20.0
    stop_damping: Vec = field(default_factory=lambda: np.array([]))
    stop_ramp: float = 0.05
    rest_speed: float = 0.01
    stop_timeout: float = 1.0
    saturation_time: float = 0.02
    overshoot_margin: float = OVERSHOOT_MARGIN
    direction_cone: float = DIRECTION_CONE

    def reference_problem(self, f_ref: Vec, direction: Vec | None = None) -> str | None:
        """Why the force reference — (F_x, F_y, τ_z), or six values (forces; moments) in SE(3) — would trip these
        limits by the law's overshoot, or point outside the cone about the task's ``direction`` (a unit (x, y), or
        (x, y, z) in SE(3); None: any), or None."""
        m = 1.0 + self.overshoot_margin
        forces, moment = _parts(f_ref)
        force = math.hypot(*forces)
        if direction is not None and force > 0.0:
            cos = sum(float(a) * float(b) for a, b in zip(forces, direction, strict=True)) / force
            turn = math.acos(max(-1.0, min(1.0, cos)))
            if turn > self.direction_cone:
                along = ", ".join(f"{float(d):.4f}" for d in direction)
                return (f"F_r points {turn:.3f} rad from the task's direction ({along}), into the workpiece: at "
                        f"most {self.direction_cone:g} rad (limits.direction_cone)")
        if force * m > self.max_force or moment * m > self.max_moment:
            planar = len(forces) == 2
            return (f"|F_r| = {force:g} N, |{'τ_zr' if planar else 'τ_r'}| = {moment:g} N m with the law's overshoot "
                    f"(× {m:g}) would reach the limits |{'F_xy' if planar else 'F'}| ≤ {self.max_force:g} N, "
                    f"|{'τ_z' if planar else 'τ'}| ≤ {self.max_moment:g} N m: at most "
                    f"{self.max_force / m:g} N and {self.max_moment / m:g} N m (limits.overshoot_margin "
                    f"{self.overshoot_margin:g})")
        return None

    @classmethod
    def make(cls, n: int, q_min: ArrayLike = -math.pi, q_max: ArrayLike = math.pi, qd_max: ArrayLike = 3.0,
             tau_max: ArrayLike = 1000.0, max_force: float = 150.0, max_moment: float = 20.0,
             stop_damping: ArrayLike = 50.0, stop_ramp: float = 0.05, rest_speed: float = 0.01,
             stop_timeout: float = 1.0, saturation_time: float = 0.02,
             overshoot_margin: float = OVERSHOOT_MARGIN, direction_cone: float = DIRECTION_CONE) -> SafetyLimits:
        lo = axis_vector("q_min", q_min, n)
        hi = axis_vector("q_max", q_max, n)
        if np.any(lo >= hi):
            raise ConfigError(f"q_min must be < q_max on every joint, got {lo.tolist()} and {hi.tolist()}")
        return cls(lo, hi, axis_vector("qd_max", qd_max, n, low=0.0, strict=True),
                   axis_vector("tau_max", tau_max, n, low=0.0, strict=True),
                   positive("max_force", max_force), positive("max_moment", max_moment),
                   axis_vector("stop_damping", stop_damping, n, low=0.0), positive("stop_ramp", stop_ramp),
                   positive("rest_speed", rest_speed), positive("stop_timeout", stop_timeout),
                   positive("saturation_time", saturation_time), nonnegative("overshoot_margin", overshoot_margin),
                   _cone(direction_cone))


def _cone(angle: float) -> float:
    a = nonnegative("direction_cone [rad]", angle)
    if a > math.pi / 2:
        raise ConfigError(f"direction_cone must be ≤ π/2 rad (a force into the workpiece), got {angle!r}")
    return a


@jit
def _state_outside(q: Vec, qd: Vec, q_min: Vec, q_max: Vec, qd_max: Vec) -> tuple[int, int]:
    """(1, j) for the first joint outside its range, else (2, j) for the first one too fast, else (0, −1): both
    checks of :func:`check_state` in one compiled call, with no −qd_max array made every cycle."""
    for i in range(q.shape[0]):
        if not q_min[i] <= q[i] <= q_max[i]:
            return 1, i
    for i in range(qd.shape[0]):
        if not -qd_max[i] <= qd[i] <= qd_max[i]:
            return 2, i
    return 0, -1


def check_state(limits: SafetyLimits, q: Vec, qd: Vec) -> tuple[FaultCode, int, str] | None:
    """Joint position and velocity limits."""
    which, j = _state_outside(q, qd, limits.q_min, limits.q_max, limits.qd_max)
    if which == 1:
        return (FaultCode.JOINT_RANGE, j, f"joint {j + 1} at {q[j]:.4f} rad, outside "
                f"[{limits.q_min[j]:.4f}, {limits.q_max[j]:.4f}]")
    if which == 2:
        return (FaultCode.VELOCITY_LIMIT, j, f"joint {j + 1} at {qd[j]:.3f} rad/s, limit {limits.qd_max[j]:.3f}")
    return None


@jit
def _torque_outside(tau: Vec, tau_max: Vec) -> tuple[int, int]:
    """(first joint whose torque is not finite, first joint above its limit), −1 for none: the loop's two checks
    of a commanded torque in one compiled call."""
    bad = sat = -1
    for i in range(tau.shape[0]):
        if bad < 0 and not math.isfinite(tau[i]):
            bad = i
        if sat < 0 and not -tau_max[i] <= tau[i] <= tau_max[i]:
            sat = i
    return bad, sat


def torque_problems(limits: SafetyLimits, tau: Vec) -> tuple[int | None, int | None]:
    """(the first joint whose commanded torque is not finite, the first one whose torque exceeds the limit —
    :func:`saturated`), None for none."""
    bad, sat = _torque_outside(tau, limits.tau_max)
    return (bad if bad >= 0 else None), (sat if sat >= 0 else None)


def saturated(limits: SafetyLimits, tau: Vec) -> int | None:
    """The first joint whose commanded torque exceeds the limit, if any."""
    return torque_problems(limits, tau)[1]


def _parts(f: Vec) -> tuple[Vec, float]:
    """The force part and |moment| of a task wrench: (F_x, F_y) and |τ_z| of a planar (F_x, F_y, τ_z); F and |τ| of
    a 6-D (F; τ)."""
    if len(f) == 3:
        return f[:2], abs(float(f[2]))
    if len(f) == 6:
        return f[:3], math.hypot(*(float(x) for x in f[3:]))
    raise ConfigError(f"a task wrench has 3 values (F_x, F_y, τ_z) or 6 (F; τ), got {len(f)}")


@jit
def _planar_size(w: Vec) -> tuple[float, float]:
    """(|F_xy|, τ_z) of a planar task wrench, as numpy's hypot computes it."""
    return np.hypot(w[0], w[1]), w[2]


def check_wrench(limits: SafetyLimits, wrench: Vec) -> tuple[FaultCode, int | None, str] | None:
    """Task wrench (F_x, F_y, τ_z) in the base frame — or the 6-D (F; τ) about the tool point: |F| and |τ|."""
    if len(wrench) == 3:
        f, moment = _planar_size(wrench)
    elif len(wrench) == 6:  # what _parts computes, without its generators (every cycle)
        fx, fy, fz, tx, ty, tz = np.asarray(wrench, dtype=float).tolist()
        f, moment = math.hypot(fx, fy, fz), math.hypot(tx, ty, tz)
    else:
        forces, moment = _parts(wrench)
        f = math.hypot(*(float(x) for x in forces))
    if f > limits.max_force:
        return FaultCode.FORCE_LIMIT, None, f"contact force {f:.2f} N above the limit {limits.max_force:.2f} N"
    if abs(moment) > limits.max_moment:
        return (FaultCode.FORCE_LIMIT, None, f"contact moment {moment:.2f} N m above the limit "
                f"{limits.max_moment:.2f} N m")
    return None


class SafeStop:
    """Torque during a safe stop: blend τ_last → G(q) − D q̇ over the ramp, clipped to the limit."""

    def __init__(self, limits: SafetyLimits, tau_last: Vec, t_start: float) -> None:
        self.limits = limits
        self.tau_last = np.array(tau_last, dtype=float)
        self.t_start = t_start

    def torque(self, t: float, gravity: Vec, qd: Vec) -> Vec:
        s = min(1.0, max(0.0, (t - self.t_start) / self.limits.stop_ramp))
        target = gravity - self.limits.stop_damping * qd
        tau = (1.0 - s) * self.tau_last + s * target
        return np.asarray(np.clip(tau, -self.limits.tau_max, self.limits.tau_max))

    def done(self, t: float, qd: Vec) -> bool:
        """The arm is at rest after the ramp, or the stop has taken its longest allowed time."""
        elapsed = t - self.t_start
        rest = elapsed >= self.limits.stop_ramp and bool(np.all(np.abs(qd) < self.limits.rest_speed))
        return rest or elapsed >= self.limits.stop_timeout


#: poses, besides the start pose, at which :func:`stop_problem` checks the safe stop (its inertia changes with them)
STOP_POSES = 64


def stop_problem(arm: ArmModel, q0: Vec, damping: Vec, period: float) -> str | None:
    """Why the safe stop's damping would not settle this arm, or None.

    The stop commands τ = G(q) − D q̇ once per control period T and the drive holds it (docs/architecture.md), so
    M(q) q̈ = −D q̇_k over a period: q̇_{k+1} = (1 − T M(q)⁻¹ D) q̇_k. The rule is T · λ_max(M(q)⁻¹ D) ≤ 1: the speed
    decays without changing sign — stable with the sample of delay of a real device too (z² − z + Tλ: |z| < 1 up
    to Tλ = 1), where 2 would be the bound without it. λ_max is taken at the start pose, stretched, and at
    :data:`STOP_POSES` poses spread over a turn of every joint (a fixed draw: the check is repeatable). Links of
    1e-4 kg under the default damping (Tλ ≈ 3·10⁴) fail it, and so do 1 kg ones of 0.5 m (2.9, stretched): such a
    stop throws the arm instead of braking it.
    """
    d = np.sqrt(np.asarray(damping, dtype=float))
    n = d.size
    poses = np.vstack([np.asarray(q0, dtype=float)[None, :], np.zeros((1, n)),  # stretched: often the worst
                       np.random.default_rng(0).uniform(-math.pi, math.pi, (STOP_POSES, n))])
    worst, joint = 0.0, 0
    for q in poses:
        values, vectors = np.linalg.eigh(d[:, None] * np.linalg.inv(arm.mass_matrix(q)) * d[None, :])
        if values[-1] > worst:
            worst, joint = float(values[-1]), int(np.argmax(np.abs(vectors[:, -1])))
    if period * worst <= 1.0:
        return None
    return (f"robot.joints[{joint}].stop_damping: the safe stop's damping {float(d[joint] ** 2):g} N m s/rad is too "
            f"much for this arm's inertia: held for a control period T = {period * 1e3:g} ms, −D q̇ must keep "
            f"T · λ_max(M(q)⁻¹ D) ≤ 1, got {period * worst:.3g} (lower the stop damping, or check the links' "
            f"masses)")

