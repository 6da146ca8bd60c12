"""The simulated CAN devices (nldamp.sim.can) on python-can's in-process ``virtual`` bus.

Two kinds of master, no mocks:

* an independent one, the ``canopen`` package as a plain SDO client/NMT master (its own Bus and
  notifier thread), with the devices served by a background thread; time is a LockstepClock the
  test moves, so nothing waits on the wall clock except thread hand-offs;
* a raw python-can Bus speaking the frames of nldamp.hal.can, with the devices stepped deterministically
  by ``process_pending()`` — the lockstep cycle, the ATI sensor and every fault injection.
"""

from __future__ import annotations

import math
import struct
import threading
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import can
import canopen
import numpy as np
import pytest
from canopen.sdo.exceptions import SdoAbortedError, SdoCommunicationError

from nldamp.clock import LockstepClock
from nldamp.errors import ConfigError, FrameError
from nldamp.ft.chain import ChainParams, WrenchChain
from nldamp.ft.filters import PassThrough
from nldamp.ft.frames import SensorMounting, ToolLoad, planar_tool_pose, sensor_to_base
from nldamp.hal.can.ati import (
    ATI_STATUS_ANY_ERROR,
    AtiOp,
    AtiSample,
    ati_gauges_to_wrench,
    ati_status_errors,
    decode_ati_calibration,
    decode_ati_counts,
    decode_ati_firmware,
    decode_ati_matrix_row,
    decode_ati_serial,
    decode_ati_sg,
    decode_ati_units,
    encode_ati_request,
)
from nldamp.hal.can.canopen301 import (
    EMCY_HEARTBEAT,
    EMCY_PDO_LENGTH,
    NmtCommand,
    NmtState,
    decode_emcy,
    decode_heartbeat,
    encode_heartbeat,
    encode_nmt,
    encode_sync,
)
from nldamp.hal.can.cia402 import (
    DEVICE_TYPE_SERVO,
    MODE_CST,
    RPDO1_MAPPING,
    SUPPORTED_MODES_CST,
    TPDO1_MAPPING,
    TPDO2_MAPPING,
    DriveState,
    decode_tpdo1,
    decode_tpdo2,
    drive_state,
    encode_rpdo1,
    next_drive_state,
)
from nldamp.hal.can.classify import classify
from nldamp.hal.can.frame import Frame, from_message, to_message
from nldamp.hal.can.scaling import (
    JointScale,
    counts_per_s_to_rad_per_s,
    permille_to_torque,
    rad_per_s_to_counts_per_s,
    rad_to_counts,
)
from nldamp.sim.can.arm import SimCanArm
from nldamp.sim.can.ati import SimAtiSensor
from nldamp.sim.can.devices import SimCanDevices, scenario_devices
from nldamp.sim.can.od import SIM_VENDOR_ID, DriveConfig, drive_object_dictionary
from nldamp.sim.contact import FlatWorkpiece
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld
from nldamp.types import Wrench

NODES = (1, 2, 3)
MASTER = 0x7F  #: the master's node id, whose heartbeat the drives consume
ATI = 0x68
PERIOD = 1e-3
SCALE = JointScale(rated_torque=300.0, counts_per_rev=2**17, gear_ratio=100.0)
S = DriveState


def _channel() -> str:
    return f"nldamp-candev-{uuid.uuid4().hex}"


def _world(workpiece: FlatWorkpiece | None = None, sensor: SensorModel | None = None,
           mounting: SensorMounting | None = None, tool: ToolLoad | None = None) -> SimWorld:
    sc = Scenario()
    plant = Plant(sc.arm, workpiece or sc.workpiece, sc.q0, dt=sc.plant_dt)
    return SimWorld(plant, mounting, tool, sensor, record=False)


@dataclass
class Rig:
    """Devices and a raw master on one virtual channel, stepped in lockstep."""

    world: SimWorld
    arm: SimCanArm
    sensor: SimAtiSensor
    devices: SimCanDevices
    master: can.BusABC
    clock: LockstepClock
    log: list[Frame | can.Message] = field(default_factory=list)

    def xfer(self, *frames: Frame) -> list[Frame | can.Message]:
        """Send ``frames``, let the devices handle them, return what they sent (error frames as
        python-can messages)."""
        for f in frames:
            self.master.send(to_message(f))
        self.devices.process_pending()
        out: list[Frame | can.Message] = []
        while (msg := self.master.recv(0.0)) is not None:
            out.append(msg if msg.is_error_frame else from_message(msg))
        self.log += out
        return out

    def frames(self, *frames: Frame) -> list[Frame]:
        return [f for f in self.xfer(*frames) if isinstance(f, Frame)]

    def cycle(self, cw: int = 0x0F, torques: tuple[int, ...] | None = None) -> list[Frame]:
        """RPDO1 to every drive, then SYNC (the RPDO is applied at this SYNC)."""
        pm = torques or (0,) * len(NODES)
        return self.frames(*[encode_rpdo1(n, cw, t) for n, t in zip(NODES, pm, strict=True)], encode_sync())

    def advance(self, seconds: float, step: float = 1e-3) -> list[Frame]:
        """Let time pass on the devices' clock in steps, processing at each."""
        out: list[Frame] = []
        for _ in range(round(seconds / step)):
            self.clock.sleep_until(self.clock.now() + step)
            out += self.frames()
        return out

    def sdo_write(self, node: int, index: int, sub: int, data: bytes) -> int:
        """A minimal expedited SDO download; returns 0 or the abort code."""
        cmd = 0x23 | (4 - len(data)) << 2
        req = Frame(0x600 + node, struct.pack("<BHB", cmd, index, sub) + data.ljust(4, b"\0"))
        (resp,) = [f for f in self.frames(req) if f.can_id == 0x580 + node]
        if resp.data[0] == 0x80:
            return int(struct.unpack_from("<I", resp.data, 4)[0])
        assert resp.data[0] == 0x60, resp
        return 0

    def sdo_read(self, node: int, index: int, sub: int = 0) -> bytes:
        """A minimal expedited SDO upload."""
        req = Frame(0x600 + node, struct.pack("<BHB", 0x40, index, sub) + bytes(4))
        (resp,) = [f for f in self.frames(req) if f.can_id == 0x580 + node]
        assert resp.data[0] & 0xE3 == 0x43, f"not an expedited upload response: {resp}"
        return resp.data[4:8 - (resp.data[0] >> 2 & 3)]

    def enable(self, torques: tuple[int, ...] | None = None) -> None:
        """CST, NMT operational, operation enabled via RPDO controlwords."""
        for n in NODES:
            assert self.sdo_write(n, 0x6060, 0, bytes([MODE_CST])) == 0
        self.frames(encode_nmt(NmtCommand.START))
        for cw in (0x06, 0x07):
            self.cycle(cw)
        out = self.cycle(0x0F, torques)
        assert [drive_state(decode_tpdo1(f).statusword) for f in out if f.can_id >> 7 == 3] == \
            [S.OPERATION_ENABLED] * len(NODES)

    def close(self) -> None:
        self.devices.bus.shutdown()
        self.master.shutdown()


