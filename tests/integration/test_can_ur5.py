"""A UR5 on CAN (issue 15): six CiA 402 drives, each with its own scale, and the ATI sensor on two virtual buses
(tests/integration/ur5_drives.toml), driven by the SE(3) controller — the devices ``nldamp can-sim --config`` serves
(a SpatialPlant over the table) and the master ``nldamp run --config`` opens, both built from the one file.

Compared as in the CAN equivalence test (tests/integration/test_can_backend.py): with the in-process run of the same
file (``nldamp run --arm ur5 --lockstep --ideal --rate 500``, the URDF's limits narrowed as the file says) given the
drives' one period of actuation delay (a CST drive applies a torque at the SYNC after the one it answers), what is
left is the quantisation: torque in ‰ of each drive's rated torque (0.05 N m on the shoulder and elbow, 0.01 N m on
the wrists), position in each drive's counts (0.47 µrad behind the 17-bit encoders and the 101:1 gears, 3.8 µrad
behind the wrists' 14-bit ones), velocity in counts/s, the gauges in counts. The bare sensor reads exact zeros in the
approach, so the grid whose zero is arbitrary is each encoder's (its offset): drawn at random within one count on
every joint, 60 CAN runs give max |ΔF_n| = 0.048 ± 0.032 N (0.13 N at most; this file's own offsets 0.13 N), max
|Δq| = 13 ± 9 µrad (35 µrad at most), the contact at the same plant step in every run, the settling time within
0.7 ms, the settled force within 0.007 N. The tolerances: 0.3 N (8 σ above the mean), 0.1 mrad, one control period
(2 ms) on the settling time, 0.02 N on the settled force. Against the run without the delay the contact comes about
one period later (the price of the delay, docs/can.md).
"""

from __future__ import annotations

import threading
import uuid
from dataclasses import replace

import can
import numpy as np
import pytest

from nldamp.app import spatial_build
from nldamp.app.build import open_session, spatial_backend_session, within_drives
from nldamp.app.devices import CanDevices
from nldamp.app.session import Session
from nldamp.app.spatial_study import preset_law
from nldamp.app.spec import BackendSpec, CanSpec
from nldamp.clock import LockstepClock
from nldamp.errors import ConfigError
from nldamp.hal import registry
from nldamp.hal.can.busplan import Bus, plan_buses
from nldamp.hal.can.scaling import counts_to_rad
from nldamp.sim.can.devices import config_devices
from nldamp.sim.sensor import SensorModel
from nldamp.sim.spatial_scenario import trace_metrics
from nldamp.sim.world import SimWorld
from tests.integration._can import Rig, SteppedBus
from tests.integration.ur5_drives import RATE, SPEC, robot_config

pytest.importorskip("example_robot_data")

SCENARIO = spatial_build.arm_scenario(SPEC)
CHAIN = spatial_build.chain_params(SPEC)
LIMITS = spatial_build.limits(SPEC, SCENARIO)
T = 1.0 / RATE


def ur5_rig() -> Rig:
    """The file's devices on fresh virtual buses, stepped by the master's reads."""
    config, clock = robot_config(), LockstepClock()
    channels = [uuid.uuid4().hex for _ in range(config.bus_count)]
    world = spatial_build.spatial_world(SCENARIO, CHAIN, SensorModel(), record=True)
    first = config_devices([can.Bus(interface="virtual", channel=ch) for ch in channels], config, world=world,
                           clock=clock)
    buses = [SteppedBus(ch) for ch in channels]
    for bus in buses:
        bus.devices.extend(first.peers)  # the arm advances once both buses have had their SYNC
    return Rig(clock, config, world, first.peers, buses)


def _in_process(actuation_delay: int) -> tuple[Session, SimWorld]:
    """The same file's run on the in-process backend (the drives' delay, or none)."""
    clock = LockstepClock()
    world = spatial_build.spatial_world(SCENARIO, CHAIN, SensorModel(), record=True)
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 * T, actuation_delay=actuation_delay)
    loop = spatial_build.spatial_loop(SCENARIO, preset_law(SPEC.controller.preset), robot, sensor, clock, RATE, True,
                                      CHAIN, limits=LIMITS)
    return Session(SCENARIO, loop, clock, world=world), world


def test_the_files_bus_plan_two_buses_at_500_hz() -> None:
    """docs/can.md: at 500 Hz joints 1-3 | joints 4-6 and the sensor, 52 % | 67 %, no warning; on one bus 116 %."""
    plan = SPEC.can_config(T).plan(SPEC.can.buses())
    assert [round(b.load * 100, 1) for b in plan.buses] == [52.0, 67.3] and not plan.warnings
    one = plan_buses([Bus("vcan0")], list(range(1, 7)), RATE, ati_base=0x68, allow_overload=True)
    assert one.buses[0].load > 0.9


def test_each_drive_has_its_joints_scale_and_reports_the_urdf_arms_pose() -> None:
    r = ur5_rig()
    try:
        arm = r.arm.arm
        assert arm is not None and len(arm.drives) == 6
        assert [d.scale for d in arm.drives] == [j.scale for j in robot_config().joints]
        q = arm.world.plant.q
        np.testing.assert_array_equal(q, SCENARIO.q0)
        for d in arm.drives:
            assert abs(counts_to_rad(d.position_counts, d.scale) - q[d.joint]) <= d.scale.rad_per_count / 2
        assert arm.drives[1].position_counts > 0 > q[1]  # reversed: −π/2 is positive on the drive
    finally:
        r.close()


