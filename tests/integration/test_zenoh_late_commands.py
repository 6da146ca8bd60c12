"""The real-time simulator and the Zenoh backend agree on the tick each torque acts at (issue 16, part 2).

The simulator of `nldamp sim --realtime` (:class:`~nldamp.sim.zenoh_sim.ZenohSim` with a rate) runs on a clock the
test steps: a tick happens when the test lets it, so a command is on time (taken before the next tick) or late (sent
after it) as the test scripts, over real Zenoh sessions on loopback. Each state says which command acts from its
tick on; the backend (``period=``) measures each command's delay and counts the late ones (``robot.timing``); a
command is stamped with the state its read returned, even when a newer one has come since.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable, Iterator

import numpy as np
import pytest

from nldamp.errors import ConfigError
from nldamp.hal import registry
from nldamp.hal.zenoh.backend import ZenohRobot
from nldamp.sim.scenario import Scenario
from nldamp.sim.world import SimWorld
from nldamp.sim.zenoh_sim import ZenohSim
from tests.integration._zenoh import listen_session, make_world

T = 1e-3
SC = Scenario()
HANG = 10.0  #: [s] a bound on a hang, never a measure: each wait ends as soon as what it waits for has happened


class TickGate:
    """The simulator's clock: time k·T of the latest tick; free-running (a tick per ms of wall time) until
    :meth:`hold`, then a tick only when :meth:`release` lets it."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._t = 0.0
        self._free = True
        self._allowed = 0

    def now(self) -> float:
        with self._cond:
            return self._t

    def sleep_until(self, deadline: float) -> None:
        k = round(deadline / T)
        with self._cond:
            if self._free:
                self._cond.wait(T)
            end = time.monotonic() + HANG
            while not self._free and k > self._allowed and time.monotonic() < end:
                self._cond.wait(0.05)
            self._t = max(self._t, deadline)

    def hold(self) -> int:
        """No tick after the one in progress; its index."""
        with self._cond:
            self._free = False
            self._allowed = round(self._t / T) + 1
            return self._allowed

    def release(self) -> int:
        with self._cond:
            self._allowed += 1
            self._cond.notify_all()
            return self._allowed


def _until(what: Callable[[], bool], why: str) -> None:
    end = time.monotonic() + HANG
    while not what():
        assert time.monotonic() < end, why
        time.sleep(0.0005)


@pytest.fixture
def stepped() -> Iterator[tuple[TickGate, SimWorld, ZenohSim, ZenohRobot]]:
    session, ep = listen_session()
    gate = TickGate()
    world = make_world()
    sim = ZenohSim(world, session, rate=1.0 / T, hold_after=HANG, lease=10 * HANG, clock=gate)
    robot, sensor = registry.get("zenoh").open(realtime=True, connect=ep, max_age=10 * HANG, period=T)
    assert isinstance(robot, ZenohRobot)
    try:
        yield gate, world, sim, robot
    finally:
        sensor.close()
        robot.close()
        sim.close()
        session.close()  # type: ignore[no-untyped-call]


def _tick(gate: TickGate, robot: ZenohRobot) -> int:
    """Let the next tick happen and wait for its state at the backend; its index."""
    k = gate.release()
    _until(lambda: robot.link.latest is not None and robot.link.latest.t >= k * T - 1e-9, f"no state of tick {k}")
    return k


def test_each_command_acts_at_the_tick_both_sides_say(stepped: tuple[TickGate, SimWorld, ZenohSim, ZenohRobot]) \
        -> None:
    gate, world, sim, robot = stepped
    hold = SC.arm.gravity(robot.read().q)
    robot.enable(hold=hold)
    k = gate.hold()
    _until(lambda: robot.link.latest is not None and robot.link.latest.t >= k * T - 1e-9, "no state after the hold")
    late_at = {3, 7, 8}  # the writes sent after the next tick: one alone, then two in a row
    timing = robot.timing
    assert timing is not None
    torque = {0: hold}
    seen: list[tuple[int, int, int, int]] = []  # (write acting, late, streak, delay) at each state read
    for w in range(1, 13):
        robot.read()
        seen.append((timing.acting, timing.late, timing.streak, timing.delay))
        assert np.array_equal(world.torque, torque[timing.acting])  # the simulator applies what the state says
        torque[w] = hold + 1e-3 * w
        taken = sim.stats.torques
        if w in late_at:
            _tick(gate, robot)  # its tick comes first: the command misses it
        robot.write(torque[w])
        _until(lambda: sim.stats.torques > taken, f"write {w} not taken")  # noqa: B023 (waited for at once)
        if w not in late_at:
            _tick(gate, robot)
    assert seen == [
        (0, 0, 0, 1), (1, 0, 0, 1), (2, 0, 0, 1),
        (2, 1, 1, 1),  # write 3 missed its tick: write 2 still acts
        (4, 1, 0, 1),  # write 4 on time overtakes it: write 3 never acts
        (5, 1, 0, 1), (6, 1, 0, 1),
        (6, 2, 1, 1),  # write 7 missed its tick
        (7, 3, 2, 2),  # write 7 acts a period late (a delay of two), and write 8 missed its tick too
        (9, 3, 0, 1),  # write 9 on time overtakes write 8
        (10, 3, 0, 1), (11, 3, 0, 1),
    ]
    assert sim.stats.missed == timing.late == 3  # the simulator counted the same ticks


@pytest.mark.parametrize("period", [0.0, -1e-3, float("nan"), "1ms"])
def test_a_bad_tick_is_refused_before_anything_opens(period: object) -> None:
    with pytest.raises(ConfigError, match="period must be > 0 s"):
        registry.get("zenoh").open(realtime=True, connect="tcp/127.0.0.1:9", period=period)
