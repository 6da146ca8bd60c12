"""A live view of one robot's or many robots' telemetry (``nldamp monitor``), optionally recorded.

:class:`Monitor` subscribes to ``nldamp/v1/<robot>/telemetry`` and ``…/fault`` (``robot="*"``: every
robot the session can reach, e.g. through a ``zenohd`` router) and keeps, per robot, the latest
sample, the samples lost on the way (gaps in the cycle count beyond the decimation), the period
error and compute time of the recent cycles and the faults; :meth:`Monitor.table` draws them
(``rich``). With a :class:`~nldamp.remote.recording.Recorder` every message also goes to an MCAP file.

A fault is published once, when it happens; a monitor that comes later asks the robots for the fault they are
latched in (the publisher's queryable on ``…/fault``): at its start, and again when a robot's first sample
arrives (its queryable is known by then). Each fault is kept and recorded once, however often it comes.
"""

from __future__ import annotations

import json
import threading
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from nldamp.errors import ConfigError
from nldamp.hal.zenoh.wire import VERSION, ZenohError, key
from nldamp.remote.recording import Recorder
from nldamp.remote.telemetry import decode_telemetry, fault_key, telemetry_key

WINDOW = 500  #: recent samples the timing figures are taken over


@dataclass
class RobotView:
    latest: dict[str, Any]
    samples: int = 0
    lost: int = 0  #: samples that never came (cycle gaps beyond the publisher's decimation)
    step: int = 0  #: the decimation seen: the smallest cycle gap
    period_error: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW))
    compute: deque[float] = field(default_factory=lambda: deque(maxlen=WINDOW))
    faults: list[dict[str, Any]] = field(default_factory=list)
    received: float = field(default_factory=time.monotonic)
    fault_ids: set[tuple[Any, ...]] = field(default_factory=set)  #: (code, cycle, t) of those in ``faults``


def _robot_of(key_expr: zenoh.KeyExpr) -> str:
    """The robot of ``nldamp/v1/<robot>/…``; ZenohError if that is not a robot id (a reply may come on any key
    that matches the query's, wildcards and all)."""
    robot = str(key_expr).split("/")[2]
    try:
        key(robot, "fault")
    except ConfigError as exc:
        raise ZenohError(str(exc)) from None
    return robot