def _rig(world: SimWorld | None = None, config: DriveConfig | None = None) -> Rig:
    ch = _channel()
    world = world or _world()
    arm = SimCanArm(world, NODES, SCALE, PERIOD, config)
    sensor = SimAtiSensor(world, ATI)
    clock = LockstepClock()
    master = can.Bus(interface="virtual", channel=ch)
    devices = SimCanDevices(can.Bus(interface="virtual", channel=ch), arm, sensor, clock)
    return Rig(world, arm, sensor, devices, master, clock)


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = _rig()
    r.frames()  # boot-up messages
    yield r
    r.close()


def _by_id(frames: Sequence[Frame | can.Message], can_id: int) -> list[Frame]:
    return [f for f in frames if isinstance(f, Frame) and f.can_id == can_id]


def _sg(frames: Sequence[Frame], base: int = ATI) -> AtiSample:
    """Both READ_SG answers, decoded."""
    if len(frames) != 2:
        raise AssertionError(f"expected the two READ_SG answers, got {[str(f) for f in frames]}")
    return decode_ati_sg(frames[0], frames[1], base)


def _tpdo_ids(frames: list[Frame]) -> list[int]:
    return [f.can_id for f in frames if f.can_id >> 7 in (3, 5)]


# ============================================================================================
# an independent master: the canopen package


class Watch:
    """Collects what a canopen callback reports, and waits for a condition on it."""

    def __init__(self) -> None:
        self.items: list[object] = []
        self._cond = threading.Condition()

    def __call__(self, item: object) -> None:
        with self._cond:
            self.items.append(item)
            self._cond.notify_all()

    def wait(self, pred: Callable[[list[object]], bool], timeout: float = 3.0) -> list[object]:
        with self._cond:
            assert self._cond.wait_for(lambda: pred(self.items), timeout), f"not seen; got {self.items}"
            return list(self.items)


@dataclass
class CanopenRig:
    network: canopen.Network
    devices: SimCanDevices
    clock: LockstepClock
    world: SimWorld


@pytest.fixture
def canopen_rig() -> Iterator[CanopenRig]:
    ch = _channel()
    network = canopen.Network()
    network.NOTIFIER_CYCLE = 0.05  # its receive thread notices disconnect() within 50 ms
    network.connect(interface="virtual", channel=ch)
    world = _world()
    clock = LockstepClock()
    devices = SimCanDevices(can.Bus(interface="virtual", channel=ch), SimCanArm(world, NODES, SCALE, PERIOD),
                            SimAtiSensor(world, ATI), clock)
    yield CanopenRig(network, devices, clock, world)
    network.disconnect()
    devices.bus.shutdown()


def _u32(node: canopen.RemoteNode, index: int, sub: int = 0) -> int:
    return int.from_bytes(node.sdo.upload(index, sub), "little")


