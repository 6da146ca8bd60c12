"""What the control loop needs of a force controller, whatever its task: :class:`TaskController`.

The loop (nldamp/runtime/loop.py) runs one controller per period on any backend. The planar
:class:`~nldamp.control.controller.ForceController` (task (F_x, F_y, τ_z), three axes) and the SE(3)
:class:`~nldamp.control.spatial.SpatialForceController` (six axes) differ in their model's terms and in their
output; the loop sees both through this one interface (the adapters are in nldamp/runtime/tasks.py, where the
F/T frames are at hand):

- ``period`` [s]; ``task_dim``, the length of F_r and of the measured task wrench; ``components``, which of the
  base-frame 6-D wrench about the tool point (F_x, F_y, F_z, τ_x, τ_y, τ_z) the F/T chain selects for it;
  ``force_axes``, the axes of F_r that are force-controlled (a reference must be 0 on the others);
- :meth:`TaskController.evaluate` the model at (q, q̇) once per cycle: the tool pose (R, p) the F/T chain needs,
  M for the state prediction, G (computed when first read: only holding and the safe stop read it);
- :meth:`TaskController.reference_of`: the reference that equals a measured wrench (the ramp of F_r starts
  there, bumpless);
- :meth:`TaskController.reset` and :meth:`TaskController.step`, whose output carries τ, α, whether the inverse
  was damped, ρ and the reference pose p_r (``task_dim`` values each, for the cycle's record).
"""

from __future__ import annotations

from typing import Protocol

from nldamp.model.base import Mat, Vec


class TaskTerms(Protocol):
    """The model at one state, as the loop reads it."""

    @property
    def rotation(self) -> Mat:
        """R_base_tool (3, 3)."""
        ...

    @property
    def position(self) -> Vec:
        """p_base_tool (3,) [m]."""
        ...

    @property
    def mass(self) -> Mat:
        """M(q) (n, n)."""
        ...

    @property
    def gravity(self) -> Vec:
        """G(q) [N m]."""
        ...


class TaskOutput(Protocol):
    """One period's decision, as the loop writes and records it."""

    @property
    def tau(self) -> Vec: ...

    @property
    def alpha(self) -> Vec | None: ...

    @property
    def damped(self) -> bool: ...

    @property
    def rho(self) -> Vec:
        """ρ per task axis (``task_dim``)."""
        ...

    @property
    def p_r(self) -> Vec:
        """The reference pose tracked this period (``task_dim`` values)."""
        ...


class TaskController(Protocol):
    """A force controller the loop can run; see the module docstring."""

    @property
    def period(self) -> float: ...

    @property
    def task_dim(self) -> int: ...

    @property
    def components(self) -> tuple[int, ...]: ...

    @property
    def force_axes(self) -> tuple[bool, ...]:
        """Per axis of F_r: whether it is force-controlled (F_r must be 0 on the others)."""
        ...

    def evaluate(self, q: Vec, qd: Vec) -> TaskTerms: ...

    def tool_pose(self, q: Vec) -> tuple[Mat, Vec]:
        """(R_base_tool, p_base_tool) at q."""
        ...

    def reference_of(self, f_meas: Vec) -> Vec:
        """The force reference (F_r's axes) equal to the measured task wrench ``f_meas`` where F_r can be set."""
        ...

    def reset(self, q: Vec, qd: Vec) -> None: ...

    def step(self, q: Vec, qd: Vec, f_meas: Vec, f_ref: Vec, terms: TaskTerms,
             f_rate: Vec | None = None) -> TaskOutput: ...
