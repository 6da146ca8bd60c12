"""The ``nldamp`` command."""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import math
import os
import shlex
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from nldamp.clock import Clock
from nldamp.control.controller import PRESETS
from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import METRIC_NAMES, ForceMetrics
from nldamp.errors import NldampError
from nldamp.sim.scenario import Scenario, SimResult, simulate

if TYPE_CHECKING:
    from nldamp.app.config import RunConfig
    from nldamp.app.session import Session
    from nldamp.hal.base import ForceSensor, Robot
    from nldamp.hal.can.config import CanConfig
    from nldamp.remote.telemetry import TelemetryPublisher
    from nldamp.runtime.loop import ControlLoop


def _number(kind: str, low: float | None = None, strict: bool = True) -> Callable[[str], float]:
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


def _gains(kind: str, low: float, strict: bool) -> Callable[[str], list[float]]:
    """argparse type: one number for every axis, or x,y,φ values."""
    one = _number(kind, low, strict)

    def parse(text: str) -> list[float]:
        parts = text.split(",")
        if len(parts) not in (1, 3):
            raise argparse.ArgumentTypeError(f"{kind} takes one value or three (x,y,φ), got {text!r}")
        return [one(p) for p in parts]

    return parse


def _law(name: str, args: argparse.Namespace) -> ForceLaw:
    base = PRESETS[name]

    def pick(override: list[float] | None, default: np.ndarray) -> np.ndarray:
        return default if override is None else np.broadcast_to(np.array(override), default.shape)

    horizon = base.damping.horizon
    if horizon is None and getattr(args, "horizon", None) is not None:
        raise NldampError(f"--horizon is a gain of the improved law, not of {name}: use --controller improved")
    return ForceLaw.make(pick(args.ka, base.ka), pick(args.kv, base.kv), pick(args.alpha, base.damping.alpha),
                         pick(args.sigma, base.damping.sigma),
                         horizon=None if horizon is None else pick(args.horizon, horizon))


def _table(results: dict[str, SimResult] | dict[str, ForceMetrics]) -> str:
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


AXES = ("x", "y", "phi")  #: task axes in CSV headers (ASCII, for every tool that reads CSV)


def _write_csv(result: SimResult, path: Path) -> None:
    """Plant-rate time series; controller signals held between their samples (zero-order hold)."""
    n = result.q.shape[1]
    idx = np.searchsorted(result.ctrl_t, result.t, side="right") - 1
    idx = np.clip(idx, 0, result.ctrl_t.size - 1)
    c = result.ctrl
    cols = {"t_s": result.t, **{f"q{i + 1}_rad": result.q[:, i] for i in range(n)},
            "fx_n": result.wrench[:, 0], "fy_n": result.wrench[:, 1], "tau_z_nm": result.wrench[:, 2],
            "f_normal_n": result.f_n,
            **{f"p_e_{a}": c["p_e"][idx, i] for i, a in enumerate(AXES)},
            **{f"p_r_{a}": c["p_r"][idx, i] for i, a in enumerate(AXES)},
            **{f"rho_{a}": c["rho"][idx, i] for i, a in enumerate(AXES)},
            **{f"tau{i + 1}_nm": c["tau"][idx, i] for i in range(n)}}
    data = np.column_stack(list(cols.values()))
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")


def _gains_dict(law: ForceLaw) -> dict[str, list[float]]:
    gains = {"ka": law.ka.tolist(), "kv": law.kv.tolist(), "alpha": law.damping.alpha.tolist(),
             "sigma": law.damping.sigma.tolist()}
    if law.damping.horizon is not None:
        gains["horizon"] = law.damping.horizon.tolist()
    return gains


def cmd_simulate(args: argparse.Namespace) -> int:
    scenario, _ = _task_scenario(args, "simulate")
    names = list(PRESETS) if args.controller == "all" else [args.controller]
    laws = {name: _law(name, args) for name in names}
    results: dict[str, SimResult] = {}
    for name, law in laws.items():
        if not args.json:
            print(f"simulating {name} …", file=sys.stderr, flush=True)
        t0 = time.perf_counter()
        results[name] = simulate(scenario, law, args.rate)
        if not args.json:
            r = results[name]
            damped = int(np.count_nonzero(r.ctrl["damped"]))
            print(f"  {scenario.duration:g} s simulated in {time.perf_counter() - t0:.2f} s "
                  f"(control at {r.rate_hz:g} Hz; {r.inner.describe()}"
                  + (f"; near a singularity J⁻¹ was damped in {damped} cycles" if damped else "") + ")",
                  file=sys.stderr)
    first = next(iter(results.values()))
    payload = {"scenario": {**scenario.to_dict(), "rate_hz": first.rate_hz,
                            "inner_gains": {"kp": first.inner.gains.kp.tolist(), "kd": first.inner.gains.kd.tolist(),
                                            "capped": first.inner.capped},
                            "gains": {name: _gains_dict(r.law) for name, r in results.items()}},
               "controllers": {name: r.metrics.to_dict() for name, r in results.items()}}
    write = args.out is not None or not args.json
    if write:
        out = Path(args.out or "nldamp-out")
        try:
            out.mkdir(parents=True, exist_ok=True)
            for name, r in results.items():
                _write_csv(r, out / f"{name}.csv")
            (out / "metrics.json").write_text(json.dumps(payload, indent=2) + "\n")
        except OSError as exc:
            msg = f"cannot write the results to {out}: {exc.strerror or exc}; choose another --out"
            raise NldampError(msg) from exc
        if not args.no_plots:
            from nldamp.app import plots

            plots.force_responses(results, out)
            arm_name = "nonlinear_damping" if "nonlinear_damping" in results else names[0]
            plots.arm_snapshots(results[arm_name], out, arm_name)
    if args.json:
        print(json.dumps(payload, indent=2))
    else:
        print(_table(results))
        if write:
            print(f"\nwrote CSV{'' if args.no_plots else ', PNG'} and metrics.json to {out}/")
    return 0


def _add_scenario_args(p: argparse.ArgumentParser, controllers: list[str], default: str) -> None:
    """The options shared by every command that runs the paper's scenario with one controller."""
    p.add_argument("--controller", choices=controllers, default=default,
                   help=f"which controller: the paper's three or ours, improved (default: {default})")
    _add_task_args(p)
    _add_gain_args(p)


