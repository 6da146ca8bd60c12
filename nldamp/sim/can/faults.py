"""Fault injection into the simulated CAN devices of one bus: what a fault is (:class:`Fault`,
:data:`FAULT_KINDS`) and the faults in effect (:class:`FaultInjector`).

A fault is queued from any thread and takes effect at the devices' next processing step, in the
thread that serves the bus, as every other event of the devices does (docs/architecture.md,
fault table: what the master does about each) — or, scheduled at a device time, when the first
SYNC at or after that time arrives, before the devices answer it: in lockstep (device time moved
by SYNC) the same cycle of every run.
"""

from __future__ import annotations

import math
import queue
from collections.abc import Callable, Sequence
from dataclasses import dataclass

from nldamp.errors import ConfigError
from nldamp.hal.can.canopen301 import NmtCommand
from nldamp.hal.can.cia402 import EMCY_CONTINUOUS_OVERCURRENT
from nldamp.hal.can.frame import BUS_ERRORS, Frame
from nldamp.sim.can.ati import SimAtiSensor
from nldamp.sim.can.drive import SimDrive

#: fault kinds and their parameters (``count``: how many events it affects, None: until cleared)
FAULT_KINDS: dict[str, str] = {
    "emcy": "node, code=0x2310, fault=True (the drive enters fault), persist=False (a fault reset "
            "fails until clear('emcy', node)); sent at once",
    "heartbeat_stop": "node, count=None: the drive withholds its next `count` heartbeats (None: until cleared)",
    "drop_tpdo": "node, count=1, pdo=None (1, 2 or None for both): the TPDOs of the next `count` SYNCs are not sent",
    "late_tpdo": "node, count=1, pdo=None, delay=None: the TPDOs of the next `count` SYNCs are held and sent "
                 "`delay` [s] later on the devices' clock, or (delay None) just before the next SYNC's TPDOs",
    "late_rpdo": "node, count=1: the RPDOs to the drive in the next `count` cycles reach it just after the next "
                 "SYNC has latched (a period late): the one after overtakes it if that comes in time",
    "bad_dlc": "node, count=1, pdo=1, dlc=None (default: one byte short): the TPDO of the next `count` SYNCs "
               "is sent with a wrong DLC",
    "unknown_id": "count=1, can_id=0x1FF (TPDO1 of node 127), dlc=8: frames with an ID no device of the arm uses",
    "bus_error": "count=1, error='bus_off' | 'error_passive' | 'warning': python-can error frames "
                 "(SocketCAN error classes) sent on the bus",
    "reboot": "node: the drive resets by itself (boot-up, pre-operational, switch on disabled)",
    "ati_status": "count=None, bits=0x8010 (any error + power supply too high): status bits set in the next "
                  "`count` READ_SG answers",
    "ati_drop": "count=1: the next `count` READ_SG requests get no answer",
    "ati_bad_dlc": "count=1: the second READ_SG answer (SG1, SG3, SG5) of the next `count` requests is one byte short",
}
#: the parameters each kind takes besides node and count
_PARAMETERS = {"emcy": {"code", "fault", "persist"}, "drop_tpdo": {"pdo"}, "late_tpdo": {"pdo", "delay"},
               "bad_dlc": {"pdo", "dlc"}, "unknown_id": {"can_id", "dlc"}, "bus_error": {"error"},
               "ati_status": {"bits"}}
#: the kinds that act on one drive (they need its node)
DRIVE_FAULTS = frozenset({"emcy", "heartbeat_stop", "drop_tpdo", "late_tpdo", "late_rpdo", "bad_dlc", "reboot"})


