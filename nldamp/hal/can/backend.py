"""The SocketCAN backend: CiA 402 drives in cyclic synchronous torque mode and an ATI F/T sensor.

``CanBackend.open(config=CanConfig(...), clock=..., interface="socketcan", channel="can0")``
checks the bus plan, reads the sensor's calibration, configures every drive over SDO and starts
them (:mod:`.setup`), and returns a :class:`CanRobot` and a :class:`CanForceSensor` over one
:class:`~.master.CanMaster`. From then on the path is cyclic and ours:

* :meth:`CanRobot.read` runs the cycle's exchange (SYNC → TPDOs and the F/T answer) and returns
  the joint state sampled at that SYNC; :meth:`CanRobot.write` sends the RPDOs, applied at the
  next SYNC (one period of transport delay, as on every CST drive);
* :meth:`CanForceSensor.read` returns the F/T sample of the same exchange (it runs an exchange
  itself when the robot has not, e.g. while the loop tares the sensor with the drives off);
* :meth:`CanRobot.enable` walks the CiA 402 state machine to operation enabled over the RPDO
  controlword, one step per period, resetting drive faults (it is the explicit reset of a
  latched fault); :meth:`CanRobot.disable` sends disable voltage;
* close: disable, one more SYNC so it takes effect, NMT reset communication (the drives stop
  watching our heartbeat and return to pre-operational), the buses are released.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
from collections import deque
from typing import Any

import can
import numpy as np

from nldamp.clock import Clock
from nldamp.errors import BackendError, ConfigError, SensorFault, StaleData
from nldamp.hal.base import CommandTiming, ForceSensor, Robot
from nldamp.hal.can.ati import ati_gauges_saturated, ati_status_errors
from nldamp.hal.can.busplan import Bus, BusPlan
from nldamp.hal.can.canopen301 import NmtCommand
from nldamp.hal.can.cia402 import Command, DriveState, next_controlword
from nldamp.hal.can.config import CanConfig
from nldamp.hal.can.master import CanMaster
from nldamp.hal.can.scaling import torque_to_permille
from nldamp.hal.can.setup import AtiInfo, DriveInfo, configure_drives, read_ati
from nldamp.hal.registry import check_options
from nldamp.model.base import Vec
from nldamp.types import JointState, Wrench

log = logging.getLogger(__name__)


class _Buses:
    """The buses the backend opened itself, shut down once both devices are closed."""

    def __init__(self, owned: list[can.BusABC]) -> None:
        self.owned = owned
        self.users = 2

    def release(self) -> None:
        self.users -= 1
        if self.users == 0:
            for bus in self.owned:
                bus.shutdown()


#: RPDOs remembered for matching the drives' torque feedback (one a period; a few periods of delay are plenty)
RPDOS_KEPT = 8


class CanRobot(Robot):
    """The drives as a robot. An RPDO that misses its SYNC is counted from the drives' feedback: the TPDO1 of
    SYNC k carries the torque each drive applied over the period before it (0x6077), which is the RPDO sent after
    SYNC k − 2 when that came in time; one older says it did not (``timing``, a period after the fact: PDOs carry
    no cycle number, and the master, which sends the SYNC after its RPDOs, cannot see a drive take one late). This
    needs a drive whose 0x6077 is the torque it was commanded (as the simulated drives'); a measured one never
    matches what was sent, and nothing is counted."""

    actuation_delay = 1  #: an RPDO is applied at the SYNC after the one whose TPDOs it answers

    def __init__(self, master: CanMaster, clock: Clock, max_age: float, buses: _Buses,
                 drives: list[DriveInfo], plan: BusPlan) -> None:
        super().__init__(len(master.drives), clock, max_age)
        self.master = master
        self.drives = drives  #: what each drive reported at set-up
        self.plan = plan
        self._buses = buses
        self.timing = CommandTiming(self.actuation_delay)
        self._rpdos: deque[tuple[int, list[int]]] = deque(maxlen=RPDOS_KEPT)  #: (write number, ‰ per drive)

    def _read(self) -> JointState:
        if self.master.due:
            self.master.exchange()
            self._feedback()
        elif self.master.fault is not None:
            raise self.master.fault
        q, qd, tau, stamp, seq = self.master.joint_arrays()
        if seq < 0:
            silent = [d.node for d in self.master.drives if d.seq < 0]
            raise StaleData(f"no complete joint state yet: drive(s) {silent} sent no TPDO1/TPDO2")
        return JointState(q, qd, stamp, seq, tau)

    def _write(self, tau: Vec) -> None:
        if self.master.fault is not None:
            raise self.master.fault
        sent = self.master.send_torques(tau, Command.ENABLE_OPERATION)
        self._rpdos.append((self.writes, sent))
        assert self.timing is not None
        self.timing.sent(self.writes, self.master.seq, self.writes)  # answers this exchange's SYNC

    def _feedback(self) -> None:
        """Which write the drives applied over the period from the previous SYNC, for ``timing``: drive by drive
        the newest write whose torque it reports (an equal torque of a newer one is the same torque), the oldest
        of those (an RPDO late to one drive is late); nothing when a drive's TPDO1 is missing or matches no write
        kept (the holding torque, a drive that reports a measured torque)."""
        applied = self.master.torques_applied()
        if applied is None or self.timing is None:
            return
        acting = []
        for j, pm in enumerate(applied):
            write = next((w for w, sent in reversed(self._rpdos) if sent[j] == pm), None)
            if write is None:
                return
            acting.append(write)
        self.timing.report(self.master.seq - 1, min(acting), current=False)

    def _enable(self, hold: Vec) -> None:
        """Walk every drive to operation enabled, one controlword per period, the holding torque
        in the same RPDOs (clears the latch). Returns one period after the SYNC that found every
        drive enabled, so that the next exchange keeps the SYNC period."""
        m = self.master
        m.reset()
        T = m.config.period
        steps = max(4, math.ceil(m.config.enable_timeout / T))
        pm = {d.node: torque_to_permille(float(hold[d.joint]), d.scale, limit=d.limit) for d in m.drives}
        for _ in range(steps):
            if m.seq:
                self.clock.sleep_until(m.stamp + T)  # SYNCs a period apart, also after a read
            m.exchange()
            states = m.states()
            if all(s is DriveState.OPERATION_ENABLED for s in states.values()):
                m.watch_state = True
                log.info("drives %s in operation enabled", list(states))
                self.clock.sleep_until(m.stamp + T)
                return
            words = {d.node: next_controlword(states[d.node] or DriveState.SWITCH_ON_DISABLED,
                                              DriveState.OPERATION_ENABLED, d.controlword) for d in m.drives}
            m.send_controlwords(words, pm)
        m.send_controlwords(Command.DISABLE_VOLTAGE)
        now = m.states()
        detail = ", ".join(f"drive {d.node}: " + (f"{s.value} (statusword {d.statusword:#06x})" if s is not None else
                                                  "no TPDO this cycle, or not NMT operational (a rebooted drive has "
                                                  "lost its set-up: restart to configure it again)")
                           for d, s in zip(m.drives, now.values(), strict=True))
        raise BackendError(f"the drives did not reach operation enabled within {m.config.enable_timeout:g} s: "
                           f"{detail}")

    def _disable(self) -> None:
        """Disable voltage; after a latched drive fault the quick stop the latch sent stays (the
        drives ramp down as 0x605A says and end switched on disabled)."""
        self.master.watch_state = False
        if self.master.fault is None:
            self.master.send_controlwords(Command.DISABLE_VOLTAGE)

    def _close(self) -> None:
        m = self.master
        try:
            with contextlib.suppress(BackendError):  # a latched fault: the drives are stopping anyway
                m.exchange()  # the SYNC at which disable voltage takes effect
            m.nmt(NmtCommand.RESET_COMMUNICATION)
        finally:
            self._buses.release()


class CanForceSensor(ForceSensor):
    """The ATI sensor's samples in its own frame [N, N m] (calibration matrix × gauges / counts)."""

    def __init__(self, master: CanMaster, info: AtiInfo, clock: Clock, max_age: float, buses: _Buses) -> None:
        super().__init__(clock, max_age)
        self.master = master
        self.info = info
        self._to_si = np.ascontiguousarray(info.to_si)
        self._buses = buses
        self._taken = master.seq  #: the exchange whose sample was returned last (the start-up one: none)

    def _read(self) -> Wrench | None:
        m = self.master
        if self._taken == m.seq:  # this exchange's sample is spent and the robot has not read since
            if not m.due:
                return None  # nothing new within one period
            m.exchange()
        self._taken = m.seq
        if m.ft is None or m.ft_seq != m.seq:
            return None
        status, gauges = m.ft
        if status:
            errors = ati_status_errors(status)
            raise SensorFault(f"ATI sensor {self.info.serial} status {status:#06x}: {', '.join(errors) or 'error'}")
        if ati_gauges_saturated(gauges):  # the sensor has no saturation bit: the host must look
            raise SensorFault(f"ATI sensor {self.info.serial}: a gauge is at its limit (saturated) in {gauges}")
        return Wrench(self._to_si @ np.asarray(gauges, dtype=float), m.stamp, m.seq)

    def _close(self) -> None:
        self._buses.release()


class CanBackend:
    """``open(config=CanConfig, clock=…, interface="socketcan", channel="can0" | ["can0", "can1"],
    bitrate=1_000_000, max_age=…, allow_overload=False)`` → (CanRobot, CanForceSensor).

    One channel per bus index of the configuration (``CanJoint.bus``, ``CanConfig.sensor_bus``).
    Instead of channels, ``bus=`` hands in python-can buses (one, or a list) that the caller owns
    (tests use the ``virtual`` interface). The bus plan is checked first (ConfigError above 90 %
    load unless ``allow_overload``; warnings are logged and kept in ``CanRobot.plan``).
    """

    @classmethod
    def open(cls, **options: Any) -> tuple[CanRobot, CanForceSensor]:
        known = {"config", "clock", "interface", "channel", "bitrate", "bus", "max_age", "allow_overload"}
        check_options("CAN", options, known)
        config, clock = options.get("config"), options.get("clock")
        if not isinstance(config, CanConfig) or clock is None:
            raise ConfigError("the can backend needs config=CanConfig(...) and clock=...")
        if config.sensor is None:
            raise ConfigError("the can backend needs the F/T sensor: CanConfig(sensor=AtiConfig(base=...))")
        given = options.get("bus")
        given_buses: list[can.BusABC] | None = None if given is None else \
            (list(given) if isinstance(given, list | tuple) else [given])
        channel = options.get("channel")
        channels = None if channel is None else ([channel] if isinstance(channel, str) else [str(c) for c in channel])
        if given_buses is None and channels is None:
            raise ConfigError("the can backend needs channel= (e.g. 'can0', 'vcan0', or a list, one per bus) or bus=")
        names = channels if channels is not None else [str(b.channel_info) for b in given_buses or []]
        if len(names) != config.bus_count:
            raise ConfigError(f"the configuration places devices on {config.bus_count} bus(es) (joint buses "
                              f"{[j.bus for j in config.joints]}, sensor bus {config.sensor_bus}); got {len(names)}: "
                              f"{names}")
        same = len({id(b) for b in given_buses}) != len(given_buses) if given_buses is not None else \
            len(set(names)) != len(names)
        if same:
            raise ConfigError(f"every bus index needs its own bus, got {names}: two devices on one bus are one bus "
                              f"index (CanJoint.bus / CanConfig.sensor_bus)")
        bitrate = float(options.get("bitrate", 1_000_000))
        max_age = float(options.get("max_age", 3.5 * config.period))
        plan = config.plan([Bus(n, bitrate) for n in names], allow_overload=bool(options.get("allow_overload", False)))
        for warning in plan.warnings:
            log.warning("bus plan: %s", warning)
        owned: list[can.BusABC] = []
        try:
            if given_buses is None:
                for ch in channels or []:
                    owned.append(_open_bus(options.get("interface", "socketcan"), ch, bitrate))
            buses = given_buses if given_buses is not None else owned
            for bus in buses:
                if receives_own_frames(bus):
                    raise ConfigError(f"bus {bus.channel_info} hands us our own frames back (receive_own_messages): "
                                      f"our SYNC would read as another master's; open it without")
            info = read_ati(buses[config.sensor_bus], config.sensor, config.sdo_timeout)
            log.info("%s", info.describe())
            drives = configure_drives(buses, config)
            master = CanMaster(config, clock, buses)
            master.exchange(wait=config.start_timeout)  # the first cycle: every drive answers after NMT start
            silent = [d.node for d in master.drives if d.seq < 0]
            if silent:
                raise BackendError(f"drive(s) {silent} sent no TPDO1/TPDO2 within {config.start_timeout:g} s of "
                                   f"NMT start and SYNC: not operational, or PDOs not mapped as configured?")
        except BaseException:
            for bus in owned:
                bus.shutdown()
            raise
        release = _Buses(owned)
        return (CanRobot(master, clock, max_age, release, drives, plan),
                CanForceSensor(master, info, clock, max_age, release))


def receives_own_frames(bus: can.BusABC) -> bool:
    """Whether ``bus`` gives us the frames we send (python-can's ``receive_own_messages``): the virtual
    bus keeps the flag, SocketCAN has it as a socket option. Any other interface, asked for it, shows
    it at the first exchange, where our own SYNC reads as another master's (a fault, saying why)."""
    if getattr(bus, "receive_own_messages", False) is True:
        return True
    sock = getattr(bus, "socket", None)
    if isinstance(sock, socket.socket) and sock.family == getattr(socket, "AF_CAN", None):
        return bool(sock.getsockopt(socket.SOL_CAN_RAW, socket.CAN_RAW_RECV_OWN_MSGS))
    return False


def _open_bus(interface: object, channel: str, bitrate: float) -> can.BusABC:
    try:
        return can.Bus(interface=str(interface), channel=channel, bitrate=int(bitrate))
    except (can.CanError, OSError, ValueError) as exc:
        raise BackendError(f"cannot open CAN interface {interface} channel {channel}: {exc} (is the interface "
                           f"up? `ip link show {channel}`; for development see deploy/vcan-setup.sh)") from exc
