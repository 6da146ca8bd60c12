"""Every fault of docs/architecture.md's fault table that concerns sensors, joints, limits and overruns,
injected through the in-process backend, and the reaction: hold, never zero; safe stop without a jump; latched."""

from __future__ import annotations

import logging
import re
import socket
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from nldamp.app.build import paper_limits, sim_session
from nldamp.app.session import Session
from nldamp.clock import LockstepClock
from nldamp.control import PRESETS
from nldamp.control.controller import ControlOutput
from nldamp.errors import BackendError, ConfigError, StaleData
from nldamp.runtime.loop import LoopConfig
from nldamp.runtime.record import LoopState
from nldamp.runtime.safety import FaultCode, SafetyLimits
from nldamp.sim.scenario import Scenario
from nldamp.sim.world import SimWorld

T = 1e-3


def _session(duration: float = 1.5, ideal: bool = False, **limits: float) -> Session:
    session = sim_session(Scenario(duration=duration), PRESETS["nonlinear_damping"], 1000.0, lockstep=True,
                          ideal=ideal)
    if limits:
        base = paper_limits(3)
        kw = {"q_min": base.q_min, "q_max": base.q_max, "qd_max": base.qd_max, "tau_max": base.tau_max,
              "max_force": base.max_force, "max_moment": base.max_moment,
              "overshoot_margin": 0.0, **limits}  # these runs trip the limits on purpose
        session.loop.limits = SafetyLimits.make(3, **kw)
    return session


def _world(session: Session) -> SimWorld:
    """The in-process simulator of a :func:`sim_session` (always there)."""
    assert session.world is not None
    return session.world


def _run(session: Session, seconds: float, at: Callable[[float], None] | None = None) -> list[np.void]:
    """Run the loop, calling ``at(t)`` between cycles with t the time since the loop's first cycle
    (after the start-up tare) of the cycle just run — so a fault injected from t on reaches the
    cycle at t + T; return the recorded cycles."""
    rows: list[np.void] = []
    session.loop.observer = lambda r: rows.append(r.copy())

    def tick() -> bool:
        if at is not None and rows:
            at(session.clock.now() - session.loop.t_active)
        return False

    session.loop.run(session.scenario.f_ref, duration=seconds, should_stop=tick)
    return rows


def _inject(session: Session, kind: str, start: float, stop: float = np.inf) -> Callable[[float], None]:
    def at(t: float) -> None:
        if start <= t < stop:
            _world(session).inject.add(kind)
        else:
            _world(session).inject.discard(kind)

    return at


def _f_n(rows: list[np.void], session: Session) -> np.ndarray:
    return np.array([r["f_meas"][:2] @ session.scenario.normal for r in rows])


def _assert_safe_stop(session: Session, rows: list[np.void], code: FaultCode) -> None:
    """Latched fault of ``code``; torque blended from the last command, clipped, no jump; then disabled."""
    faults = session.loop.report.faults
    assert [f.code for f in faults] == [code], [f.message for f in faults]
    fault = faults[0]
    assert fault.history is not None and fault.history.shape[0] > 0
    assert fault.history["cycle"][-1] == fault.cycle - 1 or fault.history["cycle"][-1] == fault.cycle
    limits = session.loop.limits
    states = [str(r["state"]) for r in rows]
    first = states.index("stopping")
    tau = np.array([r["tau"] for r in rows])
    assert np.all(np.abs(tau[first:]) <= limits.tau_max + 1e-9)
    # no jump: every stopping command is the blend (1 − s) τ_last + s (G(q) − D q̇), clipped, with
    # s rising from 0 at the fault to 1 after stop_ramp — it starts at the last command written
    last = states.index("stopped") if "stopped" in states else len(states)
    arm = session.scenario.arm
    for r in rows[first:last]:
        s = min(1.0, (r["t"] - fault.t) / limits.stop_ramp)
        target = arm.gravity(r["q"]) - limits.stop_damping * r["qd"]
        expected = np.clip((1 - s) * tau[first - 1] + s * target, -limits.tau_max, limits.tau_max)
        np.testing.assert_allclose(r["tau"], expected, rtol=1e-9, atol=1e-9)
    assert states[-1] == "stopped" and not session.loop.robot.enabled
    assert session.loop.state is LoopState.STOPPED


