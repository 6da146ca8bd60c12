"""The bus plan (nldamp.hal.can.busplan): worst-case frame lengths, the cyclic frame set and the
load of the cases of docs/can.md (bus budget), checked against numbers computed by hand in the comments.

Hand figures (worst-case stuffing, 3-bit interframe space included), classic CAN at 1 Mbit/s:
  SYNC (0 B) 55, RPDO1/TPDO1 (4 B) 95, TPDO2 (8 B) 135, heartbeat (1 B) 65,
  ATI request (0 B) 55 + answers (8 B) 135 + (6 B) 115 = 305 bits.
  One joint per cycle: 95 + 95 + 135 = 325 bits.
  3 joints + ATI + SYNC: 3·325 + 305 + 55 = 1335 bits per cycle.
  Heartbeats, 100 ms: 65 bits × 10/s per producer.
"""

from __future__ import annotations

import pytest

from nldamp.errors import ConfigError
from nldamp.hal.can.busplan import (
    Bus,
    BusPlan,
    classic_frame_bits,
    fd_frame_bits,
    plan_buses,
)
from nldamp.hal.can.classify import classify
from nldamp.hal.can.frame import Frame, FrameKind

CAN0, CAN1 = Bus("can0"), Bus("can1")
FD0 = Bus("can0", 1_000_000, 5_000_000)
BASE = 0x68
MASTER = 0x7F


def test_classic_frame_bits() -> None:
    # 44 + 8n + 3 + ⌊(34 + 8n − 1)/4⌋; n = 8: 44 + 64 + 3 + 24 = 135 (docs/can.md)
    assert classic_frame_bits(8) == 135
    assert [classic_frame_bits(n) for n in range(9)] == [55, 65, 75, 85, 95, 105, 115, 125, 135]
    assert 1_000_000 // classic_frame_bits(8) == 7407  # "≈ 7,400 frames/s at 1 Mbit/s"
    with pytest.raises(ConfigError, match=r"0\.\.8 data bytes"):
        classic_frame_bits(9)


def test_fd_frame_bits() -> None:
    # n = 8: arbitration 17 + 4 stuff + 12 tail = 33 at the nominal rate; data phase ESI 1 + DLC 4 +
    # 64 + (⌊85/4⌋ − 4 = 17 stuff) + stuff count 4 + CRC 17 + 6 fixed stuff + CRC delimiter 1 = 114
    assert fd_frame_bits(8) == (33, 114)
    # n = 4: 1 + 4 + 32 + (⌊53/4⌋ − 4 = 9) + 4 + 17 + 6 + 1 = 74; n = 0: 1 + 4 + 1 + 4 + 17 + 6 + 1 = 34
    assert fd_frame_bits(4) == (33, 74)
    assert fd_frame_bits(0) == (33, 34)
    # n = 64: CRC 21 with 7 fixed stuff bits; 1 + 4 + 512 + (⌊533/4⌋ − 4 = 129) + 4 + 21 + 7 + 1 = 679
    assert fd_frame_bits(64) == (33, 679)
    with pytest.raises(ConfigError, match="CAN FD frame carries one of"):
        fd_frame_bits(9)


# (name, kwargs of plan_buses, expected loads per bus in %, computed by hand, number of warnings)
CASES = [
    # 1 bus, 500 Hz: 1335 × 500 + 4 × 650 = 670,100 bit/s → 67.01 %
    ("1bus-500Hz", dict(buses=[CAN0], joints=[1, 2, 3], rate_hz=500, ati_base=BASE), {"can0": 67.01}, 0),
    # 1 bus, 400 Hz: 1335 × 400 + 2600 = 536,600 → 53.66 %
    ("1bus-400Hz", dict(buses=[CAN0], joints=[1, 2, 3], rate_hz=400, ati_base=BASE), {"can0": 53.66}, 0),
    # 2 buses, 1 kHz, joints 1, 2 | joint 3 + ATI:
    #   can0: (2·325 + 55) × 1000 + 3 × 650 = 706,950 → 70.695 % (warns: above 70 %)
    #   can1: (325 + 55 + 305) × 1000 + 2 × 650 = 686,300 → 68.63 %
    ("2bus-1kHz", dict(buses=[CAN0, CAN1], joints={1: "can0", 2: "can0", 3: "can1"}, rate_hz=1000,
                       ati_base=BASE, ati_bus="can1"), {"can0": 70.695, "can1": 68.63}, 1),
    # 2 buses, 500 Hz, same split: 352,500 + 1950 → 35.445 %; 342,500 + 1300 → 34.38 %
    ("2bus-500Hz", dict(buses=[CAN0, CAN1], joints={1: "can0", 2: "can0", 3: "can1"}, rate_hz=500,
                        ati_base=BASE, ati_bus="can1"), {"can0": 35.445, "can1": 34.38}, 0),
    # CAN FD 1/5 Mbit/s for the drives, the ATI on its own classic bus, 1 kHz:
    #   per cycle SYNC 33 µs + 34/5 = 39.8, 4-byte PDO 33 + 74/5 = 47.8, TPDO2 33 + 114/5 = 55.8 µs
    #   3 × (47.8 + 47.8 + 55.8) + 39.8 = 494.0 µs; heartbeats 4 × 10 × (33 + 44/5) µs = 1672 µs/s
    #   → 49.4 + 0.1672 = 49.5672 %; the ATI bus: 305 bits × 1000 = 30.5 % (no SYNC, no heartbeats)
    ("fd-1kHz", dict(buses=[FD0, CAN1], joints={1: "can0", 2: "can0", 3: "can0"}, rate_hz=1000,
                     ati_base=BASE, ati_bus="can1"), {"can0": 49.5672, "can1": 30.5}, 0),
    # an FD-tolerant sensor on the same CAN FD bus (its own frames classic): 494.0 + 305 = 799 µs
    #   → 79.9 + 0.1672 = 80.0672 % (warns)
    ("fd-shared-1kHz", dict(buses=[FD0], joints=[1, 2, 3], rate_hz=1000, ati_base=BASE, ati_fd_tolerant=True),
     {"can0": 80.0672}, 1),
]


