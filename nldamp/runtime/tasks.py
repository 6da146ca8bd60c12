"""The two force controllers as the loop's :class:`~nldamp.control.task.TaskController`.

:class:`PlanarTask` runs the planar :class:`~nldamp.control.controller.ForceController` exactly as the loop always
has (the same calls on the same numbers: the planar runs stay bit-identical); :class:`SpatialTask` runs the SE(3)
:class:`~nldamp.control.spatial.SpatialForceController` on a :class:`~nldamp.model.spatial.SpatialArm`: the
6-D wrench, F_r in the task frame's axes (0 on the axes that are not FORCE), ρ in task axes, and as p_r the
reference position [m] and the reference orientation's rotation vector log(R_r) [rad], base axes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from nldamp._jit import jit
from nldamp.control.controller import ControlOutput, ForceController
from nldamp.control.se3 import log3
from nldamp.control.spatial import AxisMode, SpatialForceController, SpatialOutput
from nldamp.control.task import TaskController, TaskTerms
from nldamp.errors import ConfigError
from nldamp.ft.frames import PLANAR_COMPONENTS, _planar_tool_pose, planar_tool_pose
from nldamp.model.base import DynamicsTerms, Mat, Vec
from nldamp.model.planar import PlanarArm, planar_terms
from nldamp.model.spatial import SpatialArm, SpatialTerms

#: the 6-D wrench, every component (F_x, F_y, F_z, τ_x, τ_y, τ_z)
SPATIAL_COMPONENTS = (0, 1, 2, 3, 4, 5)


@dataclass(frozen=True, slots=True)
class PlanarTerms:
    """The planar model's terms and the tool pose the F/T chain needs."""

    terms: DynamicsTerms
    rotation: Mat
    position: Vec

    @property
    def mass(self) -> Mat:
        return self.terms.mass

    @property
    def gravity(self) -> Vec:
        return self.terms.gravity


class PlanarTask:
    """The planar controller (task (F_x, F_y, τ_z) in the base frame)."""

    task_dim = 3
    components = PLANAR_COMPONENTS
    force_axes = (True, True, True)

    def __init__(self, controller: ForceController) -> None:
        if controller.model.task_dim != 3:
            raise ConfigError(f"the planar loop runs a 3-axis task (F_x, F_y, τ_z), not {controller.model.task_dim}")
        self.controller = controller
        self.period = controller.period
        self.model = controller.model
        #: the closed-form arm's parameters, for the model and the tool pose in one compiled call (None: another model)
        self._arm = None if type(self.model) is not PlanarArm else (
            np.array(self.model.masses, dtype=float), np.array(self.model.lengths, dtype=float),
            float(self.model.gravity_accel))

    def evaluate(self, q: Vec, qd: Vec) -> PlanarTerms:
        if self._arm is None:
            terms = self.model.terms(q, qd)
            R, p = planar_tool_pose(terms.pose)
            return PlanarTerms(terms, R, p)
        masses, lengths, g = self._arm
        qv, qdv = np.ascontiguousarray(q, dtype=float), np.ascontiguousarray(qd, dtype=float)
        if qv.shape != masses.shape or qdv.shape != masses.shape:
            raise ConfigError(f"expected {masses.shape[0]} joint values, got shapes {qv.shape} and {qdv.shape}")
        pose, J, jdqd, M, C, G, R, p = _planar_evaluate(qv, qdv, masses, lengths, g)
        return PlanarTerms(DynamicsTerms(pose, J, jdqd, M, C, G), R, p)

    def tool_pose(self, q: Vec) -> tuple[Mat, Vec]:
        return planar_tool_pose(self.model.pose(q))

    def reference_of(self, f_meas: Vec) -> Vec:
        return f_meas

    def reset(self, q: Vec, qd: Vec) -> None:
        self.controller.reset(q, qd)

    def step(self, q: Vec, qd: Vec, f_meas: Vec, f_ref: Vec, terms: TaskTerms,
             f_rate: Vec | None = None) -> ControlOutput:
        if not isinstance(terms, PlanarTerms):
            raise ConfigError(f"the planar controller steps on its own terms (evaluate()), got {type(terms).__name__}")
        return self.controller.step(q, qd, f_meas, f_ref, terms.terms, f_rate=f_rate)


