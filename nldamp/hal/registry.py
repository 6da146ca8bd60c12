"""Backends by name: built-ins imported lazily, third-party ones through entry points.

A backend is a class with ``open(**options) -> (Robot, ForceSensor)``. A package adds one by
declaring an entry point in the group ``nldamp.backends``::

    [project.entry-points."nldamp.backends"]
    mybus = "mypkg.backend:MyBackend"
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from typing import Any, Protocol

from nldamp.errors import ConfigError
from nldamp.hal.base import ForceSensor, Robot

GROUP = "nldamp.backends"

#: name → "module:attribute"; imported only when asked for
BUILTIN: dict[str, str] = {
    "sim": "nldamp.hal.sim:SimBackend",
    "can": "nldamp.hal.can.backend:CanBackend",
    "zenoh": "nldamp.hal.zenoh.backend:ZenohBackend",
}


class Backend(Protocol):
    @classmethod
    def open(cls, **options: Any) -> tuple[Robot, ForceSensor]: ...


def check_options(backend: str, options: dict[str, Any], known: set[str]) -> None:
    """Refuse (ConfigError) options a backend does not take, naming the ones it does."""
    unknown = set(options) - known
    if unknown:
        raise ConfigError(f"unknown {backend} backend option(s) {sorted(unknown)}; known: {sorted(known)}")


def _load(target: str) -> Any:
    module, _, attr = target.partition(":")
    return getattr(importlib.import_module(module), attr)


def available() -> list[str]:
    """Names of every backend: built-in and installed through entry points."""
    return sorted({*BUILTIN, *(ep.name for ep in entry_points(group=GROUP))})


def get(name: str) -> type[Backend]:
    """The backend class registered as ``name``."""
    if name in BUILTIN:
        return _load(BUILTIN[name])  # type: ignore[no-any-return]
    for ep in entry_points(group=GROUP):
        if ep.name == name:
            return ep.load()  # type: ignore[no-any-return]
    raise ConfigError(f"unknown backend {name!r}; available: {', '.join(available())}")