def test_canopen_master_reads_identity_and_mapping_and_writes_objects(canopen_rig: CanopenRig) -> None:
    with canopen_rig.devices.serving():
        node = canopen_rig.network.add_node(2, canopen.ObjectDictionary())
        node.sdo.RESPONSE_TIMEOUT = 1.0
        assert _u32(node, 0x1000) == DEVICE_TYPE_SERVO == 0x0002_0192
        assert [_u32(node, 0x1018, s) for s in range(5)] == [4, SIM_VENDOR_ID, 0x402, 0x0001_0000, 0x5100_0002]
        assert node.sdo.upload(0x1008, 0) == b"nldamp simulated CiA 402 drive"  # segmented transfer
        assert _u32(node, 0x6502) == SUPPORTED_MODES_CST and SUPPORTED_MODES_CST & 1 << 9
        assert _u32(node, 0x6076) == 3000  # 300 N m at the joint / gear 100 → 3 N m motor [mN m]
        # PDO parameters as drives ship them = the tables of nldamp.hal.can.cia402, COB-IDs at their defaults
        for comm, mapping, cob in ((0x1400, RPDO1_MAPPING, 0x202), (0x1800, TPDO1_MAPPING, 0x182),
                                   (0x1801, TPDO2_MAPPING, 0x282)):
            assert _u32(node, comm, 1) & 0x7FF == cob and not _u32(node, comm, 1) & 1 << 31
            assert _u32(node, comm, 2) == 1  # synchronous, every SYNC
            n = _u32(node, comm + 0x200, 0)
            entries = [_u32(node, comm + 0x200, s) for s in range(1, n + 1)]
            assert [(e >> 16, e >> 8 & 0xFF, e & 0xFF) for e in entries] == list(mapping)
        assert _u32(node, 0x60C2, 1) == 1 and node.sdo.upload(0x60C2, 2) == struct.pack("b", -3)
        assert _u32(node, 0x1006) == 1000 and _u32(node, 0x6007) == 1
        # writable objects read back; the state the drive computes follows
        node.sdo.download(0x6060, 0, bytes([MODE_CST]))
        assert node.sdo.upload(0x6061, 0) == bytes([MODE_CST])
        node.sdo.download(0x1017, 0, struct.pack("<H", 50))
        assert node.sdo.upload(0x1017, 0) == struct.pack("<H", 50)
        node.sdo.download(0x1016, 1, struct.pack("<I", MASTER << 16 | 100))
        assert _u32(node, 0x1016, 1) == MASTER << 16 | 100
        node.sdo.download(0x6071, 0, struct.pack("<h", -250))
        assert node.sdo.upload(0x6071, 0) == struct.pack("<h", -250)
        # and the refusals a real drive gives, with their CiA 301 abort codes
        refusals = [
            (lambda: node.sdo.download(0x6060, 0, bytes([1])), 0x06090030),  # mode not supported
            (lambda: node.sdo.download(0x6041, 0, b"\0\0"), 0x06010002),  # read-only
            (lambda: node.sdo.upload(0x2000, 0), 0x06020000),  # no such object
            (lambda: node.sdo.upload(0x1018, 9), 0x06090011),  # no such sub-index
            (lambda: node.sdo.download(0x1A00, 0, b"\0"), 0x08000022),  # mapping while the PDO is valid
            (lambda: node.sdo.download(0x1006, 0, struct.pack("<I", 1050)), 0x06090030),  # not whole steps
            (lambda: node.sdo.download(0x1016, 2, struct.pack("<I", MASTER << 16 | 5)), 0x06040043),  # twice
        ]
        for call, code in refusals:
            with pytest.raises(SdoAbortedError) as err:
                call()
            assert err.value.code == code


def test_canopen_master_walks_the_state_machine(canopen_rig: CanopenRig) -> None:
    devices, clock = canopen_rig.devices, canopen_rig.clock
    with devices.serving():
        node = canopen_rig.network.add_node(1, canopen.ObjectDictionary())
        emcy = Watch()
        canopen_rig.network.subscribe(0x81, lambda cid, data, ts: emcy(decode_emcy(Frame(cid, bytes(data)))))

        def state() -> DriveState:
            return drive_state(int.from_bytes(node.sdo.upload(0x6041, 0), "little"))

        def cw(value: int) -> DriveState:
            node.sdo.download(0x6040, 0, struct.pack("<H", value))
            return state()

        assert state() is S.SWITCH_ON_DISABLED
        assert cw(0x07) is S.SWITCH_ON_DISABLED  # switch on needs shutdown first
        assert cw(0x06) is S.READY_TO_SWITCH_ON
        assert cw(0x07) is S.SWITCHED_ON
        assert cw(0x0F) is S.OPERATION_ENABLED
        assert cw(0x07) is S.SWITCHED_ON  # disable operation
        assert cw(0x0F) is S.OPERATION_ENABLED
        # quick stop, 0x605A = 2: stop, then switch on disabled once the ramp (one period) is over
        assert cw(0x02) is S.QUICK_STOP_ACTIVE
        clock.sleep_until(clock.now() + 2 * PERIOD)
        node.sdo.upload(0x1000, 0)  # a round trip: the device thread has run its timers
        assert state() is S.SWITCH_ON_DISABLED
        # a fault: EMCY, fault reaction → fault, then reset by the rising edge of bit 7 only
        for value in (0x06, 0x07, 0x0F):
            cw(value)
        devices.inject("emcy", node=1, code=0x4310)
        emcy.wait(lambda items: len(items) == 1)
        assert state() is S.FAULT_REACTION_ACTIVE
        clock.sleep_until(clock.now() + 2 * PERIOD)
        node.sdo.upload(0x1000, 0)
        assert state() is S.FAULT
        assert node.sdo.upload(0x603F, 0) == struct.pack("<H", 0x4310)
        assert node.sdo.upload(0x1001, 0) == bytes([0x09])  # generic + temperature
        assert cw(0x0F) is S.FAULT  # nothing but a fault reset leaves fault
        assert cw(0x80) is S.SWITCH_ON_DISABLED
        got = emcy.wait(lambda items: len(items) == 2)
        assert [(e.code, e.register) for e in got] == [(0x4310, 0x09), (0x0000, 0x00)]  # type: ignore[attr-defined]
        # a fault whose cause persists survives a reset until the cause is gone
        devices.inject("emcy", node=1, code=0x2310, persist=True)
        emcy.wait(lambda items: len(items) == 3)
        assert cw(0x00) in (S.FAULT_REACTION_ACTIVE, S.FAULT)
        assert cw(0x80) in (S.FAULT_REACTION_ACTIVE, S.FAULT)
        devices.clear("emcy", node=1)
        node.sdo.upload(0x1000, 0)
        clock.sleep_until(clock.now() + 2 * PERIOD)
        assert cw(0x00) is S.FAULT and cw(0x80) is S.SWITCH_ON_DISABLED