def _add_task_args(p: argparse.ArgumentParser) -> None:
    """The task: what `nldamp tune` takes as a user's spec too."""
    p.add_argument("--duration", type=_number("duration [s]", 0.0), default=1.5, metavar="S",
                   help="simulated time [s] (default 1.5)")
    p.add_argument("--force", type=_number("force [N]", 0.0), default=20.0, metavar="N",
                   help="reference force along the workpiece normal [N] (default 20)")
    p.add_argument("--gap", type=_number("gap [m]", 0.0), default=0.05, metavar="M",
                   help="approach distance: tool tip to surface along the normal at the start [m] (default 0.05)")
    p.add_argument("--tilt", type=_number("tilt [rad]"), default=0.1, metavar="RAD",
                   help="initial tool angle minus the surface normal angle [rad] (default 0.1)")
    p.add_argument("--stiffness", type=_number("stiffness [N/m]", 0.0), default=10_000.0, metavar="N/M",
                   help="the workpiece's contact stiffness k_f [N/m]: the simulated workpiece and the inner loop's "
                        "speed rule ω_p = 5√(k_f / 1 kg), the paper's K_Ap, capped by the rate (default 10000)")


def _add_gain_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--ka", type=_gains("ka", 0.0, True), metavar="K", help="K_Ap override, one value or x,y,φ (> 0)")
    p.add_argument("--kv", type=_gains("kv", 0.0, False), metavar="K", help="K_Vp override, one value or x,y,φ (≥ 0)")
    p.add_argument("--alpha", type=_gains("alpha", 0.0, False), metavar="A",
                   help="α of the nonlinear damping (≥ 0; 0 = linear), one value or x,y,φ")
    p.add_argument("--sigma", type=_gains("sigma", 0.0, True), metavar="S",
                   help="σ of the nonlinear damping (> 0), one value or x,y,φ")
    p.add_argument("--horizon", type=_gains("horizon [s]", 0.0, False), metavar="H",
                   help="h of the improved law (damping on F_s + h Ḟ_s) [s] (≥ 0), one value or x,y,φ")


def _count(kind: str) -> Callable[[str], int]:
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


def _range(text: str) -> tuple[float, float]:
    """argparse type: LO,HI with 0 ≤ LO < HI."""
    parts = text.split(",")
    lo, hi = (_number("damping [N s/m]", 0.0, strict=False)(p) for p in parts) if len(parts) == 2 else (1.0, 0.0)
    if not lo < hi:
        raise argparse.ArgumentTypeError(f"a damping range is LO,HI with 0 ≤ LO < HI, got {text!r}")
    return lo, hi


