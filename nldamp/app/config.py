"""``nldamp run --config FILE``: the service's TOML file, checked before anything starts.

One table per part — ``[robot]``, ``[backend]``, ``[zenoh]``, ``[can]``, ``[controller]``,
``[task]``, ``[limits]``, ``[loop]``, ``[telemetry]``, ``[logging]`` — with the keys of
:data:`SCHEMA` (each with its type, default, bounds and meaning). :func:`load` reads a file and
returns a :class:`RunConfig` or raises one ConfigError listing *every* problem, each naming the
key, the bad value and what is allowed; unknown tables and keys are errors. The file says the
same :class:`~nldamp.app.spec.RunSpec` as ``nldamp run``'s flags (:attr:`RunConfig.spec`), so both
run one path.
:func:`example` writes a commented file for a backend (the ones in ``deploy/`` are its output).
What a reload (SIGHUP) may change without a restart: :data:`RELOADABLE`.
"""

from __future__ import annotations

import json
import math
import os
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nldamp.app.build import paper_limits
from nldamp.app.config_arm import UrdfArm, spatial_errors, urdf_arm, urdf_joints
from nldamp.app.config_keys import Key, check, keyed, show, table
from nldamp.app.spec import (
    BACKENDS,
    LOG_LEVELS,
    MODELS,
    ROBOT_ARMS,
    VARIANTS,
    BackendSpec,
    CanSpec,
    ControllerSpec,
    JointSpec,
    LimitsSpec,
    LoggingSpec,
    LoopSpec,
    RobotSpec,
    RunSpec,
    SensorSpec,
    TaskSpec,
    TelemetrySpec,
    ZenohSpec,
)
from nldamp.control.controller import PRESETS
from nldamp.errors import ConfigError, NldampError
from nldamp.ft.filters import DEFAULT_ACCEL_PSD, EXAMPLE_NOISE_STD_TASK
from nldamp.hal.can.config import EXAMPLE_SCALE
from nldamp.hal.can.frame import INT16_MAX
from nldamp.hal.can.scaling import JointScale
from nldamp.hal.zenoh.session import is_loopback
from nldamp.hal.zenoh.wire import MAX_ROBOT_ID, check_robot_id
from nldamp.runtime.safety import DIRECTION_CONE, OVERSHOOT_MARGIN, stop_problem
from nldamp.sim.scenario import Scenario, periods

MAX_JOINTS = 12
MAX_BUSES = 8
MAX_FILE = 1 << 20  #: the largest config file read [bytes]
TURN = 2.0 * math.pi


#: a gain override: one value, or one per task axis — x, y, φ of the planar arm, x, y, z, rx, ry, rz of an SE(3) arm's
#: task frame (which one the arm takes is checked with the rest of its run)
_GAIN_SIZES, _GAIN_AXES = (1, 3, 6), "x, y, φ of the planar arm; x, y, z, rx, ry, rz of an SE(3) arm"

#: the paper's study: its arm (Section IV), start pose and F_r direction (docs/study.md)
_PAPER = Scenario()
_PAPER_JOINTS = [{"name": name, "mass": m, "length": ln} for name, m, ln in zip(
    ("shoulder", "elbow", "wrist"), _PAPER.arm.masses, _PAPER.arm.lengths, strict=True)]

