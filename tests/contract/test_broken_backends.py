"""The contract fails a backend that breaks it, and a third party runs it as nldamp.testing says.

Each broken backend is the in-process one with one rule broken, the way a backend's bug would break it (a state
stamped when read, zeros for a missing sample, a tare that does nothing, …); the contract's test of that rule must
fail for it with the rule's message. Then the example of nldamp.testing's docstring, verbatim, runs under pytest in a
fresh process against a backend installed through the ``nldamp.backends`` entry point, next to a module with a
broken robot: every contract test passes but the broken rule's.
"""

from __future__ import annotations

import math
import os
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest
from numpy.typing import ArrayLike

import nldamp.testing
from nldamp.clock import LockstepClock
from nldamp.errors import BackendError
from nldamp.hal.base import ForceSensor, Robot
from nldamp.hal.sim import SimForceSensor, SimRobot
from nldamp.testing import ForceSensorContract, RobotContract
from nldamp.types import JointState, Wrench
from tests.contract import test_sim_backend as sim


class _TorqueWhileDisabled(SimRobot):
    def write(self, tau: object) -> None:
        self._check_open("write")
        self._write(np.asarray(tau, dtype=float))  # the enable check forgotten


class _StampedWhenRead(SimRobot):
    def _read(self) -> JointState:
        s = super()._read()
        return JointState(s.q, s.qd, self.clock.now(), s.seq)  # a dead link never goes stale


class _OneSeq(SimRobot):
    def _read(self) -> JointState:
        s = super()._read()
        return JointState(s.q, s.qd, s.stamp, 0)  # every state looks like the first


class _CloseLeavesEnabled(SimRobot):
    def close(self) -> None:
        self._closed = True  # the drives are left powered


class _ZerosWhenNothingNew(SimForceSensor):
    def read(self) -> Wrench | None:
        w = super().read()
        return w if w is not None else Wrench(np.zeros(6), self.clock.now(), -1)


class _TareIgnored(SimForceSensor):
    def _tare(self) -> None:
        pass  # says it tared, zeroes nothing


class _TareRefused(SimForceSensor):
    def _tare(self) -> None:
        raise BackendError("SimForceSensor cannot tare itself: use the F/T chain's tare()")  # declared it could


class _SignFlipped(SimForceSensor):
    def _read(self) -> Wrench | None:
        w = super()._read()
        return None if w is None else Wrench(-w.values, w.stamp, w.seq)  # the sensor's sign convention lost


def _case(device: type[SimRobot] | type[SimForceSensor]) -> RobotContract | ForceSensorContract:
    """The in-process backend's contract tests, with ``device`` over the same world."""
    if issubclass(device, SimRobot):
        robot = device

        class RobotCase(sim.TestSimRobot):
            def make_robot(self, max_age: float = math.inf) -> tuple[Robot, LockstepClock]:
                _, clock = super().make_robot(max_age)
                return robot(self.world, clock, max_age), clock

        return RobotCase()
    sensor = device

    class SensorCase(sim.TestSimForceSensor):
        def make_sensor(self, max_age: float = math.inf) -> tuple[ForceSensor, LockstepClock]:
            _, clock = super().make_sensor(max_age)
            return sensor(self.world, clock, max_age), clock

        def make_biased_sensor(self) -> tuple[ForceSensor, LockstepClock, ArrayLike]:
            _, clock, bias = super().make_biased_sensor()
            return sensor(self.world, clock), clock, bias

    return SensorCase()


@pytest.mark.parametrize(("device", "test", "says"), [
    (_TorqueWhileDisabled, "test_write_needs_enable", r"write\(\) on a disabled robot raises BackendError"),
    (_StampedWhenRead, "test_stale_state_is_detected", "older than max_age raises StaleData.*nothing was raised"),
    (_OneSeq, "test_sequence_increases_as_time_passes", "a new joint state comes.*seq 0 → 0"),
    (_CloseLeavesEnabled, "test_context_manager_disables_and_closes", "disables and closes it.*enabled=True"),
    (_ZerosWhenNothingNew, "test_no_new_sample_reads_none_not_zero", "gives None"),
    (_ZerosWhenNothingNew, "test_a_dead_sensor_reads_none_never_its_last_sample", "never its last sample or zeros"),
    (_TareIgnored, "test_the_device_tare_does_what_the_backend_declares", "after the device's tare"),
    (_TareRefused, "test_the_device_tare_does_what_the_backend_declares", r"device_tare = True\) zeroes itself"),
    (_SignFlipped, "test_the_chain_tare_removes_a_known_bias", r"known bias.*axes \[0, 1, 2, 3, 4, 5\]"),
])
def test_the_contract_fails_a_backend_that_breaks_it(device: type[SimRobot] | type[SimForceSensor], test: str,
                                                     says: str) -> None:
    case = _case(device)
    try:
        with pytest.raises(AssertionError, match=says):
            getattr(case, test)()
    finally:
        case.teardown_method()


