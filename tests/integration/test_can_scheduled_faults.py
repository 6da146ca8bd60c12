"""A fault of the simulated CAN devices at a given device time (nldamp.sim.can.faults: ``FaultInjector.schedule``,
``inject(fault, at=)``; ``nldamp can-sim --inject AT:KIND[:K=V,...]``): it takes effect at the first SYNC at or
after that time, before the devices answer it — so in lockstep at one cycle, the same in every run. The same in
two processes over SocketCAN: tests/hil/test_can_hil.py (an EMCY, and can-sim SIGKILLed at a device time)."""

from __future__ import annotations

import uuid
from collections.abc import Iterator

import pytest

from nldamp.cli import main
from nldamp.errors import ConfigError
from nldamp.runtime.safety import FaultCode
from nldamp.sim.can.faults import Fault, parse_fault
from tests.integration._can import Rig, make_rig
from tests.integration.test_can_backend import CONTACT, _assert_stopped, _run, _session


@pytest.fixture
def rig() -> Iterator[Rig]:
    r = make_rig()
    yield r
    r.close()


def test_an_emcy_at_a_device_time_comes_at_the_first_sync_at_or_after_it(rig: Rig) -> None:
    session = _session(rig)
    T = rig.config.period
    at = rig.clock.now() + CONTACT + 0.5 * T  # between two SYNCs (the devices' clock is the master's here)
    rig.arm.faults.inject(Fault("emcy", node=2, code=0x2310), at=at)
    _run(session, CONTACT + 1.1)
    _assert_stopped(rig, session, FaultCode.BACKEND, "emcy")
    fault = session.loop.report.faults[0]
    assert fault.values["node"] == 2 and fault.values["error_code"] == 0x2310
    # the cycle of the first SYNC at or after it: its TPDOs already say fault, the EMCY came before them
    assert fault.t == pytest.approx(at + 0.5 * T, abs=1e-9)
    assert rig.arm.stats.faults.count("emcy node 2") == 1


def test_a_scheduled_action_runs_once_in_the_devices_thread_before_the_sync_is_answered(rig: Rig) -> None:
    robot, _ = rig.open()
    seen: list[tuple[int, float]] = []
    at = rig.clock.now() + 3 * rig.config.period
    rig.arm.faults.schedule(at, "probe", lambda: seen.append((rig.arm.stats.syncs, rig.clock.now())))
    for _ in range(6):
        rig.clock.sleep_until(rig.clock.now() + rig.config.period)
        robot.read()
    syncs = rig.arm.stats.syncs
    assert seen == [(syncs - 3, pytest.approx(at))]  # once, at the third SYNC from now: the one at `at`
    assert "probe" in rig.arm.stats.faults


@pytest.mark.parametrize(("text", "message"), [
    ("emcy:node", "KEY=VALUE"),
    ("emcy:speed=3", "unknown parameter"),
    ("fire", "unknown fault kind 'fire'"),
    ("emcy:node=2,count=2", "happens once"),
])
def test_a_bad_fault_text_is_refused_naming_what_is_wrong(text: str, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        parse_fault(text)


def test_parse_fault_reads_integers_hex_booleans_and_text() -> None:
    assert parse_fault("emcy:node=2,code=0x2310,persist=true") == Fault("emcy", node=2, code=0x2310, persist=True)
    assert parse_fault("bus_error:error=warning,count=2") == Fault("bus_error", count=2, error="warning")
    assert parse_fault("late_tpdo:node=1,delay=1e-4") == Fault("late_tpdo", node=1, delay=1e-4)


@pytest.mark.parametrize(("inject", "message"), [
    ("x:kill", "--inject time"),
    ("-1:kill", "--inject time"),
    ("0.1:emcy:node=2,speed=1", "unknown parameter"),
])
def test_can_sim_refuses_a_bad_inject_before_anything_starts(inject: str, message: str,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exit_:
        main(["can-sim", "--interface", "virtual", "--channel", uuid.uuid4().hex[:15], f"--inject={inject}"])
    assert exit_.value.code == 2 and message in capsys.readouterr().err


def test_can_sim_refuses_a_fault_on_a_node_it_does_not_serve(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["can-sim", "--interface", "virtual", "--channel", uuid.uuid4().hex[:15], "--lockstep",
                 "--inject", "0.1:emcy:node=9"]) == 2
    err = capsys.readouterr().err
    assert "--inject emcy" in err and "one of the drives on this bus [1, 2, 3]" in err
