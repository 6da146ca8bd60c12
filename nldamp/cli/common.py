"""What the commands share: argparse types that name the bad value, the argument groups (the task,
the gains, the Zenoh endpoint, the simulated arm, the CAN buses, the backend), the metrics table,
and the flags turned into the sections of a :class:`~nldamp.app.spec.RunSpec`."""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable
from dataclasses import replace
from typing import Any

from nldamp.app.config import RunConfig, load, spec_problems
from nldamp.app.spec import ARMS, BACKENDS, VARIANTS, BackendSpec, ControllerSpec, LoopSpec, RunSpec, TaskSpec
from nldamp.control.controller import PRESETS
from nldamp.control.metrics import METRIC_NAMES, ForceMetrics
from nldamp.errors import NldampError
from nldamp.sim.scenario import SimResult

Subparsers = argparse._SubParsersAction  # argparse's type of add_subparsers(), public only by use
Group = argparse.ArgumentParser | argparse._ArgumentGroup
#: a command's add_parser(subparsers, its line in `nldamp --help`)
AddParser = Callable[["Subparsers[argparse.ArgumentParser]", str], argparse.ArgumentParser]


def number(kind: str, low: float | None = None, strict: bool = True) -> Callable[[str], float]:
    """argparse type: a finite float, optionally bounded below."""

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{kind} must be a number, got {text!r}") from None
        if not math.isfinite(v):
            raise argparse.ArgumentTypeError(f"{kind} must be finite, got {text!r}")
        if low is not None and (v <= low if strict else v < low):
            raise argparse.ArgumentTypeError(f"{kind} must be {'>' if strict else '>='} {low:g}, got {text}")
        return v

    return parse


def gains(kind: str, low: float, strict: bool) -> Callable[[str], list[float]]:
    """argparse type: one number for every axis, x,y,φ values (the planar arm) or x,y,z,rx,ry,rz (an SE(3) arm's
    task frame; which the arm takes is checked where the law is built)."""
    one = number(kind, low, strict)

    def parse(text: str) -> list[float]:
        parts = text.split(",")
        if len(parts) not in (1, 3, 6):
            raise argparse.ArgumentTypeError(f"{kind} takes one value, three (x,y,φ) or six (x,y,z,rx,ry,rz), "
                                             f"got {text!r}")
        return [one(p) for p in parts]

    return parse


def count(kind: str) -> Callable[[str], int]:
    """argparse type: a whole number ≥ 0."""
    def parse(text: str) -> int:
        try:
            v = int(text)
        except ValueError:
            v = -1
        if v < 0:
            raise argparse.ArgumentTypeError(f"{kind} must be a whole number ≥ 0, got {text!r}")
        return v

    return parse


