"""The simulator over Zenoh (nldamp.sim.zenoh_sim, `nldamp sim`) and the zenoh backend, on real Zenoh
sessions with a loopback-only config (docs/zenoh.md): the wire, the paper scenario through a separate
simulator process equal to the in-process run, the simulator dying, malformed requests. The Robot / ForceSensor
contract: tests/contract/test_zenoh_backend.py."""

from __future__ import annotations

import json
import signal
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from nldamp.app.build import backend_session, paper_loop
from nldamp.app.session import MeasuredTrace, Session
from nldamp.clock import LockstepClock
from nldamp.control import PRESETS
from nldamp.errors import BackendError, ConfigError, StaleData
from nldamp.hal import registry
from nldamp.hal.zenoh.backend import ZenohForceSensor, ZenohRobot
from nldamp.hal.zenoh.session import loopback_config, open_session
from nldamp.hal.zenoh.wire import (
    MAGIC_STEP,
    Op,
    State,
    Step,
    ZenohError,
    alive_key,
    decode_state,
    decode_step,
    step_key,
)
from nldamp.runtime.record import LoopState
from nldamp.runtime.safety import FaultCode
from nldamp.sim.scenario import Scenario
from tests.integration._zenoh import Server, listen_session, make_world, serve, sim_process

LAW = PRESETS["nonlinear_damping"]


@pytest.fixture
def server() -> Iterator[Server]:
    s = serve()
    yield s
    s.close()


def _open(ep: str, clock: LockstepClock, **kw: object) -> tuple[ZenohRobot, ZenohForceSensor]:
    robot, sensor = registry.get("zenoh").open(clock=clock, connect=ep, **kw)
    assert isinstance(robot, ZenohRobot) and isinstance(sensor, ZenohForceSensor)
    return robot, sensor


# ============================================================================================
# the wire


def test_step_and_state_round_trip_and_bad_payloads_are_refused() -> None:
    step = Step(Op.STEP, 7, 0.125, np.array([1.0, np.nan, -3.0]))
    back = decode_step(step.encode())
    assert back.op is Op.STEP and back.seq == 7 and back.t == 0.125
    assert np.array_equal(back.tau, step.tau, equal_nan=True)
    state = State(7, 42, 0.1, np.array([0.1, 0.2, 0.3]), np.array([1.0, 2.0, 3.0]), 9, np.arange(6.0))
    got = decode_state(state.encode())
    assert got.joint_seq == 42 and got.sensor_seq == 9 and np.array_equal(got.wrench, np.arange(6.0))  # type: ignore[arg-type]
    lost = decode_state(State(1, 1, 0.0, np.zeros(3), np.zeros(3), 0, None).encode())
    assert lost.wrench is None
    raw = step.encode()
    for bad, message in ((raw[:10], "shorter than"), (bytes([0x00]) + raw[1:], "magic byte"),
                         (raw[:1] + bytes([9]) + raw[2:], "wire version 9"), (raw + b"\0", "bytes for 3 joints"),
                         (raw[:2] + bytes([7]) + raw[3:], "unknown op 7")):
        with pytest.raises(ZenohError, match=message):
            decode_step(bad)
    with pytest.raises(ZenohError, match="refused the request: no"):
        decode_state(b"error: no")
    assert raw[0] == MAGIC_STEP


def test_sessions_stay_on_loopback_unless_a_config_file_says_otherwise(tmp_path: Path) -> None:
    cfg = loopback_config(listen="tcp/127.0.0.1:7447")
    assert cfg["scouting"]["multicast"]["enabled"] is False and cfg["listen"]["endpoints"] == ["tcp/127.0.0.1:7447"]
    with pytest.raises(ConfigError, match="not a loopback endpoint"):
        loopback_config(connect="tcp/10.0.0.7:7447")
    with pytest.raises(ConfigError, match="does not exist"):
        open_session(config_file=str(tmp_path / "none.json5"))
    with pytest.raises(ConfigError, match="one key segment"):
        step_key("a/b")


def test_a_malformed_request_is_refused_and_changes_nothing(server: Server) -> None:
    session = open_session(connect=server.endpoint)
    try:
        alive = session.liveliness().get("nldamp/v1/arm/sim/alive", timeout=5.0)
        assert list(alive), "the simulator is not seen"
        q0 = server.world.plant.q.copy()
        for payload in (b"garbage", Step(Op.STEP, 1, 1.0, np.array([1.0, 2.0])).encode(),
                        Step(Op.STEP, 2, 1.0, np.array([1.0, np.nan, 2.0])).encode()):
            for _ in range(50):  # the queryable's route may reach this session after its token
                replies = list(session.get(step_key("arm"), payload=payload, timeout=0.5))
                if replies and replies[0].ok is not None:
                    break
                time.sleep(0.1)
            assert replies and replies[0].ok is not None, replies
            assert replies[0].ok.payload.to_bytes().startswith(b"error: ")
        # a request sent while the route is still forming may be served twice: ≥ 3
        assert server.sim.stats.refused >= 3 and np.array_equal(server.world.plant.q, q0)
        assert server.world.plant.steps == 0
    finally:
        session.close()  # type: ignore[no-untyped-call]


# ============================================================================================
# the paper scenario through the simulator


