"""A control session: the paper scenario through a :class:`~nldamp.runtime.loop.ControlLoop` on a
backend (built by :mod:`nldamp.app.build`), run for its duration or until stopped, and its force
metrics — the plant's where the simulator runs in-process, else those the sensor measured.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from nldamp.clock import Clock
from nldamp.control.metrics import ForceMetrics
from nldamp.errors import BackendError
from nldamp.runtime.loop import ControlLoop
from nldamp.sim.scenario import Scenario, trace_metrics
from nldamp.sim.world import SimWorld


class MeasuredTrace:
    """A loop observer keeping each cycle's time and measured task wrench (f_raw; a cycle without
    a new sample holds the last one) — the force response where no plant trace exists."""

    def __init__(self) -> None:
        self.t: list[float] = []
        self.w: list[np.ndarray] = []

    def __call__(self, row: np.void) -> None:
        w = row["f_raw"]
        if np.all(np.isfinite(w)):
            self.t.append(float(row["t"]))
            self.w.append(np.array(w))

    def metrics(self, scenario: Scenario, t0: float) -> ForceMetrics:
        if not self.t:
            raise BackendError("no F/T sample was recorded: nothing to measure")
        t = np.array(self.t)
        keep = t >= t0 - 1e-12
        return trace_metrics(scenario, t[keep] - t0, np.array(self.w)[keep])


@dataclass
class Session:
    """The paper scenario on a backend: run it, get the force metrics.

    With a world (the in-process simulator) the metrics are the plant's, at the plant rate; else
    those of the force the sensor measured, at the control rate (:class:`MeasuredTrace`).
    """

    scenario: Scenario
    loop: ControlLoop
    clock: Clock
    world: SimWorld | None = None
    trace: MeasuredTrace | None = None

    def run(self, should_stop: Callable[[], bool] | None = None, until_stopped: bool = False) -> ForceMetrics:
        """Run the scenario's duration — or, ``until_stopped``, as long as ``should_stop()`` is
        false (a service) — through the loop; metrics from the loop's first cycle on (a tare before
        it takes time with the drives off)."""
        self.loop.run(self.scenario.f_ref, duration=None if until_stopped else self.scenario.duration,
                      should_stop=should_stop)
        t0 = self.loop.t_active
        if self.world is None:
            assert self.trace is not None
            return self.trace.metrics(self.scenario, t0)
        ran = self.loop.report.cycles * self.loop.config.period if until_stopped else self.scenario.duration
        self.world.advance_to(t0 + ran)  # the last period's plant steps
        t, _, w = self.world.trace()
        keep = t >= t0 - 1e-12
        return trace_metrics(self.scenario, t[keep] - t0, w[keep])

    def close(self) -> None:
        try:
            self.loop.robot.close()
        finally:
            self.loop.sensor.close()
