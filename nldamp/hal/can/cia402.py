"""The CiA 402 drive profile, both sides: its objects, the cyclic synchronous torque (CST) process
data, and the power state machine as ONE transition table that the master and the simulated drive
both read (docs/can.md: the objects and the state machine).

* Objects: the indices the product reads or writes, :data:`MODE_CST`, the device type.
* Process data, with the PDO mapping the set-up configures and the simulated drives ship with
  (:data:`CST_PDOS`): RPDO1 (0x200 + node) controlword + target torque, TPDO1 (0x180 + node)
  statusword + torque actual, TPDO2 (0x280 + node) position actual + velocity actual.
* The state machine: :data:`TRANSITIONS` lists every commanded transition (CiA 402 numbering).
  The drive side looks a controlword up in it (:func:`next_drive_state`); the master walks it
  toward a target (:func:`next_controlword`), over the mandatory transitions only, so it works
  with a drive that lacks the optional ones (3+4, 16). The transitions a drive makes by itself
  (0, 1 at power-up; 13, 14 on a fault; the end of a quick stop ramp) are the drive's own.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import Enum, IntEnum

from nldamp.errors import ConfigError, FrameError
from nldamp.hal.can.canopen301 import (
    OD_RPDO1_COMM,
    OD_TPDO1_COMM,
    OD_TPDO2_COMM,
    RPDO1_BASE,
    TPDO1_BASE,
    TPDO2_BASE,
    PdoEntry,
    check_node,
    mapping_dlc,
    node_of,
)
from nldamp.hal.can.frame import (
    INT16_MAX,
    INT16_MIN,
    INT32_MAX,
    INT32_MIN,
    U16_MAX,
    Frame,
    check_int,
    expect_dlc,
)

# ============================================================================================
# objects

OD_ABORT_CONNECTION_OPTION = 0x6007  #: the drive's reaction to a lost master heartbeat
OD_ERROR_CODE = 0x603F
OD_CONTROLWORD = 0x6040
OD_STATUSWORD = 0x6041
OD_QUICK_STOP_OPTION = 0x605A
OD_MODES_OF_OPERATION = 0x6060
OD_MODES_DISPLAY = 0x6061
OD_POSITION_ACTUAL = 0x6064
OD_VELOCITY_ACTUAL = 0x606C
OD_TARGET_TORQUE = 0x6071
OD_RATED_TORQUE = 0x6076  #: motor rated torque [mN m]; 1000 ‰ of target/actual torque
OD_TORQUE_ACTUAL = 0x6077
OD_TORQUE_OFFSET = 0x60B2
OD_INTERPOLATION_PERIOD = 0x60C2
OD_SUPPORTED_MODES = 0x6502

DEVICE_PROFILE = 402  #: the low 16 bits of the device type 0x1000
DEVICE_TYPE_SERVO = 0x02 << 16 | DEVICE_PROFILE  #: 0x1000 of a servo drive (additional information 0x02)
MODE_CST = 10  #: 0x6060 value of cyclic synchronous torque mode
#: 0x6502 bit of a mode m (1..10) is m − 1: cyclic synchronous torque is bit 9
SUPPORTED_MODES_CST = 1 << (MODE_CST - 1)
EMCY_CONTINUOUS_OVERCURRENT = 0x2310


def interpolation_period(period: float) -> tuple[int, int]:
    """0x60C2 (value U8, index INT8) for ``period`` [s]: period = value · 10^index, the largest
    index that represents it exactly (1 ms → (1, −3), 500 µs → (5, −4))."""
    for exponent in range(0, -7, -1):
        value = period / 10.0**exponent
        if 1 <= round(value) <= 255 and abs(value - round(value)) < 1e-6 * max(1.0, value):
            return round(value), exponent
    raise ConfigError(f"period {period!r} s is not a whole number of µs up to 255 s: cannot be written as "
                      f"0x60C2 value · 10^index")


# ============================================================================================
# CST process data

#: RPDO1 (master → drive): controlword U16, target torque INT16 [‰ of rated torque] — 4 bytes
RPDO1_MAPPING: tuple[PdoEntry, ...] = ((OD_CONTROLWORD, 0, 16), (OD_TARGET_TORQUE, 0, 16))
#: TPDO1 (drive → master, sampled at SYNC): statusword U16, torque actual INT16 [‰] — 4 bytes
TPDO1_MAPPING: tuple[PdoEntry, ...] = ((OD_STATUSWORD, 0, 16), (OD_TORQUE_ACTUAL, 0, 16))
#: TPDO2 (drive → master, sampled at SYNC): position actual INT32 [counts], velocity actual INT32
#: [counts/s] — 8 bytes
TPDO2_MAPPING: tuple[PdoEntry, ...] = ((OD_POSITION_ACTUAL, 0, 32), (OD_VELOCITY_ACTUAL, 0, 32))
#: the product's PDOs: (communication parameter, COB-ID base, mapping); the set-up writes them,
#: the simulated drives ship with them (mapping parameter at communication parameter + 0x200)
CST_PDOS: tuple[tuple[int, int, tuple[PdoEntry, ...]], ...] = (
    (OD_RPDO1_COMM, RPDO1_BASE, RPDO1_MAPPING),
    (OD_TPDO1_COMM, TPDO1_BASE, TPDO1_MAPPING),
    (OD_TPDO2_COMM, TPDO2_BASE, TPDO2_MAPPING),
)

RPDO1_DLC = mapping_dlc(RPDO1_MAPPING)
TPDO1_DLC = mapping_dlc(TPDO1_MAPPING)
TPDO2_DLC = mapping_dlc(TPDO2_MAPPING)
_RPDO1 = struct.Struct("<Hh")
_TPDO1 = struct.Struct("<Hh")
_TPDO2 = struct.Struct("<ii")


@dataclass(frozen=True, slots=True)
class Rpdo1:
    """Master → drive: controlword (0x6040) and target torque (0x6071) [‰ of rated torque]."""

    node: int
    controlword: int
    target_torque: int


@dataclass(frozen=True, slots=True)
class Tpdo1:
    """Drive → master: statusword (0x6041) and torque actual (0x6077) [‰ of rated torque]."""

    node: int
    statusword: int
    torque_actual: int


@dataclass(frozen=True, slots=True)
class Tpdo2:
    """Drive → master: position actual (0x6064) [counts], velocity actual (0x606C) [counts/s]."""

    node: int
    position: int
    velocity: int


def encode_rpdo1(node: int, controlword: int, target_torque: int) -> Frame:
    return Frame(RPDO1_BASE + check_node(node),
                 _RPDO1.pack(check_int("controlword", controlword, 0, U16_MAX),
                             check_int("target torque [‰]", target_torque, INT16_MIN, INT16_MAX)))


def decode_rpdo1(frame: Frame) -> Rpdo1:
    node = node_of("RPDO1", frame, RPDO1_BASE)
    expect_dlc("RPDO1", frame, (RPDO1_DLC,))
    return Rpdo1(node, *_RPDO1.unpack(frame.data))


def encode_tpdo1(node: int, statusword: int, torque_actual: int) -> Frame:
    return Frame(TPDO1_BASE + check_node(node),
                 _TPDO1.pack(check_int("statusword", statusword, 0, U16_MAX),
                             check_int("torque actual [‰]", torque_actual, INT16_MIN, INT16_MAX)))


def decode_tpdo1(frame: Frame) -> Tpdo1:
    node = node_of("TPDO1", frame, TPDO1_BASE)
    expect_dlc("TPDO1", frame, (TPDO1_DLC,))
    return Tpdo1(node, *_TPDO1.unpack(frame.data))


def encode_tpdo2(node: int, position: int, velocity: int) -> Frame:
    return Frame(TPDO2_BASE + check_node(node),
                 _TPDO2.pack(check_int("position actual [counts]", position, INT32_MIN, INT32_MAX),
                             check_int("velocity actual [counts/s]", velocity, INT32_MIN, INT32_MAX)))


def decode_tpdo2(frame: Frame) -> Tpdo2:
    node = node_of("TPDO2", frame, TPDO2_BASE)
    expect_dlc("TPDO2", frame, (TPDO2_DLC,))
    return Tpdo2(node, *_TPDO2.unpack(frame.data))


# ============================================================================================
# states and the statusword


class DriveState(Enum):
    """The CiA 402 power state machine, decoded from the statusword by :func:`drive_state`."""

    NOT_READY_TO_SWITCH_ON = "not ready to switch on"
    SWITCH_ON_DISABLED = "switch on disabled"
    READY_TO_SWITCH_ON = "ready to switch on"
    SWITCHED_ON = "switched on"
    OPERATION_ENABLED = "operation enabled"
    QUICK_STOP_ACTIVE = "quick stop active"
    FAULT_REACTION_ACTIVE = "fault reaction active"
    FAULT = "fault"


# (mask, value, state): the standard CiA 402 statusword patterns (docs/can.md); disjoint
_STATE_PATTERNS = (
    (0x4F, 0x00, DriveState.NOT_READY_TO_SWITCH_ON),
    (0x4F, 0x40, DriveState.SWITCH_ON_DISABLED),
    (0x6F, 0x21, DriveState.READY_TO_SWITCH_ON),
    (0x6F, 0x23, DriveState.SWITCHED_ON),
    (0x6F, 0x27, DriveState.OPERATION_ENABLED),
    (0x6F, 0x07, DriveState.QUICK_STOP_ACTIVE),
    (0x4F, 0x0F, DriveState.FAULT_REACTION_ACTIVE),
    (0x4F, 0x08, DriveState.FAULT),
)

#: a statusword per state (the pattern's value, other bits clear)
STATUSWORD_OF = {state: value for _, value, state in _STATE_PATTERNS}

SW_VOLTAGE_ENABLED = 1 << 4
SW_REMOTE = 1 << 9  #: controlled over the bus
SW_FOLLOWING = 1 << 12  #: CSx modes: the drive follows the target value

#: the states with the power stage supplied (statusword bit 4)
POWERED = frozenset({DriveState.READY_TO_SWITCH_ON, DriveState.SWITCHED_ON, DriveState.OPERATION_ENABLED,
                     DriveState.QUICK_STOP_ACTIVE, DriveState.FAULT_REACTION_ACTIVE})


def drive_state(statusword: int) -> DriveState:
    """The CiA 402 state a statusword reports; a pattern that is no state raises FrameError."""
    sw = check_int("statusword", statusword, 0, U16_MAX)
    for mask, value, state in _STATE_PATTERNS:
        if sw & mask == value:
            return state
    raise FrameError(f"statusword {sw:#06x} matches no CiA 402 state (bits 0-3, 5, 6 = "
                     f"{sw & 0x6F:#04x}); the drive reports an undefined state")


def statusword_of(state: DriveState, *, following: bool = False) -> int:
    """The statusword a drive in ``state`` reports: the CiA 402 pattern, voltage enabled (bit 4)
    while powered, remote (bit 9), and in CST bit 12 when it follows the target torque."""
    sw = STATUSWORD_OF[state] | SW_REMOTE
    if state in POWERED:
        sw |= SW_VOLTAGE_ENABLED
    if following:
        sw |= SW_FOLLOWING
    return sw


# ============================================================================================
# commands and the transition table


class Command(IntEnum):
    """The device control commands (controlword bits 7, 3, 2, 1, 0); the value is the controlword
    the master sends for one."""

    DISABLE_VOLTAGE = 0x00  #: 0xxx x0x: bit 1 clear
    QUICK_STOP = 0x02  #: 0xxx 01x
    SHUTDOWN = 0x06  #: 0xxx 110
    SWITCH_ON = 0x07  #: 0x0 0111; also "disable operation" (the same bits)
    ENABLE_OPERATION = 0x0F  #: 0x0 1111
    FAULT_RESET = 0x80  #: a rising edge of bit 7


def command_of(controlword: int, previous: int) -> Command | None:
    """The command a drive reads in ``controlword`` (``previous``: the controlword before it, for
    the rising edge of bit 7). None: bit 7 set without a rising edge, which commands nothing."""
    if controlword & 0x80:
        return None if previous & 0x80 else Command.FAULT_RESET
    if not controlword & 0x02:
        return Command.DISABLE_VOLTAGE
    if not controlword & 0x04:
        return Command.QUICK_STOP
    if not controlword & 0x01:
        return Command.SHUTDOWN
    if not controlword & 0x08:
        return Command.SWITCH_ON
    return Command.ENABLE_OPERATION


class Guard(Enum):
    """A condition of the drive's that a transition needs besides its command."""

    CAUSE_GONE = "the cause of the fault is gone"
    QUICK_STOP_RETURNS = "quick stop option 0x605A is 5..8 (stop, then stay in quick stop active)"


