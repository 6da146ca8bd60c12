"""The control loop on a 6/7-DOF URDF arm in SE(3) (issue 15): the in-process backend in lockstep reproduces
``simulate_spatial``; through ``nldamp sim --arm`` over Zenoh it is the in-process run; a URDF limit stops it with
its fault; a real-time run completes; what is not supported yet is refused before anything opens."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from nldamp.app.build import open_session, spatial_sim_session
from nldamp.app.config import load
from nldamp.app.spatial_study import preset_law, scenario
from nldamp.app.spec import BackendSpec, ControllerSpec, LoopSpec, RobotSpec, RunSpec, TaskSpec, ZenohSpec
from nldamp.clock import RealTimeClock
from nldamp.errors import ConfigError
from nldamp.model.robots import robot_spec
from nldamp.runtime.record import LoopState
from nldamp.runtime.safety import FaultCode
from nldamp.sim.spatial_scenario import SpatialScenario, simulate_spatial
from tests.integration._zenoh import REPO, sim_process

pytest.importorskip("example_robot_data")

DURATION = 0.4  # s: the approach, the impact (≈ 0.09 s) and the settling (≈ 0.13 s) of the UR5's contact
#: the laws each arm runs to the end of the scenario: the Panda's low-damped ones trip its joint-4 speed limit
FAULT_FREE = [("ur5", "high_damping"), ("ur5", "low_damping"), ("ur5", "nonlinear_damping"), ("ur5", "improved"),
              ("panda", "high_damping")]


def _spec(arm: str, controller: str = "nonlinear_damping", backend: str = "sim", lockstep: bool = True,
          ideal: bool = True, duration: float = DURATION, **sections: object) -> RunSpec:
    return RunSpec(robot=RobotSpec(arm=arm), backend=BackendSpec(backend, ideal), controller=ControllerSpec(controller),
                   task=TaskSpec(duration=duration), loop=LoopSpec(1000.0, lockstep), **sections)  # type: ignore[arg-type]


@pytest.mark.parametrize(("arm", "name"), FAULT_FREE)
def test_lockstep_loop_reproduces_simulate_spatial(arm: str, name: str) -> None:
    """The loop's in-process lockstep run of the table scenario is simulate_spatial's, plant sample for plant sample:
    the same controller on the same samples, the wrench through the sensor frame and back (rounding)."""
    sc = scenario(arm, "A", duration=DURATION)
    expected = simulate_spatial(sc, preset_law(name), 1000.0)
    assert expected.metrics.fault is None
    session = open_session(_spec(arm, name))
    got = session.run()
    loop = session.loop
    assert loop.report.faults == [] and loop.report.cycles == round(DURATION * 1000)
    assert session.world is not None
    t, q, w = session.world.trace()
    np.testing.assert_array_equal(t, expected.t)
    np.testing.assert_allclose(q, expected.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w, expected.wrench, rtol=0, atol=1e-9)  # the sensor-frame round trip
    for key, value in expected.metrics.force.to_dict().items():
        assert getattr(got, key) == (None if value is None else pytest.approx(value, rel=1e-9, abs=1e-9)), key


def test_variant_b_in_the_loop_is_simulate_spatials_and_turns_the_face_flat() -> None:
    # the tool face tilted 0.3 rad, the in-plane moments force-controlled to 0 (docs/se3.md)
    sc = scenario("ur5", "B", duration=DURATION, tilt=0.3)
    expected = simulate_spatial(sc, preset_law("low_damping"), 1000.0)
    spec = _spec("ur5", "low_damping")
    session = open_session(replace(spec, task=replace(spec.task, variant="B", tilt=0.3)))
    got = session.run()
    assert session.loop.report.faults == [] and session.world is not None
    t, q, w = session.world.trace()
    np.testing.assert_array_equal(t, expected.t)
    np.testing.assert_allclose(q, expected.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w, expected.wrench, rtol=0, atol=1e-9)
    assert got.peak_force_n == pytest.approx(expected.metrics.force.peak_force_n, rel=1e-9)
    assert float(np.max(np.linalg.norm(w[:, 3:], axis=1))) > 0.9 * 50.0 * 0.3  # the couple k_τ·tilt was there


def test_a_variant_is_an_se3_arms_and_a_tilt_needs_variant_b() -> None:
    with pytest.raises(ConfigError, match="task variant B is an SE\\(3\\) arm's table scenario"):
        open_session(RunSpec(task=TaskSpec(variant="B")))  # the planar arm
    with pytest.raises(ConfigError, match="not one of A, B"):
        TaskSpec(variant="C")


def test_the_cycle_record_carries_six_task_axes() -> None:
    session = open_session(_spec("ur5", duration=0.15))
    rows: list[np.void] = []
    session.loop.observer = lambda r: rows.append(r.copy())
    session.run()
    last = rows[-1]
    for name in ("f_raw", "f_meas", "f_rate", "f_ref", "rho", "p_r"):
        assert last[name].shape == (6,), name
    assert last["q"].shape == (6,)
    np.testing.assert_array_equal(last["f_ref"], session.scenario.f_ref)  # task axes: 20 N along the normal
    _, p0 = session.scenario.arm.tool_pose(np.array(session.scenario.q0))
    assert np.linalg.norm(last["p_r"][:3] - p0) < 0.06  # the reference position: from the start towards the table
    assert float(np.max(last["rho"])) > 0.0  # ρ on the force-controlled axis after the impact


def test_a_urdf_speed_limit_stops_the_loop_with_its_fault() -> None:
    """The Panda under the low-damped law: its joint 4 passes the URDF's 2.175 rad/s just before the impact
    (simulate_spatial ends there); the loop's supervisor safe-stops with that fault, at that time."""
    sc = scenario("panda", "A", duration=DURATION)
    expected = simulate_spatial(sc, preset_law("low_damping"), 1000.0)
    assert expected.metrics.fault is not None and expected.metrics.fault.startswith("velocity_limit: joint 4")
    session = open_session(_spec("panda", "low_damping", duration=1.2))  # the stop takes at most 1 s
    session.run()
    fault = session.loop.report.faults[0]
    assert fault.code is FaultCode.VELOCITY_LIMIT and fault.joint == 3
    assert fault.t == pytest.approx(expected.t[-1], abs=1e-9)
    assert session.loop.state is LoopState.STOPPED and not session.loop.robot.enabled  # stopped, drives off


