"""The SocketCAN backend (nldamp.hal.can) against the simulated devices, in-process, on python-can's
``virtual`` bus: set-up, the paper scenario through ControlLoop, every CAN fault (docs/architecture.md).
The Robot / ForceSensor contract: tests/contract/test_can_backend.py.

The devices are stepped deterministically (tests/integration/_can.py: the rig of every CAN test).
One test serves the devices from a background thread instead, as ``nldamp can-sim`` does.

Why the scenario is compared with a *delayed* simulation: a CST drive applies an RPDO at the SYNC
after the one whose TPDOs it answers, so every torque acts one period later than in
``nldamp simulate`` (which has no transport delay). The in-process backend with
``actuation_delay=1`` has exactly that delay; what is left between the two is quantisation —
torque in ‰ (0.3 N m per ‰ with the example scale), position in encoder counts (0.48 µrad),
velocity in counts/s, the gauges in counts with a float32 calibration matrix. Drawn as independent
errors of ±½ step on every sample and fed through the in-process loop (200 draws, 500 Hz), they
make the largest |ΔF_n| of the run 0.033 ± 0.021 N, 0.12 N at most — the gauges' ½ count (≤ 0.014 N
on F_n) dominates, amplified at the impact; this run's own rounding gives 0.020 N. The tolerance is
0.2 N: 8 σ above that mean, far below the 13-24 N that a missing delay makes. Against
``nldamp simulate`` itself the contact comes exactly one period later and the settled force is
the same; the overshoot is larger (the price of the delay: docs/can.md#the-drives-transport-delay).
"""

from __future__ import annotations

import uuid
from collections.abc import Callable, Iterator
from dataclasses import replace

import can
import numpy as np
import pytest

from nldamp.app.build import backend_session, paper_loop
from nldamp.app.session import Session
from nldamp.clock import LockstepClock
from nldamp.control import PRESETS
from nldamp.errors import BackendError, ConfigError, DeviceFault
from nldamp.hal import registry
from nldamp.hal.can.backend import CanBackend
from nldamp.hal.can.cia402 import DriveState
from nldamp.hal.can.config import EXAMPLE_SCALE, AtiConfig, CanConfig
from nldamp.hal.can.scaling import JointScale
from nldamp.runtime.record import LoopState
from nldamp.runtime.safety import FaultCode
from nldamp.sim.can.devices import scenario_devices
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, simulate, trace_metrics
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld
from tests.integration._can import NODES, Rig, make_rig

LAW = PRESETS["nonlinear_damping"]


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = make_rig()
    yield r
    r.close()


# ============================================================================================
# set-up


def test_setup_configures_every_drive_and_reads_the_sensor(rig: Rig) -> None:
    robot, sensor = rig.open()
    assert [d.node for d in robot.drives] == list(NODES)
    assert all(d.rated_torque_mnm == 3000 for d in robot.drives)
    assert sensor.info.serial == "FT-SIM01" and sensor.info.force_unit == "N"
    arm = rig.arm.arm
    assert arm is not None
    for drive in arm.drives:
        assert drive.read(0x6060) == 10 and drive.read(0x1006) == 2000  # CST, 2 ms
        assert drive.read(0x60C2, 1) == 2 and drive.read(0x60C2, 2) == -3
        assert drive.read(0x1017) == 50 and drive.read(0x1016, 1) == 0x7F << 16 | 150
        assert drive.read(0x6007) == 1
        assert drive.nmt.name == "OPERATIONAL"
    assert robot.plan.bus(rig.buses[0].channel_info).load == pytest.approx(0.670, abs=0.01)
    # the sensor's wrench through the read calibration is the plant's (exact sensor here)
    rig.clock.sleep_until(rig.clock.now() + rig.config.period)
    robot.read()
    w = sensor.read()
    assert w is not None and np.allclose(w.values, 0.0, atol=1e-5)