@dataclass(frozen=True)
class Fault:
    """One fault to inject (:data:`FAULT_KINDS`), checked on its own; whether its node and sensor
    are on the bus is the :class:`FaultInjector`'s check."""

    kind: str
    node: int | None = None
    count: int | None = None
    code: int | None = None
    fault: bool = True
    persist: bool = False
    pdo: int | None = None
    delay: float | None = None
    dlc: int | None = None
    can_id: int | None = None
    bits: int | None = None
    error: str = "bus_off"

    def __post_init__(self) -> None:
        if self.kind not in FAULT_KINDS:
            raise ConfigError(f"unknown fault kind {self.kind!r}: choose one of {sorted(FAULT_KINDS)}")
        given = {k for k in ("code", "pdo", "delay", "dlc", "can_id", "bits") if getattr(self, k) is not None}
        given |= {k for k, default in (("fault", True), ("persist", False), ("error", "bus_off"))
                  if getattr(self, k) != default}
        allowed = _PARAMETERS.get(self.kind, set())
        if given - allowed:
            raise ConfigError(f"fault {self.kind!r} takes {sorted(allowed) or 'no parameters'} besides node and "
                              f"count, got {sorted(given - allowed)}")
        count = self.count
        if count is not None and self.kind in ("emcy", "reboot"):
            raise ConfigError(f"fault {self.kind!r} happens once: it takes no count")
        if count is not None and (isinstance(count, bool) or not isinstance(count, int) or count < 1):
            raise ConfigError(f"count must be an integer ≥ 1 or None, got {count!r}")
        if self.pdo is not None and self.pdo not in (1, 2):
            raise ConfigError(f"pdo must be 1 (TPDO1), 2 (TPDO2) or None (both), got {self.pdo!r}")
        if self.delay is not None and not (math.isfinite(self.delay) and self.delay >= 0):
            raise ConfigError(f"delay must be ≥ 0 s, got {self.delay!r}")
        if self.dlc is not None and not 0 <= self.dlc <= 8:
            raise ConfigError(f"dlc must be 0..8, got {self.dlc!r}")
        if self.error not in BUS_ERRORS:
            raise ConfigError(f"error must be one of {sorted(BUS_ERRORS)}, got {self.error!r}")

    @property
    def events(self) -> int:
        """How many events a counted fault affects (1 unless ``count`` says)."""
        return 1 if self.count is None else self.count

    @property
    def name(self) -> str:
        """How the devices' statistics list it."""
        return self.kind + (f" node {self.node}" if self.node is not None else "")


def parse_fault(text: str) -> Fault:
    """``KIND[:KEY=VALUE,...]`` → a :class:`Fault` (``emcy:node=2,code=0x2310``; values: true/false, integers,
    0x.., numbers, else text); ConfigError naming what is wrong."""
    kind, _, params = text.partition(":")
    values: dict[str, object] = {}
    for item in filter(None, params.split(",")):
        key, eq, value = item.partition("=")
        if not eq:
            raise ConfigError(f"fault parameters are KEY=VALUE, got {item!r}")
        values[key] = _value(value)
    try:
        return Fault(kind, **values)  # type: ignore[arg-type]
    except TypeError:
        raise ConfigError(f"fault {kind!r}: unknown parameter in {sorted(values)} (a Fault's fields: "
                          f"{sorted(Fault.__dataclass_fields__)})") from None


def _value(text: str) -> object:
    if text in ("true", "false"):
        return text == "true"
    for parse in (lambda s: int(s, 0), float):
        try:
            return parse(text)
        except ValueError:
            pass
    return text


@dataclass
class _Active:
    """A TPDO or heartbeat fault in effect."""

    kind: str
    node: int | None
    remaining: int | None
    pdo: int | None = None
    delay: float | None = None
    dlc: int | None = None
    last_seq: int = -1

    def hits(self, node: int, pdo: int, seq: int) -> bool:
        """Whether this fault affects TPDO ``pdo`` of ``node`` at SYNC ``seq`` (counts SYNCs)."""
        if self.node != node or (self.pdo is not None and self.pdo != pdo):
            return False
        if seq == self.last_seq:
            return True
        if self.remaining is not None and self.remaining <= 0:
            return False
        if self.remaining is not None:
            self.remaining -= 1
        self.last_seq = seq
        return True

    @property
    def spent(self) -> bool:
        return self.remaining is not None and self.remaining <= 0