@pytest.mark.parametrize(("name", "kwargs", "loads", "n_warnings"), CASES,
                         ids=[f"{n}-" + "-".join(f"{b}={v:.1f}%" for b, v in loads.items())
                              for n, _, loads, _ in CASES])
def test_accepted_loads(name: str, kwargs: dict[str, object], loads: dict[str, float], n_warnings: int) -> None:
    plan = plan_buses(**kwargs)  # type: ignore[arg-type]
    print(plan.describe())
    for bus, percent in loads.items():
        assert 100 * plan.bus(bus).load == pytest.approx(percent, abs=1e-6)
    assert len(plan.warnings) == n_warnings
    for w in plan.warnings:
        assert "above 70 %" in w and "lower the rate" in w


@pytest.mark.parametrize(("kwargs", "message"), [
    # docs/can.md: one 1 Mbit/s bus does not carry 3 joints + the F/T sensor at 1 kHz:
    # 1335 × 1000 + 2600 = 1,337,600 bit/s → 133.8 %
    (dict(buses=[CAN0], joints=[1, 2, 3], rate_hz=1000, ati_base=BASE), r"bus can0: worst-case load 133\.8 %"),
    # not even the 3 joints alone: 1030 × 1000 + 2600 → 103.3 %, the sensor on its own bus does not help
    (dict(buses=[CAN0, CAN1], joints={1: "can0", 2: "can0", 3: "can0"}, rate_hz=1000, ati_base=BASE,
          ati_bus="can1"), r"bus can0: worst-case load 103\.3 %"),
    # at 500 kbit/s the 500 Hz set doubles: 667,500 / 500,000 + 2600 / 500,000 → 134.0 %
    (dict(buses=[Bus("can0", 500_000)], joints=[1, 2, 3], rate_hz=500, ati_base=BASE),
     r"bus can0: worst-case load 134\.0 %"),
])
def test_refused_loads(kwargs: dict[str, object], message: str) -> None:
    with pytest.raises(ConfigError, match=message) as info:
        plan_buses(**kwargs)  # type: ignore[arg-type]
    text = str(info.value)
    for fix in ("lower the rate", "split", "bit rate", "above 90 %"):
        assert fix in text


def test_refusal_names_the_rate_that_fits() -> None:
    # 70 % − 0.26 % heartbeats = 0.6974 / 1335 µs per cycle → 522.4 Hz
    with pytest.raises(ConfigError, match="at most 522 Hz"):
        plan_buses([CAN0], [1, 2, 3], 1000, ati_base=BASE)
    assert not plan_buses([CAN0], [1, 2, 3], 522, ati_base=BASE).warnings
    assert plan_buses([CAN0], [1, 2, 3], 523, ati_base=BASE).warnings


def test_allow_overload_turns_the_refusal_into_a_warning() -> None:
    plan = plan_buses([CAN0], [1, 2, 3], 1000, ati_base=BASE, allow_overload=True)
    assert 100 * plan.bus("can0").load == pytest.approx(133.76)
    assert len(plan.warnings) == 1 and "allow_overload" in plan.warnings[0]


