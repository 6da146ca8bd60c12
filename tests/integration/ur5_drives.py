"""The UR5 on CAN (tests/integration/ur5_drives.toml), as the config file says it: the run's spec, the master's
:class:`~nldamp.hal.can.config.CanConfig`. Used by tests/integration/test_can_ur5.py and tests/hil/test_can_hil.py
(so it imports no pytest)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from nldamp.app.config import load
from nldamp.hal.can.config import CanConfig

FILE = Path(__file__).with_name("ur5_drives.toml")
SPEC = load(FILE).spec
RATE = SPEC.loop.rate
assert RATE is not None


def robot_config(period: float = 1.0 / RATE, **options: object) -> CanConfig:
    """The master's description of the robot (lockstep: a long response timeout, which only a lost frame waits
    for; short SDO timeouts, which only a refused set-up waits for)."""
    return replace(SPEC.can_config(period), sdo_timeout=0.2, **options)  # type: ignore[arg-type]