def test_lockstep_through_zenoh_is_the_in_process_run(server: Server) -> None:
    sc = Scenario(duration=0.4)
    clock = LockstepClock()
    robot, sensor = _open(server.endpoint, clock, max_age=3.5e-3)
    session = Session(sc, paper_loop(sc, LAW, robot, sensor, clock, 1000.0, ideal=True), clock, world=server.world)
    got = session.run()
    session.close()
    t_z, _, w_z = server.world.trace()
    ref_world = make_world(sc)
    clock2 = LockstepClock()
    r2, s2 = registry.get("sim").open(world=ref_world, clock=clock2, max_age=3.5e-3)
    ref = Session(sc, paper_loop(sc, LAW, r2, s2, clock2, 1000.0, ideal=True), clock2, world=ref_world)
    expected = ref.run()
    t_r, _, w_r = ref_world.trace()
    # float64 on the wire: bit for bit, but for the last period, which Session.run steps the server's world
    # through under the torque before the last one (the last write goes with a request that never comes):
    # ≈ 1e-7 of the force there, and in the final metrics sampled in it
    steps = round(1e-3 / sc.plant_dt)
    assert np.array_equal(t_z, t_r) and np.array_equal(w_z[:-steps], w_r[:-steps])
    assert np.allclose(w_z[-steps:], w_r[-steps:], rtol=1e-5, atol=1e-9)
    assert got.to_dict() == pytest.approx(expected.to_dict(), rel=1e-5)


def test_the_scenario_through_a_separate_simulator_process_matches_in_process() -> None:
    proc, ep = sim_process()
    try:
        sc = Scenario(duration=0.4)
        clock = LockstepClock()
        robot, sensor = _open(ep, clock, max_age=3.5e-3)
        session = backend_session(sc, LAW, robot, sensor, clock, 1000.0, ideal=True)
        got = session.run()
        session.close()
        assert not session.loop.report.faults
    finally:
        proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert json.loads(out.splitlines()[-1])["refused"] == 0
    world = make_world(sc)
    clock2 = LockstepClock()
    r2, s2 = registry.get("sim").open(world=world, clock=clock2, max_age=3.5e-3)
    trace = MeasuredTrace()
    ref = Session(sc, paper_loop(sc, LAW, r2, s2, clock2, 1000.0, ideal=True, observer=trace), clock2, trace=trace)
    expected = ref.run()
    assert session.trace is not None
    # float64 on the wire and the same kernels in both processes: bit for bit
    assert np.array_equal(np.array(session.trace.t), np.array(trace.t))
    assert np.array_equal(np.array(session.trace.w), np.array(trace.w))
    assert got.to_dict() == expected.to_dict()


def test_the_simulator_dying_stops_the_arm_within_a_few_periods() -> None:
    proc, ep = sim_process()
    try:
        sc = Scenario(duration=1.0)
        clock = LockstepClock()
        robot, sensor = _open(ep, clock, max_age=3.5e-3, timeout=0.5)
        session = backend_session(sc, LAW, robot, sensor, clock, 1000.0, ideal=True)
        killed: list[int] = []

        def kill_at_contact() -> bool:
            if session.loop.report.cycles == 150 and not killed:
                proc.kill()  # and the next request goes out while the process dies (a wait here would hide it)
                killed.append(session.loop.report.cycles)
            return False

        session.loop.run(sc.f_ref, duration=0.3, should_stop=kill_at_contact)
        fault = session.loop.report.faults[0]
        # a request without a reply waits for the token's verdict (it goes with the dead process's connection):
        # lockstep time stands still meanwhile, so liveliness is the first to know, always
        assert fault.code is FaultCode.PEER_LOST, fault
        assert "liveliness token was withdrawn" in fault.message
        assert fault.cycle - killed[0] <= 5  # within a few periods
        assert session.loop.state is LoopState.STOPPED
        t0 = time.perf_counter()
        session.close()  # with the peer gone: no error, no hang
        assert time.perf_counter() - t0 < 5.0
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_a_hung_simulator_is_told_from_one_that_answers_with_an_error() -> None:
    proc, ep = sim_process()
    try:
        clock = LockstepClock()
        robot, sensor = _open(ep, clock, max_age=3.5e-3, timeout=0.3)
        try:
            robot.read()
            proc.send_signal(signal.SIGSTOP)  # hung: its sockets stay open, and so does its liveliness token
            clock.sleep_until(clock.now() + 0.01)
            # Zenoh answers the request itself, with an error reply "Timeout": a silence, said as one
            with pytest.raises(StaleData, match=r"old .*no reply within 0.3 s \(Zenoh's Timeout\).*token is still"):
                robot.read()
        finally:
            proc.send_signal(signal.SIGCONT)
            robot.close()
            sensor.close()
    finally:
        proc.kill()
        proc.wait(timeout=10)
    # a queryable that answers with an error reply of its own: its words, before anything moves
    z, ep = listen_session()
    try:
        queryable = z.declare_queryable(step_key("arm"), lambda q: q.reply_err(b"overloaded, try later"))
        token = z.liveliness().declare_token(alive_key("arm"))
        with pytest.raises(BackendError, match="the simulator of robot 'arm' replied with an error: overloaded"):
            robot, sensor = _open(ep, LockstepClock())
            robot.close()  # (only if it did not refuse)
            sensor.close()
        token.undeclare()  # type: ignore[no-untyped-call]
        queryable.undeclare()  # type: ignore[no-untyped-call]
    finally:
        z.close()  # type: ignore[no-untyped-call]
