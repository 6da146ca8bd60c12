"""`nldamp run --config FILE`: the examples in deploy/ are `nldamp config example`'s output and pass
`config check`; bad files fail before anything starts, each problem named; a config run is the
flags' run; its limits apply; SIGHUP reloads what may change live and says what needs a restart."""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import time
import tomllib
from pathlib import Path

import numpy as np
import pytest

from nldamp.app.build import open_session
from nldamp.app.config import example, load, parse
from nldamp.cli import main
from nldamp.errors import ConfigError
from nldamp.model.planar import PAPER_ARM, PlanarArm
from nldamp.model.robots import robot_spec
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


def _joints(last: str) -> str:
    """Three joints, the last with ``last`` added."""
    return "".join(f"[[robot.joints]]\nmass = 1.0\nlength = 0.5\nname = \"j{i}\"\n" for i in range(2)) + \
        f"[[robot.joints]]\nmass = 1.0\nlength = 0.5\n{last}\n"


_UR5 = "[robot]\narm = \"ur5\"\n"
_UR5_URDF = str(robot_spec("ur5").urdf_path())


def _ur5_joints(k: int, extra: str, joints: int = 6) -> str:
    """The UR5 with ``joints`` joint tables, joint ``k``'s with ``extra``."""
    return _UR5 + "".join(f"[[robot.joints]]\nnode = {i + 1}\n{extra if i == k else ''}\n" for i in range(joints))


SE3_BAD = [  # an SE(3) arm's file: the planar arm's keys refused, the URDF's limits only narrowed
    ("[robot]\narm = \"ur3\"", "robot.arm: 'ur3' is not one of paper, ur5, panda, urdf"),
    (_UR5 + "gravity = 9.81", "robot.gravity: the planar arm's; arm = ur5 is in SE(3)"),
    (_UR5 + "model = \"urdf\"", "robot.model: the planar arm's; arm = ur5 is in SE(3)"),
    (_UR5 + "tool_frame = \"tool0\"", "robot.tool_frame: arm = ur5 brings its own URDF, tool frame and locked "
                                      "joints (nldamp.model.robots): drop it, or say arm = \"urdf\""),
    ("[robot]\nlock = [\"j1\"]", "robot.lock: the locked joints of arm = \"urdf\"; the planar arm has none"),
    ("[robot]\narm = \"urdf\"\nurdf = \"/no/such.urdf\"\ntool_frame = \"tool0\"",
     "robot.urdf: cannot load URDF '/no/such.urdf': no such file"),
    (f"[robot]\narm = \"urdf\"\nurdf = \"{_UR5_URDF}\"", "robot.tool_frame: missing: arm = \"urdf\" needs the URDF "
                                                       "file (urdf) and its tool frame (tool_frame)"),
    (f"[robot]\narm = \"urdf\"\nurdf = \"{_UR5_URDF}\"\ntool_frame = \"hand\"",
     "robot.urdf: tool frame 'hand' not in the model"),
    (f"[robot]\narm = \"urdf\"\nurdf = \"{_UR5_URDF}\"\ntool_frame = \"tool0\"",
     "task.q0: missing: arm = \"urdf\" starts at the file's pose, one angle [rad] per joint (6)"),
    (f"[robot]\narm = \"urdf\"\nurdf = \"{_UR5_URDF}\"\ntool_frame = \"tool0\"\nlock = [\"elbow\"]",
     "robot.urdf: joint 'elbow' to lock is not a joint of the model"),
    (_ur5_joints(0, "", joints=3), "robot.joints: 3 [[robot.joints]] tables for the 6 joints of ur5 "
                                   "(shoulder_pan_joint, shoulder_lift_joint"),
    (_ur5_joints(1, "mass = 1.0"), "robot.joints[1].mass: the planar arm's link; ur5's links are its URDF's: drop it"),
    (_ur5_joints(3, "tau_max = 50.0"), "robot.joints[3].tau_max = 50.0 is above the URDF's effort limit 28 of "
                                       "'wrist_1_joint' (ur5): a config may narrow the URDF's limits"),
    (_ur5_joints(0, "qd_max = 4.0"), "robot.joints[0].qd_max = 4.0 is above the URDF's velocity limit 3.15"),
    (_ur5_joints(2, "q_min = -3.5"), "robot.joints[2].q_min = -3.5 is below the URDF's lower limit -3.14159 of "
                                     "'elbow_joint'"),
    (_ur5_joints(2, "q_max = 1.0"), "task.q0[2] = 1.5707963267948966 is outside robot.joints[2]'s range"),
    (_ur5_joints(0, "tau_max = 2000.0"), "robot.joints[0].tau_max = 2000.0 is above the URDF's effort limit 150"),
    (_UR5 + "[task]\ndirection = [1.0, 0.0]", "task.direction: an SE(3) arm's is the table's inward normal (x, y, z) "
                                            "in the base frame, not all 0 (docs/se3.md), got [1.0, 0.0]"),
    (_UR5 + "[task]\ndirection = [0.0, 0.0, 0.0]", "task.direction: an SE(3) arm's is the table's inward normal"),
    (_UR5 + "[task]\nq0 = [0.0, 0.0, 0.0]", "task.q0: expected 6 values (one per joint), got 3"),
    (_UR5 + "[controller]\nkv = [30.0, 30.0, 30.0]", "controller.kv: controller kv: one value or 6 (x, y, z, rx, ry, "
                                                     "rz) for this arm's task, got 3"),
    ("[controller]\nkv = [30.0, 30.0, 30.0, 30.0, 30.0, 30.0]",
     "controller.kv: controller kv: one value or 3 (x, y, φ) for this arm's task, got 6"),
    (_UR5 + "[task]\nforce = 80.0", "task.force: |F_r| = 80 N, |τ_r| = 0 N m with the law's overshoot"),
    (_UR5 + "[backend]\nkind = \"can\"\n[loop]\nrate = 1000.0\n[can]\nchannels = [\"vcan0\", \"vcan1\"]\n"
     + "".join(f"[[robot.joints]]\nbus = {j // 3}\n" for j in range(6)),  # 1 kHz: four buses (docs/can.md)
     "can: bus vcan0: worst-case load 134.0 % at 1000 Hz is above 90 %"),
]