#: the keys of each ``[[robot.joints]]`` table: the link, its drive (backend can) and its limits
JOINT: dict[str, Key] = {
    "name": Key("str", None, "how errors and logs name the joint", max_len=64),
    "mass": Key("float", None, "arm = paper: point mass at the end of the link [kg] (the simulated arm; the "
                "controller's with model = planar): at least 0.1 kg, a link that carries a drive", low=0.1, high=1e4,
                required=True),
    "length": Key("float", None, "arm = paper: link length [m]", low=0, above=True, high=10.0, required=True),
    "node": Key("int", None, "CiA 402 node id of the joint's drive (default: the joint's number)", low=1, high=127),
    "bus": Key("int", 0, "bus index of the drive: an index into can.channels", low=0, high=MAX_BUSES - 1),
    "rated_torque": Key("float", EXAMPLE_SCALE.rated_torque, "joint torque at 1000 ‰ [N m]: 0x6076 × gear × "
                        "efficiency (checked against the drive)", low=0, above=True, high=1e5),
    "counts_per_rev": Key("int", int(EXAMPLE_SCALE.counts_per_rev), "encoder counts per motor revolution", low=0,
                          above=True, high=2**32),
    "gear_ratio": Key("float", EXAMPLE_SCALE.gear_ratio, "motor revolutions per joint revolution", low=0, above=True,
                        high=1e4),
    "efficiency": Key("float", 1.0, "the gear's torque efficiency", low=0, above=True, high=1.0),
    "direction": Key("int", 1, "+1, or -1 when positive joint motion is negative on the drive", choices=(1, -1)),
    "offset": Key("float", 0.0, "joint angle at encoder count 0 [rad]", low=-TURN, high=TURN),
    "tau_max": Key("float", None, "torque limit [N m], at most what the drive's target torque can carry, "
                   "32.767 × rated_torque (the default; a URDF arm: its effort, which this may only lower)", low=0,
                   above=True),
    "qd_max": Key("float", 5.0, "speed limit [rad/s] (a URDF arm: its velocity, which this may only lower)", low=0,
                  above=True, high=100.0),
    "q_min": Key("float", -math.pi, "angle range, lower end [rad] (within a turn each way; a URDF arm: its lower "
                 "limit, which this may only raise)", low=-TURN, high=TURN),
    "q_max": Key("float", math.pi, "angle range, upper end [rad] (a URDF arm: its upper limit, which this may only "
                 "lower)", low=-TURN, high=TURN),
    "stop_damping": Key("float", None, "joint damping of the safe stop [N m s/rad] (default 200, 100, 20 for the "
                        "first three joints of an arm of up to three, else 50; a URDF arm: 20)", low=0, above=True,
                        high=1e5),
}