class FaultInjector:
    """The faults of one bus's devices: queued by :meth:`inject` and :meth:`clear` from any
    thread, applied by :meth:`apply_queued` in the devices' thread; the TPDO and heartbeat faults in
    effect filter what the drives send (:meth:`tpdo`, :meth:`heartbeat_allowed`), and late TPDOs
    wait here until they are due.

    ``send`` a frame and ``send_error`` a bus error frame on the bus, ``now``: the devices' clock,
    ``applied``: where each fault's name goes once it took effect.
    """

    def __init__(self, drives: Sequence[SimDrive], sensor: SimAtiSensor | None, send: Callable[[Frame], None],
                 send_error: Callable[[str], None], now: Callable[[], float], applied: list[str]) -> None:
        self.drives = list(drives)
        self.sensor = sensor
        self._send, self._send_error, self._now, self._applied = send, send_error, now, applied
        self._commands: queue.SimpleQueue[tuple[str, Callable[[], None]]] = queue.SimpleQueue()
        self._scheduled: list[tuple[float, str, Callable[[], None]]] = []  #: (device time, name, action)
        self.active: list[_Active] = []
        self.late: list[tuple[float | None, Frame]] = []  #: (when due, or None: before the next TPDOs; frame)
        self.late_rpdos: list[tuple[int, Frame]] = []  #: (node, RPDO) held until the next SYNC has latched

    # ---------------------------------------------------------------- queued from any thread

    def inject(self, fault: Fault, at: float | None = None) -> None:
        """Queue ``fault`` (``at``: scheduled at that device time [s], :meth:`schedule`); ConfigError if its
        node is not a drive on this bus, or it needs a sensor this bus does not have."""
        nodes = [d.node for d in self.drives]
        if fault.kind in DRIVE_FAULTS:
            if fault.node is None or fault.node not in nodes:
                raise ConfigError(f"fault {fault.kind!r} needs node= one of the drives on this bus {nodes}")
        elif fault.node is not None:
            raise ConfigError(f"fault {fault.kind!r} takes no node")
        elif fault.kind.startswith("ati_") and self.sensor is None:
            raise ConfigError(f"fault {fault.kind!r} needs a sensor on this bus")
        if at is None:
            self._commands.put((fault.name, lambda: self._apply(fault)))
        else:
            self.schedule(at, fault.name, lambda: self._apply(fault))

    def schedule(self, at: float, name: str, action: Callable[[], None]) -> None:
        """Run ``action`` in the devices' thread when the first SYNC at or after device time ``at`` [s]
        arrives, before the devices answer it (a fault at a given cycle; can-sim's ``--inject``); on a bus
        without drives, at the first processing step at or after it."""
        if not math.isfinite(at) or at < 0:
            raise ConfigError(f"a fault is scheduled at a device time ≥ 0 s, got {at!r}")
        self._commands.put((f"schedule {name} at {at:g} s", lambda: self._scheduled.append((at, name, action))))

    def clear(self, kind: str | None = None, node: int | None = None) -> None:
        """Queue the end of injected faults (all, or of one kind and/or node): TPDO and heartbeat
        faults stop, a persistent EMCY fault's cause goes away (a fault reset then clears it), the
        sensor's injected status bits, drops and bad DLCs end."""
        self._commands.put((f"clear {kind or 'all'}", lambda: self._clear(kind, node)))

    # ---------------------------------------------------------------- in the devices' thread

    def apply_queued(self) -> None:
        """Apply what was queued (on a bus without drives, which has no SYNC, the scheduled faults due too)."""
        while True:
            try:
                name, command = self._commands.get_nowait()
            except queue.Empty:
                break
            command()
            self._applied.append(name)
        if not self.drives:
            self._run_due()

    def release_due(self, now: float) -> None:
        """Send the late frames due at ``now``."""
        if self.late:
            due = [(t, f) for t, f in self.late if t is not None and now >= t]
            self.late = [(t, f) for t, f in self.late if t is None or now < t]
            for _, frame in due:
                self._send(frame)

    def at_sync(self) -> None:
        """A SYNC arrived: the scheduled faults due take effect, the spent ones are forgotten, the TPDOs
        held for it are sent."""
        self._run_due()
        self.active = [f for f in self.active if not f.spent]
        held = [f for t, f in self.late if t is None]
        self.late = [(t, f) for t, f in self.late if t is not None]
        for frame in held:
            self._send(frame)

    def _run_due(self) -> None:
        if self._scheduled:
            now = self._now()
            due = sorted((s for s in self._scheduled if s[0] <= now), key=lambda s: s[0])
            self._scheduled = [s for s in self._scheduled if s[0] > now]
            for _, name, action in due:
                action()
                self._applied.append(name)

    def next_due(self) -> float | None:
        """When the next late frame is due (clock time), or None."""
        due = [t for t, _ in self.late if t is not None]
        return min(due) if due else None

    def tpdo(self, node: int, number: int, frame: Frame, seq: int) -> Frame | None:
        """The TPDO to send now for ``frame`` of SYNC ``seq`` (None: dropped, or held as late)."""
        for f in self.active:
            if f.kind == "drop_tpdo" and f.hits(node, number, seq):
                return None
        for f in self.active:
            if f.kind == "bad_dlc" and f.hits(node, number, seq):
                dlc = f.dlc if f.dlc is not None else max(0, frame.dlc - 1)
                frame = Frame(frame.can_id, (frame.data + bytes(8))[:dlc])
        for f in self.active:
            if f.kind == "late_tpdo" and f.hits(node, number, seq):
                self.late.append((None if f.delay is None else self._now() + f.delay, frame))
                return None
        return frame

    def rpdo_late(self, node: int, frame: Frame, seq: int) -> bool:
        """Whether the RPDO ``frame`` to ``node`` in the cycle of SYNC ``seq`` is held as late (then it waits in
        :attr:`late_rpdos` for :meth:`take_late_rpdos` after the next SYNC's latch)."""
        for f in self.active:
            if f.kind == "late_rpdo" and f.hits(node, 1, seq):
                self.late_rpdos.append((node, frame))
                return True
        return False

    def take_late_rpdos(self) -> list[tuple[int, Frame]]:
        held, self.late_rpdos = self.late_rpdos, []
        return held

    def heartbeat_allowed(self, node: int) -> bool:
        for f in self.active:
            if f.kind == "heartbeat_stop" and f.node == node and (f.remaining is None or f.remaining > 0):
                if f.remaining is not None:
                    f.remaining -= 1
                return False
        return True

    def _drive(self, node: int | None) -> SimDrive:
        return next(d for d in self.drives if d.node == node)

    def _apply(self, f: Fault) -> None:
        n = f.events
        if f.kind == "emcy":
            code = EMCY_CONTINUOUS_OVERCURRENT if f.code is None else f.code
            if f.fault:
                self._drive(f.node).fault(code, persist=f.persist)
            else:
                self._drive(f.node).emcy(code)
        elif f.kind == "reboot":
            self._drive(f.node).on_nmt(NmtCommand.RESET_NODE)
        elif f.kind == "heartbeat_stop":
            self.active.append(_Active(f.kind, f.node, f.count))
        elif f.kind == "late_rpdo":
            self.active.append(_Active(f.kind, f.node, n))
        elif f.kind in ("drop_tpdo", "late_tpdo"):
            self.active.append(_Active(f.kind, f.node, n, pdo=f.pdo, delay=f.delay))
        elif f.kind == "bad_dlc":
            self.active.append(_Active(f.kind, f.node, n, pdo=1 if f.pdo is None else f.pdo, dlc=f.dlc))
        elif f.kind == "unknown_id":
            cid = 0x1FF if f.can_id is None else f.can_id
            for _ in range(n):
                self._send(Frame(cid, bytes(range(0xA0, 0xA0 + (8 if f.dlc is None else f.dlc)))))
        elif f.kind == "bus_error":
            for _ in range(n):
                self._send_error(f.error)
        elif self.sensor is not None:
            self._apply_to_sensor(f, self.sensor)

    @staticmethod
    def _apply_to_sensor(f: Fault, sensor: SimAtiSensor) -> None:
        if f.kind == "ati_status":
            sensor.status_bits = 0x8010 if f.bits is None else f.bits
            sensor.status_count = f.count
        elif f.kind == "ati_drop":
            sensor.drop_count += f.events
        elif f.kind == "ati_bad_dlc":
            sensor.bad_dlc_count += f.events

    def _clear(self, kind: str | None, node: int | None) -> None:
        self.active = [f for f in self.active if not ((kind is None or f.kind == kind)
                                                      and (node is None or f.node == node))]
        if kind in (None, "emcy"):
            for d in self.drives:
                if node in (None, d.node):
                    d.clear_persistent_fault()
        if self.sensor is not None and node is None:
            if kind in (None, "ati_status"):
                self.sensor.status_bits, self.sensor.status_count = 0, None
            if kind in (None, "ati_drop"):
                self.sensor.drop_count = 0
            if kind in (None, "ati_bad_dlc"):
                self.sensor.bad_dlc_count = 0