def test_enable_walks_the_state_machine_and_close_resets_communication(rig: Rig) -> None:
    robot, _ = rig.open()
    robot.enable(hold=np.array([1.0, -2.0, 3.0]))
    assert set(robot.master.states().values()) == {DriveState.OPERATION_ENABLED}
    arm = rig.arm.arm
    assert arm is not None
    assert [d.torque_command() for d in arm.drives] == [3, -7, 10]  # the hold torque in ‰ (0.3 N m each)
    robot.write(np.array([30.0, 0.0, -30.0]))
    robot.read()
    assert [d.torque_command() for d in arm.drives] == [100, 0, -100]
    robot.disable()
    robot.close()
    rig.arm.process_pending()
    assert all(d.state is DriveState.SWITCH_ON_DISABLED for d in arm.drives)
    assert all(d.nmt.name == "PRE_OPERATIONAL" and d.read(0x1016, 1) == 0 for d in arm.drives)


def test_setup_refusals_name_what_is_wrong() -> None:
    r = make_rig(rate=1000.0)  # one bus at 1 kHz: 134 % load
    try:
        with pytest.raises(ConfigError, match=r"134\.0 %.*at most 520 Hz"):
            r.open()
        assert r.arm.stats.received == 0  # refused before anything went on the bus
        with pytest.raises(ConfigError, match="rated torque 0x6076 = 3000 mN m"):
            r.config = replace(r.config, period=2e-3, joints=tuple(
                replace(j, scale=JointScale(rated_torque=100.0, counts_per_rev=2**17, gear_ratio=100.0))
                for j in r.config.joints))
            r.open()
        r.config = CanConfig.make((1, 2, 4), EXAMPLE_SCALE, period=2e-3, sdo_timeout=0.05)
        with pytest.raises(BackendError, match="drive 4: no SDO answer"):
            r.open()
        r.config = CanConfig.make(NODES, EXAMPLE_SCALE, period=2e-3, sensor=AtiConfig(serial="FT-0042"))
        with pytest.raises(ConfigError, match=r"serial 'FT-SIM01'.*expects 'FT-0042'"):
            r.open()
        r.config = CanConfig.make(NODES, EXAMPLE_SCALE, period=2e-3, sensor=AtiConfig(base=0x69), sdo_timeout=0.05)
        with pytest.raises(BackendError, match="ATI sensor: no answer"):
            r.open()
    finally:
        r.close()


@pytest.mark.parametrize(("options", "message"), [
    ({}, "config=CanConfig"),
    ({"config": "x", "clock": LockstepClock()}, "config=CanConfig"),
    ({"config": CanConfig.make(NODES, EXAMPLE_SCALE, period=2e-3), "clock": LockstepClock(), "speed": 1},
     r"unknown CAN backend option\(s\) \['speed'\]"),
    ({"config": CanConfig.make(NODES, EXAMPLE_SCALE, period=2e-3), "clock": LockstepClock()}, "channel="),
    ({"config": CanConfig.make(NODES, EXAMPLE_SCALE, buses=(0, 0, 1), period=2e-3), "clock": LockstepClock(),
      "channel": "vcan0"}, r"devices on 2 bus\(es\).*got 1"),
    ({"config": CanConfig.make(NODES, EXAMPLE_SCALE, buses=(0, 0, 1), period=2e-3), "clock": LockstepClock(),
      "channel": ["vcan0", "vcan0"]}, "its own bus"),
    ({"config": CanConfig.make(NODES, EXAMPLE_SCALE, period=2e-3, sensor=None), "clock": LockstepClock()},
     "needs the F/T sensor"),
])
def test_backend_options_are_checked(options: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        CanBackend.open(**options)


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"joints": ()}, "at least one joint"),
    ({"master_node": 2}, "master_node"),
    ({"period": 1.5e-6}, "whole number of µs"),
    ({"heartbeat_period": 0.0005}, "heartbeat_period"),
    ({"heartbeat_misses": 1}, "heartbeat_misses"),
    ({"abort_connection_option": 0}, "0x6007"),
    ({"response_timeout": -1.0}, "response_timeout"),
    ({"sensor_bus": 2}, r"numbered 0..n-1"),
])
def test_config_refusals(kwargs: dict[str, object], message: str) -> None:
    base: dict[str, object] = {"joints": CanConfig.make(NODES, EXAMPLE_SCALE).joints, **kwargs}
    with pytest.raises(ConfigError, match=message):
        CanConfig(**base)  # type: ignore[arg-type]