SCHEMA: dict[str, dict[str, Key]] = {
    "robot": {
        "id": Key("str", "arm", "robot id: one segment of the Zenoh key expressions", max_len=MAX_ROBOT_ID),
        "arm": Key("str", "paper", "paper: the planar arm of the joints' masses and lengths (the paper's task); "
                   "ur5, panda: a named URDF arm in SE(3) on a table (docs/se3.md); urdf: the SE(3) arm of the file "
                   "urdf at tool_frame", choices=ROBOT_ARMS),
        "model": Key("str", "planar", "arm = paper: the controller's arm model, planar (closed form, from the joints' "
                     "masses and lengths) or urdf (Pinocchio)", choices=MODELS),
        "urdf": Key("str", "", "model = urdf: the URDF file (joints about its base z: the planar task); arm = urdf: "
                    "the SE(3) arm's", max_len=4096),
        "tool_frame": Key("str", "tool", "model = urdf: the frame whose x, y, yaw are the task; arm = urdf: the "
                          "tool frame (the task's point and axes)"),
        "lock": Key("strs", None, "arm = urdf: joints held at their neutral value (e.g. a gripper's fingers)",
                    axes="joint names", max_len=64),
        "gravity": Key("float", 9.81, "arm = paper: gravity along −y of the base frame [m/s²] (SE(3): −9.81 along "
                       "z)", low=0, high=50.0),
    },
    "backend": {
        "kind": Key("str", "sim", "where the arm is", choices=BACKENDS),
        "ideal": Key("bool", False, "exact sensor, no filter, F_r stepped (simulation studies)"),
        "seed": Key("int", 0, "seed of the simulated sensor noise (sim)", low=0, high=2**63 - 1),
    },
    "zenoh": {
        "connect": Key("str", "tcp/127.0.0.1:7447", "the simulator's endpoint (kind = zenoh)"),
        "config": Key("str", "", "a Zenoh config file for every session (a router, mTLS: deploy/zenoh)",
                      max_len=4096),
    },
    "can": {
        "interface": Key("str", "socketcan", "python-can interface"),
        "channels": Key("strs", ["can0"], "the buses, e.g. [\"can0\", \"can1\"]", sizes=tuple(range(1, MAX_BUSES + 1)),
                        axes="bus names", max_len=15),
        "bitrate": Key("int", 1_000_000, "nominal bit rate, for the bus plan [bit/s]", low=0, above=True,
                       high=1_000_000),
        "sensor_bus": Key("int", 0, "bus index of the ATI sensor", low=0, high=MAX_BUSES - 1),
        "ati_base": Key("int", 0x68, "ATI base CAN id (outside the CANopen ranges)", low=0, hex=True,
                        high=0x7F),
        "response_timeout": Key("float", None, "seconds to wait for a cycle's frames (default half a period)",
                                low=0, above=True, high=10.0),
        "allow_overload": Key("bool", False, "run even if the bus plan's load is above 90 %"),
    },
    "controller": {
        "preset": Key("str", "nonlinear_damping", "force law", choices=tuple(PRESETS)),
        "ka": Key("floats", None, "K_Ap override, one value or one per task axis (> 0)", low=0, above=True,
                  high=1e6, sizes=_GAIN_SIZES, axes=_GAIN_AXES),
        "kv": Key("floats", None, "K_Vp override, one value or one per task axis (≥ 0)", low=0, high=1e6,
                  sizes=_GAIN_SIZES, axes=_GAIN_AXES),
        "alpha": Key("floats", None, "α override, one value or one per task axis (≥ 0)", low=0, high=1e6,
                     sizes=_GAIN_SIZES, axes=_GAIN_AXES),
        "sigma": Key("floats", None, "σ override, one value or one per task axis (> 0)", low=0, above=True,
                     high=100.0, sizes=_GAIN_SIZES, axes=_GAIN_AXES),
        "horizon": Key("floats", None, "h override of the improved law [s], one value or one per task axis (≥ 0)",
                       low=0, high=1.0, sizes=_GAIN_SIZES, axes=_GAIN_AXES),
    },
    "sensor": {
        "rotation": Key("floats", [0.0, 0.0, 0.0], "the sensor frame in the tool frame: roll, pitch, yaw [rad] about "
                        "the fixed x, y, z axes (a URDF origin's rpy)", sizes=(3,), axes="roll, pitch, yaw",
                        low=-TURN, high=TURN),
        "offset": Key("floats", [0.0, 0.0, 0.0], "the sensor's origin in the tool frame [m]", sizes=(3,),
                      axes="x, y, z", low=-1.0, high=1.0),
        "tool_mass": Key("float", 0.0, "the tool the sensor carries [kg]: its weight is removed", low=0,
                         high=100.0),
        "tool_com": Key("floats", [0.0, 0.0, 0.0], "the tool's centre of mass in the sensor frame [m]", sizes=(3,),
                        axes="x, y, z", low=-1.0, high=1.0),
        "noise_std": Key("floats", list(EXAMPLE_NOISE_STD_TASK), "the noise the Kalman filter assumes on F_x, F_y "
                         "[N], τ_z [N m]: std per sample", low=0, above=True, high=1e3, sizes=(3,),
                         axes="F_x, F_y, τ_z"),
        "accel_psd": Key("floats", list(DEFAULT_ACCEL_PSD), "the filter's spectral density of the force's second "
                         "derivative [N²/s³, (N m)²/s³]: larger tracks faster", low=0, above=True, high=1e12,
                         sizes=(3,),
                         axes="F_x, F_y, τ_z"),
    },
    "task": {
        "force": Key("float", 20.0, "|F_r| [N]: × (1 + limits.overshoot_margin) at most limits.max_force", low=0,
                     above=True),
        "direction": Key("floats", [float(x) for x in _PAPER.normal], "F_r's direction in the base frame, into "
                         "the workpiece: (x, y) for the planar arm (default: the paper's study, 0.1 rad off the tool "
                         "at q0); (x, y, z) for an SE(3) arm, the table's inward normal and the task frame's z "
                         "(default: straight down)", sizes=(2, 3),
                         axes="x, y for the planar arm; x, y, z for an SE(3) arm", low=-1e3, high=1e3),
        "q0": Key("floats", list(_PAPER.q0), "the simulators' start pose [rad] (default: the paper's; a named URDF "
                  "arm's own), within the joints' ranges", per_joint=True, low=-TURN, high=TURN),
        "variant": Key("str", "A", "an SE(3) arm's table scenario (docs/se3.md): A, the tool face parallel to the "
                       "table; B, tilted 0.1 rad to it, k_τ = 50 N m/rad, the in-plane moments controlled to 0",
                       choices=VARIANTS),
        "gap": Key("float", 0.05, "tool tip to surface along F_r at the start pose [m] (the simulators' workpiece)",
                   low=0, above=True, high=2.0),
        "stiffness": Key("float", 10_000.0, "the workpiece's contact stiffness k_f [N/m]: the inner loop's speed rule "
                         "ω_p = 5√(k_f / 1 kg), and the simulators' workpiece; at most 1e8, what the plant's 100 µs "
                         "step resolves on a 1 kg tip (ω dt = 1)", low=0, above=True, high=1e8),
        "duration": Key("float", 0.0, "seconds to run; 0: until SIGTERM (the service); a finite run keeps its trace "
                        "for the metrics: at most an hour", low=0, high=3600.0),
    },
    "limits": {
        "max_force": Key("float", 150.0, "contact force |F_xy| (SE(3): |F|) that stops the arm [N]", low=0,
                          above=True, high=1e4),
        "max_moment": Key("float", 20.0, "contact moment |τ_z| (SE(3): |τ|) that stops the arm [N m]", low=0,
                           above=True, high=1e3),
        "overshoot_margin": Key("float", OVERSHOOT_MARGIN, "how far the law may overshoot F_r at impact, as a fraction "
                                "of |F_r|, without reaching max_force: the paper's controller overshoots by 1.2 to "
                                "1.9 (docs/study.md)", low=0, high=10.0),
        "direction_cone": Key("float", DIRECTION_CONE, "how far [rad] a new F_r (a command) may turn from "
                              "task.direction: about a dry steel contact's friction cone", low=0, high=math.pi / 2),
    },
    "loop": {
        "rate": Key("float", 1000.0, "control rate [Hz]: divides the plant rate 10 kHz", low=0, above=True,
                     high=10_000.0),
        "lockstep": Key("bool", False, "simulated time instead of the wall clock (sim, zenoh; can on virtual buses: "
                         "can-sim)"),
        "rt": Key("bool", False, "SCHED_FIFO and mlockall for the control thread (refusals are logged)"),
        "cpu": Key("int", None, "pin the control thread to this CPU (one this process may run on)", low=0,
                    high=4095),
    },
    "telemetry": {
        "enabled": Key("bool", False, "publish telemetry and serve commands over Zenoh"),
        "listen": Key("str", "", "a loopback endpoint to serve them at; empty: through [zenoh] config"),
        "every": Key("int", 10, "publish every N-th cycle", low=1, high=10_000),
    },
    "logging": {
        "level": Key("str", "info", "log level", choices=LOG_LEVELS),
    },
}
#: what SIGHUP applies to a running service; anything else needs a restart
RELOADABLE = {("telemetry", "every"), ("logging", "level")}


