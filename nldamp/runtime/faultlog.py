"""Every fault of the loop kept where it outlives the process, by threads other than the control thread.

The loop records a fault in its own thread and goes on with the safe stop. Encoding the record — the last cycles of
the ring buffer: ~170 kB of JSON and ~7 ms for 256 cycles of a 3-joint arm — is the work of a :class:`Worker`
thread for each place that keeps it: :class:`FaultArchive` writes it to a file in the service's state directory
(:func:`state_directory`), :class:`~nldamp.remote.telemetry.TelemetryPublisher` puts it on Zenoh and
:class:`~nldamp.runtime.journal.JournalHandler` sends it to the journal; a :class:`FaultFollower` hands each new
fault of the loop's list to one of them. The record itself is :attr:`~nldamp.runtime.safety.Fault.record_json`,
encoded once; a fault file is that record with the robot's id, :data:`FAULT_FORMAT` and its version.
"""

from __future__ import annotations

import contextlib
import functools
import json
import logging
import os
import queue
import tempfile
import threading
import time
from collections.abc import Callable, Mapping
from pathlib import Path

from nldamp.errors import ConfigError
from nldamp.runtime.safety import Fault

log = logging.getLogger(__name__)

FAULT_FORMAT = "nldamp.fault"  #: a fault file's "format" (its "version": 1)
_STOP = object()


class Worker:
    """Runs jobs in order in a thread of its own. :meth:`submit` never waits: with ``size`` jobs queued, another
    is dropped and counted (``dropped``). The thread runs at normal priority: it is started before the control
    thread asks for SCHED_FIFO, or by it with RESET_ON_FORK (:mod:`nldamp.runtime.realtime`)."""

    def __init__(self, name: str, size: int = 256) -> None:
        self.dropped = 0
        self._jobs: queue.Queue[object] = queue.Queue(size)
        self._pending = 0
        self._idle = threading.Condition()
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def submit(self, job: Callable[[], object]) -> bool:
        with self._idle:
            self._pending += 1
        try:
            self._jobs.put_nowait(job)
        except queue.Full:
            with self._idle:
                self._pending -= 1
                self.dropped += 1
            return False
        return True

    def _run(self) -> None:
        while (job := self._jobs.get()) is not _STOP:
            try:
                job()  # type: ignore[operator]
            except Exception:  # one failed job must not end the thread: the next fault is kept still
                log.exception("%s: a job failed", self._thread.name)
            finally:
                with self._idle:
                    self._pending -= 1
                    self._idle.notify_all()

    def drain(self, timeout: float) -> bool:
        """Wait until every job submitted so far has run (False: ``timeout`` [s] came first)."""
        with self._idle:
            return self._idle.wait_for(lambda: self._pending == 0, timeout)

    def close(self, timeout: float = 10.0) -> bool:
        """Run what is queued (at most ``timeout`` [s]), then end the thread."""
        done = self.drain(timeout)
        with contextlib.suppress(queue.Full):
            self._jobs.put_nowait(_STOP)
        self._thread.join(timeout if done else 0.0)
        return done


class FaultFollower:
    """A loop observer that hands each fault added to ``faults`` (the loop's report) to ``keep``, called by a
    :class:`Worker`. In the control thread it costs a length check a cycle and a queue entry a fault."""

    def __init__(self, faults: list[Fault], keep: Callable[[Fault], object], name: str) -> None:
        self._faults = faults
        self._seen = len(faults)  # the faults before it are not its to keep
        self._keep = keep
        self._worker = Worker(name)

    def __call__(self, row: object = None) -> None:
        n = len(self._faults)
        while self._seen < n:
            if not self._worker.submit(functools.partial(self._keep, self._faults[self._seen])):
                log.error("fault %s not kept: %d still being written", self._faults[self._seen].code, n - self._seen)
            self._seen += 1

    @property
    def latest(self) -> Fault | None:
        return self._faults[-1] if self._faults else None

    def close(self, timeout: float = 10.0) -> None:
        """Keep the faults raised since the last cycle (the loop aborting raises one after it), then stop."""
        self()
        if not self._worker.close(timeout):
            log.error("faults still being kept after %g s: the rest are in the log", timeout)


def state_directory(environ: Mapping[str, str] = os.environ) -> Path:
    """Where a run keeps its state: systemd's ``$STATE_DIRECTORY`` (``StateDirectory=``; the first, if several),
    else ``$XDG_STATE_HOME/nldamp``, else ``~/.local/state/nldamp`` (the XDG base directories)."""
    if environ.get("STATE_DIRECTORY"):
        return Path(environ["STATE_DIRECTORY"].split(":")[0])
    xdg = environ.get("XDG_STATE_HOME", "")
    return (Path(xdg) if os.path.isabs(xdg) else Path.home() / ".local" / "state") / "nldamp"


class FaultArchive:
    """One JSON file per fault in ``directory`` (created if need be, and checked writable here, before anything
    moves): ``<UTC time>-<robot>-<code>-<cycle>.json``, written whole or not at all (a temporary file, synced,
    then linked to its name — never over another). ``nldamp plot`` draws one."""

    def __init__(self, directory: str | Path, robot: str) -> None:
        self.directory = Path(directory)
        self.robot = robot
        self.written: list[Path] = []
        try:
            self.directory.mkdir(parents=True, exist_ok=True)
            with tempfile.NamedTemporaryFile(dir=self.directory, prefix=".check-"):
                pass
        except OSError as exc:
            raise ConfigError(f"fault records cannot be kept in {str(self.directory)!r}: {exc.strerror or exc} "
                              f"(--state-dir DIR, or systemd's StateDirectory=)") from None

    def data(self, fault: Fault) -> bytes:
        """The file's content: the fault's record with the robot's id and the format."""
        head = f'{{"format": "{FAULT_FORMAT}", "version": 1, "robot": {json.dumps(self.robot)}, '
        return head.encode() + fault.record_json[1:]

    def keep(self, fault: Fault) -> Path:
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime()) + f".{time.time_ns() // 1000 % 1_000_000:06d}Z"
        name = f"{stamp}-{self.robot}-{fault.code}-{fault.cycle}"
        fd, tmp = tempfile.mkstemp(dir=self.directory, prefix=f".{name}.")
        try:
            with os.fdopen(fd, "wb") as f:
                f.write(self.data(fault))
                f.flush()
                os.fsync(f.fileno())
            path = self._link(tmp, name)
        finally:
            os.unlink(tmp)
        dir_fd = os.open(self.directory, os.O_RDONLY | os.O_DIRECTORY)
        try:
            os.fsync(dir_fd)  # the name too survives a power cut
        finally:
            os.close(dir_fd)
        self.written.append(path)
        log.warning("fault %s recorded in %s", fault.code, path)
        return path

    def _link(self, tmp: str, name: str) -> Path:
        for i in range(1, 1000):
            path = self.directory / (f"{name}.json" if i == 1 else f"{name}-{i}.json")
            try:
                os.link(tmp, path)
                return path
            except FileExistsError:
                continue
        raise FileExistsError(f"{self.directory}/{name}*.json: a thousand records of that name already")
