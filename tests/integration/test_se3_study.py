"""The study on real arms (nldamp.sim.spatial_scenario, `nldamp simulate --robot`): the planar paper arm through
the SE(3) path reproduces the planar study, and the UR5 and the Panda press on the table as docs/se3.md says."""

from __future__ import annotations

import dataclasses
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("pinocchio")
pytest.importorskip("example_robot_data")

from nldamp.app import spatial_study
from nldamp.control.controller import PRESETS
from nldamp.control.spatial import AxisMode
from nldamp.model.robots import load_robot
from nldamp.sim.scenario import Scenario, simulate
from nldamp.sim.spatial_scenario import planar_scenario, simulate_spatial, table_scenario

REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("rate", [1000.0, 10_000.0])
@pytest.mark.parametrize("name", list(PRESETS))
def test_the_paper_arm_as_a_urdf_through_the_se3_path_gives_the_planar_study(name: str, rate: float) -> None:
    # the check of truth of docs/se3.md: the paper arm's URDF, its workpiece as a plane, x, y, yaw force-controlled
    arm, _ = load_robot("paper")
    planar = Scenario()
    ref = simulate(planar, PRESETS[name], rate)
    got = simulate_spatial(planar_scenario(arm, planar), spatial_study.preset_law(name), rate)
    assert got.metrics.fault is None
    a, b = ref.metrics.to_dict(), got.metrics.force.to_dict()
    for key, value in a.items():
        if value is None or isinstance(value, int):
            assert b[key] == value, key
        else:  # the same plant and law to rounding: 1e-6 of the metric's scale (s, %, N, N m)
            assert b[key] == pytest.approx(value, abs=1e-6), key
    np.testing.assert_allclose(got.wrench[:, [0, 1, 5]], ref.wrench, atol=1e-6 * planar.force)


@pytest.fixture(scope="module")
def ur5_runs() -> dict[str, spatial_study.SpatialResult]:
    return spatial_study.run(spatial_study.scenario("ur5"), list(PRESETS), 1000.0)


def test_the_ur5_presses_with_the_reference_force_and_holds_the_other_axes(
        ur5_runs: dict[str, spatial_study.SpatialResult]) -> None:
    r = ur5_runs["high_damping"]
    m = r.metrics
    assert m.fault is None
    assert m.force.final_force_n == pytest.approx(20.0, rel=0.02)
    assert m.force.contact_time_s is not None and m.force.settling_time_s is not None
    # the held axes stay held: drift and orientation error small beside the 0.05 m approach
    assert m.max_drift_m < 1e-3 and m.max_orientation_error_rad < 1e-2
    assert m.impact_speed_m_s is not None and 0.0 < m.impact_speed_m_s < 20.0 / 150.0 * 1.05


def test_low_damping_approaches_faster_and_overshoots_more_than_high_damping(
        ur5_runs: dict[str, spatial_study.SpatialResult]) -> None:
    high, low, nl = (ur5_runs[k].metrics for k in ("high_damping", "low_damping", "nonlinear_damping"))
    assert low.force.contact_time_s is not None and high.force.contact_time_s is not None
    assert low.force.contact_time_s < high.force.contact_time_s
    assert low.impact_speed_m_s is not None and high.impact_speed_m_s is not None
    assert low.impact_speed_m_s > 3 * high.impact_speed_m_s
    # the nonlinear damping cuts the low-damping overshoot (the paper's claim, on a real arm)
    assert nl.force.peak_force_n < low.force.peak_force_n


def test_a_torque_clipped_for_longer_than_20_ms_ends_the_run_with_torque_limit() -> None:
    arm, q0 = load_robot("ur5")
    # limits narrowed to half the URDF's, as a config may: the low-damping impact at 0.84 m/s then asks more than
    # the drives give for longer than 20 ms (with the URDF's own, the same impact saturates for 0 ms)
    arm.limits = dataclasses.replace(arm.limits, tau_max=arm.limits.tau_max / 2)
    sc = table_scenario("ur5", arm, q0)
    r = simulate_spatial(sc, spatial_study.preset_law("low_damping"), 1000.0)
    assert r.metrics.fault is not None and r.metrics.fault.startswith("torque_limit"), r.metrics.fault
    assert 0.02 < r.metrics.saturation_time_s <= 0.02 + 1e-3 + 1e-12  # ended in the period it passed 20 ms
    assert r.t[-1] < sc.duration
    assert np.all(np.abs(r.tau) <= arm.limits.tau_max)


def test_the_panda_presses_with_seven_joints_and_holds_the_other_axes() -> None:
    r = spatial_study.run(spatial_study.scenario("panda"), ["high_damping"], 1000.0)["high_damping"]
    m = r.metrics
    assert m.fault is None and r.q.shape[1] == 7
    assert m.force.final_force_n == pytest.approx(20.0, rel=0.02)
    assert m.max_drift_m < 1e-3 and m.max_orientation_error_rad < 1e-2
    assert m.min_sigma > 0.2  # far from a singularity all the way down