@pytest.mark.parametrize(("kind", "code"), [("drop", FaultCode.FT_MISSING), ("nan", FaultCode.FT_INVALID)])
def test_missing_or_nan_force_is_held_never_zero_then_stops(kind: str, code: FaultCode) -> None:
    session = _session()
    rows = _run(session, 1.5, _inject(session, kind, 0.4))
    f_n = _f_n(rows, session)
    k = round(0.4 / T) + 1  # the first cycle without a good sample
    assert f_n[k - 1] == pytest.approx(20.0, abs=1.0)
    np.testing.assert_array_equal(f_n[k:k + 4], f_n[k - 1])  # held: the last good value, not 0
    fault_t = session.loop.report.faults[0].t - session.loop.t_active
    assert fault_t == pytest.approx((k + 3) * T)  # the 4th missing period
    _assert_safe_stop(session, rows, code)


def test_a_short_gap_in_force_samples_is_bridged_without_a_fault() -> None:
    session = _session()
    rows = _run(session, 0.6, _inject(session, "drop", 0.4, 0.4 + 2.5 * T))
    assert session.loop.report.faults == [] and session.loop.state is LoopState.RUNNING
    assert session.loop.report.ft_missing == 3
    assert np.all(np.abs(_f_n(rows, session)[380:] - 20.0) < 1.0)


def test_a_single_spike_is_rejected_by_the_filter_and_not_felt() -> None:
    session = _session()
    rows = _run(session, 0.6, _inject(session, "spike", 0.4, 0.4 + 0.5 * T))
    assert session.loop.report.faults == []
    f_n = _f_n(rows, session)
    assert np.max(np.abs(f_n[395:] - 20.0)) < 0.5  # the 50 N spike never reaches the controller
    assert session.loop.report.ft_rejected >= 1


def test_a_sensor_spiking_on_every_sample_stops_the_arm() -> None:
    session = _session()
    rows = _run(session, 1.5, _inject(session, "spike", 0.4))
    _assert_safe_stop(session, rows, FaultCode.FT_REJECTED)


@pytest.mark.parametrize("when", [0.05, 0.4], ids=["approaching", "pressing"])
def test_stale_joint_state_brakes_the_arm_at_once(when: float) -> None:
    """Frozen joint data, while the arm moves at ≈ 1 m/s (approaching) or presses: a safe stop
    that damps a velocity it no longer measures would push, so the drives are disabled at once."""
    session = _session()
    rows = _run(session, 0.6, _inject(session, "freeze", when, when + 0.01))
    fault = session.loop.report.faults[0]
    assert [f.code for f in session.loop.report.faults] == [FaultCode.JOINT_STALE]
    assert fault.t - session.loop.t_active == pytest.approx(when + 4 * T)  # first read older than 3.5 T
    k = next(i for i, r in enumerate(rows) if r["t"] >= fault.t - 1e-12)
    assert str(rows[k]["state"]) == "stopped" and "stopping" not in {str(r["state"]) for r in rows}
    assert not session.loop.robot.enabled
    q_after = [r["q"] for r in rows[k + 20:]]  # the world runs again 10 ms later: braked, still
    np.testing.assert_array_equal(q_after[0], q_after[-1])


@pytest.mark.parametrize(("limits", "code"), [
    ({"q_max": [np.pi, 0.92, np.pi]}, FaultCode.JOINT_RANGE),
    ({"qd_max": 0.5}, FaultCode.VELOCITY_LIMIT),
    ({"tau_max": 600.0}, FaultCode.TORQUE_LIMIT),  # below the 857 N m that holds joint 1 up
    ({"max_force": 30.0}, FaultCode.FORCE_LIMIT),
    ({"max_moment": 3.0}, FaultCode.FORCE_LIMIT),  # the impact's τ_z peaks at 5 N m
])
def test_limit_violations_stop_the_arm(limits: dict[str, object], code: FaultCode) -> None:
    session = _session(**limits)  # type: ignore[arg-type]
    rows = _run(session, 1.5)
    _assert_safe_stop(session, rows, code)