def int_list(kind: str) -> Callable[[str], list[int]]:
    """argparse type: comma-separated integers (decimal or 0x hex)."""

    def parse(text: str) -> list[int]:
        try:
            return [int(p, 0) for p in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{kind} must be integers separated by commas, got {text!r}") from None

    return parse


def one_int(kind: str) -> Callable[[str], int]:
    many = int_list(kind)

    def parse(text: str) -> int:
        values = many(text)
        if len(values) != 1:
            raise argparse.ArgumentTypeError(f"{kind} is one integer, got {text!r}")
        return values[0]

    return parse


#: the flag that sets each config key (nldamp.app.config.SCHEMA): a run of flags is bounded as a file is
FLAGS = {"robot.id": "--robot", "backend.seed": "--seed", "can.channels": "--channel", "can.bitrate": "--bitrate",
         "can.sensor_bus": "--sensor-bus", "can.ati_base": "--ati-base", "can.response_timeout": "--response-timeout",
         **{f"controller.{g}": f"--{g}" for g in ("ka", "kv", "alpha", "sigma", "horizon")},
         **{f"task.{k}": f"--{k}" for k in ("force", "gap", "stiffness", "duration")},
         "loop.rate": "--rate", "loop.cpu": "--cpu", "telemetry.every": "--telemetry-every",
         "robot.joints.node": "--nodes"}


def checked(spec: RunSpec) -> RunSpec:
    """``spec`` if the config file's keys would take its values (nldamp.app.config.spec_problems), else an error
    naming each flag."""
    problems = spec_problems(spec, FLAGS)
    if problems:
        raise NldampError("; ".join(problems))
    return spec


def defaults(add_parser: AddParser) -> dict[str, Any]:
    """A command's options as they are when none is given."""
    return vars(add_parser(argparse.ArgumentParser().add_subparsers(), "").parse_args([]))


def add_scenario_args(p: argparse.ArgumentParser, controllers: list[str], default: str) -> None:
    """The options shared by every command that runs the paper's scenario with one controller."""
    p.add_argument("--controller", choices=controllers, default=default,
                   help=f"which controller: the paper's three or ours, improved (default: {default})")
    add_task_args(p)
    add_gain_args(p)


def add_task_args(p: argparse.ArgumentParser) -> None:
    """The task: what `nldamp tune` takes as a user's spec too."""
    p.add_argument("--duration", type=number("duration [s]", 0.0), default=1.5, metavar="S",
                   help="simulated time [s] (default 1.5)")
    p.add_argument("--force", type=number("force [N]", 0.0), default=20.0, metavar="N",
                   help="reference force along the workpiece normal [N] (default 20)")
    p.add_argument("--gap", type=number("gap [m]", 0.0), default=0.05, metavar="M",
                   help="approach distance: tool tip to surface along the normal at the start [m] (default 0.05)")
    p.add_argument("--tilt", type=number("tilt [rad]"), default=0.1, metavar="RAD",
                   help="initial tool angle minus the surface normal angle [rad] (default 0.1)")
    p.add_argument("--stiffness", type=number("stiffness [N/m]", 0.0), default=10_000.0, metavar="N/M",
                   help="the workpiece's contact stiffness k_f [N/m]: the simulated workpiece and the inner loop's "
                        "speed rule ω_p = 5√(k_f / 1 kg), the paper's K_Ap, capped by the rate (default 10000)")


def add_gain_args(p: argparse.ArgumentParser) -> None:
    # one value for every task axis, or one per axis: x,y,φ of the planar arm, x,y,z,rx,ry,rz of an SE(3) arm
    p.add_argument("--ka", type=gains("ka", 0.0, True), metavar="K",
                   help="K_Ap override, one value, x,y,φ or x,y,z,rx,ry,rz (> 0)")
    p.add_argument("--kv", type=gains("kv", 0.0, False), metavar="K",
                   help="K_Vp override, one value, x,y,φ or x,y,z,rx,ry,rz (≥ 0)")
    p.add_argument("--alpha", type=gains("alpha", 0.0, False), metavar="A",
                   help="α of the nonlinear damping (≥ 0; 0 = linear), one value, x,y,φ or x,y,z,rx,ry,rz")
    p.add_argument("--sigma", type=gains("sigma", 0.0, True), metavar="S",
                   help="σ of the nonlinear damping (> 0), one value, x,y,φ or x,y,z,rx,ry,rz")
    p.add_argument("--horizon", type=gains("horizon [s]", 0.0, False), metavar="H",
                   help="h of the improved law (damping on F_s + h Ḟ_s) [s] (≥ 0), one value, x,y,φ or "
                        "x,y,z,rx,ry,rz")


def add_zenoh_args(p: argparse.ArgumentParser, endpoint: str, endpoint_help: str, robot: str = "arm") -> None:
    """The Zenoh endpoint (``endpoint``: --connect or --listen), the robot id and the config file."""
    p.add_argument(endpoint, default=None, metavar="ENDPOINT", help=endpoint_help)
    p.add_argument("--robot", default=robot,
                   help=f"robot id in the Zenoh key expressions (default {robot}"
                        + (": every robot)" if robot == "*" else ")"))
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh config file for every Zenoh session instead of the loopback-only default "
                        "(a router, TLS: deploy/zenoh)")


def add_arm_arg(p: argparse.ArgumentParser) -> None:
    """The arm: the paper's planar one, or a named URDF arm in SE(3) (--robot is the Zenoh robot id here)."""
    p.add_argument("--arm", choices=list(ARMS), default="paper",
                   help="the arm: the paper's planar one (default), or a UR5 or a Panda pressing on a table in SE(3) "
                        "(docs/se3.md; needs 'nldamp[robots]'; backends sim and zenoh)")
    p.add_argument("--variant", choices=list(VARIANTS), default="A",
                   help="with --arm ur5|panda: A, the tool face parallel to the table; B, tilted by --tilt [rad] "
                        "to it, k_τ = 50 N m/rad and the in-plane moments controlled to 0 (default A)")


