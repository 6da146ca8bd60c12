"""One arm, one simulator, one controller — and nothing from outside that the simulator takes unchecked
(nldamp.sim.zenoh_sim, the zenoh backend), on real Zenoh sessions over loopback: a robot id already alive, two
simulators answering, a second controller, a lease that runs out, foreign and jumped torque commands, refused
requests that change nothing, unbounded inputs, a plant that would diverge, a request the simulator fails on, the
test endpoints themselves."""

from __future__ import annotations

import errno
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest
import zenoh

from nldamp.clock import DeviceClock, LockstepClock
from nldamp.errors import BackendError, ConfigError
from nldamp.hal import registry
from nldamp.hal.zenoh.backend import ZenohForceSensor, ZenohRobot
from nldamp.hal.zenoh.session import open_session
from nldamp.hal.zenoh.wire import Op, Step, alive_key, decode_state, step_key, torque_key
from nldamp.model.planar import PlanarArm
from nldamp.sim.scenario import Scenario
from nldamp.sim.world import SimWorld
from nldamp.sim.zenoh_sim import ZenohSim
from tests.integration._zenoh import (
    REPO,
    Server,
    client,
    listen_session,
    listening_ports,
    make_world,
    router,
    serve,
    wait_for,
    zenoh_config,
)

SC = Scenario()
NONE = np.full(3, np.nan)  #: "no torque"
OTHER = 0x5EED  #: another controller's lease id


@pytest.fixture
def server() -> Iterator[Server]:
    s = serve()
    yield s
    s.close()


def _ask(z: zenoh.Session, step: Step, robot: str = "arm") -> bytes:
    """One request from a bare session, once the queryable's route has reached it (no route: no reply at once, and
    the request never reached the simulator): the reply's payload."""
    for _ in range(100):
        replies = list(z.get(step_key(robot), payload=step.encode(), timeout=2.0))
        if replies:
            assert replies[0].ok is not None, replies[0].err.payload.to_bytes()  # type: ignore[union-attr]
            return replies[0].ok.payload.to_bytes()
        time.sleep(0.05)
    raise AssertionError(f"no reply to {step}")


def _lockstep(ep: str | None = None, clock: LockstepClock | None = None,
              **kw: object) -> tuple[ZenohRobot, ZenohForceSensor]:
    robot, sensor = registry.get("zenoh").open(clock=clock or LockstepClock(), connect=ep, **kw)
    assert isinstance(robot, ZenohRobot) and isinstance(sensor, ZenohForceSensor)
    return robot, sensor


def _close(*devices: object) -> None:
    """Close every one of ``devices``, the first failure raised after (one left open keeps its Zenoh session, and
    the test process from exiting)."""
    failed: list[Exception] = []
    for d in devices:
        try:
            d.close()  # type: ignore[attr-defined]
        except Exception as exc:
            failed.append(exc)
    if failed:
        raise failed[0]


def _refused(match: str, open_devices: Callable[[], tuple[object, object]]) -> None:
    """``open_devices()`` raises BackendError matching ``match`` (if it opens instead, what it opened is closed: a
    Zenoh session left open keeps the test process from exiting)."""
    with pytest.raises(BackendError, match=match):
        _close(*open_devices())


# ============================================================================================
# one robot id, one simulator


