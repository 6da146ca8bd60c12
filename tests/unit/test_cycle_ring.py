"""The loop's ring buffer (nldamp.runtime.ring.CycleRing): a row written through its views is the row written field
by field — NaN for what the cycle did not have, nothing of the row before it left — and the history is oldest
first across the wrap."""

from __future__ import annotations

import numpy as np
import pytest

from nldamp.runtime.record import FtStatus, LoopState, cycle_dtype
from nldamp.runtime.ring import FLOAT_FIELDS, CycleRing


def _by_field(n: int, axes: int, **values: object) -> np.void:
    """The row as the loop wrote it before the ring's views: blank (NaN floats), then each field by name."""
    row = np.zeros(1, dtype=cycle_dtype(n, axes))[0]
    for name in FLOAT_FIELDS:
        row[name] = np.nan
    for name, v in values.items():
        if v is not None:
            row[name] = v
    return row


def _same(a: np.void, b: np.void) -> bool:
    return a.tobytes() == b.tobytes()  # NaN for NaN, bit for bit


@pytest.mark.parametrize(("n", "axes"), [(3, 3), (7, 6)])
def test_a_full_row_is_the_row_written_field_by_field(n: int, axes: int) -> None:
    rng = np.random.default_rng(1)
    ring = CycleRing(4, n, axes)
    v = {"q": rng.normal(size=n), "qd": rng.normal(size=n), "f_raw": rng.normal(size=axes),
         "f_meas": rng.normal(size=axes), "f_rate": rng.normal(size=axes), "f_ref": rng.normal(size=axes),
         "rho": rng.normal(size=axes), "p_r": rng.normal(size=axes), "tau": rng.normal(size=n)}
    i = ring.write(12, 0.5, 1e-6, 2e-5, LoopState.RUNNING, FtStatus.FRESH, **v)
    want = _by_field(n, axes, cycle=12, t=0.5, period_error=1e-6, compute=2e-5, state="running", ft="fresh", **v)
    assert _same(ring[i], want)


def test_what_a_cycle_did_not_have_is_nan_and_nothing_of_the_row_before_is_left() -> None:
    ring = CycleRing(1, 3, 3)  # one row: the second write overwrites the first
    full = np.arange(3.0)
    ring.write(1, 0.1, 0.0, 0.0, LoopState.RUNNING, FtStatus.FRESH, full, full, full, full, full, full, full, full,
               full)
    ring.write(2, 0.2, 0.0, 0.0, LoopState.STOPPING, FtStatus.MISSING, None, None, None, None, None, None, None,
               None, full + 1)
    want = _by_field(3, 3, cycle=2, t=0.2, period_error=0.0, compute=0.0, state="stopping", ft="missing",
                     tau=full + 1)
    assert _same(ring[0], want)
    assert np.isnan(ring[0]["q"]).all() and np.isnan(ring[0]["f_ref"]).all()


def test_the_history_is_oldest_first_across_the_wrap() -> None:
    ring = CycleRing(3, 3, 3)
    for k in range(1, 6):
        ring.write(k, k * 1e-3, 0.0, 0.0, LoopState.RUNNING, FtStatus.FRESH, None, None, None, None, None, None,
                   None, None, np.zeros(3))
    assert ring.history()["cycle"].tolist() == [3, 4, 5]
    assert ring.history() is not ring.rows and not np.shares_memory(ring.history(), ring.rows)  # a copy
