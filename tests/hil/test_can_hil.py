"""HIL on real SocketCAN: `nldamp can-sim` and `nldamp run --backend can` as two processes on vcan0,
natively where vcan exists, else in the QEMU VM (tests/hil/vm.py), with candump recording the bus.

Both run in lockstep (the devices' time moves with SYNC, the controller's with its cycles), so the
run is deterministic on any machine, however slow: the force response must be the one the same
configuration gives in-process on python-can's virtual bus, and the recorded bus must carry
exactly the frame set of the bus plan, cycle after cycle. The VM's wall time per cycle is
printed (`-s`) as the cycle time the VM sustains.

Two runs end on a fault (:data:`FAULTS`), each at one device time — the first SYNC at or after it, so the
same cycle in every run (``can-sim --inject``): a drive's EMCY, which the run must report with its node and
error code, latched to the end of the run; ``can-sim`` SIGKILLed, after which — as the fault table says for
CAN devices that fall silent (docs/architecture.md) — the joint state goes stale three cycles after the
EMCY's cycle (the SYNC the killed devices never answered is the one the EMCY came with), then the drives'
heartbeats are lost (a drive lost: the run ends, exit 1). And SocketCAN's own frames: a socket gets the
frames it sent only when it asks (tests/hil/own_frames.py), which the CAN master's check for another
master rests on. Every run keeps its fault records in the rwdir (``--state-dir``: the guest's home is
read-only).

Numba kernels are compiled for a generic x86-64 into a cache the host fills first
(NUMBA_CPU_NAME=generic, NUMBA_CACHE_DIR in the rwdir): compiling them under QEMU's emulation
would take minutes.
"""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import can
import numpy as np
import pytest

from nldamp.app.build import backend_session, spatial_backend_session, within_drives
from nldamp.control import PRESETS
from nldamp.hal.can.busplan import Bus
from nldamp.hal.can.canopen301 import HEARTBEAT_BASE, SYNC_ID
from nldamp.hal.can.cia402 import Command
from nldamp.hal.can.config import EXAMPLE_SCALE, CanConfig
from nldamp.sim.scenario import Scenario
from tests.hil.vm import require_vcan, run_with_vcan
from tests.integration._can import assert_closed, make_rig
from tests.integration.test_can_robot import robot_rig
from tests.integration.test_can_ur5 import LIMITS as UR5_LIMITS
from tests.integration.test_can_ur5 import SCENARIO as UR5_SCENARIO
from tests.integration.test_can_ur5 import ur5_rig
from tests.integration.three_drives import CHAIN, FILE, RATE, SPEC, robot_config
from tests.integration.ur5_drives import FILE as UR5_FILE
from tests.integration.ur5_drives import RATE as UR5_RATE
from tests.integration.ur5_drives import SPEC as UR5_SPEC
from tests.integration.ur5_drives import robot_config as ur5_robot_config

pytestmark = pytest.mark.hil

REPO = Path(__file__).resolve().parents[2]
DURATION = 0.5


@dataclass(frozen=True)
class Case:
    """One two-process run: its rate and where the devices are; ``three_drives``: the robot whose
    drives differ, described by a config file (tests/integration/three_drives.toml) that both
    processes read instead of the CLI's flags."""

    rate: float
    channels: tuple[str, ...]
    joint_buses: tuple[int, ...] = (0, 0, 0)
    sensor_bus: int = 0
    three_drives: bool = False
    ur5: bool = False  #: the UR5's file (tests/integration/ur5_drives.toml): six drives, two buses, SE(3)

    @property
    def duration(self) -> float:
        return UR5_SPEC.task.duration if self.ur5 else DURATION

    @property
    def flags(self) -> str:
        return (f"--channel {','.join(self.channels)} --rate {self.rate:g} --sensor-bus {self.sensor_bus} "
                f"--joint-buses {','.join(map(str, self.joint_buses))}")

    def commands(self) -> tuple[str, str]:
        """The devices' and the controller's command lines."""
        if self.three_drives:
            assert SPEC.task.duration == DURATION and SPEC.can.channels == self.channels
            return f"nldamp can-sim --config {FILE}", f"nldamp run --config {FILE} --json"
        if self.ur5:
            assert UR5_SPEC.can.channels == self.channels and UR5_SPEC.loop.rate == self.rate
            return f"nldamp can-sim --config {UR5_FILE}", f"nldamp run --config {UR5_FILE} --json"
        return (f"nldamp can-sim {self.flags} --lockstep --ideal",
                f"nldamp run --backend can {self.flags} --lockstep --ideal --duration {DURATION} --json")

    def config(self) -> CanConfig:
        if self.three_drives:
            return robot_config(1.0 / self.rate)
        if self.ur5:
            return ur5_robot_config(1.0 / self.rate)
        return CanConfig.make((1, 2, 3), EXAMPLE_SCALE, buses=self.joint_buses, period=1.0 / self.rate,
                              sensor_bus=self.sensor_bus)