def test_a_urdf_torque_limit_stops_the_loop_with_its_fault() -> None:
    """The UR5's nonlinear law saturates the shoulder's 150 N m at impact for less than 20 ms; below a third of
    that effort the saturation lasts: torque_limit, on the joint that saturated."""
    session = open_session(_spec("ur5", duration=1.2))  # the stop takes at most 1 s
    loop = session.loop
    loop.limits = replace(loop.limits, tau_max=loop.limits.tau_max / 3)
    session.run()
    fault = loop.report.faults[0]
    assert fault.code is FaultCode.TORQUE_LIMIT and "saturated" in fault.message
    assert loop.state is LoopState.STOPPED


def test_a_real_sensor_through_the_six_axis_chain_presses_with_the_force() -> None:
    """Noise, a bias tared away, one sample late, the Kalman filter on six axes, F_r ramped: the force settles."""
    session = open_session(_spec("ur5", ideal=False, duration=0.6))
    got = session.run()
    assert session.loop.report.faults == []
    assert got.final_force_n == pytest.approx(20.0, abs=0.5) and got.contact_losses == 0


def test_a_real_time_run_of_the_panda_completes_and_reports_its_compute_time() -> None:
    session = open_session(_spec("panda", "high_damping", lockstep=False, ideal=False, duration=0.3))
    assert isinstance(session.clock, RealTimeClock)
    session.run()
    summary = session.loop.report.summary()
    assert summary["cycles"] == 300  # deadlines missed on a busy machine are skipped, and counted
    stats = summary["compute_us"]
    assert 0.0 <= stats["p50"] <= stats["p99"] <= stats["max"]