@dataclass
class RunConfig:
    values: dict[str, dict[str, Any]]  #: every key, defaults filled in (what a reload compares)
    source: str = "<config>"
    spec: RunSpec = field(init=False)  #: what the file runs

    def __post_init__(self) -> None:
        self.spec = _spec(self.values)

    def get(self, section: str, key: str) -> Any:
        return self.values[section][key]


def _spec(values: dict[str, dict[str, Any]]) -> RunSpec:
    """The run a checked file says: every table a section, as `nldamp run`'s flags would say it."""
    r, b, z, c, ctl, sen, task, lim, loop, tel = (
        values[s] for s in ("robot", "backend", "zenoh", "can", "controller", "sensor", "task", "limits", "loop",
                            "telemetry"))
    joints = r["joints"]

    def each(key: str) -> tuple[Any, ...]:
        return tuple(j[key] for j in joints)

    scales = tuple(JointScale(j["rated_torque"], j["counts_per_rev"], j["gear_ratio"], j["direction"], j["offset"],
                              j["efficiency"]) for j in joints)
    duration = task["duration"]
    return RunSpec(
        robot=RobotSpec(r["id"], tuple(JointSpec(j["mass"], j["length"], j["name"]) for j in joints), r["gravity"],
                        r["model"], r["urdf"], r["tool_frame"], r["arm"], tuple(r["lock"] or ())),
        backend=BackendSpec(b["kind"], b["ideal"], b["seed"]),
        zenoh=ZenohSpec(connect=z["connect"] if b["kind"] == "zenoh" else None, config=z["config"] or None),
        can=CanSpec(c["interface"], tuple(c["channels"]), c["bitrate"], each("node"), each("bus"), c["sensor_bus"],
                    c["ati_base"], c["response_timeout"], c["allow_overload"], scales),
        controller=ControllerSpec(ctl["preset"], ctl["ka"], ctl["kv"], ctl["alpha"], ctl["sigma"], ctl["horizon"]),
        sensor=SensorSpec(sen["rotation"], sen["offset"], sen["tool_mass"], sen["tool_com"], sen["noise_std"],
                          sen["accel_psd"]),
        # duration 0: until stopped; the scenario is then sized by `nldamp run`'s default duration
        task=TaskSpec(task["force"], task["gap"], stiffness=task["stiffness"], duration=duration or TaskSpec.duration,
                      until_stopped=duration == 0, direction=task["direction"], q0=task["q0"],
                      variant=task["variant"]),
        limits=LimitsSpec(lim["max_force"], lim["max_moment"], each("tau_max"), each("qd_max"), each("q_min"),
                          each("q_max"), each("stop_damping"), lim["overshoot_margin"], lim["direction_cone"]),
        loop=LoopSpec(loop["rate"], loop["lockstep"], loop["rt"], loop["cpu"]),
        telemetry=TelemetrySpec(tel["enabled"], tel["listen"] or None, tel["every"]),
        logging=LoggingSpec(values["logging"]["level"]))


