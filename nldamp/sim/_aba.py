"""A compiled articulated-body algorithm for trees of revolute and prismatic joints, with the plane
contact's wrench applied at the tool point: what makes :mod:`nldamp.sim.spatial_plant` fast.

Featherstone's ABA in the world frame (as Pinocchio's own ``aba`` does): every spatial quantity is
expressed at the base origin in base axes, so velocities, bias accelerations and articulated
inertias pass from a body to its parent by plain addition, with no 6 × 6 transform per joint; the
one rotation per body is that of its inertia into the base axes. Spatial vectors are (linear;
angular) as in Pinocchio. The result equals ``pin.aba(model, data, q, q̇, τ, fext)`` with fext the
contact reaction −F_s at the tool point (tests/unit/test_spatial_plant.py checks to 1e-12).

:class:`Chain` extracts the constant parameters from a ``pin.Model``: per joint its parent, its
placement in the parent, its axis, kind, armature and body inertia; gravity; the tool frame's joint
and placement. Joints of other kinds (spherical, planar, free-flyer, helical, mimic) are refused.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from nldamp._jit import jit
from nldamp.errors import ModelError
from nldamp.model.base import Mat, Vec
from nldamp.sim.plane_contact import plane_wrench_into

try:
    import pinocchio as pin
except ImportError:  # pragma: no cover - exercised only where pin is absent
    pin = None

_REVOLUTE = {"JointModelRX", "JointModelRY", "JointModelRZ", "JointModelRevoluteUnaligned"}
_PRISMATIC = {"JointModelPX", "JointModelPY", "JointModelPZ", "JointModelPrismaticUnaligned"}


#: :meth:`Chain.kernel_args`: parent, rot, pos, axis, prismatic, armature, mass, com, inertia, gravity,
#: tool_joint, tool_rot, tool_pos
ChainArgs = tuple[np.ndarray, Mat, Mat, Mat, np.ndarray, Vec, Vec, Mat, Mat, Vec, int, Mat, Vec]


@dataclass(frozen=True)
class Chain:
    """The constant parameters of a tree of 1-DOF joints (index i = Pinocchio joint i + 1)."""

    parent: np.ndarray   #: (n,) int64: the parent joint's index, −1 for the base
    rot: Mat             #: (n, 3, 3) the joint's placement in its parent: rotation
    pos: Mat             #: (n, 3) … and translation [m]
    axis: Mat            #: (n, 3) unit axis in the joint frame
    prismatic: np.ndarray  #: (n,) int64: 1 for a prismatic joint, 0 for a revolute one
    armature: Vec        #: (n,) rotor inertia added to the joint [kg m² or kg]
    mass: Vec            #: (n,) body mass [kg]
    com: Mat             #: (n, 3) centre of mass in the joint frame [m]
    inertia: Mat         #: (n, 3, 3) rotational inertia about the centre of mass, joint axes [kg m²]
    gravity: Vec         #: (3,) [m/s²], base axes
    tool_joint: int      #: the tool frame's parent joint (index as above)
    tool_rot: Mat        #: (3, 3) the tool frame in its joint's frame
    tool_pos: Vec        #: (3,) [m]

    @classmethod
    def from_model(cls, model: object, tool_frame: str) -> Chain:
        m = model
        n = int(m.njoints) - 1  # type: ignore[attr-defined]
        parent, kind = np.empty(n, dtype=np.int64), np.empty(n, dtype=np.int64)
        rot, pos, axis = np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 3))
        mass, com, inertia = np.empty(n), np.empty((n, 3)), np.empty((n, 3, 3))
        armature = np.empty(n)
        data = m.createData()  # type: ignore[attr-defined]
        q = pin.neutral(m)
        for j in range(1, n + 1):
            jm, name = m.joints[j], m.names[j]  # type: ignore[attr-defined]
            short = jm.shortname()
            if short not in _REVOLUTE | _PRISMATIC or jm.nv != 1 or jm.idx_v != j - 1:
                raise ModelError(f"joint {name!r} is a {short}: the spatial plant takes revolute and prismatic "
                                 "joints only, one degree of freedom each, in Pinocchio's order")
            # the motion subspace S in the joint's own frame: its LOCAL Jacobian column
            S = np.array(pin.computeJointJacobian(m, data, q, j))[:, j - 1]
            kind[j - 1] = 1 if short in _PRISMATIC else 0
            axis[j - 1] = S[:3] if kind[j - 1] else S[3:]
            parent[j - 1] = int(m.parents[j]) - 1  # type: ignore[attr-defined]
            placement, body = m.jointPlacements[j], m.inertias[j]  # type: ignore[attr-defined]
            rot[j - 1], pos[j - 1] = placement.rotation, placement.translation
            mass[j - 1], com[j - 1], inertia[j - 1] = body.mass, body.lever, body.inertia
            armature[j - 1] = float(m.armature[j - 1])  # type: ignore[attr-defined]
        fid = int(m.getFrameId(tool_frame))  # type: ignore[attr-defined]
        frame = m.frames[fid]  # type: ignore[attr-defined]
        return cls(parent, rot, pos, axis, kind, armature, mass, com, inertia,
                   np.array(m.gravity.linear, dtype=np.float64),  # type: ignore[attr-defined]
                   int(frame.parentJoint) - 1, np.array(frame.placement.rotation),
                   np.array(frame.placement.translation))

    def kernel_args(self) -> ChainArgs:
        """The arguments of :func:`aba_into` after (q, q̇, τ, contact)."""
        return (self.parent, self.rot, self.pos, self.axis, self.prismatic, self.armature, self.mass, self.com,
                self.inertia, self.gravity, self.tool_joint, self.tool_rot, self.tool_pos)


Work = tuple[Mat, Mat, Mat, Mat, Mat, Mat, Mat, Mat, Vec, Vec, Mat, Mat]


@jit
def workspace(n: int) -> Work:
    """Scratch of :func:`aba_into`: oR, op, S, v, c, IA, pA, U, D, u, tool (R | p | v | ω rows) and
    the first pass's small temporaries (Rq | liR | Iw | lip, cw, ax | h), allocated once per run."""
    return (np.empty((n, 3, 3)), np.empty((n, 3)), np.empty((n, 6)), np.empty((n, 6)), np.empty((n, 6)),
            np.empty((n, 6, 6)), np.empty((n, 6)), np.empty((n, 6)), np.empty(n), np.empty(n), np.empty((6, 3)),
            np.empty((14, 3)))


