"""What a run of the control loop reports: per-cycle times in bounded windows (percentiles for the service's
figures, the largest ever), overruns, the faults and the counts of missing, rejected, damped and saturated
cycles (nldamp.runtime.loop fills it, ``nldamp run --json`` prints its summary)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nldamp.runtime.ring import oldest_first
from nldamp.runtime.safety import Fault


class TimingWindow:
    """The last ``size`` samples of a per-cycle time [s] (for percentiles) and the largest ever:
    bounded memory however long the service runs (2¹⁷ cycles ≈ 131 s at 1 kHz, 1 MiB)."""

    def __init__(self, size: int = 1 << 17) -> None:
        self._buf = np.full(size, 0.0)  # written now: no page is first touched inside a cycle
        self._n = 0
        self.max = 0.0

    def append(self, value: float) -> None:
        self._buf[self._n % self._buf.shape[0]] = value
        self._n += 1
        if abs(value) > self.max:
            self.max = abs(value)

    def __len__(self) -> int:
        return min(self._n, self._buf.shape[0])

    def values(self) -> np.ndarray:
        """The window's samples, oldest first (a copy)."""
        return oldest_first(self._buf, self._n)

    def stats_us(self) -> dict[str, float | None]:
        """p50 and p99 of |value| over the window, max over the whole run, in µs."""
        if not self._n:
            return {"p50": None, "p99": None, "max": None}
        a = np.abs(self.values()) * 1e6
        return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "max": self.max * 1e6}


@dataclass
class LoopReport:
    """Statistics of a run: period error and compute time per cycle [s] (a bounded window),
    overruns, faults."""

    cycles: int = 0
    overruns: int = 0
    missed_deadlines: int = 0
    period_error: TimingWindow = field(default_factory=TimingWindow)
    compute: TimingWindow = field(default_factory=TimingWindow)
    faults: list[Fault] = field(default_factory=list)
    ft_missing: int = 0
    ft_rejected: int = 0
    damped_cycles: int = 0
    saturated_cycles: int = 0
    compiled_cycles: int = 0  #: cycles run as one compiled call (nldamp/runtime/cycle.py), the rest the general path

    def summary(self) -> dict[str, Any]:
        return {"cycles": self.cycles, "overruns": self.overruns, "period_error_us": self.period_error.stats_us(),
                "compute_us": self.compute.stats_us(), "compiled_cycles": self.compiled_cycles,
                "faults": [f.to_dict() for f in self.faults]}