class Monitor:
    def __init__(self, session: zenoh.Session, robot: str = "*", recorder: Recorder | None = None) -> None:
        self.recorder = recorder
        self.robots: dict[str, RobotView] = {}
        self.malformed = 0
        self._lock = threading.Lock()
        tel = telemetry_key(robot) if robot != "*" else f"nldamp/v{VERSION}/*/telemetry"  # key() takes no wildcard
        flt = fault_key(robot) if robot != "*" else f"nldamp/v{VERSION}/*/fault"
        self._session = session
        self._subs = [session.declare_subscriber(tel, self._on_telemetry),
                      session.declare_subscriber(flt, self._on_fault)]
        self._ask_latched(flt)

    def _ask_latched(self, key_expr: str) -> None:
        """Ask the robots matching ``key_expr`` for their latched fault; the replies come as faults do."""
        self._session.get(key_expr, self._on_reply, target=zenoh.QueryTarget.ALL)

    def _on_reply(self, reply: zenoh.Reply) -> None:
        if reply.ok is not None:
            self._on_fault(reply.ok)

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        try:
            robot = _robot_of(sample.key_expr)
            msg = decode_telemetry(sample.payload.to_bytes())
        except ZenohError:
            with self._lock:
                self.malformed += 1
            return
        with self._lock:
            view = self.robots.get(robot)
            first = view is None or not view.latest
            if view is None:
                view = self.robots[robot] = RobotView(msg)
            elif not view.latest:  # its fault came first
                view.latest = msg
            else:
                gap = msg["cycle"] - view.latest["cycle"]
                if gap > 0:
                    view.step = gap if view.step == 0 else min(view.step, gap)
                    view.lost += max(0, gap // view.step - 1)
                view.latest = msg
            view.samples += 1
            view.received = time.monotonic()
            view.period_error.append(msg["period_error"])
            view.compute.append(msg["compute"])
            if self.recorder is not None:
                self.recorder.telemetry(robot, msg)
        if first:
            self._ask_latched(fault_key(robot))

    def _on_fault(self, sample: zenoh.Sample) -> None:
        try:
            robot = _robot_of(sample.key_expr)
            fault = json.loads(sample.payload.to_bytes())
            if not (isinstance(fault, dict) and {"code", "message", "t"} <= set(fault)
                    and isinstance(fault["code"], str) and isinstance(fault["t"], int | float)
                    and isinstance(fault.get("cycle", 0), int)):
                raise ValueError("not a fault record")
        except (ValueError, ZenohError):
            with self._lock:
                self.malformed += 1
            return
        with self._lock:
            view = self.robots.setdefault(robot, RobotView({}))
            identity = (fault["code"], fault.get("cycle"), fault["t"])
            if identity in view.fault_ids:  # published and then asked for: the same fault
                return
            view.fault_ids.add(identity)
            view.faults.append(fault)
            if self.recorder is not None:
                self.recorder.fault(robot, fault)

    def summary(self) -> dict[str, Any]:
        with self._lock:
            return {name: {"samples": v.samples, "lost": v.lost, "faults": [f["code"] for f in v.faults],
                           "state": v.latest.get("state")} for name, v in sorted(self.robots.items())}

    def table(self) -> Any:
        """The live view: one row per robot (a ``rich`` Table)."""
        from rich.table import Table  # extra monitor

        t = Table(title="nldamp telemetry", expand=True)
        # the task axes: (x, y, τ_z) of a planar arm, (x, y, z, rx, ry, rz) of an SE(3) arm (the telemetry says which)
        for col in ("robot", "state", "t [s]", "F_s [N, N m]", "F_r [N, N m]", "ρ", "F/T",
                    "period err p50/p99 [µs]", "compute p50/p99 [µs]", "samples (lost)", "last fault"):
            t.add_column(col, overflow="fold")
        now = time.monotonic()
        with self._lock:
            for name, v in sorted(self.robots.items()):
                m = v.latest
                if not m:
                    t.add_row(name, "?", *[""] * 8, _fault_text(v))
                    continue
                stale = now - v.received > 1.0
                state = f"[red]{m['state']}[/red]" if m["state"] in ("stopping", "stopped") else m["state"]
                t.add_row(name, state + (" [yellow](silent)[/yellow]" if stale else ""), f"{m['t']:.3f}",
                          _vec(m["f_meas"]), _vec(m["f_ref"]), _vec(m["rho"], "{:.0f}"), m["ft"],
                          _pct(v.period_error), _pct(v.compute), f"{v.samples} ({v.lost})", _fault_text(v))
        return t

    def flush(self) -> None:
        """Push what the recorder holds to the file (the CLI calls it a few times a second)."""
        with self._lock:
            if self.recorder is not None:
                self.recorder.flush()

    def close(self) -> None:
        for s in self._subs:
            s.undeclare()  # type: ignore[no-untyped-call]
        with self._lock:  # a callback still running finishes first; none records after this
            self.recorder = None


def _vec(a: np.ndarray, fmt: str = "{:+.2f}") -> str:
    return ", ".join("—" if not np.isfinite(x) else fmt.format(x) for x in a)


def _pct(values: deque[float]) -> str:
    if not values:
        return "—"
    a = np.array(values) * 1e6
    return f"{np.percentile(a, 50):.0f} / {np.percentile(a, 99):.0f}"


def _fault_text(v: RobotView) -> str:
    if not v.faults:
        return "—"
    f = v.faults[-1]
    more = f" (+{len(v.faults) - 1})" if len(v.faults) > 1 else ""
    from rich.markup import escape  # extra monitor

    return f"[red]{escape(str(f['code']))}[/red] at {f['t']:.3f} s: {escape(str(f['message']))}{more}"
