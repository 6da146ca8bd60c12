"""The interface every arm model offers to the controller and the simulator."""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np

from nldamp.types import Mat, Vec

__all__ = ["ArmModel", "DynamicsTerms", "Mat", "Vec"]


@dataclass(frozen=True, slots=True)
class DynamicsTerms:
    """Everything the computed-torque law needs at one state, from one model evaluation.

    Task space is the tool pose p_e = (x, y, φ) in the base frame [m, m, rad].
    """

    pose: Vec        #: p_e [m, m, rad]
    jacobian: Mat    #: J(q), task × joints; ṗ_e = J q̇
    jdot_qdot: Vec   #: J̇(q, q̇) q̇ [m/s², m/s², rad/s²]
    mass: Mat        #: M(q) [kg m²], symmetric positive definite
    coriolis: Vec    #: C(q, q̇), the vector of eq. 1 [N m]
    gravity: Vec     #: G(q) [N m]


@runtime_checkable
class ArmModel(Protocol):
    """Kinematics and rigid-body dynamics of an arm, eq. 1: M q̈ + C + G = τ − Jᵀ F_s."""

    @property
    def n_joints(self) -> int: ...

    @property
    def task_dim(self) -> int: ...

    def pose(self, q: Vec) -> Vec:
        """Tool pose p_e in the base frame."""
        ...

    def jacobian(self, q: Vec) -> Mat:
        """Task Jacobian J(q) (rows x, y, φ)."""
        ...

    def jdot_qdot(self, q: Vec, qd: Vec) -> Vec:
        """J̇(q, q̇) q̇, the task acceleration at q̈ = 0."""
        ...

    def mass_matrix(self, q: Vec) -> Mat:
        """Joint-space inertia M(q)."""
        ...

    def coriolis(self, q: Vec, qd: Vec) -> Vec:
        """Centrifugal and Coriolis torques C(q, q̇) (a vector, eq. 1)."""
        ...

    def gravity(self, q: Vec) -> Vec:
        """Gravity torques G(q)."""
        ...

    def terms(self, q: Vec, qd: Vec) -> DynamicsTerms:
        """All of the above at once, as cheaply as the model allows."""
        ...


class TermsModel(ABC):
    """Base for models that compute everything in :meth:`terms`: the single-term accessors of
    :class:`ArmModel` follow from it (at q̇ = 0 where the term does not depend on q̇)."""

    @property
    @abstractmethod
    def n_joints(self) -> int: ...

    @abstractmethod
    def terms(self, q: Vec, qd: Vec) -> DynamicsTerms: ...

    def _at_rest(self, q: Vec) -> DynamicsTerms:
        return self.terms(q, np.zeros(self.n_joints))

    def pose(self, q: Vec) -> Vec:
        return self._at_rest(q).pose

    def jacobian(self, q: Vec) -> Mat:
        return self._at_rest(q).jacobian

    def jdot_qdot(self, q: Vec, qd: Vec) -> Vec:
        return self.terms(q, qd).jdot_qdot

    def mass_matrix(self, q: Vec) -> Mat:
        return self._at_rest(q).mass

    def coriolis(self, q: Vec, qd: Vec) -> Vec:
        return self.terms(q, qd).coriolis

    def gravity(self, q: Vec) -> Vec:
        return self._at_rest(q).gravity
