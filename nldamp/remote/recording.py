"""Recordings of the loop's telemetry as MCAP files (the robotics log format; the ``mcap`` package).

One channel per robot and kind — ``/nldamp/<robot>/telemetry`` and ``/nldamp/<robot>/fault`` —
with JSON messages and a JSON Schema, the encoding Foxglove and the other MCAP readers take without
a plugin. A
telemetry message is :func:`nldamp.remote.telemetry.decode_telemetry`'s dict with arrays as
lists and NaN as null; a fault message is :meth:`nldamp.runtime.safety.Fault.to_dict`.

The writer does not chunk; it flushes after every fault, when a message comes ``flush_every``
seconds after the last flush, and on :meth:`Recorder.flush` (which ``nldamp monitor`` calls four
times a second, so silence loses nothing). A recorder that is killed leaves a file whose every
flushed message reads back (:func:`read_recording` stops at a torn last record); a recorder that is
closed writes the summary and footer too, and the CRC of everything before them.

:func:`read_recording` trusts nothing it reads: a record that is not where the file says, a message that is not
the JSON of its schema (a field missing or of the wrong type, arrays of the wrong length), a CRC that does not
match — each is a ConfigError saying where, never a partial or a silently shortened recording. Only a file that
ends inside its last record, and has no footer (a recorder killed mid-write), is read up to that record. It reads
a fault file of :class:`~nldamp.runtime.faultlog.FaultArchive` too, as a recording of the cycles before the fault.
"""

from __future__ import annotations

import json
import struct
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from nldamp.errors import ConfigError, NldampError
from nldamp.hal.zenoh.wire import key
from nldamp.runtime.faultlog import FAULT_FORMAT
from nldamp.runtime.record import JOINTS, PUBLISHED, TASK_AXES, FtStatus, LoopState, from_columns, jsonable

_NUMBER_OR_NULL = {"type": ["number", "null"]}
TELEMETRY_SCHEMA = {
    "title": "nldamp.Telemetry",
    "description": "one control cycle: times in s, forces in N and N m (task frame x, y, φ), angles in rad",
    "type": "object",
    "properties": {
        "robot": {"type": "string"}, "cycle": {"type": "integer"}, "t": {"type": "number"},
        "state": {"type": "string"}, "ft": {"type": "string"},
        "period_error": {"type": "number"}, "compute": {"type": "number"},
        **{name: {"type": "array", "items": _NUMBER_OR_NULL} for name, _ in PUBLISHED},
    },
}
FAULT_SCHEMA = {
    "title": "nldamp.Fault",
    "type": "object",
    "properties": {"robot": {"type": "string"}, "code": {"type": "string"}, "message": {"type": "string"},
                   "t": {"type": "number"}, "cycle": {"type": "integer"}, "joint": {"type": ["integer", "null"]},
                   "values": {"type": "object"}, "history_cycles": {"type": "integer"},
                   "history": {"type": ["object", "null"],
                               "description": "the cycles before the fault, as columns of the cycle record"}},
}


def _mcap() -> Any:
    try:
        import mcap.writer  # extra monitor
    except ImportError:
        raise NldampError("recordings need the mcap package: pip install 'nldamp[monitor]'") from None
    return mcap


class Recorder:
    """``Recorder(path)``; :meth:`telemetry` / :meth:`fault` per message; :meth:`close` at the end."""

    def __init__(self, path: str | Path, flush_every: float = 0.2) -> None:
        mcap = _mcap()
        self.path = Path(path)
        try:
            self._file: IO[bytes] = self.path.open("wb")
        except OSError as exc:
            raise ConfigError(f"cannot write the recording {str(path)!r}: {exc.strerror}") from exc
        self._writer = mcap.writer.Writer(self._file, use_chunking=False, enable_data_crcs=True,
                                          compression=mcap.writer.CompressionType.NONE)
        self._writer.start(profile="", library="nldamp")
        self._schemas = {kind: self._writer.register_schema(name=schema["title"], encoding="jsonschema",
                                                            data=json.dumps(schema).encode())
                         for kind, schema in (("telemetry", TELEMETRY_SCHEMA), ("fault", FAULT_SCHEMA))}
        self._channels: dict[tuple[str, str], int] = {}
        self.flush_every = flush_every
        self._flushed = time.monotonic()
        self.messages = 0
        self._closed = False

    def _put(self, kind: str, robot: str, msg: dict[str, Any], stamp: float | None) -> None:
        channel = self._channels.get((kind, robot))
        if channel is None:
            channel = self._channels[kind, robot] = self._writer.register_channel(
                topic=f"/nldamp/{robot}/{kind}", message_encoding="json", schema_id=self._schemas[kind])
        ns = time.time_ns() if stamp is None else int(stamp * 1e9)
        data = json.dumps(jsonable({"robot": robot, **msg}), allow_nan=False, default=str).encode()
        self._writer.add_message(channel_id=channel, log_time=ns, data=data, publish_time=ns, sequence=self.messages)
        self.messages += 1
        if kind == "fault" or time.monotonic() - self._flushed >= self.flush_every:
            self.flush()

    def flush(self) -> None:
        if not self._closed:
            self._file.flush()
            self._flushed = time.monotonic()

    def telemetry(self, robot: str, sample: dict[str, Any], stamp: float | None = None) -> None:
        """One decoded telemetry sample; ``stamp`` the receive time [s since the epoch], default now."""
        self._put("telemetry", robot, sample, stamp)

    def fault(self, robot: str, fault: dict[str, Any], stamp: float | None = None) -> None:
        self._put("fault", robot, fault, stamp)

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._writer.finish()
        self._file.close()