def add_device_args(p: argparse.ArgumentParser) -> None:
    """The simulated arm's options of the device processes (`nldamp sim`, `nldamp can-sim`)."""
    p.add_argument("--ideal", action="store_true", help="exact sensor (default: noise, bias, one sample late)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    p.add_argument("--gap", type=number("gap [m]", 0.0), default=0.05, metavar="M",
                   help="initial distance from tool tip to surface [m] (default 0.05)")
    p.add_argument("--tilt", type=number("tilt [rad]"), default=0.1, metavar="RAD",
                   help="initial tool angle minus the surface normal angle [rad] (default 0.1)")


def device_spec(args: argparse.Namespace, **sections: Any) -> RunSpec:
    """The simulated arm of the device options (:func:`add_device_args`) — the paper's, its workpiece at
    --gap and --tilt, the sensor ideal or real — with the other ``sections`` of the spec given."""
    task = TaskSpec(gap=args.gap, tilt=args.tilt, variant=getattr(args, "variant", "A"))
    return checked(RunSpec(backend=BackendSpec(ideal=args.ideal, seed=args.seed), task=task, **sections))


def add_can_args(p: Group) -> None:
    """The buses and the devices on them, as master (`nldamp run --backend can`) or devices (`can-sim`)."""
    p.add_argument("--interface", default="socketcan",
                   help="python-can interface (default socketcan; virtual for in-process experiments)")
    p.add_argument("--channel", default=None, metavar="CH[,CH]",
                   help="the bus(es), e.g. can0 or vcan0,vcan1 (bus 0, bus 1, …; can-sim default vcan0)")
    p.add_argument("--nodes", type=int_list("node ids"), default=[1, 2, 3], metavar="N,N,N",
                   help="CANopen node id of each joint's drive, in joint order (default 1,2,3)")
    p.add_argument("--joint-buses", type=int_list("joint buses"), default=None, metavar="B,B,B",
                   help="the bus index of each joint's drive (default all on bus 0); e.g. 0,0,1 for 1 kHz")
    p.add_argument("--sensor-bus", type=one_int("sensor bus"), default=0, metavar="B",
                   help="the bus index of the F/T sensor (default 0)")
    p.add_argument("--ati-base", type=one_int("ATI base ID"), default=0x68,
                   metavar="ID", help="the ATI sensor's base ID (CAN IDs base<<4 | opcode; default 0x68)")


def add_backend_arg(p: argparse.ArgumentParser, help_text: str | None = None) -> None:
    p.add_argument("--backend", choices=list(BACKENDS), default="sim", help=help_text)


def table(results: dict[str, SimResult] | dict[str, ForceMetrics]) -> str:
    """The metrics of each controller, one row each."""
    def cell(v: float | int | None) -> str:
        return "—" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)

    rows = [["controller", *METRIC_NAMES]]
    for name, r in results.items():
        m = r.metrics if isinstance(r, SimResult) else r
        rows.append([name, *(cell(m.to_dict()[k]) for k in METRIC_NAMES)])
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w)
                       for i, (c, w) in enumerate(zip(row, widths, strict=True))) for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)


def controller_spec(args: argparse.Namespace, preset: str) -> ControllerSpec:
    """``preset`` with the gain flags given."""
    if args.horizon is not None and PRESETS[preset].damping.horizon is None:
        raise NldampError(f"--horizon is a gain of the improved law, not of {preset}: use --controller improved")
    return ControllerSpec(preset, args.ka, args.kv, args.alpha, args.sigma, args.horizon)


def task_spec(args: argparse.Namespace, until_stopped: bool = False) -> TaskSpec:
    return TaskSpec(args.force, args.gap, args.tilt, args.stiffness, args.duration, until_stopped,
                    variant=getattr(args, "variant", "A"))


def study_spec(args: argparse.Namespace, given: dict[str, Any]) -> tuple[RunSpec, RunConfig | None]:
    """The arm, task and rate of `simulate` and `tune`: the task flags, or the arm, [task] and [limits]
    of --config (a service's file; then no task flag beside it: ``given`` holds the command's
    defaults); the duration and --rate of the flags. The controller is the default one."""
    if args.config is None:
        return checked(RunSpec(task=task_spec(args), loop=LoopSpec(rate=args.rate))), None
    flags = [k for k in ("force", "gap", "tilt", "stiffness") if getattr(args, k) != given[k]]
    if flags:
        raise NldampError(f"with --config the file's [task] gives the task; drop {', '.join('--' + k for k in flags)}")
    config = load(args.config)
    spec = config.spec
    task = replace(spec.task, duration=args.duration, until_stopped=False)
    return replace(spec, controller=ControllerSpec(), task=task, loop=replace(spec.loop, rate=args.rate)), config
