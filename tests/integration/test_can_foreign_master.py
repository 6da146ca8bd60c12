"""Nobody else at the controls: a second master on the bus is a fault (docs/can.md, the cycle; the fault
table of docs/architecture.md). Our master never receives its own frames — python-can's virtual bus and
SocketCAN deliver a frame to the other receivers on the channel only, unless ``receive_own_messages`` — so a
frame only a master sends (SYNC, NMT, an RPDO or SDO request to one of our drives, a heartbeat with our node
id) that reaches it is another master's.

The second master is a second python-can bus object on the same virtual channel (the rig of
tests/integration/_can.py), stepped in lockstep with the devices.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import can
import pytest

from nldamp.clock import LockstepClock
from nldamp.errors import BackendError, ConfigError
from nldamp.hal.can.backend import CanBackend
from nldamp.hal.can.canopen301 import HEARTBEAT_BASE, NMT_ID, RPDO1_BASE, SDO_REQUEST_BASE, SYNC_ID
from nldamp.hal.can.cia402 import DriveState
from nldamp.hal.can.config import EXAMPLE_SCALE, CanConfig
from nldamp.runtime.safety import FaultCode
from nldamp.sim.can.devices import scenario_devices
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from tests.integration._can import NODES, Rig, make_rig
from tests.integration.test_can_backend import CONTACT, _assert_stopped, _once, _run, _session


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = make_rig()
    yield r
    r.close()


def _other_master(rig: Rig, bus: int = 0) -> can.BusABC:
    """A second python-can bus on the channel of the rig's bus ``bus``: another node's transmitter."""
    channel = rig.devices[bus].bus.channel_id
    other = can.Bus(interface="virtual", channel=channel)
    rig.closers.append(other.shutdown)
    return other


FOREIGN = {
    "sync": (SYNC_ID, b""),
    "sync-with-counter": (SYNC_ID, b"\x07"),
    "heartbeat-with-our-node-id": (HEARTBEAT_BASE + 0x7F, b"\x05"),  # operational, as ours says
    "nmt-start-all": (NMT_ID, b"\x01\x00"),
    "rpdo-to-drive-2": (RPDO1_BASE + 2, bytes(6)),
    "sdo-request-to-drive-3": (SDO_REQUEST_BASE + 3, bytes([0x40, 0x41, 0x60, 0, 0, 0, 0, 0])),
}


@pytest.mark.parametrize("frame", FOREIGN.values(), ids=FOREIGN)
def test_a_frame_of_another_master_stops_the_arm(rig: Rig, frame: tuple[int, bytes]) -> None:
    session = _session(rig)
    other = _other_master(rig)
    cid, data = frame
    _run(session, CONTACT + 1.1, _once(lambda: other.send(can.Message(arbitration_id=cid, data=data,
                                                                      is_extended_id=False)), CONTACT))
    _assert_stopped(rig, session, FaultCode.BACKEND, "foreign_master")
    fault = session.loop.report.faults[0]
    assert fault.values["can_id"] == cid and "another master" in fault.message
    assert CONTACT < fault.t - session.loop.t_active <= CONTACT + 2 * rig.config.period  # at the next exchange
    arm = rig.arm.arm
    assert arm is not None
    assert [d._cw_prev for d in arm.drives] == [0x02, 0x02, 0x02]  # quick stop to every drive


def test_a_second_master_on_a_bus_without_drives_is_seen_too() -> None:
    """The sensor alone on bus 1: we send no SYNC there, so none may come."""
    r = make_rig(sensor_bus=1)
    try:
        session = _session(r)
        other = _other_master(r, bus=1)
        _run(session, CONTACT + 1.1, _once(lambda: other.send(can.Message(arbitration_id=SYNC_ID, data=b"",
                                                                          is_extended_id=False)), CONTACT))
        _assert_stopped(r, session, FaultCode.BACKEND, "foreign_master")
    finally:
        r.close()


def test_a_master_that_stays_on_the_bus_refuses_the_reset(rig: Rig) -> None:
    session = _session(rig)
    other = _other_master(rig)
    syncing = [False]

    def second_master_syncs() -> None:
        syncing[0] = True

    original = rig.buses[0].send

    def send(msg: can.Message, timeout: float | None = None) -> None:
        original(msg, timeout)
        if syncing[0] and msg.arbitration_id == SYNC_ID:  # the other master SYNCs as we do: it never goes away
            other.send(can.Message(arbitration_id=SYNC_ID, data=b"", is_extended_id=False))

    rig.buses[0].send = send  # type: ignore[method-assign]
    _run(session, CONTACT + 1.1, _once(second_master_syncs, CONTACT))
    _assert_stopped(rig, session, FaultCode.BACKEND, "foreign_master")
    with pytest.raises(BackendError, match="another master"):
        session.loop.reset()
    assert not session.loop.robot.enabled


def test_another_master_already_on_the_bus_refuses_the_start(rig: Rig) -> None:
    other = _other_master(rig)
    original = rig.buses[0].send

    def send(msg: can.Message, timeout: float | None = None) -> None:
        original(msg, timeout)
        if msg.arbitration_id == SYNC_ID:  # the other master's heartbeat, as often as our SYNC
            other.send(can.Message(arbitration_id=HEARTBEAT_BASE + 0x7F, data=b"\x05", is_extended_id=False))

    rig.buses[0].send = send  # type: ignore[method-assign]
    with pytest.raises(BackendError, match=r"heartbeat with our node id we did not send.*another master"):
        rig.open()
    arm = rig.arm.arm
    assert arm is not None
    rig.arm.process_pending()
    assert all(d.state is not DriveState.OPERATION_ENABLED for d in arm.drives)


def test_our_own_frames_are_not_another_masters(rig: Rig) -> None:
    """What the check rests on: the virtual bus does not give a sender its own frames back."""
    session = _session(rig)
    _run(session, 0.3)
    assert session.loop.report.faults == []
    stats = session.loop.robot.master.stats  # type: ignore[attr-defined]
    assert stats.sent > 0 and stats.malformed == 0


def test_a_bus_that_receives_its_own_frames_is_refused_with_the_reason() -> None:
    """With receive_own_messages our SYNC would come back as another master's: refused at the start, saying why."""
    clock = LockstepClock()
    ch = uuid.uuid4().hex
    devices = scenario_devices(can.Bus(interface="virtual", channel=ch), Scenario(duration=0.1), period=2e-3,
                               sensor_model=SensorModel(), clock=clock)
    bus = can.Bus(interface="virtual", channel=ch, receive_own_messages=True)
    try:
        with pytest.raises(ConfigError, match=r"own frames back \(receive_own_messages\)"):
            CanBackend.open(config=CanConfig.make(NODES, EXAMPLE_SCALE, period=2e-3), clock=clock, bus=bus)
        devices.process_pending()
        assert devices.stats.received == 0  # refused before anything went on the bus
    finally:
        bus.shutdown()
        devices.bus.shutdown()
