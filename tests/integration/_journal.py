"""A stand-in for journald: a unix datagram socket bound as ``/run/systemd/journal/socket`` is, read the way
journald reads it — a datagram of fields in the native protocol, or a sealed memfd passed with SCM_RIGHTS for an
entry too big for a datagram."""

from __future__ import annotations

import array
import fcntl
import os
import socket
import struct
import time
from pathlib import Path

#: the seals journald requires of a memfd before it reads one (it refuses a descriptor that could still change)
SEALS = fcntl.F_SEAL_SHRINK | fcntl.F_SEAL_GROW | fcntl.F_SEAL_WRITE


def fields(datagram: bytes) -> dict[str, str]:
    """Parse the journal's native protocol (both forms) the way journald does."""
    out, i = {}, 0
    while i < len(datagram):
        nl = datagram.index(b"\n", i)
        line = datagram[i:nl]
        if b"=" in line:
            k, v = line.split(b"=", 1)
            out[k.decode()] = v.decode()
            i = nl + 1
        else:
            (size,) = struct.unpack_from("<Q", datagram, nl + 1)
            out[line.decode()] = datagram[nl + 9:nl + 9 + size].decode()
            i = nl + 9 + size + 1
    return out


class Journal:
    """``Journal(path)``: bound at ``path``; :meth:`entry` returns the next entry's fields (``memfd``: whether it
    came as one)."""

    def __init__(self, path: Path) -> None:
        self.path = str(path)
        self.sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self.sock.bind(self.path)
        self.memfds = 0

    def entry(self, timeout: float = 10.0) -> dict[str, str]:
        self.sock.settimeout(timeout)
        data, ancillary, _, _ = self.sock.recvmsg(1 << 20, socket.CMSG_SPACE(4))
        for level, kind, payload in ancillary:
            if level == socket.SOL_SOCKET and kind == socket.SCM_RIGHTS:
                fd = array.array("i", payload[:4])[0]
                try:
                    assert not data, "a memfd comes alone"
                    assert fcntl.fcntl(fd, fcntl.F_GET_SEALS) & SEALS == SEALS, "journald refuses an unsealed memfd"
                    data = os.pread(fd, os.fstat(fd).st_size, 0)
                    self.memfds += 1
                finally:
                    os.close(fd)
        return fields(data)

    def find(self, field: str, value: str, timeout: float = 20.0) -> dict[str, str]:
        """The first entry with ``field`` = ``value`` (entries before it skipped)."""
        end = time.monotonic() + timeout
        while True:
            got = self.entry(max(0.01, end - time.monotonic()))
            if got.get(field) == value:
                return got

    def close(self) -> None:
        self.sock.close()
