"""A control session: the paper scenario — or an SE(3) arm's table scenario (nldamp.sim.spatial_scenario) —
through a :class:`~nldamp.runtime.loop.ControlLoop` on a backend (built by :mod:`nldamp.app.build`), run for its
duration or until stopped, and its force metrics — the plant's where the simulator runs in-process, else those the
sensor measured (on the normal force F_n and the moment about the normal either way).

A run until stopped (a service, for months) keeps no trace that grows with it: the plant's is not
recorded and the measured force goes into running metrics (:class:`MeasuredTrace`, streaming).
"""

from __future__ import annotations

import contextlib
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from nldamp.clock import Clock
from nldamp.control.metrics import ForceMetrics, StreamingMetrics
from nldamp.errors import BackendError
from nldamp.model.base import Mat, Vec
from nldamp.runtime.loop import ControlLoop
from nldamp.sim import spatial_scenario
from nldamp.sim.scenario import Scenario, trace_metrics
from nldamp.sim.spatial_scenario import SpatialScenario
from nldamp.sim.world import SimWorld

#: what a session runs: the planar paper scenario or an SE(3) table scenario
AnyScenario = Scenario | SpatialScenario


def scenario_metrics(scenario: AnyScenario, t: Vec, w: Mat) -> ForceMetrics:
    """The force metrics of a wrench trace of ``scenario`` ((F_x, F_y, τ_z), or the 6-D wrench in SE(3))."""
    if isinstance(scenario, SpatialScenario):
        return spatial_scenario.trace_metrics(scenario, t, w)
    return trace_metrics(scenario, t, w)


class MeasuredTrace:
    """A loop observer keeping each cycle's deadline and measured task wrench (f_raw; a cycle without
    a new sample holds the last one) — the force response where no plant trace exists. The deadline (the cycle's
    time less its period error) is the tick whose sample a device-paced cycle read (Zenoh's, the in-process
    simulator's in real time), not the moment the cycle began after it: in lockstep the two are the same.

    :meth:`stream` turns the lists off: each sample then goes into :class:`StreamingMetrics`
    (constant memory, the same metrics)."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.w: list[np.ndarray] = []
        self._stream: StreamingMetrics | None = None
        self._normal = np.zeros(2)
        self._about = np.zeros(3)  #: SE(3): the axis of the moment the metrics keep (the task frame's z)

    def stream(self, scenario: AnyScenario) -> None:
        """From now on keep no samples, only the running metrics of ``scenario``'s force."""
        self.t, self.w = [], []
        self._stream = StreamingMetrics(scenario.force)
        self._normal = np.asarray(scenario.normal, dtype=float)
        if isinstance(scenario, SpatialScenario):
            self._about = np.asarray(scenario.task_rotation, dtype=float)[:, 2]

    def __call__(self, row: np.void) -> None:
        w = row["f_raw"]
        if np.all(np.isfinite(w)):
            t = float(row["t"]) - float(row["period_error"])  # the deadline
            if self._stream is not None and w.shape[0] == 6:
                self._stream.add(t, float(w[:3] @ self._normal), float(w[3:] @ self._about))
            elif self._stream is not None:
                n = self._normal
                self._stream.add(t, float(w[0] * n[0] + w[1] * n[1]), float(w[2]))
            else:
                self.t.append(t)
                self.w.append(np.array(w))

    def metrics(self, scenario: AnyScenario, t0: float) -> ForceMetrics:
        if self._stream is not None and self._stream.n:
            return self._stream.result(t0)  # (the loop's rows: every one at or after t0)
        if not self.t:
            raise BackendError("no F/T sample was recorded: nothing to measure")
        t = np.array(self.t)
        keep = t >= t0 - 1e-12
        return scenario_metrics(scenario, t[keep] - t0, np.array(self.w)[keep])


@contextlib.contextmanager
def observing(loop: ControlLoop, observer: Callable[[np.void], None]) -> Iterator[None]:
    """``observer`` sees every cycle too, after the loop's own observer, while inside."""
    inner = loop.observer

    def both(row: np.void) -> None:
        if inner is not None:
            inner(row)
        observer(row)

    loop.observer = both
    try:
        yield
    finally:
        loop.observer = inner


@dataclass
class Session:
    """The paper scenario (or an SE(3) table scenario) on a backend: run it, get the force metrics.

    With a world (the in-process simulator) the metrics are the plant's, at the plant rate; else
    those of the force the sensor measured, at the control rate (:class:`MeasuredTrace`) — also
    with a world when run until stopped (the plant's trace would grow without bound).
    """

    scenario: AnyScenario
    loop: ControlLoop
    clock: Clock
    world: SimWorld | None = None
    trace: MeasuredTrace | None = None

    def run(self, should_stop: Callable[[], bool] | None = None, until_stopped: bool = False) -> ForceMetrics:
        """Run the scenario's duration — or, ``until_stopped``, as long as ``should_stop()`` is
        false (a service) — through the loop; metrics from the loop's first cycle on, their origin its first
        deadline (``loop.t_active``; a tare before it takes time with the drives off). The loop may end earlier:
        ``should_stop()`` (SIGTERM), a device or peer lost."""
        if not until_stopped:
            return self._run_for(should_stop)
        if self.world is not None:
            self.world.record = False
        trace = self.trace or MeasuredTrace()
        trace.stream(self.scenario)
        with contextlib.nullcontext() if trace is self.trace else observing(self.loop, trace):
            self.loop.run(self.scenario.f_ref, should_stop=should_stop)
        return trace.metrics(self.scenario, self.loop.t_active)

    def _run_for(self, should_stop: Callable[[], bool] | None) -> ForceMetrics:
        loop, duration = self.loop, self.scenario.duration
        before = loop.report.cycles
        loop.run(self.scenario.f_ref, duration=duration, should_stop=should_stop)
        t0 = loop.t_active
        if self.world is None:
            assert self.trace is not None
            return self.trace.metrics(self.scenario, t0)
        # the plant's last period; up to where the loop ran when it ended early (SIGTERM, a fault), not on
        # through the rest of the duration with nobody at the controls
        cycles, T = loop.report.cycles - before, loop.config.period
        self.world.advance_to(t0 + (duration if cycles >= round(duration / T) else cycles * T))
        t, _, w = self.world.trace()
        keep = t >= t0 - 1e-12
        return scenario_metrics(self.scenario, t[keep] - t0, w[keep])

    def close(self) -> None:
        try:
            self.loop.robot.close()
        finally:
            self.loop.sensor.close()