#: 500 Hz with everything on one bus (67 %); 1 kHz with the joints split (71 % | 69 %); the three
#: different drives with the sensor mounted and a tool, at 500 Hz on one bus; the UR5's six drives in SE(3), at
#: 500 Hz on two buses (52 % | 67 %)
CASES = {"one-bus-500hz": Case(500.0, ("vcan0",)),
         "two-buses-1khz": Case(1000.0, ("vcan0", "vcan1"), (0, 0, 1), 1),
         "three-drives-500hz": Case(RATE, ("vcan0",), three_drives=True),
         "ur5-500hz": Case(UR5_RATE, ("vcan0", "vcan1"), ur5=True)}

_RUN = """
dumps=
for ch in {channels}; do
    candump -L -r 4194304 $ch > "$rw/{name}.$ch.log" 2> "$rw/{name}.candump.err" &
    dumps="$dumps $!"
done
{devices} > "$rw/{name}.sim.out" 2> "$rw/{name}.sim.err" &
sim=$!
started {name} $sim
start=$(cut -d' ' -f1 /proc/uptime)
{controller} > "$rw/{name}.run.json" 2> "$rw/{name}.run.err"
rc_run=$?
end=$(cut -d' ' -f1 /proc/uptime)
kill -TERM $sim; wait $sim; rc_sim=$?
sleep 0.3; kill -TERM $dumps; wait $dumps
echo "run=$rc_run sim=$rc_sim start=$start end=$end" > "$rw/{name}.status"
[ $rc_run = 0 ] && [ $rc_sim = 0 ] || rc=1
"""


#: device time [s] of the injected faults: mid-run (the run's 250 cycles take ~0.5 s of it, set-up a few SYNCs)
FAULT_AT = 0.2
_FAULT_FLAGS = "--channel vcan0 --rate 500 --lockstep --ideal"
#: runs that end on a fault: the devices' injection, the fault the run must report
FAULTS = {"emcy": f"{FAULT_AT:g}:emcy:node=2,code=0x2310", "killed": f"{FAULT_AT:g}:kill"}

# the run ends by itself: at its duration, or once a drive is lost (with the devices dead, each lockstep cycle
# waits out its 1 s response timeout: the 150 ms of heartbeat timeout take 75 of them)
_FAULT_RUN = """
nldamp can-sim {flags} --inject {inject} > "$rw/{name}.sim.out" 2> "$rw/{name}.sim.err" &
sim=$!
started {name} $sim
nldamp run --backend can {flags} --duration {duration} --json --state-dir "$rw/state" > "$rw/{name}.run.json" \
    2> "$rw/{name}.run.err" &
run=$!
i=0
while ! gone $run; do
    sleep 0.1; i=$((i + 1))
    [ $i -gt 3000 ] && {{ echo "the run did not end" >> "$rw/{name}.run.err"; kill -KILL $run; break; }}
done
wait $run; rc_run=$?
kill -TERM $sim 2>/dev/null; wait $sim; rc_sim=$?
echo "run=$rc_run sim=$rc_sim" > "$rw/{name}.status"
"""