def _int_list(kind: str) -> Callable[[str], list[int]]:
    """argparse type: comma-separated integers (decimal or 0x hex)."""

    def parse(text: str) -> list[int]:
        try:
            return [int(p, 0) for p in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(f"{kind} must be integers separated by commas, got {text!r}") from None

    return parse


def _one_int(kind: str) -> Callable[[str], int]:
    many = _int_list(kind)

    def parse(text: str) -> int:
        values = many(text)
        if len(values) != 1:
            raise argparse.ArgumentTypeError(f"{kind} is one integer, got {text!r}")
        return values[0]

    return parse


def _can_config(args: argparse.Namespace, period: float, lockstep: bool) -> CanConfig:
    from nldamp.hal.can.config import EXAMPLE_SCALE, AtiConfig, CanConfig

    timeout = args.response_timeout if args.response_timeout is not None else (1.0 if lockstep else None)
    return CanConfig.make(args.nodes, EXAMPLE_SCALE, buses=args.joint_buses, period=period,
                          sensor=AtiConfig(base=args.ati_base), sensor_bus=args.sensor_bus, response_timeout=timeout)


def _open_session(args: argparse.Namespace, scenario: Scenario) -> Session:
    from nldamp.app.session import backend_session, sim_session
    from nldamp.clock import LockstepClock, RealTimeClock
    from nldamp.sim.scenario import periods

    law = _law(args.controller, args)
    if args.backend == "sim":
        return sim_session(scenario, law, args.rate, lockstep=args.lockstep, ideal=args.ideal, seed=args.seed,
                           limits=args.limits, model=args.model)
    from nldamp.hal import registry

    period, _ = periods(scenario, args.rate)
    robot: Robot
    sensor: ForceSensor
    clock: Clock = LockstepClock() if args.lockstep else RealTimeClock()
    if args.backend == "zenoh":  # in real time, on the simulator's ticks
        robot, sensor = registry.get("zenoh").open(
            clock=clock if args.lockstep else None, realtime=not args.lockstep, connect=args.connect,
            robot=args.robot, n_joints=scenario.arm.n_joints, max_age=3.5 * period, zenoh_config=args.zenoh_config)
        clock = robot.clock
    else:
        if not args.channel:
            raise NldampError("--backend can needs --channel (the arm's bus, e.g. can0 or vcan0)")
        robot, sensor = registry.get("can").open(
            config=_can_config(args, period, args.lockstep), clock=clock, interface=args.interface,
            channel=args.channel.split(","), bitrate=args.bitrate, allow_overload=args.allow_overload)
    try:
        return backend_session(scenario, law, robot, sensor, clock, args.rate, ideal=args.ideal, limits=args.limits,
                               model=args.model)
    except BaseException:
        robot.close()
        sensor.close()
        raise


@contextlib.contextmanager
def _zenoh_services(args: argparse.Namespace, session: Session) -> Iterator[TelemetryPublisher | None]:
    """With --zenoh-listen or --telemetry (then through --zenoh-config, e.g. a router): telemetry
    every --telemetry-every cycles, faults, and the command queryable."""
    if not (args.zenoh_listen or args.telemetry):
        yield None
        return
    from nldamp.hal.zenoh.session import open_session
    from nldamp.remote.commands import CommandServer
    from nldamp.remote.telemetry import TelemetryPublisher

    if args.telemetry and not args.zenoh_config:
        raise NldampError("--telemetry publishes through --zenoh-config (a router); on loopback use --zenoh-listen")
    loop = session.loop
    with contextlib.ExitStack() as undo:  # each part closed, in reverse, however far the set-up got
        z = open_session(listen=args.zenoh_listen, config_file=args.zenoh_config)
        undo.callback(z.close)
        telemetry = TelemetryPublisher(z, args.robot, args.telemetry_every, faults=loop.report.faults)
        undo.callback(telemetry.close)
        undo.callback(CommandServer(z, loop, args.robot).close)
        undo.enter_context(_observing(loop, telemetry))
        yield telemetry


@contextlib.contextmanager
def _observing(loop: ControlLoop, observer: Callable[[np.void], None]) -> Iterator[None]:
    """``observer`` sees every cycle too, after the loop's own observer, while inside."""
    inner = loop.observer

    def both(row: np.void) -> None:
        if inner is not None:
            inner(row)
        observer(row)

    loop.observer = both
    try:
        yield
    finally:
        loop.observer = inner


def _from_config(args: argparse.Namespace) -> tuple[argparse.Namespace, RunConfig]:
    """``nldamp run --config FILE``: the file's options (no other option beside it but --json)."""
    from nldamp.app.config import load

    defaults = vars(build_parser().parse_args(["run"]))
    extra = sorted(k for k, v in vars(args).items() if k not in ("config", "json", "func") and v != defaults.get(k))
    if extra:
        flags = ", ".join("--" + x.replace("_", "-") for x in extra)
        raise NldampError(f"with --config the file says it all; drop {flags}")
    config = load(args.config)
    options = config.options()
    options.json, options.func, options.config = args.json, args.func, args.config
    logging.getLogger().setLevel(config.get("logging", "level").upper())
    return options, config


class _Reloader:
    """SIGHUP: a thread of normal priority re-reads and checks the file (the control thread must not
    parse TOML between two cycles); the loop then applies what can change live (RELOADABLE) — the
    telemetry rate, the log level — and the rest waits for a restart, said in the log."""

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self._pending: dict[tuple[str, str], Any] | None = None
        self._lock = threading.Lock()

    def request(self, *_: object) -> None:  # the signal handler
        threading.Thread(target=self._load, name="nldamp-reload", daemon=True).start()

    def _load(self) -> None:
        from nldamp.app.config import RELOADABLE, load

        log = logging.getLogger("nldamp.cli")
        try:
            new = load(self.config.source)
        except Exception as exc:  # any: a reload must never reach the loop
            log.error("reload refused, running on as before: %s", exc)
            return
        with self._lock:
            running = self.config.values
            changed = {(s, k) for s, keys in new.values.items() for k, v in keys.items() if running[s][k] != v}
            self._pending = {sk: new.values[sk[0]][sk[1]] for sk in RELOADABLE}
        later = sorted(f"{s}.{k}" for s, k in changed - RELOADABLE)
        if later:
            log.warning("reloaded %s; these take a restart (nothing that moves the robot changes live): %s",
                        self.config.source, ", ".join(later))
        else:
            log.warning("reloaded %s", self.config.source)

    def apply(self, telemetry: TelemetryPublisher | None) -> None:
        """In the loop's thread, between cycles: cheap."""
        if self._pending is None:
            return
        with self._lock:
            pending, self._pending = self._pending, None
            for (s, k), v in pending.items():
                self.config.values[s][k] = v
        if telemetry is not None:
            telemetry.decimation = pending["telemetry", "every"]
        logging.getLogger().setLevel(str(pending["logging", "level"]).upper())


def cmd_run(args: argparse.Namespace) -> int:
    import signal

    from nldamp.runtime.notify import LoopNotifier, Notifier
    from nldamp.runtime.realtime import configure_realtime

    config = None
    if args.config:
        args, config = _from_config(args)
    scenario = Scenario(arm=args.arm or Scenario().arm, duration=args.duration, force=args.force, gap=args.gap,
                        tilt=args.tilt, k_f=args.stiffness)
    if args.backend != "can" and args.channel:
        raise NldampError("--channel belongs to --backend can")
    if args.backend != "zenoh" and args.connect:
        raise NldampError("--connect belongs to --backend zenoh")
    # mlockall before the devices (it takes time a CAN master's heartbeat cannot wait); SCHED_FIFO and
    # the CPU after every session is open, for this thread alone: threads inherit the policy of the
    # thread that starts them, and Zenoh's and python-can's must not run at real-time priority
    if args.rt:
        configure_realtime(priority=None, lock_memory=True)  # (each note logged)
    stop: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, _frame: stop.append(signum))
    reloader = _Reloader(config) if config is not None else None
    previous_hup = signal.signal(signal.SIGHUP, reloader.request) if reloader is not None else None
    notifier = Notifier()  # systemd's, when run as its Type=notify service
    if os.environ.get("JOURNAL_STREAM"):  # our output goes to the journal: give it the structure too
        from nldamp.runtime.journal import JournalHandler

        logging.getLogger().addHandler(JournalHandler())
    elif not logging.getLogger().handlers:
        logging.basicConfig(stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s",
                            level=logging.getLogger().level)
    try:
        session = _open_session(args, scenario)
        try:
            with _zenoh_services(args, session) as telemetry, _observing(session.loop, LoopNotifier(notifier)):
                if args.rt:
                    configure_realtime(cpu=args.cpu, lock_memory=False)

                def should_stop() -> bool:  # between two cycles: SIGTERM leaves the loop, a reload applies
                    if reloader is not None:
                        reloader.apply(telemetry)
                    return bool(stop)

                metrics = session.run(should_stop=should_stop, until_stopped=args.until_stopped)
            if stop:
                notifier.stopping("SIGTERM: commanding the safe state, closing the backends")
        finally:
            session.close()  # the safe state: drives disabled, backends closed
    finally:
        signal.signal(signal.SIGTERM, previous)
        if previous_hup is not None:
            signal.signal(signal.SIGHUP, previous_hup)
        notifier.close()
    report = session.loop.report
    payload = {**report.summary(), "metrics": metrics.to_dict()}
    bus = getattr(session.loop.robot, "master", None)
    if bus is not None:
        payload["bus"] = bus.stats.to_dict()
    if args.json:
        print(json.dumps(payload, indent=2))
        return 0 if not report.faults else 1
    s = report.summary()
    sensor = "ideal sensor" if args.ideal else "real sensor + Kalman filter"
    print(f"backend {args.backend}, {'lockstep' if args.lockstep else 'real time'} at {args.rate:g} Hz, "
          f"controller {args.controller}, {sensor}")
    print(f"cycles {s['cycles']}, overruns {s['overruns']}, F/T samples missing {report.ft_missing}, "
          f"rejected {report.ft_rejected}")
    for key in ("period_error_us", "compute_us"):
        v = s[key]
        print(f"{key:>16}: p50 {v['p50']:.1f}  p99 {v['p99']:.1f}  max {v['max']:.1f}")
    if bus is not None:
        print("bus: " + ", ".join(f"{k} {v}" for k, v in bus.stats.to_dict().items()))
    print(_table({args.controller: metrics}))
    for f in report.faults:
        print(f"FAULT {f.code} at t = {f.t:.4f} s: {f.message}")
    return 0 if not report.faults else 1


