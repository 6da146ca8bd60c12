"""The cyclic path on the buses: one exchange per control period, no SDO, no helper threads.

The joints may be spread over several buses (at 1 kHz three CST drives do not fit one 1 Mbit/s
bus) and the sensor may be on any of them. An exchange (docs/can.md, the cycle), all in the caller's
thread:

1. everything already received is handled first: EMCY, heartbeats and error frames are
   supervised; a PDO or F/T answer that arrives now belongs to an earlier SYNC, so it is counted
   as late and dropped;
2. our heartbeat goes out when due on every bus with drives; each drive's heartbeat must have
   come within the timeout;
3. SYNC on every bus with drives, back to back, and the READ_SG request to the F/T sensor;
4. bus after bus, the TPDOs of its drives (and the two F/T answers on the sensor's bus) are
   collected until all are in or the response timeout ends (a missing one leaves that value as
   it was, with its old stamp).

The torques go out as RPDOs (:meth:`CanMaster.send_torques`) before the next SYNC, which the
drives apply at it. Malformed frames (unknown ID, wrong DLC, bad value) are counted and dropped,
never decoded into a value. Any drive fault — an EMCY with a non-zero code, a lost heartbeat or a
heartbeat from a drive that has left NMT operational, a drive that leaves operation enabled while
the arm is enabled, bus-off, a failed send, another master on a bus (a SYNC, NMT, RPDO or SDO
request to our drives, or a heartbeat with our node id, that we did not send: we never receive our
own frames) — is latched: every drive gets quick stop at once and the fault is raised
(:class:`~nldamp.errors.DeviceFault`) by every exchange until :meth:`CanMaster.reset`; a drive lost
(:data:`LOST`) as :class:`~nldamp.errors.DeviceLost`, which ends the run.

Limitation (CANopen's, not ours): a PDO carries no cycle number, so a TPDO delayed past the next
SYNC is indistinguishable from that SYNC's own and is taken as it.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import can
import numpy as np

from nldamp.clock import Clock
from nldamp.errors import ConfigError, DeviceFault, DeviceLost, FrameError
from nldamp.hal.can.ati import AtiOp, ati_id, decode_ati_sg_even, decode_ati_sg_odd, encode_ati_request, join_ati_gauges
from nldamp.hal.can.canopen301 import (
    HEARTBEAT_BASE,
    NMT_ID,
    RPDO1_BASE,
    SDO_REQUEST_BASE,
    SYNC_ID,
    TPDO1_BASE,
    TPDO2_BASE,
    Emcy,
    NmtCommand,
    NmtState,
    decode_emcy,
    decode_heartbeat,
    encode_heartbeat,
    encode_nmt,
    encode_sync,
)
from nldamp.hal.can.cia402 import Command, DriveState, decode_tpdo1, decode_tpdo2, drive_state, encode_rpdo1
from nldamp.hal.can.classify import classify
from nldamp.hal.can.config import CanConfig
from nldamp.hal.can.frame import FrameKind, from_message, is_bus_off, to_message
from nldamp.hal.can.scaling import counts_per_s_to_rad_per_s, counts_to_rad, permille_to_torque, torque_to_permille

log = logging.getLogger(__name__)

#: the latched faults that are a drive lost — no heartbeat; a boot-up or a leave from NMT operational (its PDO
#: mapping and limits gone) — raised as DeviceLost: no reset brings such a drive back, a new run sets it up
LOST = frozenset({"heartbeat_lost", "nmt_state"})


@dataclass
class BusStats:
    """Frame counters of the cyclic path (never reset)."""

    exchanges: int = 0
    sent: int = 0
    received: int = 0
    late: int = 0              #: PDOs / F/T answers that came after their exchange
    missing_tpdo: int = 0      #: TPDOs that did not come within the response timeout
    missing_ft: int = 0
    malformed: int = 0         #: unknown ID, wrong DLC, bad value: dropped
    emcy: int = 0
    heartbeats: int = 0
    error_frames: int = 0
    send_errors: int = 0
    malformed_log: list[str] = field(default_factory=list)  #: the first few, for the report

    def to_dict(self) -> dict[str, int]:
        return {k: v for k, v in self.__dict__.items() if isinstance(v, int)}


class _Drive:
    """What the master knows of one drive."""

    __slots__ = ("before", "bus", "controlword", "heartbeat", "joint", "label", "limit", "nmt", "node", "position",
                 "scale", "seq", "seq1", "seq2", "stamp", "statusword", "torque", "velocity")

    def __init__(self, node: int, joint: int, config: CanConfig) -> None:
        j = config.joints[joint]
        self.node, self.joint, self.scale, self.limit, self.bus = node, joint, j.scale, j.permille_limit, j.bus
        self.label = config.joint_label(joint)  #: "joint 2", or "joint 2 'elbow'" when the joint has a name
        self.statusword: int | None = None
        self.torque = 0
        self.position: int | None = None
        self.velocity = 0
        self.seq1 = self.seq2 = -1  #: exchange whose TPDO1 / TPDO2 was received last
        self.stamp = -math.inf      #: time of the SYNC of the last complete sample
        self.seq = -1
        self.before = -1  #: exchange of the complete sample before the one of ``seq``
        self.heartbeat: float | None = None
        self.nmt: NmtState | None = None
        self.controlword: int = Command.DISABLE_VOLTAGE

    @property
    def state(self) -> DriveState | None:
        return None if self.statusword is None else drive_state(self.statusword)


class CanMaster:
    """The cyclic exchange over the buses of ``config``: ``buses[i]`` carries the joints whose
    ``CanJoint.bus`` is i, and the sensor is on ``buses[config.sensor_bus]``."""

    def __init__(self, config: CanConfig, clock: Clock, buses: Sequence[can.BusABC]) -> None:
        if len(buses) != config.bus_count:
            raise ConfigError(f"the configuration places devices on {config.bus_count} bus(es), got {len(buses)}")
        self.config, self.clock = config, clock
        self.buses = list(buses)
        self.stats = BusStats()
        self.drives = [_Drive(n, i, config) for i, n in enumerate(config.nodes)]
        self._by_node = {d.node: d for d in self.drives}
        #: per bus: its drives, and whether the sensor is on it
        self._on_bus = [[d for d in self.drives if d.bus == i] for i in range(len(self.buses))]
        self._sensor_bus = config.sensor_bus if config.sensor is not None else None
        self.seq = 0
        self.stamp = 0.0
        self.fault: DeviceFault | None = None
        self.watch_state = False  #: drives must stay operation enabled (set while the arm is enabled)
        self._hb_next: float | None = None
        self._hb_msg = to_message(encode_heartbeat(config.master_node, NmtState.OPERATIONAL))
        self._sync_msg = to_message(encode_sync())
        base = None if config.sensor is None else config.sensor.base
        self._ati_base = base
        self._ati_request = None if base is None else to_message(encode_ati_request(base, AtiOp.READ_SG))
        self._ati_ids: tuple[int, ...] = (() if base is None else
                                          (ati_id(base, AtiOp.READ_SG), ati_id(base, AtiOp.SG_ODD)))
        self._ft_even: tuple[int, tuple[int, int, int]] | None = None
        self._ft_odd: tuple[int, int, int] | None = None
        #: the F/T answer of the last exchange: (status, gauges SG0..SG5) or None if incomplete
        self.ft: tuple[int, tuple[int, int, int, int, int, int]] | None = None
        self.ft_seq = -1
        # ID → drive of the PDOs a cycle expects
        self._tpdo1 = {TPDO1_BASE + d.node: d for d in self.drives}
        self._tpdo2 = {TPDO2_BASE + d.node: d for d in self.drives}
        # ID → what it is of the frames only a master sends: we never receive our own (python-can's
        # virtual bus and SocketCAN give a frame to the other receivers only), so one that comes is
        # another master's
        self._masters: dict[int, str] = {NMT_ID: "NMT", SYNC_ID: "SYNC",
                                          HEARTBEAT_BASE + config.master_node: "heartbeat with our node id"}
        for d in self.drives:
            self._masters[RPDO1_BASE + d.node] = f"RPDO1 to drive {d.node}"
            self._masters[SDO_REQUEST_BASE + d.node] = f"SDO request to drive {d.node}"

    # ---------------------------------------------------------------- the exchange

    @property
    def due(self) -> bool:
        """Whether a new exchange may start: at most one per control period (a second read in
        the same period returns what the first got, and sends no second SYNC)."""
        return self.seq == 0 or self.clock.now() >= self.stamp + 0.5 * self.config.period

    def exchange(self, wait: float | None = None) -> None:
        """One cycle's SYNC, F/T request and answers, waiting at most ``wait`` [s] for them
        (default: the configured response timeout); raises DeviceFault while a fault is latched."""
        now = self.clock.now()
        self._drain()
        self._heartbeats(now)
        self.seq += 1
        self.stamp = now
        self.stats.exchanges += 1
        self._ft_even = self._ft_odd = None
        self.ft = None
        for bus, drives in zip(self.buses, self._on_bus, strict=True):
            if drives:
                self._send(bus, self._sync_msg)
        if self._ati_request is not None and self._sensor_bus is not None:
            self._send(self.buses[self._sensor_bus], self._ati_request)
        end = time.perf_counter() + (self.config.wait if wait is None else wait)
        for i, bus in enumerate(self.buses):
            self._collect(bus, end, i)
        missing = sum(d.seq1 != self.seq or d.seq2 != self.seq for d in self.drives)
        self.stats.missing_tpdo += missing
        if self._ati_request is not None and self.ft is None:
            self.stats.missing_ft += 1
        if self.watch_state and self.fault is None:
            for d in self.drives:
                if d.seq1 == self.seq and d.state is not DriveState.OPERATION_ENABLED:
                    self._latch(f"drive {d.node} ({d.label}) left operation enabled: "
                                f"{d.state.value if d.state else '?'} (statusword {d.statusword:#06x})",
                                "drive_state", d.joint, node=d.node, statusword=d.statusword)
        if self.fault is not None:
            raise self.fault

    def _complete_on(self, i: int) -> bool:
        """Whether everything bus i owes this exchange has come."""
        s = self.seq
        if any(d.seq1 != s or d.seq2 != s for d in self._on_bus[i]):
            return False
        return self._sensor_bus != i or self.ft is not None

    def _collect(self, bus: can.BusABC, end: float, i: int) -> None:
        """Bus i's answers until complete; once the deadline has passed (spent on an earlier bus),
        what is already queued still counts."""
        while not self._complete_on(i):
            msg = self._recv(bus, max(0.0, end - time.perf_counter()))
            if msg is None:
                return
            self._handle(msg, current=True)

    def _drain(self) -> None:
        for bus in self.buses:
            while (msg := self._recv(bus, 0.0)) is not None:
                self._handle(msg, current=False)

    def _recv(self, bus: can.BusABC, timeout: float) -> can.Message | None:
        try:
            return bus.recv(timeout=timeout)
        except (can.CanError, OSError) as exc:  # the interface went down, bus-off without restart …
            self._latch(f"bus {bus.channel_info}: receive failed ({exc})", "recv_failed", None)
            return None

    # ---------------------------------------------------------------- receiving

    def _handle(self, msg: can.Message, current: bool) -> None:
        self.stats.received += 1
        if msg.is_error_frame:
            self._error_frame(msg)
            return
        cid = msg.arbitration_id
        try:
            if (d := self._tpdo1.get(cid)) is not None:
                if self._second_drive(d, msg, d.seq1):
                    return
                if current:
                    p1 = decode_tpdo1(from_message(msg))
                    drive_state(p1.statusword)  # a pattern that is no state is malformed
                    d.statusword, d.torque, d.seq1 = p1.statusword, p1.torque_actual, self.seq
                    self._complete(d)
                else:
                    self.stats.late += 1
                return
            if (d := self._tpdo2.get(cid)) is not None:
                if self._second_drive(d, msg, d.seq2):
                    return
                if current:
                    p2 = decode_tpdo2(from_message(msg))
                    d.position, d.velocity, d.seq2 = p2.position, p2.velocity, self.seq
                    self._complete(d)
                else:
                    self.stats.late += 1
                return
            if cid in self._ati_ids and self._ati_base is not None:
                if not current or self.ft is not None:
                    self.stats.late += 1
                    return
                frame = from_message(msg)
                if cid == self._ati_ids[0]:
                    self._ft_even = decode_ati_sg_even(frame, self._ati_base)
                    self._ft_odd = None
                else:
                    self._ft_odd = decode_ati_sg_odd(frame, self._ati_base)
                if self._ft_even is not None and self._ft_odd is not None:
                    self.ft = join_ati_gauges(self._ft_even[0], self._ft_even[1], self._ft_odd)
                    self.ft_seq = self.seq
                return
            if (what := self._masters.get(cid)) is not None:
                self._foreign_master(msg, what)
                return
            frame = from_message(msg)
            kind, node = classify(frame, self._by_node, self._ati_base, master_node=self.config.master_node)
            if kind is FrameKind.EMCY and node is not None:
                self._emcy(decode_emcy(frame), self._by_node[node])
            elif kind is FrameKind.HEARTBEAT and node in self._by_node:
                self._heartbeat_of(self._by_node[node], decode_heartbeat(frame).state)
            # SDO answers after set-up, other ATI answers: not cyclic data
        except FrameError as exc:
            self.stats.malformed += 1
            if len(self.stats.malformed_log) < 20:
                self.stats.malformed_log.append(str(exc))
            log.debug("dropped: %s", exc)

    def _complete(self, d: _Drive) -> None:
        if d.seq1 == self.seq and d.seq2 == self.seq and d.seq != self.seq:
            d.before, d.stamp, d.seq = d.seq, self.stamp, self.seq

    def _second_drive(self, d: _Drive, msg: can.Message, got: int) -> bool:
        """Whether ``msg``, a TPDO of drive ``d`` whose last one came in exchange ``got``, is a second answer to
        our last SYNC — a second device with ``d``'s node id, whose values would silently overwrite our drive's —
        and then latch ``duplicate_node`` (the frame dropped). Taken as that only from a drive that answered the
        SYNC before in time too (or when there was none): one that missed it may be sending its late answer
        now, which is counted as late as before (the limitation in the module docstring)."""
        if got != self.seq:
            return False
        before = d.before if d.seq == self.seq else d.seq
        if before != self.seq - 1 and self.seq != 1:
            return False
        data = bytes(msg.data)
        self._latch(f"drive {d.node} ({d.label}): a second {msg.arbitration_id:#05x}#{data.hex()} for SYNC "
                    f"{self.seq}: another device answers with node id {d.node} (a second drive set on the bus): "
                    f"each drive needs its own node id", "duplicate_node", d.joint, node=d.node,
                    can_id=msg.arbitration_id, data=data.hex())
        return True

    def _foreign_master(self, msg: can.Message, what: str) -> None:
        """A frame only a master sends, not sent by us: another master is at the controls of our drives
        (whatever it sends, by ID alone: a SYNC of a wrong length is still someone's SYNC)."""
        data = bytes(msg.data)
        self._latch(f"bus {msg.channel or '?'}: a {what} we did not send ({msg.arbitration_id:#05x}#{data.hex()}): "
                    f"another master is on the bus (or the bus hands us our own frames back: open it without "
                    f"receive_own_messages)", "foreign_master", None, can_id=msg.arbitration_id, data=data.hex())

    def _emcy(self, emcy: Emcy, d: _Drive) -> None:
        self.stats.emcy += 1
        code, register = emcy.code, emcy.register
        if code == 0:
            log.info("drive %d: EMCY error reset", d.node)
            return
        self._latch(f"drive {d.node} ({d.label}) EMCY {code:#06x}, error register {register:#04x}",
                    "emcy", d.joint, node=d.node, error_code=code, register=register)

    def _heartbeat_of(self, d: _Drive, state: NmtState) -> None:
        self.stats.heartbeats += 1
        d.heartbeat, d.nmt = self.clock.now(), state
        # a heartbeat queued before NMT start took effect says pre-operational: only one sent
        # after this drive's first TPDO (it is operational then) can report a change
        if state is not NmtState.OPERATIONAL and d.seq1 >= 0:
            what = "rebooted (boot-up message)" if state is NmtState.BOOTUP else f"is NMT {state.name.lower()}"
            self._latch(f"drive {d.node} ({d.label}) {what}", "nmt_state", d.joint, node=d.node,
                        nmt=state.name)

    def _error_frame(self, msg: can.Message) -> None:
        self.stats.error_frames += 1
        cid = msg.arbitration_id
        if is_bus_off(msg):
            self._latch(f"bus {msg.channel or '?'}: bus-off", "bus_off", None, error_class=cid)
        else:
            log.warning("CAN error frame on %s: class %#x, data %s", msg.channel, cid, bytes(msg.data).hex())

    # ---------------------------------------------------------------- sending

    def _send(self, bus: can.BusABC, msg: can.Message) -> None:
        try:
            bus.send(msg)
            self.stats.sent += 1
        except (can.CanError, OSError) as exc:
            self.stats.send_errors += 1
            self._latch(f"bus {bus.channel_info}: send failed ({exc})", "send_failed", None)

    def _heartbeats(self, now: float) -> None:
        cfg = self.config
        if self._hb_next is None:  # the cyclic path starts: our heartbeat from now on
            self._hb_next = now
        for d in self.drives:  # and the drives' are watched from now (again after a reset)
            if d.heartbeat is None:
                d.heartbeat = now
        if now >= self._hb_next:
            for bus, drives in zip(self.buses, self._on_bus, strict=True):
                if drives:
                    self._send(bus, self._hb_msg)
            self._hb_next += cfg.heartbeat_period
            if self._hb_next <= now:
                self._hb_next = now + cfg.heartbeat_period
        if self.fault is None:
            for d in self.drives:
                if d.heartbeat is not None and now - d.heartbeat > cfg.heartbeat_timeout:
                    self._latch(f"drive {d.node} ({d.label}): no heartbeat for "
                                f"{(now - d.heartbeat) * 1e3:.0f} ms (timeout {cfg.heartbeat_timeout * 1e3:.0f} ms)",
                                "heartbeat_lost", d.joint, node=d.node)

    def send_controlwords(self, words: dict[int, int] | int, permille: dict[int, int] | None = None) -> None:
        """RPDO1 to every drive: a controlword (one for all, or per node) and a torque [‰] (0 unless
        given). Once a fault is latched (also by a failed send on the way), only quick stop goes out."""
        for d in self.drives:
            cw = words if isinstance(words, int) else words[d.node]
            pm = 0 if permille is None else permille[d.node]
            if self.fault is not None and cw != Command.QUICK_STOP:
                return  # the latch has sent quick stop to every drive
            d.controlword = cw
            self._send(self.buses[d.bus], to_message(encode_rpdo1(d.node, cw, pm)))

    def send_torques(self, tau: np.ndarray, controlword: int) -> list[int]:
        """RPDO1 with ``controlword`` and the joint torques ``tau`` [N m] (clamped per joint); the torques sent [‰],
        drive by drive; raises the latched fault instead (also one latched by a failed send on the way)."""
        sent = []
        for d in self.drives:
            if self.fault is not None:
                raise self.fault
            pm = torque_to_permille(float(tau[d.joint]), d.scale, limit=d.limit)
            d.controlword = controlword
            self._send(self.buses[d.bus], to_message(encode_rpdo1(d.node, controlword, pm)))
            sent.append(pm)
        if self.fault is not None:
            raise self.fault
        return sent

    def torques_applied(self) -> list[int] | None:
        """The torque [‰] each drive says it applied over the period that ended at this exchange's SYNC (its
        TPDO1's 0x6077), drive by drive; None unless every drive's TPDO1 of this exchange came."""
        if any(d.seq1 != self.seq for d in self.drives):
            return None
        return [d.torque for d in self.drives]

    def nmt(self, command: NmtCommand) -> None:
        for d in self.drives:
            self._send(self.buses[d.bus], to_message(encode_nmt(command, d.node)))

    # ---------------------------------------------------------------- the latch

    def _latch(self, message: str, kind: str, joint: int | None, **values: object) -> None:
        if self.fault is not None:
            return
        # a drive gone silent or rebooted (its set-up lost) cannot be reset from here: the run must end
        self.fault = (DeviceLost if kind in LOST else DeviceFault)(message, kind, joint, **values)
        log.error("CAN fault latched: %s", message, extra={"fault_kind": kind, "joint": joint, "values": values})
        self.watch_state = False
        self.send_controlwords(Command.QUICK_STOP)  # every axis, at the next SYNC

    def reset(self) -> None:
        """Clear the latch (an explicit reset); the drives' own faults are reset by the enable walk."""
        self.fault = None
        for d in self.drives:
            d.heartbeat = None

    # ---------------------------------------------------------------- values in SI

    def joint_arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, int]:
        """(q [rad], q̇ [rad/s], measured torque [N m], stamp, seq) of the oldest drive's last
        complete sample — a drive that stopped answering makes the whole state stale."""
        n = len(self.drives)
        q, qd, tau = np.empty(n), np.empty(n), np.empty(n)
        for d in self.drives:
            if d.position is None:
                q[d.joint] = math.nan
            else:
                q[d.joint] = counts_to_rad(d.position, d.scale)
            qd[d.joint] = counts_per_s_to_rad_per_s(d.velocity, d.scale)
            tau[d.joint] = permille_to_torque(d.torque, d.scale)
        oldest = min(self.drives, key=lambda d: d.seq)
        return q, qd, tau, oldest.stamp, oldest.seq

    def states(self) -> dict[int, DriveState | None]:
        """Each drive's state as its TPDO1 of the last exchange says (None: no TPDO1 in it, or a
        drive that has left NMT operational — a rebooted drive has lost its set-up)."""
        return {d.node: d.state if d.seq1 == self.seq and d.nmt in (None, NmtState.OPERATIONAL) else None
                for d in self.drives}