class SpatialTerms6:
    """A :class:`~nldamp.model.spatial.SpatialTerms` with G(q) computed when first read."""

    __slots__ = ("_g", "_q", "arm", "terms")

    def __init__(self, terms: SpatialTerms, arm: SpatialArm, q: Vec) -> None:
        self.terms, self.arm, self._q = terms, arm, q
        self._g: Vec | None = None

    @property
    def rotation(self) -> Mat:
        return self.terms.rotation

    @property
    def position(self) -> Vec:
        return self.terms.position

    @property
    def mass(self) -> Mat:
        return self.terms.mass

    @property
    def gravity(self) -> Vec:
        if self._g is None:
            self._g = self.arm.gravity(self._q)
        return self._g


class SpatialStep:
    """The SE(3) step's output with the loop's p_r: (p_r [m], log(R_r) [rad]), base axes — computed when read
    (the cycle's record, after the compute time is taken)."""

    __slots__ = ("out",)

    def __init__(self, out: SpatialOutput) -> None:
        self.out = out

    @property
    def tau(self) -> Vec:
        return self.out.tau

    @property
    def alpha(self) -> Vec:
        return self.out.alpha

    @property
    def damped(self) -> bool:
        return self.out.damped

    @property
    def rho(self) -> Vec:
        return self.out.rho

    @property
    def p_r(self) -> Vec:
        return np.concatenate([self.out.p_r, log3(np.ascontiguousarray(self.out.R_r))])


class SpatialTask:
    """The SE(3) controller: the measured wrench F_s (6,) in base axes, F_r (6,) in task axes."""

    task_dim = 6
    components = SPATIAL_COMPONENTS

    def __init__(self, controller: SpatialForceController) -> None:
        self.controller = controller
        self.period = controller.period
        self.model = controller.model
        self._rt = controller.task.rotation.T
        self.force_axes = tuple(m is AxisMode.FORCE for m in controller.modes)
        self._force = np.array(self.force_axes)

    def evaluate(self, q: Vec, qd: Vec) -> SpatialTerms6:
        return SpatialTerms6(self.model.terms(q, qd), self.model, q)

    def tool_pose(self, q: Vec) -> tuple[Mat, Vec]:
        return self.model.tool_pose(q)

    def reference_of(self, f_meas: Vec) -> Vec:
        """T F_s on the FORCE axes, 0 elsewhere (the controller takes no F_r on the other axes)."""
        f = np.asarray(f_meas, dtype=float)
        task = np.concatenate([self._rt @ f[:3], self._rt @ f[3:]])
        return np.where(self._force, task, 0.0)

    def reset(self, q: Vec, qd: Vec) -> None:
        self.controller.reset(q, qd)

    def step(self, q: Vec, qd: Vec, f_meas: Vec, f_ref: Vec, terms: TaskTerms,
             f_rate: Vec | None = None) -> SpatialStep:
        if not isinstance(terms, SpatialTerms6):
            raise ConfigError(f"the SE(3) controller steps on its own terms (evaluate()), got {type(terms).__name__}")
        return SpatialStep(self.controller.step(q, qd, f_meas, f_ref, terms.terms, f_rate=f_rate))


@jit
def _planar_evaluate(q: Vec, qd: Vec, masses: Vec, lengths: Vec,
                     g: float) -> tuple[Vec, Mat, Vec, Mat, Vec, Vec, Mat, Vec]:
    """The planar arm's terms (pose, J, J̇q̇, M, C, G) and its tool pose (R, p) in one compiled call: the same
    kernels as ``PlanarArm.terms`` and :func:`~nldamp.ft.frames.planar_tool_pose`."""
    pose, J, jdqd, M, C, G = planar_terms(q, qd, masses, lengths, g)
    R, p = _planar_tool_pose(pose[0], pose[1], pose[2])
    return pose, J, jdqd, M, C, G, R, p


def task_controller(controller: ForceController | SpatialForceController | TaskController) -> TaskController:
    """The loop's view of ``controller`` (a TaskController already is one)."""
    if isinstance(controller, ForceController):
        return PlanarTask(controller)
    if isinstance(controller, SpatialForceController):
        return SpatialTask(controller)
    return controller