def test_canopen_master_sees_bootup_heartbeat_and_nmt_states(canopen_rig: CanopenRig) -> None:
    devices, clock = canopen_rig.devices, canopen_rig.clock
    node = canopen_rig.network.add_node(3, canopen.ObjectDictionary())
    node.sdo.RESPONSE_TIMEOUT = 0.3
    beats = Watch()
    node.nmt.add_heartbeat_callback(beats)
    with devices.serving():
        beats.wait(lambda items: items == [0])  # boot-up
        assert node.sdo.upload(0x1017, 0) == b"\0\0"  # no heartbeat as shipped
        node.sdo.download(0x1017, 0, struct.pack("<H", 10))
        clock.sleep_until(clock.now() + 0.0105)
        beats.wait(lambda items: items[1:] == [0x7F])  # pre-operational
        node.nmt.state = "OPERATIONAL"
        node.sdo.upload(0x1000, 0)  # the command has been handled
        clock.sleep_until(clock.now() + 0.01)
        beats.wait(lambda items: items[-1] == 0x05)
        node.nmt.state = "STOPPED"
        seen = len(beats.items)
        clock.sleep_until(clock.now() + 0.01)
        beats.wait(lambda items: len(items) > seen and items[-1] == 0x04)
        with pytest.raises(SdoCommunicationError):  # a stopped node answers no SDO
            node.sdo.upload(0x1000, 0)
        node.nmt.state = "RESET"  # reset node: boot-up again, factory defaults
        beats.wait(lambda items: items[-1] == 0)
        assert node.sdo.upload(0x1017, 0) == b"\0\0"
        assert node.sdo.upload(0x6041, 0)[0] & 0x4F == 0x40  # switch on disabled


def test_canopen_master_configures_pdos_from_the_exported_eds(canopen_rig: CanopenRig, tmp_path: Path) -> None:
    """The OD exports as an EDS; canopen's PDO classes read the mapping and remap TPDO2."""
    eds = tmp_path / "drive.eds"
    canopen.export_od(drive_object_dictionary(1, 3000, PERIOD), str(eds))
    devices, world = canopen_rig.devices, canopen_rig.world
    with devices.serving():
        node = canopen_rig.network.add_node(1, str(eds))
        node.tpdo.read()
        node.rpdo.read()
        assert [(v.index, v.subindex, v.length) for v in node.rpdo[1].map] == list(RPDO1_MAPPING)
        assert [(v.index, v.subindex, v.length) for v in node.tpdo[1].map] == list(TPDO1_MAPPING)
        assert [(v.index, v.subindex, v.length) for v in node.tpdo[2].map] == list(TPDO2_MAPPING)
        assert node.tpdo[1].cob_id == 0x181 and node.tpdo[1].enabled and node.tpdo[1].trans_type == 1
        # remap TPDO2 to position only, every second SYNC, as a master configuring the drive would
        node.tpdo[2].clear()
        node.tpdo[2].add_variable(0x6064)
        node.tpdo[2].trans_type = 2
        node.tpdo[2].enabled = True
        node.tpdo[2].save()
        assert _u32(node, 0x1A01, 0) == 1 and _u32(node, 0x1A01, 1) == 0x6064_0020
        node.nmt.state = "OPERATIONAL"
        got = Watch()
        canopen_rig.network.subscribe(0x281, lambda cid, data, ts: got(bytes(data)))
        for _ in range(4):
            canopen_rig.network.sync.transmit()
        items = [bytes(d) for d in got.wait(lambda items: len(items) == 2) if isinstance(d, bytes)]
        assert [len(d) for d in items] == [4, 4]
        q0 = float(world.plant.q[0])
        assert struct.unpack("<i", items[-1])[0] == rad_to_counts(q0, SCALE)


# ============================================================================================
# the lockstep cycle


def test_pdos_only_in_nmt_operational(rig: Rig) -> None:
    assert [str(f) for f in rig.log] == ["701#00", "702#00", "703#00"]  # boot-up
    q0 = rig.world.plant.q.copy()
    for _ in range(3):
        assert rig.frames(encode_sync()) == []  # pre-operational: no PDOs
    rig.frames(encode_nmt(NmtCommand.START, 2))
    out = rig.frames(encode_sync())
    assert _tpdo_ids(out) == [0x182, 0x282]
    rig.frames(encode_nmt(NmtCommand.START))
    for _ in range(3):
        assert sorted(_tpdo_ids(rig.frames(encode_sync()))) == [0x181, 0x182, 0x183, 0x281, 0x282, 0x283]
    rig.frames(encode_nmt(NmtCommand.STOP))
    assert rig.frames(encode_sync()) == []
    rig.frames(encode_nmt(NmtCommand.PRE_OPERATIONAL, 0))
    assert rig.frames(encode_sync()) == []
    # time passed on every SYNC, but nothing was enabled: the arm stood on its brakes
    assert rig.world.plant.steps == 9 * 10 and np.array_equal(rig.world.plant.q, q0)
    assert rig.devices.stats.syncs == 9


def test_each_sync_advances_the_plant_one_period_like_plant_stepping(rig: Rig) -> None:
    """Exactly one TPDO1 + TPDO2 per drive per SYNC, sampled at that SYNC; the world advanced by
    one period under the torque latched at the SYNC before: the same q as stepping a Plant."""
    sc = Scenario()
    pm0 = (400, 150, 30)
    rig.enable(pm0)
    world = rig.world
    ref = Plant(sc.arm, sc.workpiece, world.plant.q.copy(), world.plant.qd.copy(), dt=sc.plant_dt)
    steps0 = world.plant.steps
    latched, pending = pm0, None
    for k in range(40):
        out = rig.frames(encode_sync())
        ref.advance(np.array([permille_to_torque(p, SCALE) for p in latched]), 10)
        applied = latched
        if pending is not None:
            latched = pending
        assert sorted(_tpdo_ids(out)) == [0x181, 0x182, 0x183, 0x281, 0x282, 0x283]
        for j, n in enumerate(NODES):
            (t1,), (t2,) = _by_id(out, 0x180 + n), _by_id(out, 0x280 + n)
            tp1, tp2 = decode_tpdo1(t1), decode_tpdo2(t2)
            assert drive_state(tp1.statusword) is S.OPERATION_ENABLED and tp1.statusword & 1 << 12
            assert tp1.torque_actual == applied[j]
            assert tp2.position == rad_to_counts(float(ref.q[j]), SCALE)
            assert tp2.velocity == rad_per_s_to_counts_per_s(float(ref.qd[j]), SCALE)
        pending = (400 + 10 * k, 150 - 5 * k, round(30 * math.cos(k / 4)))
        rig.frames(*[encode_rpdo1(n, 0x0F, p) for n, p in zip(NODES, pending, strict=True)])
    assert world.plant.steps - steps0 == 40 * 10
    assert np.array_equal(world.plant.q, ref.q) and np.array_equal(world.plant.qd, ref.qd)
    # the velocity the drive reports is the plant's, to one count
    assert abs(counts_per_s_to_rad_per_s(decode_tpdo2(_by_id(out, 0x281)[0]).velocity, SCALE) - ref.qd[0]) \
        <= SCALE.rad_per_count