def cmd_sim(args: argparse.Namespace) -> int:
    import signal
    import threading

    from nldamp.hal.zenoh.session import DEFAULT_ENDPOINT, open_session
    from nldamp.sim.plant import Plant
    from nldamp.sim.sensor import REAL_SENSOR, SensorModel
    from nldamp.sim.world import SimWorld
    from nldamp.sim.zenoh_sim import ZenohSim

    scenario = Scenario(gap=args.gap, tilt=args.tilt)
    model = SensorModel() if args.ideal else replace(REAL_SENSOR, seed=args.seed)
    world = SimWorld(Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt), sensor=model,
                     record=False)
    listen = args.listen or (None if args.zenoh_config else DEFAULT_ENDPOINT)
    session = open_session(listen=listen, config_file=args.zenoh_config)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    rate = args.rate if args.realtime else None
    try:
        sim = ZenohSim(world, session, args.robot, rate=rate, hold_after=args.hold_after)
    except BaseException:
        session.close()  # type: ignore[no-untyped-call]
        raise
    mode = f"real time at {args.rate:g} Hz" if args.realtime else "lockstep"
    print(f"sim: robot {args.robot!r} ({scenario.arm.n_joints} joints) on {listen or args.zenoh_config}, "
          f"{mode}: ready", flush=True)
    try:
        stop.wait()
    finally:
        sim.close()
        session.close()  # type: ignore[no-untyped-call]
    print(json.dumps(sim.stats.summary()), flush=True)
    return 0


def cmd_monitor(args: argparse.Namespace) -> int:
    import signal
    import threading

    from nldamp.hal.zenoh.session import DEFAULT_ENDPOINT, open_session
    from nldamp.hal.zenoh.wire import key
    from nldamp.remote.monitor import Monitor
    from nldamp.remote.recording import Recorder

    try:
        from rich.console import Console
        from rich.live import Live
    except ImportError:
        raise NldampError("nldamp monitor needs rich: pip install 'nldamp[monitor]'") from None
    if args.robot != "*":
        key(args.robot, "telemetry")  # a plain key segment, or a clear error
    connect = args.connect or (None if args.zenoh_config else DEFAULT_ENDPOINT)
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    end = None if args.duration is None else time.monotonic() + args.duration
    with contextlib.ExitStack() as undo:  # closed in reverse: the monitor, the session, the file
        recorder = Recorder(args.record) if args.record else None
        if recorder is not None:
            undo.callback(recorder.close)
        session = open_session(connect=connect, config_file=args.zenoh_config)
        undo.callback(session.close)
        monitor = Monitor(session, args.robot, recorder)
        undo.callback(monitor.close)
        console = Console()
        print(f"monitor: robot {args.robot} via {connect or args.zenoh_config}"
              + (f", recording to {args.record}" if args.record else "") + ": ready", flush=True)
        if console.is_terminal and not args.plain:
            with Live(monitor.table(), console=console, refresh_per_second=4) as view:
                while not stop.wait(0.25) and (end is None or time.monotonic() < end):
                    monitor.flush()
                    view.update(monitor.table())
        else:
            ticks = 0
            while not stop.wait(0.25) and (end is None or time.monotonic() < end):
                monitor.flush()
                ticks += 1
                if ticks % 4 == 0:
                    print(json.dumps(monitor.summary()), flush=True)
    print(json.dumps({"robots": monitor.summary(), "recorded": recorder.messages if recorder else 0}), flush=True)
    return 0


def _task_scenario(args: argparse.Namespace, command: str) -> tuple[Scenario, RunConfig | None]:
    """The task of `simulate` and `tune`: the flags, or the arm and [task] of --config (a service's
    file; then no task flag beside it)."""
    if args.config is None:
        return Scenario(duration=args.duration, force=args.force, gap=args.gap, tilt=args.tilt,
                        k_f=args.stiffness), None
    from nldamp.app.config import load

    defaults = build_parser().parse_args([command])
    given = [k for k in ("force", "gap", "tilt", "stiffness") if getattr(args, k) != getattr(defaults, k)]
    if given:
        raise NldampError(f"with --config the file's [task] gives the task; drop {', '.join('--' + k for k in given)}")
    config = load(args.config)
    task = config.values["task"]
    return Scenario(arm=config.arm, duration=args.duration, force=task["force"], gap=task["gap"], tilt=task["tilt"],
                    k_f=task["stiffness"]), config


#: the preset each family of `nldamp tune` is given back as (its gains then override the preset's)
FAMILY_PRESET = {"linear": "low_damping", "nonlinear": "nonlinear_damping", "improved": "improved"}


def _family_gains(family: str, law: ForceLaw) -> dict[str, list[float]]:
    """The gains that say ``law`` as its family's preset (a linear law has no α, σ)."""
    return {k: v for k, v in _gains_dict(law).items() if family != "linear" or k in ("ka", "kv")}


def _reproduce(family: str, law: ForceLaw, scenario: Scenario, rate: float | None, config: str | None) -> str:
    """The `nldamp simulate` command that runs this law on this scenario."""
    flags = [f"--{k} {','.join(repr(x) for x in v) if len(set(v)) > 1 else repr(v[0])}"
             for k, v in _family_gains(family, law).items()]
    task = ([f"--config {shlex.quote(config)}"] if config else
            [f"--force {scenario.force!r}", f"--gap {scenario.gap!r}", f"--tilt {scenario.tilt!r}",
             f"--stiffness {scenario.k_f!r}"])
    return " ".join(["nldamp simulate --controller", FAMILY_PRESET[family], *flags, *task,
                     f"--duration {scenario.duration!r}", *([f"--rate {rate!r}"] if rate else [])])


def _snippet(family: str, law: ForceLaw) -> str:
    """A [controller] table the service accepts (nldamp run --config)."""
    lines = ["[controller]", f'preset = "{FAMILY_PRESET[family]}"']
    lines += [f"{k} = [{', '.join(repr(x) for x in v)}]" for k, v in _family_gains(family, law).items()]
    return "\n".join(lines) + "\n"


@contextlib.contextmanager
def _bar(desc: str) -> Iterator[Callable[[float], None]]:
    """A progress bar on stderr (tqdm; silent when stderr is not a terminal)."""
    from tqdm import tqdm

    with tqdm(total=1000, desc=desc, unit="‰", file=sys.stderr, disable=None, leave=False) as bar:
        def update(frac: float) -> None:
            bar.update(max(0, round(frac * 1000) - bar.n))

        yield update


