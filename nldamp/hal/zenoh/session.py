"""Zenoh sessions that stay on loopback unless told otherwise (docs/zenoh.md: Zenoh's default
config scouts by multicast and listens on every interface)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import zenoh

from nldamp.errors import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


def loopback_config(listen: str | None = None, connect: str | None = None) -> dict[str, Any]:
    """A peer that listens on and/or connects to the given endpoints only; no scouting."""
    for name, ep in (("listen", listen), ("connect", connect)):
        if ep is not None and not ep.startswith(("tcp/127.", "tcp/[::1]", "tcp/localhost", "tls/", "quic/", "unix")):
            raise ConfigError(f"--{name} {ep!r} is not a loopback endpoint (tcp/127.0.0.1:PORT): anything else "
                              f"needs a Zenoh config file (--zenoh-config), which says so on purpose")
    cfg: dict[str, Any] = {"mode": "peer", "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
                           "listen": {"endpoints": [listen] if listen else []}}
    if connect:  # retry soon: a monitor or controller started before its peer attaches within 0.1–1 s
        cfg["connect"] = {"endpoints": [connect],
                          "retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}}
    return cfg


def open_session(listen: str | None = None, connect: str | None = None,
                 config_file: str | None = None) -> zenoh.Session:
    """A session from a Zenoh config file if given (anything goes there), else loopback only."""
    if config_file is not None:
        path = Path(config_file)
        if not path.is_file():
            raise ConfigError(f"Zenoh config file {config_file!r} does not exist")
        cfg = zenoh.Config.from_file(str(path))
        if listen:
            cfg.insert_json5("listen/endpoints", json.dumps([listen]))
        if connect:
            cfg.insert_json5("connect/endpoints", json.dumps([connect]))
    else:
        cfg = zenoh.Config.from_json5(json.dumps(loopback_config(listen, connect)))
    try:
        return zenoh.open(cfg)
    except zenoh.ZError as exc:
        raise ConfigError(f"cannot open a Zenoh session (listen {listen}, connect {connect}): {exc}") from exc
