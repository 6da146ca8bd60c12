"""The usual cycle as one compiled call (nldamp/runtime/cycle.py, issue 16 part 3) changes the time, never the numbers.

The paper scenario in lockstep on the in-process backend with the real sensor and the Kalman filter, run twice: with
the compiled usual cycle (the default) and with ``LoopConfig.compiled_cycle`` off (the general path every cycle).
The runs must be the same bit for bit — the world's trace and every row of the loop's ring buffer — with the
compiled call taking most cycles and the general path the rest (the filter's rejections at the impact, a limit),
so that both paths and the hand-over between them are exercised in one run.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from nldamp.app.build import paper_limits, paper_loop
from nldamp.app.session import Session
from nldamp.clock import LockstepClock
from nldamp.control import PRESETS
from nldamp.control.metrics import ForceMetrics
from nldamp.hal import registry
from nldamp.runtime import cycle
from nldamp.runtime.loop import ControlLoop
from nldamp.runtime.safety import FaultCode, SafetyLimits
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import EXAMPLE_NOISE_STD, SensorModel
from nldamp.sim.world import SimWorld

RATE = 1000.0
SC = Scenario(duration=0.6)


def _run(compiled: bool, law: str = "nonlinear_damping", delay: int = 0, late: frozenset[int] | None = None,
         limits: SafetyLimits | None = None, ideal: bool = False,
         sensor_model: SensorModel | None = None) -> tuple[ForceMetrics, ControlLoop, SimWorld]:
    clock = LockstepClock()
    world = SimWorld(Plant(SC.arm, SC.workpiece, SC.q0, dt=SC.plant_dt), sensor=sensor_model or SensorModel())
    options = {} if late is None else {"late": late}
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / RATE, actuation_delay=delay,
                                             **options)
    loop = paper_loop(SC, PRESETS[law], robot, sensor, clock, RATE, ideal=ideal, limits=limits)
    if not compiled:
        loop = ControlLoop(loop.robot, loop.sensor, loop.controller, loop.chain, clock, loop.limits,
                           dataclasses.replace(loop.config, compiled_cycle=False))
    return Session(SC, loop, clock, world=world).run(), loop, world


def _assert_same(a: tuple[ForceMetrics, ControlLoop, SimWorld], b: tuple[ForceMetrics, ControlLoop, SimWorld]) -> None:
    for x, y in zip(a[2].trace(), b[2].trace(), strict=True):
        assert np.array_equal(x, y, equal_nan=True)
    ha, hb = a[1]._history(), b[1]._history()
    assert len(ha) == len(hb) > 0
    for name in ha.dtype.names:
        if name != "compute":  # the time it took: the one thing that is meant to differ
            assert np.array_equal(ha[name], hb[name], equal_nan=ha.dtype[name].base.kind == "f"), name
    assert a[0] == b[0]
    ra, rb = a[1].report, b[1].report
    assert (ra.ft_rejected, ra.damped_cycles, ra.saturated_cycles) == (rb.ft_rejected, rb.damped_cycles,
                                                                       rb.saturated_cycles)
    assert [(f.code, f.cycle) for f in ra.faults] == [(f.code, f.cycle) for f in rb.faults]


#: a noisy sensor with spikes: single samples the gate rejects between accepted ones
SPIKY = SensorModel(noise_std=EXAMPLE_NOISE_STD, spike_probability=0.03, spike_magnitude=[40, 40, 40, 2, 2, 2], seed=3)


@pytest.mark.parametrize(("law", "delay", "late", "sensor_model"), [
    ("nonlinear_damping", 0, None, None),
    ("nonlinear_damping", 1, None, None),  # the state predicted over the drives' delay
    ("low_damping", 1, frozenset({30, 97, 150}), None),  # late commands: the prediction over the measured delay
    ("nonlinear_damping", 1, None, SPIKY),
])
def test_the_compiled_cycle_gives_the_general_paths_numbers(law: str, delay: int, late: frozenset[int] | None,
                                                            sensor_model: SensorModel | None) -> None:
    compiled = _run(True, law, delay, late, sensor_model=sensor_model)
    general = _run(False, law, delay, late, sensor_model=sensor_model)
    _assert_same(compiled, general)
    rc = compiled[1].report
    assert not rc.faults
    assert rc.ft_rejected > 0  # the filter's gate rejected samples at the impact: the general path took those
    assert 0.7 * rc.cycles < rc.compiled_cycles < rc.cycles - rc.ft_rejected + 1
    assert general[1].report.compiled_cycles == 0


@pytest.mark.parametrize("delay", [0, 1])
def test_the_ideal_sensors_pass_through_compiled_gives_the_same_numbers(delay: int) -> None:
    """The ideal sensor (no filter: nldamp simulate --rate's settings, F_r stepped) in the compiled call too."""
    compiled, general = _run(True, delay=delay, ideal=True), _run(False, delay=delay, ideal=True)
    _assert_same(compiled, general)
    assert compiled[1].report.compiled_cycles > 0.9 * compiled[1].report.cycles


def test_over_a_limit_the_general_path_takes_the_cycle_and_stops_the_same() -> None:
    """A force limit the impact exceeds: the compiled call refuses the cycle, the general path faults on it — at the
    same cycle, with the same record, as with the general path alone."""
    limits = dataclasses.replace(paper_limits(3), max_force=30.0, overshoot_margin=0.4)
    compiled, general = _run(True, limits=limits), _run(False, limits=limits)
    _assert_same(compiled, general)
    assert [f.code for f in compiled[1].report.faults] == [FaultCode.FORCE_LIMIT]
    assert compiled[1].report.compiled_cycles > 50


def test_saturated_torques_are_the_general_paths_and_the_same() -> None:
    """Torques over the limit are clipped by the general path (the compiled call refuses them), for up to the
    saturation time: the low-damping impact asks for more than 400 N m on joint 1."""
    limits = dataclasses.replace(paper_limits(3), tau_max=np.full(3, 400.0), saturation_time=0.5)
    compiled, general = _run(True, "low_damping", limits=limits), _run(False, "low_damping", limits=limits)
    _assert_same(compiled, general)
    assert compiled[1].report.saturated_cycles > 0


def test_the_compiled_cycle_is_loaded_before_the_first_cycle_and_never_again() -> None:
    """warm_up loads the kernel for the argument types the cycles give it: no compile (seconds) or load from the
    cache (milliseconds) inside a cycle — with the drives' delay predicted over and a late command."""
    clock = LockstepClock()
    world = SimWorld(Plant(SC.arm, SC.workpiece, SC.q0, dt=SC.plant_dt), sensor=SensorModel())
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / RATE, actuation_delay=1,
                                             late=frozenset({40}))
    loop = paper_loop(SC, PRESETS["nonlinear_damping"], robot, sensor, clock, RATE)
    loop.warm_up(SC.q0)
    loaded = set(cycle._planar_cycle.signatures)
    assert loaded
    Session(SC, loop, clock, world=world).run()
    assert loop.report.compiled_cycles > 0
    assert set(cycle._planar_cycle.signatures) == loaded


