"""A robot whose drives differ: each joint its own rated torque, encoder, gear, direction and zero
offset, the sensor mounted rotated and off the flange with a tool on it — over CAN on python-can's
``virtual`` bus against simulated devices built from the same description (tests/integration/three_drives.toml),
and in-process.

The comparison is the one of the CAN equivalence test (tests/integration/test_can_backend.py),
on the rig of every CAN test (tests/integration/_can.py):
the in-process backend with the drives' one period of actuation delay; what is left is the
quantisation (torque in ‰ of each drive's rated torque, position and velocity in its counts, the
gauges in counts), with tolerances derived from it. Direction and offset must cancel exactly
between master and drive: a sign or offset wrong on either side moves the arm elsewhere.
"""

from __future__ import annotations

import uuid
from dataclasses import replace

import can
import numpy as np
import pytest

from nldamp.app.build import backend_session, paper_loop
from nldamp.app.session import Session
from nldamp.clock import LockstepClock
from nldamp.control import PRESETS
from nldamp.errors import ConfigError
from nldamp.hal import registry
from nldamp.hal.can.config import CanConfig, CanJoint
from nldamp.hal.can.scaling import counts_to_rad, rad_to_counts
from nldamp.runtime.loop import ControlLoop
from nldamp.runtime.safety import SafetyLimits
from nldamp.sim.can.devices import config_devices
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, trace_metrics
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld
from tests.integration._can import Rig, SteppedBus
from tests.integration.three_drives import CHAIN, JOINTS, MOUNTING, RATE, SPEC, TOOL, robot_config

LAW = PRESETS["nonlinear_damping"]


def robot_rig(config: CanConfig, scenario: Scenario, loaded: bool = True, record: bool = False) -> Rig:
    """Devices built from ``config`` (the same description) on a virtual bus, stepped by the
    master's reads; ``loaded``: the sensor mounted as :data:`MOUNTING`, carrying :data:`TOOL`."""
    clock = LockstepClock()
    channels = [uuid.uuid4().hex for _ in range(config.bus_count)]
    first = config_devices([can.Bus(interface="virtual", channel=ch) for ch in channels], config, scenario,
                           sensor_model=SensorModel(), mounting=MOUNTING if loaded else None,
                           tool=TOOL if loaded else None, clock=clock, record=record)
    assert first.arm is not None
    buses = [SteppedBus(ch) for ch in channels]
    for bus in buses:
        bus.devices.extend(first.peers)
    return Rig(clock, config, first.arm.world, first.peers, buses)


#: max |ΔF_n| [N] the quantisation can make, per case (the test's docstring)
TOLERANCE = {False: 0.2, True: 0.8}


def _reference(scenario: Scenario, loaded: bool, limits: SafetyLimits | None = None) -> tuple[Session, SimWorld]:
    """The same arm (mounting, tool) in-process, with the drives' one period of actuation delay
    (``limits``: the CAN run's; default the paper's)."""
    clock = LockstepClock()
    world = SimWorld(Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt),
                     MOUNTING if loaded else None, TOOL if loaded else None, SensorModel())
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / RATE, actuation_delay=1)
    loop = paper_loop(scenario, LAW, robot, sensor, clock, RATE, ideal=True, chain=CHAIN if loaded else None,
                      limits=limits)
    return Session(scenario, loop, clock, world=world), world


def assert_same_run(sc: Scenario, loop: ControlLoop, can_world: SimWorld, loaded: bool) -> None:
    """The CAN run of ``loop`` (its devices' recorded world ``can_world``) is the in-process run of the same arm,
    scenario and limits, to the quantisation (:func:`test_three_different_drives_over_can_are_the_in_process_arm`)."""
    assert not loop.report.faults
    ref, ref_world = _reference(sc, loaded, loop.limits)
    expected = ref.run()
    T = 1.0 / RATE  # the devices' world is one period ahead of the master's clock (test_can_backend)
    t, q, w = can_world.trace()
    keep = t >= loop.t_active + T - 1e-12
    t_can, q_can, w_can = t[keep] - loop.t_active - T, q[keep], w[keep]
    t_ref, q_ref, w_ref = ref_world.trace()
    n = min(len(t_can), len(t_ref))
    assert n > 0.9 * sc.duration / sc.plant_dt
    assert np.allclose(t_can[:n], t_ref[:n], atol=1e-9)
    t_can, q_can, w_can, q_ref, w_ref = t_can[:n], q_can[:n], w_can[:n], q_ref[:n], w_ref[:n]
    plant = trace_metrics(sc, t_can, w_can)
    tol = TOLERANCE[loaded]
    assert np.max(np.abs(w_can[:, :2] @ sc.normal - w_ref[:, :2] @ sc.normal)) < tol, \
        "CAN run differs by more than quantisation"
    assert expected.contact_time_s is not None
    assert plant.contact_time_s == pytest.approx(expected.contact_time_s, abs=(sc.plant_dt if loaded else 0) + 1e-9)
    assert plant.overshoot_pct == pytest.approx(expected.overshoot_pct, abs=100.0 * tol / sc.force)  # peaks: ≤ tol
    assert plant.settling_time_s == pytest.approx(expected.settling_time_s, abs=2e-3)
    assert plant.final_force_n == pytest.approx(expected.final_force_n, abs=0.01)
    # direction and offset cancel: a sign or an offset wrong on either side would be radians
    assert np.max(np.abs(q_can - q_ref)) < 1e-4


