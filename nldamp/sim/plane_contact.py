"""Contact of a tool with a flat workpiece in space: the planar contact of :mod:`nldamp.sim.contact`
lifted to SE(3), with optional normal damping and regularised Coulomb friction.

The surface is the plane through ``point`` with inward unit normal n (pointing into the workpiece).
With the tool point p, its velocity v, the tool's rotation R (base ← tool) and the tool face's outward
normal a = R · face, the penetration is d = n·(p − point) and::

    d ≤ 0:  F_s = 0                                                          (no contact, no force)
    d > 0:  F_n = max(k_f d + d_f ḋ, 0)                                      (never pulls)
            F   = F_n n + μ F_n v_t / √(|v_t|² + v_ε²),   v_t = v − (n·v) n  (the tool drags the surface along)
            τ   = k_τ θ,   θ the rotation vector (axis·angle) taking n onto a

F_s = (F, τ) is the wrench the tool exerts on the workpiece (base axes, moment about the tool point),
as in eq. 1 (M q̈ + C + G = τ − Jᵀ F_s). θ = angle(n, a) · (n × a)/|n × a| lies in the surface plane
(⟂ n) by construction: a flat tool face pressed on a flat surface resists tilting about the two
in-plane axes and not spinning about n. The couple is conservative: its potential is ½ k_τ |θ|²
(d|θ|/dt = ω·θ/|θ| for a rotating a), so with d_f = μ = 0 the contact stores ½ k_f d² + ½ k_τ |θ|².

The planar law is the special case: n = (cos φ_n, sin φ_n, 0), face = (1, 0, 0) (the planar tool's
x axis), R a rotation by φ about z; then θ = (0, 0, φ − φ_n) for |φ − φ_n| < π, so τ_z = k_τ(φ − φ_n)
(eq. 4) and F = k_f d n (eq. 3). :meth:`PlaneContact.from_workpiece` builds it from a FlatWorkpiece.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike

from nldamp._jit import jit
from nldamp._validate import nonnegative, positive
from nldamp.errors import ConfigError
from nldamp.model.base import Mat, Vec
from nldamp.sim.contact import FlatWorkpiece

__all__ = ["NO_CONTACT", "PARAMS", "PlaneContact", "plane_wrench_into"]

#: length of :meth:`PlaneContact.params`: n (3), point (3), face (3), k_f, d_f, k_τ, μ, v_ε, active
PARAMS = 15
#: the packed parameters of "no workpiece" (the plant without contact: the flag ``active`` is 0)
NO_CONTACT = np.zeros(PARAMS)


@jit
def plane_wrench_into(R: Mat, p: Vec, v: Vec, cp: Vec, out: Vec) -> None:
    """F_s (6,) into ``out`` for tool rotation R, point p and point velocity v; ``cp`` = params()."""
    for k in range(6):
        out[k] = 0.0
    if cp[14] == 0.0:  # no workpiece
        return
    nx, ny, nz = cp[0], cp[1], cp[2]
    d = nx * (p[0] - cp[3]) + ny * (p[1] - cp[4]) + nz * (p[2] - cp[5])
    if d <= 0.0:
        return
    dd = nx * v[0] + ny * v[1] + nz * v[2]
    fn = cp[9] * d + cp[10] * dd
    if fn < 0.0:
        fn = 0.0
    out[0], out[1], out[2] = fn * nx, fn * ny, fn * nz
    mu = cp[12]
    if mu > 0.0:
        tx, ty, tz = v[0] - dd * nx, v[1] - dd * ny, v[2] - dd * nz
        scale = mu * fn / math.sqrt(tx * tx + ty * ty + tz * tz + cp[13] * cp[13])
        out[0] += scale * tx
        out[1] += scale * ty
        out[2] += scale * tz
    k_tau = cp[11]
    if k_tau > 0.0:
        ax = R[0, 0] * cp[6] + R[0, 1] * cp[7] + R[0, 2] * cp[8]  # a = R · face
        ay = R[1, 0] * cp[6] + R[1, 1] * cp[7] + R[1, 2] * cp[8]
        az = R[2, 0] * cp[6] + R[2, 1] * cp[7] + R[2, 2] * cp[8]
        cx, cy, cz = ny * az - nz * ay, nz * ax - nx * az, nx * ay - ny * ax  # n × a
        s = math.sqrt(cx * cx + cy * cy + cz * cz)
        c = nx * ax + ny * ay + nz * az
        if s > 0.0:
            f = k_tau * math.atan2(s, c) / s
            out[3], out[4], out[5] = f * cx, f * cy, f * cz
        elif c < 0.0:
            # a = −n: a half turn about any in-plane axis; take the one n × e_k with the smallest |n_k|
            # so that the choice is deterministic and the axis well defined
            k = 0 if abs(nx) <= abs(ny) and abs(nx) <= abs(nz) else (1 if abs(ny) <= abs(nz) else 2)
            ex, ey, ez = (1.0 if k == 0 else 0.0), (1.0 if k == 1 else 0.0), (1.0 if k == 2 else 0.0)
            ux, uy, uz = ny * ez - nz * ey, nz * ex - nx * ez, nx * ey - ny * ex
            f = k_tau * math.pi / math.sqrt(ux * ux + uy * uy + uz * uz)
            out[3], out[4], out[5] = f * ux, f * uy, f * uz


def _vector3(name: str, value: ArrayLike) -> Vec:
    try:
        arr = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be 3 finite numbers, got {value!r}") from None
    if arr.shape != (3,) or not np.all(np.isfinite(arr)):
        raise ConfigError(f"{name} must be 3 finite numbers, got {value!r}")
    return arr


def _unit(name: str, value: ArrayLike) -> tuple[float, float, float]:
    arr = _vector3(name, value)
    norm = float(np.linalg.norm(arr))
    if not norm > 1e-12:
        raise ConfigError(f"{name} must be a nonzero direction, got {value!r}")
    # a unit vector to rounding is kept bit for bit (the planar law's normal (cos φ_n, sin φ_n) must
    # give the planar forces exactly), anything else is scaled to length 1
    u = arr if abs(norm - 1.0) <= 4 * np.finfo(float).eps else arr / norm
    return float(u[0]), float(u[1]), float(u[2])


@dataclass(frozen=True)
class PlaneContact:
    """A flat workpiece in space (see the module docstring); directions are normalised on construction.

    point: a point of the undeformed surface [m]; normal: inward unit normal (into the workpiece);
    k_f [N/m]; d_f [N s/m] normal damping while touching; k_tau [N m/rad] rotational stiffness about
    the in-plane axes while touching; face: the tool face's outward normal in the TOOL frame;
    mu: Coulomb friction coefficient; v_eps [m/s]: the friction's regularising speed.
    """

    point: tuple[float, float, float]
    normal: tuple[float, float, float]
    k_f: float = 10_000.0
    d_f: float = 0.0
    k_tau: float = 0.0
    face: tuple[float, float, float] = (0.0, 0.0, 1.0)
    mu: float = 0.0
    v_eps: float = 1e-3

    def __post_init__(self) -> None:
        pt = _vector3("contact point", self.point)
        object.__setattr__(self, "point", (float(pt[0]), float(pt[1]), float(pt[2])))
        object.__setattr__(self, "normal", _unit("contact normal", self.normal))
        object.__setattr__(self, "face", _unit("tool face normal", self.face))
        object.__setattr__(self, "k_f", positive("k_f", self.k_f))
        for name in ("d_f", "k_tau", "mu"):
            object.__setattr__(self, name, nonnegative(name, getattr(self, name)))
        object.__setattr__(self, "v_eps", positive("v_eps", self.v_eps))

    @classmethod
    def from_workpiece(cls, wp: FlatWorkpiece) -> PlaneContact:
        """The planar workpiece in the z = 0 plane: normal (cos φ_n, sin φ_n, 0), the tool face along
        the planar tool's x axis; frictionless and undamped as eqs. 2–4."""
        return cls((wp.point[0], wp.point[1], 0.0), (math.cos(wp.normal_angle), math.sin(wp.normal_angle), 0.0),
                   k_f=wp.k_f, k_tau=wp.k_tau, face=(1.0, 0.0, 0.0))

    def params(self) -> Vec:
        """Packed for :func:`plane_wrench_into` (see PARAMS)."""
        return np.array([*self.normal, *self.point, *self.face, self.k_f, self.d_f, self.k_tau, self.mu,
                         self.v_eps, 1.0])

    def wrench(self, R: ArrayLike, p: ArrayLike, v: ArrayLike, w: ArrayLike | None = None) -> Vec:
        """F_s (6,) = (F [N], τ [N m]) for the tool's rotation R (base ← tool), point p [m], point
        velocity v [m/s]; ``w`` (the angular velocity) is accepted for the twist's sake and unused:
        the law has no rotational damping."""
        R = np.ascontiguousarray(R, dtype=float)
        if R.shape != (3, 3) or not np.all(np.isfinite(R)):
            raise ConfigError(f"tool rotation must be a finite 3 × 3 matrix, got {R!r}")
        out = np.empty(6)
        plane_wrench_into(R, _vector3("tool point", p), _vector3("tool velocity", v), self.params(), out)
        if w is not None:
            _vector3("tool angular velocity", w)
        return out

    def penetration(self, p: ArrayLike) -> float:
        """d [m]: positive inside the workpiece."""
        return float(np.dot(self.normal, _vector3("tool point", p) - np.asarray(self.point)))

