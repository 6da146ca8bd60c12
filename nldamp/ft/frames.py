"""Frames of the F/T chain: sensor mounting, tool load and gravity, wrench transforms; pure computation, no I/O.

One raw sensor sample becomes the task wrench F_s of eq. 1 in five steps, in this order:

1. bias: w ← w_raw − b, in the sensor frame (b from :meth:`~nldamp.ft.chain.WrenchChain.tare` or the config);
2. tool gravity: w ← w − w_g(R_base_sensor), what an unloaded sensor reads with the tool hanging
   below it (:func:`gravity_reading`), so a sensor touching nothing reads zero at every pose;
3. frame: force rotated to the base frame, torque rotated and moved from the sensor origin to the
   tool point, τ_at_tool = τ_at_sensor + (p_sensor − p_tool) × F (all in the base frame);
4. selection of the task components (default (F_x, F_y, τ_z): indices (0, 1, 5));
5. a filter (:class:`~nldamp.ft.filters.WrenchKalman`, or the :class:`~nldamp.ft.filters.LowPass` baseline)
   with an outlier gate.

Sign convention (the backends must deliver it; the ATI backend flips signs if its raw data
differ): a sample is the wrench the robot applies to the tool through the sensor, expressed in
the sensor frame about the sensor origin. In quasi-static equilibrium that is
F_s − W_tool, F_s being the wrench the tool exerts on the environment (eq. 1, as in
:mod:`nldamp.sim.contact`) and W_tool the tool's weight; an unloaded sensor therefore reads −W_tool
(it holds the tool up), and the chain's output is F_s itself, with no sign flip.

Frames: ``R_a_b`` rotates vectors of frame b into frame a, ``p_a_b`` is the origin of b in a [m].
The tool frame's origin is the tool point (the tip of the planar arm, pose (x, y, φ)).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from nldamp._jit import jit
from nldamp._validate import axis_vector
from nldamp.errors import ConfigError
from nldamp.model.base import Mat, Vec

#: gravitational acceleration of the planar arm's base frame [m/s²] (gravity along −y, as the arm)
GRAVITY_BASE = (0.0, -9.81, 0.0)

#: the components of the 6-D base-frame wrench the planar task uses: F_x, F_y, τ_z
PLANAR_COMPONENTS = (0, 1, 5)

_ROTATION_TOL = 1e-6


def _readonly(a: NDArray[np.float64]) -> NDArray[np.float64]:
    a.setflags(write=False)
    return a


def _matrix3(name: str, value: ArrayLike) -> Mat:
    try:
        R = np.array(value, dtype=float)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a 3×3 rotation matrix, got {value!r}") from None
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        raise ConfigError(f"{name} must be a finite 3×3 rotation matrix, got {R.tolist()}")
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    det = float(np.linalg.det(R))
    if err > _ROTATION_TOL or det <= 0.0:
        raise ConfigError(f"{name} must be a rotation (orthonormal, det +1): max |RᵀR − I| = "
                          f"{err:.3g} (allowed ≤ {_ROTATION_TOL:g}), det = {det:.6g}")
    return _readonly(R)


@jit
def _planar_tool_pose(x: float, y: float, phi: float) -> tuple[Mat, Vec]:
    c, s = math.cos(phi), math.sin(phi)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    return R, np.array([x, y, 0.0])


def planar_tool_pose(pose: ArrayLike) -> tuple[Mat, Vec]:
    """(R_base_tool, p_base_tool) of a planar tool pose (x [m], y [m], φ [rad]); z = 0."""
    p = np.asarray(pose, dtype=float)
    R, t = _planar_tool_pose(float(p[0]), float(p[1]), float(p[2]))
    return R, t


# --------------------------------------------------------------------------------------------
# parameters of the chain


@dataclass(frozen=True, eq=False)
class SensorMounting:
    """Where the sensor sits on the tool: the sensor frame expressed in the tool frame.

    R_tool_sensor: rotation (3×3, orthonormal, det +1) of sensor-frame vectors into the tool
    frame; p_tool_sensor [m]: the sensor origin in the tool frame (e.g. (−0.1, 0, 0): 10 cm behind
    the tip of a tool whose x axis points out of the tip). Compared by identity (holds arrays).
    """

    R_tool_sensor: ArrayLike = field(default_factory=lambda: np.eye(3))
    p_tool_sensor: ArrayLike = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "R_tool_sensor", _matrix3("R_tool_sensor", self.R_tool_sensor))
        object.__setattr__(self, "p_tool_sensor", axis_vector("p_tool_sensor", self.p_tool_sensor, 3))

    @classmethod
    def planar(cls, angle: float = 0.0, offset: ArrayLike = (0.0, 0.0)) -> SensorMounting:
        """A sensor rotated by ``angle`` [rad] about the tool's z axis, its origin at ``offset``
        (x, y [m], or x, y, z) in the tool frame."""
        if not math.isfinite(angle):
            raise ConfigError(f"mounting angle must be finite, got {angle!r}")
        off = np.zeros(3)
        o = np.asarray(offset, dtype=float).ravel()
        if o.shape[0] not in (2, 3):
            raise ConfigError(f"mounting offset must be 2 or 3 numbers [m], got {offset!r}")
        off[: o.shape[0]] = o
        return cls(_planar_tool_pose(0.0, 0.0, float(angle))[0], off)

    @classmethod
    def from_rpy(cls, rpy: ArrayLike = (0.0, 0.0, 0.0), offset: ArrayLike = (0.0, 0.0, 0.0)) -> SensorMounting:
        """The sensor frame as a URDF ``<origin rpy xyz>`` in the tool frame: rotated by roll,
        pitch, yaw [rad] about the fixed x, y, z axes (R = R_z(yaw) R_y(pitch) R_x(roll)), its
        origin at ``offset`` [m]."""
        r, p, y = axis_vector("mounting rpy [rad]", rpy, 3)
        cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
        Rz = np.array([[cy, -sy, 0.0], [sy, cy, 0.0], [0.0, 0.0, 1.0]])
        Ry = np.array([[cp, 0.0, sp], [0.0, 1.0, 0.0], [-sp, 0.0, cp]])
        Rx = np.array([[1.0, 0.0, 0.0], [0.0, cr, -sr], [0.0, sr, cr]])
        return cls(Rz @ Ry @ Rx, offset)

    @property
    def rotation(self) -> Mat:
        """R_tool_sensor, as an array."""
        return np.asarray(self.R_tool_sensor)

    @property
    def offset(self) -> Vec:
        """p_tool_sensor [m], as an array."""
        return np.asarray(self.p_tool_sensor)

    def sensor_frame(self, R_base_tool: Mat, p_base_tool: Vec) -> tuple[Mat, Vec]:
        """(R_base_sensor, p_base_sensor) for a tool pose."""
        return R_base_tool @ self.rotation, p_base_tool + R_base_tool @ self.offset


@dataclass(frozen=True, eq=False)
class ToolLoad:
    """The tool hanging below the sensor, whose weight the chain removes.

    mass [kg] ≥ 0; com [m]: its centre of mass in the sensor frame; gravity [m/s²]: the
    gravitational acceleration in the base frame (default (0, −9.81, 0), as the planar arm).
    """

    mass: float = 0.0
    com: ArrayLike = (0.0, 0.0, 0.0)
    gravity: ArrayLike = GRAVITY_BASE

    def __post_init__(self) -> None:
        m = float(self.mass)
        if not math.isfinite(m) or m < 0.0:
            raise ConfigError(f"tool mass must be ≥ 0 kg, got {self.mass!r}")
        object.__setattr__(self, "mass", m)
        object.__setattr__(self, "com", axis_vector("tool com", self.com, 3))
        object.__setattr__(self, "gravity", axis_vector("gravity", self.gravity, 3))


@jit
def _cross(a: Vec, b: Vec) -> Vec:
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


@jit
def _gravity_reading(mass: float, com: Vec, g: Vec, R_base_sensor: Mat) -> Vec:
    out = np.empty(6)
    W = mass * (R_base_sensor.T @ g)
    out[:3] = -W
    out[3:] = -_cross(com, W)
    return out


@jit
def _sensor_to_base(w: Vec, R_base_sensor: Mat, lever: Vec) -> Vec:
    out = np.empty(6)
    f = R_base_sensor @ w[:3]
    out[:3] = f
    out[3:] = R_base_sensor @ w[3:] + _cross(lever, f)
    return out


@jit
def _compensate(values: Vec, bias: Vec, R_base_tool: Mat, R_tool_sensor: Mat, p_tool_sensor: Vec, mass: float,
                com: Vec, g: Vec) -> Vec:
    R_bs = R_base_tool @ R_tool_sensor
    w = values - bias - _gravity_reading(mass, com, g, R_bs)
    return _sensor_to_base(w, R_bs, R_base_tool @ p_tool_sensor)


def gravity_reading(tool: ToolLoad, R_base_sensor: Mat) -> Vec:
    """What an unloaded sensor reads [N, N m] with ``tool`` below it: −(W, c × W), with W = m g
    the tool's weight in the sensor frame and c its centre of mass (the sensor holds the tool up)."""
    return np.asarray(_gravity_reading(tool.mass, np.asarray(tool.com), np.asarray(tool.gravity),
                                       np.ascontiguousarray(R_base_sensor, dtype=float)))