def test_a_contact_moment_above_its_limit_stops_the_arm_with_its_code_and_value() -> None:
    session = _session(max_moment=3.0)
    rows = _run(session, 1.5)
    fault = session.loop.report.faults[0]
    assert fault.code is FaultCode.FORCE_LIMIT and "contact moment" in fault.message
    tau_z = fault.values["wrench"][2]
    assert abs(tau_z) > 3.0 and np.hypot(*fault.values["wrench"][:2]) < session.loop.limits.max_force
    _assert_safe_stop(session, rows, FaultCode.FORCE_LIMIT)


def _sensor_from(session: Session, start: float, value: float, axis: int) -> Callable[[float], None]:
    """From loop time ``start`` on, every F/T sample carries ``value`` on sensor axis ``axis``."""
    world = _world(session)
    sample = world.sensor_sample
    on = [False]

    def corrupted() -> tuple[np.ndarray | None, float, int]:
        values, t, seq = sample()
        if on[0] and values is not None:
            values = values.copy()
            values[axis] = value
        return values, t, seq

    world.sensor_sample = corrupted  # type: ignore[method-assign]

    def at(t: float) -> None:
        on[0] = t >= start

    return at


@pytest.mark.parametrize(("value", "axis"), [(np.inf, 1), (-np.inf, 5), (np.nan, 3)])
def test_an_inf_force_sample_is_held_never_read_then_stops(value: float, axis: int) -> None:
    session = _session()
    rows = _run(session, 1.5, _sensor_from(session, 0.4, value, axis))
    f_n = _f_n(rows, session)
    k = round(0.4 / T) + 1  # the first cycle with the bad sample
    assert np.all(np.isfinite(f_n)) and f_n[k - 1] == pytest.approx(20.0, abs=1.0)
    np.testing.assert_array_equal(f_n[k:k + 4], f_n[k - 1])  # held: the last good value, never inf
    assert [str(r["ft"]) for r in rows[k:k + 4]] == ["invalid"] * 4
    assert session.loop.report.faults[0].t - session.loop.t_active == pytest.approx((k + 3) * T)
    _assert_safe_stop(session, rows, FaultCode.FT_INVALID)


@pytest.mark.parametrize("value", [np.inf, -np.inf, np.nan])
def test_a_non_finite_torque_is_never_written_and_stops_the_arm(value: float) -> None:
    """A control law that returns inf or NaN (a bug): never clipped to the limit and written — a full-torque
    command — but a safe stop from the last torque written."""
    session = _session()
    # the bug is planted in the law's step, which the general path calls (the compiled usual cycle, which refuses a
    # non-finite torque to the general path, is tests/integration/test_compiled_cycle.py's)
    session.loop.config = replace(session.loop.config, compiled_cycle=False)
    world = _world(session)
    step, set_torque = session.loop.controller.step, world.set_torque
    written: list[np.ndarray] = []
    first_bad: list[int] = []

    def bad(*args: object, **kw: object) -> ControlOutput:
        out = step(*args, **kw)  # type: ignore[arg-type]
        if session.loop.report.cycles >= 300:
            first_bad.append(session.loop.report.cycles)
            tau = out.tau.copy()
            tau[1] = value
            return replace(out, tau=tau)
        return out

    def record(tau: np.ndarray) -> None:
        written.append(np.array(tau))
        set_torque(tau)

    session.loop.controller.step = bad  # type: ignore[method-assign]
    world.set_torque = record  # type: ignore[method-assign]
    rows = _run(session, 1.5)
    fault = session.loop.report.faults[0]
    assert fault.code is FaultCode.TORQUE_LIMIT and fault.joint == 1 and "not finite" in fault.message
    assert fault.cycle == first_bad[0] == 300  # at once
    limit = session.loop.limits.tau_max
    assert all(np.all(np.isfinite(t)) and np.all(np.abs(t) < limit) for t in written)  # never the clipped limit
    _assert_safe_stop(session, rows, FaultCode.TORQUE_LIMIT)


