"""Arms in space: any URDF arm through Pinocchio, its tool frame in SE(3).

What the SE(3) controller (``nldamp.control.spatial``) and plant (``nldamp.sim.spatial_plant``)
need of an arm, from one Pinocchio evaluation: the tool pose (R, p) in the base frame, the tool frame's
6 × n Jacobian and J̇q̇ (the frame's classical acceleration at q̈ = 0), M(q) and the nonlinear effects
C(q, q̇) + G(q).

Conventions: a twist or a wrench is a 6-vector (linear; angular) — (v, ω) or (F, τ) — of the tool
point, expressed in the base frame's axes (Pinocchio's LOCAL_WORLD_ALIGNED): ṗ = J[:3] q̇ is the tool
point's velocity and ω = J[3:] q̇ the tool's angular velocity, both in the base frame.

Only arms whose configuration is a vector of angles (nq = nv: revolute and prismatic joints with
limits) are accepted; a continuous joint (nq = 2 per joint in Pinocchio) is refused by name, since the
controller and the backends carry one angle per joint.

Pinocchio is an optional dependency (``pip install nldamp[pinocchio]``, package ``pin``); the UR5
and the Panda come from ``example-robot-data`` (``pip install nldamp[robots]``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nldamp.errors import ConfigError, ModelError
from nldamp.model.base import Mat, Vec
from nldamp.model.pinocchio_arm import PinocchioArm, _require_pin
from nldamp.model.planar import PlanarArm

try:
    import pinocchio as pin
except ImportError:  # pragma: no cover - exercised only where pin is absent
    pin = None

__all__ = ["JointLimits", "SpatialArm", "SpatialTerms"]


@dataclass(frozen=True, slots=True)
class SpatialTerms:
    """Everything the SE(3) computed-torque law needs at one state (see the module docstring)."""

    rotation: Mat    #: R_base_tool (3, 3)
    position: Vec    #: p_base_tool (3,) [m]
    jacobian: Mat    #: (6, n): (ṗ, ω) = J q̇, base-frame axes
    jdot_qdot: Vec   #: (6,): J̇ q̇, the tool's classical acceleration at q̈ = 0 [m/s², rad/s²]
    mass: Mat        #: M(q) (n, n), symmetric positive definite
    nle: Vec         #: C(q, q̇) + G(q) [N m]


@dataclass(frozen=True)
class JointLimits:
    """Per joint, from the URDF: range [rad], speed [rad/s] and torque [N m] (inf where none is given)."""

    q_min: Vec
    q_max: Vec
    qd_max: Vec
    tau_max: Vec


class SpatialArm:
    """An arm evaluated by Pinocchio with its tool frame in SE(3)."""

    def __init__(self, model: object, tool_frame: str, name: str = "") -> None:
        _require_pin()
        m = model
        if int(m.nq) != int(m.nv):  # type: ignore[attr-defined]
            cont = [m.names[j] for j in range(1, m.njoints)  # type: ignore[attr-defined]
                    if m.joints[j].nq != m.joints[j].nv]  # type: ignore[attr-defined]
            raise ModelError(f"arm {name or 'model'}: joints {cont} have nq ≠ nv (continuous or spherical joints); "
                             "nldamp carries one angle per joint: give them limits (type revolute) in the URDF")
        if not m.existFrame(tool_frame):  # type: ignore[attr-defined]
            raise ModelError(f"tool frame {tool_frame!r} not in the model of {name or 'the arm'}")
        self.model = m
        self.name = name
        self.tool_frame = tool_frame
        self._data = m.createData()  # type: ignore[attr-defined]
        self._fid = int(m.getFrameId(tool_frame))  # type: ignore[attr-defined]
        self._n = int(m.nq)  # type: ignore[attr-defined]
        self._zero = np.zeros(self._n)
        self.limits = _limits(m)

    # -------------------------------------------------------------------- constructors

    @classmethod
    def from_urdf(cls, path: str, tool_frame: str, gravity: Sequence[float] | None = None,
                  lock: Sequence[str] = (), name: str = "") -> SpatialArm:
        """An arm from a URDF file. ``lock``: joints held at their neutral value (e.g. a gripper's
        fingers, through ``pin.buildReducedModel``); ``gravity`` [m/s²] in the base frame (default −9.81 z)."""
        _require_pin()
        if not Path(path).is_file():
            raise ModelError(f"cannot load URDF {str(path)!r}: no such file")
        try:
            model = pin.buildModelFromUrdf(str(path))
        except (OSError, ValueError, RuntimeError) as exc:
            raise ModelError(f"cannot load URDF {path!r}: {exc}") from exc
        return cls(_reduced(model, lock), tool_frame, name or str(path)) if gravity is None else \
            cls(_with_gravity(_reduced(model, lock), gravity), tool_frame, name or str(path))

    @classmethod
    def from_planar(cls, arm: PlanarArm) -> SpatialArm:
        """The planar point-mass arm in space: three z revolute joints, gravity along −y, tool frame "tool"."""
        return cls(PinocchioArm.from_planar(arm)._model, "tool", "planar")

    # -------------------------------------------------------------------- evaluation

    @property
    def n_joints(self) -> int:
        return self._n

    def _q(self, name: str, q: Vec) -> Vec:
        arr = np.asarray(q, dtype=float)
        if arr.shape != (self._n,):
            raise ConfigError(f"{name}: expected {self._n} joint values, got shape {arr.shape}")
        return arr

    def terms(self, q: Vec, qd: Vec) -> SpatialTerms:
        q, qd = self._q("q", q), self._q("qd", qd)
        model, data, fid = self.model, self._data, self._fid
        # only what the law needs, not computeAllTerms (which adds the centroidal terms, the energies and the
        # CoM, and whose M must be mirrored in numpy): about half the time (docs/models.md)
        pin.forwardKinematics(model, data, q, qd, self._zero)  # placements, velocities, accelerations at q̈ = 0
        pin.computeJointJacobians(model, data)  # from those placements
        frame = pin.updateFramePlacement(model, data, fid)
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        J = pin.getFrameJacobian(model, data, fid, world)
        acc = pin.getFrameClassicalAcceleration(model, data, fid, world).vector  # (linear; angular), a copy
        R, p = frame.rotation.copy(), frame.translation.copy()  # read before crba and rnea overwrite data
        M = pin.crba(model, data, q).copy()  # the binding mirrors the upper triangle: M is symmetric
        nle = pin.nonLinearEffects(model, data, q, qd).copy()
        return SpatialTerms(R, p, J, acc, M, nle)

    def tool_pose(self, q: Vec) -> tuple[Mat, Vec]:
        """(R_base_tool, p_base_tool) at q."""
        pin.framesForwardKinematics(self.model, self._data, self._q("q", q))
        f = self._data.oMf[self._fid]
        return f.rotation.copy(), f.translation.copy()

    def gravity(self, q: Vec) -> Vec:
        return np.array(pin.computeGeneralizedGravity(self.model, self._data, self._q("q", q)))

    def points(self, q: Vec) -> Mat:
        """The joint origins from the base out, then the tool point (n + 2, 3) [m]: a stick figure of the arm."""
        pin.framesForwardKinematics(self.model, self._data, self._q("q", q))
        joints = [self._data.oMi[j].translation for j in range(1, self.model.njoints)]  # type: ignore[attr-defined]
        return np.array([np.zeros(3), *joints, self._data.oMf[self._fid].translation])


def _limits(m: object) -> JointLimits:
    """The URDF's limits, inf where it gives none: urdfdom reads an absent lower and upper as 0 and 0 (a range of
    zero width, which no moving joint has) and Pinocchio gives ±max or inf for a joint without limits; effort and
    velocity 0 mean none."""
    lo = np.array(m.lowerPositionLimit, dtype=np.float64)  # type: ignore[attr-defined]
    hi = np.array(m.upperPositionLimit, dtype=np.float64)  # type: ignore[attr-defined]
    some = np.isfinite(lo) & np.isfinite(hi) & (np.abs(lo) < 1e10) & (np.abs(hi) < 1e10) & ((lo != 0) | (hi != 0))
    inf = np.full(lo.shape, np.inf)

    def rate(given: object) -> Vec:
        v = np.array(given, dtype=np.float64)
        return np.where(np.isfinite(v) & (v > 0.0) & (v < 1e10), v, inf)

    return JointLimits(np.where(some, lo, -inf), np.where(some, hi, inf), rate(m.velocityLimit),  # type: ignore[attr-defined]
                       rate(m.effortLimit))  # type: ignore[attr-defined]


def _reduced(model: object, lock: Sequence[str]) -> object:
    if not lock:
        return model
    ids = []
    for j in lock:
        # "universe" is joint 0, the base: Pinocchio would lock nothing and say nothing
        if not model.existJointName(j) or model.getJointId(j) == 0:  # type: ignore[attr-defined]
            raise ModelError(f"joint {j!r} to lock is not a joint of the model")
        if model.getJointId(j) in ids:  # type: ignore[attr-defined]
            raise ModelError(f"joint {j!r} to lock is named twice")
        ids.append(model.getJointId(j))  # type: ignore[attr-defined]
    return pin.buildReducedModel(model, ids, pin.neutral(model))


def _with_gravity(model: object, gravity: Sequence[float]) -> object:
    g = np.asarray(gravity, dtype=float)
    if g.shape != (3,) or not np.all(np.isfinite(g)):
        raise ConfigError(f"gravity must be 3 finite values [m/s²], got {gravity!r}")
    model.gravity.linear = g  # type: ignore[attr-defined]
    return model
