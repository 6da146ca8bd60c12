"""The one layout of a control cycle's record: the loop's ring buffer, its telemetry and its recordings.

Each cycle the loop writes one row of :func:`cycle_dtype`; telemetry (:mod:`nldamp.remote.telemetry`)
publishes the :data:`PUBLISHED` fields of it, recordings (:mod:`nldamp.remote.recording`) keep them as JSON
(:func:`jsonable`), and a fault record carries the last rows.
"""

from __future__ import annotations

import enum
import math
from typing import Any

import numpy as np


class LoopState(enum.StrEnum):
    IDLE = "idle"            #: not started
    RUNNING = "running"      #: force control active
    STOPPING = "stopping"    #: safe stop in progress after a fault
    STOPPED = "stopped"      #: drives disabled after a fault; latched until reset()


class FtStatus(enum.StrEnum):
    """What the cycle's F/T sample was."""

    FRESH = "fresh"          #: a new sample, accepted by the filter
    REJECTED = "rejected"    #: a new sample the filter's gate did not use (held / predicted)
    MISSING = "missing"      #: no new sample this cycle
    INVALID = "invalid"      #: the sensor reported an error


#: the array fields telemetry publishes and recordings keep, with their length (None: one per joint)
PUBLISHED: tuple[tuple[str, int | None], ...] = (
    ("q", None), ("qd", None), ("f_raw", 3), ("f_meas", 3), ("f_ref", 3), ("rho", 3), ("p_r", 3), ("tau", None))


def cycle_dtype(n: int) -> np.dtype[Any]:
    """One cycle of an n-joint arm: times [s], joint state [rad, rad/s], task wrenches [N, N, N m] and their
    rate, ρ, the reference pose p_r, the commanded τ [N m], the timing, the loop's state and the F/T status."""
    return np.dtype([("cycle", "i8"), ("t", "f8"), ("q", "f8", n), ("qd", "f8", n), ("f_raw", "f8", 3),
                     ("f_meas", "f8", 3), ("f_rate", "f8", 3), ("f_ref", "f8", 3), ("rho", "f8", 3),
                     ("p_r", "f8", 3), ("tau", "f8", n), ("period_error", "f8"), ("compute", "f8"),
                     ("state", "U8"), ("ft", "U8")])


def jsonable(v: Any) -> Any:
    """Plain JSON all the way down: arrays as lists, NaN and ±inf as null (JSON has neither)."""
    if isinstance(v, np.ndarray):
        return [jsonable(x) for x in v.tolist()]
    if isinstance(v, dict):
        return {str(k): jsonable(x) for k, x in v.items()}
    if isinstance(v, list | tuple):
        return [jsonable(x) for x in v]
    if isinstance(v, float | np.floating):
        return float(v) if math.isfinite(v) else None
    if isinstance(v, np.integer):
        return int(v)
    return v