def test_a_nan_joint_state_disables_the_drives_at_once() -> None:
    """A backend's q or q̇ that is not finite (a decoding bug, a peer's garbage): never controlled with, a
    BACKEND fault naming it, the drives disabled at once as for a stale state — damping a velocity that is not
    measured would push."""
    session = _session()
    world = _world(session)
    state = world.joint_state
    on = [False]

    def nan_qd() -> tuple[np.ndarray, np.ndarray, float, int]:
        q, qd, t, seq = state()
        if on[0]:
            qd = qd.copy()
            qd[2] = np.nan
        return q, qd, t, seq

    world.joint_state = nan_qd  # type: ignore[method-assign]

    def at(t: float) -> None:
        on[0] = t >= 0.4

    rows = _run(session, 0.6, at)
    fault = session.loop.report.faults[0]
    assert [f.code for f in session.loop.report.faults] == [FaultCode.BACKEND]
    assert "joint qd must be 3 finite values" in fault.message
    k = round(0.4 / T) + 1
    assert fault.cycle == rows[k]["cycle"]
    assert [str(r["state"]) for r in rows[k - 1:k + 1]] == ["running", "stopped"]
    assert "stopping" not in {str(r["state"]) for r in rows} and not session.loop.robot.enabled
    assert np.all(np.isfinite(np.array([r["tau"] for r in rows])))


def test_a_brief_torque_demand_above_the_limit_is_clipped_not_a_fault() -> None:
    session = _session(tau_max=5000.0)  # the impact asks for ≈ 8.5 kN m for a few milliseconds
    rows = _run(session, 1.5)
    report = session.loop.report
    assert report.faults == [] and 0 < report.saturated_cycles * T < session.loop.limits.saturation_time
    tau = np.array([r["tau"] for r in rows])
    assert np.max(np.abs(tau)) == pytest.approx(5000.0)
    assert _f_n(rows, session)[-1] == pytest.approx(20.0, abs=0.3)


def test_an_overrun_streak_stops_the_arm_and_every_overrun_is_counted() -> None:
    class Slow(LockstepClock):
        """Every cycle takes 1.2 periods."""

        def sleep_until(self, deadline: float) -> None:
            super().sleep_until(deadline)
            self.lag = 1.2 * T

        def now(self) -> float:
            return super().now() + getattr(self, "lag", 0.0)

    session = _session(duration=2.0)
    slow = Slow()
    for part in (session.loop, session.loop.robot, session.loop.sensor):
        part.clock = slow  # type: ignore[union-attr]
    rows = _run(session, 2.0)
    report = session.loop.report
    assert report.overruns == report.cycles  # each late by 0.2 T: counted, none skipped
    assert report.missed_deadlines == 0
    assert report.faults[0].code is FaultCode.OVERRUN_STREAK
    assert report.faults[0].cycle == session.loop.config.overrun_streak
    _assert_safe_stop(session, rows, FaultCode.OVERRUN_STREAK)


def test_a_fault_is_latched_until_reset_then_control_resumes_bumplessly() -> None:
    session = _session()
    _run(session, 1.5, _inject(session, "nan", 0.3))
    assert session.loop.state is LoopState.STOPPED
    _run(session, 0.1)                                         # nothing clears it by itself
    assert session.loop.state is LoopState.STOPPED and not session.loop.robot.enabled
    _world(session).inject.clear()                             # the sensor is repaired
    session.loop.reset()
    assert session.loop.state is LoopState.RUNNING and session.loop.robot.enabled
    rows = _run(session, 1.0)
    assert len(session.loop.report.faults) == 1
    assert _f_n(rows, session)[-1] == pytest.approx(20.0, abs=0.5)


def test_a_fault_is_logged_with_its_code_and_values(caplog: pytest.LogCaptureFixture) -> None:
    session = _session(max_force=30.0)
    with caplog.at_level(logging.ERROR, logger="nldamp.runtime.safety"):
        _run(session, 0.3)
    record = next(r for r in caplog.records if getattr(r, "fault_code", None) == "force_limit")
    assert "contact force" in record.getMessage() and record.values["wrench"]  # type: ignore[attr-defined]


