"""One drive set per controller: a second device answering with one of our drives' node ids (a second robot on the
bus, a spare drive left at the id) is refused at set-up and a latched fault in the run (the fault table of
docs/architecture.md). CAN does not say who sent a frame: such a device's TPDOs would overwrite our drive's
values and our RPDOs would move it too. What it cannot hide: two answers to one request.

- Set-up: one SDO server answers each request once; more answers from node n than requests to it refuse the start,
  naming the joint and node (nldamp.hal.can.setup).
- Run: two TPDO1 (or TPDO2) of one node for one SYNC, from a drive that answered the SYNC before in time too, latch
  ``duplicate_node`` (nldamp.hal.can.master: a drive that missed its SYNC may be sending its late answer now).

The second drive set is a second set of simulated drives (nldamp.sim.can) on the rig's virtual channel
(tests/integration/_can.py), stepped with it; for the run, set up beforehand on a channel of its own (as if
another master had configured it), then moved onto ours.
"""

from __future__ import annotations

import uuid

import can
import pytest

from nldamp.errors import BackendError
from nldamp.hal.can.canopen301 import NmtState
from nldamp.hal.can.setup import configure_drives
from nldamp.runtime.safety import FaultCode
from nldamp.sim.can.devices import SimCanDevices, scenario_devices
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from tests.integration._can import Rig, SteppedBus, make_rig
from tests.integration.test_can_backend import CONTACT, _assert_stopped, _once, _run, _session


def _drive_set(rig: Rig, nodes: tuple[int, ...], channel: str | None = None) -> SimCanDevices:
    """Simulated drives of a second arm at ``nodes``, no sensor, on ``channel`` (default: the rig's first bus)."""
    channel = channel or rig.devices[0].bus.channel_id
    other = scenario_devices(can.Bus(interface="virtual", channel=channel), Scenario(), nodes=nodes,
                             period=rig.config.period, ati_base=None, sensor_model=SensorModel(), clock=rig.clock)
    rig.closers.append(lambda: other.bus.shutdown())
    return other


@pytest.mark.parametrize(("nodes", "named"), [((1, 2, 3), "joint 1: "), ((7, 2, 8), "joint 2: ")],
                         ids=["a-whole-second-set", "one-drive-at-node-2"])
def test_a_second_drive_answering_the_set_up_refuses_the_start_naming_the_node(nodes: tuple[int, ...],
                                                                                 named: str) -> None:
    rig = make_rig()
    try:
        other = _drive_set(rig, nodes)
        rig.buses[0].devices.append(other)  # stepped with ours: it answers every request to its nodes
        node = 2 if named == "joint 2: " else 1
        with pytest.raises(BackendError, match=rf"{named}\d+ SDO answers from node {node} to \d+ request\(s\): a "
                                               rf"second device answers with node id {node}.*refusing to start"):
            rig.open()
        rig.arm.process_pending()
        arm = rig.arm.arm
        assert arm is not None
        assert all(d.nmt is NmtState.PRE_OPERATIONAL for d in arm.drives)  # never started: no NMT start sent
    finally:
        rig.close()


def _configured_elsewhere(rig: Rig) -> SimCanDevices:
    """A second set at our nodes, configured (PDOs mapped, NMT operational) on a channel of its own, then moved onto
    the rig's first bus — not yet stepped (append it to a bus's devices for that)."""
    channel = uuid.uuid4().hex
    other = _drive_set(rig, (1, 2, 3), channel)
    setup_bus = SteppedBus(channel)
    setup_bus.devices.append(other)
    try:
        configure_drives([setup_bus], rig.config)
    finally:
        setup_bus.shutdown()
    assert other.arm is not None and all(d.nmt is NmtState.OPERATIONAL for d in other.arm.drives)
    other.bus.shutdown()
    other.bus = can.Bus(interface="virtual", channel=rig.devices[0].bus.channel_id)
    rig.closers.append(lambda: other.bus.shutdown())
    return other


@pytest.mark.parametrize("first", [False, True], ids=["its-tpdos-after-ours", "its-tpdos-before-ours"])
def test_a_second_drive_set_in_the_run_is_a_latched_fault_naming_the_node(first: bool) -> None:
    """After ours (left for the next exchange, as late frames were) or before them (taken as ours, then ours
    come): either way two answers of node 1 to one SYNC, at the exchange after it appears."""
    rig = make_rig()
    try:
        other = _configured_elsewhere(rig)
        session = _session(rig)

        def joins() -> None:
            rig.buses[0].devices.insert(0 if first else len(rig.buses[0].devices), other)

        _run(session, CONTACT + 1.1, _once(joins, CONTACT))
        _assert_stopped(rig, session, FaultCode.BACKEND, "duplicate_node")
        fault = session.loop.report.faults[0]
        assert fault.values["node"] == 1 and fault.values["can_id"] in (0x181, 0x281)
        assert "another device answers with node id 1" in fault.message
        assert CONTACT < fault.t - session.loop.t_active <= CONTACT + 3 * rig.config.period
        with pytest.raises(BackendError, match="node id 1"):  # still there: the reset's first exchange sees it
            session.loop.reset()
            _run(session, 0.1)
        assert not session.loop.robot.enabled
    finally:
        rig.close()


def test_a_drive_late_for_one_sync_is_not_a_second_drive() -> None:
    """A TPDO held past its exchange comes just before the next SYNC's: two TPDO1 of node 1 in one exchange,
    from a drive that missed the one before — counted as late, no fault (test_can_backend's single late frame)."""
    rig = make_rig()
    try:
        session = _session(rig)
        _run(session, 0.4, _once(lambda: rig.arm.inject("late_tpdo", node=1, count=1), CONTACT))
        assert not session.loop.report.faults
        stats = session.loop.robot.master.stats  # type: ignore[attr-defined]
        assert stats.missing_tpdo >= 1
    finally:
        rig.close()