def test_the_ur5_over_can_is_the_in_process_run_with_the_drives_delay() -> None:
    r = ur5_rig()
    try:
        robot, sensor = r.open()
        session = spatial_backend_session(SPEC, SCENARIO, robot, sensor, r.clock, within_drives(LIMITS, r.config))
        session.run()
        assert not session.loop.report.faults
        stats = robot.master.stats
        assert stats.missing_tpdo == stats.missing_ft == stats.malformed == stats.late == 0
    finally:
        r.close()
    ref, ref_world = _in_process(actuation_delay=1)
    ref.run()
    assert not ref.loop.report.faults
    t, q, w = r.world.trace()  # the devices' world is one period ahead of the master's clock (test_can_backend)
    keep = t >= session.loop.t_active + T - 1e-12
    t_can, q_can, w_can = t[keep] - session.loop.t_active - T, q[keep], w[keep]
    t_ref, q_ref, w_ref = ref_world.trace()
    n = min(len(t_can), len(t_ref))
    assert n > 0.9 * SCENARIO.duration / SCENARIO.plant_dt
    np.testing.assert_allclose(t_can[:n], t_ref[:n], rtol=0, atol=1e-9)
    normal = SCENARIO.normal
    tol = 0.3  # N (module docstring)
    assert np.max(np.abs((w_can[:n, :3] - w_ref[:n, :3]) @ normal)) < tol, "CAN run differs by more than quantisation"
    assert np.max(np.abs(q_can[:n] - q_ref[:n])) < 1e-4  # direction and offset cancel: a wrong one is radians
    got, expected = trace_metrics(SCENARIO, t_can[:n], w_can[:n]), trace_metrics(SCENARIO, t_ref[:n], w_ref[:n])
    assert expected.contact_time_s is not None and expected.settling_time_s is not None
    assert got.contact_time_s == pytest.approx(expected.contact_time_s, abs=1e-9)
    assert got.overshoot_pct == pytest.approx(expected.overshoot_pct, abs=100.0 * tol / SCENARIO.force)
    assert got.settling_time_s == pytest.approx(expected.settling_time_s, abs=T)
    assert got.final_force_n == pytest.approx(expected.final_force_n, abs=0.02)
    # against `nldamp run --arm ur5 --lockstep --ideal --rate 500` itself (no delay): the contact later, the same
    # settled force
    plain, plain_world = _in_process(actuation_delay=0)
    plain.run()
    undelayed = trace_metrics(SCENARIO, *plain_world.trace()[::2])
    assert undelayed.contact_time_s is not None and got.contact_time_s is not None
    assert 0 < got.contact_time_s - undelayed.contact_time_s <= 1.5 * T
    assert got.final_force_n == pytest.approx(undelayed.final_force_n, abs=0.02)


def test_can_sim_devices_and_the_run_of_the_file_in_one_process() -> None:
    """What `nldamp can-sim --config` and `nldamp run --config` open from the file (nldamp.app.devices.CanDevices,
    nldamp.app.build.open_session), on python-can's virtual buses: the devices answer from their own thread in
    lockstep with SYNC, the master drives them with the SE(3) controller to the end of the scenario."""
    channels = tuple(uuid.uuid4().hex[:15] for _ in SPEC.can.channels)
    spec = replace(SPEC, can=replace(SPEC.can, interface="virtual", channels=channels, response_timeout=1.0))
    devices = CanDevices.open(spec, T)
    stop = threading.Event()
    thread = threading.Thread(target=devices.serve, args=(stop, None, lambda: None))
    thread.start()
    try:
        session = open_session(spec)
        try:
            metrics = session.run()
        finally:
            session.loop.robot.close()
            session.loop.sensor.close()
    finally:
        stop.set()
        thread.join(timeout=10.0)
    assert not session.loop.report.faults and session.loop.report.cycles == round(SCENARIO.duration * RATE)
    assert metrics.final_force_n == pytest.approx(SCENARIO.force, abs=0.05)  # measured: ½ count on each gauge


def test_a_spatial_arm_on_can_needs_the_files_drives() -> None:
    """From flags (no scales) the CAN backend is refused before anything opens; a drive count other than the
    arm's joints too."""
    with pytest.raises(ConfigError, match=r"each joint's drive \(node, bus, scale\) comes from a config file"):
        open_session(replace(SPEC, can=CanSpec(channels=("vcan0",))))
    few = replace(SPEC, robot=replace(SPEC.robot, joints=SPEC.robot.joints[:3]),
                  can=replace(SPEC.can, nodes=(1, 2, 3), scales=SPEC.can.scales[:3],  # type: ignore[index]
                              joint_buses=(0, 0, 1)), backend=BackendSpec("can", True))
    with pytest.raises(ConfigError, match="3 drives for the 6 joints of ur5"):
        CanDevices.open(few, T)