BAD = [  # (TOML, the message) — each fails with its key, its value and what is allowed
    ("[nonsense]\nx = 1", "[nonsense]: unknown table (allowed: robot, backend"),
    ("[robot]\nmass = [1.0]", "robot.mass: unknown key (allowed: id, arm, model, urdf, tool_frame, lock, gravity)"),
    ("[robot]\njoints = 3", "robot.joints: expected one [[robot.joints]] table per joint, got 3"),
    ("[[robot.joints]]\nmass = 1.0", "robot.joints[0].length: missing (arm = paper: link length [m])"),
    ("[[robot.joints]]\nmass = 1.0\nlength = -1.0", "robot.joints[0].length: expected > 0 and ≤ 10, got -1.0"),
    ("[[robot.joints]]\nmass = 1.0\nlength = 1.0\nmas = 2.0", "robot.joints[0].mas: unknown key (allowed: name, "
                                                             "mass, length, node, bus, rated_torque"),
    (_joints("direction = 2"), "robot.joints[2].direction: 2 is not one of 1, -1"),
    (_joints("efficiency = 1.5"), "robot.joints[2].efficiency: expected > 0 and ≤ 1, got 1.5"),
    (_joints("q_min = 1.0\nq_max = 0.5"), "robot.joints[2].q_min = 1.0 is not below q_max = 0.5"),
    (_joints("node = 1"), "robot.joints: two joints have the node 1: each needs its own"),
    (_joints('name = "j1"'), "robot.joints: two joints have the name 'j1': each needs its own"),
    (_joints("bus = 1") + '[backend]\nkind = "can"',
     "robot.joints[2].bus = 1: can.channels has 1 bus(es), 0..0"),
    ("[[robot.joints]]\nmass = 1.0\nlength = 1.0", "task.q0: the paper's start pose is for 3 joints, the robot has 1"),
    ("[robot]\nmodel = \"sdf\"", "robot.model: 'sdf' is not one of planar, urdf"),
    ("[backend]\nkind = \"ros\"", "backend.kind: 'ros' is not one of sim, zenoh, can"),
    ("[controller]\nkv = [-20.0]", "controller.kv: expected ≥ 0 and ≤ 1e+06, got [-20.0]"),
    ("[controller]\nsigma = [0.3, 0.3]", "controller.sigma: expected 1, 3 or 6 values (x, y, φ of the planar arm; "
                                           "x, y, z, rx, ry, rz of an SE(3) arm), got 2"),
    ("[controller]\npreset = \"pid\"", "controller.preset: 'pid' is not one of high_damping"),
    ("[task]\nvariant = \"B\"", "task.variant: task variant B is an SE(3) arm's table scenario (docs/se3.md)"),
    ("[task]\nvariant = \"C\"", "task.variant: 'C' is not one of A, B"),
    ("[task]\nforce = 0", "task.force: expected > 0, got 0"),
    ("[task]\nstiffness = -1.0", "task.stiffness: expected > 0 and ≤ 1e+08, got -1.0"),
    ("[controller]\nhorizon = [0.01]", "controller.horizon: a gain of the improved law, not of preset "
                                       "'nonlinear_damping'"),
    ("[task]\nforce = \"20 N\"", "task.force: expected a number, got '20 N'"),
    ("[limits]\ntau_max = [100.0, 100.0]", "limits.tau_max: unknown key (allowed: max_force, max_moment"),
    # bounds: nothing that removes a limit, nothing the run would refuse or crash on
    (_joints("tau_max = 1e308"), "robot.joints[2].tau_max = 1e+308 N m is above what its drive can be asked for: "
                                 "32767 ‰ of rated_torque 300.0 N m = 9830.1 N m"),
    (_joints("rated_torque = 50.0\ntau_max = 2000.0"), "robot.joints[2].tau_max = 2000.0 N m is above"),
    (_joints("qd_max = 1e308"), "robot.joints[2].qd_max: expected > 0 and ≤ 100, got 1e+308"),
    (_joints("q_max = 1e308"), "robot.joints[2].q_max: expected ≥ -6.28319 and ≤ 6.28319, got 1e+308"),
    ("[[robot.joints]]\nmass = 1e308\nlength = 1.0", "robot.joints[0].mass: expected ≥ 0.1 and ≤ 10000, got 1e+308"),
    ("[limits]\nmax_force = 1e308", "limits.max_force: expected > 0 and ≤ 10000, got 1e+308"),
    ("[limits]\nmax_moment = 1e308", "limits.max_moment: expected > 0 and ≤ 1000, got 1e+308"),
    ("[robot]\ngravity = 1e308", "robot.gravity: expected ≥ 0 and ≤ 50, got 1e+308"),
    ("[task]\nstiffness = 1e308", "task.stiffness: expected > 0 and ≤ 1e+08, got 1e+308"),
    ("[task]\nduration = 1e12", "task.duration: expected ≥ 0 and ≤ 3600, got 1000000000000.0"),
    ("[backend]\nseed = -1", "backend.seed: expected ≥ 0 and ≤ 9223372036854775807, got -1"),
    ("[loop]\ncpu = 100000000000000000000000", "loop.cpu: expected ≥ 0 and ≤ 4095, got 100000000000000000000000"),
    ("[loop]\ncpu = 4095", "loop.cpu: CPU 4095 is not one this process may run on"),
    ("[task]\nforce = 60.0", "task.force: |F_r| = 60 N, |τ_zr| = 0 N m with the law's overshoot (× 3) would reach the "
                            "limits |F_xy| ≤ 150 N, |τ_z| ≤ 20 N m: at most 50 N"),
    ("[task]\nforce = 80.0\n[limits]\novershoot_margin = 1.0", "task.force: |F_r| = 80 N, |τ_zr| = 0 N m with the "
                                                               "law's overshoot (× 2)"),
    ("[task]\nq0 = [0.3, 0.9, 3.5]", "task.q0[2] = 3.5 is outside robot.joints[2]'s range (-3.141592653589793, "
                                    "3.141592653589793): the arm would fault at its first cycle"),
    ("[robot]\nid = \"" + "a" * 100 + "\"", "robot.id: expected printable text of at most 64 characters, got 'aaaa"),
    ("[robot]\nid = \"a\\u0007b\"", "robot.id: expected printable text of at most 64 characters, got 'a\\x07b'"),
    ("[can]\nchannels = [" + ", ".join(['"vcan0"'] * 9) + "]",
     "can.channels: expected 1 to 8 values (bus names), got 9"),
    ("[task]\ndirection = [1.0]", "task.direction: expected 2 or 3 values (x, y for the planar arm; x, y, z for an "
                                   "SE(3) arm), got 1"),
    ("[task]\ndirection = [0.0, -1.0, 0.0]", "task.direction: the planar arm's F_r direction is (x, y) in the base "
                                           "frame, got [0.0, -1.0, 0.0]"),
    ("[task]\ndirection = [0.0, -1.0]", "task.direction: the force direction (0.0, -1.0) is -2.912 rad from the tool's "
                                          "angle"),
    # cross-checks under the key the user set, not the table's name
    ("[task]\ngap = 1.9", "task.gap: the surface is 3.369 m from the base along its normal, beyond the arm's reach"),
    ("[task]\nduration = 0.0001", "task.duration: duration must be at least one control period (0.001 s)"),
    ("[loop]\nrate = 0.5", "loop.rate: duration must be at least one control period (2 s), got 1.5 s"),
    # physical bounds on the arm: a link's mass, and a safe stop that brakes it (T · λ_max(M⁻¹ D) ≤ 1)
    ("".join("[[robot.joints]]\nmass = 1e-4\nlength = 0.5\n" for _ in range(3)),
     "robot.joints[0].mass: expected ≥ 0.1 and ≤ 10000, got 0.0001"),
    ("".join("[[robot.joints]]\nmass = 1.0\nlength = 0.5\n" for _ in range(3)),
     "robot.joints[1].stop_damping: the safe stop's damping 100 N m s/rad is too much for this arm's inertia: held "
     "for a control period T = 1 ms, −D q̇ must keep T · λ_max(M(q)⁻¹ D) ≤ 1, got 2.91"),
    ("[task]\nq0 = [0.1, 0.2]", "task.q0: expected 3 values (one per joint), got 2"),
    ("[sensor]\nrotation = [0.0, 1.0]", "sensor.rotation: expected 3 values (roll, pitch, yaw), got 2"),
    ("[sensor]\ntool_mass = -1", "sensor.tool_mass: expected ≥ 0 and ≤ 100, got -1"),
    ("[loop]\nrate = -1000", "loop.rate: expected > 0 and ≤ 10000, got -1000"),
    ("[loop]\nrt = \"yes\"", "loop.rt: expected true or false, got 'yes'"),
    ("[backend]\nkind = \"can\"\n[loop]\nlockstep = true", "loop.lockstep: a real CAN bus runs in real time; "
                                                           "lockstep (time moved by the master) is for simulated"),
    ("[can]\nnodes = [1, 2]", "can.nodes: unknown key (allowed: interface, channels"),
    ("[can]\nchannels = []", "can.channels: expected a list of strings, got []"),
    ("[telemetry]\nenabled = true", "telemetry.enabled: needs telemetry.listen (a loopback endpoint) or zenoh.config"),
    ("[telemetry]\nenabled = true\nlisten = \"tcp/0.0.0.0:7448\"",
     "telemetry.listen: 'tcp/0.0.0.0:7448' is not a loopback"),
    ("[telemetry]\nevery = 0", "telemetry.every: expected ≥ 1 and ≤ 10000, got 0"),
    ("[logging]\nlevel = \"loud\"", "logging.level: 'loud' is not one of debug, info, warning, error"),
    *SE3_BAD,
]


