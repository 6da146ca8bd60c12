"""The key checker of the config file (nldamp.app.config): a :class:`Key` says a key's type, default, bounds and
meaning; :func:`check` finds the problem with one value, :func:`table` fills a table's defaults and lists its
problems. Every message names the key, quotes the value (cut short) and says what is allowed."""

from __future__ import annotations

import math
from collections.abc import Collection
from dataclasses import dataclass
from typing import Any

MAX_TEXT = 256  #: the longest string a key takes (a path: 4096)


def show(v: Any) -> str:
    """A value as an error message quotes it: its repr, cut short (a hostile file may hold megabytes)."""
    text = repr(v)
    return text if len(text) <= 80 else text[:77] + "…"


@dataclass(frozen=True)
class Key:
    kind: str  #: str, bool, int, float, ints, floats, strs
    default: Any  #: None: optional, absent unless given
    help: str
    choices: tuple[Any, ...] = ()
    low: float | None = None  #: lower bound of a number (each element of a list)
    above: bool = False  #: the bound is strict
    per_joint: bool = False  #: a list with one value per joint
    high: float | None = None  #: upper bound (inclusive)
    sizes: tuple[int, ...] = ()  #: the lengths a list may have (empty: any; per_joint: one per joint)
    hex: bool = False  #: written in hex in examples
    axes: str = "x, y, φ"  #: what the values of a list of ``sizes`` are
    required: bool = False  #: no default: must be given
    max_len: int = MAX_TEXT  #: the longest string (str, strs)


def check(where: str, k: Key, v: Any, n: int) -> str | None:
    """The problem with value v of key k, or None."""
    def bad(expected: str) -> str:
        return f"{where}: expected {expected}, got {show(v)}"

    scalar: dict[str, type | tuple[type, ...]] = {"str": str, "bool": bool, "int": int, "float": (int, float)}
    if k.kind in scalar:
        if (isinstance(v, bool) and k.kind != "bool") or not isinstance(v, scalar[k.kind]):
            return bad({"str": "a string", "bool": "true or false", "int": "an integer",
                        "float": "a number"}[k.kind])
        items: list[Any] = [v]
    else:
        lists: dict[str, type | tuple[type, ...]] = {"ints": int, "floats": (int, float), "strs": str}
        item = lists[k.kind]
        if not isinstance(v, list) or not v or any(isinstance(x, bool) or not isinstance(x, item) for x in v):
            return bad({"ints": "a list of integers", "floats": "a list of numbers", "strs": "a list of strings"}
                       [k.kind])
        if k.per_joint and len(v) != n:
            return f"{where}: expected {n} values (one per joint), got {len(v)}: {show(v)}"
        if k.sizes and len(v) not in k.sizes:
            run = k.sizes == tuple(range(k.sizes[0], k.sizes[-1] + 1))
            sizes = f"{k.sizes[0]} to {k.sizes[-1]}" if len(k.sizes) > 2 and run else \
                ", ".join(map(str, k.sizes[:-1])) + f" or {k.sizes[-1]}" if len(k.sizes) > 1 else str(k.sizes[0])
            return f"{where}: expected {sizes} values ({k.axes}), got {len(v)}: {show(v)}"
        items = v
    if k.choices and v not in k.choices:
        return f"{where}: {show(v)} is not one of {', '.join(map(str, k.choices))}"
    if k.kind in ("str", "strs") and any(len(x) > k.max_len or not x.isprintable() for x in items):
        return bad(f"printable text of at most {k.max_len} characters")
    if k.kind in ("int", "float", "ints", "floats"):
        for x in items:
            x = float(x)
            if not math.isfinite(x):
                return bad("finite numbers")
            too_low = k.low is not None and (x <= k.low if k.above else x < k.low)
            if too_low or (k.high is not None and x > k.high):
                def num(b: float) -> str:
                    return str(int(b)) if k.kind in ("int", "ints") else f"{b:g}"
                low = "" if k.low is None else f"{'> ' if k.above else '≥ '}{num(k.low)}"
                high = "" if k.high is None else f"≤ {num(k.high)}"
                return bad(" and ".join(b for b in (low, high) if b))
    return None


def table(where: str, keys: dict[str, Key], given: dict[str, Any], n: int, defaults: dict[str, Any],
           errors: list[str]) -> dict[str, Any]:
    """A table's values, ``defaults`` (else the keys') for those not given; its problems added to ``errors``."""
    for name in given:
        if name not in keys:
            errors.append(f"{where}.{name}: unknown key (allowed: {', '.join(keys)})")
    values: dict[str, Any] = {}
    for name, k in keys.items():
        if name in given:
            problem = check(f"{where}.{name}", k, given[name], n)
            if problem:
                errors.append(problem)
            values[name] = given[name]
        elif k.required:
            errors.append(f"{where}.{name}: missing ({k.help})")
            values[name] = None
        else:
            values[name] = defaults.get(name, k.default)
    return values


#: the config key of each parameter a part of the run names in its ConfigError (its ``param``): a cross-check's
#: error is headed by the key the user set, not by the table
PARAM_KEYS = {
    "q0": "task.q0", "gap": "task.gap", "force": "task.force", "direction": "task.direction", "variant": "task.variant",
    "k_f": "task.stiffness", "duration": "task.duration", "rate": "loop.rate",
    **{g: f"controller.{g}" for g in ("ka", "kv", "alpha", "sigma", "horizon")},
    **{k: "robot.joints" for k in ("q_min", "q_max", "qd_max", "tau_max", "stop_damping")},
    **{k: f"limits.{k}" for k in ("max_force", "max_moment", "overshoot_margin")},
    "direction_cone [rad]": "limits.direction_cone",
    **{k: f"sensor.{k}" for k in ("noise_std", "accel_psd", "tool_mass")},
}


def keyed(exc: Exception, fallback: str, given: Collection[str] = ()) -> str:
    """``exc`` as a config file's error: headed by the key of the parameter it names (:data:`PARAM_KEYS`), else by
    ``fallback``; ``given``: the keys the file set ("task.duration": a duration too short is the file's duration,
    else the rate's, whose one period is longer than the default duration)."""
    param = getattr(exc, "param", None)
    where = PARAM_KEYS.get(param, fallback) if isinstance(param, str) else fallback
    if param == "duration" and "task.duration" not in given:
        where = "loop.rate"
    return f"{where}: {exc}"
