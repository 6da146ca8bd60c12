"""A robot whose drives differ: each joint its own rated torque, encoder, gear, direction and zero
offset, the sensor mounted rotated and off the flange with a tool on it — over CAN on python-can's
``virtual`` bus against simulated devices built from the same per-joint description, and in-process.

The comparison is the one of the CAN equivalence test (tests/integration/test_can_backend.py):
the in-process backend with the drives' one period of actuation delay, the normal force within
0.1 N, which is what the quantisation leaves (torque in ‰ of each drive's rated torque, position
in its counts, the gauges in counts) — over the whole run with a bare sensor, outside the impact
with the tool (its quantised weight may move the contact by one plant step: see the test).
Direction and offset must cancel exactly between master and drive: a sign or offset wrong on
either side moves the arm elsewhere.
"""

from __future__ import annotations

import math
import uuid
from dataclasses import replace

import can
import numpy as np
import pytest

from nldamp.app.session import Session, backend_session, paper_loop
from nldamp.clock import LockstepClock
from nldamp.errors import ConfigError
from nldamp.ft.chain import ChainParams
from nldamp.ft.frames import SensorMounting, ToolLoad
from nldamp.hal import registry
from nldamp.hal.can.config import CanConfig, CanJoint
from nldamp.hal.can.scaling import JointScale, counts_to_rad, rad_to_counts
from nldamp.sim.can.devices import config_devices
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, trace_metrics
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld
from tests.integration.test_can_backend import LAW, Rig, SteppedBus

RATE = 500.0
#: three different drives; joint 1 carries the impact (up to 6.8 kN m: only 300 N m rated has the
#: INT16 ‰ range for it), joint 3 the least, so it gets the coarsest encoder
JOINTS = (
    CanJoint(1, JointScale(rated_torque=300.0, counts_per_rev=2**20, gear_ratio=100.0, offset=-0.25), name="shoulder"),
    CanJoint(2, JointScale(rated_torque=150.0, counts_per_rev=2**17, gear_ratio=50.0, direction=-1), name="elbow"),
    CanJoint(3, JointScale(rated_torque=50.0, counts_per_rev=4096, gear_ratio=160.0, offset=0.5), name="wrist"),
)
#: the sensor rotated 90° about z, 5 cm back from the tool point toward the flange; a 1.2 kg tool
#: with its centre of mass halfway to the tip
MOUNTING = SensorMounting.planar(math.pi / 2, (-0.05, 0.0))
TOOL = ToolLoad(mass=1.2, com=(0.0, -0.025, 0.0))
CHAIN = ChainParams(MOUNTING, TOOL)


def robot_config(period: float = 1.0 / RATE, **options: object) -> CanConfig:
    """The master's description of the robot (lockstep: a long response timeout, which only a
    lost frame waits for)."""
    return CanConfig(JOINTS, period=period, **{"response_timeout": 1.0, "sdo_timeout": 0.2, **options})  # type: ignore[arg-type]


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


def _reference(scenario: Scenario, loaded: bool) -> tuple[Session, SimWorld]:
    """The same arm (mounting, tool) in-process, with the drives' one period of actuation delay."""
    clock = LockstepClock()
    world = SimWorld(Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt),
                     MOUNTING if loaded else None, TOOL if loaded else None, SensorModel())
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / RATE, actuation_delay=1)
    loop = paper_loop(scenario, LAW, robot, sensor, clock, RATE, ideal=True, chain=CHAIN if loaded else None)
    return Session(scenario, loop, clock, world=world), world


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
    """The plant's normal force within 0.1 N of the in-process run's over the whole run, and the
    metrics within the equivalence test's tolerances.

    With the tool the F/T reading in free space is its weight, compensated by the chain: over
    CAN that is a quantised reading (±½ gauge count, ≈ 0.01 N) where the bare sensor reads exact
    zeros, so the approach differs by ~10⁻⁵ rad and the contact may come one plant step (100 µs)
    later. On the steep rise (60 N in 2 ms) that shifts the force by up to 0.34 N (measured), the
    peak by 1.2 % of F_r: with the tool the 0.1 N holds outside the impact (before the contact and
    once settled), 0.5 N within it, the contact time within one plant step and the overshoot
    within 2 %."""
    sc = Scenario(duration=0.6)
    r = robot_rig(robot_config(), sc, loaded, record=True)
    try:
        robot, sensor = r.open()
        assert [d.rated_torque_mnm for d in robot.drives] == [3000, 3000, 312]
        session = backend_session(sc, LAW, robot, sensor, r.clock, RATE, ideal=True, chain=CHAIN if loaded else None)
        session.run()
        assert not session.loop.report.faults
        stats = robot.master.stats
        assert stats.missing_tpdo == stats.missing_ft == stats.malformed == stats.late == 0
    finally:
        r.close()
    ref, ref_world = _reference(sc, loaded)
    expected = ref.run()
    T = 1.0 / RATE  # the devices' world is one period ahead of the master's clock (test_can_backend)
    t, q, w = r.world.trace()
    keep = t >= session.loop.t_active + T - 1e-12
    t_can, q_can, w_can = t[keep] - session.loop.t_active - T, q[keep], w[keep]
    t_ref, q_ref, w_ref = ref_world.trace()
    n = min(len(t_can), len(t_ref))
    assert n > 0.9 * sc.duration / sc.plant_dt
    assert np.allclose(t_can[:n], t_ref[:n], atol=1e-9)
    t_can, q_can, w_can, q_ref, w_ref = t_can[:n], q_can[:n], w_can[:n], q_ref[:n], w_ref[:n]
    plant = trace_metrics(sc, t_can, w_can)
    assert expected.contact_time_s is not None and expected.settling_time_s is not None
    assert plant.contact_time_s == pytest.approx(expected.contact_time_s, abs=(sc.plant_dt if loaded else 0) + 1e-9)
    assert plant.overshoot_pct == pytest.approx(expected.overshoot_pct, abs=2.0 if loaded else 1.0)
    assert plant.settling_time_s == pytest.approx(expected.settling_time_s, abs=2e-3)
    assert plant.final_force_n == pytest.approx(expected.final_force_n, abs=0.01)
    df = np.abs(w_can[:, :2] @ sc.normal - w_ref[:, :2] @ sc.normal)
    outside = (t_can < expected.contact_time_s) | (t_can > expected.settling_time_s) if loaded else np.ones(n, bool)
    assert np.max(df[outside]) < 0.1, "CAN run differs by more than quantisation"
    assert np.max(df) < 0.5
    # direction and offset cancel: a sign or an offset wrong on either side would be radians
    assert np.max(np.abs(q_can - q_ref)) < 1e-4


def test_a_drive_with_another_rated_torque_is_refused_naming_the_joint() -> None:
    """The elbow's description says 150 N m at the joint; its drive reports 0x6076 for 100 N m behind
    the 50:1 gear (a gear efficiency down to 0.5 is allowed: 0x6076 for up to 300 N m passes)."""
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
