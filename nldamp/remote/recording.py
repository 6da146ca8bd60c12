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
closed writes the summary and footer too.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

import numpy as np

from nldamp.errors import ConfigError, NldampError
from nldamp.runtime.record import PUBLISHED, jsonable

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
                   "values": {"type": "object"}},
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
        self._writer = mcap.writer.Writer(self._file, use_chunking=False,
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


def read_recording(path: str | Path) -> Recording:
    """Read an MCAP file written by :class:`Recorder`, also one whose recorder was killed."""
    mcap = _mcap()
    from mcap.exceptions import McapError  # extra monitor
    from mcap.records import Channel, Footer, Message  # extra monitor
    from mcap.stream_reader import StreamReader  # extra monitor

    p = Path(path)
    if not p.is_file():
        raise ConfigError(f"no recording at {str(path)!r}")
    topics: dict[int, tuple[str, str]] = {}
    rows: dict[str, list[dict[str, Any]]] = {}
    faults: dict[str, list[dict[str, Any]]] = {}
    complete = False
    with p.open("rb") as f:
        try:
            for record in StreamReader(f, skip_magic=False).records:
                if isinstance(record, Channel):
                    _, robot, kind = record.topic.split("/")[1:4]
                    topics[record.id] = (robot, kind)
                elif isinstance(record, Message) and record.channel_id in topics:
                    robot, kind = topics[record.channel_id]
                    msg = json.loads(record.data)
                    (rows if kind == "telemetry" else faults).setdefault(robot, []).append(msg)
                elif isinstance(record, Footer):
                    complete = True
        except (McapError, EOFError, ValueError, IndexError) as exc:  # a torn tail: keep what came before
            if not rows and not faults:
                raise ConfigError(f"{str(path)!r} is not a readable MCAP recording: {type(exc).__name__} "
                                  f"{exc}".rstrip()) from exc
    del mcap
    robots = {}
    for robot in sorted(set(rows) | set(faults)):
        got = rows.get(robot, [])  # in the order they arrived (a second run of the robot starts again at cycle 1)
        arrays = {name: np.array([[np.nan if v is None else v for v in m[name]] for m in got], dtype=float)
                  for name, _ in PUBLISHED} if got else {}
        scalars = {k: np.array([np.nan if m[k] is None else m[k] for m in got], dtype=float)
                   for k in ("period_error", "compute")}
        robots[robot] = RobotRecording(np.array([m["t"] for m in got]), np.array([m["cycle"] for m in got]),
                                       [m["state"] for m in got], arrays, scalars, faults.get(robot, []))
    return Recording(robots, complete)