#: SYNCs on the bus before `nldamp run --until-stopped` gets its SIGTERM: set-up done, force control running
SIGTERM_AFTER = 200
# a service run until stopped: SIGTERM once the bus has carried SIGTERM_AFTER SYNCs; it must leave at once,
# the drives disabled and reset (docs/service.md), exit 0
_SIGTERM_RUN = """
candump -L -r 4194304 vcan0 > "$rw/sigterm.vcan0.log" 2> "$rw/sigterm.candump.err" &
dump=$!
nldamp can-sim {flags} > "$rw/sigterm.sim.out" 2> "$rw/sigterm.sim.err" &
sim=$!
started sigterm $sim
nldamp run --backend can {flags} --until-stopped --json --state-dir "$rw/state" > "$rw/sigterm.run.json" \
    2> "$rw/sigterm.run.err" &
run=$!
i=0
while ! gone $run && [ "$(grep -c ' 080#$' "$rw/sigterm.vcan0.log" 2>/dev/null)" -lt {syncs} ]; do
    sleep 0.1; i=$((i + 1))
    [ $i -gt 3000 ] && {{ echo "the run did not reach {syncs} SYNCs" >> "$rw/sigterm.run.err"; break; }}
done
kill -TERM $run
wait $run; rc_run=$?
kill -TERM $sim 2>/dev/null; wait $sim; rc_sim=$?
sleep 0.3; kill -TERM $dump; wait $dump
echo "run=$rc_run sim=$rc_sim" > "$rw/sigterm.status"
"""

# gone PID: a process has ended — reaped, or a zombie not yet waited for (kill -0 still finds one);
# started NAME PID: wait until the devices of run NAME say they are ready (3 min at most), or are gone
_HELPERS = """gone() { [ ! -e /proc/$1 ] || grep -q '^State:.*Z' /proc/$1/status 2>/dev/null; }
started() {
    i=0
    while ! grep -q ready "$rw/$1.sim.out" 2>/dev/null; do
        sleep 0.1; i=$((i + 1))
        if [ $i -gt 1800 ] || gone $2; then echo "can-sim did not start" >> "$rw/$1.sim.err"; break; fi
    done
}
"""
#: the runs in two lanes of about equal length (in the VM, lane b runs at the same time in a network namespace of
#: its own, with its own vcan0 and vcan1: the guest's two CPUs each carry one lockstep pair)
LANES = {"a": ("own_frames", "one-bus-500hz", "two-buses-1khz", "emcy", "sigterm"),
         "b": ("three-drives-500hz", "ur5-500hz", "killed")}
# lane b in its own network namespace where the guest can make one; else (natively) after lane a
_MAIN = """rw="$NLDAMP_HIL_RWDIR"
if [ "$NLDAMP_HIL_MODE" = vm ] && ip netns add hil-b; then
    ip -n hil-b link set up dev lo
    for ch in vcan0 vcan1; do ip -n hil-b link add dev $ch type vcan && ip -n hil-b link set up dev $ch; done
    sh "$rw/lane-a.sh" & a=$!
    ip netns exec hil-b sh "$rw/lane-b.sh" & b=$!
    wait $a; rc_a=$?; wait $b; rc_b=$?
else
    sh "$rw/lane-a.sh"; rc_a=$?; sh "$rw/lane-b.sh"; rc_b=$?
fi
echo "lane-a=$rc_a lane-b=$rc_b" > "$rw/lanes.status"
[ $rc_a = 0 ] && [ $rc_b = 0 ]
"""


def _run(name: str) -> str:
    """The shell lines of one run of :data:`LANES`."""
    if name == "own_frames":
        return 'python -m tests.hil.own_frames "$rw/own_frames.json" 2> "$rw/own_frames.err" || rc=1\n'
    if name in FAULTS:
        return _FAULT_RUN.format(name=name, flags=_FAULT_FLAGS, inject=FAULTS[name], duration=DURATION)
    if name == "sigterm":
        return _SIGTERM_RUN.format(flags=_FAULT_FLAGS, syncs=SIGTERM_AFTER)
    c = CASES[name]
    return _RUN.format(name=name, channels=" ".join(c.channels), devices=c.commands()[0],
                       controller=c.commands()[1] + ' --state-dir "$rw/state"')