@pytest.mark.parametrize(("declared", "says"), [
    (None, r"device_tare says whether the sensor tares itself \(True or False\), got None"),
    (False, r"device_tare = False\) refuses tare\(\).*nothing was raised"),
])
def test_the_device_tare_case_requires_what_the_backend_declares(declared: bool | None, says: str) -> None:
    """The in-process sensor tares itself: declared without one, or not declared, the case fails — it never takes
    either outcome."""
    case = _case(SimForceSensor)
    case.device_tare = declared  # type: ignore[union-attr]
    try:
        with pytest.raises(AssertionError, match=says):
            case.test_the_device_tare_does_what_the_backend_declares()  # type: ignore[union-attr]
    finally:
        case.teardown_method()


# ============================================================================================
# a third party's backend, through the entry point, under pytest

MYBUS = '''
import math

from nldamp.hal.sim import SimBackend


class MyBusBackend:
    @classmethod
    def open(cls, **options):
        return SimBackend.open(world=options["rig"].world, clock=options["clock"],
                               max_age=options.get("max_age", math.inf))
'''

RIG = '''
from nldamp.sim.plant import Plant
from nldamp.sim.scenario import Scenario
from nldamp.sim.sensor import SensorModel
from nldamp.sim.world import SimWorld


class Rig:
    def __init__(self, bias=0.0):
        sc = Scenario()
        self.world = SimWorld(Plant(sc.arm, sc.workpiece, sc.q0), sensor=SensorModel(bias=bias))

    def unplug(self):
        self.world.inject.add("freeze")
'''

BROKEN = '''
import math

import numpy as np

import test_mybus
from nldamp.hal.sim import SimRobot
from nldamp.testing import RobotContract


class TakesTorqueWhileDisabled(SimRobot):
    def write(self, tau):
        self._check_open("write")
        self._write(np.asarray(tau, dtype=float))


class TestBrokenRobot(test_mybus.MyBus, RobotContract):
    def make_robot(self, max_age=math.inf):
        _, _, clock = self.open(max_age)
        return TakesTorqueWhileDisabled(self.rig.world, clock, max_age), clock
'''


def docstring_example() -> str:
    """The code block of nldamp.testing's docstring (after its ``::``, up to the first line indented less)."""
    doc = nldamp.testing.__doc__ or ""
    block = doc.split("::\n", 1)[1].splitlines()
    lines = []
    for line in block:
        if line.strip() and not line.startswith("    "):
            break
        lines.append(line)
    return textwrap.dedent("\n".join(lines))


def test_a_third_party_backend_runs_the_contract_as_the_docstring_says(tmp_path: Path) -> None:
    (tmp_path / "mybus").mkdir()
    (tmp_path / "mybus" / "__init__.py").write_text(MYBUS)
    (tmp_path / "mybus" / "testing.py").write_text(RIG)
    dist = tmp_path / "mybus-0.1.dist-info"  # what installing the package leaves: its entry point is found
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: mybus\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text("[nldamp.backends]\nmybus = mybus:MyBusBackend\n")
    (tmp_path / "test_mybus.py").write_text(docstring_example())
    (tmp_path / "test_mybus_broken.py").write_text(BROKEN)
    (tmp_path / "pytest.ini").write_text("[pytest]\n")  # not this repository's configuration
    report = tmp_path / "report.xml"
    run = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", f"--junitxml={report}",
                          "test_mybus.py", "test_mybus_broken.py"], cwd=tmp_path, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(tmp_path)}, timeout=300, check=False)
    assert report.exists(), run.stdout + run.stderr
    outcome = {}
    for case in ET.parse(report).iter("testcase"):
        failed = case.find("failure")
        skipped = case.find("skipped") is not None or case.find("error") is not None
        outcome[f"{case.get('classname')}.{case.get('name')}"] = \
            failed.get("message", "") if failed is not None else ("not run" if skipped else "passed")
    robot = [n for n in dir(RobotContract) if n.startswith("test_")]
    sensor = [n for n in dir(ForceSensorContract) if n.startswith("test_")]
    expected = {**{f"test_mybus.TestMyBusRobot.{n}": "passed" for n in robot},
                **{f"test_mybus.TestMyBusSensor.{n}": "passed" for n in sensor},
                **{f"test_mybus_broken.TestBrokenRobot.{n}": "passed" for n in robot if n != "test_write_needs_enable"}}
    broken = outcome.pop("test_mybus_broken.TestBrokenRobot.test_write_needs_enable", "")
    assert outcome == expected, run.stdout
    assert "write() on a disabled robot raises BackendError" in broken and "nothing was raised" in broken, broken
    assert run.returncode == 1, run.stdout + run.stderr  # pytest's "some tests failed"
