"""DeviceClock: real time whose ticks are a device's samples (the zenoh backend in real time); TickedClock: real
time with a simulated device's cycle (the in-process simulator in real time)."""

from __future__ import annotations

import threading
import time

import pytest

from nldamp.clock import DeviceClock, TickedClock
from nldamp.errors import ConfigError


def test_now_follows_the_ticks_and_the_wall_between_them_and_never_goes_back() -> None:
    clock = DeviceClock()
    clock.tick(5.0)
    a = clock.now()
    time.sleep(0.002)
    b = clock.now()
    assert 5.0 <= a < b < 5.5
    clock.tick(5.001)  # a tick earlier than the wall estimate: time holds, never steps back
    assert clock.now() >= b
    clock.tick(4.0)  # an old sample: ignored
    assert clock.now() >= b
    assert clock.grid(clock.now()) == 5.001  # the loop's deadlines start on the latest tick


def test_sleep_until_returns_once_the_tick_of_the_deadline_has_come() -> None:
    clock = DeviceClock(patience=1.0)
    clock.tick(1.0)
    woke: list[float] = []

    def loop() -> None:
        clock.sleep_until(1.003)
        woke.append(clock.now())

    t = threading.Thread(target=loop)
    t.start()
    for tick in (1.001, 1.002):
        time.sleep(0.01)
        clock.tick(tick)
        assert not woke  # ticks before the deadline do not wake it
    clock.tick(1.003 - 1e-9)  # float rounding of the same tick time: the deadline's tick
    t.join(timeout=0.5)  # well before its patience of 1 s: woken by the tick, not by giving up
    assert woke


def test_sleep_until_gives_up_when_the_device_falls_silent() -> None:
    clock = DeviceClock(patience=0.02)
    clock.tick(0.0)
    t0 = time.perf_counter()
    clock.sleep_until(0.01)  # no tick comes: it returns, after the deadline plus the patience, no sooner
    assert time.perf_counter() - t0 >= 0.02


def test_a_ticked_clock_starts_the_loop_on_its_next_tick_and_shows_the_device_at_its_latest() -> None:
    clock = TickedClock(1e-3)
    assert clock.grid(0.1234567) == pytest.approx(0.124) and clock.device_time(0.1234567) == pytest.approx(0.123)
    for k in (0, 1, 123, 99_999):  # on a tick, within float rounding: that tick, both ways
        assert clock.grid(k * 1e-3) == k * 1e-3 == clock.device_time(k * 1e-3)
        assert clock.device_time(k * 1e-3 - 1e-12) == k * 1e-3 == clock.grid(k * 1e-3 + 1e-12)
    assert 0.0 <= clock.now() < 1.0  # wall time from its making, as RealTimeClock's
    with pytest.raises(ConfigError, match="tick period"):
        TickedClock(0.0)