def test_a_simulator_refuses_a_robot_id_that_is_already_alive_and_says_so(tmp_path: Path) -> None:
    hub, ep = router()  # two `nldamp sim` behind a router, as the hostile user ran them
    first, second = client(ep), client(ep)
    sim = ZenohSim(make_world(), first)
    try:
        # "already alive" is what the second session can see: the first token has to cross the router before a
        # simulator on `second` can refuse it (CI once asked in the moment between, and got no reply)
        wait_for(lambda: any(r.ok is not None for r in second.liveliness().get(alive_key("arm"), timeout=1.0)))
        world = make_world()
        with pytest.raises(ConfigError, match="robot 'arm' is already served by a simulator"):
            ZenohSim(world, second)
        other = ZenohSim(world, second, robot="arm2")  # another id on the same router: served
        other.close()
        # and the command says so, exit status 2, before it serves anything
        cfg = tmp_path / "client.json5"
        cfg.write_text(json.dumps({"mode": "client", "connect": {"endpoints": [ep]},
                                   "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}}}))
        run = subprocess.run([sys.executable, "-m", "nldamp.cli", "sim", "--ideal", "--zenoh-config", str(cfg)],
                             capture_output=True, text=True, cwd=REPO, timeout=120)
        assert run.returncode == 2 and "already served by a simulator" in run.stderr, run.stderr
        assert "ready" not in run.stdout
        assert sim.stats.requests == 0
    finally:
        sim.close()
        for z in (first, second, hub):
            z.close()  # type: ignore[no-untyped-call]


def test_a_controller_refuses_to_start_when_two_simulators_answer_for_its_robot() -> None:
    # two simulators that cannot see each other (each started alone), and a controller that reaches both
    servers = [serve(), serve()]
    z = zenoh.open(zenoh_config("peer", connect=[s.endpoint for s in servers]))
    try:
        probe = Step(Op.PROBE, 1, 0.0, NONE).encode()
        wait_for(lambda: len(list(z.get(step_key("arm"), payload=probe, target=zenoh.QueryTarget.ALL,
                                        consolidation=zenoh.ConsolidationMode.NONE, timeout=1.0))) == 2)
        _refused("2 simulators answer for robot 'arm'", lambda: registry.get("zenoh").open(clock=LockstepClock(),
                                                                                         session=z))
        for s in servers:  # neither arm was stepped nor released
            assert s.world.plant.steps == 0 and s.world.braked
    finally:
        z.close()  # type: ignore[no-untyped-call]
        for s in servers:
            s.close()


# ============================================================================================
# one controller: the lease


def test_a_controller_refuses_an_arm_another_controller_holds_and_cannot_touch_it(server: Server) -> None:
    robot, sensor = _lockstep(server.endpoint)
    world = server.world
    try:
        robot.enable(hold=SC.arm.gravity(robot.read().q))
        _refused("held by another controller", lambda: _lockstep(server.endpoint))
        z = open_session(connect=server.endpoint)
        try:
            t, q = world.t, world.plant.q.copy()
            for step in (Step(Op.STEP, 1, 1.0, np.zeros(3), OTHER), Step(Op.STEP, 2, 1.0, NONE, OTHER),
                         Step(Op.ENABLE, 3, 1.0, np.zeros(3), OTHER), Step(Op.DISABLE, 4, 1.0, NONE, OTHER),
                         Step(Op.TARE, 5, 1.0, NONE, OTHER)):
                assert b"held by another controller" in _ask(z, step), step.op
            assert world.t == t and np.array_equal(world.plant.q, q) and not world.braked
            assert decode_state(_ask(z, Step(Op.PROBE, 6, 0.0, NONE, OTHER))).leased  # seen, changes nothing
        finally:
            z.close()  # type: ignore[no-untyped-call]
        robot.read()  # the holder drives on
        robot.disable()  # gives the lease back: another controller may start
        _close(*_lockstep(server.endpoint))
    finally:
        _close(robot, sensor)


def test_a_lease_ends_when_its_holder_goes_silent_and_its_commands_are_then_refused() -> None:
    lease_clock = LockstepClock()  # the simulator's wall, moved by the test
    s = serve(clock=lease_clock)
    a, a_sensor = _lockstep(s.endpoint)
    try:
        a.enable(hold=SC.arm.gravity(a.read().q))
        a.write(SC.arm.gravity(a.read().q))
        a.clock.sleep_until(a.clock.now() + 1e-3)
        a.read()
        lease_clock.sleep_until(lease_clock.now() + s.sim.lease + 0.5)  # silent for longer than the lease
        b, b_sensor = _lockstep(s.endpoint, clock=LockstepClock(a.clock.now()))  # the arm is free again …
        assert s.world.braked and s.sim.stats.expired == 1  # … braked when the lease ended
        b.enable(hold=SC.arm.gravity(b.read().q))  # another controller takes it
        a.write(np.zeros(3))
        with pytest.raises(BackendError, match="held by another controller"):
            a.read()  # the first one's request, with its torque, is refused
        _close(b, b_sensor)
    finally:
        _close(a, a_sensor)
        s.close()


@pytest.fixture
def realtime() -> Iterator[tuple[str, SimWorld, ZenohSim]]:
    session, ep = listen_session()
    world = make_world()
    # clear of the test thread's stalls (a second controller opening takes a while on a loaded machine)
    sim = ZenohSim(world, session, rate=1000.0, hold_after=5.0, lease=10.0)
    yield ep, world, sim
    sim.close()
    session.close()  # type: ignore[no-untyped-call]


def _realtime(ep: str) -> tuple[ZenohRobot, ZenohForceSensor]:
    robot, sensor = registry.get("zenoh").open(realtime=True, connect=ep, max_age=1.0)
    assert isinstance(robot, ZenohRobot) and isinstance(sensor, ZenohForceSensor)
    return robot, sensor


def _drive(robot: ZenohRobot) -> None:
    """One period of gravity compensation."""
    assert isinstance(robot.clock, DeviceClock)
    robot.clock.sleep_until(robot.clock.now() + 1e-3)
    robot.write(SC.arm.gravity(robot.read().q))


def test_torques_from_anyone_but_the_lease_holder_are_dropped_and_counted(
        realtime: tuple[str, SimWorld, ZenohSim]) -> None:
    ep, world, sim = realtime
    robot, sensor = _realtime(ep)
    z = open_session(connect=ep)
    try:
        robot.enable(hold=SC.arm.gravity(robot.read().q))
        _refused("held by another controller", lambda: _realtime(ep))  # two controllers, one arm
        pub = z.declare_publisher(torque_key("arm"))
        link = robot.link
        for _ in range(2000):  # until the injector's route exists and five of its commands were dropped
            _drive(robot)
            assert link.latest is not None
            pub.put(Step(Op.STEP, link.seq + 1, link.latest.t, np.full(3, 3000.0), OTHER).encode())
            assert not np.any(world.torque == 3000.0)
            if sim.stats.foreign >= 5:
                break
        assert sim.stats.foreign >= 5 and sim.stats.jumped == 0
        taken = sim.stats.torques
        _drive(robot)
        wait_for(lambda: sim.stats.torques > taken)  # the holder's commands are taken all along (one may still fly)
    finally:
        z.close()  # type: ignore[no-untyped-call]
        _close(robot, sensor)


def test_a_torque_command_cannot_jump_the_sequence_ahead(realtime: tuple[str, SimWorld, ZenohSim]) -> None:
    ep, world, sim = realtime
    robot, sensor = _realtime(ep)
    z = open_session(connect=ep)
    try:
        robot.enable(hold=SC.arm.gravity(robot.read().q))
        pub = z.declare_publisher(torque_key("arm"))
        link = robot.link
        # the holder's own lease id (a sniffer's copy): one packet far ahead, one answering a state not yet published
        for _ in range(2000):
            _drive(robot)
            assert link.latest is not None
            pub.put(Step(Op.STEP, 2**32 - 1, link.latest.t, np.full(3, 3000.0), link.lease).encode())
            pub.put(Step(Op.STEP, link.seq + 1, link.latest.t + 1.0, np.full(3, 3000.0), link.lease).encode())
            if sim.stats.jumped >= 2:
                break
        assert sim.stats.jumped >= 2 and sim.stats.foreign == 0
        after = link.seq
        for _ in range(2000):  # the genuine commands after them are still taken and applied
            _drive(robot)
            assert link.latest is not None and link.latest.seq != 2**32 - 1
            if link.latest.seq > after:
                break
        assert link.latest is not None and link.latest.seq > after
        assert not np.any(world.torque == 3000.0)
    finally:
        z.close()  # type: ignore[no-untyped-call]
        _close(robot, sensor)


def test_a_torque_above_the_arms_bound_is_dropped_even_from_the_lease_holder(
        realtime: tuple[str, SimWorld, ZenohSim]) -> None:
    """The real-time simulator bounds what it applies (±tau_max, the paper's 10 kN m here): a command above it —
    with the holder's lease and the next sequence number, so nothing else would drop it — is counted and
    dropped, never applied; it takes no sequence number, so the holder's genuine command of that number is taken."""
    ep, world, sim = realtime
    robot, sensor = _realtime(ep)
    z = open_session(connect=ep)
    too_much = np.array([0.0, 1.5 * float(sim.tau_max[1]), 0.0])
    try:
        robot.enable(hold=SC.arm.gravity(robot.read().q))
        pub = z.declare_publisher(torque_key("arm"))
        link = robot.link
        for _ in range(2000):  # until the injector's route exists and five of its commands were dropped
            _drive(robot)
            assert link.latest is not None
            pub.put(Step(Op.STEP, link.seq + 1, link.latest.t, too_much, link.lease).encode())
            assert not np.any(np.abs(world.torque) > sim.tau_max)
            if sim.stats.dropped >= 5:
                break
        assert sim.stats.dropped >= 5 and sim.stats.foreign == 0 and sim.stats.jumped == 0
        taken = sim.stats.torques
        _drive(robot)
        wait_for(lambda: sim.stats.torques > taken)  # the holder's own commands are taken all along
        assert not np.any(np.abs(world.torque) > sim.tau_max)
    finally:
        z.close()  # type: ignore[no-untyped-call]
        _close(robot, sensor)


# ============================================================================================
# what a request may ask for


def test_a_refused_request_changes_nothing_and_the_next_valid_one_is_taken(server: Server) -> None:
    world, sim = server.world, server.sim
    z = open_session(connect=server.endpoint)
    try:
        _ask(z, Step(Op.PROBE, 1, 0.0, NONE))
        q, qd = world.plant.q.copy(), world.plant.qd.copy()
        bad = [("a torque for every joint, or none", Step(Op.STEP, 2, 0.5, np.array([1.0, np.nan, 2.0]), 9)),
               ("a finite holding torque", Step(Op.ENABLE, 3, 0.5, np.array([0.0, np.nan, 0.0]), 9)),
               ("beyond this arm's", Step(Op.STEP, 4, 0.5, np.array([1e308, 0.0, 0.0]), 9)),
               ("beyond this arm's", Step(Op.ENABLE, 5, 0.5, np.array([0.0, -1e308, 0.0]), 9)),
               ("at most 1 s", Step(Op.STEP, 6, 1e6, NONE, 9)),
               ("at most 1 s", Step(Op.ENABLE, 7, 1e6, np.zeros(3), 9)),
               ("without the lease", Step(Op.STEP, 8, 0.5, np.zeros(3), 9))]
        for reason, step in bad:
            reply = _ask(z, step)
            assert reply.startswith(b"error: ") and reason in reply.decode(), (reason, reply)
            assert world.t == 0.0 and world.braked and sim.stats.refused == bad.index((reason, step)) + 1
            assert np.array_equal(world.plant.q, q) and np.array_equal(world.plant.qd, qd)
        # the simulator's time did not move: an earlier valid request is taken, and the arm is still free
        state = decode_state(_ask(z, Step(Op.STEP, 9, 0.01, NONE, 9)))
        assert state.t == pytest.approx(0.01) and not state.leased
        state = decode_state(_ask(z, Step(Op.ENABLE, 10, 0.02, SC.arm.gravity(q), 9)))
        assert state.leased and not world.braked
        assert np.all(np.isfinite(world.plant.q)) and np.all(np.isfinite(world.plant.qd))
    finally:
        z.close()  # type: ignore[no-untyped-call]


def test_a_plant_that_would_diverge_is_refused_and_stays_finite() -> None:
    feather = PlanarArm(masses=(0.01, 0.01, 0.01), lengths=(1.0, 0.8, 0.6))  # 10 kN m throws it within 0.5 s
    session, ep = listen_session()
    world = make_world(Scenario(arm=feather))
    sim = ZenohSim(world, session)
    z = open_session(connect=ep)
    try:
        _ask(z, Step(Op.ENABLE, 1, 0.0, np.zeros(3), 9))
        push = np.array([1e4, -1e4, 1e4])  # within the bound
        replies = [_ask(z, Step(Op.STEP, 2 + k, 0.05 * (k + 1), push, 9)) for k in range(20)]
        refused = [r for r in replies if r.startswith(b"error: ")]
        assert refused and b"the plant diverged" in refused[0]
        assert np.all(np.isfinite(world.plant.q)) and np.all(np.isfinite(world.plant.qd))
        first = replies.index(refused[0])
        assert world.t == pytest.approx(0.05 * first)  # where the last step taken left it
        state = decode_state(_ask(z, Step(Op.DISABLE, 30, 0.05 * first, NONE, 9)))  # the brakes always work
        assert world.braked and np.all(np.isfinite(state.q))
    finally:
        z.close()  # type: ignore[no-untyped-call]
        sim.close()
        session.close()  # type: ignore[no-untyped-call]


def test_a_request_the_simulator_fails_on_gets_an_error_reply_with_the_reason(server: Server) -> None:
    z = open_session(connect=server.endpoint)
    try:
        _ask(z, Step(Op.PROBE, 1, 0.0, NONE))
        server.world.inject.add("fail")  # a bug in the simulator's world
        reply = _ask(z, Step(Op.STEP, 2, 0.01, NONE))
        assert reply.startswith(b"error: the simulator failed on this request (RuntimeError: injected fault")
        assert b"Traceback" not in reply
        server.world.inject.clear()
        assert decode_state(_ask(z, Step(Op.STEP, 3, 0.01, NONE))).t == pytest.approx(0.01)  # and serves on
    finally:
        z.close()  # type: ignore[no-untyped-call]


# ============================================================================================
# the test endpoints


def test_a_test_endpoint_is_held_by_its_listener_from_the_moment_it_is_named() -> None:
    z, ep = listen_session()
    try:
        port = int(ep.rsplit(":", 1)[1])
        with socket.socket() as s, pytest.raises(OSError) as exc:
            s.bind(("127.0.0.1", port))  # nobody else can take it: it is bound
        assert exc.value.errno == errno.EADDRINUSE
        assert port in listening_ports(os.getpid())
        with open_session(connect=ep) as other:  # and it is the session's
            wait_for(lambda: len(z.info.peers_zid()) == 1)
            assert other.info.peers_zid() == [z.info.zid()]
    finally:
        z.close()  # type: ignore[no-untyped-call]
