"""Real-time set-up of the control thread: SCHED_FIFO, CPU affinity, locked memory."""

from __future__ import annotations

import ctypes
import ctypes.util
import logging
import os

log = logging.getLogger(__name__)

_SCHED_FIFO_DEFAULT = 80
_MCL_CURRENT, _MCL_FUTURE = 1, 2


def configure_realtime(priority: int | None = _SCHED_FIFO_DEFAULT, cpu: int | None = None,
                       lock_memory: bool = True) -> list[str]:
    """Ask for SCHED_FIFO for the calling thread only, CPU affinity and mlockall.

    Each is optional and best effort: what is refused (no privilege, no such CPU) is logged and
    returned as a note, never raised — a development PC runs the same loop without them.
    """
    notes: list[str] = []
    if priority is not None:
        try:
            # RESET_ON_FORK: a thread this one starts later runs at normal priority, not at ours
            os.sched_setscheduler(0, os.SCHED_FIFO | os.SCHED_RESET_ON_FORK, os.sched_param(priority))
            notes.append(f"SCHED_FIFO priority {priority} for the control thread")
        except (PermissionError, OSError) as exc:
            notes.append(f"SCHED_FIFO refused ({exc.strerror or exc}); running with normal priority")
    if cpu is not None:
        try:
            os.sched_setaffinity(0, {cpu})
            notes.append(f"control thread pinned to CPU {cpu}")
        except (OSError, ValueError) as exc:
            notes.append(f"CPU affinity {cpu} refused ({exc})")
    if lock_memory:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6", use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            notes.append("memory locked (mlockall)")
        else:
            notes.append(f"mlockall refused ({os.strerror(ctypes.get_errno())})")
    for note in notes:
        (log.warning if "refused" in note else log.info)("realtime: %s", note)
    return notes