@dataclass
class RobotRecording:
    """One robot's recorded telemetry as arrays (rows in cycle order) and its faults."""

    t: np.ndarray
    cycle: np.ndarray
    state: list[str]
    arrays: dict[str, np.ndarray]  #: name → (samples, width), NaN where the cycle had nothing
    scalars: dict[str, np.ndarray]  #: period_error, compute [s] per sample
    faults: list[dict[str, Any]] = field(default_factory=list)


@dataclass
class Recording:
    robots: dict[str, RobotRecording]
    complete: bool  #: False: the recorder was killed (no footer), every flushed message read


_MAGIC = b"\x89MCAP0\r\n"
_LARGEST_RECORD = 64 << 20  #: bytes: a fault with a long history of a many-joint arm is a few MB
_STATES = {str(s) for s in LoopState}
_FT = {str(s) for s in FtStatus}


def _number(v: Any, null: bool = True) -> bool:
    return (v is None and null) or (isinstance(v, int | float) and not isinstance(v, bool))


def _telemetry_problem(m: Any, joints: int | None, axes: int | None = None) -> str | None:
    """What is wrong with one telemetry message (None: nothing), ``joints`` the width of q and ``axes`` that of
    the task fields (3 planar, 6 in SE(3)) seen before."""
    if not isinstance(m, dict):
        return "not a JSON object"
    missing = [k for k in ("cycle", "t", "state", "ft", "period_error", "compute", *(n for n, _ in PUBLISHED))
               if k not in m]
    if missing:
        return f"missing {', '.join(missing)}"
    if not isinstance(m["cycle"], int) or isinstance(m["cycle"], bool) or not _number(m["t"], null=False):
        return "cycle or t is not a number"
    if m["state"] not in _STATES or m["ft"] not in _FT:
        return f"state {m['state']!r} / ft {m['ft']!r} is not one the loop has"
    if not (_number(m["period_error"]) and _number(m["compute"])):
        return "period_error or compute is not a number"
    n = joints if joints is not None else len(m["q"]) if isinstance(m["q"], list) else -1
    f = m["f_meas"]
    a = axes if axes is not None else len(f) if isinstance(f, list) and len(f) in TASK_AXES else 3
    for name, size in PUBLISHED:
        v, want = m[name], n if size == JOINTS else a
        if not (isinstance(v, list) and len(v) == want and all(map(_number, v))):
            before = " (as many as the joints before)" if size == JOINTS else \
                " (as many as the task axes before)" if axes is not None else ""
            return f"{name} is not {want} numbers{before}"
    return None


def _fault_problem(m: Any) -> str | None:
    """What is wrong with one fault record (None: nothing); its history is checked by ``from_columns``."""
    if not isinstance(m, dict):
        return "not a JSON object"
    if not (isinstance(m.get("code"), str) and isinstance(m.get("message"), str) and _number(m.get("t"), False)):
        return "a fault needs code and message (strings) and t (a number)"
    if m.get("history") is not None:
        try:
            from_columns(m["history"])
        except ConfigError as exc:
            return str(exc)
    return None


def _robot_problem(robot: Any) -> str | None:
    try:
        key(robot if isinstance(robot, str) else "", "fault")
    except ConfigError as exc:
        return str(exc)
    return None


def _damaged(path: Path, where: str, what: object) -> ConfigError:
    return ConfigError(f"{str(path)!r} is damaged ({where}: {what})")


