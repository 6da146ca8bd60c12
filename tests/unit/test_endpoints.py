"""The one loopback check of Zenoh endpoints (nldamp.hal.zenoh.session.is_loopback), and every place that uses it:
the sessions, the config file's telemetry.listen and `nldamp run --zenoh-listen`. Nothing is opened."""

from __future__ import annotations

import tomllib

import pytest

from nldamp.app.config import parse
from nldamp.cli import main
from nldamp.errors import ConfigError
from nldamp.hal.zenoh.session import is_loopback, loopback_config

LOOPBACK = ["tcp/127.0.0.1:7447", "tcp/127.8.9.10:1", "tcp/[::1]:7447", "tcp/localhost:7447", "udp/127.0.0.1:7447",
            "tls/localhost:7447", "quic/[::1]:7447", "tcp/127.0.0.1:7447#iface=lo", "tcp/127.0.0.1:0"]
NOT_LOOPBACK = [
    "tls/0.0.0.0:7447", "quic/0.0.0.0:7447", "tcp/0.0.0.0:7447", "tcp/[::]:7447",  # every interface
    "tcp/10.0.0.7:7447", "tcp/[::ffff:127.0.0.1]:7447",  # another address; a v4-mapped one goes out as IPv6
    "tcp/127.0.0.1.example.com:7447", "tcp/localhost.example.com:7447", "tcp/127.evil:7447",  # names that look local
    "tcp/127.1:7447",  # a shorthand a resolver may read as anything
    "tcp/[::1%eth0]:7447", "tcp/::1:7447",  # a scope id; an unbracketed IPv6 address
    "tcp/127.0.0.1", "tcp/127.0.0.1:99999", "tcp/localhost:٧٤٤٧",  # no port, or not a port
    "unixsock-stream//tmp/zenoh.sock", "serial//dev/ttyS0", "TCP/127.0.0.1:7447", "127.0.0.1:7447", "",
]


@pytest.mark.parametrize("endpoint", LOOPBACK)
def test_loopback_endpoints_are_accepted(endpoint: str) -> None:
    assert is_loopback(endpoint)
    assert loopback_config(listen=endpoint)["listen"]["endpoints"] == [endpoint]


@pytest.mark.parametrize("endpoint", NOT_LOOPBACK)
def test_anything_else_is_refused_by_the_sessions(endpoint: str) -> None:
    assert not is_loopback(endpoint)
    with pytest.raises(ConfigError, match="is not a loopback endpoint"):
        loopback_config(connect=endpoint)


@pytest.mark.parametrize("endpoint", ["tls/0.0.0.0:7448", "quic/0.0.0.0:7448", "tcp/localhost.example.com:7448"])
def test_the_config_files_telemetry_listen_is_refused_unless_loopback(endpoint: str) -> None:
    text = f'[telemetry]\nenabled = true\nlisten = "{endpoint}"'
    with pytest.raises(ConfigError, match=f"telemetry.listen: '{endpoint}' is not a loopback endpoint"):
        parse(tomllib.loads(text), "bad.toml")
    parse(tomllib.loads(text.replace(endpoint, "udp/127.0.0.1:7448")), "good.toml")  # the same check accepts this


def test_run_refuses_a_zenoh_listen_that_is_not_loopback_before_anything_opens(
        capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--lockstep", "--ideal", "--zenoh-listen", "tls/0.0.0.0:7448"]) == 2
    out, err = capsys.readouterr()
    assert "--zenoh-listen 'tls/0.0.0.0:7448' is not a loopback endpoint" in err
    assert out == ""  # no run: nothing was printed
