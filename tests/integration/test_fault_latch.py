"""Every fault kind the loop latches (docs/architecture.md, the fault table), one by one on the in-process
backend: the fault stays latched — while the stop runs and after it, with its cause gone too — until the
explicit reset; a reset while the stop still runs is refused and changes nothing; once the stop has
finished, the reset resumes force control. A peer lost no reset clears: the run ends. The CAN backend's own
latch: tests/integration/test_can_backend.py (``test_a_drive_fault_is_latched_until_an_explicit_reset``,
``…refuses_the_reset``)."""

from __future__ import annotations

import logging
from collections.abc import Callable
from dataclasses import dataclass, replace

import numpy as np
import pytest

from nldamp.app.build import paper_limits
from nldamp.app.session import Session
from nldamp.clock import LockstepClock
from nldamp.errors import BackendError, PeerLost
from nldamp.runtime.record import LoopState
from nldamp.runtime.safety import FaultCode, SafetyLimits
from tests.integration.test_faults import T, _session, _world

START = 0.3  #: the cause is applied from here on (pressing, settled) [s of loop time]


class _Lagging(LockstepClock):
    """Every cycle takes 1.2 periods while ``lag`` is on: deadlines are missed in a row."""

    lag = False

    def sleep_until(self, deadline: float) -> None:
        super().sleep_until(deadline + (1.2 * T if self.lag else 0.0))


@dataclass
class Cause:
    """A way to raise one fault kind, and to take its cause away again."""

    apply: Callable[[Session], None]
    remove: Callable[[Session], None]
    stops_at_once: bool = False  #: the drives are disabled at once (no stopping phase)
    start: float = START  #: applied from this loop time on [s]


def _inject(kind: str) -> Cause:
    return Cause(lambda s: _world(s).inject.add(kind), lambda s: _world(s).inject.discard(kind),
                 stops_at_once=kind == "freeze")


def _limits(start: float = START, **changed: object) -> Cause:
    def apply(s: Session) -> None:
        base = paper_limits(3)
        kw = {"q_min": base.q_min, "q_max": base.q_max, "qd_max": base.qd_max, "tau_max": base.tau_max,
              "max_force": base.max_force, "max_moment": base.max_moment, "stop_damping": base.stop_damping,
              "overshoot_margin": 0.0, **changed}  # these trip the limits on purpose
        s.loop.limits = SafetyLimits.make(3, **kw)  # type: ignore[arg-type]

    def remove(s: Session) -> None:
        s.loop.limits = paper_limits(3)

    return Cause(apply, remove, start=start)


def _world_call(name: str, broken: Callable[[tuple[object, ...]], tuple[object, ...]]) -> Cause:
    """The world's ``name`` (joint_state) returns what ``broken`` makes of its answer while applied."""
    on = [False]

    def apply(s: Session) -> None:
        world = _world(s)
        good = getattr(world, name)
        if not hasattr(world, "_good_" + name):
            setattr(world, "_good_" + name, good)
            setattr(world, name, lambda: broken(good()) if on[0] else good())
        on[0] = True

    def remove(s: Session) -> None:
        on[0] = False

    return Cause(apply, remove, stops_at_once=True)


def _nan_q(state: tuple[object, ...]) -> tuple[object, ...]:
    q = np.array(state[0], dtype=float)
    q[1] = np.nan
    return (q, *state[1:])


def _peer_gone(state: tuple[object, ...]) -> tuple[object, ...]:
    raise PeerLost("the simulator process has gone (no answer to a step)")


def _overrun() -> Cause:
    def clock(s: Session) -> _Lagging:
        c = s.loop.clock
        if not isinstance(c, _Lagging):
            c = _Lagging()
            c.sleep_until(s.loop.clock.now())
            for part in (s.loop, s.loop.robot, s.loop.sensor):
                part.clock = c  # type: ignore[union-attr]
        return c

    def apply(s: Session) -> None:
        clock(s).lag = True

    def remove(s: Session) -> None:
        clock(s).lag = False

    return Cause(apply, remove)


def _commanded() -> Cause:
    def apply(s: Session) -> None:
        if s.loop.state is LoopState.RUNNING:
            s.loop.safe_stop(FaultCode.COMMAND, "disable commanded")

    return Cause(apply, lambda s: None)


CAUSES: dict[FaultCode | tuple[FaultCode, str], Cause] = {
    FaultCode.FT_MISSING: _inject("drop"),
    FaultCode.FT_INVALID: _inject("nan"),
    FaultCode.FT_REJECTED: _inject("spike"),
    FaultCode.JOINT_STALE: _inject("freeze"),
    FaultCode.JOINT_RANGE: _limits(q_max=[np.pi, 0.9, np.pi]),
    FaultCode.VELOCITY_LIMIT: _limits(qd_max=0.001),
    FaultCode.TORQUE_LIMIT: _limits(tau_max=200.0),  # below the ≈ 280 N m joint 1 needs while pressing
    # above F_r (a run with F_r above it is refused), below the impact's peak
    (FaultCode.FORCE_LIMIT, "force"): _limits(start=0.0, max_force=30.0),
    (FaultCode.FORCE_LIMIT, "moment"): _limits(max_moment=0.5),
    FaultCode.OVERRUN_STREAK: _overrun(),
    (FaultCode.BACKEND, "nan-joint-state"): _world_call("joint_state", _nan_q),
    FaultCode.COMMAND: _commanded(),
}


def _code(key: FaultCode | tuple[FaultCode, str]) -> FaultCode:
    return key[0] if isinstance(key, tuple) else key


