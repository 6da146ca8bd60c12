"""The control loop's ring buffer of its last cycles (:func:`~nldamp.runtime.record.cycle_dtype` rows), written
once per cycle at little cost: a fault record carries its rows, telemetry and recordings read them.

A row is written through views made once: the float fields, which :func:`~nldamp.runtime.record.cycle_dtype` lays
out one after the other, as one float row (NaN-filled, then a slice per field), and the columns of the cycle
number, the loop's state and the F/T status — rather than a dozen assignments by field name, each of which finds
the field and makes a view of it every cycle.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from nldamp.model.base import Vec
from nldamp.runtime.record import cycle_dtype

#: the per-cycle float fields of a row, in their order in :func:`~nldamp.runtime.record.cycle_dtype`
FLOAT_FIELDS = ("t", "q", "qd", "f_raw", "f_meas", "f_rate", "f_ref", "rho", "p_r", "tau", "period_error",
                "compute")


def oldest_first(ring: np.ndarray, written: int) -> np.ndarray:
    """A copy of a ring buffer into which ``written`` items have been stored cyclically, oldest first."""
    size = ring.shape[0]
    if written <= size:
        return ring[:written].copy()
    start = written % size
    return np.concatenate([ring[start:], ring[:start]])


class CycleRing:
    """The last ``size`` cycles of an n-joint arm with a task of ``axes`` axes."""

    def __init__(self, size: int, n: int, axes: int) -> None:
        self.rows = np.zeros(size, dtype=cycle_dtype(n, axes))
        self.written = 0
        dtype = self.rows.dtype
        fields = dtype.fields
        assert fields is not None  # a structured dtype
        base = fields["t"][1]
        self.slices: dict[str, slice] = {}
        at = base
        for name in FLOAT_FIELDS:
            field, offset = fields[name][:2]
            if offset != at or field.base != np.float64:
                raise AssertionError(f"cycle_dtype's float fields are not laid out one after the other at {name}")
            width = int(np.prod(field.shape, dtype=int))
            self.slices[name] = slice((at - base) // 8, (at - base) // 8 + width)
            at += 8 * width
        # the float fields of every row as one (size, count) array: a view into rows, never a copy
        self._floats = np.ndarray((size, (at - base) // 8), np.float64, self.rows, base, (dtype.itemsize, 8))
        self._cycle, self._state, self._ft = self.rows["cycle"], self.rows["state"], self.rows["ft"]
        s = self.slices
        self._q, self._qd, self._tau = s["q"], s["qd"], s["tau"]
        self._f_raw, self._f_meas, self._f_rate, self._f_ref = s["f_raw"], s["f_meas"], s["f_rate"], s["f_ref"]
        self._rho, self._p_r = s["rho"], s["p_r"]
        self._t, self._pe, self._compute = s["t"].start, s["period_error"].start, s["compute"].start

    def write(self, cycle: int, t: float, period_error: float, compute: float, state: str, ft: str,
              q: Vec | None, qd: Vec | None, f_raw: Vec | None, f_meas: Vec | None, f_rate: Vec | None,
              f_ref: Vec | float | None, rho: Vec | None, p_r: Vec | None, tau: Vec) -> int:
        """Store one cycle (what it did not have as None: NaN in the row) and return its index in :attr:`rows`."""
        i: int = self.written % self.rows.shape[0]
        row = self._floats[i]
        row.fill(np.nan)
        self._cycle[i], self._state[i], self._ft[i] = cycle, state, ft
        row[self._t], row[self._pe], row[self._compute] = t, period_error, compute
        if q is not None:
            row[self._q] = q
            row[self._qd] = qd
        if f_meas is not None:
            row[self._f_meas] = f_meas
            row[self._f_rate] = f_rate
        if f_raw is not None:
            row[self._f_raw] = f_raw
        if rho is not None:
            row[self._f_ref] = f_ref
            row[self._rho] = rho
            row[self._p_r] = p_r
        row[self._tau] = tau
        self.written += 1
        return i

    def history(self) -> np.ndarray:
        """The rows, oldest first (a copy)."""
        return oldest_first(self.rows, self.written)

    def __getitem__(self, i: int) -> Any:
        return self.rows[i]
