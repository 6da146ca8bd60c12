"""Lockstep over Zenoh: what a step costs between two processes on loopback.

    python bench/zenoh_step.py [--steps N]

Starts `nldamp sim --ideal` on a free loopback port and, from this process through the zenoh
backend, measures one Step request's round trip (a joint-state + F/T reply after advancing the
plant one 1 ms period: 10 RK4 steps of the 3-link arm) — median and p99 — and the steps per
second. Reference in the same run: a bare Zenoh `get` round trip to a queryable in another process
that answers a payload of the same size at once. Then the paper scenario (0.5 s, 1 kHz, exact
sensor) through the ControlLoop over Zenoh against the in-process backend: wall time. Then where
the step's extra over a bare get goes (each piece timed in process), and last the telemetry
publisher's cost per sample (what the loop pays per published cycle).
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import textwrap
import time

import numpy as np
from _machine import cpu_name

from nldamp.app.build import backend_session, sim_session
from nldamp.clock import LockstepClock
from nldamp.control import PRESETS
from nldamp.hal import registry
from nldamp.hal.zenoh.backend import ZenohRobot
from nldamp.hal.zenoh.session import open_session
from nldamp.hal.zenoh.wire import Op
from nldamp.sim.scenario import Scenario

ECHO = textwrap.dedent("""
    import sys, time, zenoh
    from nldamp.hal.zenoh.session import open_session
    s = open_session(listen=sys.argv[1])
    reply = bytes(int(sys.argv[2]))
    q = s.declare_queryable("bench/echo", lambda query: query.reply(query.key_expr, reply))
    print("ready", flush=True)
    sys.stdin.read()