def test_rpdo_applies_at_the_next_sync_and_malformed_frames_are_dropped(rig: Rig) -> None:
    rig.enable()
    stats = rig.devices.stats
    before = stats.malformed
    out = rig.frames(Frame(0x201, b"\x0f\x00\x10"))  # RPDO1 one byte short
    (e,) = _by_id(out, 0x81)
    assert decode_emcy(e).code == EMCY_PDO_LENGTH and stats.malformed == before + 1
    # an RPDO that disables voltage only acts at the SYNC after it: the TPDOs of the next SYNC show it
    rig.frames(encode_rpdo1(1, 0x00, 0))
    assert rig.arm.drive(1).state is S.OPERATION_ENABLED
    out = rig.frames(encode_sync())
    assert drive_state(decode_tpdo1(_by_id(out, 0x181)[0]).statusword) is S.SWITCH_ON_DISABLED
    # quick stop (0x605A = 2): quick stop active for the period of the ramp, then switch on disabled
    seen = [drive_state(decode_tpdo1(_by_id(rig.frames(encode_rpdo1(2, cw, 0), encode_sync()), 0x182)[0]).statusword)
            for cw in (0x02, 0x02, 0x02)]
    assert seen == [S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED, S.SWITCH_ON_DISABLED]
    unknown, ignored = stats.unknown_id, stats.ignored
    rig.frames(Frame(0x234, b"\x00"), Frame(0x7E0, b""))
    assert stats.unknown_id == unknown + 2
    rig.frames(encode_heartbeat(MASTER, NmtState.OPERATIONAL))  # a heartbeat nobody watches: valid, ignored
    assert stats.ignored == ignored + 1 and stats.unknown_id == unknown + 2
    rig.master.send(can.Message(arbitration_id=0x40, is_error_frame=True, data=bytes(8)))
    rig.frames()
    assert stats.error_frames == 1


def test_state_machine_transitions() -> None:
    """The pure transition function, case by case (CiA 402 transitions 2-12, 15, 16)."""
    f = next_drive_state
    assert f(S.SWITCH_ON_DISABLED, 0x06, 0) is S.READY_TO_SWITCH_ON
    assert f(S.READY_TO_SWITCH_ON, 0x0F, 0x06) is S.OPERATION_ENABLED  # 3 + 4
    assert f(S.OPERATION_ENABLED, 0x06, 0x0F) is S.READY_TO_SWITCH_ON  # 8
    assert f(S.OPERATION_ENABLED, 0x02, 0x0F) is S.QUICK_STOP_ACTIVE  # 11
    assert f(S.SWITCHED_ON, 0x02, 0x07) is S.SWITCH_ON_DISABLED  # 10
    assert f(S.QUICK_STOP_ACTIVE, 0x0F, 0x02, quick_stop_option=6) is S.OPERATION_ENABLED  # 16
    assert f(S.QUICK_STOP_ACTIVE, 0x0F, 0x02, quick_stop_option=2) is S.QUICK_STOP_ACTIVE
    assert f(S.FAULT, 0x80, 0x80) is S.FAULT  # no rising edge
    assert f(S.FAULT, 0x80, 0x00, fault_active=True) is S.FAULT
    assert f(S.OPERATION_ENABLED, 0x8F, 0x0F) is S.OPERATION_ENABLED  # bit 7 set commands nothing else


# ============================================================================================
# the ATI sensor


