"""A URDF arm in MuJoCo with exactly the URDF's dynamics, as the reference for the spatial plant.

    python bench/_mujoco_urdf.py          # prints the same-arm check of the UR5 and the Panda

Shared by bench/spatial_plant.py and tests/unit/test_mujoco_urdf.py (which loads this file by path,
as tests/unit/test_mujoco_arm.py does bench/_mujoco_arm.py).

Modelled (:func:`load`): the URDF text with its ``<visual>``, ``<collision>`` and ``<dynamics>``
elements removed (no meshes to find, no joint damping or friction), the ``lock``ed joints turned
``fixed`` (at 0, Pinocchio's neutral: what ``pin.buildReducedModel`` at the neutral does) and a
``<mujoco><compiler/></mujoco>`` extension that keeps the URDF's inertias as written
(``balanceinertia``, ``inertiafromgeom`` off; ``fusestatic`` off so every link stays a body and the
tool's link can carry a site). Then, through MjSpec: joint limits, armature, damping and friction
loss 0; contacts off; classic RK4 at the plant's 0.1 ms step; gravity −9.81 z (the Pinocchio
default); τ enters as ``qfrc_applied``, held between steps.

Contact (``contact``, a :class:`~nldamp.sim.plane_contact.PlaneContact` with d_f = k_τ = μ = 0):
the normal spring as in bench/_mujoco_arm.py, not MuJoCo's collision pipeline — a ``general``
actuator on a site transmission (the tool site against a reference site on the surface, gear = n,
so its length is the penetration d) with affine bias −k_f·d and forcerange (−∞, 0]: exactly
F = k_f·d·n while d > 0 and nothing otherwise.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from collections.abc import Sequence
from pathlib import Path

import mujoco
import numpy as np

from nldamp.model.base import Mat, Vec
from nldamp.model.spatial import SpatialArm
from nldamp.sim.plane_contact import PlaneContact
from nldamp.sim.plant import MAX_STEP

_COMPILER = ('<mujoco><compiler discardvisual="true" balanceinertia="false" inertiafromgeom="false" '
             'fusestatic="false" angle="radian"/></mujoco>')


def urdf_text(path: str | Path, lock: Sequence[str] = ()) -> str:
    """The URDF as MuJoCo should read it (see the module docstring)."""
    root = ET.fromstring(Path(path).read_text())
    for link in root.iter("link"):
        for tag in ("visual", "collision"):
            for el in link.findall(tag):
                link.remove(el)
    names = {j.get("name") for j in root.iter("joint")}
    missing = set(lock) - names
    if missing:
        raise ValueError(f"joints to lock not in the URDF: {sorted(missing)}")
    for joint in root.iter("joint"):
        for el in joint.findall("dynamics"):
            joint.remove(el)
        if joint.get("name") in lock:
            joint.set("type", "fixed")
    root.insert(0, ET.fromstring(_COMPILER))
    return ET.tostring(root, encoding="unicode")


def load(arm: SpatialArm, urdf: str | Path, lock: Sequence[str] = (), dt: float = MAX_STEP,
         contact: PlaneContact | None = None) -> tuple[mujoco.MjModel, mujoco.MjData]:
    """``urdf`` in MuJoCo, joint for joint the same as ``arm`` (checked by name and order), with a
    site "tool" at ``arm``'s tool frame and optionally the normal spring of ``contact``."""
    spec = mujoco.MjSpec.from_string(urdf_text(urdf, lock))
    spec.option.timestep = dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_RK4
    spec.option.gravity = np.array(arm.model.gravity.linear)
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_CONTACT
    for j in spec.joints:
        j.limited = mujoco.mjtLimited.mjLIMITED_FALSE
        j.armature = j.frictionloss = 0.0
        j.damping = np.zeros_like(j.damping)      # (MuJoCo ≥ 4: a vector of coefficients)
        j.stiffness = np.zeros_like(j.stiffness)
    frame = arm.model.frames[arm.model.getFrameId(arm.tool_frame)]
    # the tool frame's link is a body (fusestatic off); a frame that is no link sits on its joint's body
    link = arm.tool_frame if any(b.name == arm.tool_frame for b in spec.bodies) else None
    if link is not None:
        spec.body(link).add_site(name="tool")
    else:
        body = spec.body(_joint_body(spec, arm.model.names[frame.parentJoint]))
        quat = np.empty(4)
        mujoco.mju_mat2Quat(quat, np.array(frame.placement.rotation).ravel())
        body.add_site(name="tool", pos=np.array(frame.placement.translation), quat=quat)
    if contact is not None:
        if contact.d_f or contact.k_tau or contact.mu:
            raise ValueError("the MuJoCo reference models the normal spring only: d_f = k_tau = mu = 0")
        spec.worldbody.add_site(name="surface", pos=np.array(contact.point))
        spec.add_actuator(name="normal_spring", trntype=mujoco.mjtTrn.mjTRN_SITE, target="tool",
                          refsite="surface", gear=[*contact.normal, 0.0, 0.0, 0.0],
                          gaintype=mujoco.mjtGain.mjGAIN_FIXED, gainprm=[0.0] * 10,
                          biastype=mujoco.mjtBias.mjBIAS_AFFINE, biasprm=[0.0, -contact.k_f] + [0.0] * 8,
                          forcelimited=mujoco.mjtLimited.mjLIMITED_TRUE,
                          forcerange=[-1e12, 0.0])
    model = spec.compile()
    ours = [arm.model.names[j] for j in range(1, arm.model.njoints)]
    theirs = [model.joint(j).name for j in range(model.njnt)]
    if ours != theirs:
        raise ValueError(f"MuJoCo's joints {theirs} are not the arm's {ours}")
    return model, mujoco.MjData(model)