# ============================================================================================
# the paper scenario


def _delayed_reference(scenario: Scenario, rate: float) -> tuple[Session, SimWorld]:
    """The in-process backend with the drives' one period of actuation delay."""
    clock = LockstepClock()
    world = SimWorld(Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt), sensor=SensorModel())
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / rate, actuation_delay=1)
    loop = paper_loop(scenario, LAW, robot, sensor, clock, rate, ideal=True)
    return Session(scenario, loop, clock, world=world), world


@pytest.mark.parametrize(("rate", "joint_buses", "sensor_bus"), [
    (500.0, (0, 0, 0), 0),   # one bus: 67 %
    (500.0, (0, 0, 0), 1),   # the sensor on its own bus
    (1000.0, (0, 0, 1), 1),  # 1 kHz needs two buses: joints 1-2 | joint 3 + sensor, 71 % | 69 %
])
def test_paper_scenario_over_can_is_the_simulation_with_the_drives_delay(
        rate: float, joint_buses: tuple[int, ...], sensor_bus: int) -> None:
    sc = Scenario(duration=0.6)
    r = make_rig(rate, joint_buses, sensor_bus, record=True, scenario=sc)
    try:
        robot, sensor = r.open()
        assert not robot.plan.warnings or rate == 1000.0  # 71 % warns
        session = backend_session(sc, LAW, robot, sensor, r.clock, rate, ideal=True)
        measured = session.run()
        assert not session.loop.report.faults
        stats = robot.master.stats
        assert stats.missing_tpdo == stats.missing_ft == stats.malformed == stats.late == 0
    finally:
        r.close()
    ref, ref_world = _delayed_reference(sc, rate)
    expected = ref.run()
    # the devices' world time is one period ahead of the master's clock: SYNC k reports the state
    # after the k-th period (the world advances, then the TPDOs are sampled)
    T = 1.0 / rate
    t, _, w = r.world.trace()
    keep = t >= session.loop.t_active + T - 1e-12
    t_can, w_can = t[keep] - session.loop.t_active - T, w[keep]
    t_ref, _, w_ref = ref_world.trace()
    n = min(len(t_can), len(t_ref))
    assert np.allclose(t_can[:n], t_ref[:n], atol=1e-9)
    f_can, f_ref = w_can[:n, :2] @ sc.normal, w_ref[:n, :2] @ sc.normal
    tol = 0.2  # N: what the quantisation's ±½ steps can do through the loop (module docstring)
    assert np.max(np.abs(f_can - f_ref)) < tol, "CAN run differs by more than quantisation"
    plant = trace_metrics(sc, t_can[:n], w_can[:n])
    assert plant.contact_time_s == pytest.approx(expected.contact_time_s, abs=1e-9)
    # the peaks differ by at most max |ΔF_n|
    assert plant.overshoot_pct == pytest.approx(expected.overshoot_pct, abs=100.0 * tol / sc.force)
    assert plant.settling_time_s == pytest.approx(expected.settling_time_s, abs=2e-3)
    # what the sensor measured at the control rate tells the same story
    assert measured.overshoot_pct == pytest.approx(plant.overshoot_pct, abs=2.0)
    # ½ count on each gauge (≤ 0.014 N on F_n) plus the plant's distance from F_r at 0.6 s (≤ 0.005 N)
    assert measured.final_force_n == pytest.approx(sc.force, abs=0.02)
    # against nldamp simulate (no transport delay): contact exactly one period later, same settled force
    sim = simulate(sc, LAW, rate).metrics
    assert plant.contact_time_s is not None and sim.contact_time_s is not None
    assert plant.contact_time_s - sim.contact_time_s == pytest.approx(T, abs=1.5 * sc.plant_dt)
    assert plant.final_force_n == pytest.approx(sim.final_force_n, abs=0.01)
    assert plant.overshoot_pct > sim.overshoot_pct  # the delay's cost, measured in bench/can.py


