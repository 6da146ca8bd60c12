"""Small validators that turn bad parameters into ConfigError messages naming the fix."""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nldamp.errors import ConfigError


def axis_vector(name: str, value: ArrayLike, n: int, *, low: float | None = None,
                strict: bool = False) -> NDArray[np.float64]:
    """Broadcast a scalar or length-n sequence to a read-only float vector and range-check it.

    ``low`` is the bound; ``strict`` makes it exclusive (value must be > low, not >= low).
    """
    try:
        arr = np.array(np.broadcast_to(np.asarray(value, dtype=float), (n,)), dtype=float)
    except (ValueError, TypeError):
        raise ConfigError(f"{name} must be a number or {n} numbers, got {value!r}", name) from None
    if not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be finite, got {arr.tolist()}", name)
    if low is not None:
        bad = arr <= low if strict else arr < low
        if np.any(bad):
            op = ">" if strict else ">="
            raise ConfigError(f"{name} must be {op} {low:g} on every axis, got {arr.tolist()}", name)
    arr.setflags(write=False)
    return arr


def positive(name: str, value: float) -> float:
    """A finite scalar > 0."""
    v = float(value)
    if not np.isfinite(v) or v <= 0.0:
        raise ConfigError(f"{name} must be > 0, got {value!r}", name)
    return v


def nonnegative(name: str, value: float) -> float:
    """A finite scalar ≥ 0."""
    v = float(value)
    if not np.isfinite(v) or v < 0.0:
        raise ConfigError(f"{name} must be ≥ 0, got {value!r}", name)
    return v


def whole(name: str, value: object, low: int = 0) -> int:
    """An integer ≥ low (bools and floats refused: 2.5 samples or True periods are mistakes)."""
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < low:
        raise ConfigError(f"{name} must be a whole number ≥ {low}, got {value!r}", name)
    return int(value)