def test_the_low_damping_panda_is_stopped_by_its_joint_speed_limit_before_it_touches() -> None:
    # docs/se3.md: the free approach at F_r / K_Vp = 1 m/s asks joint 4 more than the URDF's 2.175 rad/s
    r = spatial_study.run(spatial_study.scenario("panda"), ["low_damping"], 1000.0)["low_damping"]
    assert r.metrics.fault is not None and r.metrics.fault.startswith("velocity_limit: joint 4")
    assert r.metrics.force.contact_time_s is None and r.t[-1] < 0.1


def test_variant_b_turns_the_tool_face_flat_with_the_moment_loop_s_time_constant() -> None:
    sc = spatial_study.scenario("ur5", "B")
    assert sc.modes[3] is AxisMode.FORCE and sc.modes[4] is AxisMode.FORCE and sc.modes[5] is AxisMode.POSITION
    rs = spatial_study.run(sc, ["high_damping", "low_damping"], 1000.0)
    for name, kv in (("high_damping", 150.0), ("low_damping", 20.0)):
        r = rs[name]
        assert r.metrics.fault is None
        moment = np.linalg.norm(r.wrench[:, 3:], axis=1)
        k = int(np.flatnonzero(r.f_n > 0)[0]) + 50  # 5 ms into contact: the couple k_τ·tilt is there in full
        assert moment[k] == pytest.approx(sc.contact.k_tau * 0.1, rel=0.01)
        # with the moment reference 0 the face turns flat as K_Vp θ̇ = −k_τ θ: θ decays with the time
        # constant K_Vp / k_τ (3 s for high damping, 0.4 s for low)
        decay = math.exp(-(r.t[-1] - r.t[k]) * sc.contact.k_tau / kv)
        assert moment[-1] / moment[k] == pytest.approx(decay, rel=0.1, abs=0.01)
        assert r.metrics.force.final_force_n == pytest.approx(20.0, rel=0.02)


def test_nldamp_simulate_robot_writes_the_table_json_csv_and_pictures(tmp_path: Path) -> None:
    out = tmp_path / "out"
    run = subprocess.run([sys.executable, "-m", "nldamp.cli", "simulate", "--robot", "ur5", "--controller",
                          "high_damping", "--duration", "0.4", "--out", str(out)],
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    assert run.returncode == 0, run.stderr
    assert "high_damping" in run.stdout and "drift mm" in run.stdout
    for f in ("high_damping.csv", "metrics.json", "responses.png", "arm3d.png"):
        assert (out / f).stat().st_size > 0, f
    data = json.loads((out / "metrics.json").read_text())
    assert data["scenario"]["robot"] == "ur5" and data["scenario"]["rate_hz"] == 1000.0
    header = (out / "high_damping.csv").read_text().splitlines()[0].split(",")
    assert header[:7] == ["t_s", *(f"q{i}_rad" for i in range(1, 7))] and "f_normal_n" in header
    js = subprocess.run([sys.executable, "-m", "nldamp.cli", "simulate", "--robot", "panda", "--controller",
                         "high_damping", "--duration", "0.2", "--json", "--kv", "30,30,30"],
                        capture_output=True, text=True, cwd=REPO, timeout=300)
    assert js.returncode == 2 and "controller kv: one value or 6" in js.stderr  # x, y, φ is the planar arm's


def test_nldamp_simulate_config_of_an_se3_arm_runs_its_table_under_the_files_limits(tmp_path: Path) -> None:
    def run(*args: str) -> dict[str, object]:
        out = subprocess.run([sys.executable, "-m", "nldamp.cli", "simulate", "--controller", "low_damping",
                              "--duration", "0.3", "--json", *args], capture_output=True, text=True, cwd=REPO,
                             timeout=300)
        assert out.returncode == 0, out.stderr
        return json.loads(out.stdout)["controllers"]["low_damping"]  # type: ignore[no-any-return]

    plain = tmp_path / "ur5.toml"
    plain.write_text('[robot]\narm = "ur5"\n')
    assert run("--config", str(plain)) == run("--robot", "ur5")  # the file's arm is the named robot's study
    # the file narrows the elbow's effort to 40 N m: the impact clips it for longer than 20 ms
    narrow = tmp_path / "ur5-narrow.toml"
    narrow.write_text('[robot]\narm = "ur5"\n' + "[[robot.joints]]\n" * 2 + "[[robot.joints]]\ntau_max = 40.0\n"
                      + "[[robot.joints]]\n" * 3)
    m = run("--config", str(narrow))
    assert isinstance(m["fault"], str) and m["fault"].startswith("torque_limit"), m["fault"]
    bad = subprocess.run([sys.executable, "-m", "nldamp.cli", "simulate", "--config", str(plain), "--gap", "0.1"],
                         capture_output=True, text=True, cwd=REPO, timeout=300)
    assert bad.returncode == 2 and "--gap" in bad.stderr
