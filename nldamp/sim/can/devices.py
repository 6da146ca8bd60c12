"""The device set of one simulated arm: on each bus a :class:`SimCanDevices` that receives the
frames, routes them to the drives and the sensor, sends their answers and runs their timers on an
injected clock; :func:`scenario_devices` builds the set of a scenario's arm (what
``nldamp can-sim`` serves), :func:`config_devices` the set a :class:`~nldamp.hal.can.config.CanConfig`
describes (the master's description of the same robot, joint by joint).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from typing import Any

import can
import canopen

from nldamp.clock import Clock, RealTimeClock, SyncClock
from nldamp.errors import ConfigError, FrameError
from nldamp.ft.frames import SensorMounting, ToolLoad
from nldamp.hal.can.ati import ati_ids
from nldamp.hal.can.canopen301 import (
    HEARTBEAT_BASE,
    NMT_ID,
    SDO_REQUEST_BASE,
    SYNC_ID,
    NmtState,
    canopen_ids,
    decode_heartbeat,
    decode_nmt,
    decode_sync,
)
from nldamp.hal.can.config import EXAMPLE_SCALE, CanConfig
from nldamp.hal.can.frame import Frame, error_message, from_message, to_message
from nldamp.hal.can.scaling import JointScale
from nldamp.sim.can.arm import SimCanArm
from nldamp.sim.can.ati import SimAtiSensor
from nldamp.sim.can.drive import SimDrive
from nldamp.sim.can.faults import Fault, FaultInjector
from nldamp.sim.can.od import DriveConfig
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld

log = logging.getLogger(__name__)


@dataclass
class DeviceStats:
    """Counters of :class:`SimCanDevices` (what arrived and what became of it)."""

    received: int = 0
    sent: int = 0
    syncs: int = 0
    sdo_requests: int = 0
    rpdos: int = 0
    ati_requests: int = 0
    malformed: int = 0  #: wrong DLC or content: counted and dropped
    unknown_id: int = 0  #: an ID no simulated device uses: counted and dropped
    ignored: int = 0  #: valid, but not for the device's NMT state (e.g. RPDO in pre-operational)
    error_frames: int = 0
    send_errors: int = 0
    faults: list[str] = field(default_factory=list)  #: injected faults, as applied


class _FrameNetwork(canopen.Network):
    """A canopen network that never connects: what canopen sends (SDO responses) goes to
    ``send`` as a :class:`Frame` (canopen's documented hook for a custom back end)."""

    def __init__(self, devices: SimCanDevices) -> None:
        super().__init__()
        self._devices = devices

    def send_message(self, can_id: int, data: bytes, remote: bool = False) -> None:
        self._devices.send(Frame(can_id, bytes(data)))


class SimCanDevices:
    """The simulated devices of one bus: an arm's drives and/or an ATI sensor (:mod:`nldamp.sim.can`).
    Nothing is sent before :meth:`start` (the boot-up messages).

    Deterministic stepping (tests): :meth:`process_pending` handles everything queued on the bus,
    then runs the timers at ``clock.now()``. A device process: :meth:`run` until a stop event, or
    :meth:`serving` for a background thread. Everything a frame causes happens in the thread that
    processes it; :meth:`inject` and :meth:`clear` may be called from any thread. With a
    :class:`~nldamp.clock.SyncClock` the devices' time moves one period with every SYNC.
    """

    def __init__(self, bus: can.BusABC, arm: SimCanArm | None = None, sensor: SimAtiSensor | None = None,
                 clock: Clock | None = None, nodes: Sequence[int] | None = None) -> None:
        if arm is None and sensor is None:
            raise ConfigError("SimCanDevices needs an arm, a sensor or both")
        self.bus = bus
        self.arm = arm
        #: the arm's drives on this bus (``nodes``; default all): an arm split over buses has one
        #: SimCanDevices per bus, and advances once every bus has had its SYNC
        self.drives: list[SimDrive] = [] if arm is None else \
            (list(arm.drives) if nodes is None else [arm.drive(n) for n in nodes])
        self.sensor = sensor
        self.clock: Clock = clock or RealTimeClock()
        self.stats = DeviceStats()
        self.started = False
        self.faults = FaultInjector(self.drives, sensor, self.send, self.send_error_frame, self.now,
                                    self.stats.faults)
        self._network = _FrameNetwork(self)
        self._seq = 0
        self.peers: list[SimCanDevices] = [self]  #: the devices of every bus of this arm
        if arm is not None:
            arm.attach(self)
            for d in self.drives:
                d.attach(self)
                self._network.add_node(d.dictionary.local)
            if sensor is not None:
                self._check_sensor_ids(sensor)

    def _check_sensor_ids(self, sensor: SimAtiSensor) -> None:
        taken = {i for d in self.drives for i in canopen_ids(d.node)}
        clash = sorted(taken & set(ati_ids(sensor.base)))
        if clash:
            raise ConfigError(f"ATI base {sensor.base:#04x} occupies IDs {clash[0]:#05x}.. that drives use: "
                              f"choose a base outside the CANopen ranges, e.g. 0x68")

    # ---------------------------------------------------------------- what the drives send through

    def now(self) -> float:
        return self.clock.now()

    def send(self, frame: Frame) -> None:
        try:
            self.bus.send(to_message(frame))
            self.stats.sent += 1
        except can.CanError as exc:
            self.stats.send_errors += 1
            log.warning("could not send %s: %s", frame, exc)

    def send_tpdo(self, node: int, number: int, frame: Frame, seq: int) -> None:
        out = self.faults.tpdo(node, number, frame, seq)
        if out is not None:
            self.send(out)

    def heartbeat_allowed(self, node: int) -> bool:
        return self.faults.heartbeat_allowed(node)

    def send_error_frame(self, error: str) -> None:
        """A SocketCAN-style error frame (:data:`~nldamp.hal.can.frame.BUS_ERRORS`). The virtual bus
        delivers it to the other bus objects as a python-can error frame; a SocketCAN bus may
        refuse to send one (the kernel generates error frames, user space normally does not):
        then it is counted in send_errors and logged."""
        try:
            self.bus.send(error_message(error))
            self.stats.sent += 1
        except (can.CanError, OSError, ValueError) as exc:
            self.stats.send_errors += 1
            log.warning("bus error frame not sent on %s: %s", self.bus.channel_info, exc)

    # ---------------------------------------------------------------- fault injection

    def inject(self, kind: str, node: int | None = None, **parameters: Any) -> None:
        """Queue a fault (:data:`~nldamp.sim.can.faults.FAULT_KINDS`, parameters as
        :class:`~nldamp.sim.can.faults.Fault`); it takes effect at the next processing step.

        Examples: ``inject("drop_tpdo", node=2, count=3)``, ``inject("emcy", node=1, code=0x4310)``,
        ``inject("heartbeat_stop", node=3)``, ``inject("ati_status", bits=0x8040, count=5)``.
        Parameters that do not belong to ``kind`` are refused (ConfigError), as are unknown nodes.
        """
        self.faults.inject(Fault(kind, node, **parameters))

    def clear(self, kind: str | None = None, node: int | None = None) -> None:
        """Queue the end of injected faults (all, or of one kind and/or node): :meth:`FaultInjector.clear`."""
        self.faults.clear(kind, node)

    # ---------------------------------------------------------------- running

    def start(self) -> None:
        """Power up: every drive sends its boot-up message and enters pre-operational."""
        if self.started:
            return
        self.started = True
        for d in self.drives:
            d.boot()

    def process_pending(self) -> int:
        """Handle every frame queued on the bus now, run the timers; returns the frames handled."""
        self.start()
        handled = 0
        while True:
            self._step()
            msg = self.bus.recv(timeout=0.0)
            if msg is None:
                break
            self._handle(msg)
            handled += 1
        self._step()
        return handled

    def poll(self, timeout: float) -> int:
        """Wait up to ``timeout`` [s] (less when a timer is due) for a frame, then handle it and
        everything behind it; returns the frames handled."""
        self.start()
        self._step()
        wait = timeout
        due = self.next_timer()
        if due is not None:
            wait = max(0.0, min(wait, due - self.now()))
        msg = self.bus.recv(timeout=wait)
        if msg is None:
            self._step()
            return 0
        self._handle(msg)
        return 1 + self.process_pending()

    def run(self, stop: threading.Event, max_wait: float = 0.01) -> None:
        """Serve the bus until ``stop`` is set (a device process's main loop)."""
        self.start()
        while not stop.is_set():
            self.poll(max_wait)

    @contextmanager
    def serving(self, max_wait: float = 0.002) -> Iterator[SimCanDevices]:
        """Run :meth:`run` in a background thread for the duration of the block."""
        stop = threading.Event()
        thread = threading.Thread(target=self.run, args=(stop, max_wait), name="sim-can-devices", daemon=True)
        thread.start()
        try:
            yield self
        finally:
            stop.set()
            thread.join(timeout=5.0)

    def next_timer(self) -> float | None:
        due = [t for t in (self.faults.next_due(), *(d.next_timer() for d in self.drives)) if t is not None]
        return min(due) if due else None

    def _step(self) -> None:
        """Injected faults, late frames due, drive timers."""
        self.faults.apply_queued()
        now = self.now()
        self.faults.release_due(now)
        for d in self.drives:
            d.tick(now)

    # ---------------------------------------------------------------- receiving

    def _handle(self, msg: can.Message) -> None:
        self.stats.received += 1
        if msg.is_error_frame:
            self.stats.error_frames += 1
            return
        try:
            self._route(from_message(msg))
        except FrameError as exc:
            self.stats.malformed += 1
            log.debug("dropped: %s", exc)

    def _route(self, frame: Frame) -> None:
        cid = frame.can_id
        if self.sensor is not None and cid >> 4 == self.sensor.base:
            self._to_sensor(frame, self.sensor)
            return
        if self.arm is None:
            self.stats.unknown_id += 1
            return
        if cid == NMT_ID:
            nmt = decode_nmt(frame)
            for d in self.drives:
                if nmt.node in (0, d.node):
                    d.on_nmt(nmt.command)
        elif cid == SYNC_ID:
            self._sync(frame, self.arm)
        elif not self._to_drives(frame):
            self._heartbeat(frame)

    def _to_sensor(self, frame: Frame, sensor: SimAtiSensor) -> None:
        """An ATI request, answered once the cycle in progress is done (:meth:`SimCanArm.after_cycle`)."""
        self.stats.ati_requests += 1
        arm = next((p.arm for p in self.peers if p.arm is not None), None)

        def answer() -> None:
            try:
                for reply in sensor.handle(frame):
                    self.send(reply)
            except FrameError as exc:
                self.stats.malformed += 1
                log.debug("dropped: %s", exc)

        if arm is None:
            answer()
        else:
            arm.after_cycle(answer)

    def _sync(self, frame: Frame, arm: SimCanArm) -> None:
        decode_sync(frame)
        self.stats.syncs += 1
        self._seq += 1
        self.faults.at_sync()
        if isinstance(self.clock, SyncClock):
            self.clock.advance(arm.period)
        arm.on_sync(self, self._seq)  # time passes for the world whatever the NMT states
        if self.faults.late_rpdos:  # late RPDOs reach their drives once this SYNC has latched (on every bus)
            arm.after_cycle(self._late_rpdos)

    def _late_rpdos(self) -> None:
        for node, frame in self.faults.take_late_rpdos():
            for d in self.drives:
                if d.node == node and (pdo := d.rpdo_ids().get(frame.can_id)) is not None:
                    d.on_rpdo(pdo, frame)

    def _to_drives(self, frame: Frame) -> bool:
        """An SDO request or RPDO to a drive on this bus (False: none of theirs)."""
        cid = frame.can_id
        taken = False
        for d in self.drives:
            if cid == SDO_REQUEST_BASE + d.node:
                if frame.dlc != 8:
                    raise FrameError(f"SDO request {frame} to node {d.node}: expected DLC 8, got {frame.dlc}")
                self.stats.sdo_requests += 1
                taken = True
                if not d.on_sdo(frame):
                    self.stats.ignored += 1
            elif cid in (rpdos := d.rpdo_ids()):
                self.stats.rpdos += 1
                taken = True
                if self.faults.rpdo_late(d.node, frame, self._seq):
                    continue  # injected: it reaches the drive after the next SYNC
                if not d.on_rpdo(rpdos[cid], frame):
                    if d.nmt is NmtState.OPERATIONAL:
                        self.stats.malformed += 1
                    else:
                        self.stats.ignored += 1
        return taken

    def _heartbeat(self, frame: Frame) -> None:
        """Another node's heartbeat (the master's), for the drives that watch it; else an unknown ID."""
        cid = frame.can_id
        if HEARTBEAT_BASE < cid <= HEARTBEAT_BASE + 127 and cid - HEARTBEAT_BASE not in {d.node for d in self.drives}:
            node = cid - HEARTBEAT_BASE
            decode_heartbeat(frame)  # valid even if nobody watches it
            watchers = [d for d in self.drives if d.watches(node)]
            for d in watchers:
                d.on_heartbeat(node, self.now())
            if not watchers:
                self.stats.ignored += 1
            return
        self.stats.unknown_id += 1


# ============================================================================================
# the device set


def scenario_devices(bus: can.BusABC | Sequence[can.BusABC], scenario: Scenario | None = None, *,
                     nodes: Sequence[int] = (1, 2, 3), scales: JointScale | Sequence[JointScale] = EXAMPLE_SCALE,
                     period: float = 1e-3, ati_base: int | None = 0x68, sensor_model: SensorModel | None = None,
                     mounting: SensorMounting | None = None, tool: ToolLoad | None = None,
                     config: DriveConfig | None = None, clock: Clock | None = None, record: bool = False,
                     joint_buses: Sequence[int] | None = None, sensor_bus: int = 0) -> SimCanDevices:
    """The devices of a scenario's arm (default: the paper's study): its plant in a
    :class:`SimWorld` (recorded if ``record``; the sensor ``mounting`` and the ``tool`` it
    carries), one drive per joint with the joint's node id and scale (one scale for all, or one
    each: rated torque, counts per revolution, gear ratio, direction, zero offset) and, unless
    ``ati_base`` is None, the ATI sensor — what ``nldamp can-sim`` serves. Call
    :meth:`SimCanDevices.start` (or run it).

    On several buses (a list; ``joint_buses[j]`` and ``sensor_bus`` are indices into it) each bus
    gets its own SimCanDevices over the same arm; the first is returned, all are in its ``peers``
    (serve them together with :func:`serve`)."""
    sc = scenario or Scenario()
    plant = Plant(sc.arm, sc.workpiece, sc.q0, dt=sc.plant_dt)
    world = SimWorld(plant, mounting, tool, sensor_model, record=record)
    return world_devices(bus, world, nodes=nodes, scales=scales, period=period, ati_base=ati_base, config=config,
                         clock=clock, joint_buses=joint_buses, sensor_bus=sensor_bus)


def world_devices(bus: can.BusABC | Sequence[can.BusABC], world: SimWorld, *, nodes: Sequence[int],
                  scales: JointScale | Sequence[JointScale] = EXAMPLE_SCALE, period: float = 1e-3,
                  ati_base: int | None = 0x68, config: DriveConfig | None = None, clock: Clock | None = None,
                  joint_buses: Sequence[int] | None = None, sensor_bus: int = 0) -> SimCanDevices:
    """The devices of any simulated arm — ``world``: the paper's planar plant or a URDF arm's SpatialPlant, with
    its sensor — one drive per joint and the ATI sensor, as :func:`scenario_devices` says."""
    buses = [bus] if isinstance(bus, can.BusABC) else list(bus)
    arm = SimCanArm(world, nodes, scales, period, config)
    on = [0] * len(arm.drives) if joint_buses is None else list(joint_buses)
    if len(on) != len(arm.drives) or not all(0 <= b < len(buses) for b in [*on, sensor_bus]):
        raise ConfigError(f"joint_buses {on} and sensor_bus {sensor_bus} must index the {len(buses)} bus(es), "
                          f"one per joint")
    devices = []
    for i, b in enumerate(buses):
        here = [d.node for d, k in zip(arm.drives, on, strict=True) if k == i]
        sensor = SimAtiSensor(world, ati_base) if ati_base is not None and sensor_bus == i else None
        devices.append(SimCanDevices(b, arm if here else None, sensor, clock, nodes=here or None))
    for d in devices:
        d.peers = devices
    return devices[0]


def config_devices(bus: can.BusABC | Sequence[can.BusABC], robot: CanConfig, scenario: Scenario | None = None,
                   world: SimWorld | None = None, **options: Any) -> SimCanDevices:
    """The devices of the robot ``robot`` describes for the master — each joint's drive at its
    node, with its scale, on its bus; the period; the sensor at its base on its bus — on the
    scenario's arm: :func:`scenario_devices` with those, and ``options`` for the rest (sensor
    model, mounting, tool, drive config, clock, record); or on ``world`` (any simulated arm with its sensor:
    :func:`world_devices`, ``options`` the drive config and the clock)."""
    given = set(options) & {"nodes", "scales", "period", "ati_base", "joint_buses", "sensor_bus"}
    if given:
        raise ConfigError(f"{sorted(given)} come from the CanConfig: give the robot's description only once")
    described = dict(nodes=robot.nodes, scales=robot.scales, period=robot.period,
                     ati_base=None if robot.sensor is None else robot.sensor.base,
                     joint_buses=[j.bus for j in robot.joints], sensor_bus=robot.sensor_bus)
    if world is None:
        return scenario_devices(bus, scenario, **described, **options)  # type: ignore[arg-type]
    if scenario is not None or set(options) - {"config", "clock"}:
        raise ConfigError(f"a world brings its arm, sensor and record: give it no scenario and no "
                          f"{sorted(set(options) - {'config', 'clock'})}")
    return world_devices(bus, world, **described, **options)  # type: ignore[arg-type]


def serve(devices: Sequence[SimCanDevices], stop: threading.Event, max_wait: float = 0.01) -> None:
    """Serve the devices of several buses from one thread until ``stop`` is set: an arm split
    over buses must not be stepped by two threads."""
    for d in devices:
        d.start()
    wait = max_wait / len(devices)
    while not stop.is_set():
        for d in devices:
            d.poll(wait)