def _read_mcap(p: Path) -> tuple[list[tuple[str, str, bytes]], bool]:
    """The messages of an MCAP file — (robot, kind, JSON) — and whether it is complete; a torn tail is dropped,
    anything else wrong is a ConfigError."""
    _mcap()
    from mcap.exceptions import EndOfFile, McapError  # extra monitor
    from mcap.records import Channel, Footer, Message  # extra monitor
    from mcap.stream_reader import StreamReader  # extra monitor

    size = p.stat().st_size
    topics: dict[int, tuple[str, str]] = {}
    messages: list[tuple[str, str, bytes]] = []
    complete = False
    with p.open("rb") as f:
        # the CRC of the data section is checked at its end; a record longer than the file and the largest fault
        # record is damage, not a torn tail (nor an allocation of gigabytes)
        reader = StreamReader(f, skip_magic=False, validate_crcs=True, record_size_limit=size + _LARGEST_RECORD)
        try:
            for record in reader.records:
                if isinstance(record, Channel):
                    parts = record.topic.split("/")
                    if len(parts) != 4 or parts[:2] != ["", "nldamp"] or parts[3] not in ("telemetry", "fault"):
                        raise ValueError(f"channel {record.id} has topic {record.topic!r}, not /nldamp/<robot>/…")
                    key(parts[2], parts[3])  # a robot id as the publisher had it (it names a PNG too)
                    topics[record.id] = (parts[2], parts[3])
                elif isinstance(record, Message):
                    if record.channel_id not in topics:
                        raise ValueError(f"message {len(messages)} is on channel {record.channel_id}, never declared")
                    messages.append((*topics[record.channel_id], record.data))
                elif isinstance(record, Footer):
                    complete = True
        except EndOfFile:  # a torn last record: a killed recorder's, unless the file ends as a whole one does
            f.seek(max(0, size - len(_MAGIC)))
            if f.read() == _MAGIC:
                raise _damaged(p, "a record", "longer than what follows it, in a file that has its end") from None
        except (McapError, ValueError, IndexError, KeyError, OverflowError, struct.error) as exc:
            raise _damaged(p, "its MCAP records", f"{type(exc).__name__} {exc}".rstrip()) from None
    return messages, complete


def _read_fault_file(p: Path) -> Recording:
    """A fault file (:class:`~nldamp.runtime.faultlog.FaultArchive`) as a recording of the cycles before it."""
    try:
        d = json.loads(p.read_bytes())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise _damaged(p, "its JSON", exc) from None
    if not isinstance(d, dict) or d.get("format") != FAULT_FORMAT or d.get("version") != 1:
        raise _damaged(p, "its head", f"not a version 1 {FAULT_FORMAT} record")
    problem = _robot_problem(d.get("robot")) or _fault_problem(d)
    if problem is None and d.get("history") is None:
        problem = "no history"
    if problem is not None:
        raise _damaged(p, "the fault", problem)
    rows = from_columns(d["history"])
    fault = {k: v for k, v in d.items() if k not in ("format", "version", "history")}
    arrays = {name: rows[name].reshape(rows.shape[0], -1) for name, _ in PUBLISHED}
    robot = RobotRecording(rows["t"], rows["cycle"], rows["state"].tolist(), arrays,
                           {k: rows[k] for k in ("period_error", "compute")}, [fault])
    return Recording({d["robot"]: robot}, complete=True)


def read_recording(path: str | Path) -> Recording:
    """Read an MCAP file written by :class:`Recorder` (also one whose recorder was killed) or a fault file;
    ConfigError if it is anything else or damaged, saying where."""
    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"no recording at {str(path)!r}")
    with p.open("rb") as f:
        first = f.read(len(_MAGIC))
    if first.startswith(b"{"):
        return _read_fault_file(p)
    if first != _MAGIC:
        raise ConfigError(f"{str(path)!r} is not a readable MCAP recording (nor a fault file): it starts "
                          f"{first[:8]!r}")
    messages, complete = _read_mcap(p)
    rows: dict[str, list[dict[str, Any]]] = {}
    faults: dict[str, list[dict[str, Any]]] = {}
    for i, (robot, kind, data) in enumerate(messages):
        try:
            msg = json.loads(data)
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise _damaged(p, f"message {i} on /nldamp/{robot}/{kind}", exc) from None
        got = rows.setdefault(robot, []) if kind == "telemetry" else faults.setdefault(robot, [])
        joints, axes = (len(got[0]["q"]), len(got[0]["f_meas"])) if kind == "telemetry" and got else (None, None)
        problem = _telemetry_problem(msg, joints, axes) if kind == "telemetry" else _fault_problem(msg)
        if problem is not None:
            raise _damaged(p, f"message {i} on /nldamp/{robot}/{kind}", problem)
        got.append(msg)
    robots = {}
    for robot in sorted(set(rows) | set(faults)):
        got = rows.get(robot, [])  # in the order they arrived (a second run of the robot starts again at cycle 1)
        arrays = {name: np.array([[np.nan if v is None else v for v in m[name]] for m in got], dtype=float)
                  for name, _ in PUBLISHED} if got else {}
        scalars = {k: np.array([np.nan if m[k] is None else m[k] for m in got], dtype=float)
                   for k in ("period_error", "compute")}
        robots[robot] = RobotRecording(np.array([m["t"] for m in got], dtype=float),
                                       np.array([m["cycle"] for m in got], dtype=np.int64),
                                       [m["state"] for m in got], arrays, scalars, faults.get(robot, []))
    return Recording(robots, complete)