def _lanes(rwdir: Path) -> str:
    """Write each lane's script into ``rwdir``; the script that runs them."""
    assert sorted(n for lane in LANES.values() for n in lane) == sorted(["own_frames", "sigterm", *CASES, *FAULTS])
    for lane, names in LANES.items():
        body = "".join(map(_run, names))
        (rwdir / f"lane-{lane}.sh").write_text('rw="$NLDAMP_HIL_RWDIR"\nrc=0\n' + _HELPERS + body + "exit $rc\n")
    return _MAIN


@dataclass
class HilRun:
    rwdir: Path
    mode: str
    returncode: int
    output: str
    wall_s: float

    def read(self, name: str) -> str:
        path = self.rwdir / name
        assert path.exists(), f"{name} was not written ({self.mode}, exit {self.returncode}):\n{self.output}"
        return path.read_text()


def _numba_env(rwdir: Path) -> dict[str, str]:
    return {"NUMBA_CPU_NAME": "generic", "NUMBA_CACHE_DIR": str(rwdir / "numba-cache")}


@pytest.fixture(scope="module")
def hil(tmp_path_factory: pytest.TempPathFactory) -> HilRun:
    mode = require_vcan(("vcan0", "vcan1"))
    rwdir = tmp_path_factory.mktemp("hil-can")
    env = _numba_env(rwdir)
    # fill the generic numba cache on the host: the plant, controller and supervisor kernels
    for arm in ("paper", "ur5"):
        subprocess.run([sys.executable, "-m", "nldamp.cli", "run", "--arm", arm, "--lockstep", "--ideal", "--duration",
                        "0.02", "--json"], check=True, cwd=REPO, env={**os.environ, **env}, capture_output=True,
                       timeout=300)
    # CI runs it beside other stages (.ci/run): the emulated CPU may get half the machine
    result = run_with_vcan(_lanes(rwdir), timeout=2400.0, rwdir=rwdir, cwd=REPO, mode=mode, env=env)
    files = "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(rwdir.glob("*.err"))
                      if p.stat().st_size) + "".join(f"\n--- {p.name}: {p.read_text()}" for p in rwdir.glob("*.status"))
    output = f"--- stdout\n{result.stdout[-3000:]}\n--- stderr\n{result.stderr[-3000:]}\n{files}"
    return HilRun(rwdir, mode, result.returncode, output, result.wall_s)


def _in_process_metrics(case: Case) -> dict[str, Any]:
    if case.ur5:  # the file's devices on python-can's virtual buses (tests/integration/test_can_ur5.py)
        rig = ur5_rig()
        try:
            robot, sensor = rig.open()
            return spatial_backend_session(UR5_SPEC, UR5_SCENARIO, robot, sensor, rig.clock,
                                           within_drives(UR5_LIMITS, rig.config)).run().to_dict()
        finally:
            rig.close()
    sc = SPEC.scenario() if case.three_drives else Scenario(duration=DURATION)
    if case.three_drives:
        r = robot_rig(case.config(), sc)
    else:
        r = make_rig(case.rate, case.joint_buses, case.sensor_bus, scenario=sc)
    try:
        robot, sensor = r.open()
        session = backend_session(sc, PRESETS["nonlinear_damping"], robot, sensor, r.clock, case.rate, ideal=True,
                                  chain=CHAIN if case.three_drives else None)
        return session.run().to_dict()
    finally:
        r.close()


def test_two_processes_ran_cleanly(hil: HilRun) -> None:
    assert hil.returncode == 0, hil.output


