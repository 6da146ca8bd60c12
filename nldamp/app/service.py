"""What ``nldamp run`` does: a :class:`~nldamp.app.spec.RunSpec` run as a service (docs/architecture.md).

:func:`serve` opens the spec's session (:func:`nldamp.app.build.open_session`), serves telemetry and
commands over Zenoh if the spec says so, and runs the loop for the task's duration or until SIGTERM;
under systemd (Type=notify) it says READY=1 at the first running cycle, WATCHDOG=1 from the cycles
and STOPPING=1 on SIGTERM, and logs to the journal with the structure. Every fault's record (its last cycles
too) goes to a file in the state directory (:class:`~nldamp.runtime.faultlog.FaultArchive`: ``$STATE_DIRECTORY``
under systemd), checked writable before anything starts. A run from a config file
reloads it on SIGHUP (:class:`Reloader`). Whatever happens, the arm ends in the safe state (drives
disabled) and the backends closed; :class:`RunOutcome` is what the run leaves to report.

What ends a run (docs/service.md, the lifecycle): its duration; SIGTERM, at the next cycle; a device
or peer lost (no reset can clear it: the run ends once the drives are disabled, exit 1, and systemd
restarts the service, which sets the devices up again). Any other fault is latched and the service
stays up, the arm in its safe state, until a reset over Zenoh (``nldamp/remote/commands.py``).
"""

from __future__ import annotations

import contextlib
import logging
import os
import signal
import sys
import threading
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from nldamp.app.build import open_session
from nldamp.app.config import RELOADABLE, RunConfig, load
from nldamp.app.session import Session, observing
from nldamp.app.spec import RunSpec
from nldamp.control.metrics import ForceMetrics
from nldamp.errors import NldampError, RunAborted
from nldamp.hal.zenoh.session import open_session as open_zenoh
from nldamp.remote.commands import CommandServer
from nldamp.remote.telemetry import TelemetryPublisher
from nldamp.runtime.faultlog import FaultArchive, FaultFollower, state_directory
from nldamp.runtime.journal import JournalHandler
from nldamp.runtime.loop import ControlLoop
from nldamp.runtime.notify import LoopNotifier, Notifier
from nldamp.runtime.realtime import configure_realtime
from nldamp.runtime.report import LoopReport
from nldamp.runtime.safety import Fault

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RunOutcome:
    """A finished run: the loop's report (cycles, timing, faults), the force metrics, the CAN
    master's frame counters (backend can; else None), and the fault the run ended with — latched
    at its end, or the device or peer lost that ended it — or None (no fault, or cleared by a
    reset): ``nldamp run`` exits 1 with one, else 0."""

    report: LoopReport
    metrics: ForceMetrics
    bus: dict[str, Any] | None = None
    fault: Fault | None = None
    fault_files: tuple[Path, ...] = ()  #: where each fault's record was kept

    def to_dict(self) -> dict[str, Any]:
        """``{"cycles", "overruns", "period_error_us", "compute_us", "metrics", "faults"}`` (and "bus", and
        "fault_files" after a fault)."""
        payload = {**self.report.summary(), "metrics": self.metrics.to_dict()}
        if self.bus is not None:
            payload["bus"] = self.bus
        if self.fault_files:
            payload["fault_files"] = [str(p) for p in self.fault_files]
        return payload


class Reloader:
    """SIGHUP: a thread of normal priority re-reads and checks the file (the control thread must not
    parse TOML between two cycles); the loop then applies what can change live (RELOADABLE) — the
    telemetry rate, the log level — and the rest waits for a restart, said in the log."""

    def __init__(self, config: RunConfig) -> None:
        self.config = config
        self._pending: dict[tuple[str, str], Any] | None = None
        self._lock = threading.Lock()

    def request(self, *_: object) -> None:  # the signal handler
        threading.Thread(target=self._load, name="nldamp-reload", daemon=True).start()

    def _load(self) -> None:
        try:
            new = load(self.config.source)
        except Exception as exc:  # any: a reload must never reach the loop
            log.error("reload refused, running on as before: %s", exc)
            return
        with self._lock:
            running = self.config.values
            changed = {(s, k) for s, keys in new.values.items() for k, v in keys.items() if running[s][k] != v}
            self._pending = {sk: new.values[sk[0]][sk[1]] for sk in RELOADABLE}
        later = sorted(f"{s}.{k}" for s, k in changed - RELOADABLE)
        if later:
            log.warning("reloaded %s; these take a restart (nothing that moves the robot changes live): %s",
                        self.config.source, ", ".join(later))
        else:
            log.warning("reloaded %s", self.config.source)

    def apply(self, telemetry: TelemetryPublisher | None) -> None:
        """In the loop's thread, between cycles: cheap."""
        if self._pending is None:
            return
        with self._lock:
            pending, self._pending = self._pending, None
            for (s, k), v in pending.items():
                self.config.values[s][k] = v
        if telemetry is not None:
            telemetry.decimation = pending["telemetry", "every"]
        logging.getLogger().setLevel(str(pending["logging", "level"]).upper())