@pytest.mark.parametrize(("make", "message"), [
    (lambda: LoopConfig(rate_hz=0), "rate_hz must be > 0"),
    (lambda: LoopConfig(ft_max_missing=0), "ft_max_missing must be a whole number ≥ 1"),
    (lambda: LoopConfig(force_ramp=-1), "force_ramp must be > 0"),
    (lambda: SafetyLimits.make(3, q_min=1.0, q_max=0.0), "q_min must be < q_max"),
    (lambda: SafetyLimits.make(3, tau_max=[1, 2]), "tau_max must be a number or 3 numbers"),
    (lambda: SafetyLimits.make(3, max_force=0), "max_force must be > 0"),
])
def test_bad_loop_settings_fail_before_anything_moves(make: Callable[[], object], message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        make()


#: a run on the Zenoh backend with telemetry, every Zenoh session it would open pointed at one TCP port (``PORT``)
GOOD_RUN = {
    "backend": ['kind = "zenoh"'], "zenoh": ['connect = "tcp/127.0.0.1:PORT"', 'config = "ZENOH"'],
    "task": ["duration = 0.5"], "loop": ["lockstep = true"], "telemetry": ["enabled = true"],
}
BAD_CONFIGS: dict[str, tuple[dict[str, list[str]], str, str]] = {  # (lines added to tables, text appended, error)
    "not-toml": ({}, "[task\nforce = ", "not TOML"),
    "unknown-key": ({"task": ["speed = 3.0"]}, "", r"task\.speed"),
    "negative-force": ({"task": ["force = -20.0"]}, "", r"task\.force"),
    # well-formed each, but the loop would refuse F_r (SafetyLimits.reference_problem) — once the devices were open
    "force-above-the-limit": ({"task": ["force = 200.0"]}, "", r"task\.force: \|F_r\| = 200 N.*\|F_xy\| ≤ 150 N"),
    "limit-below-the-force": ({"limits": ["max_force = 10.0"]}, "", r"task\.force: \|F_r\| = 20 N.*\|F_xy\| ≤ 10 N"),
}


def _nothing_started(tmp_path: Path, argv: Callable[[int, Path], list[str]]) -> subprocess.CompletedProcess[str]:
    """Run ``nldamp argv(port, zenoh_config)`` with every Zenoh session it could open — the backend's, telemetry's —
    pointed at a TCP port this test listens on; fail if anything connected to it."""
    with socket.socket() as listener:
        listener.bind(("127.0.0.1", 0))
        listener.listen(8)
        port = listener.getsockname()[1]
        zenoh = tmp_path / "zenoh.json5"
        zenoh.write_text(f'{{mode: "peer", connect: {{endpoints: ["tcp/127.0.0.1:{port}"]}}, listen: {{endpoints: []}},'
                         f' scouting: {{multicast: {{enabled: false}}, gossip: {{enabled: false}}}}}}')
        run = subprocess.run([sys.executable, "-m", "nldamp.cli", *argv(port, zenoh)], cwd=tmp_path,
                             capture_output=True, text=True, timeout=120, check=False)
        listener.setblocking(False)
        with pytest.raises(BlockingIOError):  # no connection was ever made to the port
            listener.accept()[0].close()
    return run


@pytest.mark.parametrize("bad", BAD_CONFIGS.values(), ids=BAD_CONFIGS)
def test_nldamp_run_with_a_bad_config_exits_2_with_nothing_started(
        tmp_path: Path, bad: tuple[dict[str, list[str]], str, str]) -> None:
    """`nldamp run --config BAD`: the error on stderr naming the key, exit 2 — and nothing started: no Zenoh
    session, nothing on stdout."""
    extra, appended, says = bad

    def argv(port: int, zenoh: Path) -> list[str]:
        tables = {k: GOOD_RUN.get(k, []) + extra.get(k, []) for k in {**GOOD_RUN, **extra}}
        text = "".join(f"[{k}]\n" + "\n".join(v) + "\n" for k, v in tables.items()) + appended
        config = tmp_path / "run.toml"
        config.write_text(text.replace("PORT", str(port)).replace("ZENOH", str(zenoh)))
        return ["run", "--config", str(config)]

    run = _nothing_started(tmp_path, argv)
    assert run.returncode == 2, run.stderr
    assert run.stdout == ""
    assert run.stderr.startswith("nldamp: error:") and re.search(says, run.stderr), run.stderr


def test_nldamp_run_with_a_force_above_the_limits_exits_2_before_the_backend_opens(tmp_path: Path) -> None:
    """The same from the flags: the loop refused F_r in run(), once the Zenoh backend had connected."""
    run = _nothing_started(tmp_path, lambda port, _: ["run", "--backend", "zenoh", "--connect",
                                                      f"tcp/127.0.0.1:{port}", "--lockstep", "--force", "200"])
    assert run.returncode == 2 and run.stdout == ""
    assert "the task's force: |F_r| = 200 N" in run.stderr, run.stderr


def test_a_stall_during_the_start_up_tare_skips_the_stale_sample() -> None:
    session = _session()
    world, clock = _world(session), session.clock
    sample = world.sensor_sample
    calls = [0]

    def stalling() -> tuple[np.ndarray | None, float, int]:
        calls[0] += 1
        if calls[0] == 10:
            clock.sleep_until(clock.now() + 4 * T)  # the host stalls for 4 ms mid-tare
        return sample()

    world.sensor_sample = stalling  # type: ignore[method-assign]
    _run(session, 0.5)
    assert session.loop.report.faults == [] and session.loop.state is LoopState.RUNNING


def test_a_late_first_joint_state_is_waited_for_and_a_dead_one_fails_the_start() -> None:
    session = _session()
    world, clock = _world(session), session.clock
    state = world.joint_state
    calls = [0]

    def late() -> tuple[np.ndarray, np.ndarray, float, int]:
        calls[0] += 1
        if calls[0] == 1:
            clock.sleep_until(clock.now() + 4 * T)  # the device's first answer comes 4 ms late
        return state()

    world.joint_state = late  # type: ignore[method-assign]
    _run(session, 0.1)
    assert session.loop.report.faults == [] and session.loop.state is LoopState.RUNNING
    dead = _session()
    _world(dead).inject.add("freeze")
    dead.clock.sleep_until(1.0)  # the frozen world's last state is a second old
    with pytest.raises(StaleData):
        dead.loop.start()
    assert not dead.loop.robot.enabled  # nothing moved


def test_an_exception_inside_the_loop_disables_the_drives_and_is_recorded() -> None:
    session = _session()
    session.loop.config = replace(session.loop.config, compiled_cycle=False)  # the bug is in the law's step
    step = session.loop.controller.step
    calls = [0]

    def failing(*args: object, **kw: object) -> object:
        calls[0] += 1
        if calls[0] == 300:
            raise RuntimeError("a bug in a control law")
        return step(*args, **kw)  # type: ignore[arg-type]

    session.loop.controller.step = failing  # type: ignore[method-assign]
    with pytest.raises(RuntimeError, match="a bug"):
        _run(session, 1.0)
    assert not session.loop.robot.enabled and session.loop.state is LoopState.STOPPED
    fault = session.loop.report.faults[-1]
    assert fault.code is FaultCode.INTERNAL and "a bug" in fault.message and fault.history is not None


def test_the_fault_record_shows_what_each_cycle_had() -> None:
    session = _session()
    _run(session, 1.0, _inject(session, "nan", 0.4))
    history = session.loop.report.faults[0].history
    assert history is not None
    bad = history[-3:]  # the cycles before the fault's own (the 4th) that had no usable sample
    assert [str(s) for s in bad["ft"]] == ["invalid"] * 3
    assert np.all(np.isnan(bad["f_raw"]))   # no new sample: not the old one again
    assert np.all(np.isfinite(bad["f_meas"])) and np.all(bad["f_meas"] == bad["f_meas"][0])  # held
    good = history[:-3]
    assert {str(s) for s in good["ft"]} <= {"fresh", "rejected"} and np.all(np.isfinite(good["f_raw"]))
    assert np.all(np.isfinite(good["f_rate"]))  # the filter's Ḟ, as the controller got it


def test_no_reset_while_the_safe_stop_is_still_braking_the_arm() -> None:
    """A reset 10 ms into a stop handed a moving arm back to the law (an `enable` right after a `disable`):
    refused until the stop has finished, then accepted."""
    session = _session()
    loop = session.loop
    _run(session, 0.05)  # free approach: the arm moving toward the workpiece
    loop.safe_stop(FaultCode.COMMAND, "disable")
    _run(session, 0.01)
    assert loop.state is LoopState.STOPPING
    with pytest.raises(BackendError, match="still braking the arm"):
        loop.reset()
    assert loop.state is LoopState.STOPPING
    _run(session, 1.0)
    assert loop.state is LoopState.STOPPED
    loop.reset()
    assert loop.state is LoopState.RUNNING
