"""Structured logs to the systemd journal, over its native protocol (no library needed).

``JournalHandler`` sends each record as one datagram to ``/run/systemd/journal/socket``: ``KEY=value``
lines, or for a value with a newline ``KEY\\n`` + its length (u64 little-endian) + the bytes + ``\\n``
(systemd's "native journal protocol"); a record too big for a datagram goes as a sealed memfd passed over the
socket, as ``sd_journal_send`` does. Fields: MESSAGE, PRIORITY (syslog level), SYSLOG_IDENTIFIER, LOGGER,
CODE_FILE/CODE_LINE/CODE_FUNC, and what nldamp's faults carry — NLDAMP_FAULT_CODE, NLDAMP_FAULT_T [s],
NLDAMP_FAULT_CYCLE, NLDAMP_JOINT, NLDAMP_VALUES (JSON) and NLDAMP_HISTORY, the last cycles of the ring buffer (JSON
columns, :func:`nldamp.runtime.record.to_columns`) — so ``journalctl -u nldamp NLDAMP_FAULT_CODE=force_limit``
finds them and ``-o json`` gives the whole record. ``nldamp run`` installs it when systemd says its output goes
to the journal (``$JOURNAL_STREAM``).
"""

from __future__ import annotations

import array
import errno
import fcntl
import functools
import json
import logging
import os
import socket
import struct

from nldamp.runtime.faultlog import Worker
from nldamp.runtime.record import jsonable
from nldamp.runtime.safety import Fault

JOURNAL_SOCKET = "/run/systemd/journal/socket"
_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}
#: record attributes (``extra=``) that become journal fields
EXTRA_FIELDS = {"fault_code": "NLDAMP_FAULT_CODE", "fault_t": "NLDAMP_FAULT_T", "fault_cycle": "NLDAMP_FAULT_CYCLE",
                "joint": "NLDAMP_JOINT", "values": "NLDAMP_VALUES"}
_SEALS = fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW | fcntl.F_SEAL_WRITE | fcntl.F_SEAL_SEAL  # what journald asks


def encode_fields(fields: dict[str, object]) -> bytes:
    out = bytearray()
    for key, value in fields.items():
        data = (value if isinstance(value, str) else json.dumps(jsonable(value), default=str)).encode()
        if b"\n" in data:
            out += key.encode() + b"\n" + struct.pack("<Q", len(data)) + data + b"\n"
        else:
            out += key.encode() + b"=" + data + b"\n"
    return bytes(out)


class JournalHandler(logging.Handler):
    """:meth:`emit` formats the message and queues the record; the handler's own thread encodes and sends it (a
    fault's history takes milliseconds to encode, which the control thread has not got), waiting up to
    ``timeout`` [s] for a busy journal. ``dropped``: records lost to a full queue or a journal that did not take
    them in time."""

    def __init__(self, address: str = JOURNAL_SOCKET, identifier: str = "nldamp", timeout: float = 1.0) -> None:
        super().__init__()
        self.address, self.identifier = address, identifier
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC)
        self._sock.settimeout(timeout)
        self._worker = Worker("nldamp-journal", size=1024)
        self._lost = 0

    @property
    def dropped(self) -> int:
        return self._worker.dropped + self._lost

    def emit(self, record: logging.LogRecord) -> None:
        try:
            fields: dict[str, object] = {
                "MESSAGE": self.format(record),
                "PRIORITY": str(_PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)),
                "SYSLOG_IDENTIFIER": self.identifier, "LOGGER": record.name, "CODE_FILE": record.pathname,
                "CODE_LINE": str(record.lineno), "CODE_FUNC": record.funcName, "SYSLOG_PID": str(os.getpid())}
            self._worker.submit(functools.partial(self._send, record, fields))
        except Exception:
            self.handleError(record)

    def _send(self, record: logging.LogRecord, fields: dict[str, object]) -> None:
        """In the handler's thread: the extra fields encoded, the whole sent."""
        try:
            for attr, key in EXTRA_FIELDS.items():
                value = getattr(record, attr, None)
                if value is not None:
                    fields[key] = value if isinstance(value, str) else json.dumps(jsonable(value), default=str)
            fault = getattr(record, "fault", None)
            if isinstance(fault, Fault) and fault.history is not None:
                fields["NLDAMP_HISTORY"] = fault.history_json
            data = encode_fields(fields)
            try:
                self._sock.sendto(data, self.address)
            except OSError as exc:
                if exc.errno not in (errno.EMSGSIZE, errno.ENOBUFS):
                    raise
                self._send_memfd(data)
        except TimeoutError:
            self._lost += 1
        except Exception:
            self.handleError(record)

    def _send_memfd(self, data: bytes) -> None:
        """A record bigger than a datagram: written to a memfd, sealed, and its descriptor sent instead."""
        fd = os.memfd_create("nldamp-journal", os.MFD_CLOEXEC | os.MFD_ALLOW_SEALING)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view):]
            fcntl.fcntl(fd, fcntl.F_ADD_SEALS, _SEALS)
            self._sock.sendmsg([], [(socket.SOL_SOCKET, socket.SCM_RIGHTS, array.array("i", [fd]))], 0,
                               self.address)
        finally:
            os.close(fd)

    def flush(self) -> None:
        """Wait (up to 5 s) until every record emitted so far is sent: logging.shutdown() calls it at exit."""
        self._worker.drain(5.0)

    def close(self) -> None:
        self._worker.close(5.0)
        self._sock.close()
        super().close()