def test_devices_served_by_a_thread_as_can_sim_does() -> None:
    """The same path with the devices answering from their own thread (real hand-offs)."""
    sc = Scenario(duration=0.2)
    clock = LockstepClock()
    ch = uuid.uuid4().hex
    devices = scenario_devices(can.Bus(interface="virtual", channel=ch), sc, period=2e-3,
                               sensor_model=SensorModel(), clock=clock)
    bus = can.Bus(interface="virtual", channel=ch)
    try:
        with devices.serving(max_wait=0.001):
            robot, sensor = CanBackend.open(config=CanConfig.make(NODES, EXAMPLE_SCALE, period=2e-3,
                                                                  response_timeout=1.0), clock=clock, bus=bus)
            session = backend_session(sc, LAW, robot, sensor, clock, 500.0, ideal=True)
            session.run()
            session.close()
        assert not session.loop.report.faults and session.loop.report.cycles == 100
        assert robot.master.stats.missing_tpdo == 0
    finally:
        bus.shutdown()
        devices.bus.shutdown()


# ============================================================================================
# faults (docs/architecture.md): every one ends in a safe stop of the whole arm, latched until a reset


def _session(r: Rig, sensor_model: SensorModel | None = None) -> Session:
    robot, sensor = r.open()
    return backend_session(Scenario(duration=1.0), LAW, robot, sensor, r.clock, 500.0, ideal=sensor_model is None)


def _run(session: Session, seconds: float, at: Callable[[float], None] | None = None) -> list[np.void]:
    rows: list[np.void] = []
    trace = session.loop.observer

    def observe(row: np.void) -> None:
        rows.append(row.copy())
        if trace is not None:
            trace(row)

    session.loop.observer = observe

    def tick() -> bool:
        if at is not None and rows:
            at(session.clock.now() - session.loop.t_active)
        return False

    session.loop.run(session.scenario.f_ref, duration=seconds, should_stop=tick)
    session.loop.observer = trace
    return rows


def _once(action: Callable[[], None], when: float) -> Callable[[float], None]:
    done = [False]

    def at(t: float) -> None:
        if t >= when and not done[0]:
            done[0] = True
            action()

    return at


def _assert_stopped(r: Rig, session: Session, code: FaultCode, kind: str | None = None) -> None:
    loop = session.loop
    assert loop.state is LoopState.STOPPED, loop.state
    fault = loop.report.faults[0]
    assert fault.code is code, fault
    if kind is not None:
        assert fault.values.get("kind") == kind, fault
    assert fault.history is not None and fault.history.shape[0] > 10  # the cycles before it are kept
    assert not loop.robot.enabled
    arm = r.arm.arm
    assert arm is not None
    r.arm.process_pending()
    assert all(d.state is not DriveState.OPERATION_ENABLED for d in arm.drives), [d.state for d in arm.drives]


CONTACT = 0.2  #: in contact, settling


@pytest.mark.parametrize(("inject", "code", "kind"), [
    ({"kind": "emcy", "node": 2, "code": 0x2310}, FaultCode.BACKEND, "emcy"),
    ({"kind": "heartbeat_stop", "node": 3}, FaultCode.BACKEND, "heartbeat_lost"),
    ({"kind": "reboot", "node": 1}, FaultCode.BACKEND, "nmt_state"),
    ({"kind": "bus_error", "error": "bus_off"}, FaultCode.BACKEND, "bus_off"),
    ({"kind": "drop_tpdo", "node": 2}, FaultCode.JOINT_STALE, None),
    ({"kind": "late_tpdo", "node": 1, "delay": 1e-4}, FaultCode.JOINT_STALE, None),
    ({"kind": "bad_dlc", "node": 3, "pdo": 2}, FaultCode.JOINT_STALE, None),
    ({"kind": "ati_status", "bits": 0x8010}, FaultCode.FT_INVALID, None),
    ({"kind": "ati_drop"}, FaultCode.FT_MISSING, None),
    ({"kind": "ati_bad_dlc"}, FaultCode.FT_MISSING, None),
])
def test_every_can_fault_ends_in_a_safe_stop(rig: Rig, inject: dict[str, object], code: FaultCode,
                                             kind: str | None) -> None:
    session = _session(rig)
    options = dict(inject)
    name = str(options.pop("kind"))
    if name in ("drop_tpdo", "late_tpdo", "bad_dlc", "ati_drop", "ati_bad_dlc"):
        options["count"] = 1000  # persisting; a single one is held (next test)
    # the safe stop brakes the arm to rest (at most stop_timeout = 1 s), then disables the drives
    _run(session, CONTACT + 1.1, _once(lambda: rig.arm.inject(name, **options), CONTACT))  # type: ignore[arg-type]
    _assert_stopped(rig, session, code, kind)
    fault = session.loop.report.faults[0]
    assert CONTACT < fault.t - session.loop.t_active < CONTACT + (0.2 if name == "heartbeat_stop" else 0.02)


