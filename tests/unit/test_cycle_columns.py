"""The cycle record as JSON columns (nldamp.runtime.record: to_columns, columns_json, from_columns): what a fault
record carries of its last cycles, read back exactly; what is not such columns is refused."""

from __future__ import annotations

import json

import numpy as np
import pytest

from nldamp.errors import ConfigError
from nldamp.runtime.record import columns_json, cycle_dtype, from_columns, to_columns


def _rows(n: int) -> np.ndarray:
    rows = np.zeros(n, dtype=cycle_dtype(3))
    rows["cycle"] = np.arange(1, n + 1)
    rows["t"] = rows["cycle"] * 1e-3
    rows["q"] = np.linspace(-1.0, 1.0, 3 * n).reshape(n, 3) / 3.0  # values with every digit
    rows["f_raw"][::3] = np.nan  # a cycle without a sample
    rows["tau"][1::7, 2] = np.inf
    rows["state"], rows["ft"] = "running", "fresh"
    rows["state"][-1] = "stopping"
    return rows


@pytest.mark.parametrize("n", [1, 31, 32, 33, 256])  # around the encoder's block of 32 rows
def test_columns_round_trip_exactly_with_nan_and_inf_as_null(n: int) -> None:
    rows = _rows(n)
    text = columns_json(rows)
    assert json.loads(text) == to_columns(rows)  # blockwise = at once
    back = from_columns(json.loads(text))
    assert back.dtype == rows.dtype
    for name in rows.dtype.names or ():
        want = rows[name]
        if want.dtype.kind == "f":
            want = np.where(np.isfinite(want), want, np.nan)  # ±inf went out as null, as JSON has no inf
        np.testing.assert_array_equal(back[name], want, err_msg=name)


@pytest.mark.parametrize(("change", "says"), [
    (lambda c: c.update(state=["stoppingX", *c["state"][1:]]), "'stoppingX' is not one of"),  # not cut to 8 chars
    (lambda c: c.update(cycle=[2**70, *c["cycle"][1:]]), "history.cycle"),
    (lambda c: c.update(t=[True, *c["t"][1:]]), "history.t: expected numbers or null"),
    (lambda c: c.update(qd=c["qd"][:-1]), r"history.qd: expected 4 values \(one per cycle\), got 3"),
    (lambda c: c.pop("compute"), "history: missing compute"),
], ids=["a state cut to fit", "a cycle beyond 64 bits", "a bool for a number", "a short column", "no compute"])
def test_anything_else_is_refused_with_the_field(change: object, says: str) -> None:
    columns = json.loads(columns_json(_rows(4)))
    change(columns)  # type: ignore[operator]
    with pytest.raises(ConfigError, match=says):
        from_columns(columns)
