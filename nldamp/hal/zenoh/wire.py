"""What goes over Zenoh between the controller and a simulator process: key expressions and
payload layouts, version 1. Everything else in nldamp that speaks Zenoh uses these.

Keys (``<robot>`` is the robot id, default ``arm``; one segment, no wildcards)::

    nldamp/v1/<robot>/sim/step     queryable of the simulator: a Step request → a State reply
                                   (real time: ENABLE, DISABLE and TARE only, applied at once)
    nldamp/v1/<robot>/sim/alive    the simulator's liveliness token (gone: the simulator is gone)
    nldamp/v1/<robot>/sim/state    real time: the simulator publishes a State at its rate
    nldamp/v1/<robot>/sim/torque   real time: the controller puts a Step (op STEP) per cycle
    nldamp/v1/<robot>/telemetry    the control loop's telemetry (:mod:`.telemetry`)
    nldamp/v1/<robot>/fault        the control loop's faults, JSON, each once (:mod:`.telemetry`)
    nldamp/v1/<robot>/cmd          commands to the control loop, JSON (:mod:`.commands`)

Payloads are little-endian ``struct`` layouts, no pickle. A payload starts with the layout's
magic byte and its version (:data:`VERSION` for telemetry, :data:`SIM_VERSION` for the Step and
State below); a payload of another version, length or magic is refused (ZenohError naming what was
expected), never guessed at.

Step request (``MAGIC_STEP``, version 2): u8 magic, u8 version, u8 op, u8 n (joints), u32 seq, u64
lease (the sending controller's id, random per connection; 0: none), f64 t [s] (advance the world to
t), f64 τ[n] [N m] (the torque written since the last request, NaN for "none": keep the held one),
with op one of :class:`Op` — ``STEP`` (set τ if given, advance to t, sample), ``ENABLE`` (τ is the
holding torque; brakes off; takes the arm's lease), ``DISABLE`` (brakes on; gives the lease back),
``TARE`` (zero the simulated sensor), ``PROBE`` (the state as it is: changes nothing, for a controller
to see who answers before it starts). Sequence numbers wrap after 2³² − 1 to 1 (:func:`next_seq`).

State reply (``MAGIC_STATE``, version 2): u8 magic, u8 version, u8 flags, u8 n, u32 seq (the
request's; in real time the torque command acting from the state's tick on, 0: none, the holding torque),
u64 joint sample sequence, f64 t [s], f64 q[n] [rad], f64 q̇[n] [rad/s], u64 sensor sequence, f64 F/T
in the sensor frame [6] (N, N m); flags bit 0: the F/T sample is valid (bit clear: lost, the six
values are NaN); bit 1: the simulator holds its safe torque (commands stopped) and takes none; bit 2:
a controller holds the arm's lease (from its ENABLE to its DISABLE, or until its commands stop).
An error reply is UTF-8 text starting with ``error:``.
"""

from __future__ import annotations

import enum
import math
import struct
from dataclasses import dataclass

import numpy as np
import zenoh

from nldamp.errors import BackendError, ConfigError

VERSION = 1  #: of the keys and of the telemetry layout
SIM_VERSION = 2  #: of the Step and State layouts (2: the Step carries the controller's lease id)
SEQ_MOD = 1 << 32  #: sequence numbers are u32
MAGIC_STEP = 0x53  # "S"
MAGIC_STATE = 0x51  # "Q"
MAX_JOINTS = 32
MAX_ROBOT_ID = 64  #: the longest robot id [characters]
_HEAD = struct.Struct("<BBBBIQd")
_STATE_HEAD = struct.Struct("<BBBBIQd")
_SENSOR_SEQ = struct.Struct("<Q")
FT_VALID = 1
HOLDING = 2
LEASED = 4


class ZenohError(BackendError):
    """A payload that is not what this version of the wire says (length, magic, version, values)."""


class Op(enum.IntEnum):
    STEP = 0
    ENABLE = 1
    DISABLE = 2
    TARE = 3
    PROBE = 4


def next_seq(seq: int) -> int:
    """The sequence number after ``seq``: 1 … 2³² − 1, then 1 again (0 is "none yet")."""
    return seq % (SEQ_MOD - 1) + 1


def seq_ahead(seq: int, last: int) -> int:
    """How far ``seq`` is ahead of ``last`` on the wrapping u32 counter (0: the same; near 2³²: behind)."""
    return (seq - last) % SEQ_MOD


def check_robot_id(robot: str) -> str:
    """``robot`` if it is a robot id: one plain key segment of at most :data:`MAX_ROBOT_ID` printable characters
    (it names the fault files too, whose names a file system caps at 255 bytes)."""
    if not robot or len(robot) > MAX_ROBOT_ID or not robot.isprintable() or any(c in robot for c in "/*$?#") \
            or robot.strip() != robot:
        shown = repr(robot) if len(robot) <= 40 else repr(robot[:37]) + "…"
        raise ConfigError(f"robot id must be one key segment of at most {MAX_ROBOT_ID} printable characters, "
                          f"without / * $ ? # or spaces at its ends, got {shown} ({len(robot)} characters)")
    return robot