@pytest.mark.parametrize("inject", [
    {"kind": "drop_tpdo", "node": 2}, {"kind": "late_tpdo", "node": 1, "delay": 1e-4},
    {"kind": "bad_dlc", "node": 3}, {"kind": "unknown_id", "count": 5}, {"kind": "ati_drop"},
    {"kind": "ati_bad_dlc"}, {"kind": "ati_status", "count": 2}, {"kind": "bus_error", "error": "error_passive"},
    {"kind": "emcy", "node": 2, "code": 0x0000, "fault": False},
])
def test_a_single_bad_or_missing_frame_is_counted_and_held_not_a_stop(rig: Rig, inject: dict[str, object]) -> None:
    session = _session(rig)
    options = dict(inject)
    name = str(options.pop("kind"))
    _run(session, 0.4, _once(lambda: rig.arm.inject(name, **options), CONTACT))  # type: ignore[arg-type]
    assert not session.loop.report.faults and session.loop.state is LoopState.RUNNING
    stats = session.loop.robot.master.stats  # type: ignore[attr-defined]
    seen = stats.missing_tpdo + stats.missing_ft + stats.malformed + stats.late + stats.error_frames + stats.emcy
    assert seen + session.loop.report.ft_missing >= 1, stats


def test_devices_that_die_stop_the_arm_within_a_few_periods(rig: Rig) -> None:
    session = _session(rig)

    def die() -> None:
        rig.buses[0].dead = True

    rows = _run(session, 0.4, _once(die, CONTACT))
    assert session.loop.report.faults[0].code is FaultCode.JOINT_STALE
    t_fault = session.loop.report.faults[0].t - session.loop.t_active
    assert t_fault - CONTACT < 5 * rig.config.period
    assert session.loop.state is LoopState.STOPPED and not session.loop.robot.enabled
    assert rows[-1]["state"] == "stopped"


def test_a_drive_fault_is_latched_until_an_explicit_reset(rig: Rig) -> None:
    session = _session(rig)
    _run(session, 0.3, _once(lambda: rig.arm.inject("emcy", node=2), CONTACT))
    _assert_stopped(rig, session, FaultCode.BACKEND, "emcy")
    _run(session, 0.1)  # still stopped: nothing clears it by itself
    assert session.loop.state is LoopState.STOPPED and len(session.loop.report.faults) == 1
    robot = session.loop.robot
    with pytest.raises(DeviceFault, match="EMCY 0x2310"):
        robot.write(np.zeros(3)) if robot.enabled else robot.read()  # reads keep raising the latch
    session.loop.reset()  # the explicit reset: fault reset on the drive, back to operation enabled
    assert session.loop.state is LoopState.RUNNING
    rows = _run(session, 0.3)
    assert len(session.loop.report.faults) == 1 and session.loop.state is LoopState.RUNNING
    f_n = np.array([r["f_raw"][:2] for r in rows]) @ session.scenario.normal
    assert abs(f_n[-1] - 20.0) < 1.0  # pressing again


def test_a_persisting_drive_fault_refuses_the_reset(rig: Rig) -> None:
    session = _session(rig)
    _run(session, 0.3, _once(lambda: rig.arm.inject("emcy", node=1, persist=True), CONTACT))
    with pytest.raises(BackendError, match="drive 1: fault"):
        session.loop.reset()
    assert not session.loop.robot.enabled