@pytest.mark.parametrize("name", CASES)
def test_the_force_response_is_the_in_process_one(hil: HilRun, name: str) -> None:
    case = CASES[name]
    run = json.loads(hil.read(f"{name}.run.json"))
    assert run["faults"] == [], run["faults"]
    assert run["cycles"] == round(case.duration * case.rate)
    assert run["bus"]["missing_tpdo"] == run["bus"]["missing_ft"] == run["bus"]["malformed"] == 0, run["bus"]
    got, expected = run["metrics"], _in_process_metrics(case)
    assert got["contact_time_s"] == pytest.approx(expected["contact_time_s"], abs=1e-9)
    # the VM runs numba's generic-CPU code: last-bit differences may flip a ‰ rounding now and then
    assert got["overshoot_pct"] == pytest.approx(expected["overshoot_pct"], abs=0.5)
    assert got["settling_time_s"] == pytest.approx(expected["settling_time_s"], abs=1.5 / case.rate)
    # measured by the sensor in two processes whose last bits differ, past the ~200 cycles in which the delay
    # prediction amplifies a ‰ flip: two independent ½-count gauge roundings of up to 0.014 N each on F_n
    assert got["final_force_n"] == pytest.approx(expected["final_force_n"], abs=0.03)
    sim = json.loads(hil.read(f"{name}.sim.out").splitlines()[-1])
    assert all(b["malformed"] == 0 for b in sim.values()) and sim["bus0"]["syncs"] > run["cycles"]


_LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3})#([0-9A-F]*)$")


def _frames(hil: HilRun, name: str, channel: str) -> list[tuple[float, int, str]]:
    frames = []
    for line in hil.read(f"{name}.{channel}.log").splitlines():
        m = _LINE.match(line)
        assert m, f"not a candump -L line with a standard ID: {line!r}"
        assert m[2] == channel
        frames.append((float(m[1]), int(m[3], 16), m[4]))
    return frames


@pytest.mark.parametrize("name", CASES)
def test_candump_shows_the_bus_plans_frame_set_every_cycle(hil: HilRun, name: str) -> None:
    case = CASES[name]
    cfg = case.config()
    plan = cfg.plan([Bus(ch) for ch in case.channels])
    run = json.loads(hil.read(f"{name}.run.json"))
    n = run["cycles"]
    for i, channel in enumerate(case.channels):
        load = plan.bus(channel)
        frames = _frames(hil, name, channel)
        nodes = [j.node for j in cfg.joints if j.bus == i]
        # a bus without drives has no SYNC: its cycle is the sensor's request and answers
        mark = SYNC_ID if nodes else load.cycle_ids[0]
        starts = [k for k, (_, cid, data) in enumerate(frames) if cid == mark and (nodes or data == "")]
        assert len(starts) >= n, (channel, len(starts))
        heartbeats = {HEARTBEAT_BASE + m for m in (*nodes, cfg.master_node)}
        cycle = Counter(load.cycle_ids)
        steady = list(zip(starts[-n - 1:-2], starts[-n:-1], strict=True))  # the force-control cycles
        bad = []
        for a, b in steady:
            ids = Counter(cid for _, cid, _ in frames[a:b] if cid not in heartbeats)
            if ids != cycle:
                bad.append((a, dict(ids - cycle), dict(cycle - ids)))
        assert not bad, f"{channel}: {len(bad)} of {len(steady)} cycles differ from the plan (extra, missing): " \
                        f"{bad[:3]}"
        ids = {cid for _, cid, _ in frames[starts[-n]:starts[-2]]}
        assert ids <= load.expected_ids, (channel, sorted(hex(i) for i in ids - load.expected_ids))
        if nodes:  # our heartbeat every heartbeat_period of (lockstep) time
            ours = [k for k, (_, cid, _) in enumerate(frames) if cid == HEARTBEAT_BASE + cfg.master_node]
            per = round(cfg.heartbeat_period * case.rate)
            gaps = [sum(1 for s in starts if a < s < b) for a, b in pairwise(ours)]
            assert gaps and all(abs(g - per) <= 1 for g in gaps), (channel, gaps)


def test_socketcan_gives_a_socket_its_own_frames_only_when_it_asks(hil: HilRun) -> None:
    got = json.loads(hil.read("own_frames.json"))
    assert got == {"other_got_it": True, "sender_got_it": False, "asking_socket_got_the_senders": True,
                   "asking_socket_got_its_own": True,
                   "receives_own_frames": {"sender": False, "other": False, "asks": True}}, got


def _fault_run(hil: HilRun, name: str) -> tuple[dict[str, Any], dict[str, str]]:
    status = dict(s.split("=") for s in hil.read(f"{name}.status").split())
    return json.loads(hil.read(f"{name}.run.json")), status


