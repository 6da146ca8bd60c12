"""CommandTiming: which command acts when, from a device that says so (nldamp/hal/base.py)."""

from __future__ import annotations

from nldamp.clock import LockstepClock
from nldamp.hal.base import DELAY_WINDOW, CommandTiming
from nldamp.hal.sim import SimRobot
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.world import SimWorld


def _timing(*sent: tuple[int, int]) -> CommandTiming:
    """Writes (number, tick answered), tagged 100 + number."""
    t = CommandTiming(1)
    for write, tick in sent:
        t.sent(write, tick, 100 + write)
    return t


def test_commands_on_time_have_the_nominal_delay() -> None:
    t = _timing((1, 1), (2, 2))
    t.report(2, 101)
    t.report(3, 102)
    assert (t.delay, t.acting, t.late, t.streak) == (1, 2, 0, 0)


def test_a_late_command_overtaken_by_the_next_is_counted_and_measures_no_delay() -> None:
    t = _timing((1, 1), (2, 2))
    t.report(2, 101)
    t.report(3, 101)  # write 2 missed tick 3: write 1 still acts
    assert (t.acting, t.late, t.streak) == (1, 1, 1)
    t.sent(3, 3, 103)
    t.report(4, 103)  # write 3 on time, write 2 never acted
    assert (t.delay, t.acting, t.late, t.streak) == (1, 3, 1, 0)


def test_commands_late_in_a_row_measure_two_periods_and_count_the_streak() -> None:
    t = _timing((1, 1), (2, 2), (3, 3))
    t.report(2, 101)
    t.report(3, 101)
    t.report(4, 102)  # write 2 acts from tick 4: two periods after its state; write 3 is due and not acting
    assert (t.delay, t.acting, t.late, t.streak) == (2, 2, 2, 2)


def test_the_horizon_is_the_smallest_delay_of_the_latest_commands() -> None:
    """One command two periods late among commands on time leaves the horizon at one period (the next command is
    no more likely late); every command two periods late makes it two, after DELAY_WINDOW of them."""
    t = _timing((1, 1))
    t.report(2, 101)  # write 1 on time
    t.sent(2, 2, 102)
    t.report(3, 101)
    t.report(4, 102)  # write 2 acts from tick 4: two periods
    assert (t.delay, t.horizon) == (2, 1)
    for k in range(3, 3 + DELAY_WINDOW):  # write k answers tick k, acts from tick k + 2
        t.sent(k, k, 100 + k)
        t.report(k + 2, 100 + k)
        assert t.horizon == (2 if k >= 2 + DELAY_WINDOW - 1 else 1), k
    assert t.delay == 2


def test_nothing_is_learnt_from_an_unknown_report_or_a_tick_told_already() -> None:
    t = _timing((1, 1), (2, 2))
    t.report(2, 101)
    t.report(2, 0)  # the same state read twice
    t.report(3, None)  # the device cannot tell
    assert (t.tick, t.acting, t.late) == (2, 1, 0)


def test_no_command_answering_a_state_is_no_late_command() -> None:
    t = _timing((1, 1))
    t.report(2, 101)
    t.report(3, 101)  # the loop sent nothing for tick 2 (it held, or skipped the cycle)
    assert (t.late, t.streak) == (0, 0)


def test_the_holding_torque_after_the_enable_is_no_command_of_ours() -> None:
    t = _timing((1, 1))
    t.report(2, 0)  # write 1 missed its tick: the hold still acts
    assert (t.acting, t.late, t.streak) == (0, 1, 1)


def test_a_device_that_does_not_say_gets_the_nominal_delay_and_the_latest_writes() -> None:
    sc = Scenario()
    robot = SimRobot(SimWorld(Plant(sc.arm, sc.workpiece, sc.q0, dt=sc.plant_dt)), LockstepClock(), actuation_delay=1)
    assert robot.timing is None and robot.actuation() == (1, 0)  # the holding torque acts
    robot.enable()
    for _ in range(3):
        robot.write(sc.arm.gravity(sc.q0))
    assert robot.writes == 3 and robot.actuation() == (1, 3)