#: the config keys that flags set too, each held by a RunSpec as ``spec.<table>.<key>``: :func:`spec_problems` checks
#: them against their Key
_SPEC_KEYS = ("robot.id", "robot.gravity", "backend.seed", "can.channels", "can.bitrate", "can.sensor_bus",
              "can.ati_base", "can.response_timeout", *(f"controller.{g}" for g in ("ka", "kv", "alpha", "sigma",
              "horizon")), "task.force", "task.gap", "task.stiffness", "task.duration", "loop.rate", "loop.cpu",
              "telemetry.every")


def spec_problems(spec: RunSpec, names: Mapping[str, str] | None = None) -> list[str]:
    """What of ``spec`` the config file's keys would refuse (:data:`SCHEMA`: their types and bounds), each named
    ``names[key]`` (a flag) or by its key: a run from flags is bounded as a file is."""
    names = names or {}
    problems = []
    for where in _SPEC_KEYS:
        section, name = where.split(".")
        value = getattr(getattr(spec, section), name)
        if value is None:
            continue  # optional, not given
        k = SCHEMA[section][name]
        if isinstance(value, tuple):
            value = list(value)
        if k.kind == "int" and isinstance(value, float) and value.is_integer():
            value = int(value)  # (a flag's number of a whole quantity, e.g. a bit rate)
        problem = check(f"{names[where]} ({where})" if where in names else where, k, value, spec.robot.n_joints)
        if problem:
            problems.append(problem)
    if spec.backend.kind == "can":
        for i, node in enumerate(spec.can.nodes):
            where = f"robot.joints[{i}].node"
            problem = check(f"{names['robot.joints.node']} ({where})" if "robot.joints.node" in names else where,
                            JOINT["node"], node, spec.robot.n_joints)
            if problem:
                problems.append(problem)
    return problems


def _spec_can(values: dict[str, dict[str, Any]]) -> CanSpec:
    c = values["can"]
    return CanSpec(c["interface"], tuple(c["channels"]))


def _joints(given: Any, errors: list[str], urdf: UrdfArm | None = None) -> list[dict[str, Any]]:
    """The ``[[robot.joints]]`` tables, each with its defaults filled in (the paper's arm if none is given; an
    SE(3) arm's: one table of defaults per URDF joint, its limits the URDF's)."""
    if given is None:
        given = _PAPER_JOINTS if urdf is None else [{} for _ in urdf.names]
    if not isinstance(given, list) or not given or not all(isinstance(j, dict) for j in given):
        errors.append(f"robot.joints: expected one [[robot.joints]] table per joint, got {show(given)}")
        given = _PAPER_JOINTS if urdf is None else [{} for _ in urdf.names]
    if len(given) > MAX_JOINTS:
        errors.append(f"robot.joints: expected at most {MAX_JOINTS} joints, got {len(given)}")
        given = given[:MAX_JOINTS]
    n = len(given)
    if urdf is None:
        damping = paper_limits(n).stop_damping
        joints = [table(f"robot.joints[{i}]", JOINT, j, n, {"node": i + 1, "stop_damping": float(damping[i])},
                         errors) for i, j in enumerate(given)]
    else:
        joints = urdf_joints(given, urdf, JOINT, errors)
    for i, j in enumerate(joints):
        rated = j["rated_torque"]
        peak = JointScale(rated, 1).peak_torque if isinstance(rated, int | float) and rated > 0 else None
        if j["tau_max"] is None:
            j["tau_max"] = peak
        elif peak is not None and isinstance(j["tau_max"], int | float) and j["tau_max"] > peak \
                and (urdf is None or "tau_max" in given[i]):
            errors.append(f"robot.joints[{i}].tau_max = {j['tau_max']!r} N m is above what its drive can be asked for: "
                          f"{INT16_MAX} ‰ of rated_torque {rated!r} N m = {peak:g} N m")
    return joints


