"""The simulated arm as devices in their own process, from a :class:`~nldamp.app.spec.RunSpec` — the
spec's arm, its task's workpiece and its sensor: over Zenoh for ``nldamp sim`` (:class:`ZenohDevices`),
as CiA 402 drives and an ATI sensor on CAN buses for ``nldamp can-sim`` (:class:`CanDevices`)
(docs/architecture.md). Each serves until a stop event is set, then closes what it opened."""

from __future__ import annotations

import threading
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import can
import zenoh
from numpy.typing import ArrayLike

from nldamp.app import spatial_build
from nldamp.app.spec import RunSpec
from nldamp.clock import Clock, RealTimeClock, SyncClock
from nldamp.errors import ConfigError, NldampError
from nldamp.hal.zenoh.session import DEFAULT_ENDPOINT, open_session
from nldamp.runtime.realtime import configure_realtime
from nldamp.sim.can.devices import SimCanDevices, config_devices, serve
from nldamp.sim.plant import Plant
from nldamp.sim.sensor import REAL_SENSOR, SensorModel
from nldamp.sim.world import SimWorld
from nldamp.sim.zenoh_sim import TAU_MAX, ZenohSim


def sensor_model(ideal: bool, seed: int) -> SensorModel:
    """The simulated F/T sensor: exact (ideal), or a real one (:data:`~nldamp.sim.sensor.REAL_SENSOR`:
    data-sheet noise from ``seed``, a bias, one sample late)."""
    return SensorModel() if ideal else replace(REAL_SENSOR, seed=seed)


@dataclass
class ZenohDevices:
    """``nldamp sim``: the arm served on a Zenoh session as robot ``spec.robot.id``."""

    sim: ZenohSim
    session: zenoh.Session
    where: str  #: the endpoint listened at, or the config file

    @classmethod
    def open(cls, spec: RunSpec, listen: str | None, rate: float | None, hold_after: float,
             rt: bool = False) -> ZenohDevices:
        """Listen at ``listen`` (None: tcp/127.0.0.1:7447, or the spec's Zenoh config alone); lockstep, or
        in real time at ``rate`` [Hz], holding a safe torque ``hold_after`` [s] without a command; ``rt``: the tick
        thread at SCHED_FIFO, as ``nldamp run --rt``'s control thread (Zenoh's threads and this one stay normal)."""
        sensor = sensor_model(spec.backend.ideal, spec.backend.seed)
        # the torques it takes are bounded by the run's torque limit, if the spec has one (else the paper's; a
        # named URDF arm's: its URDF effort)
        tau_max: ArrayLike = TAU_MAX if spec.limits is None else spec.limits.tau_max
        if spec.robot.spatial:
            spatial_build.check(spec)
            spatial = spatial_build.arm_scenario(spec)
            world = spatial_build.spatial_world(spatial, spatial_build.chain_params(spec), sensor, record=False)
            tau_max = spatial.arm.limits.tau_max
        else:
            scenario = spec.scenario()
            plant = Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt)
            chain = spec.chain()
            world = SimWorld(plant, chain.mounting, chain.tool, sensor, record=False)
        endpoint = listen or (None if spec.zenoh.config else DEFAULT_ENDPOINT)
        session = open_session(listen=endpoint, config_file=spec.zenoh.config)
        try:
            sim = ZenohSim(world, session, spec.robot.id, rate=rate, hold_after=hold_after, tau_max=tau_max,
                           on_tick_thread=(lambda: configure_realtime(lock_memory=False)) if rt else None)
        except BaseException:
            session.close()  # type: ignore[no-untyped-call]
            raise
        return cls(sim, session, endpoint or str(spec.zenoh.config))

    def serve(self, stop: threading.Event) -> dict[str, Any]:
        """Until ``stop``; then the simulator's counters."""
        try:
            stop.wait()
        finally:
            self.sim.close()
            self.session.close()  # type: ignore[no-untyped-call]
        return self.sim.stats.summary()


@dataclass
class CanDevices:
    """``nldamp can-sim``: one drive per joint and the sensor on the buses of ``spec.can``."""

    buses: list[can.BusABC]
    peers: list[SimCanDevices]  #: the devices of each bus
    clock: Clock  #: device time: moved by SYNC in lockstep, else the wall's

    @classmethod
    def open(cls, spec: RunSpec, period: float, record: bool = False) -> CanDevices:
        """The buses opened and the robot's devices on them (its drives with their scales, its sensor
        with the tool), SYNC every ``period`` [s] until the master writes its own; ``record``: the planar
        arm's world keeps its trace (a test's comparison; a served robot keeps none, its memory stays flat)."""
        c = spec.can
        robot = spec.can_config(period)  # checked before any bus is opened
        sensor = sensor_model(spec.backend.ideal, spec.backend.seed)
        world = None
        if spec.robot.spatial:  # a URDF arm on its table (nldamp.app.spatial_build), built before any bus opens
            spatial_build.check(spec)
            scenario = spatial_build.arm_scenario(spec)
            if len(robot.joints) != scenario.arm.n_joints:
                raise ConfigError(f"{len(robot.joints)} drives for the {scenario.arm.n_joints} joints of "
                                  f"{scenario.arm.name}: one [[robot.joints]] per joint")
            world = spatial_build.spatial_world(scenario, spatial_build.chain_params(spec), sensor, record=False)
        try:
            buses = [can.Bus(interface=c.interface, channel=ch) for ch in c.channels]
        except (can.CanError, OSError, ValueError) as exc:
            raise NldampError(f"cannot open CAN interface {c.interface} channel(s) {list(c.channels)}: {exc}") from exc
        clock: Clock = SyncClock() if spec.loop.lockstep else RealTimeClock()
        try:
            if world is not None:
                peers = config_devices(buses, robot, world=world, clock=clock).peers
            else:
                chain = spec.chain()
                peers = config_devices(buses, robot, spec.scenario(), mounting=chain.mounting, tool=chain.tool,
                                       sensor_model=sensor, clock=clock, record=record).peers
        except NldampError:
            for b in buses:
                b.shutdown()
            raise
        return cls(buses, peers, clock)

    def serve(self, stop: threading.Event, duration: float | None, ready: Callable[[], None]) -> dict[str, Any]:
        """Answer any master until ``stop`` is set (or the device clock reaches ``duration`` [s]), calling
        ``ready`` once answering; then shut the buses down and give each bus's frame counters."""
        thread = threading.Thread(target=serve, args=(self.peers, stop, 0.01), name="can-sim")
        thread.start()
        ready()
        try:
            while not stop.wait(0.1):
                if duration is not None and self.clock.now() >= duration:
                    stop.set()
        finally:
            stop.set()
            thread.join(timeout=5.0)
            for b in self.buses:
                b.shutdown()
        return {f"bus{i}": d.stats.__dict__ for i, d in enumerate(self.peers)}