def cmd_tune(args: argparse.Namespace) -> int:
    from nldamp.app import tune

    scenario, config = _task_scenario(args, "tune")
    rate = args.rate if args.rate is not None or config is None else config.values["loop"]["rate"]
    limits = None if config is None else config.limits  # the service's: what would stop the arm
    grid = tune.Grid.coarse() if args.grid == "coarse" else tune.Grid.default()
    workers = args.workers or tune.default_workers()
    t0 = time.perf_counter()
    with _bar("sweep") as bar:
        sweeps = tune.sweep(scenario, grid, rate_hz=rate, workers=workers, progress=bar,
                            extra={"presets": list(PRESETS.values())}, limits=limits)
    wall = time.perf_counter() - t0
    presets = sweeps.pop("presets")
    points = sum(len(s.laws) for s in sweeps.values())
    best: dict[str, tuple[ForceLaw, ForceMetrics, str]] = {}
    for fam, sw in sweeps.items():
        i = sw.best(args.max_overshoot)
        if i is not None and (m := sw.metrics[i]) is not None:
            best[fam] = (sw.laws[i], m, "grid")
    if args.generations:
        for fam in ("nonlinear", "improved"):
            with _bar(f"auto-tune {fam}") as bar:
                law, found = tune.autotune(scenario, fam, args.max_overshoot, sweeps[fam], args.generations, rate,
                                           workers, args.seed, bar, limits)
            old = best.get(fam)
            if (found is not None and found.settling_time_s is not None
                    and (old is None or found.settling_time_s < (old[1].settling_time_s or math.inf))):
                best[fam] = (law, found, "differential evolution")
    paper = PRESETS["nonlinear_damping"]
    c_min, c_max = args.bound_range or (float(paper.kv[0]), float(paper.kv[0] + paper.damping.alpha[0]))
    with _bar("bang-bang bound") as bar:
        bound = tune.bang_bang(scenario, c_min, c_max, rate, workers=workers, progress=bar)
    members = points + len(presets.laws)
    payload: dict[str, Any] = {
        "scenario": {**scenario.to_dict(), "rate_hz": rate}, "max_overshoot_pct": args.max_overshoot,
        "limits": None if limits is None else {"tau_max": limits.tau_max.tolist(), "qd_max": limits.qd_max.tolist(),
                                               "max_force": limits.max_force, "max_moment": limits.max_moment},
        "sweep": {"points": points, "wall_s": round(wall, 2), "workers": workers,
                  "plant_steps_per_s": round(members * round(scenario.duration / scenario.plant_dt) / wall)}}
    for fam in tune.FAMILIES:
        if fam in best:
            law, m, how = best[fam]
            report = _margins(law, scenario, rate)
            payload[fam] = {"gains": _gains_dict(law), "metrics": m.to_dict(), "found_by": how,
                            "simulate": _reproduce(fam, law, scenario, rate, args.config),
                            "stability": {"stable": report.stable,
                                          "outer_decay_per_s": min(a.outer_decay for a in report.axes),
                                          "zeta_min": min(a.zeta_min for a in report.axes),
                                          "sampled_margin": min(a.sampled_margin for a in report.axes)}}
        else:
            payload[fam] = None
    payload["bound"] = {"c_min": bound.c_min, "c_max": bound.c_max,
                        "switch_s": None if bound.best is None else float(bound.switch[bound.best]),
                        "metrics": None if bound.metrics is None else bound.metrics.to_dict()}
    if args.out is not None:
        from nldamp.app import plots

        out = Path(args.out)
        out.mkdir(parents=True, exist_ok=True)
        marks = {f"{f}, best": (m.settling_time_s or math.nan, m.overshoot_pct) for f, (_, m, _) in best.items()}
        for name, s, o in zip(PRESETS, presets.settling, presets.overshoot, strict=True):
            marks[name] = (s, o)
        plots.pareto(sweeps, bound, marks, out / "pareto.png",
                     f"{points} controllers, F_r = {scenario.force:g} N, gap {scenario.gap:g} m, "
                     f"k_f = {scenario.k_f:g} N/m; "
                     f"★ fastest with overshoot ≤ {args.max_overshoot:g} %, ◆ presets")
        (out / "tune.json").write_text(json.dumps(payload, indent=2) + "\n")
    if args.json:
        print(json.dumps(payload, indent=2))
        return 0 if args.law in best else 3
    rows = {fam: m for fam, (_, m, _) in best.items()}
    if bound.metrics is not None:
        rows["bound"] = bound.metrics
    print(f"{points} controllers swept in {wall:.1f} s ({workers} processes); "
          f"best with overshoot ≤ {args.max_overshoot:g} %:")
    print(_table(rows))
    for fam, (_, _, how) in best.items():
        print(f"\n{fam} ({how}): {payload[fam]['simulate']}")
    if args.law not in best:
        print(f"\nno {args.law} controller found within {args.max_overshoot:g} % overshoot"
              + ("" if limits is None else " and the limits of --config"), file=sys.stderr)
        return 3
    print(f"\n# for the service (nldamp run --config), the {args.law} gains:\n" + _snippet(args.law, best[args.law][0]),
          end="")
    return 0


def _margins(law: ForceLaw, scenario: Scenario, rate: float | None) -> Any:
    """Assumption 2 and the sampled loop's margins of ``law`` on the scenario's contact and inner gains."""
    from nldamp.control.stability import margins
    from nldamp.sim.scenario import periods, scenario_inner_gains

    period, _ = periods(scenario, rate)
    inner = scenario_inner_gains(scenario, 1.0 / period).gains
    return margins(law, inner, (scenario.k_f, scenario.k_f, scenario.k_tau), period)


def cmd_stability(args: argparse.Namespace) -> int:
    scenario = Scenario(force=args.force, gap=args.gap, tilt=args.tilt, k_f=args.stiffness, duration=args.duration)
    report = _margins(_law(args.controller, args), scenario, args.rate)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(report.describe())
    return 0 if report.stable else 1


def cmd_config_check(args: argparse.Namespace) -> int:
    from nldamp.app.config import load

    config = load(args.file)
    v = config.values
    duration = v["task"]["duration"]
    print(f"{args.file}: ok — robot {v['robot']['id']!r} ({config.arm.n_joints} joints), backend "
          f"{v['backend']['kind']}, {v['controller']['preset']} at {v['loop']['rate']:g} Hz, "
          f"F_r {v['task']['force']:g} N, " + ("until stopped" if duration == 0 else f"for {duration:g} s"))
    return 0