def test_a_drive_emcy_stops_the_run_with_the_drives_node_and_code(hil: HilRun) -> None:
    run, status = _fault_run(hil, "emcy")
    assert status == {"run": "1", "sim": "0"}, hil.output  # 1: a fault stopped the arm
    assert len(run["faults"]) == 1, run["faults"]
    fault = run["faults"][0]
    assert fault["code"] == "backend" and fault["joint"] == 1, fault
    assert {k: fault["values"][k] for k in ("kind", "node", "error_code")} == \
        {"kind": "emcy", "node": 2, "error_code": 0x2310}, fault
    assert "EMCY 0x2310" in fault["message"] and run["cycles"] == round(DURATION * 500)
    sim = json.loads(hil.read("emcy.sim.out").splitlines()[-1])
    assert sim["bus0"]["faults"].count("emcy node 2") == 1


def test_can_sim_killed_mid_run_stops_the_arm_then_its_lost_drives_end_the_run(hil: HilRun) -> None:
    run, status = _fault_run(hil, "killed")
    assert status == {"run": "1", "sim": str(128 + signal.SIGKILL)}, hil.output
    assert [f["code"] for f in run["faults"]] == ["joint_stale", "backend"], run["faults"]
    stale, lost = run["faults"]
    assert "old" in stale["message"], stale
    # the SYNC that the EMCY came with is the one the killed devices never answered: 3.5 periods later
    emcy, _ = _fault_run(hil, "emcy")
    assert stale["cycle"] == emcy["faults"][0]["cycle"] + 3
    # then no heartbeat for 150 ms: a drive lost, which ends the run (no reset brings it back)
    assert lost["values"]["kind"] == "heartbeat_lost" and lost["cycle"] > stale["cycle"], lost
    assert run["cycles"] == lost["cycle"] < round(DURATION * 500)  # ended there, not at its duration


def test_figures(hil: HilRun) -> None:
    """Print the cycle time the VM sustained (`-s`)."""
    lines = [f"mode {hil.mode}, total {hil.wall_s:.1f} s"]
    for name, case in CASES.items():
        run = json.loads(hil.read(f"{name}.run.json"))
        t = np.array([ts for ts, cid, _ in _frames(hil, name, case.channels[0]) if cid == SYNC_ID])[-run["cycles"]:]
        dt = np.diff(t) * 1e3
        fields = dict(s.split("=") for s in hil.read(f"{name}.status").split())
        plan = case.config().plan([Bus(ch) for ch in case.channels])
        per_cycle = " | ".join(str(len(b.cycle_ids)) for b in plan.buses)
        lines.append(f"{name}: `nldamp run` {float(fields['end']) - float(fields['start']):.1f} s (imports, set-up, "
                     f"{run['cycles']} cycles); lockstep cycle SYNC to SYNC median {np.median(dt):.2f} ms, p99 "
                     f"{np.percentile(dt, 99):.2f} ms; compute p50 {run['compute_us']['p50']:.0f} µs; "
                     f"{per_cycle} frames per cycle")
        assert np.median(dt) > 0
    print("\n[hil-can] " + "\n[hil-can] ".join(lines))


def test_sigterm_to_a_run_until_stopped_disables_and_resets_the_drives_and_exits_0(hil: HilRun) -> None:
    """`nldamp run --until-stopped` on real SocketCAN, SIGTERM mid-run: every drive's last RPDO1 is disable voltage,
    a SYNC applies it, NMT reset communication to each drive, nothing more from the master; no fault, exit 0."""
    run, status = _fault_run(hil, "sigterm")
    assert status == {"run": "0", "sim": "0"}, hil.output
    assert run["faults"] == [] and run["cycles"] > 0, run
    frames = [can.Message(arbitration_id=cid, data=bytes.fromhex(data)) for _, cid, data in
              _frames(hil, "sigterm", "vcan0")]
    assert sum(m.arbitration_id == SYNC_ID for m in frames) >= SIGTERM_AFTER
    assert_closed(frames, Command.DISABLE_VOLTAGE)
