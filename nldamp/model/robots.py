"""Named arms: the UR5 and the Panda from example-robot-data's URDFs, the paper's planar arm from nldamp's own URDF.

Each :class:`RobotSpec` says where its URDF is, its tool frame, the joints held still (the Panda's fingers) and its
start pose q0; :func:`load_robot` builds the :class:`~nldamp.model.spatial.SpatialArm` through
:meth:`SpatialArm.from_urdf <nldamp.model.spatial.SpatialArm.from_urdf>` — the URDF alone, without the meshes that
``example_robot_data.load`` also reads. At the UR5's and the Panda's q0 the tool points straight down (tool z =
−base z; tests/unit/test_spatial_model.py).

The UR5 and the Panda need the ``robots`` extra (``pip install 'nldamp[robots]'``: example-robot-data and Pinocchio);
the paper's arm needs Pinocchio only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from nldamp.errors import ConfigError, ModelError
from nldamp.model.base import Vec
from nldamp.model.spatial import SpatialArm

__all__ = ["PAPER_ARM_URDF", "ROBOTS", "RobotSpec", "load_robot", "robot_spec"]

#: the paper's planar arm (nldamp.model.planar.PAPER_ARM) as a URDF, shipped with the package
PAPER_ARM_URDF = Path(__file__).with_name("data") / "paper_arm.urdf"

_ERD = "example-robot-data"


@dataclass(frozen=True)
class RobotSpec:
    """A named arm: its URDF, tool frame, locked joints, start pose and gravity.

    ``urdf`` is relative to example-robot-data's robots directory when ``source`` is "example-robot-data", and to
    nldamp/model/data when it is "nldamp". ``gravity`` [m/s²] in the base frame; None: −9.81 along z.
    """

    name: str
    source: str
    urdf: str
    tool_frame: str
    q0: tuple[float, ...]
    lock: tuple[str, ...] = ()
    gravity: tuple[float, float, float] | None = None

    def urdf_path(self) -> Path:
        """The URDF file on this machine; a ModelError when example-robot-data is not installed or lacks it."""
        if self.source == "nldamp":
            return PAPER_ARM_URDF.parent / self.urdf
        try:
            import example_robot_data  # extra robots
        except ImportError as exc:
            raise ModelError(f"robot {self.name!r} comes from {_ERD}, which is not installed: "
                             "pip install 'nldamp[robots]'") from exc
        try:
            root = example_robot_data.getModelPath(self.urdf)
        except OSError as exc:
            raise ModelError(f"robot {self.name!r}: {self.urdf} is not in the installed {_ERD} ({exc})") from exc
        return Path(root) / self.urdf

    def load(self) -> tuple[SpatialArm, Vec]:
        """(the arm, q0 as an array)."""
        arm = SpatialArm.from_urdf(str(self.urdf_path()), self.tool_frame, gravity=self.gravity, lock=self.lock,
                                   name=self.name)
        if len(self.q0) != arm.n_joints:  # a spec out of step with its URDF: say so, never pad or cut q0
            raise ModelError(f"robot {self.name!r}: q0 has {len(self.q0)} values for {arm.n_joints} joints")
        return arm, np.array(self.q0, dtype=float)


_PI = math.pi

#: the named robots; q0 of the UR5 and the Panda has the tool pointing down, the paper's is its study's start
ROBOTS: dict[str, RobotSpec] = {
    "ur5": RobotSpec("ur5", _ERD, "ur_description/urdf/ur5_robot.urdf", "tool0",
                     q0=(0.0, -_PI / 2, _PI / 2, -_PI / 2, -_PI / 2, 0.0)),
    # the two fingers are locked at their neutral value (closed): the controller moves the seven arm joints
    "panda": RobotSpec("panda", _ERD, "panda_description/urdf/panda.urdf", "panda_hand_tcp",
                       q0=(0.0, -_PI / 4, 0.0, -3 * _PI / 4, 0.0, _PI / 2, _PI / 4),
                       lock=("panda_finger_joint1", "panda_finger_joint2")),
    # the planar arm through the SE(3) path: gravity along −y as in nldamp.model.planar; q0 as nldamp.sim.scenario
    "paper": RobotSpec("paper", "nldamp", PAPER_ARM_URDF.name, "tool", q0=(0.3, 0.9, 0.6),
                       gravity=(0.0, -9.81, 0.0)),
}


def robot_spec(name: str) -> RobotSpec:
    """The spec of a named robot; a ConfigError listing the choices for any other name."""
    spec = ROBOTS.get(name) if isinstance(name, str) else None
    if spec is None:
        raise ConfigError(f"unknown robot {name!r}: choose one of {', '.join(sorted(ROBOTS))}")
    return spec


def load_robot(name: str) -> tuple[SpatialArm, Vec]:
    """(the named robot as a SpatialArm, its start pose q0)."""
    return robot_spec(name).load()
