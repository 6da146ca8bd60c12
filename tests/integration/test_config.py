"""`nldamp run --config FILE`: the examples in deploy/ are `nldamp config example`'s output and pass
`config check`; bad files fail before anything starts, each problem named; a config run is the
flags' run; its limits apply; SIGHUP reloads what may change live and says what needs a restart."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import pytest

from nldamp.app.config import example, load, parse
from nldamp.errors import ConfigError
from nldamp.model.planar import PAPER_ARM, PlanarArm
from tests.integration._zenoh import ANY_PORT, REPO, process_endpoint


def _nldamp(*args: str, **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "nldamp.cli", *args], capture_output=True, text=True, cwd=REPO,
                          timeout=120, **kw)  # type: ignore[call-overload]


@pytest.mark.parametrize("backend", ["sim", "zenoh", "can"])
def test_the_examples_in_deploy_are_what_config_example_writes_and_pass_the_check(backend: str) -> None:
    path = REPO / "deploy" / f"nldamp-{backend}.toml"
    assert path.read_text() == example(backend) == _nldamp("config", "example", "--backend", backend).stdout
    out = _nldamp("config", "check", str(path))
    assert out.returncode == 0 and f"backend {backend}" in out.stdout, out.stderr
    assert load(path).get("backend", "kind") == backend


BAD = [  # (TOML, the message) — each fails with its key, its value and what is allowed
    ("[nonsense]\nx = 1", "[nonsense]: unknown table (allowed: robot, backend"),
    ("[robot]\nmass = [1.0]", "robot.mass: unknown key (allowed: id, model, urdf, tool_frame, masses"),
    ("[robot]\nmodel = \"sdf\"", "robot.model: 'sdf' is not one of planar, urdf"),
    ("[robot]\nlengths = [1.0, 0.8]", "robot.lengths: expected 3 values (one per joint), got 2"),
    ("[backend]\nkind = \"ros\"", "backend.kind: 'ros' is not one of sim, zenoh, can"),
    ("[controller]\nkv = [-20.0]", "controller.kv: expected ≥ 0, got [-20.0]"),
    ("[controller]\nsigma = [0.3, 0.3]", "controller.sigma: expected 1 or 3 values (x, y, φ), got 2"),
    ("[controller]\npreset = \"pid\"", "controller.preset: 'pid' is not one of high_damping"),
    ("[task]\nforce = 0", "task.force: expected > 0, got 0"),
    ("[task]\nstiffness = -1.0", "task.stiffness: expected > 0, got -1.0"),
    ("[controller]\nhorizon = [0.01]", "controller.horizon: a gain of the improved law, not of preset "
                                       "'nonlinear_damping'"),
    ("[task]\nforce = \"20 N\"", "task.force: expected a number, got '20 N'"),
    ("[limits]\ntau_max = [100.0, 100.0]", "limits.tau_max: expected 3 values (one per joint), got 2"),
    ("[limits]\nq_min = [0.0, 0.0, 0.0]\nq_max = [1.0, 0.0, 1.0]",
     "limits.q_min[1] = 0.0 is not below limits.q_max[1]"),
    ("[loop]\nrate = -1000", "loop.rate: expected > 0, got -1000"),
    ("[loop]\nrt = \"yes\"", "loop.rt: expected true or false, got 'yes'"),
    ("[backend]\nkind = \"can\"\n[loop]\nlockstep = true", "loop.lockstep: a real CAN bus runs in real time"),
    ("[can]\nnodes = [1, 2]", "can.nodes: expected 3 values (one per joint), got 2"),
    ("[can]\nchannels = []", "can.channels: expected a list of strings, got []"),
    ("[telemetry]\nenabled = true", "telemetry.enabled: needs telemetry.listen (a loopback endpoint) or zenoh.config"),
    ("[telemetry]\nenabled = true\nlisten = \"tcp/0.0.0.0:7448\"",
     "telemetry.listen: 'tcp/0.0.0.0:7448' is not a loopback"),
    ("[telemetry]\nevery = 0", "telemetry.every: expected ≥ 1, got 0"),
    ("[logging]\nlevel = \"loud\"", "logging.level: 'loud' is not one of debug, info, warning, error"),
]


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m.split(":")[0] for _, m in BAD])
def test_a_bad_config_fails_with_its_key_value_and_what_is_allowed(text: str, message: str, tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        parse(tomllib.loads(text), "bad.toml")
    assert message in str(err.value)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = _nldamp("config", "check", str(path))
    assert out.returncode == 2 and message in out.stderr and out.stdout == ""


def test_every_problem_is_reported_at_once_and_files_that_are_not_toml_are_refused(tmp_path: Path) -> None:
    with pytest.raises(ConfigError) as err:
        parse(tomllib.loads("[task]\nforce = -1\n[loop]\nrate = 0\nspeed = 2"))
    text = str(err.value)
    assert "3 problems" in text and "task.force" in text and "loop.rate" in text and "loop.speed" in text
    bad = tmp_path / "x.toml"
    bad.write_text("[task\nforce = 1")
    with pytest.raises(ConfigError, match="not TOML"):
        load(bad)
    with pytest.raises(ConfigError, match="cannot read"):
        load(tmp_path / "missing.toml")


def _config(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "run.toml"
    path.write_text(extra)
    return path


def test_a_config_run_is_the_flags_run_and_nothing_starts_beside_other_flags(tmp_path: Path) -> None:
    path = _config(tmp_path, "[backend]\nideal = true\n[task]\nduration = 0.3\n[loop]\nlockstep = true\nrt = false\n")
    got = _nldamp("run", "--config", str(path), "--json")
    flags = _nldamp("run", "--backend", "sim", "--ideal", "--lockstep", "--duration", "0.3", "--json")
    assert got.returncode == 0 and flags.returncode == 0, got.stderr
    assert json.loads(got.stdout)["metrics"] == json.loads(flags.stdout)["metrics"]
    both = _nldamp("run", "--config", str(path), "--rate", "500")
    assert both.returncode == 2 and "drop --rate" in both.stderr


def test_the_configs_limits_apply(tmp_path: Path) -> None:
    path = _config(tmp_path, "[backend]\nideal = true\n[task]\nduration = 0.5\n[loop]\nlockstep = true\nrt = false\n"
                             "[limits]\nmax_force = 30.0\n")  # the nonlinear controller's impact peaks at 58 N
    got = _nldamp("run", "--config", str(path), "--json")
    assert got.returncode == 1
    assert [f["code"] for f in json.loads(got.stdout)["faults"]] == ["force_limit"]


def test_sighup_reloads_the_telemetry_rate_and_log_level_and_says_what_needs_a_restart(tmp_path: Path) -> None:
    import socket
    import threading

    from nldamp.hal.zenoh.session import open_session
    from nldamp.remote.telemetry import decode_telemetry, telemetry_key

    base = f"[backend]\nideal = true\n[telemetry]\nenabled = true\nlisten = \"{ANY_PORT}\"\n"
    path = _config(tmp_path, base + "every = 10\n")
    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify.bind(str(tmp_path / "notify"))
    notify.settimeout(120)
    proc = subprocess.Popen([sys.executable, "-m", "nldamp.cli", "run", "--config", str(path)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={"NOTIFY_SOCKET": str(tmp_path / "notify"), "PATH": "/usr/bin:/bin"})
    err: list[str] = []
    reader = threading.Thread(target=lambda: err.extend(proc.stderr or []), daemon=True)
    reader.start()
    cycles: list[int] = []
    z = open_session(connect=process_endpoint(proc))
    sub = z.declare_subscriber(telemetry_key("arm"), lambda s: cycles.append(decode_telemetry(
        s.payload.to_bytes())["cycle"]))

    def wait(what: object, timeout: float = 30.0) -> None:
        end = time.monotonic() + timeout
        while not what():  # type: ignore[operator]
            assert time.monotonic() < end and proc.poll() is None, "".join(err)
            time.sleep(0.02)

    try:
        assert notify.recv(4096).startswith(b"READY=1")  # running
        wait(lambda: len(cycles) >= 5)
        assert all(b - a == 10 for a, b in zip(cycles[-4:], cycles[-3:], strict=False))
        path.write_text(base.replace("[telemetry]", "[controller]\npreset = \"high_damping\"\n[telemetry]")
                        + "every = 2\n[logging]\nlevel = \"debug\"\n")
        proc.send_signal(signal.SIGHUP)
        wait(lambda: any("reloaded" in line for line in err))
        n = len(cycles)
        wait(lambda: len(cycles) >= n + 5)
        assert all(b - a == 2 for a, b in zip(cycles[-4:], cycles[-3:], strict=False))  # the new rate, live
        path.write_text("[task]\nforce = -5\n")  # a broken file: refused, the service runs on
        proc.send_signal(signal.SIGHUP)
        wait(lambda: any("reload refused" in line for line in err))
        proc.send_signal(signal.SIGTERM)
        proc.wait(timeout=30)
    finally:
        proc.kill()
        sub.undeclare()  # type: ignore[no-untyped-call]
        z.close()  # type: ignore[no-untyped-call]
        notify.close()
    reader.join(timeout=5)
    text = "".join(err)
    assert "these take a restart (nothing that moves the robot changes live): controller.preset" in text
    assert "running on as before" in text and "task.force" in text

def _urdf(arm: PlanarArm) -> str:
    """The planar point-mass arm as a URDF: joints about z, each mass at its link's end, a tool frame."""
    links, joints, parent, offset = ['<link name="base"/>'], [], "base", 0.0
    zero = 'ixx="0" ixy="0" ixz="0" iyy="0" iyz="0" izz="0"'
    for i, (m, ln) in enumerate(zip(arm.masses, arm.lengths, strict=True), start=1):
        links.append(f'<link name="link{i}"><inertial><origin xyz="{ln} 0 0"/><mass value="{m}"/>'
                     f'<inertia {zero}/></inertial></link>')
        joints.append(f'<joint name="joint{i}" type="revolute"><parent link="{parent}"/><child link="link{i}"/>'
                      f'<origin xyz="{offset} 0 0"/><axis xyz="0 0 1"/>'
                      f'<limit lower="-3.14" upper="3.14" effort="1e4" velocity="5"/></joint>')
        parent, offset = f"link{i}", ln
    links.append('<link name="tool"/>')
    joints.append(f'<joint name="tool_joint" type="fixed"><parent link="{parent}"/><child link="tool"/>'
                  f'<origin xyz="{offset} 0 0"/></joint>')
    return '<?xml version="1.0"?>\n<robot name="paper_arm">\n' + "\n".join(links + joints) + "\n</robot>\n"