def test_the_improved_law_without_a_rate_runs_the_general_path() -> None:
    """The improved law damps on F_s + h Ḟ_s; the ideal sensor gives no Ḟ_s, for which the general path takes the
    backward difference: the compiled call refuses every cycle, and the run is the general path's."""
    compiled, general = _run(True, "improved", ideal=True), _run(False, "improved", ideal=True)
    _assert_same(compiled, general)
    assert compiled[1]._fast is not None and compiled[1].report.compiled_cycles == 0


def test_a_refused_cycle_changes_nothing() -> None:
    """What the compiled call refuses (a sample the gate rejects or that is not finite, a wrench over the limit, a
    torque it cannot command) leaves the filter, the ramp, the force loop and the outputs as they were; a usual
    cycle advances them."""
    clock = LockstepClock()
    world = SimWorld(Plant(SC.arm, SC.workpiece, SC.q0, dt=SC.plant_dt), sensor=SensorModel())
    robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / RATE)
    loop = paper_loop(SC, PRESETS["nonlinear_damping"], robot, sensor, clock, RATE)
    Session(Scenario(duration=0.3), loop, clock, world=world).run()  # in contact, pressing 20 N
    fast, js, ramp = loop._fast, loop._last_js, loop._ramp
    assert fast is not None and js is not None and ramp is not None
    strict = cycle.PlanarCycle.of(loop.controller, loop.chain, dataclasses.replace(loop.limits, max_force=5.0),
                                  loop.config.period, loop.config.force_ramp)
    assert strict is not None
    sample = np.asarray(world.sensor_sample()[0], dtype=float)

    def state() -> list[np.ndarray]:
        x, P, run = fast.filter.arrays()
        return [a.copy() for a in (x, P, run, ramp.value, *fast.controller.kernel_state(), fast._out, strict._out)]

    def attempt(c: cycle.PlanarCycle, qd: np.ndarray, values: np.ndarray) -> int:
        return c.run(js.q, qd, values, ramp.value, loop.f_target, 0, 0, 0, loop._alphas, loop._alpha_write)

    before = state()
    spike = sample + np.array([0.0, 400.0, 0.0, 0.0, 0.0, 0.0])
    huge = np.array([40.0, 0.0, 0.0])  # rad/s: Coriolis torques far over the limit
    for c, values, qd, code in ((fast, np.full(6, np.nan), js.qd, cycle.UNUSUAL_SAMPLE),
                                (fast, spike, js.qd, cycle.UNUSUAL_SAMPLE),
                                (strict, sample, js.qd, cycle.OVER_LIMIT),
                                (fast, sample, huge, cycle.TORQUE)):
        assert attempt(c, qd, values) == code
        for a, b in zip(before, state(), strict=True):
            assert np.array_equal(a, b, equal_nan=True)
    assert attempt(fast, js.qd, sample) == 0
    assert not all(np.array_equal(a, b, equal_nan=True) for a, b in zip(before, state(), strict=True))