def sensor_to_base(w_sensor: Vec, mounting: SensorMounting, R_base_tool: Mat) -> Vec:
    """A sensor-frame wrench about the sensor origin → the base-frame wrench about the tool point.

    F_base = R_base_sensor F; τ_at_tool = R_base_sensor τ + (p_sensor − p_tool) × F_base, with
    p_sensor − p_tool = R_base_tool p_tool_sensor: only the tool's orientation matters.
    """
    R_bt = np.asarray(R_base_tool, dtype=float)
    return np.asarray(_sensor_to_base(np.asarray(w_sensor, dtype=float), R_bt @ mounting.rotation,
                                      R_bt @ mounting.offset))


def base_to_sensor(w_base: Vec, mounting: SensorMounting, R_base_tool: Mat) -> Vec:
    """Inverse of :func:`sensor_to_base`: base-frame wrench about the tool point → sensor frame,
    about the sensor origin (τ_at_sensor = τ_at_tool − (p_sensor − p_tool) × F)."""
    R_bs = R_base_tool @ mounting.rotation
    lever = R_base_tool @ mounting.offset
    f = np.asarray(w_base[:3], dtype=float)
    out = np.empty(6)
    out[:3] = R_bs.T @ f
    out[3:] = R_bs.T @ (np.asarray(w_base[3:], dtype=float) - _cross(lever, f))
    return out


def propagate_noise_std(sensor_std: ArrayLike, mounting: SensorMounting, R_base_tool: Mat,
                        components: Sequence[int] = PLANAR_COMPONENTS) -> Vec:
    """Std of the task components given independent sensor-frame noise per axis (6,) [N, N m].

    Use it to set :attr:`~nldamp.ft.filters.KalmanParams.noise_std`: a lever arm between sensor and tool point turns
    force noise into torque noise (|p| σ_F), often far above the sensor's own torque noise.
    """
    s = axis_vector("sensor_std", sensor_std, 6, low=0.0)
    A = np.empty((6, 6))
    for j in range(6):
        e = np.zeros(6)
        e[j] = 1.0
        A[:, j] = sensor_to_base(e, mounting, R_base_tool)
    cov = (A * s**2) @ A.T
    idx = list(components)
    return np.sqrt(np.diag(cov)[idx])