def parse(data: dict[str, Any], source: str = "<config>") -> RunConfig:
    """Check a TOML document's tables; a RunConfig, or ConfigError with every problem found."""
    errors: list[str] = []
    for section in data:
        if section not in SCHEMA:
            errors.append(f"[{section}]: unknown table (allowed: {', '.join(SCHEMA)})")
        elif not isinstance(data[section], dict):
            errors.append(f"{section}: expected a table [{section}], got {show(data[section])}")
    robot = data.get("robot", {})
    robot = dict(robot) if isinstance(robot, dict) else {}
    given_joints = robot.pop("joints", None)
    robot_values = table("robot", SCHEMA["robot"], robot, 0, {}, errors)  # (no per-joint key in [robot])
    urdf = urdf_arm(robot_values, robot, errors)
    spatial = robot_values["arm"] != "paper"
    joints = _joints(given_joints, errors, urdf)
    values: dict[str, dict[str, Any]] = {"robot": robot_values}
    for section, keys in SCHEMA.items():
        if section != "robot":
            given = data.get(section, {})
            # an SE(3) arm: the start pose its own (arm = urdf: the file's, required), no planar direction
            defaults = {"q0": urdf.q0 if urdf else None, "direction": None} if spatial and section == "task" else {}
            values[section] = table(section, keys, given if isinstance(given, dict) else {}, len(joints), defaults,
                                    errors)
    values["robot"]["joints"] = joints
    # the keys the file set, by their dotted name (a cross-check's error is headed by the one it is about)
    set_keys = {f"{t}.{k}" for t, table_ in data.items() if isinstance(table_, dict) for k in table_}
    errors += _cross_errors(values, errors, urdf, set_keys)
    if not errors:
        errors += _build_errors(values, set_keys)
    if errors:
        raise ConfigError(f"{source}: {len(errors)} problem{'s' if len(errors) > 1 else ''}:\n  " + "\n  ".join(errors))
    return RunConfig(values, source)


