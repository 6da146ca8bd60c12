"""The robot whose drives differ, as a description both sides are built from: the master's
:class:`~nldamp.hal.can.config.CanConfig` and the simulated devices (``config_devices``), with the
sensor's mounting and tool. Used by tests/integration/test_can_robot.py and, inside the VM, by
tests/hil/three_drives.py (so it imports no pytest).
"""

from __future__ import annotations

import math

from nldamp.ft.chain import ChainParams
from nldamp.ft.frames import SensorMounting, ToolLoad
from nldamp.hal.can.config import CanConfig, CanJoint
from nldamp.hal.can.scaling import JointScale

RATE = 500.0
#: three different drives; joint 1 carries the impact (up to 6.8 kN m: only 300 N m rated has the
#: INT16 ‰ range for it), joint 3 the least, so it gets the coarsest encoder
JOINTS = (
    CanJoint(1, JointScale(rated_torque=300.0, counts_per_rev=2**20, gear_ratio=100.0, offset=-0.25), name="shoulder"),
    CanJoint(2, JointScale(rated_torque=150.0, counts_per_rev=2**17, gear_ratio=50.0, direction=-1), name="elbow"),
    CanJoint(3, JointScale(rated_torque=50.0, counts_per_rev=4096, gear_ratio=160.0, offset=0.5), name="wrist"),
)
#: the sensor rotated 90° about z, 5 cm back from the tool point toward the flange; a 1.2 kg tool
#: with its centre of mass halfway to the tip
MOUNTING = SensorMounting.planar(math.pi / 2, (-0.05, 0.0))
TOOL = ToolLoad(mass=1.2, com=(0.0, -0.025, 0.0))
CHAIN = ChainParams(MOUNTING, TOOL)


def robot_config(period: float = 1.0 / RATE, **options: object) -> CanConfig:
    """The master's description of the robot (lockstep: a long response timeout, which only a
    lost frame waits for)."""
    given: dict[str, object] = {"response_timeout": 1.0, "sdo_timeout": 0.2, **options}
    return CanConfig(JOINTS, period=period, **given)  # type: ignore[arg-type]