def key(robot: str, leaf: str) -> str:
    """``nldamp/v1/<robot>/<leaf>``; the robot id is one plain key segment (:func:`check_robot_id`)."""
    return f"nldamp/v{VERSION}/{check_robot_id(robot)}/{leaf}"


def realtime_publisher(session: zenoh.Session, key_expr: str) -> zenoh.Publisher:
    """A publisher of a real-time stream (states, torques): sent at once, top priority, and dropped
    rather than queued — a late state or torque is worth nothing."""
    return session.declare_publisher(key_expr, express=True, congestion_control=zenoh.CongestionControl.DROP,
                                     priority=zenoh.Priority.REAL_TIME)


def step_key(robot: str) -> str:
    return key(robot, "sim/step")


def alive_key(robot: str) -> str:
    return key(robot, "sim/alive")


def state_key(robot: str) -> str:
    return key(robot, "sim/state")


def torque_key(robot: str) -> str:
    return key(robot, "sim/torque")


@dataclass(frozen=True)
class Step:
    op: Op
    seq: int
    t: float
    tau: np.ndarray  #: (n,) [N m]; NaN entries: no new torque
    lease: int = 0  #: the sending controller's id (0: none)

    def encode(self) -> bytes:
        n = int(self.tau.shape[0])
        return (_HEAD.pack(MAGIC_STEP, SIM_VERSION, int(self.op), n, self.seq, self.lease, self.t)
                + self.tau.astype("<f8").tobytes())


def _check_head(name: str, data: bytes, magic: int, size: int) -> None:
    if len(data) < size:
        raise ZenohError(f"{name}: {len(data)} bytes, shorter than its {size}-byte header")
    if data[0] != magic:
        raise ZenohError(f"{name}: magic byte {data[0]:#04x}, expected {magic:#04x}")
    if data[1] != SIM_VERSION:
        raise ZenohError(f"{name}: wire version {data[1]}, this nldamp speaks version {SIM_VERSION}")


def decode_step(data: bytes) -> Step:
    _check_head("step request", data, MAGIC_STEP, _HEAD.size)
    _, _, op, n, seq, lease, t = _HEAD.unpack_from(data)
    if not 1 <= n <= MAX_JOINTS or len(data) != _HEAD.size + 8 * n:
        raise ZenohError(f"step request: {len(data)} bytes for {n} joints, expected {_HEAD.size + 8 * n}")
    try:
        kind = Op(op)
    except ValueError:
        raise ZenohError(f"step request: unknown op {op}, expected one of {[o.value for o in Op]}") from None
    if not math.isfinite(t):
        raise ZenohError(f"step request: time must be finite, got {t}")
    tau = np.frombuffer(data, dtype="<f8", count=n, offset=_HEAD.size).astype(float)
    if np.any(np.isinf(tau)):
        raise ZenohError(f"step request: torque must be finite or NaN (none), got {tau.tolist()}")
    return Step(kind, seq, t, tau, lease)


@dataclass(frozen=True)
class State:
    seq: int
    joint_seq: int
    t: float
    q: np.ndarray
    qd: np.ndarray
    sensor_seq: int
    wrench: np.ndarray | None  #: (6,) in the sensor frame, None if the sample was lost
    holding: bool = False  #: real time: the simulator holds its safe torque
    leased: bool = False  #: a controller holds the arm's lease

    def encode(self) -> bytes:
        n = int(self.q.shape[0])
        flags = ((FT_VALID if self.wrench is not None else 0) | (HOLDING if self.holding else 0)
                 | (LEASED if self.leased else 0))
        w = np.full(6, np.nan) if self.wrench is None else self.wrench
        return (_STATE_HEAD.pack(MAGIC_STATE, SIM_VERSION, flags, n, self.seq, self.joint_seq, self.t)
                + np.concatenate([self.q, self.qd]).astype("<f8").tobytes()
                + _SENSOR_SEQ.pack(self.sensor_seq) + np.asarray(w, dtype="<f8").tobytes())


def decode_state(data: bytes) -> State:
    if data[:6] == b"error:":
        raise ZenohError(f"the simulator refused the request: {data[6:].decode(errors='replace').strip()}")
    _check_head("state reply", data, MAGIC_STATE, _STATE_HEAD.size)
    _, _, flags, n, seq, joint_seq, t = _STATE_HEAD.unpack_from(data)
    size = _STATE_HEAD.size + 16 * n + 8 + 48
    if not 1 <= n <= MAX_JOINTS or len(data) != size:
        raise ZenohError(f"state reply: {len(data)} bytes for {n} joints, expected {size}")
    (sensor_seq,) = _SENSOR_SEQ.unpack_from(data, _STATE_HEAD.size + 16 * n)
    # one copy of every f8 after the header (the sensor sequence among them, read above and skipped): this runs in
    # the state callback, on the path from the simulator's tick to the loop's wake-up
    v = np.frombuffer(data, dtype="<f8", count=2 * n + 7, offset=_STATE_HEAD.size).astype(float)
    return State(seq, joint_seq, t, v[:n], v[n:2 * n], sensor_seq, v[2 * n + 1:] if flags & FT_VALID else None,
                 bool(flags & HOLDING), bool(flags & LEASED))