def _cross_errors(values: dict[str, dict[str, Any]], errors: list[str], urdf: UrdfArm | None,
                  set_keys: set[str]) -> list[str]:
    """What the keys say together, each problem under the key it is about; none on a key already wrong."""
    bad = {e.split(":")[0].split("[")[0] for e in errors}
    found: list[str] = []

    def ok(*keys: str) -> bool:
        return not any(k in bad for k in keys)

    joints = values["robot"]["joints"]
    direction = values["task"]["direction"]
    if values["robot"]["arm"] != "paper":
        if ok("task.direction") and direction is not None and (len(direction) != 3 or not any(direction)):
            found.append(f"task.direction: an SE(3) arm's is the table's inward normal (x, y, z) in the base frame, "
                         f"not all 0 (docs/se3.md), got {show(direction)}")
        if urdf is not None and urdf.q0 is None and "task.q0" not in set_keys:
            found.append(f"task.q0: missing: arm = \"urdf\" starts at the file's pose, one angle [rad] per joint "
                         f"({urdf.arm.n_joints})")
    else:
        if ok("task.direction") and len(direction) != 2:
            found.append(f"task.direction: the planar arm's F_r direction is (x, y) in the base frame, got "
                         f"{show(direction)}")
        if len(joints) != len(_PAPER.q0) and "task.q0" not in set_keys:
            found.append(f"task.q0: the paper's start pose is for 3 joints, the robot has {len(joints)}: give its "
                         f"start pose, one angle [rad] per joint")
    if ok("robot.joints"):
        for i, j in enumerate(joints):
            if j["q_min"] >= j["q_max"]:
                found.append(f"robot.joints[{i}].q_min = {j['q_min']!r} is not below q_max = {j['q_max']!r}")
        for what in ("name", "node"):
            given = [j[what] for j in joints if j[what] is not None]
            twice = sorted({x for x in given if given.count(x) > 1}, key=str)
            if twice:
                found.append(f"robot.joints: two joints have the {what} {', '.join(map(repr, twice))}: each needs "
                             f"its own")
        channels = values["can"]["channels"]
        if ok("can.channels") and values["backend"]["kind"] == "can":
            for i, j in enumerate(joints):
                if j["bus"] >= len(channels):
                    found.append(f"robot.joints[{i}].bus = {j['bus']}: can.channels has {len(channels)} bus(es), "
                                 f"0..{len(channels) - 1}")
    if ok("robot.model", "robot.urdf") and values["robot"]["model"] == "urdf" and not values["robot"]["urdf"]:
        found.append("robot.urdf: model = urdf needs the URDF file's path")
    if ok("backend.kind", "loop.lockstep", "can.interface", "can.channels") and values["backend"]["kind"] == "can" \
            and values["loop"]["lockstep"] is True and not _spec_can(values).virtual:
        found.append("loop.lockstep: a real CAN bus runs in real time; lockstep (time moved by the master) is for "
                     "simulated devices on virtual buses (can.interface = \"virtual\", or socketcan vcan*): set it "
                     "false")
    tel, zc = values["telemetry"], values["zenoh"]["config"]
    if tel["enabled"] is True and not tel["listen"] and not zc:
        found.append("telemetry.enabled: needs telemetry.listen (a loopback endpoint) or zenoh.config (a router)")
    if tel["enabled"] is True and isinstance(tel["listen"], str) and tel["listen"] and not is_loopback(tel["listen"]):
        found.append(f"telemetry.listen: {tel['listen']!r} is not a loopback endpoint (tcp/127.0.0.1:PORT); other "
                     f"networks go through zenoh.config")
    if ok("zenoh.config") and zc and not Path(zc).is_file():
        found.append(f"zenoh.config: no file {zc!r}")
    return found


def _build_errors(values: dict[str, dict[str, Any]], set_keys: set[str]) -> list[str]:
    """What the run would refuse although every key is well-formed: build what it builds, devices aside; each
    problem under the key of the parameter it names (:func:`~nldamp.app.config_keys.keyed`)."""
    errors: list[str] = []
    ctrl = values["controller"]
    try:
        check_robot_id(values["robot"]["id"])
    except ConfigError as exc:
        return [f"robot.id: {exc}"]  # (no spec holds such an id)
    if ctrl["horizon"] is not None and PRESETS[ctrl["preset"]].damping.horizon is None:
        return [f"controller.horizon: a gain of the improved law, not of preset {ctrl['preset']!r}; "
                "set controller.preset = \"improved\" or drop it"]  # (no spec holds such a law)
    try:
        spec = _spec(values)
    except ConfigError as exc:
        return [keyed(exc, "sensor", set_keys)]
    errors += spec_problems(spec)  # (the flags' check: here every key has passed its own already)
    errors += spatial_errors(spec, set_keys) if spec.robot.spatial else _planar_errors(spec, set_keys)
    for i, (q, j) in enumerate(zip(values["task"]["q0"], values["robot"]["joints"], strict=True)):
        if not j["q_min"] < q < j["q_max"]:
            errors.append(f"task.q0[{i}] = {q!r} is outside robot.joints[{i}]'s range ({j['q_min']!r}, "
                          f"{j['q_max']!r}): the arm would fault at its first cycle")
    cpu = values["loop"]["cpu"]
    if cpu is not None and cpu not in os.sched_getaffinity(0):
        errors.append(f"loop.cpu: CPU {cpu} is not one this process may run on "
                      f"({', '.join(map(str, sorted(os.sched_getaffinity(0))))})")
    try:
        spec.robot.arm_model()
    except NldampError as exc:
        errors.append(f"robot.urdf: {exc}")
    if spec.limits is not None:
        try:
            spec.limits.safety_limits(spec.robot.n_joints)
        except ConfigError as exc:
            errors.append(keyed(exc, "limits", set_keys))
    if spec.backend.kind == "can":
        try:
            spec.can_config(1.0 / values["loop"]["rate"]).plan(spec.can.buses(), allow_overload=spec.can.allow_overload)
        except (ConfigError, TypeError, ValueError) as exc:
            errors.append(f"can: {exc}")
    return errors


