"""`nldamp run --backend sim` and the backend registry."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from nldamp.cli import main
from nldamp.errors import ConfigError
from nldamp.hal import registry
from nldamp.hal.sim import SimBackend


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict[str, object]:
    code = main(argv)
    out = json.loads(capsys.readouterr().out)
    assert code == (1 if out.get("faults") else 0)
    return out  # type: ignore[no-any-return]


def test_lockstep_ideal_run_prints_the_metrics_of_simulate(capsys: pytest.CaptureFixture[str]) -> None:
    run = _json(capsys, ["run", "--backend", "sim", "--lockstep", "--ideal", "--json", "--rate", "1000"])
    assert set(run) == {"cycles", "overruns", "period_error_us", "compute_us", "metrics", "faults"}
    assert run["cycles"] == 1500 and run["overruns"] == 0 and run["faults"] == []
    sim = _json(capsys, ["simulate", "--json", "--rate", "1000", "--controller", "nonlinear_damping"])
    expected = sim["controllers"]["nonlinear_damping"]  # type: ignore[index]
    for key, value in expected.items():
        assert run["metrics"][key] == pytest.approx(value, rel=1e-9, abs=1e-9), key  # type: ignore[index]


def test_real_time_run_reports_loop_statistics(capsys: pytest.CaptureFixture[str]) -> None:
    run = _json(capsys, ["run", "--json", "--duration", "0.2", "--controller", "low_damping"])
    assert run["cycles"] == 200
    for key in ("period_error_us", "compute_us"):
        assert set(run[key]) == {"p50", "p99", "max"}  # type: ignore[arg-type]


def test_human_output_names_the_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--lockstep", "--duration", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "lockstep at 1000 Hz" in out and "compute_us" in out and "nonlinear_damping" in out


def test_bad_rate_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--lockstep", "--rate", "3000"]) == 2
    assert "must divide the plant rate" in capsys.readouterr().err


def test_registry_lists_and_loads_backends() -> None:
    assert "sim" in registry.available()
    assert registry.get("sim") is SimBackend
    with pytest.raises(ConfigError, match=r"unknown backend 'nope'; available: .*sim"):
        registry.get("nope")


def test_third_party_backends_come_from_entry_points(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """A package that declares an `nldamp.backends` entry point is found (a real dist-info on sys.path)."""
    (tmp_path / "thirdparty_backend.py").write_text("class Backend:\n    @classmethod\n    def open(cls, **o):\n"
                                                    "        return ('robot', 'sensor')\n")
    dist = tmp_path / "thirdparty_backend-1.0.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: thirdparty-backend\nVersion: 1.0\n")
    (dist / "entry_points.txt").write_text("[nldamp.backends]\nacme = thirdparty_backend:Backend\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    assert "acme" in registry.available()
    assert registry.get("acme").open() == ("robot", "sensor")
    sys.modules.pop("thirdparty_backend", None)


def test_sigterm_leaves_the_loop_stops_the_arm_and_exits_0(tmp_path: Path) -> None:
    """docs/architecture.md, the fault table: SIGTERM — leave the loop, command the safe state, close the backends,
    exit 0. The signal goes once the loop runs (READY=1 on the notify socket, sent at its first running cycle);
    lockstep, so that no deadline can be missed before it and exit 0 is the one right outcome."""
    path = str(tmp_path / "notify")
    with socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM) as sock:
        sock.bind(path)
        sock.settimeout(0.1)
        proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "run", "--lockstep", "--duration", "600",
                                 "--ideal", "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                                env={**os.environ, "NOTIFY_SOCKET": path})
        try:
            got: list[str] = []
            end = time.monotonic() + 120  # a bound on a hang (a cold numba cache compiles first)
            while not any("READY=1" in m for m in got):
                assert time.monotonic() < end and proc.poll() is None, got
                with contextlib.suppress(TimeoutError):
                    got.append(sock.recv(4096).decode())
            proc.send_signal(signal.SIGTERM)
            out, err = proc.communicate(timeout=60)
            with contextlib.suppress(TimeoutError):
                got.append(sock.recv(4096).decode())
        finally:
            proc.kill()
    assert proc.returncode == 0, err
    report = json.loads(out)
    assert report["faults"] == [] and 0 < report["cycles"] < 600_000
    assert any(m.startswith("STOPPING=1") for m in got), got


def test_can_backend_needs_a_channel(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--backend", "can", "--rate", "500"]) == 2
    assert "--backend can needs --channel" in capsys.readouterr().err


def test_can_backend_refuses_an_overloaded_bus_before_opening_it(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--backend", "can", "--channel", "nosuchcan0", "--rate", "1000"]) == 2
    assert "134.0 %" in capsys.readouterr().err