def cmd_config_example(args: argparse.Namespace) -> int:
    from nldamp.app.config import example

    print(example(args.backend), end="")
    return 0


def cmd_plot(args: argparse.Namespace) -> int:
    from nldamp.app.plots import recording_plots
    from nldamp.remote.recording import read_recording

    recording = read_recording(args.file)
    if not recording.robots:
        raise NldampError(f"{args.file} holds no telemetry")
    out = Path(args.out) if args.out else Path(args.file).with_suffix("")
    for path in recording_plots(recording, out):
        print(path)
    if not recording.complete:
        print(f"note: {args.file} has no footer (its recorder was killed): every flushed message was read",
              file=sys.stderr)
    return 0


def cmd_can_sim(args: argparse.Namespace) -> int:
    import signal
    import threading

    import can

    from nldamp.clock import RealTimeClock, SyncClock
    from nldamp.sim.can.devices import scenario_devices, serve
    from nldamp.sim.sensor import REAL_SENSOR, SensorModel

    scenario = Scenario(gap=args.gap, tilt=args.tilt)
    period = 1.0 / args.rate
    model = SensorModel() if args.ideal else replace(REAL_SENSOR, seed=args.seed)
    channels = (args.channel or "vcan0").split(",")
    try:
        buses = [can.Bus(interface=args.interface, channel=ch) for ch in channels]
    except (can.CanError, OSError, ValueError) as exc:
        raise NldampError(f"cannot open CAN interface {args.interface} channel(s) {channels}: {exc}") from exc
    clock: Clock = SyncClock() if args.lockstep else RealTimeClock()
    try:
        devices = scenario_devices(buses, scenario, nodes=args.nodes, period=period, sensor_model=model,
                                   ati_base=args.ati_base, clock=clock, joint_buses=args.joint_buses,
                                   sensor_bus=args.sensor_bus).peers
    except NldampError:
        for b in buses:
            b.shutdown()
        raise
    stop = threading.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        signal.signal(sig, lambda *_: stop.set())
    threads = [threading.Thread(target=serve, args=(devices, stop, 0.01), name="can-sim")]
    for t in threads:
        t.start()
    names = " and ".join(b.channel_info for b in buses)
    print(f"can-sim: {len(args.nodes)} CiA 402 drives (nodes {args.nodes}) and an ATI sensor at base "
          f"{args.ati_base:#04x} on {names}, {'lockstep (time moves with SYNC)' if args.lockstep else 'real time'}"
          f", period {period * 1e3:g} ms: ready", flush=True)
    try:
        while not stop.wait(0.1):
            if args.duration is not None and clock.now() >= args.duration:
                stop.set()
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=5.0)
        for b in buses:
            b.shutdown()
    stats = {f"bus{i}": d.stats.__dict__ for i, d in enumerate(devices)}
    print(json.dumps(stats), flush=True)
    return 0


def _add_device_args(p: argparse.ArgumentParser) -> None:
    """The simulated arm's options of the device processes (`nldamp sim`, `nldamp can-sim`)."""
    p.add_argument("--ideal", action="store_true", help="exact sensor (default: noise, bias, one sample late)")
    p.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    p.add_argument("--gap", type=_number("gap [m]", 0.0), default=0.05, metavar="M",
                   help="initial distance from tool tip to surface [m] (default 0.05)")
    p.add_argument("--tilt", type=_number("tilt [rad]"), default=0.1, metavar="RAD",
                   help="initial tool angle minus the surface normal angle [rad] (default 0.1)")


