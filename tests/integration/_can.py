"""What the CAN tests share: the simulated devices of the paper arm on python-can's ``virtual`` buses and a
CAN backend's configuration for them (:func:`make_rig`).

The devices are stepped deterministically: the master's bus is a real python-can virtual bus
whose ``recv`` first lets the devices handle what is queued on theirs (:class:`SteppedBus`) — no
thread hand-offs, so a lockstep run is exact and a frame that does not come is known at once.
"""

from __future__ import annotations

import time
import uuid
from collections.abc import Callable
from dataclasses import dataclass, field

import can

from nldamp.clock import LockstepClock
from nldamp.hal import registry
from nldamp.hal.can.backend import CanForceSensor, CanRobot
from nldamp.hal.can.canopen301 import RPDO1_BASE, SYNC_ID, NmtCommand
from nldamp.hal.can.config import EXAMPLE_SCALE, CanConfig
from nldamp.sim.can.devices import SimCanDevices, scenario_devices
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld

NODES = (1, 2, 3)


class SteppedBus(can.BusABC):  # type: ignore[misc]
    """A virtual bus whose receive first steps the devices on the same channel."""

    def __init__(self, channel: str) -> None:
        self._inner = can.Bus(interface="virtual", channel=channel)
        self.devices: list[SimCanDevices] = []
        self.dead = False  #: the devices stopped answering (their process died)
        self.fail_send: set[int] = set()  #: IDs whose next send fails (a full transmit queue)
        self.fail_recv = False  #: receiving fails (the interface went down)
        super().__init__(channel=channel)
        self.channel_info = f"virtual {channel[:8]}"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        if msg.arbitration_id in self.fail_send:
            self.fail_send.discard(msg.arbitration_id)
            raise can.CanOperationError("Transmit buffer full [Error Code 105]")
        self._inner.send(msg, timeout)

    def _pump(self) -> can.Message | None:
        if not self.dead:
            for d in self.devices:
                d.process_pending()
        return self._inner.recv(0.0)  # type: ignore[no-any-return]

    def recv(self, timeout: float | None = None) -> can.Message | None:
        if self.fail_recv:
            raise can.CanOperationError("Network is down [Error Code 100]")
        msg = self._pump()
        if msg is None and timeout:  # canopen's receive thread: do not spin
            time.sleep(min(timeout, 1e-4))
            msg = self._pump()
        return msg

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        return self.recv(timeout), False

    def shutdown(self) -> None:
        self._inner.shutdown()
        super().shutdown()


@dataclass
class Rig:
    clock: LockstepClock
    config: CanConfig
    world: SimWorld
    devices: list[SimCanDevices]
    buses: list[SteppedBus]
    robot: CanRobot | None = None
    sensor: CanForceSensor | None = None
    closers: list[Callable[[], None]] = field(default_factory=list)

    @property
    def arm(self) -> SimCanDevices:
        return self.devices[0]

    def open(self, **options: object) -> tuple[CanRobot, CanForceSensor]:
        kw: dict[str, object] = {"config": self.config, "clock": self.clock, "bus": list(self.buses)}
        kw.update(options)
        robot, sensor = registry.get("can").open(**kw)
        assert isinstance(robot, CanRobot) and isinstance(sensor, CanForceSensor)
        self.robot, self.sensor = robot, sensor
        return robot, sensor

    def close(self) -> None:
        for close in self.closers:
            close()
        for dev in (self.robot, self.sensor):
            if dev is not None:
                dev.close()
        for bus in self.buses:
            bus.shutdown()
        for d in self.devices:
            d.bus.shutdown()


def make_rig(rate: float = 500.0, joint_buses: tuple[int, ...] = (0, 0, 0), sensor_bus: int = 0,
             sensor_model: SensorModel | None = None, record: bool = False, scenario: Scenario | None = None,
             **config: object) -> Rig:
    """Devices of the paper arm on virtual buses (joint j on bus joint_buses[j], the sensor on
    sensor_bus), and the config of a master for them (lockstep: a long response timeout, which
    only a lost frame waits for)."""
    clock = LockstepClock()
    period = 1.0 / rate
    sc = scenario or Scenario()
    channels = [uuid.uuid4().hex for _ in range(1 + max(*joint_buses, sensor_bus))]
    first = scenario_devices([can.Bus(interface="virtual", channel=ch) for ch in channels], sc, period=period,
                             sensor_model=sensor_model or SensorModel(), clock=clock, record=record,
                             joint_buses=joint_buses, sensor_bus=sensor_bus)
    assert first.arm is not None
    buses = [SteppedBus(ch) for ch in channels]
    for bus in buses:
        bus.devices.extend(first.peers)  # an arm over several buses advances once all have had SYNC
    options: dict[str, object] = {"period": period, "response_timeout": 1.0, "sdo_timeout": 0.2,
                                  "sensor_bus": sensor_bus, **config}
    cfg = CanConfig.make(NODES, EXAMPLE_SCALE, buses=joint_buses, **options)
    return Rig(clock, cfg, first.arm.world, first.peers, buses)


def _after_last(frames: list[can.Message], node: int) -> tuple[int, list[can.Message]]:
    """The controlword of the node's last RPDO1, and every frame after it."""
    i = max(k for k, m in enumerate(frames) if m.arbitration_id == RPDO1_BASE + node)
    return int.from_bytes(frames[i].data[:2], "little"), frames[i + 1:]


def assert_closed(frames: list[can.Message], controlword: int) -> None:
    """Every drive's last RPDO1 says ``controlword``; after them SYNC (at which it takes effect), then NMT reset
    communication to every drive, and nothing more from the master."""
    last = [_after_last(frames, n) for n in NODES]
    assert [cw for cw, _ in last] == [controlword] * 3, [hex(cw) for cw, _ in last]
    tail = min((rest for _, rest in last), key=len)
    master = [m for m in tail if m.arbitration_id in (0x000, SYNC_ID)]
    ids = [m.arbitration_id for m in master]
    assert ids[-3:] == [0, 0, 0] and ids[:-3] and set(ids[:-3]) == {SYNC_ID}, ids
    assert [tuple(m.data) for m in master[-3:]] == [(NmtCommand.RESET_COMMUNICATION, n) for n in NODES]
