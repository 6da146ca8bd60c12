"""The in-process real-time run with the Zenoh simulator's actuation, for bench/zenoh_realtime.py:

    python bench/_inproc.py RATE DURATION [--rt]

the paper scenario (exact sensor) through the in-process backend in real time, each torque acting one period after
the state it answers (``SimRobot.actuation_delay`` 1, predicted over by the loop) — as `nldamp sim --realtime` applies
a command at its next tick and a CiA 402 drive at its next SYNC. `nldamp run --backend sim` has no such delay; this
is the in-process run that Zenoh's overshoot and settling are held against. Prints what `nldamp run --json` does
(the loop's summary and the metrics); --rt: SCHED_FIFO for the loop's thread once the session is open, as
`nldamp run --rt`.
"""

from __future__ import annotations

import json
import sys

from nldamp.app.build import sim_session
from nldamp.control import PRESETS
from nldamp.runtime.realtime import configure_realtime
from nldamp.sim.scenario import Scenario


def main() -> None:
    rate, duration = float(sys.argv[1]), float(sys.argv[2])
    session = sim_session(Scenario(duration=duration), PRESETS["nonlinear_damping"], rate, lockstep=False, ideal=True)
    if "--rt" in sys.argv[3:]:
        configure_realtime()
    session.loop.robot.actuation_delay = 1  # (before the run: the enable fills the delay with the holding torque)
    try:
        metrics = session.run()
    finally:
        session.close()
    print(json.dumps({**session.loop.report.summary(), "metrics": metrics.to_dict()}))


if __name__ == "__main__":
    main()