def _add_can_args(p: argparse.ArgumentParser | argparse._ArgumentGroup) -> None:
    p.add_argument("--interface", default="socketcan",
                   help="python-can interface (default socketcan; virtual for in-process experiments)")
    p.add_argument("--channel", default=None, metavar="CH[,CH]",
                   help="the bus(es), e.g. can0 or vcan0,vcan1 (bus 0, bus 1, …; can-sim default vcan0)")
    p.add_argument("--nodes", type=_int_list("node ids"), default=[1, 2, 3], metavar="N,N,N",
                   help="CANopen node id of each joint's drive, in joint order (default 1,2,3)")
    p.add_argument("--joint-buses", type=_int_list("joint buses"), default=None, metavar="B,B,B",
                   help="the bus index of each joint's drive (default all on bus 0); e.g. 0,0,1 for 1 kHz")
    p.add_argument("--sensor-bus", type=_one_int("sensor bus"), default=0, metavar="B",
                   help="the bus index of the F/T sensor (default 0)")
    p.add_argument("--ati-base", type=_one_int("ATI base ID"), default=0x68,
                   metavar="ID", help="the ATI sensor's base ID (CAN IDs base<<4 | opcode; default 0x68)")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="nldamp", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser(
        "simulate", help="run the paper's study (Section IV) in simulation",
        description="Simulate the paper's scenario: a 3-link planar arm approaches a flat workpiece and "
                    "presses on it with F_r = 20 N along its normal. Writes CSV time series, PNGs of "
                    "F_x, F_y, τ_z (Figs. 5–7) and arm snapshots (Figs. 3–4), and prints the metrics.")
    _add_scenario_args(sim, [*PRESETS, "all"], "all")
    sim.add_argument("--rate", type=_number("rate [Hz]", 0.0), default=None, metavar="HZ",
                     help="control rate [Hz], a divisor of the 10 kHz plant rate (default: the plant "
                          "rate, i.e. the paper's continuous-time study); e.g. 1000 or 500 as on a CAN bus")
    sim.add_argument("--config", default=None, metavar="FILE.toml",
                     help="the arm ([robot]) and task ([task] force, gap, tilt, stiffness) of a service config")
    sim.add_argument("--out", metavar="DIR", default=None,
                     help="output directory (default ./nldamp-out; with --json, files are written only "
                          "if --out is given)")
    sim.add_argument("--json", action="store_true", help="print only the scenario and metrics as JSON")
    sim.add_argument("--no-plots", action="store_true", help="write CSV and metrics only")
    sim.set_defaults(func=cmd_simulate)

    run = sub.add_parser(
        "run", help="run the control loop on a backend",
        description="Run the paper's scenario through the ControlLoop — the loop that drives a robot — "
                    "on a backend, in real time (default) or lockstep, and print loop statistics, the "
                    "force metrics and any fault. Exit status 1 if a fault stopped the arm.")
    run.add_argument("--config", default=None, metavar="FILE.toml",
                     help="everything below from a TOML file (`nldamp config example`), checked before anything "
                          "starts; SIGHUP reloads what can change live (telemetry rate, log level)")
    run.add_argument("--backend", choices=["sim", "can", "zenoh"], default="sim",
                     help="device backend: sim (default), the in-process simulator; can, CiA 402 drives and an "
                          "ATI sensor on SocketCAN (e.g. served by `nldamp can-sim`); zenoh, the simulator "
                          "process `nldamp sim`")
    _add_scenario_args(run, list(PRESETS), "nonlinear_damping")
    run.add_argument("--rate", type=_number("rate [Hz]", 0.0), default=1000.0, metavar="HZ",
                     help="control rate [Hz] (default 1000)")
    run.add_argument("--lockstep", action="store_true",
                     help="simulated time, as fast as possible (deterministic) instead of real time")
    run.add_argument("--ideal", action="store_true",
                     help="exact sensor, no filter, stepped F_r: the settings of `nldamp simulate --rate`, "
                          "which a lockstep run then reproduces (default: a real sensor — noise, a bias tared "
                          "at start, one sample late — the Kalman filter, F_r ramped)")
    run.add_argument("--seed", type=int, default=0, help="seed of the simulated sensor noise")
    run.add_argument("--until-stopped", action="store_true",
                     help="run until SIGTERM (a service), not the scenario's --duration; with NOTIFY_SOCKET "
                          "set (systemd, Type=notify) READY=1 at the first running cycle, WATCHDOG=1 from "
                          "the cycles (WatchdogSec=), STOPPING=1 on SIGTERM")
    run.add_argument("--rt", action="store_true",
                     help="ask for SCHED_FIFO, mlockall (and --cpu affinity); refusals are reported")
    run.add_argument("--cpu", type=int, default=None, help="with --rt: pin the control thread to this CPU")
    run.add_argument("--json", action="store_true",
                     help='print {"cycles", "overruns", "period_error_us", "compute_us", "metrics", "faults"} '
                          '(and "bus", the frame counters, with --backend can)')
    run.add_argument("--zenoh-listen", default=None, metavar="ENDPOINT",
                     help="serve telemetry and commands over Zenoh at this loopback endpoint "
                          "(nldamp/v1/<robot>/telemetry and .../cmd)")
    run.add_argument("--telemetry", action="store_true",
                     help="serve telemetry and commands through --zenoh-config (a router, deploy/zenoh)")
    run.add_argument("--telemetry-every", type=_one_int("telemetry decimation"), default=10, metavar="N",
                     help="with --zenoh-listen or --telemetry: publish every N-th cycle (default 10)")
    zopts = run.add_argument_group("--backend zenoh")
    zopts.add_argument("--connect", default=None, metavar="ENDPOINT",
                       help="the simulator's Zenoh endpoint (default tcp/127.0.0.1:7447)")
    run.add_argument("--robot", default="arm", help="robot id in the Zenoh key expressions (default arm)")
    run.add_argument("--zenoh-config", default=None, metavar="FILE",
                     help="a Zenoh config file for every Zenoh session of the run (the zenoh backend's, "
                          "--telemetry's) instead of the loopback-only default")
    can_opts = run.add_argument_group("--backend can")
    _add_can_args(can_opts)
    can_opts.add_argument("--bitrate", type=_number("bitrate [bit/s]", 0.0), default=1_000_000, metavar="BIT/S",
                          help="nominal bit rate of the bus(es), for the bus plan (default 1000000)")
    can_opts.add_argument("--response-timeout", type=_number("response timeout [s]", 0.0), default=None,
                          metavar="S", help="how long a cycle waits for TPDOs and F/T answers after SYNC (default: "
                                            "half a period; 1 s with --lockstep)")
    can_opts.add_argument("--allow-overload", action="store_true",
                          help="run even if the bus plan's load is above 90 %%")
    run.set_defaults(func=cmd_run, arm=None, limits=None, model=None)

    tn = sub.add_parser(
        "tune", help="Pareto fronts, the bang-bang bound and auto-tuned gains for a task",
        description="Sweep linear (K_Ap, K_Vp), nonlinear (K_Vp, α, σ) and improved (K_Vp, α, σ, h) controllers on "
                    "the scenario at once (the batch simulator), find the bang-bang bound, refine the best with "
                    "differential evolution, and print the fastest gains within the overshoot allowed, as "
                    "`nldamp simulate` flags and as a [controller] table for `nldamp run --config`. "
                    "Exit status 3 if the chosen law has no gains within the overshoot.")
    tn.add_argument("--max-overshoot", type=_number("max overshoot [%]", 0.0, strict=False), default=5.0,
                    metavar="PCT", help="the overshoot allowed [%%] (default 5)")
    tn.add_argument("--config", default=None, metavar="FILE.toml",
                    help="a service config: the arm ([robot]), the task ([task] force, gap, tilt, stiffness), the "
                         "control rate ([loop] rate, unless --rate) and the limits the gains must keep ([limits])")
    _add_task_args(tn)
    tn.add_argument("--rate", type=_number("rate [Hz]", 0.0), default=None, metavar="HZ",
                    help="control rate [Hz] (default: --config's, else the plant rate as `nldamp simulate`)")
    tn.add_argument("--grid", choices=["default", "coarse"], default="default",
                    help="default: 1000 nonlinear, 288 linear, 1000 improved points; coarse: a quick look")
    tn.add_argument("--generations", type=_count("generations"), default=3, metavar="N",
                    help="generations of differential evolution after the sweep (0: the sweep alone; default 3)")
    tn.add_argument("--bound-range", type=_range, default=None, metavar="LO,HI",
                    help="the damping range [N s/m] of the bang-bang bound (default: the paper's nonlinear "
                         "controller's, K_Vp to K_Vp + α = 20,420)")
    tn.add_argument("--law", choices=list(FAMILY_PRESET), default="improved",
                    help="whose gains to print as a config table (default improved)")
    tn.add_argument("--workers", type=_count("workers"), default=0, metavar="N",
                    help="processes (default 0: one per CPU)")
    tn.add_argument("--seed", type=int, default=0, help="seed of differential evolution")
    tn.add_argument("--out", metavar="DIR", default=None, help="write pareto.png and tune.json there")
    tn.add_argument("--json", action="store_true", help="print the results as JSON")
    tn.set_defaults(func=cmd_tune)

    st = sub.add_parser(
        "stability", help="check Assumption 2 and the sampled loop for any gains, with margins",
        description="Per task axis, over the damping c = K_Vp + ρ ∈ [K_Vp, K_Vp + α]: A_lin of eq. 22 Hurwitz "
                    "(Assumption 2), the decay rates, the smallest damping ratio, the spectral radius of the "
                    "loop sampled at the control rate, and whether the paper's V = xᵀx proof applies "
                    "(docs/stability.md). Exit status 1 if not stable.")
    _add_scenario_args(st, list(PRESETS), "nonlinear_damping")
    st.add_argument("--rate", type=_number("rate [Hz]", 0.0), default=None, metavar="HZ",
                    help="control rate [Hz] of the sampled check (default: the plant rate)")
    st.add_argument("--json", action="store_true", help="print the margins as JSON")
    st.set_defaults(func=cmd_stability)

    cfg = sub.add_parser("config", help="check a config file, or write an example",
                         description="`nldamp config check FILE`: every problem of a `nldamp run --config` file, "
                                     "each with its key, value and what is allowed (exit 2), or what it runs. "
                                     "`nldamp config example [--backend sim|zenoh|can]`: a commented file.")
    cfg_sub = cfg.add_subparsers(dest="config_command", required=True)
    check = cfg_sub.add_parser("check", help="check a config file")
    check.add_argument("file", metavar="FILE.toml")
    check.set_defaults(func=cmd_config_check)
    ex = cfg_sub.add_parser("example", help="print a commented config file")
    ex.add_argument("--backend", choices=["sim", "zenoh", "can"], default="sim")
    ex.set_defaults(func=cmd_config_example)

    zs = sub.add_parser(
        "sim", help="serve the simulated arm over Zenoh (lockstep or real time)",
        description="The paper's arm in its own process. Lockstep (default): a Zenoh queryable that steps "
                    "the plant to each request's time under the torque it carries and answers with the joint "
                    "state and the F/T sample (`nldamp run --backend zenoh --lockstep` drives it). --realtime: "
                    "the plant advances with the wall clock and is the clock master: every tick (--rate) it "
                    "publishes the state and applies the latest torque command for the next period; when "
                    "commands stop for --hold-after the arm holds a safe torque (gravity, damping) until "
                    "enabled again (`nldamp run --backend zenoh`). A "
                    "liveliness token in both. Loopback only unless --zenoh-config says otherwise. Runs until "
                    "SIGTERM/SIGINT, then prints its counters as JSON.")
    zs.add_argument("--realtime", action="store_true", help="advance with the wall clock and publish the state")
    zs.add_argument("--rate", type=_number("rate [Hz]", 0.0), default=1000.0, metavar="HZ",
                    help="with --realtime: state samples per second (default 1000)")
    zs.add_argument("--hold-after", type=_number("hold-after [s]", 0.0), default=0.1, metavar="S",
                    help="with --realtime: hold the safe torque after this long without a command (default 0.1, "
                         "as a CiA 402 drive's 3 missed heartbeats of 50 ms)")
    zs.add_argument("--listen", default=None, metavar="ENDPOINT",
                    help="where to listen (default tcp/127.0.0.1:7447)")
    zs.add_argument("--robot", default="arm", help="robot id in the key expressions (default arm)")
    zs.add_argument("--zenoh-config", default=None, metavar="FILE",
                    help="a Zenoh config file instead of the loopback-only default")
    _add_device_args(zs)
    zs.set_defaults(func=cmd_sim)

    mon = sub.add_parser(
        "monitor", help="watch the telemetry of one robot or many, and record it",
        description="A live terminal view of force vs reference, ρ, the F/T status, the loop's timing and "
                    "faults for one robot (--robot ID) or every robot reachable (default; through a zenohd "
                    "router for many). --record FILE.mcap writes every message to an MCAP file (JSON with a "
                    "schema, the encoding Foxglove reads) that survives the monitor being killed. Runs until "
                    "SIGTERM/SIGINT or --duration; without a terminal (or --plain) prints a JSON summary "
                    "every second.")
    mon.add_argument("--connect", default=None, metavar="ENDPOINT",
                     help="the robot's --zenoh-listen or a router (default tcp/127.0.0.1:7447)")
    mon.add_argument("--zenoh-config", default=None, metavar="FILE",
                     help="a Zenoh config file instead of the loopback-only default (a router, TLS)")
    mon.add_argument("--robot", default="*", help="robot id (default *: every robot)")
    mon.add_argument("--record", default=None, metavar="FILE.mcap", help="record every message to this file")
    mon.add_argument("--duration", type=_number("duration [s]", 0.0), default=None, metavar="S",
                     help="stop after this many seconds")
    mon.add_argument("--plain", action="store_true", help="JSON lines instead of the live table")
    mon.set_defaults(func=cmd_monitor)

    pl = sub.add_parser("plot", help="turn a recording into PNGs",
                        description="One PNG per robot of an MCAP recording (`nldamp monitor --record`): "
                                    "force vs reference, ρ, joint torques, loop timing, faults marked.")
    pl.add_argument("file", metavar="FILE.mcap")
    pl.add_argument("--out", default=None, metavar="DIR", help="where the PNGs go (default: FILE without .mcap)")
    pl.set_defaults(func=cmd_plot)

    cs = sub.add_parser(
        "can-sim", help="serve simulated CiA 402 drives and an ATI sensor on a CAN bus",
        description="The paper's arm as CAN devices in their own process: one CiA 402 drive per joint "
                    "(NMT, SDO, CST state machine, PDOs on SYNC, heartbeat, EMCY) and an ATI Net CAN OEM "
                    "sensor, answering any master — `nldamp run --backend can`, canopen, can-utils. The plant "
                    "advances one period on every SYNC. Runs until SIGTERM/SIGINT (or --duration), then "
                    "prints its frame counters as JSON.")
    _add_can_args(cs)
    cs.add_argument("--rate", type=_number("rate [Hz]", 0.0), default=500.0, metavar="HZ",
                    help="the SYNC rate the drives ship with (the master writes its own, 0x1006; default 500)")
    cs.add_argument("--lockstep", action="store_true",
                    help="device time moves with SYNC only (heartbeats and timeouts in SYNC periods): "
                         "pair with `nldamp run --lockstep` for a deterministic run on any machine")
    _add_device_args(cs)
    cs.add_argument("--duration", type=_number("duration [s]", 0.0), default=None, metavar="S",
                    help="stop after this much device time [s]")
    cs.set_defaults(func=cmd_can_sim)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except NldampError as exc:
        print(f"nldamp: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