def test_expected_ids_per_cycle() -> None:
    load = plan_buses([CAN0], [1, 2, 3], 500, ati_base=BASE).bus("can0")
    assert load.cycle_ids == (0x080, 0x181, 0x281, 0x182, 0x282, 0x183, 0x283, 0x680, 0x680, 0x681,
                              0x201, 0x202, 0x203)
    assert load.cycle_bits == 1335
    rates = load.frame_rates
    assert rates[0x680] == 1000  # request and first answer share the ID: 2 per cycle
    assert rates[0x681] == rates[0x080] == rates[0x203] == 500
    assert rates[0x701] == rates[0x703] == rates[MASTER + 0x700] == pytest.approx(10)
    assert load.expected_ids == frozenset(rates)
    # the sensor's own bus has neither SYNC nor heartbeats
    plan = plan_buses([CAN0, CAN1], {1: "can0"}, 1000, ati_base=BASE, ati_bus="can1")
    assert plan.bus("can1").cycle_ids == (0x680, 0x680, 0x681)
    assert plan.bus("can1").expected_ids == frozenset({0x680, 0x681})


def _plans() -> list[BusPlan]:
    return [plan_buses(**kw) for _, kw, _, _ in CASES]  # type: ignore[arg-type]


def test_every_planned_frame_classifies_as_planned() -> None:
    for plan in _plans():
        for load in plan.buses:
            for f in load.frames:
                got = classify(Frame(f.can_id, bytes(f.dlc)), load.joints, BASE if load.has_sensor else None,
                               master_node=MASTER)
                assert got.kind is f.kind
                if f.kind not in (FrameKind.SYNC, FrameKind.ATI_SG_REQUEST, FrameKind.ATI_SG_EVEN,
                                  FrameKind.ATI_SG_ODD):
                    assert got.node == f.node


def test_ati_refused_on_can_fd_and_on_colliding_ids() -> None:
    with pytest.raises(ConfigError, match="bus can0 is CAN FD, but the ATI Net CAN OEM is a classic CAN device"):
        plan_buses([FD0], [1, 2, 3], 500, ati_base=BASE)
    # base 0x18 → 0x180..0x18F: the TPDO1s of nodes 1..3
    with pytest.raises(ConfigError, match=r"0x181 \(TPDO1 of node 1\).*own bus"):
        plan_buses([CAN0], [1, 2, 3], 500, ati_base=0x18)
    # base 0x70 → 0x700..0x70F: heartbeats
    with pytest.raises(ConfigError, match=r"0x702 \(heartbeat of node 2\)"):
        plan_buses([CAN0], [1, 2, 3], 500, ati_base=0x70)
    # the same base is fine when the sensor has its own bus
    plan = plan_buses([CAN0, CAN1], {1: "can0", 2: "can0", 3: "can0"}, 500, ati_base=0x18, ati_bus="can1")
    assert plan.bus("can1").has_sensor


@pytest.mark.parametrize(("call", "message"), [
    (lambda: plan_buses([CAN0], {1: "can9"}, 500), "bus 'can9', which is not configured"),
    (lambda: plan_buses([CAN0], [0], 500), "node id must be 1..127"),
    (lambda: plan_buses([CAN0], [1, 1], 500), "must be unique"),
    (lambda: plan_buses([CAN0], [MASTER], 500), "not the master's"),
    (lambda: plan_buses([CAN0, CAN1], [1], 500), "name the bus for each device"),
    (lambda: plan_buses([CAN0, CAN1], {1: "can0"}, 500, ati_base=BASE), "ati_bus: name the bus"),
    (lambda: plan_buses([CAN0, Bus("can0")], {1: "can0"}, 500), "unique"),
    (lambda: plan_buses([CAN0], [1], 0), "rate_hz must be > 0"),
    (lambda: plan_buses([CAN0], [1], 500, heartbeat_period=0), "heartbeat_period"),
    (lambda: plan_buses([CAN0], [1], 500, ati_base=0x80), "0x00..0x7F"),
    (lambda: plan_buses([], [1], 500), "at least one bus"),
    (lambda: Bus("can0", 1_000_000, 500_000), "data_bitrate .* must be >= the nominal"),
    (lambda: Bus("can0", 0), "bitrate"),
    (lambda: Bus(""), "name must not be empty"),
])
def test_bad_plans_are_refused(call: object, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        call()  # type: ignore[operator]


def test_describe_names_each_bus() -> None:
    text = plan_buses([CAN0, CAN1], {1: "can0", 2: "can0", 3: "can1"}, 1000, ati_base=BASE,
                      ati_bus="can1").describe()
    assert "can0 (1 Mbit/s classic): 2 joint(s) [1, 2] at 1000 Hz" in text
    assert "can1 (1 Mbit/s classic): 1 joint(s) [3] + ATI sensor" in text
    assert "load 70.7 %" in text and "warning: bus can0" in text
