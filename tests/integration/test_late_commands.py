"""A late command is a delay, not a disaster (issue 16, part 2): the paper scenario in lockstep on the in-process
device that delivers scripted writes a period late (:class:`~nldamp.hal.sim.LateSimRobot`), as a torque command that
missed its tick. The device says which write acts over each period (``robot.timing``); the loop predicts the state to
the tick its torque acts at, over the delay it measures, under the writes that act on the way.

Without late writes the device is the in-process backend's one period of delay, torque for torque. Cycle 30 is in
the free approach, the contact is at 0.0952 s (cycle 96) at 1 kHz.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nldamp.app.build import paper_loop
from nldamp.app.session import Session
from nldamp.clock import LockstepClock
from nldamp.control import PRESETS
from nldamp.control.metrics import ForceMetrics
from nldamp.errors import ConfigError
from nldamp.hal import registry
from nldamp.hal.sim import LateSimRobot
from nldamp.runtime.loop import LoopConfig
from nldamp.runtime.safety import FaultCode
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld

RATE = 1000.0
SC = Scenario(duration=0.6)
LAW = PRESETS["nonlinear_damping"]


def _run(late: frozenset[int] | None, late_streak: int | None = None) -> tuple[ForceMetrics, Session, SimWorld]:
    clock = LockstepClock()
    world = SimWorld(Plant(SC.arm, SC.workpiece, SC.q0, dt=SC.plant_dt), sensor=SensorModel())
    options = {} if late is None else {"late": late}
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / RATE, actuation_delay=1,
                                             **options)
    loop = paper_loop(SC, LAW, robot, sensor, clock, RATE, ideal=True)
    if late_streak is not None:
        loop.config = dataclasses.replace(loop.config, late_streak=late_streak)
    session = Session(SC, loop, clock, world=world)
    return session.run(), session, world


@pytest.fixture(scope="module")
def undisturbed() -> ForceMetrics:
    metrics, session, _ = _run(None)
    assert not session.loop.report.faults
    return metrics


def _late(session: Session) -> int:
    timing = session.loop.robot.timing
    assert timing is not None
    return timing.late


def test_without_late_writes_the_device_is_the_one_period_delay_torque_for_torque() -> None:
    _, _, ref_world = _run(None)
    _, late, late_world = _run(frozenset())
    assert isinstance(late.loop.robot, LateSimRobot)
    for a, b in zip(ref_world.trace(), late_world.trace(), strict=True):
        assert np.array_equal(a, b)
    assert _late(late) == 0 and not late.loop.report.faults


@pytest.mark.parametrize("cycle", [30, 97, 100])  # free space, the impact, the bounce after it
def test_a_single_late_command_leaves_the_loop_stable(cycle: int, undisturbed: ForceMetrics) -> None:
    metrics, session, _ = _run(frozenset({cycle}))
    assert not session.loop.report.faults
    assert _late(session) == 1
    assert metrics.contact_time_s == undisturbed.contact_time_s
    # one period with the torque before the late one at the impact moves the peak by ~2 points of 186 %
    assert metrics.overshoot_pct == pytest.approx(undisturbed.overshoot_pct, abs=2.5)
    assert metrics.settling_time_s == pytest.approx(undisturbed.settling_time_s, abs=2e-3)
    assert metrics.final_force_n == pytest.approx(SC.force, abs=1e-3)


def test_every_other_command_late_leaves_the_loop_stable(undisturbed: ForceMetrics) -> None:
    """Each late write is overtaken by the next: the write before it acts for two periods. Predicting under the
    latest commanded α (the one that never acts) went unstable here: a velocity-limit fault at cycle 144."""
    metrics, session, _ = _run(frozenset(range(30, 600, 2)))
    assert not session.loop.report.faults
    assert _late(session) == 285
    assert metrics.final_force_n == pytest.approx(SC.force, abs=0.2)
    assert metrics.contact_time_s == undisturbed.contact_time_s


def test_a_steady_two_period_delay_is_measured_and_predicted_over() -> None:
    """Every command from cycle 30 on a period late, the streak fault switched off: the delay is two periods and
    the loop predicts over two. Predicting over one (the nominal delay) ended in a velocity-limit fault at cycle 67
    in the free approach — the issue's real-time runs."""
    metrics, session, _ = _run(frozenset(range(30, 2000)), late_streak=10**6)
    assert not session.loop.report.faults
    timing = session.loop.robot.timing
    assert timing is not None and timing.delay == 2 and timing.late == 570
    assert metrics.final_force_n == pytest.approx(SC.force, abs=1e-3)
    assert metrics.contact_losses == 0


@pytest.mark.parametrize(("share", "seed"), [(0.3, 0), (0.5, 1), (0.7, 1)])
def test_commands_late_at_random_leave_the_loop_stable(share: float, seed: int, undisturbed: ForceMetrics) -> None:
    """A share of the commands late at random from cycle 20 on, the streak fault off. The loop predicts over the
    smallest delay of the latest commands (CommandTiming.horizon); predicting each over the latest command's delay
    made the horizon jump between one period and two, and went unstable: a velocity-limit trip at cycle 68 with 30 %
    late (seed 0), at cycle 52 with 70 % (seed 1)."""
    rng = np.random.default_rng(seed)
    late = frozenset(int(k) for k in np.flatnonzero(rng.random(600) < share) if k > 20)
    metrics, session, _ = _run(late, late_streak=10**6)
    assert not session.loop.report.faults
    assert _late(session) > 0.5 * share * 580
    assert metrics.overshoot_pct == pytest.approx(undisturbed.overshoot_pct, abs=30)
    assert metrics.final_force_n == pytest.approx(SC.force, abs=0.5)
    assert metrics.contact_losses == 0


def test_a_streak_of_late_commands_is_a_fault_of_its_own() -> None:
    _, session, _ = _run(frozenset(range(30, 200)))
    faults = session.loop.report.faults
    assert [f.code for f in faults] == [FaultCode.COMMAND_LATE_STREAK]
    fault = faults[0]
    assert fault.values == {"streak": 5, "late": 5, "delay": 2}
    assert "5 torque commands in a row missed the tick" in fault.message
    assert 30 < fault.cycle < 40  # the fifth late write's due tick, in the free approach


def test_late_streak_must_be_a_whole_number_of_commands() -> None:
    with pytest.raises(ConfigError, match="late_streak"):
        LoopConfig(late_streak=0)