@jit
def _mul33(A: Mat, B: Mat, out: Mat) -> None:
    """out = A B for 3 × 3 (explicit: numba's @ goes through BLAS, slow at this size)."""
    for r in range(3):
        a0, a1, a2 = A[r, 0], A[r, 1], A[r, 2]
        for s in range(3):
            out[r, s] = a0 * B[0, s] + a1 * B[1, s] + a2 * B[2, s]


@jit
def _mul3(A: Mat, x: Vec, out: Vec) -> None:
    """out = A x for 3 × 3 A."""
    x0, x1, x2 = x[0], x[1], x[2]
    for r in range(3):
        out[r] = A[r, 0] * x0 + A[r, 1] * x1 + A[r, 2] * x2


@jit
def _cross_into(a0: float, a1: float, a2: float, b0: float, b1: float, b2: float,
                out: Vec, k: int) -> None:
    """out[k:k+3] = a × b."""
    out[k] = a1 * b2 - a2 * b1
    out[k + 1] = a2 * b0 - a0 * b2
    out[k + 2] = a0 * b1 - a1 * b0


@jit
def _kinematics(q: Vec, qd: Vec, parent: np.ndarray, rot: Mat, pos: Mat, axis: Mat, prismatic: np.ndarray,
                mass: Vec, com: Mat, inertia: Mat, work: Work) -> None:
    """ABA's first pass: placements, motion subspaces, velocities, bias accelerations, body inertias
    and bias forces, all in the world frame. One function on purpose: split into helpers (placement,
    body inertia) the plant measured 10–25 % slower (array arguments passed per call)."""
    oR, op, S, v, c, IA, pA = work[0], work[1], work[2], work[3], work[4], work[5], work[6]
    tmp = work[11]
    Rq, liR, Iw, T = tmp[0:3], tmp[3:6], tmp[6:9], tmp[9:12]
    lip, cw, ax, h = tmp[12], tmp[13], work[10][4], work[10][5]  # tool rows 4, 5 are free until the tool
    for i in range(q.shape[0]):
        x, y, z = axis[i, 0], axis[i, 1], axis[i, 2]
        if prismatic[i]:
            liR[:, :] = rot[i]
            for r in range(3):
                lip[r] = pos[i, r] + (rot[i, r, 0] * x + rot[i, r, 1] * y + rot[i, r, 2] * z) * q[i]
        else:  # Rodrigues: R = I + sin q K + (1 − cos q) K², K = [axis]×
            s, t = math.sin(q[i]), 1.0 - math.cos(q[i])
            Rq[0, 0], Rq[0, 1], Rq[0, 2] = 1.0 - t * (y * y + z * z), t * x * y - s * z, t * x * z + s * y
            Rq[1, 0], Rq[1, 1], Rq[1, 2] = t * x * y + s * z, 1.0 - t * (x * x + z * z), t * y * z - s * x
            Rq[2, 0], Rq[2, 1], Rq[2, 2] = t * x * z - s * y, t * y * z + s * x, 1.0 - t * (x * x + y * y)
            _mul33(rot[i], Rq, liR)
            for r in range(3):
                lip[r] = pos[i, r]
        k = parent[i]
        if k < 0:
            oR[i, :, :] = liR
            op[i, :] = lip
            v[i, :] = 0.0
        else:
            _mul33(oR[k], liR, oR[i])
            _mul3(oR[k], lip, op[i])
            for r in range(3):
                op[i, r] += op[k, r]
            v[i, :] = v[k]
        _mul3(oR[i], axis[i], ax)
        Si, vi, ci = S[i], v[i], c[i]
        if prismatic[i]:
            Si[0], Si[1], Si[2], Si[3], Si[4], Si[5] = ax[0], ax[1], ax[2], 0.0, 0.0, 0.0
        else:  # a turn about the axis through op: v_O = op × axis
            _cross_into(op[i, 0], op[i, 1], op[i, 2], ax[0], ax[1], ax[2], Si, 0)
            Si[3], Si[4], Si[5] = ax[0], ax[1], ax[2]
        w = qd[i]
        for r in range(6):
            vi[r] += Si[r] * w
        # c = v × (S q̇) (motion cross product: (ω × v_j + v × ω_j, ω × ω_j))
        _cross_into(vi[3], vi[4], vi[5], Si[0] * w, Si[1] * w, Si[2] * w, ci, 0)
        _cross_into(vi[0], vi[1], vi[2], Si[3] * w, Si[4] * w, Si[5] * w, h, 0)
        ci[0] += h[0]
        ci[1] += h[1]
        ci[2] += h[2]
        _cross_into(vi[3], vi[4], vi[5], Si[3] * w, Si[4] * w, Si[5] * w, ci, 3)
        # the body's spatial inertia at the world origin: [[m I, −m[c]×], [m[c]×, I_c − m[c]×[c]×]]
        m = mass[i]
        _mul3(oR[i], com[i], cw)
        for r in range(3):
            cw[r] += op[i, r]
        _mul33(oR[i], inertia[i], T)
        for r in range(3):  # Iw = T oRᵀ
            for s_ in range(3):
                Iw[r, s_] = T[r, 0] * oR[i, s_, 0] + T[r, 1] * oR[i, s_, 1] + T[r, 2] * oR[i, s_, 2]
        Y = IA[i]
        cx, cy, cz = cw[0], cw[1], cw[2]
        mx, my, mz = m * cx, m * cy, m * cz
        Y[0, 0], Y[0, 1], Y[0, 2], Y[0, 3], Y[0, 4], Y[0, 5] = m, 0.0, 0.0, 0.0, mz, -my
        Y[1, 0], Y[1, 1], Y[1, 2], Y[1, 3], Y[1, 4], Y[1, 5] = 0.0, m, 0.0, -mz, 0.0, mx
        Y[2, 0], Y[2, 1], Y[2, 2], Y[2, 3], Y[2, 4], Y[2, 5] = 0.0, 0.0, m, my, -mx, 0.0
        for r in range(3):
            for s_ in range(3):
                Y[3 + r, s_] = Y[s_, 3 + r]
        Y[3, 3], Y[4, 4], Y[5, 5] = Iw[0, 0] + my * cy + mz * cz, Iw[1, 1] + mx * cx + mz * cz, \
            Iw[2, 2] + mx * cx + my * cy
        Y[3, 4] = Y[4, 3] = Iw[0, 1] - mx * cy
        Y[3, 5] = Y[5, 3] = Iw[0, 2] - mx * cz
        Y[4, 5] = Y[5, 4] = Iw[1, 2] - my * cz
        # the bias force v ×* (Y v) = (ω × f, ω × n + v × f), with (f, n) = Y v
        f0 = m * vi[0] + mz * vi[4] - my * vi[5]
        f1 = m * vi[1] - mz * vi[3] + mx * vi[5]
        f2 = m * vi[2] + my * vi[3] - mx * vi[4]
        n0 = Y[3, 0] * vi[0] + Y[3, 1] * vi[1] + Y[3, 2] * vi[2] + Y[3, 3] * vi[3] + Y[3, 4] * vi[4] + Y[3, 5] * vi[5]
        n1 = Y[4, 0] * vi[0] + Y[4, 1] * vi[1] + Y[4, 2] * vi[2] + Y[4, 3] * vi[3] + Y[4, 4] * vi[4] + Y[4, 5] * vi[5]
        n2 = Y[5, 0] * vi[0] + Y[5, 1] * vi[1] + Y[5, 2] * vi[2] + Y[5, 3] * vi[3] + Y[5, 4] * vi[4] + Y[5, 5] * vi[5]
        pAi = pA[i]
        _cross_into(vi[3], vi[4], vi[5], f0, f1, f2, pAi, 0)
        _cross_into(vi[3], vi[4], vi[5], n0, n1, n2, pAi, 3)
        _cross_into(vi[0], vi[1], vi[2], f0, f1, f2, h, 0)
        pAi[3] += h[0]
        pAi[4] += h[1]
        pAi[5] += h[2]