def test_ati_sensor_wrench_equals_the_plants_through_the_chain() -> None:
    """Gauges from the plant's contact wrench (bias, tool weight, mounting) decoded with
    nldamp.hal.can.ati and the matrix the sensor sends, through WrenchChain(PassThrough) with the model's bias, give
    the plant's F_s to within the gauge quantisation: ±½ count per gauge."""
    sc = Scenario()
    tip = sc.arm.pose(np.array(sc.q0))
    phi_n = float(tip[2]) - 0.1
    n = np.array([math.cos(phi_n), math.sin(phi_n)])
    contact = FlatWorkpiece(phi_n, tuple(tip[:2] - 0.002 * n), 10_000.0, 50.0)  # 2 mm into the surface
    bias = np.array([0.8, -1.2, 0.5, 0.02, -0.01, 0.03])
    mounting = SensorMounting.planar(0.3, (-0.08, 0.01))
    tool = ToolLoad(mass=0.4, com=(0.05, 0.0, 0.01))
    world = _world(contact, SensorModel(bias=bias), mounting, tool)
    r = _rig(world)
    try:
        r.frames()
        b = ATI
        rows = [decode_ati_matrix_row(r.frames(encode_ati_request(b, AtiOp.READ_MATRIX, i)), b) for i in range(6)]
        M = np.array(rows)
        (cf,) = r.frames(encode_ati_request(b, AtiOp.READ_COUNTS_PER_UNIT))
        cpf, cpt = decode_ati_counts(cf, b)
        (sf,) = r.frames(encode_ati_request(b, AtiOp.READ_SERIAL))
        (uf,) = r.frames(encode_ati_request(b, AtiOp.READ_UNIT_CODES))
        (ff,) = r.frames(encode_ati_request(b, AtiOp.READ_FIRMWARE))
        (kf,) = r.frames(encode_ati_request(b, AtiOp.SET_CALIBRATION, 0))
        assert (decode_ati_serial(sf, b), decode_ati_units(uf, b), decode_ati_firmware(ff, b),
                decode_ati_calibration(kf, b)) == ("FT-SIM01", ("N", "N-m"), (2, 1, 0x100), 0)
        assert np.array_equal(M, r.sensor.matrix)  # float32 on the wire: exactly what the sensor uses
        assert not np.allclose(M, np.diag(np.diag(M)))  # a real matrix couples the gauges
        even, odd = r.frames(encode_ati_request(b, AtiOp.READ_SG))
        sample = decode_ati_sg(even, odd, b)
        assert sample.status == 0 and max(map(abs, sample.gauges)) > 1000
        values = ati_gauges_to_wrench(sample.gauges, M, cpf, cpt)
        chain = WrenchChain(ChainParams(mounting, tool), PassThrough(3), bias=bias)
        R, p = planar_tool_pose(sc.arm.pose(world.plant.q))
        got = chain.process(Wrench(values, 0.0, 0), R, p).value
        # quantisation: each gauge is ±½ count off, so each sensor-frame axis i is off by at most
        # ½ Σ_j |M_ij| / counts_i; the chain maps that linearly (rotation, lever arm) to the task axes
        counts = np.array([cpf] * 3 + [cpt] * 3, dtype=float)
        e_sensor = 0.5 * np.abs(M).sum(axis=1) / counts
        A = np.column_stack([sensor_to_base(np.eye(6)[j], mounting, R) for j in range(6)])[[0, 1, 5]]
        bound = np.abs(A) @ e_sensor
        truth = world.plant.wrench
        assert np.linalg.norm(truth[:2]) > 15.0  # in contact: 20 N along the normal
        assert np.all(np.abs(got - truth) <= bound + 1e-9), (got, truth, bound)
        assert np.all(bound < [0.05, 0.05, 0.005])  # the figure: well below the sensor's noise
        # a calibration that is not loaded is flagged
        r.frames(encode_ati_request(b, AtiOp.SET_CALIBRATION, 3))
        even, odd = r.frames(encode_ati_request(b, AtiOp.READ_SG))
        assert "bad active calibration" in ati_status_errors(decode_ati_sg(even, odd, b).status)
    finally:
        r.close()


def test_ati_noise_and_dropouts_come_from_the_sensor_model() -> None:
    world = _world(sensor=SensorModel(noise_std=0.5, dropout=0.3, seed=3))
    r = _rig(world)
    try:
        r.frames()
        answers = [r.frames(encode_ati_request(ATI, AtiOp.READ_SG)) for _ in range(200)]
        got = [_sg(a, ATI).gauges for a in answers if a]
        assert 100 < len(got) < 180  # about 30 % lost: no answer
        assert len(set(got)) > 0.9 * len(got)  # noisy: (almost) every sample differs
    finally:
        r.close()


def test_scenario_devices_serve_the_paper_arm() -> None:
    """What ``nldamp can-sim`` will serve: the paper's arm with its sensor, from one call."""
    ch = _channel()
    master = can.Bus(interface="virtual", channel=ch)
    devices = scenario_devices(can.Bus(interface="virtual", channel=ch), clock=LockstepClock())
    try:
        devices.start()
        master.send(to_message(encode_ati_request(ATI, AtiOp.READ_SERIAL)))
        devices.process_pending()
        got = [str(from_message(m)) for m in iter(lambda: master.recv(0.0), None)]
        assert got == ["701#00", "702#00", "703#00", "685#46542D53494D3031"]
        assert devices.arm is not None and devices.arm.world.plant.q.tolist() == list(Scenario().q0)
    finally:
        devices.bus.shutdown()
        master.shutdown()


def test_sensor_on_its_own_bus_and_base_clash() -> None:
    """The bus plan may put the sensor on a second bus: a SimCanDevices with only the sensor
    answers there; a base whose IDs collide with the drives' is refused."""
    ch = _channel()
    world = _world()
    master = can.Bus(interface="virtual", channel=ch)
    devices = SimCanDevices(can.Bus(interface="virtual", channel=ch), sensor=SimAtiSensor(world, 0x10))
    try:
        master.send(to_message(encode_ati_request(0x10, AtiOp.READ_SG)))
        devices.process_pending()
        got = [from_message(m) for m in iter(lambda: master.recv(0.0), None)]
        assert [f.can_id for f in got] == [0x100, 0x101] and _sg(got, 0x10).status == 0
        master.send(to_message(encode_sync()))
        devices.process_pending()
        assert devices.stats.unknown_id == 1
    finally:
        devices.bus.shutdown()
        master.shutdown()
    with pytest.raises(ConfigError, match="ATI base 0x18"):
        SimCanDevices(master, SimCanArm(world, NODES, SCALE), SimAtiSensor(world, 0x18))  # 0x180.. = TPDO1