def test_lockstep_through_a_simulator_process_is_the_in_process_run() -> None:
    """`nldamp sim --arm ur5` and the loop over Zenoh in lockstep: float64 on the wire, the same kernels in both
    processes — the force the sensor measured is the in-process run's, bit for bit."""
    proc, ep = sim_process("--arm", "ur5")
    try:
        session = open_session(_spec("ur5", backend="zenoh", zenoh=ZenohSpec(connect=ep)))
        got = session.run()
        session.close()
        assert session.loop.report.faults == []
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert json.loads(out.splitlines()[-1])["refused"] == 0
    sc = scenario("ur5", "A", duration=DURATION)
    ref = spatial_sim_session(sc, preset_law("nonlinear_damping"), 1000.0, ideal=True)
    rows: list[np.void] = []
    ref.loop.observer = lambda r: rows.append(r.copy())
    ref.run()
    assert session.trace is not None
    w = np.array([r["f_raw"] for r in rows])
    assert np.array_equal(np.array(session.trace.t), np.array([r["t"] for r in rows]))
    assert np.array_equal(np.array(session.trace.w), w)
    assert got.peak_force_n == pytest.approx(float(np.max(w[:, :3] @ sc.normal)), rel=1e-12)


@pytest.mark.parametrize(("change", "message"), [
    (dict(backend=BackendSpec("can")), r"each joint's drive \(node, bus, scale\) comes from a config file's"),
    (dict(controller=ControllerSpec("nonlinear_damping", kv=(30.0, 30.0, 30.0))),
     r"controller kv: one value or 6 \(x, y, z, rx, ry, rz\) for this arm's task, got 3"),
    (dict(task=TaskSpec(tilt=0.3)), "tilt"),
])
def test_what_is_not_supported_yet_is_refused_before_anything_opens(change: dict[str, object], message: str) -> None:
    spec = replace(_spec("ur5"), **change)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match=message):
        open_session(spec)


def test_gains_of_one_value_or_six_reach_the_se3_loop() -> None:
    # K_Vp 40 on the force axis only, the preset's 20 elsewhere: the free approach runs at F_r / K_Vp, half as fast
    kv = (20.0, 20.0, 40.0, 20.0, 20.0, 20.0)
    law = ControllerSpec("low_damping", kv=kv).law(6)
    assert law.kv.tolist() == list(kv) and law.ka.tolist() == [1.0] * 6
    assert ControllerSpec("low_damping", kv=(40.0,)).law(6).kv.tolist() == [40.0] * 6
    sc = scenario("ur5", "A", duration=DURATION)
    expected = simulate_spatial(sc, law, 1000.0)
    session = open_session(replace(_spec("ur5", "low_damping"), controller=ControllerSpec("low_damping", kv=kv)))
    got = session.run()
    assert got.contact_time_s == expected.metrics.force.contact_time_s
    assert got.peak_force_n == pytest.approx(expected.metrics.force.peak_force_n, rel=1e-9)
    preset = simulate_spatial(sc, preset_law("low_damping"), 1000.0).metrics
    assert expected.metrics.impact_speed_m_s is not None and preset.impact_speed_m_s is not None
    assert expected.metrics.impact_speed_m_s < 0.6 * preset.impact_speed_m_s