@pytest.mark.parametrize(("text", "message"), BAD, ids=[m.split(":")[0] for _, m in BAD])
def test_a_bad_config_fails_with_its_key_value_and_what_is_allowed(text: str, message: str, tmp_path: Path,
                                                                   capsys: pytest.CaptureFixture[str]) -> None:
    """``config check`` (in-process: 50 subprocesses would take minutes) and the run refuse it alike."""
    with pytest.raises(ConfigError) as err:
        parse(tomllib.loads(text), "bad.toml")
    assert message in str(err.value)
    path = tmp_path / "bad.toml"
    path.write_text(text)
    assert main(["config", "check", str(path)]) == 2
    out = capsys.readouterr()
    assert message in out.err and out.out == ""


def test_a_bad_config_ends_the_run_with_exit_2_before_anything_starts(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[task]\nforce = 80.0\n[loop]\nlockstep = true\n")
    for command in (("config", "check"), ("run", "--config")):
        out = _nldamp(*command, str(path))
        assert out.returncode == 2 and "task.force: |F_r| = 80 N" in out.stderr and out.stdout == ""
        assert "Traceback" not in out.stderr


@pytest.mark.parametrize(("content", "message"), [
    (b"[robot]\nid = " + b"[" * 5000 + b"]" * 5000, "values nested too deeply"),
    (b"x" * (2 << 20), "larger than 1048576 bytes"),
    (b"\xff\xfe[robot]", "not TOML"),
])
def test_hostile_files_are_refused_with_a_message(content: bytes, message: str, tmp_path: Path) -> None:
    path = tmp_path / "hostile.toml"
    path.write_bytes(content)
    with pytest.raises(ConfigError, match=message):
        load(path)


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
                             "[limits]\nmax_force = 30.0\novershoot_margin = 0.0\n")  # the impact peaks at 58 N
    got = _nldamp("run", "--config", str(path), "--json")
    assert got.returncode == 1
    assert [f["code"] for f in json.loads(got.stdout)["faults"]] == ["force_limit"]


