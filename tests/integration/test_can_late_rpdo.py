"""An RPDO that misses its SYNC (issue 16, part 2) on python-can's virtual bus, in lockstep: the simulated drive
applies an RPDO at the SYNC after it arrived; one injected as late (``late_rpdo``, nldamp/sim/can/faults.py) reaches
it just after that SYNC, so it acts a period late or is overtaken by the next. The master counts it from the drives'
feedback — each TPDO1 says the torque applied over the period before its SYNC — and the loop predicts over the delay
it measures (``CanRobot.timing``)."""

from __future__ import annotations

import dataclasses

import pytest

from nldamp.control.metrics import ForceMetrics
from nldamp.errors import ConfigError
from nldamp.hal.can.backend import CanRobot
from nldamp.runtime.safety import FaultCode
from nldamp.sim.can.faults import Fault, parse_fault
from tests.integration._can import Rig, make_rig
from tests.integration.test_can_backend import _session

FREE = 0.05  #: [s] in the free approach (the contact is at 0.098 s at 500 Hz)


def _run(faults: list[Fault], late_streak: int | None = None) -> tuple[ForceMetrics, CanRobot, Rig, list]:
    r = make_rig()
    try:
        session = _session(r)
        if late_streak is not None:
            session.loop.config = dataclasses.replace(session.loop.config, late_streak=late_streak)
        t0 = r.clock.now()
        for f in faults:
            r.arm.faults.inject(f, at=t0 + FREE)
        metrics = session.run()
        robot = session.loop.robot
        assert isinstance(robot, CanRobot)
        return metrics, robot, r, list(session.loop.report.faults)
    finally:
        r.close()


@pytest.fixture(scope="module")
def undisturbed() -> ForceMetrics:
    metrics, robot, _, faults = _run([])
    assert not faults
    assert robot.timing is not None and robot.timing.late == 0
    return metrics


def test_an_rpdo_that_misses_its_sync_is_counted_and_the_loop_stays_stable(undisturbed: ForceMetrics) -> None:
    metrics, robot, r, faults = _run([Fault("late_rpdo", node=2)])
    assert not faults
    assert r.arm.stats.faults.count("late_rpdo node 2") == 1
    assert robot.timing is not None and robot.timing.late == 1
    assert metrics.contact_time_s == undisturbed.contact_time_s
    assert metrics.overshoot_pct == pytest.approx(undisturbed.overshoot_pct, abs=0.5)
    assert metrics.settling_time_s == pytest.approx(undisturbed.settling_time_s, abs=2e-3)


def test_every_rpdo_a_period_late_is_measured_as_two_periods_and_predicted_over() -> None:
    """Every drive's RPDOs from 0.05 s on a period late, the streak fault switched off. Predicting over one period
    (the nominal delay) ended in a velocity-limit fault at cycle 51."""
    metrics, robot, _, faults = _run([Fault("late_rpdo", node=n, count=2000) for n in (1, 2, 3)], late_streak=10**6)
    assert not faults
    assert robot.timing is not None and robot.timing.delay == 2 and robot.timing.late > 400
    assert metrics.final_force_n == pytest.approx(20.0, abs=0.01)
    assert metrics.settling_time_s is not None


def test_rpdos_late_in_a_row_are_the_late_streak_fault() -> None:
    _, _, _, faults = _run([Fault("late_rpdo", node=2, count=10)])
    assert [f.code for f in faults] == [FaultCode.COMMAND_LATE_STREAK]
    assert faults[0].values == {"streak": 5, "late": 5, "delay": 2}


def test_a_late_rpdo_fault_names_its_drive() -> None:
    assert parse_fault("late_rpdo:node=2,count=3") == Fault("late_rpdo", node=2, count=3)
    with pytest.raises(ConfigError, match="takes no parameters"):
        Fault("late_rpdo", node=2, delay=1e-3)