def test_nldamp_run_arm_refuses_the_can_backend_with_its_reason() -> None:
    run = subprocess.run([sys.executable, "-m", "nldamp.cli", "run", "--arm", "ur5", "--backend", "can",
                          "--channel", "vcan0", "--lockstep"], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert run.returncode == 2 and "each joint's drive (node, bus, scale) comes from a config file's" in run.stderr


def _ur5_file(tmp_path: Path, robot: str = 'arm = "ur5"', joints: str = "", task: str = "",
              duration: float = 0.2) -> RunSpec:
    path = tmp_path / "ur5.toml"
    path.write_text(f"[robot]\n{robot}\n{joints}[backend]\nideal = true\n[task]\nduration = {duration}\n{task}"
                    "[loop]\nlockstep = true\n")
    return load(path).spec


def test_a_config_files_ur5_is_the_flags_run_and_a_urdf_file_of_it_the_same(tmp_path: Path) -> None:
    """`[robot] arm = "ur5"` runs what `--arm ur5` runs (the URDF's limits, its q0); `arm = "urdf"` with the UR5's
    file, tool frame and q0 is the same arm: the same run, bit for bit."""
    expected = open_session(_spec("ur5", duration=0.2)).run()
    assert open_session(_ur5_file(tmp_path)).run() == expected
    q0 = ", ".join(map(repr, robot_spec("ur5").q0))
    spec = _ur5_file(tmp_path, f'arm = "urdf"\nurdf = "{robot_spec("ur5").urdf_path()}"\ntool_frame = "tool0"',
                     task=f"q0 = [{q0}]\n")
    assert open_session(spec).run() == expected


def test_a_config_file_narrows_the_urdfs_limits_and_they_stop_the_loop(tmp_path: Path) -> None:
    """The shoulder lift's effort lowered from the URDF's 150 N m to 40 N m: the impact saturates it for longer than
    the saturation time, torque_limit on joint 2; the other joints keep the URDF's."""
    joints = "".join(f"[[robot.joints]]\n{'tau_max = 40.0' if j == 1 else ''}\n" for j in range(6))
    spec = _ur5_file(tmp_path, joints=joints, duration=1.2)
    session = open_session(spec)
    np.testing.assert_array_equal(session.loop.limits.tau_max, [150.0, 40.0, 150.0, 28.0, 28.0, 28.0])
    session.run()
    fault = session.loop.report.faults[0]
    assert fault.code is FaultCode.TORQUE_LIMIT and fault.message.startswith("joint 2 torque saturated at the limit 40")


def test_a_config_files_direction_tilts_the_table_and_the_task_frame_with_it(tmp_path: Path) -> None:
    """`[task] direction` is the table's inward normal (base frame): the table 0.05 m along it from the tool point,
    the task frame's z along it. The loop presses 20 N along that normal and holds the in-plane position; the
    study's own normal, given explicitly, is the default run bit for bit."""
    n = np.array([0.0, np.sin(0.3), -np.cos(0.3)])  # the table turned 0.3 rad about the base x
    spec = _ur5_file(tmp_path, task=f"direction = [{', '.join(map(repr, map(float, n)))}]\n", duration=0.8)
    session = open_session(spec)
    sc = session.scenario
    assert isinstance(sc, SpatialScenario)
    np.testing.assert_allclose(sc.task_rotation[:, 2], n, rtol=0, atol=1e-15)
    np.testing.assert_allclose(sc.normal, n, rtol=0, atol=1e-15)
    expected = simulate_spatial(sc, preset_law("nonlinear_damping"), 1000.0)
    got = session.run()
    assert session.loop.report.faults == [] and session.world is not None
    _, q, w = session.world.trace()
    np.testing.assert_allclose(q, expected.q, rtol=0, atol=1e-12)
    assert got.peak_force_n == pytest.approx(expected.metrics.force.peak_force_n, rel=1e-9)
    f = w[-1, :3]
    assert f @ n == pytest.approx(20.0, abs=0.05)                 # pressing along the tilted normal
    assert np.linalg.norm(f - (f @ n) * n) < 1e-6 * 20.0          # no tangential force: no friction, held in-plane
    assert expected.metrics.max_drift_m < 1e-3
    default = open_session(_ur5_file(tmp_path, duration=0.2)).run()
    assert open_session(_ur5_file(tmp_path, task="direction = [0.0, 0.0, -1.0]\n", duration=0.2)).run() == default