@dataclass(frozen=True, slots=True)
class Transition:
    """One commanded transition: ``command`` moves a drive from ``source`` to ``target``.

    number: CiA 402's; guard: what else it needs; optional: a drive may lack it (3+4, 16), so
    the master never relies on it."""

    number: str
    source: DriveState
    command: Command
    target: DriveState
    guard: Guard | None = None
    optional: bool = False


_S, _C = DriveState, Command
#: every commanded transition of the CiA 402 power state machine; a command not listed for a state
#: leaves the drive in it (and FAULT_REACTION_ACTIVE, NOT_READY_TO_SWITCH_ON ignore every command)
TRANSITIONS: tuple[Transition, ...] = (
    Transition("2", _S.SWITCH_ON_DISABLED, _C.SHUTDOWN, _S.READY_TO_SWITCH_ON),
    Transition("3", _S.READY_TO_SWITCH_ON, _C.SWITCH_ON, _S.SWITCHED_ON),
    Transition("3+4", _S.READY_TO_SWITCH_ON, _C.ENABLE_OPERATION, _S.OPERATION_ENABLED, optional=True),
    Transition("4", _S.SWITCHED_ON, _C.ENABLE_OPERATION, _S.OPERATION_ENABLED),
    Transition("5", _S.OPERATION_ENABLED, _C.SWITCH_ON, _S.SWITCHED_ON),  # disable operation
    Transition("6", _S.SWITCHED_ON, _C.SHUTDOWN, _S.READY_TO_SWITCH_ON),
    Transition("7", _S.READY_TO_SWITCH_ON, _C.DISABLE_VOLTAGE, _S.SWITCH_ON_DISABLED),
    Transition("7", _S.READY_TO_SWITCH_ON, _C.QUICK_STOP, _S.SWITCH_ON_DISABLED),
    Transition("8", _S.OPERATION_ENABLED, _C.SHUTDOWN, _S.READY_TO_SWITCH_ON),
    Transition("9", _S.OPERATION_ENABLED, _C.DISABLE_VOLTAGE, _S.SWITCH_ON_DISABLED),
    Transition("10", _S.SWITCHED_ON, _C.DISABLE_VOLTAGE, _S.SWITCH_ON_DISABLED),
    Transition("10", _S.SWITCHED_ON, _C.QUICK_STOP, _S.SWITCH_ON_DISABLED),
    Transition("11", _S.OPERATION_ENABLED, _C.QUICK_STOP, _S.QUICK_STOP_ACTIVE),
    Transition("12", _S.QUICK_STOP_ACTIVE, _C.DISABLE_VOLTAGE, _S.SWITCH_ON_DISABLED),
    Transition("15", _S.FAULT, _C.FAULT_RESET, _S.SWITCH_ON_DISABLED, Guard.CAUSE_GONE),
    Transition("16", _S.QUICK_STOP_ACTIVE, _C.ENABLE_OPERATION, _S.OPERATION_ENABLED, Guard.QUICK_STOP_RETURNS,
               optional=True),
)
_BY_COMMAND = {(t.source, t.command): t for t in TRANSITIONS}


