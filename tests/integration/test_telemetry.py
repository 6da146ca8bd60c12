"""Telemetry over Zenoh (nldamp.remote.telemetry) on real loopback sessions."""

from __future__ import annotations

import threading
import time

import numpy as np
import pytest

from nldamp.app.build import sim_session
from nldamp.control import PRESETS
from nldamp.hal.zenoh.session import open_session
from nldamp.hal.zenoh.wire import ZenohError
from nldamp.remote.telemetry import TelemetryPublisher, decode_telemetry, encode_telemetry, telemetry_key
from nldamp.sim.scenario import Scenario
from tests.integration._zenoh import listen_session


def test_a_cycle_row_round_trips_and_bad_samples_are_refused() -> None:
    session = sim_session(Scenario(duration=0.05), PRESETS["nonlinear_damping"], 1000.0)
    rows: list[np.void] = []
    session.loop.observer = lambda r: rows.append(r.copy())
    session.run()
    for row in (rows[0], rows[-1]):
        got = decode_telemetry(encode_telemetry(row))
        assert got["cycle"] == row["cycle"] and got["state"] == row["state"] and got["ft"] == row["ft"]
        for name in ("q", "qd", "f_raw", "f_meas", "f_ref", "rho", "p_r", "tau"):
            assert np.array_equal(got[name], row[name], equal_nan=True), name
    data = encode_telemetry(rows[-1])
    for bad in (data[:20], b"X" + data[1:], data + b"\0"):
        with pytest.raises(ZenohError):
            decode_telemetry(bad)


class _Collect:
    def __init__(self, delay: float = 0.0) -> None:
        self.samples: list[dict[str, object]] = []
        self.delay = delay
        self.lock = threading.Lock()

    def __call__(self, sample: object) -> None:
        if self.delay:
            time.sleep(self.delay)
        with self.lock:
            self.samples.append(decode_telemetry(sample.payload.to_bytes()))  # type: ignore[attr-defined]


def _pair() -> tuple[object, object]:
    pub, ep = listen_session()
    sub = open_session(connect=ep)
    return pub, sub


def test_decimated_telemetry_reaches_a_subscriber() -> None:
    pub_s, sub_s = _pair()
    got = _Collect()
    sub = sub_s.declare_subscriber(telemetry_key("arm"), got)  # type: ignore[attr-defined]
    try:
        time.sleep(0.5)  # the subscription reaches the publisher's session
        session = sim_session(Scenario(duration=0.3), PRESETS["nonlinear_damping"], 1000.0)
        pub = TelemetryPublisher(pub_s, "arm", decimation=10)  # type: ignore[arg-type]
        session.loop.observer = pub
        session.run()
        pub.close()
        deadline = time.monotonic() + 5.0
        while len(got.samples) < pub.published and time.monotonic() < deadline:
            time.sleep(0.05)
        assert pub.published == 30
        cycles = [s["cycle"] for s in got.samples]
        assert cycles == list(range(10, 301, 10))
        assert got.samples[-1]["state"] == "running" and np.all(np.isfinite(got.samples[-1]["tau"]))  # type: ignore[arg-type]
    finally:
        sub.undeclare()
        sub_s.close()  # type: ignore[attr-defined]
        pub_s.close()  # type: ignore[attr-defined]


def test_a_slow_subscriber_never_holds_the_loop_back() -> None:
    """Every cycle published to a subscriber that takes 20 ms per sample: the loop runs through
    (a blocking put would take ≥ 40 s here) and publishes every sample; the subscriber gets some."""
    pub_s, sub_s = _pair()
    slow = _Collect(delay=0.02)
    sub = sub_s.declare_subscriber(telemetry_key("arm"), slow)  # type: ignore[attr-defined]
    try:
        time.sleep(0.5)
        session = sim_session(Scenario(duration=2.0), PRESETS["nonlinear_damping"], 1000.0)
        pub = TelemetryPublisher(pub_s, "arm")  # type: ignore[arg-type]
        session.loop.observer = pub
        session.run()
        pub.close()
        assert pub.published == session.loop.report.cycles == 2000
        assert not session.loop.report.faults
        time.sleep(0.2)
        assert 0 < len(slow.samples) < pub.published
    finally:
        sub.undeclare()
        sub_s.close()  # type: ignore[attr-defined]
        pub_s.close()  # type: ignore[attr-defined]
