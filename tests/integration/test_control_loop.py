"""ControlLoop on the in-process backend: the same numbers as `nldamp simulate`, real time, no drift."""

from __future__ import annotations

import numpy as np
import pytest

from nldamp.app.build import backend_session, sim_session
from nldamp.app.devices import sensor_model
from nldamp.clock import LockstepClock, RealTimeClock, TickedClock
from nldamp.control import PRESETS
from nldamp.hal import registry
from nldamp.runtime.realtime import configure_realtime
from nldamp.runtime.record import LoopState
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario, simulate
from nldamp.sim.sensor import REAL_SENSOR
from nldamp.sim.world import SimWorld


@pytest.mark.parametrize("rate", [1000.0, 500.0])
@pytest.mark.parametrize("name", list(PRESETS))
def test_lockstep_loop_reproduces_simulate(name: str, rate: float) -> None:
    scenario = Scenario()
    expected = simulate(scenario, PRESETS[name], rate)
    session = sim_session(scenario, PRESETS[name], rate, lockstep=True, ideal=True)
    got = session.run()
    assert session.loop.report.faults == []
    t, q, w = session.world.trace()
    np.testing.assert_array_equal(t, expected.t)
    np.testing.assert_allclose(q, expected.q, rtol=0, atol=1e-12)
    np.testing.assert_allclose(w, expected.wrench, rtol=0, atol=1e-9)  # the sensor-frame round trip
    for key, value in expected.metrics.to_dict().items():
        assert getattr(got, key) == pytest.approx(value, rel=1e-9, abs=1e-9), key


def test_a_real_sensor_through_the_chain_keeps_the_paper_result() -> None:
    """Noise, a bias tared away at start, one sample of delay, the Kalman filter, a ramped F_r."""
    scenario = Scenario()
    runs = {}
    for name in ("low_damping", "nonlinear_damping"):
        session = sim_session(scenario, PRESETS[name], 1000.0, lockstep=True, ideal=False)
        runs[name] = session.run()
        assert session.loop.report.faults == [] and session.loop.report.cycles == 1500
    np.testing.assert_allclose(session.loop.chain.bias, REAL_SENSOR.bias, atol=4 * 0.06 / np.sqrt(100))
    nl, low = runs["nonlinear_damping"], runs["low_damping"]
    assert nl.contact_losses == 0 and low.contact_losses >= 1
    assert nl.peak_force_n < 0.6 * low.peak_force_n
    assert nl.final_force_n == pytest.approx(20.0, abs=0.3)
    assert nl.settling_time_s is not None and nl.settling_time_s < 0.3


def test_lockstep_deadlines_are_exact_multiples_of_the_period() -> None:
    class Recording(LockstepClock):
        def __init__(self) -> None:
            super().__init__()
            self.deadlines: list[float] = []

        def sleep_until(self, deadline: float) -> None:
            self.deadlines.append(deadline)
            super().sleep_until(deadline)

    session = sim_session(Scenario(duration=0.5), PRESETS["low_damping"], 1000.0, lockstep=True, ideal=True)
    clock = Recording()
    for device in (session.loop.robot, session.loop.sensor):
        device.clock = clock
    session.loop.clock = clock
    session.run()
    k = np.arange(len(clock.deadlines))
    assert len(clock.deadlines) == 500
    np.testing.assert_array_equal(np.array(clock.deadlines), k * 1e-3)


def test_real_time_run_completes_and_reports_statistics() -> None:
    session = sim_session(Scenario(duration=0.3), PRESETS["nonlinear_damping"], 1000.0, lockstep=False)
    assert isinstance(session.clock, RealTimeClock)
    session.run()
    report = session.loop.report
    summary = report.summary()
    assert summary["cycles"] == 300  # deadlines missed on a busy machine are skipped, and counted
    assert report.overruns <= summary["cycles"] and len(report.compute) == 300
    for key in ("period_error_us", "compute_us"):
        stats = summary[key]
        assert 0.0 <= stats["p50"] <= stats["p99"] <= stats["max"]
    t, _, _ = session.world.trace()
    assert t[-1] - session.loop.t_active >= 0.3 - 1e-4


class _LateWall(TickedClock):
    """Real time without a machine's load, so that a test can say what must happen: every sleep lands ``late``
    after its deadline and every look at the clock takes ``cost`` (a cycle's wake-up, I/O and compute — never a
    whole period), from a start off the plant's step grid."""

    def __init__(self, period: float, start: float = 0.1234567, late: float = 150e-6, cost: float = 20e-6) -> None:
        super().__init__(period)
        self.t, self.late, self.cost = start, late, cost

    def now(self) -> float:
        self.t += self.cost
        return self.t

    def sleep_until(self, deadline: float) -> None:
        self.t = max(self.t, deadline + self.late)


