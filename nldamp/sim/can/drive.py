"""One simulated CiA 402 drive in cyclic synchronous torque mode: NMT, its SDO server, the power
state machine, EMCY, heartbeats and the PDOs of one SYNC (the lockstep cycle: :mod:`nldamp.sim.can`).

The state machine is the table of :mod:`nldamp.hal.can.cia402` (:func:`~nldamp.hal.can.cia402.next_drive_state`),
the one the master walks; the object dictionary and its write checks are :mod:`.od`'s.
"""

from __future__ import annotations

import logging
from collections.abc import Callable
from typing import TYPE_CHECKING, Protocol

from canopen.sdo.exceptions import SdoAbortedError

from nldamp.errors import ConfigError, FrameError
from nldamp.hal.can.canopen301 import (
    EMCY_HEARTBEAT,
    EMCY_NO_ERROR,
    EMCY_PDO_LENGTH,
    EMCY_PDO_LENGTH_EXCEEDED,
    OD_COMM_CYCLE_PERIOD,
    OD_ERROR_REGISTER,
    OD_PRODUCER_HEARTBEAT,
    OD_TPDO1_COMM,
    NmtCommand,
    NmtState,
    encode_emcy,
    encode_heartbeat,
    error_register_of,
)
from nldamp.hal.can.cia402 import (
    MODE_CST,
    OD_ABORT_CONNECTION_OPTION,
    OD_CONTROLWORD,
    OD_ERROR_CODE,
    OD_MODES_DISPLAY,
    OD_MODES_OF_OPERATION,
    OD_POSITION_ACTUAL,
    OD_QUICK_STOP_OPTION,
    OD_STATUSWORD,
    OD_TARGET_TORQUE,
    OD_TORQUE_ACTUAL,
    OD_TORQUE_OFFSET,
    OD_VELOCITY_ACTUAL,
    Command,
    DriveState,
    next_drive_state,
    statusword_of,
)
from nldamp.hal.can.frame import INT16_MAX, INT16_MIN, INT32_MAX, INT32_MIN, Frame
from nldamp.hal.can.scaling import JointScale, rad_per_s_to_counts_per_s, rad_to_counts
from nldamp.sim.can.od import Consumer, DriveConfig, DriveDictionary, Pdo

if TYPE_CHECKING:
    from nldamp.sim.can.arm import SimCanArm

log = logging.getLogger(__name__)


class DrivePort(Protocol):
    """What a drive needs from the I/O side; :class:`~nldamp.sim.can.devices.SimCanDevices` is one."""

    def now(self) -> float: ...

    def send(self, frame: Frame) -> None: ...

    def send_tpdo(self, node: int, number: int, frame: Frame, seq: int) -> None: ...

    def heartbeat_allowed(self, node: int) -> bool: ...


