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
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from nldamp.app.spec import (
    BACKENDS,
    LOG_LEVELS,
    MODELS,
    BackendSpec,
    CanSpec,
    ControllerSpec,
    JointSpec,
    LimitsSpec,
    LoggingSpec,
    LoopSpec,
    RobotSpec,
    RunSpec,
    TaskSpec,
    TelemetrySpec,
    ZenohSpec,
)
from nldamp.control.controller import PRESETS
from nldamp.errors import ConfigError, NldampError
from nldamp.hal.zenoh.wire import key
from nldamp.sim.scenario import periods


@dataclass(frozen=True)
class Key:
    kind: str  #: str, bool, int, float, ints, floats, strs
    default: Any  #: None: optional, absent unless given
    help: str
    choices: tuple[str, ...] = ()
    low: float | None = None  #: lower bound of a number (each element of a list)
    above: bool = False  #: the bound is strict
    per_joint: bool = False  #: a list with one value per joint
    high: float | None = None  #: upper bound (inclusive)
    sizes: tuple[int, ...] = ()  #: the lengths a list may have (empty: any; per_joint: one per joint)
    hex: bool = False  #: written in hex in examples


SCHEMA: dict[str, dict[str, Key]] = {
    "robot": {
        "id": Key("str", "arm", "robot id: one segment of the Zenoh key expressions"),
        "model": Key("str", "planar", "the controller's arm model: planar (closed form, from masses and lengths) "
                     "or urdf (Pinocchio)", choices=MODELS),
        "urdf": Key("str", "", "model = urdf: the URDF file (joints about its base z: the planar task)"),
        "tool_frame": Key("str", "tool", "model = urdf: the frame whose x, y, yaw are the task"),
        "masses": Key("floats", [10.0, 8.0, 6.0], "point mass at the end of each link [kg] (also the simulated arm "
                      "and the task's start pose with model = urdf)", low=0, above=True),
        "lengths": Key("floats", [1.0, 0.8, 0.6], "link lengths [m]", low=0, above=True, per_joint=True),
        "gravity": Key("float", 9.81, "gravity along −y of the base frame [m/s²]", low=0),
    },
    "backend": {
        "kind": Key("str", "sim", "where the arm is", choices=BACKENDS),
        "ideal": Key("bool", False, "exact sensor, no filter, F_r stepped (simulation studies)"),
        "seed": Key("int", 0, "seed of the simulated sensor noise (sim)"),
    },
    "zenoh": {
        "connect": Key("str", "tcp/127.0.0.1:7447", "the simulator's endpoint (kind = zenoh)"),
        "config": Key("str", "", "a Zenoh config file for every session (a router, mTLS: deploy/zenoh)"),
    },
    "can": {
        "interface": Key("str", "socketcan", "python-can interface"),
        "channels": Key("strs", ["can0"], "the buses, e.g. [\"can0\", \"can1\"]"),
        "bitrate": Key("int", 1_000_000, "nominal bit rate, for the bus plan [bit/s]", low=0, above=True),
        "nodes": Key("ints", [1, 2, 3], "CiA 402 node id of each joint's drive", low=1, per_joint=True,
                     high=127),
        "joint_buses": Key("ints", None, "bus index of each joint (default all on the first)", low=0,
                           per_joint=True),
        "sensor_bus": Key("int", 0, "bus index of the ATI sensor", low=0),
        "ati_base": Key("int", 0x68, "ATI base CAN id (outside the CANopen ranges)", low=0, hex=True,
                        high=0x7F),
        "response_timeout": Key("float", None, "seconds to wait for a cycle's frames (default half a period)",
                                low=0, above=True),
        "allow_overload": Key("bool", False, "run even if the bus plan's load is above 90 %"),
    },
    "controller": {
        "preset": Key("str", "nonlinear_damping", "force law", choices=tuple(PRESETS)),
        "ka": Key("floats", None, "K_Ap override, x, y, φ (> 0)", low=0, above=True, sizes=(1, 3)),
        "kv": Key("floats", None, "K_Vp override, x, y, φ (≥ 0)", low=0, sizes=(1, 3)),
        "alpha": Key("floats", None, "α override, x, y, φ (≥ 0)", low=0, sizes=(1, 3)),
        "sigma": Key("floats", None, "σ override, x, y, φ (> 0)", low=0, above=True, sizes=(1, 3)),
        "horizon": Key("floats", None, "h override of the improved law [s], x, y, φ (≥ 0)", low=0,
                       sizes=(1, 3)),
    },
    "task": {
        "force": Key("float", 20.0, "|F_r| along the surface normal [N]", low=0, above=True),
        "tilt": Key("float", 0.1,
                    "the surface normal is at φ(q0) − tilt [rad]: the direction of F_r on every backend"),
        "gap": Key("float", 0.05, "tool tip to surface at the start pose [m] (the simulators' workpiece)",
                   low=0, above=True),
        "stiffness": Key("float", 10_000.0, "the workpiece's contact stiffness k_f [N/m]: the inner loop's speed rule "
                         "ω_p = 5√(k_f / 1 kg), and the workpiece of backend sim", low=0, above=True),
        "duration": Key("float", 0.0, "seconds to run; 0: until SIGTERM (the service)", low=0),
    },
    "limits": {
        "max_force": Key("float", 150.0, "contact force |F_xy| that stops the arm [N]", low=0, above=True),
        "max_moment": Key("float", 20.0, "contact moment |τ_z| that stops the arm [N m]", low=0, above=True),
        "tau_max": Key("floats", [10_000.0] * 3, "joint torque limit [N m]", low=0, above=True, per_joint=True),
        "qd_max": Key("floats", [5.0] * 3, "joint speed limit [rad/s]", low=0, above=True, per_joint=True),
        "q_min": Key("floats", [-math.pi] * 3, "joint angle lower limit [rad]", per_joint=True),
        "q_max": Key("floats", [math.pi] * 3, "joint angle upper limit [rad]", per_joint=True),
        "stop_damping": Key("floats", [200.0, 100.0, 20.0], "joint damping of the safe stop [N m s/rad]", low=0,
                            above=True, per_joint=True),
    },
    "loop": {
        "rate": Key("float", 1000.0, "control rate [Hz]", low=0, above=True),
        "lockstep": Key("bool", False, "simulated time instead of the wall clock (sim, zenoh, can-sim)"),
        "rt": Key("bool", False, "SCHED_FIFO and mlockall for the control thread (refusals are logged)"),
        "cpu": Key("int", None, "pin the control thread to this CPU", low=0),
    },
    "telemetry": {
        "enabled": Key("bool", False, "publish telemetry and serve commands over Zenoh"),
        "listen": Key("str", "", "a loopback endpoint to serve them at; empty: through [zenoh] config"),
        "every": Key("int", 10, "publish every N-th cycle", low=1),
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
    r, b, z, c, ctl, task, lim, loop, tel = (values[s] for s in ("robot", "backend", "zenoh", "can", "controller",
                                                                 "task", "limits", "loop", "telemetry"))
    duration = task["duration"]
    return RunSpec(
        robot=RobotSpec(r["id"], tuple(JointSpec(m, ln) for m, ln in zip(r["masses"], r["lengths"], strict=True)),
                        r["gravity"], r["model"], r["urdf"], r["tool_frame"]),
        backend=BackendSpec(b["kind"], b["ideal"], b["seed"]),
        zenoh=ZenohSpec(connect=z["connect"] if b["kind"] == "zenoh" else None, config=z["config"] or None),
        can=CanSpec(c["interface"], tuple(c["channels"]), c["bitrate"], tuple(c["nodes"]), c["joint_buses"],
                    c["sensor_bus"], c["ati_base"], c["response_timeout"], c["allow_overload"]),
        controller=ControllerSpec(ctl["preset"], ctl["ka"], ctl["kv"], ctl["alpha"], ctl["sigma"], ctl["horizon"]),
        # duration 0: until stopped; the scenario is then sized by `nldamp run`'s default duration
        task=TaskSpec(task["force"], task["gap"], task["tilt"], task["stiffness"], duration or TaskSpec.duration,
                      until_stopped=duration == 0),
        limits=LimitsSpec(lim["max_force"], lim["max_moment"], lim["tau_max"], lim["qd_max"], lim["q_min"],
                          lim["q_max"], lim["stop_damping"]),
        loop=LoopSpec(loop["rate"], loop["lockstep"], loop["rt"], loop["cpu"]),
        telemetry=TelemetrySpec(tel["enabled"], tel["listen"] or None, tel["every"]),
        logging=LoggingSpec(values["logging"]["level"]))


def _check(where: str, k: Key, v: Any, n: int) -> str | None:
    """The problem with value v of key k, or None."""
    def bad(expected: str) -> str:
        return f"{where}: expected {expected}, got {v!r}"

    scalar: dict[str, type | tuple[type, ...]] = {"str": str, "bool": bool, "int": int, "float": (int, float)}
    if k.kind in scalar:
        if (isinstance(v, bool) and k.kind != "bool") or not isinstance(v, scalar[k.kind]):
            return bad({"str": "a string", "bool": "true or false", "int": "an integer",
                        "float": "a number"}[k.kind])
        items: list[Any] = [v]
    else:
        lists: dict[str, type | tuple[type, ...]] = {"ints": int, "floats": (int, float), "strs": str}
        item = lists[k.kind]
        if not isinstance(v, list) or not v or any(isinstance(x, bool) or not isinstance(x, item) for x in v):
            return bad({"ints": "a list of integers", "floats": "a list of numbers", "strs": "a list of strings"}
                       [k.kind])
        if k.per_joint and len(v) != n:
            return f"{where}: expected {n} values (one per joint), got {len(v)}: {v!r}"
        if k.sizes and len(v) not in k.sizes:
            return f"{where}: expected {' or '.join(map(str, k.sizes))} values (x, y, φ), got {len(v)}: {v!r}"
        items = v
    if k.choices and v not in k.choices:
        return f"{where}: {v!r} is not one of {', '.join(k.choices)}"
    if k.kind in ("int", "float", "ints", "floats"):
        for x in items:
            x = float(x)
            if not math.isfinite(x):
                return bad("finite numbers")
            too_low = k.low is not None and (x <= k.low if k.above else x < k.low)
            if too_low or (k.high is not None and x > k.high):
                low = "" if k.low is None else f"{'> ' if k.above else '≥ '}{k.low:g}"
                high = "" if k.high is None else f"≤ {k.high:g}"
                return bad(" and ".join(b for b in (low, high) if b))
    return None


def parse(data: dict[str, Any], source: str = "<config>") -> RunConfig:
    """Check a TOML document's tables; a RunConfig, or ConfigError with every problem found."""
    errors: list[str] = []
    for section in data:
        if section not in SCHEMA:
            errors.append(f"[{section}]: unknown table (allowed: {', '.join(SCHEMA)})")
        elif not isinstance(data[section], dict):
            errors.append(f"{section}: expected a table [{section}], got {data[section]!r}")
    masses = data.get("robot", {}).get("masses", SCHEMA["robot"]["masses"].default) if isinstance(
        data.get("robot", {}), dict) else []
    n = len(masses) if isinstance(masses, list) and masses else 3
    values: dict[str, dict[str, Any]] = {}
    for section, keys in SCHEMA.items():
        given = data.get(section, {})
        given = given if isinstance(given, dict) else {}
        for name in given:
            if name not in keys:
                errors.append(f"{section}.{name}: unknown key (allowed: {', '.join(keys)})")
        values[section] = {}
        for name, k in keys.items():
            if name in given:
                problem = _check(f"{section}.{name}", k, given[name], n)
                if problem:
                    errors.append(problem)
                values[section][name] = given[name]
            else:
                default = k.default
                if isinstance(default, list) and k.per_joint and len(default) != n and section == "limits":
                    default = [default[0] if name != "stop_damping" else 50.0] * n  # (an arm of another size)
                values[section][name] = default
    bad = {e.split(":")[0].split("[")[0] for e in errors}  # keys already wrong: no cross-checks on them

    def ok(*keys: str) -> bool:
        return not any(k in bad for k in keys)

    lim = values["limits"]
    if ok("limits.q_min", "limits.q_max"):
        for i, (lo, hi) in enumerate(zip(lim["q_min"], lim["q_max"], strict=True)):
            if lo >= hi:
                errors.append(f"limits.q_min[{i}] = {lo!r} is not below limits.q_max[{i}] = {hi!r}")
    if ok("robot.model", "robot.urdf") and values["robot"]["model"] == "urdf" and not values["robot"]["urdf"]:
        errors.append("robot.urdf: model = urdf needs the URDF file's path")
    if ok("backend.kind", "loop.lockstep") and values["backend"]["kind"] == "can" and values["loop"]["lockstep"]:
        errors.append("loop.lockstep: a real CAN bus runs in real time (lockstep needs `nldamp can-sim`): "
                      "set it false, or leave it for can-sim")
    tel = values["telemetry"]
    if tel["enabled"] is True and not tel["listen"] and not values["zenoh"]["config"]:
        errors.append("telemetry.enabled: needs telemetry.listen (a loopback endpoint) or zenoh.config (a router)")
    if tel["enabled"] is True and isinstance(tel["listen"], str) and tel["listen"] and not any(
            tel["listen"].startswith(p) for p in ("tcp/127.", "tcp/[::1]:", "tcp/localhost:")):
        errors.append(f"telemetry.listen: {tel['listen']!r} is not a loopback endpoint (tcp/127.0.0.1:PORT); other "
                      f"networks go through zenoh.config")
    zc = values["zenoh"]["config"]
    if ok("zenoh.config") and zc and not Path(zc).is_file():
        errors.append(f"zenoh.config: no file {zc!r}")
    if not errors:
        errors += _build_errors(values)
    if errors:
        raise ConfigError(f"{source}: {len(errors)} problem{'s' if len(errors) > 1 else ''}:\n  " + "\n  ".join(errors))
    return RunConfig(values, source)


def _build_errors(values: dict[str, dict[str, Any]]) -> list[str]:
    """What the run would refuse although every key is well-formed: build what it builds, devices aside."""
    errors: list[str] = []
    ctrl = values["controller"]
    try:
        key(values["robot"]["id"], "telemetry")
    except ConfigError as exc:
        errors.append(f"robot.id: {exc}")
    if ctrl["horizon"] is not None and PRESETS[ctrl["preset"]].damping.horizon is None:
        errors.append(f"controller.horizon: a gain of the improved law, not of preset {ctrl['preset']!r}; "
                      "set controller.preset = \"improved\" or drop it")
        return errors  # (no spec holds such a law)
    spec = _spec(values)
    try:
        periods(spec.scenario(), spec.loop.rate)
    except ConfigError as exc:
        errors.append(f"robot/task/loop: {exc}")
    try:
        spec.robot.arm_model()
    except NldampError as exc:
        errors.append(f"robot.urdf: {exc}")
    if spec.limits is not None:
        try:
            spec.limits.safety_limits(spec.robot.n_joints)
        except ConfigError as exc:
            errors.append(f"limits: {exc}")
    if spec.backend.kind == "can":
        try:
            spec.can.master_config(1.0 / values["loop"]["rate"], lockstep=False).plan(
                spec.can.buses(), allow_overload=spec.can.allow_overload)
        except (ConfigError, TypeError, ValueError) as exc:
            errors.append(f"can: {exc}")
    return errors


def load(path: str | Path) -> RunConfig:
    p = Path(path)
    try:
        with p.open("rb") as f:
            data = tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"cannot read the config {str(path)!r}: {exc.strerror}") from exc
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: not TOML: {exc}") from exc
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
        return repr(float(np.round(v, 6)))
    return repr(v)


def example(backend: str = "sim") -> str:
    """A commented config for ``backend`` (sim, zenoh, can) with every key at its default."""
    if backend not in SCHEMA["backend"]["kind"].choices:
        raise ConfigError(f"backend {backend!r} is not one of {', '.join(SCHEMA['backend']['kind'].choices)}")
    override: dict[tuple[str, str], Any] = {("backend", "kind"): backend}
    if backend == "can":  # 3 joints + the sensor at 1 kHz need two 1 Mbit/s buses (README: 71 | 69 %)
        override.update({("can", "channels"): ["can0", "can1"], ("can", "joint_buses"): [0, 0, 1],
                         ("can", "sensor_bus"): 1, ("loop", "rt"): True, ("loop", "cpu"): 1})
    lines = [f"# nldamp run --config FILE — backend {backend}. Written by `nldamp config example --backend "
             f"{backend}`;", "# checked by `nldamp config check FILE`. Keys left out take the defaults shown.", ""]
    for section, keys in SCHEMA.items():
        lines.append(f"[{section}]")
        for name, k in keys.items():
            v = override.get((section, name), k.default)
            line = f"{name} = {_toml(k, v)}" if v is not None else f"# {name} = …"
            lines.append(f"{line:<44} # {k.help}")
        lines.append("")
    return "\n".join(lines)