def test_the_files_force_direction_turns_the_workpiece_and_the_run_presses_along_it(tmp_path: Path) -> None:
    """[task] direction of the planar arm: the workpiece's inward normal and F_r's direction in the base frame.
    The default is the study's normal (1.7 rad): a file turned 0.2 rad from it (1.5 rad, 0.3 rad from the tool's
    angle at the start pose) must move the surface and F_r with it, and the arm must press 20 N along it — 4 N
    across the study's normal, which a run that ignored the key would show."""
    angle = 1.5
    d = (math.cos(angle), math.sin(angle))
    path = _config(tmp_path, f"[backend]\nideal = true\n[task]\nduration = 0.5\ndirection = [{d[0]!r}, {d[1]!r}]\n"
                             "[loop]\nlockstep = true\nrt = false\n")
    spec = load(path).spec
    sc = spec.scenario()
    assert sc.workpiece.normal_angle == math.atan2(d[1], d[0])
    assert sc.normal.tolist() == pytest.approx(list(d), abs=1e-15)
    assert sc.tilt == pytest.approx(float(np.sum(sc.q0)) - angle, abs=1e-12)
    assert sc.f_ref.tolist() == pytest.approx([20.0 * d[0], 20.0 * d[1], 0.0], abs=1e-12)
    session = open_session(spec)
    try:
        metrics = session.run()
    finally:
        session.close()
    assert not session.loop.report.faults and metrics.contact_time_s is not None
    assert session.world is not None
    _, _, w = session.world.trace()
    assert w[-1, :2].tolist() == pytest.approx([20.0 * d[0], 20.0 * d[1]], abs=0.05)  # pressed along the file's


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
