"""Zenoh sessions that stay on loopback unless told otherwise (docs/zenoh.md: Zenoh's default
config scouts by multicast and listens on every interface)."""

from __future__ import annotations

import ipaddress
import json
import time
from pathlib import Path
from typing import Any

import zenoh

from nldamp.errors import ConfigError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
#: the IP transports of Zenoh whose endpoints :func:`is_loopback` judges
IP_PROTOCOLS = ("tcp", "udp", "tls", "quic")


def is_loopback(endpoint: str) -> bool:
    """Whether a Zenoh endpoint (``proto/host:port``, optionally ``?metadata`` / ``#config``) stays on this
    machine: an IP transport (:data:`IP_PROTOCOLS`) to 127.0.0.0/8, [::1] or the name ``localhost``.

    The host is parsed, not matched by prefix: ``tcp/127.0.0.1.example.com:7447`` or ``tcp/localhost.evil:7447``
    are names a resolver sends anywhere, ``tls/0.0.0.0:7447`` listens on every interface. Anything else (another
    address, a name, another transport) needs a Zenoh config file, which says so on purpose.
    """
    proto, sep, address = endpoint.partition("/")
    address = address.split("?", 1)[0].split("#", 1)[0]
    if not sep or proto not in IP_PROTOCOLS:
        return False
    host, sep, port = address.rpartition(":")
    if not sep or not port.isascii() or not port.isdigit() or int(port) > 65535:
        return False
    if host.startswith("[") and host.endswith("]"):
        host = host[1:-1]
        if "%" in host:  # a scope id: an interface named by the peer, not the loopback address alone
            return False
    elif ":" in host:  # an IPv6 address must be bracketed before its port
        return False
    if host.lower() == "localhost":
        return True
    try:
        ip = ipaddress.ip_address(host)
    except ValueError:  # a name (or a shorthand such as 127.1, which resolvers read differently)
        return False
    return ip.is_loopback


def check_loopback(option: str, endpoint: str) -> str:
    """``endpoint`` if :func:`is_loopback`, else a ConfigError naming ``option`` (e.g. ``--listen``)."""
    if not is_loopback(endpoint):
        raise ConfigError(f"{option} {endpoint!r} is not a loopback endpoint (tcp, udp, tls or quic to 127.0.0.0/8, "
                          f"[::1] or localhost, with a port): anything else needs a Zenoh config file "
                          f"(--zenoh-config), which says so on purpose")
    return endpoint


def loopback_config(listen: str | None = None, connect: str | None = None) -> dict[str, Any]:
    """A peer that listens on and/or connects to the given endpoints only; no scouting."""
    for name, ep in (("listen", listen), ("connect", connect)):
        if ep is not None:
            check_loopback(f"--{name}", ep)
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


def wait_for_peer(session: zenoh.Session, timeout: float) -> bool:
    """Whether ``session`` is connected to another peer or a router, waiting up to ``timeout`` [s] for it (a
    session opens whether or not anything answers at its endpoint, and keeps trying)."""
    end = time.monotonic() + timeout
    while not (session.info.peers_zid() or session.info.routers_zid()):
        if time.monotonic() >= end:
            return False
        time.sleep(0.02)
    return True
