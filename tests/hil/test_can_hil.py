"""HIL on real SocketCAN: `nldamp can-sim` and `nldamp run --backend can` as two processes on vcan0,
natively where vcan exists, else in the QEMU VM (tests/hil/vm.py), with candump recording the bus.

Both run in lockstep (the devices' time moves with SYNC, the controller's with its cycles), so the
run is deterministic on any machine, however slow: the force response must be the one the same
configuration gives in-process on python-can's virtual bus, and the recorded bus must carry
exactly the frame set of the bus plan, cycle after cycle. The VM's wall time per cycle is
printed (`-s`) as the cycle time the VM sustains.

Numba kernels are compiled for a generic x86-64 into a cache the host fills first
(NUMBA_CPU_NAME=generic, NUMBA_CACHE_DIR in the rwdir): compiling them under QEMU's emulation
would take minutes.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from collections import Counter
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from nldamp.control import PRESETS
from nldamp.hal.can.busplan import Bus
from nldamp.hal.can.codec import HEARTBEAT_BASE, SYNC_ID
from nldamp.hal.can.config import EXAMPLE_SCALE, CanConfig
from nldamp.sim.scenario import Scenario
from nldamp.sim.session import backend_session
from tests.hil.vm import require_vcan, run_with_vcan
from tests.integration.test_can_backend import make_rig

pytestmark = pytest.mark.hil

REPO = Path(__file__).resolve().parents[2]
RATE = 500.0
DURATION = 0.5

_SCRIPT = """
rw="$NLDAMP_HIL_RWDIR"
candump -L -r 4194304 vcan0 > "$rw/bus.log" 2> "$rw/candump.err" &
dump=$!
nldamp can-sim --channel vcan0 --rate {rate} --lockstep --ideal > "$rw/sim.out" 2> "$rw/sim.err" &
sim=$!
i=0
while ! grep -q ready "$rw/sim.out" 2>/dev/null; do
    sleep 0.1; i=$((i + 1))
    if [ $i -gt 1800 ] || ! kill -0 $sim 2>/dev/null; then echo "can-sim did not start" >> "$rw/sim.err"; break; fi
done
start=$(cat /proc/uptime | cut -d' ' -f1)
nldamp run --backend can --channel vcan0 --rate {rate} --lockstep --ideal --duration {duration} --json \\
    > "$rw/run.json" 2> "$rw/run.err"