class SimDrive:
    """One simulated CiA 402 drive; made by :class:`~nldamp.sim.can.arm.SimCanArm`.

    ``joint``: its index in the arm's world; the arm supplies q, q̇ and applies the torque.
    ``scale``: its joint's units (rated torque, counts per revolution, gear, direction, zero
    offset); the drive reports 0x6076 of it (:attr:`JointScale.motor_rated_torque_mnm`).
    """

    def __init__(self, arm: SimCanArm, node: int, joint: int, scale: JointScale, config: DriveConfig,
                 period: float) -> None:
        self.arm = arm
        self.node = node
        self.joint = joint
        self.scale = scale
        self.config = config
        self.dictionary = DriveDictionary(node, scale.motor_rated_torque_mnm, period, config, self._live, self._act)
        self._port: DrivePort | None = None
        self.nmt: NmtState = NmtState.BOOTUP
        self.state = DriveState.NOT_READY_TO_SWITCH_ON
        self._booted = False
        self._persistent_fault: int | None = None  #: an injected cause a fault reset cannot clear
        self.pdo_rejects = 0  #: RPDO values an object refused (not applied)
        self._reset_runtime()

    def _reset_runtime(self) -> None:
        """The state of one power cycle."""
        self._cw_prev = 0
        self._torque_applied = 0  #: ‰ over the period that ended at the last SYNC
        self._latched_target = 0  #: ‰ latched at the last SYNC for the coming period
        self._rpdo_buffer: dict[int, bytes] = {}
        self._tpdo_last: dict[int, bytes] = {}
        self._sync_count = 0
        self._reaction_due: float | None = None
        self._fault_code = EMCY_NO_ERROR
        self._hb_next: float | None = None

    @property
    def port(self) -> DrivePort:
        if self._port is None:
            raise ConfigError(f"drive {self.node} is not attached to a bus: give its arm to SimCanDevices")
        return self._port

    def attach(self, port: DrivePort) -> None:
        self._port = port

    def read(self, index: int, subindex: int = 0) -> int | str:
        """An object's current value, as the SDO server would upload it."""
        return self.dictionary.read(index, subindex)

    # ---------------------------------------------------------------- the dictionary's callbacks

    def _live(self, index: int, subindex: int) -> int | None:
        """Live values: what the drive measures or reports now."""
        if index == OD_STATUSWORD:
            return self.statusword
        if index == OD_POSITION_ACTUAL:
            return self.position_counts
        if index == OD_VELOCITY_ACTUAL:
            return self.velocity_counts
        if index == OD_TORQUE_ACTUAL:
            return self._torque_applied
        if index == OD_ERROR_CODE:
            return self._fault_code
        if index == OD_ERROR_REGISTER:
            return error_register_of(self._fault_code)
        if index == OD_MODES_DISPLAY:
            return self.dictionary.value(OD_MODES_OF_OPERATION)  # a mode switch completes at once
        return None

    def _act(self, index: int, subindex: int, value: int) -> None:
        """What an accepted write does (before it is stored)."""
        if index == OD_CONTROLWORD:
            self._apply_controlword(value)
        elif index == OD_COMM_CYCLE_PERIOD:
            self.arm.set_period_us(value)
        elif index == OD_PRODUCER_HEARTBEAT:
            self._hb_next = None if value == 0 else self.port.now() + value / 1000.0

    # ---------------------------------------------------------------- what the drive reports

    @property
    def mode_display(self) -> int:
        """0x6061: the mode the drive runs in."""
        return self.dictionary.value(OD_MODES_OF_OPERATION)

    @property
    def driven(self) -> bool:
        """Whether the drive applies its target torque: NMT operational, operation enabled, CST."""
        return (self.nmt is NmtState.OPERATIONAL and self.state is DriveState.OPERATION_ENABLED
                and self.mode_display == MODE_CST)

    @property
    def statusword(self) -> int:
        return statusword_of(self.state, following=self.driven)

    @property
    def position_counts(self) -> int:
        q = float(self.arm.world.plant.q[self.joint])
        return _clamp_int32(lambda: rad_to_counts(q, self.scale), q / self.scale.rad_per_count)

    @property
    def velocity_counts(self) -> int:
        qd = float(self.arm.world.plant.qd[self.joint])
        return _clamp_int32(lambda: rad_per_s_to_counts_per_s(qd, self.scale), qd / self.scale.rad_per_count)

    @property
    def fault_code(self) -> int:
        """The error code of the present fault (0x603F), 0 without one."""
        return self._fault_code

    def torque_command(self) -> int:
        """The torque [‰] to apply over the coming period: target + offset, clamped to INT16,
        when driven; else 0."""
        if not self.driven:
            return 0
        offset = self.dictionary.value(OD_TORQUE_OFFSET)
        return max(INT16_MIN, min(INT16_MAX, self._latched_target + offset))

    # ---------------------------------------------------------------- NMT and SDO

    def boot(self, power: bool = True) -> None:
        """Power-up or reset: boot-up message, then pre-operational. With ``power`` (power-up,
        reset node) the power stage comes up in switch on disabled, or straight back in fault if
        an injected fault persists; a communication reset leaves it as it is."""
        now = self.port.now()
        self.nmt = NmtState.PRE_OPERATIONAL
        self._booted = True
        self.port.send(encode_heartbeat(self.node, NmtState.BOOTUP))
        ms = self.dictionary.value(OD_PRODUCER_HEARTBEAT)
        self._hb_next = now + ms / 1000.0 if ms else None
        if power:
            self.state = DriveState.SWITCH_ON_DISABLED
            if self._persistent_fault is not None:
                self.fault(self._persistent_fault, persist=True)

    def on_nmt(self, command: NmtCommand) -> None:
        if not self._booted:
            return
        if command is not NmtCommand.START:
            self._rpdo_buffer.clear()  # leaving operational: what was not applied never will be
        if command is NmtCommand.START:
            self.nmt = NmtState.OPERATIONAL
            self._sync_count = 0
        elif command is NmtCommand.STOP:
            self.nmt = NmtState.STOPPED
        elif command is NmtCommand.PRE_OPERATIONAL:
            self.nmt = NmtState.PRE_OPERATIONAL
        elif command is NmtCommand.RESET_NODE:
            self.dictionary.reset(communication_only=False)
            self._reset_runtime()
            self.boot()
        elif command is NmtCommand.RESET_COMMUNICATION:
            self.dictionary.reset(communication_only=True)
            self._hb_next = None
            self.boot(power=False)

    def on_sdo(self, frame: Frame) -> bool:
        """Serve an SDO request (False: ignored, the drive is stopped or not booted)."""
        if self.nmt not in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            return False
        self.dictionary.local.sdo.on_request(frame.can_id, bytearray(frame.data),  # type: ignore[no-untyped-call]
                                             self.port.now())
        return True

    # ---------------------------------------------------------------- the CiA 402 state machine

    def _apply_controlword(self, controlword: int) -> None:
        before = self.state
        option = self.dictionary.value(OD_QUICK_STOP_OPTION)
        after = next_drive_state(before, controlword, self._cw_prev, quick_stop_option=option,
                                 fault_active=self._persistent_fault is not None)
        self._cw_prev = controlword
        if after is before:
            return
        if before is DriveState.FAULT:
            self._fault_code = EMCY_NO_ERROR
            self.emcy(EMCY_NO_ERROR)
        self.state = after
        if after is DriveState.QUICK_STOP_ACTIVE:  # 0x605A: where the quick stop ends
            if option == 0:
                self.state = DriveState.SWITCH_ON_DISABLED
            elif option <= 4:
                self._reaction_due = self.port.now() + self.arm.period
        log.debug("drive %d: %s → %s (controlword %#06x)", self.node, before.value, self.state.value, controlword)

    def fault(self, code: int, *, persist: bool = False) -> None:
        """Enter fault reaction active (→ fault at the next SYNC or after one period) and send an
        EMCY with ``code``; ``persist``: a fault reset does not clear it until the cause is gone
        (:meth:`clear_persistent_fault`)."""
        if persist:
            self._persistent_fault = code
        if self.state in (DriveState.FAULT, DriveState.FAULT_REACTION_ACTIVE):
            return
        self._fault_code = code
        self.state = DriveState.FAULT_REACTION_ACTIVE
        self._reaction_due = self.port.now() + self.arm.period
        self.emcy(code)
        log.info("drive %d: fault %#06x", self.node, code)

    def clear_persistent_fault(self) -> None:
        self._persistent_fault = None

    def emcy(self, code: int, register: int | None = None) -> None:
        """Send an EMCY (only in pre-operational and operational, CiA 301)."""
        if self.nmt in (NmtState.PRE_OPERATIONAL, NmtState.OPERATIONAL):
            reg = error_register_of(code) if register is None else register
            self.port.send(encode_emcy(self.node, code, reg))

    def _finish_reaction(self) -> None:
        self._reaction_due = None
        if self.state is DriveState.FAULT_REACTION_ACTIVE:
            self.state = DriveState.FAULT
        elif self.state is DriveState.QUICK_STOP_ACTIVE and self.dictionary.value(OD_QUICK_STOP_OPTION) <= 4:
            self.state = DriveState.SWITCH_ON_DISABLED

    def _connection_lost(self, consumer: Consumer) -> None:
        option = self.dictionary.value(OD_ABORT_CONNECTION_OPTION)
        log.info("drive %d: heartbeat of node %d lost (reaction 0x6007 = %d)", self.node, consumer.node, option)
        if option == 1:
            self.fault(EMCY_HEARTBEAT)
            return
        self.emcy(EMCY_HEARTBEAT)
        if option == 2:
            self._apply_controlword(Command.DISABLE_VOLTAGE)
        elif option == 3:
            self._apply_controlword(Command.QUICK_STOP)

    # ---------------------------------------------------------------- timers

    def tick(self, now: float) -> None:
        """Heartbeat producer, heartbeat consumer, the end of a fault or quick stop reaction."""
        if not self._booted:
            return
        if self._reaction_due is not None and now >= self._reaction_due:
            self._finish_reaction()
        if self._hb_next is not None and now >= self._hb_next:
            period = self.dictionary.value(OD_PRODUCER_HEARTBEAT) / 1000.0
            if self.port.heartbeat_allowed(self.node):
                self.port.send(encode_heartbeat(self.node, self.nmt))
            self._hb_next += period
            if self._hb_next <= now:
                self._hb_next = now + period
        for consumer in self.dictionary.consumers():
            if consumer.last is not None and not consumer.lost and now - consumer.last > consumer.time:
                consumer.lost = True
                self._connection_lost(consumer)

    def next_timer(self) -> float | None:
        """When :meth:`tick` next has something to do (clock time), or None."""
        due = [t for t in (self._reaction_due, self._hb_next) if t is not None]
        due += [c.last + c.time for c in self.dictionary.consumers() if c.last is not None and not c.lost]
        return min(due) if due else None

    def on_heartbeat(self, node: int, now: float) -> None:
        for consumer in self.dictionary.consumers():
            if consumer.node == node:
                consumer.last = now
                consumer.lost = False

    def watches(self, node: int) -> bool:
        return any(c.node == node for c in self.dictionary.consumers())

    # ---------------------------------------------------------------- PDOs and SYNC

    def rpdo_ids(self) -> dict[int, Pdo]:
        return {p.cob_id: p for comm, p in self.dictionary.pdos().items() if comm < OD_TPDO1_COMM and p.valid}

    def on_rpdo(self, pdo: Pdo, frame: Frame) -> bool:
        """Take an RPDO (False: not taken — not operational, or wrong length: EMCY 0x8210/0x8220)."""
        if self.nmt is not NmtState.OPERATIONAL:
            return False
        if frame.dlc != pdo.dlc:
            self.emcy(EMCY_PDO_LENGTH if frame.dlc < pdo.dlc else EMCY_PDO_LENGTH_EXCEEDED)
            return False
        if pdo.transmission >= 254:
            self._apply_rpdo(pdo, frame.data)
        else:
            self._rpdo_buffer[pdo.number] = frame.data
        return True

    def _apply_rpdo(self, pdo: Pdo, data: bytes) -> None:
        offset = 0
        for index, sub, bits in pdo.entries:
            n = bits // 8
            try:
                self.dictionary.store(index, sub, data[offset:offset + n])
            except SdoAbortedError as exc:  # a value the object refuses (e.g. an unsupported mode)
                self.pdo_rejects += 1
                log.warning("drive %d: RPDO%d value for %#06x:%d refused (%s)", self.node, pdo.number,
                            index, sub, exc)
            offset += n
        self._latched_target = self.dictionary.value(OD_TARGET_TORQUE)

    def latch(self) -> None:
        """SYNC, step 2: end a reaction pending since before this SYNC (fault reaction → fault,
        quick stop → switch on disabled), then apply the RPDOs received since the last SYNC."""
        if self.nmt is not NmtState.OPERATIONAL:
            return
        if self._reaction_due is not None:
            self._finish_reaction()
        rpdos = {p.number: p for comm, p in self.dictionary.pdos().items() if comm < OD_TPDO1_COMM}
        for number, data in sorted(self._rpdo_buffer.items()):
            self._apply_rpdo(rpdos[number], data)
        self._rpdo_buffer.clear()
        self._latched_target = self.dictionary.value(OD_TARGET_TORQUE)

    def advanced(self, torque_permille: int) -> None:
        """The arm has advanced one period under ``torque_permille``: what 0x6077 reports."""
        self._torque_applied = torque_permille

    def transmit(self, seq: int) -> None:
        """SYNC, step 3: the TPDOs due at this SYNC, sampled now."""
        if self.nmt is not NmtState.OPERATIONAL:
            return
        self._sync_count += 1
        for comm, pdo in sorted(self.dictionary.pdos().items()):
            if comm < OD_TPDO1_COMM or not pdo.valid:
                continue
            payload = b"".join(self.dictionary.raw(index, sub)[:bits // 8] for index, sub, bits in pdo.entries)
            if pdo.transmission == 0:
                if self._tpdo_last.get(pdo.number) == payload:
                    continue
            elif self._sync_count % pdo.transmission:
                continue
            self._tpdo_last[pdo.number] = payload
            self.port.send_tpdo(self.node, pdo.number, Frame(pdo.cob_id, payload), seq)


def _clamp_int32(convert: Callable[[], int], raw: float) -> int:
    try:
        return convert()
    except FrameError:
        return INT32_MAX if raw > 0 else INT32_MIN