@pytest.mark.parametrize("ideal", [True, False])
def test_a_real_time_run_agrees_with_the_lockstep_run_in_the_plants_time(ideal: bool) -> None:
    """One time origin (issue 16, part 4): the plant of a real-time run in process, late on every deadline as a
    real one is, goes through the lockstep run's samples from the loop's first cycle on (its origin t_active, a
    tick), and so has its contact and settling times. Before, the world was sampled at each read's wall time and
    actuated from each write's, from a start off its step grid: settling came 11 ms late at 1 kHz."""
    scenario = Scenario(duration=0.4)
    lockstep = sim_session(scenario, PRESETS["nonlinear_damping"], 1000.0, lockstep=True, ideal=ideal)
    session = sim_session(scenario, PRESETS["nonlinear_damping"], 1000.0, lockstep=False, ideal=ideal)
    assert isinstance(session.clock, TickedClock) and session.clock.period == 1e-3  # the wiring the clock stands in for
    clock = _LateWall(1e-3)
    for device in (session.loop.robot, session.loop.sensor):
        device.clock = clock
    session.loop.clock = session.clock = clock
    expected, got = lockstep.run(), session.run()
    report = session.loop.report
    assert report.faults == [] and report.cycles == 400 and report.missed_deadlines == 0
    assert np.min(report.period_error.values()) >= 150e-6  # every cycle late, as in real time
    t0 = session.loop.t_active
    assert t0 > 0.1234567 and t0 / 1e-3 == pytest.approx(round(t0 / 1e-3), abs=1e-9)  # the origin: a tick
    t, q, w = session.world.trace()
    keep = t >= t0 - 1e-12
    t_lock, q_lock, w_lock = lockstep.world.trace()
    mine = t_lock >= lockstep.loop.t_active - 1e-12  # (0, or after the real sensor's tare)
    np.testing.assert_allclose(t[keep] - t0, t_lock[mine] - lockstep.loop.t_active, rtol=0, atol=1e-9)
    np.testing.assert_allclose(q[keep], q_lock[mine], rtol=0, atol=1e-9)
    np.testing.assert_allclose(w[keep], w_lock[mine], rtol=0, atol=1e-6)
    assert expected.contact_time_s is not None and expected.settling_time_s is not None
    assert got.contact_time_s == pytest.approx(expected.contact_time_s, abs=1e-9)
    assert got.settling_time_s == pytest.approx(expected.settling_time_s, abs=1e-9)


def test_the_measured_force_of_a_real_time_run_is_on_the_lockstep_runs_times() -> None:
    """The measured-force metrics (a backend without a plant trace: Zenoh, CAN) stamp each sample with its cycle's
    deadline — the tick it was read at —, not the moment the late cycle began: a real-time run late on every
    deadline measures the lockstep run's contact and settling times. Before, both came ``late`` + the reads'
    time (0.19 ms here) later."""
    scenario = Scenario(duration=0.4)
    runs = {}
    for name, clock in (("lockstep", LockstepClock()), ("real time", _LateWall(1e-3))):
        world = SimWorld(Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt),
                         sensor=sensor_model(True, 0))
        robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5e-3)
        runs[name] = backend_session(scenario, PRESETS["nonlinear_damping"], robot, sensor, clock, 1000.0, ideal=True)
    expected, got = runs["lockstep"].run(), runs["real time"].run()
    assert runs["real time"].loop.report.missed_deadlines == 0 and runs["real time"].loop.report.faults == []
    assert expected.contact_time_s is not None and expected.settling_time_s is not None
    assert got.contact_time_s == pytest.approx(expected.contact_time_s, abs=1e-9)
    assert got.settling_time_s == pytest.approx(expected.settling_time_s, abs=1e-9)
    assert got.overshoot_pct == pytest.approx(expected.overshoot_pct, rel=1e-9)


def test_real_time_clock_never_returns_before_the_deadline() -> None:
    clock = RealTimeClock()
    for k in range(1, 50):
        deadline = k * 2e-4
        clock.sleep_until(deadline)
        assert clock.now() >= deadline


def test_realtime_settings_are_best_effort_and_reported() -> None:
    notes = configure_realtime(priority=None, cpu=0, lock_memory=False)
    assert len(notes) == 1 and "CPU 0" in notes[0]


def test_force_reference_ramps_instead_of_stepping() -> None:
    session = sim_session(Scenario(duration=0.05), PRESETS["nonlinear_damping"], 1000.0, lockstep=True,
                          ideal=True, force_ramp=1000.0)
    rows = []
    session.loop.observer = lambda r: rows.append(r.copy())
    session.run()
    f_ref = np.array([r["f_ref"] for r in rows])
    target = session.scenario.f_ref
    # the largest component (F_y) moves 1000 N/s × 1 ms per cycle from 0 N at activation
    np.testing.assert_allclose(np.diff(f_ref[:19, 1]), 1.0, atol=1e-9)
    assert f_ref[0, 1] == pytest.approx(1.0)
    # along a straight line: the direction of F_r is the surface normal all the way
    np.testing.assert_allclose(f_ref[:20, 0] / f_ref[:20, 1], target[0] / target[1], rtol=1e-12)
    np.testing.assert_allclose(f_ref[-1], target)


def test_disabled_robot_is_held_by_its_brakes() -> None:
    session = sim_session(Scenario(), PRESETS["nonlinear_damping"], 1000.0, lockstep=True, ideal=True)
    robot, clock = session.loop.robot, session.clock
    q0 = robot.read().q
    clock.sleep_until(0.5)
    state = robot.read()
    np.testing.assert_array_equal(state.q, q0)
    assert np.all(state.qd == 0.0)
    assert session.loop.state is LoopState.IDLE