def _joint_body(spec: mujoco.MjSpec, joint: str) -> str:
    for b in spec.bodies:
        if any(j.name == joint for j in b.joints):
            return str(b.name)
    raise ValueError(f"no body carries joint {joint!r}")


def mass_matrix(model: mujoco.MjModel, data: mujoco.MjData, q: Vec) -> Mat:
    """MuJoCo's dense M(q) (mj_forward, then mj_fullM); leaves data at (q, q̇ = 0)."""
    data.qpos[:], data.qvel[:] = q, 0.0
    mujoco.mj_forward(model, data)
    M = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, M)
    return M


def bias(model: mujoco.MjModel, data: mujoco.MjData, q: Vec, qd: Vec) -> Vec:
    """MuJoCo's qfrc_bias = C(q, q̇) + G(q) at (q, q̇)."""
    data.qpos[:], data.qvel[:] = q, qd
    mujoco.mj_forward(model, data)
    return np.array(data.qfrc_bias)


def _rel(a: np.ndarray, b: np.ndarray) -> float:
    """max |a − b| / max |b|: relative to the size of the reference, not entry by entry."""
    return float(np.max(np.abs(a - b)) / np.max(np.abs(b)))


def same_arm_check(arm: SpatialArm, urdf: str | Path, lock: Sequence[str] = (), samples: int = 100,
                   seed: int = 0) -> dict[str, float]:
    """Max relative differences of M and C + G, MuJoCo against Pinocchio (``arm.terms``), at random
    (q, q̇) with q within the joint limits (±π where none) and q̇ ∈ [−2, 2] rad/s."""
    model, data = load(arm, urdf, lock)
    rng = np.random.default_rng(seed)
    lo, hi = np.maximum(arm.limits.q_min, -np.pi), np.minimum(arm.limits.q_max, np.pi)
    dM = dCG = 0.0
    for _ in range(samples):
        q, qd = rng.uniform(lo, hi), rng.uniform(-2.0, 2.0, arm.n_joints)
        t = arm.terms(q, qd)
        dM = max(dM, _rel(mass_matrix(model, data, q), t.mass))
        dCG = max(dCG, _rel(bias(model, data, q, qd), t.nle))
    return {"mass_matrix_max_rel": dM, "bias_max_rel": dCG}


def robot(name: str) -> tuple[SpatialArm, str, tuple[str, ...], Vec]:
    """(arm, URDF path, locked joints, q0) of "ur5" or "panda" from example-robot-data."""
    import example_robot_data as erd  # the robots extra

    if name == "ur5":
        path, tool, lock = erd.load("ur5").urdf, "tool0", ()
        q0 = np.array([0.0, -np.pi / 2, np.pi / 2, -np.pi / 2, -np.pi / 2, 0.0])
    elif name == "panda":
        path, tool, lock = erd.load("panda").urdf, "panda_hand_tcp", ("panda_finger_joint1", "panda_finger_joint2")
        q0 = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, np.pi / 4])
    else:
        raise ValueError(f"robot must be ur5 or panda, got {name!r}")
    return SpatialArm.from_urdf(path, tool, lock=lock, name=name), str(path), lock, q0


def main() -> None:
    print(f"MuJoCo {mujoco.__version__}: URDF arms against Pinocchio at 100 random (q, q̇)")
    for name in ("ur5", "panda"):
        arm, path, lock, _ = robot(name)
        chk = same_arm_check(arm, path, lock)
        print(f"  {name:6s} M max rel diff {chk['mass_matrix_max_rel']:.2e}, "
              f"C+G (qfrc_bias) max rel diff {chk['bias_max_rel']:.2e}")


if __name__ == "__main__":
    main()