def test_nmt_reset_communication_keeps_the_power_stage(rig: Rig) -> None:
    rig.enable()
    assert rig.sdo_write(1, 0x1800, 2, bytes([3])) == 0  # TPDO1 every third SYNC
    assert sum(len(_by_id(rig.cycle(), 0x181)) for _ in range(3)) == 1
    assert rig.sdo_write(1, 0x6071, 0, struct.pack("<h", 77)) == 0
    out = rig.frames(encode_nmt(NmtCommand.RESET_COMMUNICATION, 1))
    assert [str(f) for f in out] == ["701#00"]
    assert rig.sdo_read(1, 0x1800, 2) == b"\x01"  # communication objects back to their defaults
    assert rig.sdo_read(1, 0x6071) == struct.pack("<h", 77)  # the application's are kept
    assert rig.arm.drive(1).state is S.OPERATION_ENABLED  # and so is the power stage
    assert not rig.arm.drive(1).driven  # but without NMT operational no torque


# ============================================================================================
# fault injection


def test_inject_emcy_faults_the_drive_and_the_arm_holds(rig: Rig) -> None:
    rig.enable((300, 100, 20))
    rig.devices.inject("emcy", node=2, code=0x4310)
    (e,) = _by_id(rig.frames(), 0x82)
    assert (decode_emcy(e).code, decode_emcy(e).register) == (0x4310, 0x09)
    out = rig.cycle(0x0F, (300, 100, 20))
    assert drive_state(decode_tpdo1(_by_id(out, 0x182)[0]).statusword) is S.FAULT
    # the fault came before this SYNC: the period it ends ran with drive 2 undriven, so on brakes
    assert [decode_tpdo1(_by_id(out, 0x180 + n)[0]).torque_actual for n in NODES] == [0, 0, 0]
    q = rig.world.plant.q.copy()
    for _ in range(3):
        rig.cycle(0x0F, (300, 100, 20))
    assert np.array_equal(rig.world.plant.q, q) and rig.world.plant.qd.tolist() == [0, 0, 0]
    assert drive_state(decode_tpdo1(_by_id(rig.log, 0x181)[-1]).statusword) is S.OPERATION_ENABLED
    rig.frames(encode_rpdo1(2, 0x80, 0), encode_sync())  # fault reset, latched at this SYNC
    out = rig.frames(encode_sync())
    assert drive_state(decode_tpdo1(_by_id(out, 0x182)[0]).statusword) is S.SWITCH_ON_DISABLED
    assert [decode_emcy(f).code for f in _by_id(rig.log, 0x82)] == [0x4310, 0x0000]


def test_inject_heartbeat_stop(rig: Rig) -> None:
    for n in NODES:
        assert rig.sdo_write(n, 0x1017, 0, struct.pack("<H", 10)) == 0

    def beats(frames: list[Frame]) -> dict[int, int]:
        return {n: len(_by_id(frames, 0x700 + n)) for n in NODES}

    assert beats(rig.advance(0.1)) == {1: 10, 2: 10, 3: 10}
    rig.devices.inject("heartbeat_stop", node=2)
    assert beats(rig.advance(0.1)) == {1: 10, 2: 0, 3: 10}
    rig.devices.clear("heartbeat_stop", node=2)
    assert beats(rig.advance(0.1)) == {1: 10, 2: 10, 3: 10}
    rig.devices.inject("heartbeat_stop", node=3, count=3)
    out = rig.advance(0.1)
    assert beats(out) == {1: 10, 2: 10, 3: 7}
    assert {decode_heartbeat(f).state for f in _by_id(out, 0x703)} == {NmtState.PRE_OPERATIONAL}


def test_inject_drop_and_late_tpdo(rig: Rig) -> None:
    rig.enable()
    all_ids = [0x181, 0x182, 0x183, 0x281, 0x282, 0x283]
    rig.devices.inject("drop_tpdo", node=2, count=3)
    for _ in range(3):
        assert sorted(_tpdo_ids(rig.cycle())) == [0x181, 0x183, 0x281, 0x283]
    assert sorted(_tpdo_ids(rig.cycle())) == all_ids
    rig.devices.inject("drop_tpdo", node=3, pdo=2)
    assert sorted(_tpdo_ids(rig.cycle())) == [0x181, 0x182, 0x183, 0x281, 0x282]
    # late: held past the cycle, sent just before the next SYNC's TPDOs
    rig.devices.inject("late_tpdo", node=1, count=1)
    first = rig.cycle(torques=(100, 0, 0))
    assert sorted(_tpdo_ids(first)) == [0x182, 0x183, 0x282, 0x283]
    second = rig.cycle(torques=(100, 0, 0))
    assert _tpdo_ids(second)[:2] == [0x181, 0x281] and sorted(_tpdo_ids(second)) == sorted([*all_ids, 0x181, 0x281])
    old, new = (decode_tpdo1(f).torque_actual for f in _by_id(second, 0x181))
    assert (old, new) == (0, 100)  # the late one is the older sample
    # late by a time: released when the devices' clock gets there
    rig.devices.inject("late_tpdo", node=1, pdo=2, delay=0.4e-3)
    out = rig.cycle()
    assert 0x281 not in _tpdo_ids(out)
    assert _tpdo_ids(rig.advance(0.5e-3, step=0.5e-3)) == [0x281]


def test_inject_bad_dlc_and_unknown_id_and_bus_error(rig: Rig) -> None:
    rig.enable()
    rig.devices.inject("bad_dlc", node=3)
    out = rig.cycle()
    (bad,) = _by_id(out, 0x183)
    assert bad.dlc == 3
    with pytest.raises(FrameError, match="DLC"):
        decode_tpdo1(bad)
    with pytest.raises(FrameError, match="DLC"):
        classify(bad, NODES, ATI)
    assert _by_id(rig.cycle(), 0x183)[0].dlc == 4
    rig.devices.inject("bad_dlc", node=1, pdo=2, dlc=8, count=2)
    assert [f.dlc for f in _by_id(rig.cycle(), 0x281)] == [8] and _by_id(rig.cycle(), 0x281)[0].dlc == 8
    rig.devices.inject("unknown_id", count=2)
    out = rig.frames()
    assert [f.can_id for f in out] == [0x1FF, 0x1FF]
    with pytest.raises(FrameError, match="unknown ID"):
        classify(out[0], NODES, ATI, master_node=MASTER)
    rig.devices.inject("bus_error", error="error_passive")
    (err,) = rig.xfer()
    assert isinstance(err, can.Message) and err.is_error_frame and err.arbitration_id == 0x004
    assert err.data[1] == 0x30
    with pytest.raises(FrameError, match="error frame"):
        from_message(err)