def test_the_wrench_held_over_a_lost_sample_survives_new_limits() -> None:
    """After usual cycles the loop's limits are replaced (the compiled call is rebuilt for them) and two F/T samples
    are lost: the wrench held over them is the last usual cycle's, as on the general path."""
    runs = []
    for compiled in (True, False):
        clock = LockstepClock()
        world = SimWorld(Plant(SC.arm, SC.workpiece, SC.q0, dt=SC.plant_dt), sensor=SensorModel())
        robot, sensor = registry.get("sim").open(world=world, clock=clock, max_age=3.5 / RATE)
        loop = paper_loop(SC, PRESETS["nonlinear_damping"], robot, sensor, clock, RATE)
        loop.config = dataclasses.replace(loop.config, compiled_cycle=compiled)
        loop.run(SC.f_ref, cycles=250)  # in contact
        loop.limits = dataclasses.replace(loop.limits)  # the same limits, a new object
        world.inject.add("drop")
        loop.run(SC.f_ref, cycles=2)
        world.inject.discard("drop")
        loop.run(SC.f_ref, cycles=50)
        runs.append(loop)
    compiled_loop, general_loop = runs
    assert compiled_loop.report.compiled_cycles > 200 and compiled_loop.report.ft_missing == 2
    ha, hb = compiled_loop._history(), general_loop._history()
    assert [str(s) for s in ha["ft"][-52:-50]] == ["missing", "missing"]
    for name in ha.dtype.names:
        if name != "compute":
            assert np.array_equal(ha[name], hb[name], equal_nan=ha.dtype[name].base.kind == "f"), name
