"""The simulator's real-time mode (`nldamp sim --realtime`) and the zenoh backend on its ticks, on
real Zenoh sessions with a loopback-only config: the safe torque when commands stop, mixed-up modes
refused with a reason, a 1 kHz run through a separate simulator process with its statistics, the
simulator dying. Wall-clock tests: they check behaviour and counters, never a timing threshold."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections.abc import Iterator

import numpy as np
import pytest

from nldamp.app.build import backend_session
from nldamp.clock import DeviceClock, LockstepClock
from nldamp.control import PRESETS
from nldamp.errors import BackendError, StaleData
from nldamp.hal import registry
from nldamp.hal.zenoh.backend import ZenohForceSensor, ZenohRobot
from nldamp.hal.zenoh.session import open_session
from nldamp.hal.zenoh.wire import Op, Step, decode_state, step_key
from nldamp.runtime.record import LoopState
from nldamp.runtime.safety import FaultCode
from nldamp.sim.scenario import Scenario
from nldamp.sim.world import SimWorld
from nldamp.sim.zenoh_sim import ZenohSim
from tests.integration._zenoh import REPO, listen_session, make_world, sim_process, wait_for

SC = Scenario()


@pytest.fixture
def realtime() -> Iterator[tuple[str, SimWorld, ZenohSim]]:
    session, ep = listen_session()
    world = make_world()
    # hold_after clear of the test thread's stalls; the lease long enough for the hold, not its end, to be seen
    sim = ZenohSim(world, session, rate=1000.0, hold_after=0.2, lease=10.0)
    yield ep, world, sim
    sim.close()
    session.close()  # type: ignore[no-untyped-call]


def _open(ep: str, max_age: float = 1.0) -> tuple[ZenohRobot, ZenohForceSensor]:
    robot, sensor = registry.get("zenoh").open(realtime=True, connect=ep, max_age=max_age)
    assert isinstance(robot, ZenohRobot) and isinstance(sensor, ZenohForceSensor)
    assert isinstance(robot.clock, DeviceClock)
    return robot, sensor


def test_commands_stopping_make_the_simulator_hold_the_safe_torque_until_enabled(
        realtime: tuple[str, SimWorld, ZenohSim]) -> None:
    ep, world, sim = realtime
    robot, sensor = _open(ep)
    try:
        hold = SC.arm.gravity(robot.read().q)
        robot.enable(hold=hold)
        clock = robot.clock
        t = clock.now()
        for _ in range(50):  # 50 periods of a torque that lifts the arm a little beyond gravity
            t += 1e-3
            clock.sleep_until(t)
            js = robot.read()
            robot.write(SC.arm.gravity(js.q) + 2.0)
        wait_for(lambda: sim.stats.torques >= 40)
        assert not sim.holding
        # the commands stop: after hold_after the simulator holds G(q) − D q̇ and the arm comes to rest
        wait_for(lambda: sim.holding)
        assert sim.stats.holds == 1
        time.sleep(1.0)
        _, qd, _, _ = world.joint_state()
        assert np.abs(qd).max() < 0.05
        with pytest.raises(BackendError, match="holds its safe torque"):  # the controller is told …
            robot.read()
        q = world.joint_state()[0]
        taken = sim.stats.torques
        robot.write(SC.arm.gravity(q) + 2.0)  # … and its torques are ignored …
        wait_for(lambda: sim.stats.dropped >= 1)
        assert sim.stats.torques == taken
        robot.disable()
        robot.enable(hold=SC.arm.gravity(q))  # … until enabled again
        robot.write(SC.arm.gravity(q))
        wait_for(lambda: sim.stats.torques == taken + 1)
        assert sim.stats.holds in (1, 2)  # (2: the test's thread was away for hold_after since)
    finally:
        robot.close()
        sensor.close()


def test_mixed_up_modes_are_refused_with_a_reason(realtime: tuple[str, SimWorld, ZenohSim]) -> None:
    ep, _, sim = realtime
    # a lockstep step request to a real-time simulator
    with open_session(connect=ep) as z:
        replies: list[bytes] = []
        for _ in range(100):  # until the route to the queryable exists
            got = list(z.get(step_key("arm"), payload=Step(Op.STEP, 1, 0.5, np.zeros(3)).encode(), timeout=2.0))
            if got:
                replies = [r.ok.payload.to_bytes() for r in got if r.ok is not None]
                break
            time.sleep(0.05)
        with pytest.raises(BackendError, match="real time"):
            decode_state(replies[0])
    assert sim.stats.refused == 1
    # a real-time controller against a lockstep simulator: nothing is published
    z2, ep2 = listen_session()
    with z2:
        lockstep = ZenohSim(make_world(), z2)
        try:
            with pytest.raises(BackendError, match="real time"):
                registry.get("zenoh").open(realtime=True, connect=ep2, timeout=0.5)
            with pytest.raises(Exception, match="clock="):
                registry.get("zenoh").open(realtime=True, connect=ep2, clock=LockstepClock())
        finally:
            lockstep.close()


def test_a_real_time_run_at_1_khz_through_the_simulator_process_completes_with_its_statistics() -> None:
    proc, ep = sim_process("--realtime", "--rate", "1000")
    try:
        run = subprocess.run([sys.executable, "-m", "nldamp.cli", "run", "--backend", "zenoh", "--connect", ep,
                              "--ideal", "--duration", "0.3", "--json"], capture_output=True, text=True,
                             cwd=REPO, timeout=120)
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert run.returncode in (0, 1), run.stderr  # 1: the run ended in a safe stop, reported
    report = json.loads(run.stdout)
    assert report["cycles"] == 300
    for key in ("period_error_us", "compute_us"):
        assert set(report[key]) >= {"p50", "p99", "max"}
    assert proc.returncode == 0, err
    sim = json.loads(out.splitlines()[-1])
    assert sim["published"] >= 300 and sim["refused"] == 0 and sim["holds"] == 0
    assert set(sim["response_us"]) == {"p50", "p99", "max"}
    if report["faults"]:
        # this machine's round trip is most of a 1 ms period (docs/benchmarks.md): a stop may follow commands that
        # missed their ticks, never a run that kept to them
        assert sim["missed"] > 0, report["faults"]
    else:
        assert sim["torques"] >= 250  # the commands of (nearly) every cycle reached the simulator, taken
        assert report["metrics"]["contact_time_s"] is not None


def test_the_real_time_simulator_dying_stops_the_arm_within_a_few_periods() -> None:
    # 500 Hz: a period's margin for this machine's Zenoh round trip (at 1 kHz commands can miss ticks)
    proc, ep = sim_process("--realtime", "--rate", "500")
    try:
        robot, sensor = _open(ep, max_age=3.5 / 500)
        sc = Scenario(duration=1.0)
        session = backend_session(sc, PRESETS["nonlinear_damping"], robot, sensor, robot.clock, 500.0, ideal=True)
        killed: list[int] = []

        def kill() -> bool:  # in the free approach (contact at ≈ 0.094 s, cycle 47): no impact to trip a limit first
            if session.loop.report.cycles == 25 and not killed:
                proc.kill()  # and the loop runs on while the process dies (waiting here would hide the race)
                killed.append(session.loop.report.cycles)
            return False

        try:
            session.loop.run(sc.f_ref, duration=0.3, should_stop=kill)
        finally:
            session.close()
        assert killed, "the run ended before the simulator was killed"
        fault = next(f for f in session.loop.report.faults if f.cycle >= killed[0])
        # the states stop at the kill, the token goes when the dead process's sockets close (milliseconds later):
        # the stale read waits for that verdict (GRACE), so a dead simulator is PEER_LOST, never JOINT_STALE
        assert fault.code is FaultCode.PEER_LOST, fault
        assert fault.cycle - killed[0] <= 5  # within a few periods
        assert session.loop.state is LoopState.STOPPED
    finally:
        proc.kill()
        proc.wait(timeout=10)



def test_a_silent_real_time_simulator_is_a_stale_state_not_a_lost_peer() -> None:
    proc, ep = sim_process("--realtime", "--rate", "500")
    try:
        robot, sensor = _open(ep, max_age=3.5 / 500)
        clock = robot.clock
        try:
            robot.read()
            proc.send_signal(signal.SIGSTOP)  # hung, not dead: its sockets stay open, and so does its liveliness token
            # the stale read gives the token its grace, the token stays: StaleData (the loop's JOINT_STALE), never
            # PeerLost, saying why
            with pytest.raises(StaleData, match=r"old .*no state on nldamp/v1/arm/sim/state since .*liveliness token "
                                                r"is still there"):
                for _ in range(100):
                    clock.sleep_until(clock.now() + 2e-3)
                    robot.read()
        finally:
            proc.send_signal(signal.SIGCONT)
            robot.close()
            sensor.close()
    finally:
        proc.kill()
        proc.wait(timeout=10)