def _planar_errors(spec: RunSpec, set_keys: set[str]) -> list[str]:
    """What the planar arm's run would refuse: its law, scenario, rate, safe stop and force against its limits."""
    errors: list[str] = []
    try:
        spec.controller.law()
    except ConfigError as exc:
        errors.append(keyed(exc, "controller", set_keys))
    try:
        scenario = spec.scenario()
    except ConfigError as exc:
        errors.append(keyed(exc, "task", set_keys))
        return errors
    try:
        period, _ = periods(scenario, spec.loop.rate)
    except ConfigError as exc:
        errors.append(keyed(exc, "loop.rate", set_keys))
        return errors
    try:
        limits = None if spec.limits is None else spec.limits.safety_limits(spec.robot.n_joints)
    except ConfigError:
        limits = None  # (its error is _build_errors')
    if limits is not None:
        problem = limits.reference_problem(scenario.f_ref)
        if problem:
            errors.append(f"task.force: {problem}")
        problem = stop_problem(scenario.arm, np.array(scenario.q0), limits.stop_damping, period)
        if problem:
            errors.append(problem)
    return errors


def load(path: str | Path) -> RunConfig:
    p = Path(path)
    try:
        with p.open("rb") as f:
            raw = f.read(MAX_FILE + 1)
    except OSError as exc:
        raise ConfigError(f"cannot read the config {str(path)!r}: {exc.strerror}") from exc
    if len(raw) > MAX_FILE:
        raise ConfigError(f"{path}: larger than {MAX_FILE} bytes: not a config file")
    try:
        data = tomllib.loads(raw.decode("utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not TOML: {exc}") from exc
    except RecursionError:
        raise ConfigError(f"{path}: not a config file: values nested too deeply") from None
    return parse(data, str(path))


def _toml(k: Key, v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, str):
        return json.dumps(v, ensure_ascii=False)
    if isinstance(v, list):
        return "[" + ", ".join(_toml(k, x) for x in v) + "]"
    if k.hex and isinstance(v, int):
        return f"0x{v:02X}"
    if isinstance(v, float):
        return repr(float(v))  # the shortest text that reads back as the same number
    return repr(v)


def _lines(keys: dict[str, Key], values: dict[str, Any]) -> list[str]:
    """A table's keys, each with its value (or commented out if it has none) and its meaning."""
    lines = []
    for name, k in keys.items():
        v = values.get(name, k.default)
        line = f"{name} = {_toml(k, v)}" if v is not None else f"# {name} = …"
        lines.append(f"{line:<44} # {k.help}")
    return lines


def example(backend: str = "sim") -> str:
    """A commented config for ``backend`` (sim, zenoh, can) with every key at its default: the paper's arm."""
    if backend not in SCHEMA["backend"]["kind"].choices:
        raise ConfigError(f"backend {backend!r} is not one of {', '.join(SCHEMA['backend']['kind'].choices)}")
    override: dict[str, dict[str, Any]] = {"backend": {"kind": backend}}
    buses = [0, 0, 0]
    if backend == "can":  # 3 joints + the sensor at 1 kHz need two 1 Mbit/s buses (docs/can.md: 71 | 69 %)
        buses = [0, 0, 1]
        override.update({"can": {"channels": ["can0", "can1"], "sensor_bus": 1}, "loop": {"rt": True, "cpu": 1}})
    lines = [f"# nldamp run --config FILE — backend {backend}. Written by `nldamp config example --backend "
             f"{backend}`;", "# checked by `nldamp config check FILE`. Keys left out take the defaults shown.", ""]
    damping = paper_limits(len(_PAPER_JOINTS)).stop_damping
    for section, keys in SCHEMA.items():
        lines += [f"[{section}]", *_lines(keys, override.get(section, {})), ""]
        if section == "robot":  # the joints, from the base out
            for i, joint in enumerate(_PAPER_JOINTS):
                given = {**joint, "node": i + 1, "bus": buses[i], "tau_max": EXAMPLE_SCALE.peak_torque,
                         "stop_damping": float(damping[i])}
                lines += ["[[robot.joints]]", *_lines(JOINT, given), ""]
    return "\n".join(lines)
