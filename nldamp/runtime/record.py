"""The one layout of a control cycle's record: the loop's ring buffer, its telemetry and its recordings.

Each cycle the loop writes one row of :func:`cycle_dtype`; telemetry (:mod:`nldamp.remote.telemetry`)
publishes the :data:`PUBLISHED` fields of it, recordings (:mod:`nldamp.remote.recording`) keep them as JSON
(:func:`jsonable`), and a fault record carries the last rows.
"""

from __future__ import annotations

import enum
import json
import math
import time
from typing import Any

import numpy as np

from nldamp.errors import ConfigError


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


#: the array fields telemetry publishes and recordings keep, with their length: JOINTS (one per joint) or TASK
#: (one per task axis: 3 for the planar task (x, y, φ), 6 in SE(3))
JOINTS, TASK = "joints", "task"
PUBLISHED: tuple[tuple[str, str], ...] = (
    ("q", JOINTS), ("qd", JOINTS), ("f_raw", TASK), ("f_meas", TASK), ("f_ref", TASK), ("rho", TASK), ("p_r", TASK),
    ("tau", JOINTS))
#: the task widths a record may have: the planar task's and SE(3)'s
TASK_AXES = (3, 6)


def cycle_dtype(n: int, axes: int = 3) -> np.dtype[Any]:
    """One cycle of an n-joint arm with a task of ``axes`` axes: times [s], joint state [rad, rad/s], task
    wrenches [N, N m] and their rate, ρ, the reference pose p_r, the commanded τ [N m], the timing, the loop's
    state and the F/T status. In SE(3) (6 axes) the wrenches are (F; τ) — f_raw, f_meas, f_rate in base axes,
    f_ref and ρ in the task frame's — and p_r is (position [m]; rotation vector [rad]), base axes."""
    if axes not in TASK_AXES:
        raise ConfigError(f"a task has {' or '.join(map(str, TASK_AXES))} axes, got {axes!r}")
    return np.dtype([("cycle", "i8"), ("t", "f8"), ("q", "f8", n), ("qd", "f8", n), ("f_raw", "f8", axes),
                     ("f_meas", "f8", axes), ("f_rate", "f8", axes), ("f_ref", "f8", axes), ("rho", "f8", axes),
                     ("p_r", "f8", axes), ("tau", "f8", n), ("period_error", "f8"), ("compute", "f8"),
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


def _values(a: np.ndarray) -> list[Any]:
    """One field of the rows as plain values, NaN and ±inf as null (per column, not per value: fast)."""
    if a.dtype.kind != "f":
        return list(a.tolist())
    o = a.astype(object)
    o[~np.isfinite(a)] = None
    return list(o.tolist())


def to_columns(rows: np.ndarray) -> dict[str, list[Any]]:
    """Rows of :func:`cycle_dtype` as plain JSON columns, field → one value per row (a list per row for the
    arrays), NaN and ±inf as null; :func:`from_columns` reads them back."""
    return {name: _values(rows[name]) for name in rows.dtype.names or ()}


def columns_json(rows: np.ndarray, block: int = 32) -> str:
    """:func:`to_columns` as a JSON object, for a thread beside the control loop: ~7 ms for 256 cycles. A thread
    holds the interpreter lock until it blocks or another has waited a switch interval (5 ms) for it, so the
    encoding gives the lock away (``time.sleep(0)``) every ``block`` rows of a column: a waking control thread
    waits for one block (~0.1 ms), not for up to 5 ms on every cycle while the record is encoded."""
    parts = []
    for name in rows.dtype.names or ():
        values, chunks = _values(rows[name]), []
        for i in range(0, len(values), block):
            chunks.append(json.dumps(values[i:i + block], allow_nan=False)[1:-1])
            time.sleep(0)
        parts.append(f"{json.dumps(name)}: [{', '.join(chunks)}]")
    return "{" + ", ".join(parts) + "}"


def _column(name: str, values: Any, rows: int, width: int | None, kind: str) -> np.ndarray:
    """One column of :func:`from_columns`, checked: ``rows`` values (each ``width`` of them, if not None)."""
    if not isinstance(values, list) or len(values) != rows:
        raise ConfigError(f"history.{name}: expected {rows} values (one per cycle), got "
                          f"{len(values) if isinstance(values, list) else type(values).__name__}")
    if width is not None and not all(isinstance(v, list) and len(v) == width for v in values):
        raise ConfigError(f"history.{name}: expected {width} values per cycle")
    flat = [x for v in values for x in v] if width is not None else values
    if kind == "f" and not all(v is None or (isinstance(v, int | float) and not isinstance(v, bool)) for v in flat):
        raise ConfigError(f"history.{name}: expected numbers or null")
    if kind == "i" and not all(isinstance(v, int) and not isinstance(v, bool) for v in flat):
        raise ConfigError(f"history.{name}: expected whole numbers")
    if kind == "U" and not all(isinstance(v, str) for v in flat):
        raise ConfigError(f"history.{name}: expected strings")
    return np.array([np.nan if v is None else v for v in flat] if kind == "f" else flat)


def from_columns(columns: Any) -> np.ndarray:
    """The rows of :func:`to_columns`' columns, every field checked (present, one value per row, the right
    width and type; ConfigError naming the first that is not): a record read from a file is damaged until shown
    otherwise."""
    if not isinstance(columns, dict) or not isinstance(columns.get("q"), list):
        raise ConfigError("history: expected the columns of the cycle record (cycle, t, q, …)")
    q, f = columns["q"], columns.get("f_meas")
    n = len(q[0]) if q and isinstance(q[0], list) else 0
    axes = len(f[0]) if isinstance(f, list) and f and isinstance(f[0], list) and len(f[0]) in TASK_AXES else 3
    dtype = cycle_dtype(max(n, 1), axes)
    missing = [name for name in dtype.names or () if name not in columns]
    if missing:
        raise ConfigError(f"history: missing {', '.join(missing)}")
    for name, allowed in (("state", LoopState), ("ft", FtStatus)):  # before numpy would cut them to 8 characters
        values = columns[name]
        bad = [v for v in values if v not in {str(a) for a in allowed}] if isinstance(values, list) else []
        if bad:
            raise ConfigError(f"history.{name}: {bad[0]!r} is not one of {', '.join(map(str, allowed))}")
    rows = np.zeros(len(q), dtype=dtype)
    for name in dtype.names or ():
        field = dtype[name]
        width = int(field.shape[0]) if field.shape else None
        column = _column(name, columns[name], len(q), width, field.base.kind)
        try:
            rows[name] = column.reshape(rows[name].shape)
        except (OverflowError, ValueError) as exc:  # e.g. a cycle count beyond 64 bits
            raise ConfigError(f"history.{name}: {exc}") from None
    return rows