def test_a_urdf_arm_through_pinocchio_runs_as_the_closed_form_one(tmp_path: Path) -> None:
    pytest.importorskip("pinocchio")
    urdf = tmp_path / "arm.urdf"
    urdf.write_text(_urdf(PAPER_ARM))
    common = "[backend]\nideal = true\n[task]\nduration = 0.3\n[loop]\nlockstep = true\nrt = false\n"
    runs = []
    for robot in ("", f'[robot]\nmodel = "urdf"\nurdf = "{urdf}"\ntool_frame = "tool"\n'):
        got = _nldamp("run", "--config", str(_config(tmp_path, robot + common)), "--json")
        assert got.returncode == 0, got.stderr
        runs.append(json.loads(got.stdout)["metrics"])
    assert runs[1] == pytest.approx(runs[0], rel=1e-9)
    with pytest.raises(ConfigError, match=r"robot\.urdf: cannot load URDF"):
        parse(tomllib.loads(f'[robot]\nmodel = "urdf"\nurdf = "{tmp_path / "none.urdf"}"'))
    with pytest.raises(ConfigError, match="tool frame 'tcp' not in the model"):
        parse(tomllib.loads(f'[robot]\nmodel = "urdf"\nurdf = "{urdf}"\ntool_frame = "tcp"'))
    with pytest.raises(ConfigError, match=r"robot\.urdf: model = urdf needs the URDF file's path"):
        parse(tomllib.loads('[robot]\nmodel = "urdf"'))