def _run_until(session: Session, seconds: float, done: Callable[[], bool] = lambda: False,
               at: Callable[[float], None] | None = None) -> None:
    """Run the loop for at most ``seconds``, until ``done()``; ``at(t)`` between cycles (t: loop time)."""
    loop = session.loop

    def tick() -> bool:
        if at is not None and loop.report.cycles:
            at(session.clock.now() - loop.t_active)
        return done()

    loop.run(session.scenario.f_ref, duration=seconds, should_stop=tick)


def _controlling(session: Session) -> bool:
    """The last cycles ran the force controller (ρ and F_r recorded), not a hold or a stop."""
    last = session.loop._history()[-20:]
    return bool(np.all(np.isfinite(last["rho"])) and np.all(last["state"] == "running"))


@pytest.mark.parametrize("key", CAUSES, ids=lambda k: "-".join(map(str, k)) if isinstance(k, tuple) else str(k))
def test_each_fault_stays_latched_until_a_reset_after_its_stop(key: FaultCode | tuple[FaultCode, str]) -> None:
    cause, code = CAUSES[key], _code(key)
    session = _session(duration=3.0)
    loop = session.loop

    def apply(t: float) -> None:
        if t >= cause.start:
            cause.apply(session)

    _run_until(session, 1.0, lambda: loop.state is not LoopState.RUNNING, apply)
    assert [f.code for f in loop.report.faults] == [code], [f.message for f in loop.report.faults]
    fault = loop.report.faults[0]
    assert fault.t - loop.t_active >= cause.start
    if cause.stops_at_once:
        assert loop.state is LoopState.STOPPED and not loop.robot.enabled
    else:
        assert loop.state is LoopState.STOPPING and loop.robot.enabled
        with pytest.raises(BackendError, match="still braking the arm"):
            loop.reset()  # refused while the arm is being stopped: changes nothing
        assert loop.state is LoopState.STOPPING and loop.robot.enabled and loop.report.faults == [fault]
        _run_until(session, 1.5, lambda: loop.state is LoopState.STOPPED)
        assert loop.state is LoopState.STOPPED and not loop.robot.enabled
    cause.remove(session)
    _run_until(session, 0.1)  # the cause is gone, the fault is not: nothing clears it by itself
    assert loop.state is LoopState.STOPPED and not loop.robot.enabled and loop.report.faults == [fault]
    assert loop.fault is fault
    loop.reset()  # the explicit reset, from a finished stop
    assert loop.state is LoopState.RUNNING and loop.robot.enabled and loop.fault is None
    _run_until(session, 0.2)
    assert loop.report.faults == [fault] and loop.state is LoopState.RUNNING and _controlling(session)


def test_an_exception_inside_the_loop_is_latched_until_the_reset() -> None:
    session = _session(duration=3.0)
    loop = session.loop
    loop.config = replace(loop.config, compiled_cycle=False)  # the bug is in the law's step
    step = loop.controller.step
    broken = [True]
    calls = [0]

    def failing(*args: object, **kw: object) -> object:
        calls[0] += 1
        if broken[0] and calls[0] == round(START / T):
            raise RuntimeError("a bug in a control law")
        return step(*args, **kw)  # type: ignore[arg-type]

    loop.controller.step = failing  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="a bug"):
        _run_until(session, 1.0)
    fault = loop.report.faults[-1]
    assert fault.code is FaultCode.INTERNAL and loop.state is LoopState.STOPPED and not loop.robot.enabled
    broken[0] = False
    _run_until(session, 0.1)
    assert loop.state is LoopState.STOPPED and not loop.robot.enabled and loop.report.faults == [fault]
    loop.reset()
    _run_until(session, 0.2)
    assert loop.report.faults == [fault] and loop.state is LoopState.RUNNING and _controlling(session)


def test_a_peer_lost_is_latched_for_good_the_reset_refused_and_the_run_ends() -> None:
    session = _session(duration=3.0)
    loop = session.loop
    cause = _world_call("joint_state", _peer_gone)
    _run_until(session, 2.0, at=lambda t: cause.apply(session) if t >= START else None)
    assert [f.code for f in loop.report.faults] == [FaultCode.PEER_LOST]
    assert loop.state is LoopState.STOPPED and not loop.robot.enabled
    assert loop.report.cycles == round(START / T) + 2  # the run ended with the fault's cycle: nothing left to run
    cause.remove(session)  # the peer back: still no reset
    with pytest.raises(BackendError, match="no reset"):
        loop.reset()
    assert loop.state is LoopState.STOPPED and not loop.robot.enabled


def test_a_reset_without_a_fault_changes_nothing() -> None:
    session = _session(duration=3.0)
    _run_until(session, 0.2)
    rows_before = session.loop.report.cycles
    session.loop.reset()
    assert session.loop.state is LoopState.RUNNING and session.loop.report.faults == []
    assert session.loop.report.cycles == rows_before


def test_a_reset_command_during_the_stop_is_refused_and_the_loop_runs_on(caplog: pytest.LogCaptureFixture) -> None:
    """A ``reset`` as one over Zenoh arrives (ControlLoop.submit): refused in the loop's thread, logged; the stop
    goes on."""
    session = _session(duration=3.0)
    loop = session.loop
    cause = CAUSES[FaultCode.FT_INVALID]
    _run_until(session, 1.0, lambda: loop.state is not LoopState.RUNNING,
               lambda t: cause.apply(session) if t >= START else None)
    assert loop.state is LoopState.STOPPING
    loop.submit(loop.reset)
    with caplog.at_level(logging.ERROR, logger="nldamp.runtime.loop"):
        _run_until(session, 1.5, lambda: loop.state is LoopState.STOPPED)
    assert loop.state is LoopState.STOPPED and [f.code for f in loop.report.faults] == [FaultCode.FT_INVALID]
    assert any("still braking the arm" in r.getMessage() for r in caplog.records), caplog.text
