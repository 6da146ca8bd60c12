"""Arm models through Pinocchio: the planar point-mass arm (an independent check of the closed
form) and any URDF arm, behind the same :class:`~nldamp.model.base.ArmModel` interface.

Pinocchio is an optional dependency (``pip install nldamp[pinocchio]``, package ``pin``).
Task space is the tool frame's (x, y, φ) in the base frame, φ its rotation about the base z axis,
which for a planar arm is the sum of joint angles.
"""

from __future__ import annotations

import numpy as np

from nldamp.errors import ConfigError, ModelError
from nldamp.model.base import DynamicsTerms, TermsModel, Vec
from nldamp.model.planar import PlanarArm

try:
    import pinocchio as pin
except ImportError:  # pragma: no cover - exercised only where pin is absent
    pin = None

#: rows of a 6-D spatial quantity (linear xyz, angular xyz) that make the planar task (x, y, φ_z)
_PLANAR_ROWS = (0, 1, 5)


def _require_pin() -> None:
    if pin is None:
        raise ModelError("Pinocchio is not installed: pip install 'nldamp[pinocchio]' (package 'pin')")


class PinocchioArm(TermsModel):
    """An arm model evaluated by Pinocchio; implements :class:`~nldamp.model.base.ArmModel`."""

    def __init__(self, model: object, tool_frame: str) -> None:
        _require_pin()
        self._model = model
        self._data = model.createData()  # type: ignore[attr-defined]
        if not model.existFrame(tool_frame):  # type: ignore[attr-defined]
            raise ModelError(f"tool frame {tool_frame!r} not in the model")
        self._frame = model.getFrameId(tool_frame)  # type: ignore[attr-defined]
        self._nq = int(model.nq)  # type: ignore[attr-defined]
        q0 = pin.neutral(model)
        pin.framesForwardKinematics(model, self._data, q0)
        R0 = self._data.oMf[self._frame].rotation
        self._yaw0 = float(np.arctan2(R0[1, 0], R0[0, 0]))
        self._upper = np.triu_indices(self._nq, 1)

    @classmethod
    def from_planar(cls, arm: PlanarArm) -> PinocchioArm:
        """The same point-mass arm as ``arm``, built joint by joint (revolute z, masses at link ends)."""
        _require_pin()
        model = pin.Model()
        model.gravity.linear = np.array([0.0, -arm.gravity_accel, 0.0])
        parent, offset = 0, 0.0
        for i, (m, ln) in enumerate(zip(arm.masses, arm.lengths, strict=True)):
            placement = pin.SE3(np.eye(3), np.array([offset, 0.0, 0.0]))
            jid = model.addJoint(parent, pin.JointModelRZ(), placement, f"joint{i + 1}")
            model.appendBodyToJoint(jid, pin.Inertia(m, np.array([ln, 0.0, 0.0]), np.zeros((3, 3))),
                                    pin.SE3.Identity())
            parent, offset = jid, ln
        model.addFrame(pin.Frame("tool", parent, pin.SE3(np.eye(3), np.array([offset, 0.0, 0.0])),
                                 pin.FrameType.OP_FRAME))
        return cls(model, "tool")

    @classmethod
    def from_urdf(cls, path: str, tool_frame: str, gravity: Vec | None = None) -> PinocchioArm:
        """An arm from a URDF file; the planar task uses the tool frame's x, y and yaw. ``gravity``
        [m/s²] in the base frame (URDF has none; Pinocchio's default is −9.81 along z)."""
        _require_pin()
        try:
            model = pin.buildModelFromUrdf(path)
        except (OSError, ValueError, RuntimeError) as exc:
            raise ModelError(f"cannot load URDF {path!r}: {exc}") from exc
        if gravity is not None:
            model.gravity.linear = np.asarray(gravity, dtype=float)
        return cls(model, tool_frame)

    @property
    def n_joints(self) -> int:
        return self._nq

    @property
    def task_dim(self) -> int:
        return 3

    def _q(self, q: Vec) -> Vec:
        arr = np.asarray(q, dtype=float)
        if arr.shape != (self._nq,):
            raise ConfigError(f"expected {self._nq} joint values, got shape {arr.shape}")
        return arr

    def terms(self, q: Vec, qd: Vec) -> DynamicsTerms:
        q, qd = self._q(q), self._q(qd)
        model, data, fid = self._model, self._data, self._frame
        pin.computeAllTerms(model, data, q, qd)  # M (upper triangle), nle = C + G, joint Jacobians
        M = data.M.copy()
        M.T[self._upper] = M[self._upper]  # Pinocchio fills only the upper triangle
        G = pin.computeGeneralizedGravity(model, data, q).copy()
        C = data.nle - G
        pin.forwardKinematics(model, data, q, qd, np.zeros(self._nq))
        pin.updateFramePlacements(model, data)
        world = pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        J6 = np.reshape(pin.computeFrameJacobian(model, data, q, fid, world), (6, self._nq))
        acc = pin.getFrameClassicalAcceleration(model, data, fid, world)
        oMf = data.oMf[fid]
        R = oMf.rotation
        # φ must not wrap at ±π: take the branch nearest yaw(0) + Σq, which is exact for a chain of
        # parallel z joints (a planar arm) and a deterministic choice of branch for any other arm
        yaw = float(np.arctan2(R[1, 0], R[0, 0]))
        near = self._yaw0 + float(np.sum(q))
        yaw = near + float(np.remainder(yaw - near + np.pi, 2 * np.pi) - np.pi)
        pose = np.array([oMf.translation[0], oMf.translation[1], yaw])
        jdqd = np.concatenate([acc.linear, acc.angular])[list(_PLANAR_ROWS)]
        return DynamicsTerms(pose, J6[list(_PLANAR_ROWS), :], jdqd, M, C, G)

