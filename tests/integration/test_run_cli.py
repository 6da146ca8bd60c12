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

import nldamp.cli.run as run_cli
from nldamp.app.service import serve
from nldamp.app.spec import JointSpec, LoopSpec, RobotSpec, RunSpec, TaskSpec
from nldamp.cli import main
from nldamp.errors import ConfigError, RunAborted
from nldamp.hal import registry
from nldamp.hal.sim import SimBackend


def _json(capsys: pytest.CaptureFixture[str], argv: list[str]) -> dict[str, object]:
    code = main(argv)
    out = json.loads(capsys.readouterr().out)
    assert code == (1 if out.get("faults") else 0)
    return out  # type: ignore[no-any-return]


def test_lockstep_ideal_run_prints_the_metrics_of_simulate(capsys: pytest.CaptureFixture[str]) -> None:
    run = _json(capsys, ["run", "--backend", "sim", "--lockstep", "--ideal", "--json", "--rate", "1000"])
    assert set(run) == {"cycles", "overruns", "period_error_us", "compute_us", "compiled_cycles", "metrics", "faults"}
    assert run["cycles"] == 1500 and run["overruns"] == 0 and run["faults"] == []
    assert run["compiled_cycles"] > 1400  # type: ignore[operator]  # the compiled usual cycle, on simulate's numbers
    sim = _json(capsys, ["simulate", "--json", "--rate", "1000", "--controller", "nonlinear_damping"])
    expected = sim["controllers"]["nonlinear_damping"]  # type: ignore[index]
    for key, value in expected.items():
        assert run["metrics"][key] == pytest.approx(value, rel=1e-9, abs=1e-9), key  # type: ignore[index]


def test_real_time_run_reports_loop_statistics(capsys: pytest.CaptureFixture[str]) -> None:
    run = _json(capsys, ["run", "--json", "--duration", "0.2", "--controller", "low_damping"])
    assert run["cycles"] == 200
    # the real sensor's run: most cycles the compiled usual cycle's (nldamp/runtime/cycle.py), which the report counts
    assert 100 < run["compiled_cycles"] < 200  # type: ignore[operator]
    for key in ("period_error_us", "compute_us"):
        assert set(run[key]) == {"p50", "p99", "max"}  # type: ignore[arg-type]


