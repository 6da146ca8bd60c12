"""The SE(3) arm of a config file (``[robot] arm = "ur5" | "panda" | "urdf"``, nldamp.app.config): its URDF loaded
while checking, its ``[[robot.joints]]`` tables (drives, and limits that may only narrow the URDF's), and what its
run would refuse (nldamp.app.spatial_build's checks)."""

from __future__ import annotations

from collections.abc import Collection
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from nldamp.app import spatial_build
from nldamp.app.config_keys import Key, check, keyed, table
from nldamp.app.spec import ROBOT_ARMS, RunSpec
from nldamp.errors import ConfigError, NldampError
from nldamp.model.robots import load_robot
from nldamp.model.spatial import SpatialArm
from nldamp.sim.spatial_scenario import periods as spatial_periods

#: the keys of the planar arm, which an SE(3) arm (robot.arm ur5, panda, urdf) refuses: its links are its URDF's
_PLANAR_ROBOT, _PLANAR_JOINT = ("model", "gravity"), ("mass", "length")
#: the joint limits a config may narrow for an SE(3) arm: the URDF's side that is wider (np.greater: a larger value)
_NARROWED = (("tau_max", "effort", 1), ("qd_max", "velocity", 1), ("q_min", "lower", -1), ("q_max", "upper", 1))


@dataclass(frozen=True)
class UrdfArm:
    """A config's SE(3) arm, loaded while checking: its URDF's joints and limits, its start pose."""

    arm: SpatialArm
    names: list[str]
    q0: list[float] | None  #: a named arm's; None: arm = urdf, the task must give it


def urdf_arm(robot: dict[str, Any], given: dict[str, Any], errors: list[str]) -> UrdfArm | None:
    """The SE(3) arm robot.arm names, loaded (None: the planar arm, or a problem added to ``errors``)."""
    name = robot["arm"]
    if name == "paper" or name not in ROBOT_ARMS:
        if "lock" in given:
            errors.append("robot.lock: the locked joints of arm = \"urdf\"; the planar arm has none: drop it")
        return None
    for k in _PLANAR_ROBOT:
        if k in given:
            errors.append(f"robot.{k}: the planar arm's; arm = {name} is in SE(3) (its model its URDF, gravity "
                          f"−9.81 m/s² along the base z): drop it")
    if name == "urdf":
        missing = [k for k in ("urdf", "tool_frame") if k not in given]
        if missing:
            errors.append(f"robot.{missing[0]}: missing: arm = \"urdf\" needs the URDF file (urdf) and its tool "
                          f"frame (tool_frame)")
            return None
        lock = robot["lock"] or []
        if not all(isinstance(x, str) for x in robot["urdf"] + robot["tool_frame"] + "".join(lock)):
            return None  # (a wrong type: its key's error is there)
        try:
            arm = SpatialArm.from_urdf(robot["urdf"], robot["tool_frame"], lock=lock, name=Path(robot["urdf"]).stem)
        except NldampError as exc:
            errors.append(f"robot.urdf: {exc}")
            return None
        return UrdfArm(arm, spatial_build.joint_names(arm), None)
    for k in ("urdf", "tool_frame", "lock"):
        if k in given:
            errors.append(f"robot.{k}: arm = {name} brings its own URDF, tool frame and locked joints "
                          f"(nldamp.model.robots): drop it, or say arm = \"urdf\"")
    try:
        arm, q0 = load_robot(name)
    except NldampError as exc:
        errors.append(f"robot.arm: {exc}")
        return None
    return UrdfArm(arm, spatial_build.joint_names(arm), [float(x) for x in q0])


def urdf_joints(given: list[dict[str, Any]], urdf: UrdfArm, joint_keys: dict[str, Key],
                errors: list[str]) -> list[dict[str, Any]]:
    """An SE(3) arm's joint tables (``joint_keys``: the planar arm's, nldamp.app.config.JOINT): one per URDF joint;
    no mass or length; the limits the URDF's unless narrowed."""
    n, arm = len(given), urdf.arm
    if n != arm.n_joints:
        errors.append(f"robot.joints: {n} [[robot.joints]] tables for the {arm.n_joints} joints of {arm.name} "
                      f"({', '.join(urdf.names)}): one per joint, from the base out")
    keys = {k: replace(v, required=False) for k, v in joint_keys.items()}
    lim = arm.limits
    joints = []
    for i, j in enumerate(given):
        where = f"robot.joints[{i}]"
        defaults: dict[str, Any] = {"node": i + 1, "stop_damping": spatial_build.STOP_DAMPING}
        if i < arm.n_joints:
            defaults |= {"name": urdf.names[i], "tau_max": float(lim.tau_max[i]), "qd_max": float(lim.qd_max[i]),
                         "q_min": float(lim.q_min[i]), "q_max": float(lim.q_max[i])}
        values = table(where, keys, j, n, defaults, errors)
        for k in _PLANAR_JOINT:
            if k in j:
                errors.append(f"{where}.{k}: the planar arm's link; {arm.name}'s links are its URDF's: drop it")
        for k, what, sign in _NARROWED:
            v = j.get(k)
            if i < arm.n_joints and k in j and check(f"{where}.{k}", joint_keys[k], v, n) is None \
                    and sign * float(j[k]) > sign * defaults[k]:
                errors.append(f"{where}.{k} = {v!r} is {'below' if sign < 0 else 'above'} the URDF's {what} limit "
                              f"{defaults[k]:g} of {urdf.names[i]!r} ({arm.name}): a config may narrow the URDF's "
                              f"limits, never widen them")
        joints.append(values)
    return joints


def spatial_errors(spec: RunSpec, set_keys: Collection[str] = ()) -> list[str]:
    """What the SE(3) arm's run would refuse (nldamp.app.build.open_spatial_session's checks, devices aside), each
    under the key of the parameter it names (``set_keys``: the keys the file set; :func:`keyed`)."""
    try:
        spec.controller.law(6)
    except ConfigError as exc:
        return [keyed(exc, "controller", set_keys)]
    try:
        spatial_build.check(spec)
    except ConfigError as exc:
        return [f"robot.arm: {exc}"]
    try:
        scenario = spatial_build.arm_scenario(spec)
    except NldampError as exc:
        return [keyed(exc, "task", set_keys)]
    errors = []
    try:
        period, _ = spatial_periods(scenario, spec.loop.rate or 0.0)
        spatial_build.kalman(spec.sensor, period)
    except ConfigError as exc:
        errors.append(keyed(exc, "sensor", set_keys))
    try:
        problem = spatial_build.limits(spec, scenario).reference_problem(scenario.f_ref)
    except ConfigError as exc:
        errors.append(keyed(exc, "robot.joints", set_keys))
    else:
        if problem:
            errors.append(f"task.force: {problem}")
    return errors