""")


def _endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _stats(ts: list[float]) -> str:
    a = np.array(ts) * 1e6
    return f"median {np.median(a):6.0f} µs, p99 {np.percentile(a, 99):6.0f} µs"


def bare_get(n: int, size: int) -> list[float]:
    ep = _endpoint()
    proc = subprocess.Popen([sys.executable, "-c", ECHO, ep, str(size)], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and "ready" in proc.stdout.readline()
        s = open_session(connect=ep)
        querier = s.declare_querier("bench/echo", timeout=2.0)
        for _ in range(50):  # the route, then warm
            list(querier.get(payload=b"x"))
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            list(querier.get(payload=bytes(48)))
            ts.append(time.perf_counter() - t0)
        s.close()  # type: ignore[no-untyped-call]
        return ts
    finally:
        proc.kill()
        proc.wait()


def telemetry_cost(n: int) -> tuple[float, float]:
    """(median s per publisher call with a subscriber in another session, median s to encode only)."""
    from nldamp.remote.telemetry import TelemetryPublisher, encode_telemetry, telemetry_key

    session = sim_session(Scenario(duration=0.05), PRESETS["nonlinear_damping"], 1000.0)
    rows: list[np.void] = []
    session.loop.observer = lambda r: rows.append(r.copy())
    session.run()
    row = rows[-1]
    ep = _endpoint()
    pub_s, sub_s = open_session(listen=ep), open_session(connect=ep)
    sub = sub_s.declare_subscriber(telemetry_key("arm"), lambda sample: None)
    time.sleep(0.5)
    pub = TelemetryPublisher(pub_s)
    calls, enc = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        pub(row)
        t1 = time.perf_counter()
        encode_telemetry(row)
        enc.append(time.perf_counter() - t1)
        calls.append(t1 - t0)
    pub.close()
    sub.undeclare()  # type: ignore[no-untyped-call]
    sub_s.close()  # type: ignore[no-untyped-call]
    pub_s.close()  # type: ignore[no-untyped-call]
    return float(np.median(calls)), float(np.median(enc))


def breakdown(n: int) -> list[tuple[str, float]]:
    """Median seconds of each piece a lockstep step adds to a bare get, timed in this process."""
    from nldamp.hal.zenoh.wire import State, Step, decode_state, decode_step
    from nldamp.sim.plant import Plant
    from nldamp.sim.sensor import SensorModel
    from nldamp.sim.world import SimWorld
    from nldamp.sim.zenoh_sim import ZenohSim

    sc = Scenario()
    world = SimWorld(Plant(sc.arm, sc.workpiece, sc.q0, dt=sc.plant_dt), sensor=SensorModel(), record=False)
    session = open_session()
    sim = ZenohSim(world, session)
    tau = sc.arm.gravity(np.array(sc.q0))
    sim.apply(Step(Op.ENABLE, 0, 0.0, tau, lease=1))  # this process holds the arm's lease

    def timed(fn: object) -> float:
        ts = []
        for _ in range(n):
            t0 = time.perf_counter()
            fn()  # type: ignore[operator]
            ts.append(time.perf_counter() - t0)
        return float(np.median(ts))

    k = [0]

    def step() -> bytes:
        k[0] += 1
        return Step(Op.STEP, k[0], k[0] * 1e-3, tau, lease=1).encode()

    request = step()
    reply = sim.apply(decode_step(step())).encode()
    state = decode_state(reply)
    q, qd, t, seq = world.joint_state()
    out = [("client: encode the request", timed(step)),
           ("client: decode the reply", timed(lambda: decode_state(reply))),
           ("simulator: decode the request", timed(lambda: decode_step(request))),
           ("simulator: set τ, advance the plant 1 ms (10 RK4 steps)",
            timed(lambda: (world.set_torque(tau), world.advance_to(world.t + 1e-3)))),
           ("simulator: joint state + F/T sample", timed(lambda: (world.joint_state(), world.sensor_sample()))),
           ("simulator: encode the reply", timed(lambda: State(1, seq, t, q, qd, seq, state.wrench).encode()))]
    sim.close()
    session.close()  # type: ignore[no-untyped-call]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--steps", type=int, default=3000)
    args = parser.parse_args()
    print(f"machine: {cpu_name()}\n")
    ep = _endpoint()
    sim = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "sim", "--listen", ep, "--ideal"],
                           stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:
        assert sim.stdout is not None and "ready" in sim.stdout.readline()
        clock = LockstepClock()
        robot, sensor = registry.get("zenoh").open(clock=clock, connect=ep)
        assert isinstance(robot, ZenohRobot)
        link = robot.link
        for _ in range(50):
            clock.sleep_until(clock.now() + 1e-3)
            link.request(Op.STEP)
        ts = []
        t_all = time.perf_counter()
        for _ in range(args.steps):
            clock.sleep_until(clock.now() + 1e-3)
            t0 = time.perf_counter()
            link.request(Op.STEP)
            ts.append(time.perf_counter() - t0)
        wall = time.perf_counter() - t_all
        robot.close()
        sensor.close()
        ref = bare_get(args.steps, 152)
        print(f"lockstep step round trip (1 ms of plant, {args.steps} steps): {_stats(ts)};"
              f" {args.steps / wall:,.0f} steps/s")
        print(f"reference: bare Zenoh get, same reply size, another process: {_stats(ref)}"
              f"  → step = {np.median(ts) / np.median(ref):.2f}× a bare get")
        parts = breakdown(args.steps)
        extra = (np.median(ts) - np.median(ref)) * 1e6
        print(f"where the step's extra {extra:.0f} µs over a bare get goes (each piece's median, in process):")
        for name, sec in parts:
            print(f"  {name:<58} {sec * 1e6:6.1f} µs")
        print(f"  {'sum (the rest: Python callback dispatch, GIL hand-offs in both processes)':<58} "
              f"{sum(sec for _, sec in parts) * 1e6:6.1f} µs")
    finally:
        sim.send_signal(signal.SIGTERM)
        sim.wait(timeout=30)
    sim = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "sim", "--listen", ep, "--ideal"],
                           stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})
    try:  # a fresh simulator: the scenario starts at t = 0
        assert sim.stdout is not None and "ready" in sim.stdout.readline()
        sc = Scenario(duration=0.5)
        clock = LockstepClock()
        robot, sensor = registry.get("zenoh").open(clock=clock, connect=ep, max_age=3.5e-3)
        session = backend_session(sc, PRESETS["nonlinear_damping"], robot, sensor, clock, 1000.0, ideal=True)
        t0 = time.perf_counter()
        session.run()
        over_zenoh = time.perf_counter() - t0
        session.close()
        local = sim_session(sc, PRESETS["nonlinear_damping"], 1000.0, ideal=True)
        t0 = time.perf_counter()
        local.run()
        in_process = time.perf_counter() - t0
        local.close()
        print(f"paper scenario, 0.5 s at 1 kHz through ControlLoop: over Zenoh {over_zenoh:.2f} s "
              f"({over_zenoh / 500 * 1e6:.0f} µs per cycle), in-process {in_process:.2f} s "
              f"({in_process / 500 * 1e6:.0f} µs per cycle)")
    finally:
        sim.send_signal(signal.SIGTERM)
        sim.wait(timeout=30)
    put, enc = telemetry_cost(args.steps)
    print(f"telemetry: one sample published (encode + put, congestion control drop) {put * 1e6:.1f} µs median, "
          f"of which encoding {enc * 1e6:.1f} µs")


if __name__ == "__main__":
    main()
