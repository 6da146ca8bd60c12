"""A bare Zenoh put/subscribe ping-pong between two Python processes, for bench/zenoh_realtime.py:

    python bench/_pingpong.py pong ENDPOINT          (answers every ping with a pong of the state's size)
    python bench/_pingpong.py ping ENDPOINT N        (prints the N round trips [s] as JSON)

The reference the real-time path is measured against in the same run: the publishers are the path's own
(nldamp.hal.zenoh.wire.realtime_publisher: express, top priority, dropped rather than queued), the payloads its
sizes (a 3-joint State, 128 bytes, and Step, 48), each side a Python callback; the pinging side waits on a
threading.Event the callback sets, as the loop waits on the device clock's condition. One ping every 1 ms.
"""

from __future__ import annotations

import json
import sys
import threading
import time

from nldamp.hal.zenoh.session import open_session
from nldamp.hal.zenoh.wire import realtime_publisher

STATE_BYTES, STEP_BYTES = 128, 48


def pong(endpoint: str) -> None:
    s = open_session(listen=endpoint)
    pub = realtime_publisher(s, "bench/pong")
    reply = bytes(STEP_BYTES)
    sub = s.declare_subscriber("bench/ping", lambda sample: pub.put(reply))
    print("ready", flush=True)
    sys.stdin.read()
    sub.undeclare()  # type: ignore[no-untyped-call]


def ping(endpoint: str, n: int) -> list[float]:
    s = open_session(connect=endpoint)
    got = threading.Event()
    sub = s.declare_subscriber("bench/pong", lambda sample: got.set())
    pub = realtime_publisher(s, "bench/ping")
    payload = bytes(STATE_BYTES)
    out: list[float] = []
    for i in range(n + 200):  # the route, then warm: the first 200 are not kept
        got.clear()
        t0 = time.perf_counter()
        pub.put(payload)
        if got.wait(0.1) and i >= 200:
            out.append(time.perf_counter() - t0)
        time.sleep(max(0.0, t0 + 1e-3 - time.perf_counter()))
    sub.undeclare()  # type: ignore[no-untyped-call]
    s.close()  # type: ignore[no-untyped-call]
    return out


if __name__ == "__main__":
    if sys.argv[1] == "pong":
        pong(sys.argv[2])
    else:
        print(json.dumps(ping(sys.argv[2], int(sys.argv[3]))))
