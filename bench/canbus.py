"""The CAN path: frames and bus load per cycle, CPU per cycle, and what the drives' delay costs.

    python bench/canbus.py [--cycles N]

1. Bus plan of the 3-joint arm with the ATI sensor (1 Mbit/s classic CAN): frames per cycle and
   worst-case load at 500 Hz and 1 kHz, all on one bus, the sensor on its own bus, and the joints
   split over two buses (1-2 | 3 + sensor).
2. Time per cycle of the master's cyclic path in-process (CanRobot.read + CanForceSensor.read +
   CanRobot.write: drain, heartbeat, SYNC, F/T request, 6 TPDOs and 2 F/T answers decoded, 3 RPDOs)
   on python-can's virtual bus, in one thread: the simulated devices answer inside the master's
   receive calls and their time is measured and taken out (with the devices in a thread of the
   same process the GIL hand-offs dominate and the figure swings 2-3× from run to run). Reference
   in the same run: one bare python-can virtual send + receive (thread CPU time), and the
   in-process sim backend's read + read + write.
3. The paper scenario at 500 Hz and 1 kHz, nonlinear damping, exact sensor: `nldamp simulate`
   (no transport delay) against the in-process backend with the CST drives' one period of
   actuation delay, with the loop's one-period state prediction and without it.
"""

from __future__ import annotations

import argparse
import statistics
import time
import uuid
from dataclasses import replace

import can
import numpy as np
from _machine import cpu_name

from nldamp.app.build import paper_loop
from nldamp.app.session import Session
from nldamp.clock import LockstepClock
from nldamp.control import PRESETS
from nldamp.hal import registry
from nldamp.hal.can.busplan import Bus
from nldamp.hal.can.config import EXAMPLE_SCALE, CanConfig
from nldamp.sim.can.devices import SimCanDevices, scenario_devices
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, simulate
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld

LAW = PRESETS["nonlinear_damping"]


def bus_plans() -> None:
    print("bus plan, 3 CiA 402 joints + ATI sensor, 1 Mbit/s classic CAN (worst-case stuffing):")
    for rate in (500.0, 1000.0):
        cfg = CanConfig.make((1, 2, 3), EXAMPLE_SCALE, period=1.0 / rate)
        one = cfg.plan([Bus("can0")], allow_overload=True)
        two = CanConfig.make((1, 2, 3), EXAMPLE_SCALE, period=1.0 / rate, sensor_bus=1).plan(
            [Bus("can0"), Bus("can1")], allow_overload=True)
        split = CanConfig.make((1, 2, 3), EXAMPLE_SCALE, buses=(0, 0, 1), period=1.0 / rate, sensor_bus=1).plan(
            [Bus("can0"), Bus("can1")], allow_overload=True)
        b = one.bus("can0")
        a, s = two.bus("can0"), two.bus("can1")
        x, y = split.bus("can0"), split.bus("can1")
        print(f"  {rate:6.0f} Hz  one bus: {len(b.cycle_ids)} frames, {b.cycle_bits} bits/cycle, load "
              f"{100 * b.load:5.1f} %")
        print(f"           sensor on its own bus: {len(a.cycle_ids)} frames {100 * a.load:5.1f} % | "
              f"{len(s.cycle_ids)} frames {100 * s.load:5.1f} %")
        print(f"           joints 1-2 | joint 3 + sensor: {len(x.cycle_ids)} frames {100 * x.load:5.1f} % | "
              f"{len(y.cycle_ids)} frames {100 * y.load:5.1f} %")


def bare_round_trip(n: int) -> float:
    ch = uuid.uuid4().hex
    a, b = can.Bus(interface="virtual", channel=ch), can.Bus(interface="virtual", channel=ch)
    msg = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
    try:
        t0 = time.thread_time()
        for _ in range(n):
            a.send(msg)
            b.recv(1.0)
        return (time.thread_time() - t0) / n
    finally:
        a.shutdown()
        b.shutdown()


class _TimedDevicesBus(can.BusABC):  # type: ignore[misc]
    """The master's virtual bus; each receive first lets the devices handle what is queued, and
    the time they take is kept apart, so the master's own share of a cycle can be told."""

    def __init__(self, channel: str, devices: SimCanDevices) -> None:
        self._inner = can.Bus(interface="virtual", channel=channel)
        self.devices = devices
        self.device_time = 0.0
        super().__init__(channel=channel)

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        self._inner.send(msg, timeout)

    def recv(self, timeout: float | None = None) -> can.Message | None:
        t0 = time.perf_counter()
        self.devices.process_pending()
        self.device_time += time.perf_counter() - t0
        return self._inner.recv(0.0)  # type: ignore[no-any-return]

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