def next_drive_state(state: DriveState, controlword: int, previous: int, *, quick_stop_option: int = 2,
                     fault_active: bool = False) -> DriveState:
    """The drive's side: the state a drive in ``state`` enters when it receives ``controlword``
    (``previous``: the controlword before it) — the transition of :data:`TRANSITIONS` for that
    state and command, if its guard holds (``quick_stop_option``: 0x605A; ``fault_active``: the
    cause of a fault persists); else the drive stays."""
    command = command_of(controlword, previous)
    t = None if command is None else _BY_COMMAND.get((state, command))
    if t is None:
        return state
    if t.guard is Guard.CAUSE_GONE and fault_active:
        return state
    if t.guard is Guard.QUICK_STOP_RETURNS and not 5 <= quick_stop_option <= 8:
        return state
    return t.target


def _first_steps(target: DriveState) -> dict[DriveState, Transition]:
    """Per state, the first transition of a shortest walk to ``target`` over the mandatory ones."""
    first: dict[DriveState, Transition] = {}
    frontier, reached = {target}, {target}
    while frontier:
        step = [t for t in TRANSITIONS if not t.optional and t.target in frontier and t.source not in reached]
        for t in step:
            first.setdefault(t.source, t)
        frontier = {t.source for t in step}
        reached |= frontier
    return first


