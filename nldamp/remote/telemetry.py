"""Telemetry of the control loop over Zenoh: one sample every ``decimation`` cycles, never blocking.

``TelemetryPublisher`` is a :class:`~nldamp.runtime.loop.ControlLoop` observer. It packs the
cycle's ring-buffer row into the layout below and puts it on ``nldamp/v1/<robot>/telemetry`` with
congestion control *drop*: a slow or stuck subscriber loses samples, the cycle never waits. Given
the loop's fault list, it also puts each new fault — every one, whatever the decimation — on
``nldamp/v1/<robot>/fault``: its whole record as JSON (:attr:`~nldamp.runtime.safety.Fault.record_json`, with
the last cycles of the ring buffer), encoded and sent by a thread of its own
(:class:`~nldamp.runtime.faultlog.FaultFollower`). A queryable on the same key answers with the latched fault —
the one the loop is stopping or stopped for — so a monitor that connects later sees it too (none while running).

Layout (version 1, little-endian): u8 magic 0x54, u8 version, u8 n (joints), u8 state code,
u8 F/T status code, u8 m (task axes: 3 planar, 6 in SE(3); 0, as senders before SE(3) left the byte, is 3),
2 pad bytes, u64 cycle, f64 t [s], f64 period error [s], f64 compute [s], then
f64 arrays q[n], q̇[n], F_s raw[m], F_s filtered[m], F_r[m], ρ[m], p_r[m], τ[n]. NaN where the cycle
had nothing (as in the ring buffer). :func:`decode_telemetry` reads it back.
"""

from __future__ import annotations

import struct
from typing import Any

import numpy as np
import zenoh

from nldamp._validate import whole
from nldamp.hal.zenoh.wire import VERSION, ZenohError, key
from nldamp.runtime.faultlog import FaultFollower
from nldamp.runtime.record import JOINTS, PUBLISHED, TASK_AXES, FtStatus, LoopState
from nldamp.runtime.safety import Fault

MAGIC = 0x54  # "T"
_HEAD = struct.Struct("<BBBBBB2xQddd")
STATES = tuple(LoopState)  #: the wire's state byte is the index in these
FT_STATUS = tuple(FtStatus)
_LATCHED = (LoopState.STOPPING, LoopState.STOPPED)  #: the states in which the loop's last fault holds it


def telemetry_key(robot: str) -> str:
    return key(robot, "telemetry")


def fault_key(robot: str) -> str:
    return key(robot, "fault")


def encode_telemetry(row: np.void) -> bytes:
    n, m = int(row["q"].shape[0]), int(row["f_meas"].shape[0])
    head = _HEAD.pack(MAGIC, VERSION, n, STATES.index(str(row["state"])), FT_STATUS.index(str(row["ft"])), m,
                      int(row["cycle"]), float(row["t"]), float(row["period_error"]), float(row["compute"]))
    return head + np.concatenate([np.asarray(row[name], dtype="<f8").ravel() for name, _ in PUBLISHED]).tobytes()


def decode_telemetry(data: bytes) -> dict[str, Any]:
    if len(data) < _HEAD.size or data[0] != MAGIC or data[1] != VERSION:
        raise ZenohError(f"not a version {VERSION} telemetry sample ({len(data)} bytes, starts {data[:2].hex()})")
    _, _, n, state, ft, m, cycle, t, period_error, compute = _HEAD.unpack_from(data)
    m = m or 3
    sizes = [n if size == JOINTS else m for _, size in PUBLISHED]
    if m not in TASK_AXES or len(data) != _HEAD.size + 8 * sum(sizes) or state >= len(STATES) \
            or ft >= len(FT_STATUS):
        raise ZenohError(f"telemetry sample of {len(data)} bytes does not fit {n} joints and {m} task axes")
    values = np.frombuffer(data, dtype="<f8", offset=_HEAD.size)
    out: dict[str, Any] = {"cycle": cycle, "t": t, "period_error": period_error, "compute": compute,
                           "state": str(STATES[state]), "ft": str(FT_STATUS[ft])}
    i = 0
    for (name, _), size in zip(PUBLISHED, sizes, strict=True):
        out[name] = values[i:i + size].copy()
        i += size
    return out


class TelemetryPublisher:
    """Observer: ``loop.observer = TelemetryPublisher(session, "arm", decimation=10,
    faults=loop.report.faults)``."""

    def __init__(self, session: zenoh.Session, robot: str = "arm", decimation: int = 1,
                 faults: list[Fault] | None = None) -> None:
        self.decimation = whole("decimation", decimation, 1)
        self.published = 0
        self._n = 0
        self._latched: Fault | None = None  #: read by the queryable's thread: one reference, swapped whole
        self._pub = session.declare_publisher(telemetry_key(robot), congestion_control=zenoh.CongestionControl.DROP,
                                              express=True)
        self._fault_key = fault_key(robot)
        self._fault_pub = session.declare_publisher(self._fault_key)
        self._follower = None if faults is None else FaultFollower(faults, self._put_fault, "nldamp-fault-pub")
        self._queryable = None if faults is None else session.declare_queryable(self._fault_key, self._on_query)

    def _put_fault(self, fault: Fault) -> None:  # the follower's thread
        self._fault_pub.put(fault.record_json)

    def _on_query(self, query: zenoh.Query) -> None:  # a Zenoh thread: a monitor asking what holds the arm
        latched = self._latched
        if latched is not None:  # on its own key, not the query's (a monitor of every robot asks for …/*/fault)
            query.reply(self._fault_key, latched.record_json)

    def __call__(self, row: np.void) -> None:
        self._n += 1
        if self._follower is not None:
            self._follower()
            self._latched = self._follower.latest if str(row["state"]) in _LATCHED else None
        if self._n % self.decimation:
            return
        self._pub.put(encode_telemetry(row))
        self.published += 1

    def close(self) -> None:
        if self._follower is not None:
            self._follower.close()  # one raised after the last cycle (the loop aborting) too
        if self._queryable is not None:
            self._queryable.undeclare()  # type: ignore[no-untyped-call]
        self._fault_pub.undeclare()  # type: ignore[no-untyped-call]
        self._pub.undeclare()  # type: ignore[no-untyped-call]