def test_inject_sensor_faults(rig: Rig) -> None:
    req = encode_ati_request(ATI, AtiOp.READ_SG)
    rig.devices.inject("ati_status", bits=ATI_STATUS_ANY_ERROR | 1 << 4, count=2)
    statuses = [_sg(rig.frames(req), ATI).status for _ in range(3)]
    assert statuses[:2] == [0x8010, 0x8010] and statuses[2] == 0
    assert ati_status_errors(statuses[0]) == ["power supply too high", "any error"]
    rig.devices.inject("ati_drop", count=2)
    assert [len(rig.frames(req)) for _ in range(3)] == [0, 0, 2]
    rig.devices.inject("ati_bad_dlc")
    even, odd = rig.frames(req)
    assert odd.dlc == 5
    with pytest.raises(FrameError, match="DLC"):
        decode_ati_sg(even, odd, ATI)
    rig.devices.inject("ati_status")  # until cleared
    assert all(_sg(rig.frames(req), ATI).status for _ in range(4))
    rig.devices.clear("ati_status")
    assert _sg(rig.frames(req), ATI).status == 0


def test_heartbeat_consumer_timeout_faults_the_drive(rig: Rig) -> None:
    """Drive 1 watches our heartbeat (0x1016) and faults when it stops (0x6007 = 1, the default);
    drive 2 quick-stops (0x6007 = 3); drive 3 does not watch."""
    for n in (1, 2):
        assert rig.sdo_write(n, 0x1016, 1, struct.pack("<I", MASTER << 16 | 50)) == 0
    assert rig.sdo_write(2, 0x6007, 0, struct.pack("<h", 3)) == 0
    rig.enable()
    hb = encode_heartbeat(MASTER, NmtState.OPERATIONAL)
    for _ in range(10):  # our heartbeat every 10 ms, a SYNC every ms: nothing happens
        rig.frames(hb)
        last_beat = rig.clock.now()
        for _ in range(10):
            rig.clock.sleep_until(rig.clock.now() + PERIOD)
            assert not _by_id(rig.cycle(), 0x81)
    states: list[tuple[DriveState, ...]] = []
    times: list[float] = []
    emcys: list[Frame] = []
    for _ in range(70):  # our heartbeat stops
        rig.clock.sleep_until(rig.clock.now() + PERIOD)
        times.append(rig.clock.now() - last_beat)
        out = rig.cycle()
        emcys += [f for f in out if f.can_id in (0x81, 0x82, 0x83)]
        states.append(tuple(drive_state(decode_tpdo1(_by_id(out, 0x180 + n)[0]).statusword) for n in NODES))
    assert [(f.can_id, decode_emcy(f).code) for f in emcys] == [(0x81, EMCY_HEARTBEAT), (0x82, EMCY_HEARTBEAT)]
    lost = next(i for i, s in enumerate(states) if s[0] is not S.OPERATION_ENABLED)
    assert 0.050 - 1e-9 <= times[lost] <= 0.051 + 1e-9  # 50 ms (0x1016) after the last heartbeat, to the cycle
    assert states[lost][0] is S.FAULT and states[-1][0] is S.FAULT
    assert states[lost][1] in (S.QUICK_STOP_ACTIVE, S.SWITCH_ON_DISABLED)
    assert states[-1][1] is S.SWITCH_ON_DISABLED  # 0x605A = 2: stop, then switch on disabled
    assert all(s[2] is S.OPERATION_ENABLED for s in states)
    assert rig.arm.drive(1).fault_code == EMCY_HEARTBEAT


def test_inject_reboot(rig: Rig) -> None:
    rig.enable()
    assert rig.sdo_write(2, 0x1017, 0, struct.pack("<H", 10)) == 0
    rig.devices.inject("reboot", node=2)
    out = rig.frames()
    assert [str(f) for f in _by_id(out, 0x702)] == ["702#00"]
    assert sorted(_tpdo_ids(rig.cycle())) == [0x181, 0x183, 0x281, 0x283]  # pre-operational again
    assert rig.sdo_read(2, 0x1017) == b"\0\0" and rig.sdo_read(2, 0x6060) == b"\0"  # factory defaults
    assert rig.arm.drive(2).state is S.SWITCH_ON_DISABLED


def test_inject_refuses_bad_requests(rig: Rig) -> None:
    with pytest.raises(ConfigError, match="unknown fault kind"):
        rig.devices.inject("fire")
    with pytest.raises(ConfigError, match="needs node"):
        rig.devices.inject("drop_tpdo")
    with pytest.raises(ConfigError, match="needs node= one of the drives on this bus \\[1, 2, 3\\]"):
        rig.devices.inject("emcy", node=9)
    with pytest.raises(ConfigError, match="takes"):
        rig.devices.inject("heartbeat_stop", node=1, delay=0.1)
    with pytest.raises(ConfigError, match="count"):
        rig.devices.inject("drop_tpdo", node=1, count=0)
    with pytest.raises(ConfigError, match="no node"):
        rig.devices.inject("unknown_id", node=1)
    with pytest.raises(ConfigError, match="no count"):
        rig.devices.inject("emcy", node=1, count=2)