def can_cycle_cpu(cycles: int) -> tuple[float, float, dict[str, int]]:
    """(master's time per cycle, the devices' time per cycle, bus counters), one thread: the
    devices run inside the master's receive calls and their time is subtracted."""
    clock = LockstepClock()
    ch = uuid.uuid4().hex
    devices = scenario_devices(can.Bus(interface="virtual", channel=ch), period=2e-3, sensor_model=SensorModel(),
                               clock=clock)
    bus = _TimedDevicesBus(ch, devices)
    cfg = CanConfig.make((1, 2, 3), EXAMPLE_SCALE, period=2e-3, response_timeout=1.0)
    try:
        robot, sensor = registry.get("can").open(config=cfg, clock=clock, bus=bus)
        with robot, sensor:
            robot.enable()
            tau = np.zeros(3)
            master, dev = [], []
            for _ in range(cycles):
                clock.sleep_until(clock.now() + 2e-3)
                d0, t0 = bus.device_time, time.perf_counter()
                robot.read()
                sensor.read()
                robot.write(tau)
                devices.process_pending()  # the RPDOs, outside the timed window as on a real bus
                spent = bus.device_time - d0
                master.append(time.perf_counter() - t0 - spent)
                dev.append(spent)
            stats = robot.master.stats.to_dict()  # type: ignore[attr-defined]
        return statistics.median(master), statistics.median(dev), stats
    finally:
        bus.shutdown()
        devices.bus.shutdown()


def sim_cycle_cpu(cycles: int) -> float:
    sc = Scenario()
    clock = LockstepClock()
    world = SimWorld(Plant(sc.arm, sc.workpiece, sc.q0, dt=sc.plant_dt), sensor=SensorModel(), record=False)
    robot, sensor = registry.get("sim").open(world=world, clock=clock)
    robot.enable()
    tau = np.zeros(3)
    cpu = []
    for _ in range(cycles):
        clock.sleep_until(clock.now() + 2e-3)
        c0 = time.thread_time()
        robot.read()
        sensor.read()
        robot.write(tau)
        cpu.append(time.thread_time() - c0)
    robot.close()
    return statistics.median(cpu)


def delayed(rate: float, predict: bool) -> dict[str, object]:
    sc = Scenario()
    clock = LockstepClock()
    world = SimWorld(Plant(sc.arm, sc.workpiece, sc.q0, dt=sc.plant_dt), sensor=SensorModel())
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / rate, actuation_delay=1)
    loop = paper_loop(sc, LAW, robot, sensor, clock, rate, ideal=True)
    loop.config = replace(loop.config, predict_delay=predict)
    m = Session(sc, loop, clock, world=world).run().to_dict()
    faults = [f.code.value for f in loop.report.faults]
    return {**m, "faults": faults}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--cycles", type=int, default=3000)
    args = parser.parse_args()
    print(f"machine: {cpu_name()}\n")
    bus_plans()
    print()
    ref = bare_round_trip(args.cycles)
    sim = sim_cycle_cpu(args.cycles)
    cpu, dev, stats = can_cycle_cpu(args.cycles)
    frames = (stats["sent"] + stats["received"]) / stats["exchanges"]
    print(f"time per cycle (median of {args.cycles}, one thread, the devices' share taken out):")
    print(f"  CAN path, master (read + read + write, {frames:.1f} frames): {cpu * 1e6:7.1f} µs   "
          f"(the simulated devices: {dev * 1e6:.1f} µs)")
    print(f"  reference: one virtual-bus send + receive      {ref * 1e6:7.1f} µs   → CAN path = {cpu / ref:.1f}×")
    print(f"  reference: sim backend read + read + write     {sim * 1e6:7.1f} µs")
    print()
    print("the drives' one period of actuation delay, paper scenario, nonlinear damping, exact sensor:")
    keys = ("contact_time_s", "overshoot_pct", "settling_time_s", "contact_losses", "final_force_n")
    print(f"  {'':34}" + "".join(f"{k:>17}" for k in keys))
    for rate in (500.0, 1000.0):
        rows = {"simulate (no delay)": {**simulate(Scenario(), LAW, rate).metrics.to_dict(), "faults": []},
                "delay 1, state predicted": delayed(rate, True),
                "delay 1, not predicted": delayed(rate, False)}
        for name, m in rows.items():
            cells = "".join(f"{'—' if m[k] is None else format(m[k], '.4g'):>17}" for k in keys)
            print(f"  {rate:5.0f} Hz {name:26}{cells}  {' '.join(m['faults']) or ''}")  # type: ignore[arg-type]


if __name__ == "__main__":
    main()
