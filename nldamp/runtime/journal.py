"""Structured logs to the systemd journal, over its native protocol (no library needed).

``JournalHandler`` sends each record as one datagram to ``/run/systemd/journal/socket``: ``KEY=value``
lines, or for a value with a newline ``KEY\\n`` + its length (u64 little-endian) + the bytes + ``\\n``
(systemd's "native journal protocol"). Fields: MESSAGE, PRIORITY (syslog level), SYSLOG_IDENTIFIER,
LOGGER, CODE_FILE/CODE_LINE/CODE_FUNC, and what nldamp's faults carry — NLDAMP_FAULT_CODE,
NLDAMP_JOINT, NLDAMP_VALUES (JSON) — so ``journalctl -u nldamp NLDAMP_FAULT_CODE=force_limit``
finds them. ``nldamp run`` installs it when systemd says its output goes to the journal
(``$JOURNAL_STREAM``).
"""

from __future__ import annotations

import json
import logging
import os
import socket
import struct

from nldamp.runtime.record import jsonable

JOURNAL_SOCKET = "/run/systemd/journal/socket"
_PRIORITY = {logging.CRITICAL: 2, logging.ERROR: 3, logging.WARNING: 4, logging.INFO: 6, logging.DEBUG: 7}
#: record attributes (``extra=``) that become journal fields
EXTRA_FIELDS = {"fault_code": "NLDAMP_FAULT_CODE", "joint": "NLDAMP_JOINT", "values": "NLDAMP_VALUES"}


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
    def __init__(self, address: str = JOURNAL_SOCKET, identifier: str = "nldamp") -> None:
        super().__init__()
        self.address, self.identifier = address, identifier
        # non-blocking: faults are logged from the control thread; a full journal drops a record, never waits
        self._sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM | socket.SOCK_CLOEXEC | socket.SOCK_NONBLOCK)
        self.dropped = 0

    def emit(self, record: logging.LogRecord) -> None:
        try:
            fields: dict[str, object] = {
                "MESSAGE": self.format(record),
                "PRIORITY": str(_PRIORITY.get(record.levelno, 6 if record.levelno < logging.WARNING else 3)),
                "SYSLOG_IDENTIFIER": self.identifier, "LOGGER": record.name, "CODE_FILE": record.pathname,
                "CODE_LINE": str(record.lineno), "CODE_FUNC": record.funcName, "SYSLOG_PID": str(os.getpid())}
            for attr, key in EXTRA_FIELDS.items():
                value = getattr(record, attr, None)
                if value is not None:
                    fields[key] = value if isinstance(value, str) else json.dumps(jsonable(value), default=str)
            self._sock.sendto(encode_fields(fields), self.address)
        except BlockingIOError:
            self.dropped += 1
        except Exception:
            self.handleError(record)

    def close(self) -> None:
        self._sock.close()
        super().close()
