"""A robot described in one config file, run as the file says on every side: the in-process simulator carries
the file's sensor mounting and tool, and `nldamp can-sim --config`'s devices (nldamp/app/devices.py) serve the
file's drives to the CAN backend the same file sets up (tests/integration/three_drives.toml), here on python-can's
virtual bus with the device side in its own thread, as the two processes of tests/hil/test_can_hil.py do on vcan.
"""

from __future__ import annotations

import threading
import uuid
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from nldamp.app.build import open_session
from nldamp.app.devices import CanDevices
from nldamp.app.spec import BackendSpec, SensorSpec
from nldamp.cli import main
from tests.integration.test_can_robot import assert_same_run
from tests.integration.three_drives import FILE, RATE, SPEC

SIM_FILE = Path(__file__).resolve().parents[2] / "deploy" / "nldamp-sim.toml"


def _f_n(spec_sensor: SensorSpec) -> tuple[np.ndarray, dict[str, float]]:
    spec = replace(SPEC, backend=BackendSpec("sim", ideal=True), sensor=spec_sensor,
                   task=replace(SPEC.task, duration=0.4))
    session = open_session(spec)
    try:
        metrics = session.run()
    finally:
        session.close()
    assert not session.loop.report.faults
    assert session.world is not None
    _, _, w = session.world.trace()
    return w[:, :2] @ spec.scenario().normal, metrics.to_dict()


def test_the_files_sensor_and_tool_are_on_the_simulated_arm_and_removed_by_the_chain() -> None:
    """The tool weighs 11.8 N: carried by the simulated sensor and not removed, or removed but not carried, it is
    a force error of that size on the whole approach. Both sides from the file: the plant's contact force is
    the bare sensor's to rounding (the tool's weight is subtracted as it was added, ~1e-15 of 12 N per sample,
    through a loop that does not amplify it in-process)."""
    loaded, m_loaded = _f_n(SPEC.sensor)
    bare, m_bare = _f_n(SensorSpec())
    assert SPEC.sensor.tool_mass == 1.2 and SPEC.sensor.rotation[2] == pytest.approx(np.pi / 2)
    assert np.max(np.abs(loaded - bare)) < 1e-6
    assert m_loaded["contact_time_s"] == m_bare["contact_time_s"]


def test_the_files_sensor_and_tool_are_what_the_simulated_sensor_reads_at_rest() -> None:
    """Before any tare, at rest in the start pose off the workpiece, the simulated sensor reads the 1.2 kg tool's
    weight (11.8 N, the sensor holding it up) in the sensor frame, turned by the file's 90° about z, and the
    moment of its centre of mass (2.5 cm off the sensor) — worked out here from the file's numbers, not from the
    simulator's mounting; and the loop's chain removes the same tool and mounting. Dropped anywhere between the
    file and the simulated arm (e.g. no chain given to the simulator) the sample is zero, while the comparison
    above still holds (nothing added, nothing removed)."""
    spec = replace(SPEC, backend=BackendSpec("sim", ideal=True))
    session = open_session(spec)
    try:
        world = session.world
        assert world is not None
        sample, _, _ = world.sensor_sample()
        assert sample is not None
        arm = session.scenario.arm
        phi = float(arm.pose(session.scenario.q0)[2])  # the tool's angle in the base
        turn = phi + SPEC.sensor.rotation[2]  # the sensor's x axis in the base: the tool's, turned by the mounting
        c, s_ = np.cos(turn), np.sin(turn)
        weight = np.array([0.0, -9.81 * 1.2, 0.0])  # in the base, as ToolLoad's default gravity
        f = np.array([[c, s_, 0.0], [-s_, c, 0.0], [0.0, 0.0, 1.0]]) @ weight  # into the sensor frame
        com = np.array([0.0, -0.025, 0.0])  # the file's tool_com, in the sensor frame
        assert np.linalg.norm(sample[:3]) == pytest.approx(11.772)
        # the sensor holds the tool up: it reads −(W, c × W) (nldamp.ft.frames.gravity_reading)
        assert sample[:3] == pytest.approx(-f, abs=1e-12)
        assert sample[3:] == pytest.approx(-np.cross(com, f), abs=1e-12)
        params = session.loop.chain.params
        assert params.tool.mass == 1.2 and params.tool.com.tolist() == com.tolist()
        assert params.mounting.p_tool_sensor.tolist() == [-0.05, 0.0, 0.0]
        turned = [[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]]
        assert np.allclose(params.mounting.R_tool_sensor, turned, atol=1e-15)
    finally:
        session.close()


def test_can_sim_serves_the_robot_the_file_describes_to_the_backend_the_file_sets_up() -> None:
    """The file's devices (each drive its node, scale and 0x6076; the sensor mounted, with the tool) and the
    master the file sets up, in lockstep: set-up passes only if every drive reports the rated torque of its
    joint's scale, and the plant's force is the in-process run's of the same file — its task, mounting, tool
    and limits — with the drives' period of delay, to the quantisation (test_can_robot.py's comparison and
    tolerance, 0.8 N with the tool)."""
    # no limits given (as with the flags): the paper's, each joint's torque within what its drive can give
    spec = replace(SPEC, can=replace(SPEC.can, interface="virtual", channels=(uuid.uuid4().hex,)), limits=None)
    devices = CanDevices.open(spec, 1.0 / RATE, record=True)
    worlds = [p.arm.world for p in devices.peers if p.arm is not None]
    stop, ready = threading.Event(), threading.Event()
    server = threading.Thread(target=devices.serve, args=(stop, None, ready.set), daemon=True)
    server.start()
    try:
        assert ready.wait(10.0)
        session = open_session(spec)
        try:
            robot = session.loop.robot
            assert [d.rated_torque_mnm for d in robot.drives] == [3000, 3000, 312]  # type: ignore[attr-defined]
            assert session.loop.limits.tau_max.tolist() == [9830.1, 4915.05, 1638.35]  # 32 767 ‰ of 300, 150, 50
            session.run()
            stats = robot.master.stats  # type: ignore[attr-defined]
            assert stats.missing_tpdo == stats.missing_ft == stats.malformed == stats.late == 0
        finally:
            session.close()
    finally:
        stop.set()
        server.join(10.0)
    assert len(worlds) == 1
    assert_same_run(SPEC.scenario(), session.loop, worlds[0], loaded=True)


@pytest.mark.parametrize(("argv", "message"), [
    (["--config", str(FILE), "--rate", "1000"], "with --config the file describes the devices; drop --rate"),
    (["--config", str(FILE), "--nodes", "4,5,6"], "drop --nodes"),
    (["--config", str(SIM_FILE)], "backend.kind is 'sim': can-sim serves a robot on CAN"),
])
def test_can_sim_takes_the_robot_from_the_file_alone(argv: list[str], message: str,
                                                    capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["can-sim", *argv]) == 2
    assert message in capsys.readouterr().err