@contextlib.contextmanager
def _zenoh_services(spec: RunSpec, session: Session) -> Iterator[TelemetryPublisher | None]:
    """With telemetry enabled (at its loopback endpoint, or through the Zenoh config, e.g. a router):
    telemetry every ``spec.telemetry.every`` cycles, faults, and the command queryable."""
    if not spec.telemetry.enabled:
        yield None
        return
    loop = session.loop
    with contextlib.ExitStack() as undo:  # each part closed, in reverse, however far the set-up got
        z = open_zenoh(listen=spec.telemetry.listen, config_file=spec.zenoh.config)
        undo.callback(z.close)
        telemetry = TelemetryPublisher(z, spec.robot.id, spec.telemetry.every, faults=loop.report.faults)
        undo.callback(telemetry.close)
        undo.callback(CommandServer(z, loop, spec.robot.id).close)
        undo.enter_context(observing(loop, telemetry))
        yield telemetry


@contextlib.contextmanager
def _keeping_faults(archive: FaultArchive, loop: ControlLoop) -> Iterator[None]:
    """Each fault of ``loop`` into ``archive``, written by a thread of its own; the last ones before leaving."""
    follower = FaultFollower(loop.report.faults, archive.keep, "nldamp-fault-files")
    try:
        with observing(loop, follower):
            yield
    finally:
        follower.close()  # a fault of the loop aborting comes after its last cycle


def _log_handler() -> None:
    """To the journal with the structure when our output goes there, else to stderr (unless set up)."""
    if os.environ.get("JOURNAL_STREAM"):
        logging.getLogger().addHandler(JournalHandler())
    elif not logging.getLogger().handlers:
        logging.basicConfig(stream=sys.stderr, format="%(levelname)s %(name)s: %(message)s",
                            level=logging.getLogger().level)


def serve(spec: RunSpec, config: RunConfig | None = None, state_dir: str | Path | None = None) -> RunOutcome:
    """Run ``spec`` as ``nldamp run`` does; ``config``: the file it came from, reloaded on SIGHUP; ``state_dir``:
    where fault records go (in ``faults/``; None: :func:`~nldamp.runtime.faultlog.state_directory`)."""
    if spec.logging.level is not None:
        logging.getLogger().setLevel(spec.logging.level.upper())
    archive = FaultArchive(Path(state_dir or state_directory()) / "faults", spec.robot.id)  # before anything moves
    # mlockall before the devices (it takes time a CAN master's heartbeat cannot wait); SCHED_FIFO and
    # the CPU after every session is open, for this thread alone: threads inherit the policy of the
    # thread that starts them, and Zenoh's and python-can's must not run at real-time priority
    if spec.loop.rt:
        configure_realtime(priority=None, lock_memory=True)  # (each note logged)
    stop: list[int] = []
    previous = signal.signal(signal.SIGTERM, lambda signum, _frame: stop.append(signum))
    reloader = Reloader(config) if config is not None else None
    previous_hup = signal.signal(signal.SIGHUP, reloader.request) if reloader is not None else None
    notifier = Notifier()  # systemd's, when run as its Type=notify service
    _log_handler()
    try:
        session = open_session(spec)
        try:
            with _keeping_faults(archive, session.loop), _zenoh_services(spec, session) as telemetry, \
                    observing(session.loop, LoopNotifier(notifier)):
                if spec.loop.rt:
                    configure_realtime(cpu=spec.loop.cpu, lock_memory=False)

                def should_stop() -> bool:  # between two cycles: SIGTERM leaves the loop, a reload applies
                    if reloader is not None:
                        reloader.apply(telemetry)
                    return bool(stop)

                try:
                    metrics = session.run(should_stop=should_stop, until_stopped=spec.task.until_stopped)
                except NldampError as exc:
                    faults = session.loop.report.faults
                    if not faults:
                        raise  # (refused before the first cycle: nothing started)
                    first = faults[0]
                    raise RunAborted(f"the run aborted at t = {faults[-1].t:.4f} s with fault {first.code} latched "
                                     f"({first.message}): {exc}") from exc
            if stop:
                notifier.stopping("SIGTERM: commanding the safe state, closing the backends")
        finally:
            session.close()  # the safe state: drives disabled, backends closed
    finally:
        signal.signal(signal.SIGTERM, previous)
        if previous_hup is not None:
            signal.signal(signal.SIGHUP, previous_hup)
        notifier.close()
    loop = session.loop
    master = getattr(loop.robot, "master", None)  # the CAN backend's
    bus = None if master is None else master.stats.to_dict()
    return RunOutcome(loop.report, metrics, bus, loop.fatal or loop.fault, tuple(archive.written))
