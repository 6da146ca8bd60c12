"""Timestamps along the real-time Zenoh path, for bench/zenoh_realtime.py: run as

    python bench/_path.py OUT.json sim|run ARGS...   (ARGS: those of `nldamp sim` / `nldamp run`)

it wraps, in this process only, the points a state and the torque answering it pass — the simulator's state put,
the backend's state callback, the loop's wake-up on the device clock, its joint read, its torque put, the
simulator's torque callback — then runs the nldamp command and writes {point: [[tick, perf_counter], ...]} to
OUT.json. time.perf_counter is CLOCK_MONOTONIC on Linux, one time line for both processes. Each wrapper costs a
perf_counter call and an append (≈ 0.2 µs); the decode the torque callback repeats to find its tick (≈ 3 µs)
comes after the simulator has taken the command (its own response time does not include it).
"""

from __future__ import annotations

import contextlib
import json
import math
import sys
import time
from typing import Any

from nldamp import cli
from nldamp.clock import DeviceClock
from nldamp.hal.zenoh import backend
from nldamp.hal.zenoh.wire import decode_step
from nldamp.sim import zenoh_sim

POINTS: dict[str, list[tuple[int, float]]] = {}


def _mark(point: str, tick: int, t: float) -> None:
    POINTS.setdefault(point, []).append((tick, t))


def _tick(t: float, period: float) -> int:
    return math.floor(t / period + 1e-6)


class _TimedPublisher:
    """The simulator's state publisher, timing each put (before: the state leaves our code; after: Zenoh took it)."""

    def __init__(self, inner: Any, sim: zenoh_sim.ZenohSim) -> None:
        self.inner, self.sim = inner, sim

    def put(self, payload: bytes) -> None:
        k = self.sim._tick
        _mark("sim_put", k, time.perf_counter())
        self.inner.put(payload)
        _mark("sim_put_done", k, time.perf_counter())

    def undeclare(self) -> None:
        self.inner.undeclare()


def _patch_sim() -> None:
    init, on_torque = zenoh_sim.ZenohSim.__init__, zenoh_sim.ZenohSim._on_torque

    def timed_init(self: zenoh_sim.ZenohSim, *args: Any, **kwargs: Any) -> None:
        init(self, *args, **kwargs)
        if self.realtime:
            self._state_pub = _TimedPublisher(self._state_pub, self)  # type: ignore[assignment]

    def _on_torque(self: zenoh_sim.ZenohSim, sample: Any) -> None:
        t = time.perf_counter()
        on_torque(self, sample)  # first: the simulator's own response time is not to include our decode
        with contextlib.suppress(Exception):  # a malformed one: the simulator's own handling says so
            _mark("sim_torque", _tick(decode_step(sample.payload.to_bytes()).t, self.period), t)

    zenoh_sim.ZenohSim.__init__ = timed_init  # type: ignore[method-assign]
    zenoh_sim.ZenohSim._on_torque = _on_torque  # type: ignore[method-assign]


def _patch_run(period: float) -> None:
    on_state, put = backend.ZenohLink._on_state, backend.ZenohLink.put_torque
    read, sleep = backend.ZenohRobot._read, DeviceClock.sleep_until

    def _on_state(self: backend.ZenohLink, sample: Any) -> None:
        t = time.perf_counter()
        on_state(self, sample)
        if self.latest is not None:
            _mark("state_callback", _tick(self.latest.t, period), t)
            _mark("state_callback_done", _tick(self.latest.t, period), time.perf_counter())

    def sleep_until(self: DeviceClock, deadline: float) -> None:
        sleep(self, deadline)
        _mark("loop_wake", _tick(deadline, period), time.perf_counter())

    def _read(self: backend.ZenohRobot) -> Any:
        t = time.perf_counter()
        got = read(self)
        _mark("loop_read", _tick(got.stamp, period), t)
        return got

    def put_torque(self: backend.ZenohLink, tau: Any) -> float:
        k = -1 if self.latest is None else _tick(self.latest.t, period)
        _mark("loop_put", k, time.perf_counter())
        answered: float = put(self, tau)  # the time of the state the command answers (the backend's stamp)
        _mark("loop_put_done", k, time.perf_counter())
        return answered

    backend.ZenohLink._on_state = _on_state  # type: ignore[method-assign]
    backend.ZenohLink.put_torque = put_torque  # type: ignore[method-assign]
    backend.ZenohRobot._read = _read  # type: ignore[method-assign]
    DeviceClock.sleep_until = sleep_until  # type: ignore[method-assign]


def main() -> int:
    out, args = sys.argv[1], sys.argv[2:]
    rate = float(args[args.index("--rate") + 1]) if "--rate" in args else 1000.0
    if args[0] == "sim":
        _patch_sim()
    else:
        _patch_run(1.0 / rate)
    try:
        return cli.main(args)
    finally:
        with open(out, "w") as f:
            json.dump(POINTS, f)



if __name__ == "__main__":
    sys.exit(main())