def test_a_failed_send_stops_every_drive_none_keeps_its_torque(rig: Rig) -> None:
    session = _session(rig)

    def jam() -> None:
        rig.buses[0].fail_send.add(0x201)  # node 1's RPDO1

    _run(session, CONTACT + 1.1, _once(jam, CONTACT))
    _assert_stopped(rig, session, FaultCode.BACKEND, "send_failed")
    arm = rig.arm.arm
    assert arm is not None
    assert [d._cw_prev for d in arm.drives] == [0x02, 0x02, 0x02]  # quick stop, and nothing after it
    assert all(d.torque_command() == 0 for d in arm.drives)


def test_a_latched_drive_fault_keeps_quick_stop_not_disable_voltage(rig: Rig) -> None:
    session = _session(rig)
    _run(session, CONTACT + 0.2, _once(lambda: rig.arm.inject("emcy", node=2), CONTACT))
    arm = rig.arm.arm
    assert arm is not None
    assert [d._cw_prev for d in arm.drives] == [0x02, 0x02, 0x02]
    assert [d.state for d in arm.drives] == [DriveState.SWITCH_ON_DISABLED, DriveState.FAULT,
                                             DriveState.SWITCH_ON_DISABLED]  # quick stop ended (0x605A = 2)


def test_a_rebooted_drive_refuses_the_reset(rig: Rig) -> None:
    session = _session(rig)
    _run(session, CONTACT + 0.1, _once(lambda: rig.arm.inject("reboot", node=1), CONTACT))
    # refused either way: its lost heartbeat (a reboot resets 0x1017) or its lost set-up
    with pytest.raises(BackendError, match="drive 1"):
        session.loop.reset()
    assert not session.loop.robot.enabled


def test_a_receive_error_is_a_latched_fault_and_close_still_works(rig: Rig) -> None:
    session = _session(rig)

    def down() -> None:
        rig.buses[0].fail_recv = True

    _run(session, CONTACT + 0.05, _once(down, CONTACT))
    fault = session.loop.report.faults[0]
    assert fault.code is FaultCode.BACKEND and fault.values["kind"] == "recv_failed"
    assert not session.loop.robot.enabled
    session.close()  # no exception: the backends are released


def test_a_saturated_gauge_is_a_sensor_fault_not_a_small_force(rig: Rig) -> None:
    from nldamp.errors import SensorFault

    robot, sensor = rig.open()
    rig.clock.sleep_until(rig.clock.now() + rig.config.period)
    robot.read()
    robot.master.ft = (0, (100, 32767, -5, 7, 0, 1))  # what a real sensor sends: no status bit
    with pytest.raises(SensorFault, match="saturated"):
        sensor.read()


def test_a_gear_efficiency_in_the_scale_is_accepted_and_a_missing_one_refused() -> None:
    """The drives report 3000 mN m behind 100:1: 270 N m at the joint is right with an efficiency of
    0.9 and wrong without one (the commands would be 10 % off)."""
    scale = JointScale(rated_torque=270.0, counts_per_rev=2**17, gear_ratio=100.0, efficiency=0.9)
    for given, error in ((scale, None), (replace(scale, efficiency=1.0), r"joint 1: drive 1 reports .*expected "
                                                                        r"0x6076 = 2700 mN m")):
        r = make_rig()
        try:
            r.config = CanConfig.make(NODES, given, period=2e-3, response_timeout=1.0)
            if error is None:
                robot, _ = r.open()
                assert len(robot.drives) == 3
            else:
                with pytest.raises(ConfigError, match=error):
                    r.open()
        finally:
            r.close()


def test_a_noisy_real_sensor_runs_through_the_kalman_filter() -> None:
    """Noise, bias and a sample of delay from the simulated sensor; the loop tares and filters."""
    from nldamp.sim.sensor import REAL_SENSOR

    r = make_rig(sensor_model=REAL_SENSOR)
    try:
        session = _session(r, REAL_SENSOR)
        metrics = session.run()
        assert not session.loop.report.faults
        assert metrics.final_force_n == pytest.approx(20.0, abs=1.0)
    finally:
        r.close()