_TO_ENABLED = _first_steps(DriveState.OPERATION_ENABLED)
#: the targets a master asks for: operation, quick stop, disabled
_TARGETS = (DriveState.OPERATION_ENABLED, DriveState.QUICK_STOP_ACTIVE, DriveState.SWITCH_ON_DISABLED)


def _hold(target: DriveState) -> Command:
    """The command that keeps a drive in ``target``: the one that brings it there."""
    return next(t.command for t in TRANSITIONS if t.target is target and not t.optional)


def next_controlword(state: DriveState, target: DriveState, previous: int = Command.DISABLE_VOLTAGE) -> int:
    """The master's side: the controlword that moves a drive in ``state`` one step toward ``target``,
    along :data:`TRANSITIONS`.

    * OPERATION_ENABLED: the first step of the shortest walk over the mandatory transitions —
      switch on disabled → Shutdown (0x06) → ready to switch on → Switch on (0x07) → switched on
      → Enable operation (0x0F) → operation enabled (held with 0x0F); quick stop active goes back
      through switch on disabled (Disable voltage). A fault is reset by a rising edge of bit 7:
      Fault reset (0x80) when ``previous`` (the controlword sent last) had bit 7 clear, else 0x00
      to re-arm the edge, so a persisting fault is retried every other cycle. In the states the
      drive leaves by itself (not ready to switch on, fault reaction active): Disable voltage, to
      wait. The caller owns the fault latch (docs/architecture.md, fault table): it asks for
      OPERATION_ENABLED from FAULT only on an explicit reset.
    * QUICK_STOP_ACTIVE, SWITCH_ON_DISABLED — a stop: the transition into the target if this state
      has one (Quick stop 0x02 from operation enabled, held while the drive ramps down, 0x605A
      deciding where it ends; Disable voltage 0x00 for transitions 7, 9, 10, 12), else Disable
      voltage. A stop never resets a fault.
    """
    if target not in _TARGETS:
        raise ConfigError(f"next_controlword target must be OPERATION_ENABLED, QUICK_STOP_ACTIVE or "
                          f"SWITCH_ON_DISABLED, got {target}")
    if state is target:
        return _hold(target)
    if target is DriveState.OPERATION_ENABLED:
        step = _TO_ENABLED.get(state)
        if step is None:
            return Command.DISABLE_VOLTAGE
        if step.command is Command.FAULT_RESET and previous & Command.FAULT_RESET:
            return Command.DISABLE_VOLTAGE  # bit 7 falls, to rise again next cycle
        return step.command
    into = next((t for t in TRANSITIONS if t.source is state and t.target is target and not t.optional
                 and t.command is not Command.FAULT_RESET), None)
    return Command.DISABLE_VOLTAGE if into is None else into.command