def test_human_output_names_the_run(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--lockstep", "--duration", "0.3"]) == 0
    out = capsys.readouterr().out
    assert "lockstep at 1000 Hz" in out and "compute_us" in out and "nonlinear_damping" in out


def test_bad_rate_is_refused(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["run", "--lockstep", "--rate", "3000"]) == 2
    assert "must divide the plant rate" in capsys.readouterr().err


_CAN = ["--backend", "can", "--channel", "vcan0"]


_FLAG_BOUNDS = [
    (["--rt", "--cpu", "100000000000000000000000"], "--cpu (loop.cpu): expected ≥ 0 and ≤ 4095, got 1000000000000000"),
    (["--duration", "1e12"], "--duration (task.duration): expected ≥ 0 and ≤ 3600, got 1000000000000.0"),
    (["--seed", "-1"], "--seed (backend.seed): expected ≥ 0 and ≤ 9223372036854775807, got -1"),
    (["--kv", "1e9"], "--kv (controller.kv): expected ≥ 0 and ≤ 1e+06, got [1000000000.0]"),
    (["--stiffness", "1e12"], "--stiffness (task.stiffness): expected > 0 and ≤ 1e+08"),
    (["--gap", "5"], "--gap (task.gap): expected > 0 and ≤ 2, got 5.0"),
    (["--rate", "20000"], "--rate (loop.rate): expected > 0 and ≤ 10000, got 20000.0"),
    (["--zenoh-listen", "tcp/127.0.0.1:1", "--telemetry-every", "0"],
     "--telemetry-every (telemetry.every): expected ≥ 1 and ≤ 10000, got 0"),
    ([*_CAN, "--nodes", "0,1,2"], "--nodes (robot.joints[0].node): expected ≥ 1 and ≤ 127, got 0"),
    ([*_CAN, "--ati-base", "0x800"], "--ati-base (can.ati_base): expected ≥ 0 and ≤ 127, got 2048"),
    ([*_CAN, "--sensor-bus", "9"], "--sensor-bus (can.sensor_bus): expected ≥ 0 and ≤ 7, got 9"),
    ([*_CAN, "--response-timeout", "1e9"], "--response-timeout (can.response_timeout): expected > 0 and ≤ 10"),
    ([*_CAN, "--bitrate", "1.5"], "--bitrate (can.bitrate): expected an integer, got 1.5"),
]


@pytest.mark.parametrize(("argv", "message"), _FLAG_BOUNDS, ids=[m.split(" ")[0] for _, m in _FLAG_BOUNDS])
def test_each_flag_is_bounded_as_its_config_key_is(argv: list[str], message: str,
                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """The flags' RunSpec goes through the file's keys (nldamp.app.config.spec_problems): refused before anything
    starts, the flag and its key named — not a traceback from the scheduler, not an hour-long trace."""
    assert main(["run", "--lockstep", *argv]) == 2
    out = capsys.readouterr()
    assert message in out.err and out.out == ""


@pytest.mark.parametrize("argv", [["run", "--lockstep", "--duration", "0.01"], ["sim"], ["monitor", "--wait", "0.1"]])
def test_a_robot_id_longer_than_the_configs_is_refused_by_every_command(argv: list[str], tmp_path: Path,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    """64 printable characters, as robot.id: a longer id once reached a fault and lost its record (the file name
    too long); the file says the same bound."""
    assert main([*argv, "--robot", "a" * 65]) == 2
    err = capsys.readouterr().err
    assert "robot id must be one key segment of at most 64 printable characters" in err and "(65 characters)" in err
    path = tmp_path / "long.toml"
    path.write_text(f"[robot]\nid = \"{'a' * 65}\"\n")
    assert main(["config", "check", str(path)]) == 2
    assert "robot.id: expected printable text of at most 64 characters" in capsys.readouterr().err


@pytest.mark.parametrize(("argv", "message"), [
    (["sim", "--seed", "-1"], "--seed (backend.seed): expected ≥ 0"),
    (["sim", "--gap", "5"], "--gap (task.gap): expected > 0 and ≤ 2"),
    (["simulate", "--duration", "1e12"], "--duration (task.duration): expected ≥ 0 and ≤ 3600"),
])
def test_the_other_commands_flags_are_bounded_too(argv: list[str], message: str,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    assert message in capsys.readouterr().err


def test_a_run_that_aborts_after_a_latched_fault_exits_1_with_both_kept(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                                        capsys: pytest.CaptureFixture[str]) -> None:
    """Links of 1e-4 kg (which `config check` refuses: a mass ≥ 0.1 kg and a stop that brakes) given as a spec: the
    arm trips velocity_limit, the safe stop throws the plant, the loop aborts (INTERNAL). The run did start and ends
    with faults latched and recorded: exit 1, not the 2 of a refused input."""
    light = RunSpec(robot=RobotSpec(joints=tuple(JointSpec(1e-4, 0.5) for _ in range(3))),
                    task=TaskSpec(duration=0.5), loop=LoopSpec(lockstep=True))
    with pytest.raises(RunAborted, match=r"with fault velocity_limit latched .*the plant diverged"):
        serve(light, None, tmp_path)
    assert sorted(p.name.split("-")[2] for p in (tmp_path / "faults").iterdir()) == ["internal", "velocity_limit"]
    monkeypatch.setattr(run_cli, "run_spec", lambda args: light)  # (the flags cannot say such an arm)
    assert main(["run", "--state-dir", str(tmp_path)]) == 1
    assert "the run aborted" in capsys.readouterr().err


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