rc_run=$?
end=$(cat /proc/uptime | cut -d' ' -f1)
kill -TERM $sim; wait $sim; rc_sim=$?
sleep 0.3; kill -TERM $dump; wait $dump
echo "run=$rc_run sim=$rc_sim start=$start end=$end" > "$rw/status"
[ $rc_run = 0 ] && [ $rc_sim = 0 ]
"""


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
    mode = require_vcan(("vcan0",))
    rwdir = tmp_path_factory.mktemp("hil-can")
    env = _numba_env(rwdir)
    # fill the generic numba cache on the host: the plant, controller and supervisor kernels
    subprocess.run([sys.executable, "-m", "nldamp.cli", "run", "--lockstep", "--ideal", "--duration", "0.02",
                    "--json"], check=True, cwd=REPO, env={**os.environ, **env}, capture_output=True, timeout=300)
    script = _SCRIPT.format(rate=RATE, duration=DURATION)
    result = run_with_vcan(script, timeout=600.0, rwdir=rwdir, cwd=REPO, mode=mode, env=env)
    files = "\n".join(f"--- {n}\n{(rwdir / n).read_text()[-3000:]}" for n in ("sim.err", "run.err", "status")
                      if (rwdir / n).exists())
    output = f"--- stdout\n{result.stdout[-3000:]}\n--- stderr\n{result.stderr[-3000:]}\n{files}"
    return HilRun(rwdir, mode, result.returncode, output, result.wall_s)


def _in_process_metrics() -> dict[str, Any]:
    sc = Scenario(duration=DURATION)
    r = make_rig(RATE, scenario=sc)
    try:
        robot, sensor = r.open()
        session = backend_session(sc, PRESETS["nonlinear_damping"], robot, sensor, r.clock, RATE, ideal=True)
        return session.run().to_dict()
    finally:
        r.close()


def test_two_processes_ran_cleanly(hil: HilRun) -> None:
    assert hil.returncode == 0, hil.output


def test_the_force_response_is_the_in_process_one(hil: HilRun) -> None:
    run = json.loads(hil.read("run.json"))
    assert run["faults"] == [], run["faults"]
    assert run["cycles"] == round(DURATION * RATE)
    assert run["bus"]["missing_tpdo"] == run["bus"]["missing_ft"] == run["bus"]["malformed"] == 0, run["bus"]
    got, expected = run["metrics"], _in_process_metrics()
    assert got["contact_time_s"] == pytest.approx(expected["contact_time_s"], abs=1e-9)
    # the VM runs numba's generic-CPU code: last-bit differences may flip a ‰ rounding now and then
    assert got["overshoot_pct"] == pytest.approx(expected["overshoot_pct"], abs=0.5)
    assert got["settling_time_s"] == pytest.approx(expected["settling_time_s"], abs=1.5 / RATE)
    assert got["final_force_n"] == pytest.approx(expected["final_force_n"], abs=0.01)
    sim = json.loads(hil.read("sim.out").splitlines()[-1])
    assert sim["bus0"]["syncs"] > run["cycles"] and sim["bus0"]["malformed"] == 0


_LINE = re.compile(r"^\((\d+\.\d+)\) (\S+) ([0-9A-F]{3})#([0-9A-F]*)$")


def _frames(hil: HilRun) -> list[tuple[float, int, str]]:
    frames = []
    for line in hil.read("bus.log").splitlines():
        m = _LINE.match(line)
        assert m, f"not a candump -L line with a standard ID: {line!r}"
        frames.append((float(m[1]), int(m[3], 16), m[4]))
    return frames


def test_candump_shows_the_bus_plans_frame_set_every_cycle(hil: HilRun) -> None:
    cfg = CanConfig.make((1, 2, 3), EXAMPLE_SCALE, period=1.0 / RATE)
    load = cfg.plan(Bus("vcan0")).bus("vcan0")
    frames = _frames(hil)
    syncs = [i for i, (_, cid, _) in enumerate(frames) if cid == SYNC_ID]
    run = json.loads(hil.read("run.json"))
    assert len(syncs) >= run["cycles"]
    heartbeats = {HEARTBEAT_BASE + n for n in (1, 2, 3, cfg.master_node)}
    cycle = Counter(load.cycle_ids)
    # the cycles of the force control: every one carries exactly the plan's frames (+ heartbeats)
    steady = list(zip(syncs[-run["cycles"] - 1:-2], syncs[-run["cycles"]:-1], strict=True))
    bad = []
    for a, b in steady:
        ids = Counter(cid for _, cid, _ in frames[a:b] if cid not in heartbeats)
        if ids != cycle:
            bad.append((a, dict(ids - cycle), dict(cycle - ids)))
    assert not bad, f"{len(bad)} of {len(steady)} cycles differ from the plan (extra, missing): {bad[:3]}"
    ids = {cid for _, cid, _ in frames[syncs[-run['cycles']]:syncs[-2]]}
    assert ids <= load.expected_ids, sorted(hex(i) for i in ids - load.expected_ids)
    # heartbeats at the plan's period: ours every heartbeat_period of (lockstep) time = 25 SYNCs
    ours = [i for i, (_, cid, _) in enumerate(frames) if cid == HEARTBEAT_BASE + cfg.master_node]
    per = round(cfg.heartbeat_period * RATE)
    gaps = [sum(1 for s in syncs if a < s < b) for a, b in pairwise(ours)]
    assert gaps and all(abs(g - per) <= 1 for g in gaps), gaps


def test_figures(hil: HilRun) -> None:
    """Print the cycle time the VM sustained (`-s`)."""
    frames = _frames(hil)
    run = json.loads(hil.read("run.json"))
    t = np.array([ts for ts, cid, _ in frames if cid == SYNC_ID])[-run["cycles"]:]
    dt = np.diff(t) * 1e3
    fields = dict(s.split("=") for s in hil.read("status").split())
    per_cycle = len(CanConfig.make((1, 2, 3), EXAMPLE_SCALE, period=1 / RATE).plan(Bus("vcan0")).bus("vcan0").cycle_ids)
    print(f"\n[hil-can] mode {hil.mode}, total {hil.wall_s:.1f} s; `nldamp run` took "
          f"{float(fields['end']) - float(fields['start']):.1f} s (imports, set-up, {run['cycles']} cycles)"
          f"\n[hil-can] lockstep cycle (SYNC to SYNC) in the {hil.mode}: median {np.median(dt):.2f} ms, "
          f"p99 {np.percentile(dt, 99):.2f} ms, max {dt.max():.2f} ms; compute p50 "
          f"{run['compute_us']['p50']:.0f} µs; {per_cycle} frames per cycle")
    assert np.median(dt) > 0