def test_each_simulated_drive_has_its_joints_scale() -> None:
    r = robot_rig(robot_config(), Scenario(duration=0.1))
    try:
        arm = r.arm.arm
        assert arm is not None
        assert [d.scale for d in arm.drives] == [j.scale for j in JOINTS]
        assert [d.read(0x6076) for d in arm.drives] == [3000, 3000, 312]  # rated torque / gear [mN m]
        q = arm.world.plant.q
        for d, j in zip(arm.drives, JOINTS, strict=True):  # counts as the joint's drive reports them
            assert d.position_counts == rad_to_counts(float(q[d.joint]), j.scale)
            assert abs(counts_to_rad(d.position_counts, j.scale) - q[d.joint]) <= j.scale.rad_per_count / 2
        assert arm.drives[1].position_counts < 0  # reversed: a positive angle is negative on the drive
    finally:
        r.close()


@pytest.mark.parametrize("loaded", [False, True], ids=["bare-sensor", "mounted-sensor-with-tool"])
def test_three_different_drives_over_can_are_the_in_process_arm(loaded: bool) -> None:
    """The plant's normal force and metrics over CAN are the in-process run's, to what the
    quantisation can do through the loop.

    Modelled as in the equivalence test, with rounding as over CAN and the phase of each grid
    whose zero is arbitrary drawn at random: each joint's position (its offset); with the tool
    also each gauge (the tool's weight sits anywhere between two counts). Through the in-process
    loop at 500 Hz: bare sensor, max |ΔF_n| 0.010 ± 0.005 N (100 draws), 0.027 N at most, this run
    0.009 N, so the equivalence test's 0.2 N holds. With the tool its quantised weight is a
    constant error of up to ½ count per gauge (≤ 0.014 N on F_n) all through the approach, where
    the bare sensor reads exact zeros: the force loop integrates it, the contact may come one
    plant step (100 µs) later, and on the steep rise (60 N in 2 ms) that is 0.13 ± 0.09 N (200
    draws), 0.40 N at most, this run 0.34 N: the tolerance 0.8 N is 8 σ above the mean, as the
    equivalence test's, and far below the 13-24 N a missing delay makes. Contact time: exact bare,
    within one plant step with the tool (the largest of the 200 draws); settling within 1 ms of
    200 draws (2 ms, the equivalence test's)."""
    sc = replace(SPEC.scenario(), duration=0.6)  # the file's task, longer
    r = robot_rig(robot_config(), sc, loaded, record=True)
    try:
        robot, sensor = r.open()
        assert [d.rated_torque_mnm for d in robot.drives] == [3000, 3000, 312]
        session = backend_session(sc, LAW, robot, sensor, r.clock, RATE, ideal=True, chain=CHAIN if loaded else None)
        session.run()
        stats = robot.master.stats
        assert stats.missing_tpdo == stats.missing_ft == stats.malformed == stats.late == 0
    finally:
        r.close()
    assert_same_run(sc, session.loop, r.world, loaded)


def test_a_drive_with_another_rated_torque_is_refused_naming_the_joint() -> None:
    """The elbow's description says 150 N m at the joint; its drive reports 0x6076 for 100 N m behind
    the 50:1 gear."""
    sc = Scenario(duration=0.1)
    devices_side = robot_config()
    wrong = replace(JOINTS[1], scale=replace(JOINTS[1].scale, rated_torque=100.0))
    r = robot_rig(replace(devices_side, joints=(JOINTS[0], wrong, JOINTS[2])), sc)
    try:
        r.config = devices_side
        with pytest.raises(ConfigError, match=r"joint 2 'elbow': drive 2 reports motor rated torque 0x6076 = "
                                              r"2000 mN m.*rated_torque 150 N m: expected 0x6076 = 3000 mN m"):
            r.open()
    finally:
        r.close()


def test_names_must_be_distinct_and_printable() -> None:
    with pytest.raises(ConfigError, match="joint names must be distinct"):
        CanConfig((JOINTS[0], replace(JOINTS[1], name="shoulder")))
    with pytest.raises(ConfigError, match="printable"):
        CanJoint(4, JOINTS[0].scale, name="")
    assert robot_config().joint_label(2) == "joint 3 'wrist'"
    assert CanConfig.make((1, 2), JOINTS[0].scale).joint_label(1) == "joint 2"
    with pytest.raises(ConfigError, match=r"\['nodes'\] come from the CanConfig"):
        config_devices([], robot_config(), nodes=(1, 2, 3))