@jit
def aba_into(q: Vec, qd: Vec, tau: Vec, cp: Vec, parent: np.ndarray, rot: Mat, pos: Mat, axis: Mat,
             prismatic: np.ndarray, armature: Vec, mass: Vec, com: Mat, inertia: Mat, gravity: Vec,
             tool_joint: int, tool_rot: Mat, tool_pos: Vec, work: Work, qdd: Vec, wrench: Vec) -> None:
    """q̈ of M q̈ + C + G = τ − Jᵀ F_s into ``qdd``, F_s (the plane contact ``cp`` at the tool) into
    ``wrench``; ``work`` from :func:`workspace`, whose entry 10 keeps the tool's R, p, v, ω."""
    S, v, c, IA, pA, U, D, u, tool = work[2], work[3], work[4], work[5], work[6], work[7], work[8], work[9], \
        work[10]
    n = q.shape[0]
    _kinematics(q, qd, parent, rot, pos, axis, prismatic, mass, com, inertia, work)
    # the tool: pose, the velocity of its point (v_O + ω × p), the contact wrench there
    j = tool_joint
    oRj, vj = work[0][j], v[j]
    _mul33(oRj, tool_rot, tool[0:3])
    p = tool[3]
    _mul3(oRj, tool_pos, p)
    for r in range(3):
        p[r] += work[1][j, r]
    tool[4, 0] = vj[0] + vj[4] * p[2] - vj[5] * p[1]
    tool[4, 1] = vj[1] + vj[5] * p[0] - vj[3] * p[2]
    tool[4, 2] = vj[2] + vj[3] * p[1] - vj[4] * p[0]
    tool[5, 0], tool[5, 1], tool[5, 2] = vj[3], vj[4], vj[5]
    plane_wrench_into(tool[0:3], p, tool[4], cp, wrench)
    # the reaction −F_s on the arm, as a force at the world origin: pA −= f_ext = (−F, −τ − p × F)
    F = wrench
    pA[j, 0] += F[0]
    pA[j, 1] += F[1]
    pA[j, 2] += F[2]
    pA[j, 3] += F[3] + p[1] * F[2] - p[2] * F[1]
    pA[j, 4] += F[4] + p[2] * F[0] - p[0] * F[2]
    pA[j, 5] += F[5] + p[0] * F[1] - p[1] * F[0]
    for i in range(n - 1, -1, -1):  # second pass: articulated inertias towards the base
        # (plain 2-D indexing, no row views: a view costs a reference count in the loop)
        dU = du = 0.0
        for r in range(6):
            acc = 0.0
            for s in range(6):
                acc += IA[i, r, s] * S[i, s]
            U[i, r] = acc
            dU += S[i, r] * acc
            du += S[i, r] * pA[i, r]
        D[i] = dU + armature[i]
        u[i] = tau[i] - du
        k = parent[i]
        if k >= 0:
            Uc = 0.0
            for r in range(6):
                Uc += U[i, r] * c[i, r]
            inv = 1.0 / D[i]
            for r in range(6):
                a_r = U[i, r] * inv
                Ic = 0.0
                for s in range(6):
                    IA[k, r, s] += IA[i, r, s] - a_r * U[i, s]
                    Ic += IA[i, r, s] * c[i, s]
                pA[k, r] += pA[i, r] + Ic + a_r * (u[i] - Uc)
    a = c  # third pass: accelerations from the base out, in place of the bias accelerations
    for i in range(n):
        k = parent[i]
        if k >= 0:
            for r in range(6):
                a[i, r] += a[k, r]
        else:  # the base accelerates against gravity
            a[i, 0] -= gravity[0]
            a[i, 1] -= gravity[1]
            a[i, 2] -= gravity[2]
        Ua = 0.0
        for r in range(6):
            Ua += U[i, r] * a[i, r]
        qdd[i] = (u[i] - Ua) / D[i]
        for r in range(6):
            a[i, r] += S[i, r] * qdd[i]
