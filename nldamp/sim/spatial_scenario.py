"""The study on real arms: a UR5 or a Panda presses on a table, in SE(3) (issue 15's fixed scenario).

The scenario, fixed so that results can be compared (docs/se3.md writes it down):

- start at rest at the robot's q0 (nldamp.model.robots), where the tool points straight down;
- a horizontal table ``gap`` = 0.05 m below the tool point, inward normal n = −z (into the table),
  k_f = 10 000 N/m, no damping, no friction; the task frame has z along n and x along the base x;
  a config's ``[task] direction`` gives another inward normal n (:func:`task_frame`: x is then the base x, or
  where n is nearly along it the base y, made orthogonal to n), the table ``gap`` along n from the tool point;
- variant "A": the tool face parallel to the table (k_τ plays no part); variant "B": the tool face tilted
  ``tilt`` = 0.1 rad (about the tool's x axis) to the table, k_τ = 50 N m/rad, and the two in-plane moments
  force-controlled to 0;
- F_r = 20 N along n; x, y and the orientation held by eq. 9 on the other axes (the paper's inner gains on
  every axis); the Panda's null space pulls toward q0 (:data:`POSTURE_GAINS`);
- the controller at ``rate_hz`` (1 kHz, the product's rate, or 10 kHz) on an ideal sensor, the plant
  (Pinocchio's ABA, RK4 at 0.1 ms) under the held torque, clipped to the arm's URDF torque limits; a torque
  saturated for longer than 20 ms, a joint outside its URDF range or faster than its URDF speed ends the run
  with that fault (as the service's supervisor would, nldamp/runtime/safety.py);
- ``duration`` = 1.5 s.

Metrics (:class:`SpatialMetrics`): the planar study's on the normal force F_n = n·F (nldamp.control.metrics; its
τ is the moment about the task frame's z),
plus the largest tangential drift of the tool point from its start and the largest orientation error on the
held rotational axes from the start orientation (both from first contact on), the tool's normal speed at
impact, per joint the peak |τ| and |dτ/dt| commanded, the time any joint spent in torque saturation, the
smallest σ(J) the controller saw, the largest posture error ‖q − q0‖ (Panda), and the fault that ended the run.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

from nldamp._validate import positive
from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import ForceMetrics, force_metrics
from nldamp.control.position import InnerGainChoice, inner_gains
from nldamp.control.se3 import log3
from nldamp.control.spatial import AxisMode, PostureTask, SpatialForceController, TaskFrame
from nldamp.errors import ConfigError, ModelError
from nldamp.model.base import Mat, Vec
from nldamp.model.spatial import JointLimits, SpatialArm
from nldamp.sim.plane_contact import PlaneContact
from nldamp.sim.plant import MAX_STEP
from nldamp.sim.scenario import PAPER_KA, Scenario
from nldamp.sim.spatial_plant import SpatialPlant

F, P, N = AxisMode.FORCE, AxisMode.POSITION, AxisMode.FREE
#: the axes (x, y, z, rx, ry, rz of the task frame) each variant force-controls; the rest hold position
MODES = {"A": (P, P, F, P, P, P), "B": (P, P, F, F, F, P)}
#: the null-space posture task of a redundant arm: kp [1/s²], kd [1/s] (critically damped at 10 rad/s)
POSTURE_GAINS = (100.0, 20.0)
#: how long a torque may stay clipped before it is a fault [s] (nldamp.runtime.safety.SafetyLimits)
SATURATION_TIME = 0.02
#: R_base_task of the table: z along the inward normal −z_base, x along x_base (:func:`task_frame` of (0, 0, −1))
TABLE_FRAME = np.diag([1.0, -1.0, -1.0])
#: the table's inward normal n of the fixed study (base frame): straight down
DOWN = (0.0, 0.0, -1.0)


def task_frame(normal: Sequence[float] | Vec) -> Mat:
    """R_base_task of a plane whose inward normal is ``normal`` (base frame, any length): z along it, x the base x
    made orthogonal to it — or the base y where the normal is within 0.1 rad of the base x — and y = z × x.
    Of :data:`DOWN` it is :data:`TABLE_FRAME`, exactly."""
    n = np.asarray(normal, dtype=float)
    length = float(np.linalg.norm(n)) if n.shape == (3,) else math.nan
    if not (math.isfinite(length) and length > 1e-9):
        raise ConfigError(f"a table's normal must be 3 finite values, not all 0, got {np.asarray(normal).tolist()}",
                          "direction")
    z = n / length
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < math.cos(0.1) else np.array([0.0, 1.0, 0.0])
    x = ref - (ref @ z) * z
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


@dataclass(frozen=True)
class SpatialScenario:
    """An arm pressing on a plane in SE(3): :func:`table_scenario` builds the fixed study of the module docstring,
    :func:`planar_scenario` the paper's planar study on the same path (the check of truth)."""

    name: str
    arm: SpatialArm
    q0: tuple[float, ...]
    contact: PlaneContact
    modes: tuple[AxisMode, ...]     #: per task axis (x, y, z, rx, ry, rz)
    task_rotation: Mat              #: R_base_task
    f_ref: Vec                      #: F_r in the task frame (6,): forces [N], moments [N m]
    variant: str = ""
    duration: float = 1.5           #: [s]
    plant_dt: float = MAX_STEP      #: [s]
    #: clip τ to the URDF's limits and end the run on their faults; off for the planar study, which has none
    limits: bool = True
    #: the null-space posture task toward q0 of a redundant arm (kp [1/s²], kd [1/s]); None: none
    posture: tuple[float, float] | None = POSTURE_GAINS

    def __post_init__(self) -> None:
        if len(self.q0) != self.arm.n_joints or not all(map(math.isfinite, self.q0)):
            raise ConfigError(f"q0 must be {self.arm.n_joints} finite angles, got {self.q0}", "q0")
        if len(self.modes) != 6 or np.shape(self.f_ref) != (6,):
            raise ConfigError("a spatial scenario needs a mode and a reference on each of 6 task axes")
        positive("duration", self.duration)
        positive("plant_dt", self.plant_dt)

    @property
    def normal(self) -> Vec:
        return np.asarray(self.contact.normal, dtype=float)

    @property
    def force(self) -> float:
        """|F_r|, the force the metrics hold F_n = n·F against [N]."""
        return float(np.linalg.norm(self.f_ref[:3]))

    def to_dict(self) -> dict[str, Any]:
        c = self.contact
        return {"robot": self.name, "joints": self.arm.n_joints, "tool_frame": self.arm.tool_frame,
                "variant": self.variant, "q0_rad": list(self.q0), "table_point_m": list(map(float, c.point)),
                "normal": list(map(float, c.normal)), "k_f_n_per_m": c.k_f, "k_tau_nm_per_rad": c.k_tau,
                "tool_face": list(map(float, c.face)), "task_rotation": np.asarray(self.task_rotation).tolist(),
                "f_ref_task": np.asarray(self.f_ref).tolist(), "modes": [m.name.lower() for m in self.modes],
                "tau_max_nm": self.arm.limits.tau_max.tolist(), "duration_s": self.duration,
                "plant_dt_s": self.plant_dt}


def table_scenario(name: str, arm: SpatialArm, q0: Sequence[float] | Vec, variant: str = "A", gap: float = 0.05,
                   force: float = 20.0, k_f: float = 10_000.0, k_tau: float = 50.0, tilt: float = 0.1,
                   duration: float = 1.5, normal: Sequence[float] = DOWN) -> SpatialScenario:
    """The fixed study (module docstring): a table ``gap`` [m] from the tool point at ``q0`` along its inward
    ``normal`` (base frame; the study's: straight down), the task frame :func:`task_frame` of it. The tool face is
    the tool's z axis (variant B: tilted ``tilt`` about the tool's x), so it meets the table at that angle when the
    tool's z points along the normal at ``q0``, as it does in the study."""
    if variant not in MODES:
        raise ConfigError(f"variant must be one of {', '.join(MODES)}, got {variant!r}", "variant")
    for key, value in (("gap", gap), ("force", force), ("k_f", k_f), ("k_tau", k_tau)):
        positive(key, value)
    if not (math.isfinite(tilt) and abs(tilt) < math.pi / 2):
        raise ConfigError(f"tilt must be within ±π/2 rad, got {tilt!r}", "tilt")
    rotation = task_frame(normal)
    n = rotation[:, 2]
    q = tuple(float(x) for x in q0)
    _, p = arm.tool_pose(np.array(q))
    b = variant == "B"
    face = (0.0, math.sin(tilt), math.cos(tilt)) if b else (0.0, 0.0, 1.0)
    contact = PlaneContact(point=tuple(p + gap * n), normal=tuple(n), k_f=k_f, k_tau=k_tau if b else 0.0, face=face)
    return SpatialScenario(name, arm, q, contact, MODES[variant], rotation,
                           np.array([0.0, 0.0, force, 0.0, 0.0, 0.0]), variant, duration)


def planar_scenario(arm: SpatialArm, planar: Scenario) -> SpatialScenario:
    """The planar study ``planar`` on the SE(3) path: ``arm`` the paper arm's URDF; its workpiece as a vertical
    plane (normal (cos φ_n, sin φ_n, 0)), the tool face its x axis; x, y and the yaw force-controlled in the base
    frame with the planar F_r, the other axes free."""
    contact = PlaneContact.from_workpiece(planar.workpiece)
    f = planar.f_ref
    return SpatialScenario("planar", arm, tuple(planar.q0), contact, (F, F, N, N, N, F), np.eye(3),
                           np.array([f[0], f[1], 0.0, 0.0, 0.0, f[2]]), "", planar.duration, planar.plant_dt,
                           limits=False)


@dataclass(frozen=True)
class SpatialMetrics:
    """See the module docstring; ``force`` are the planar study's metrics on F_n."""

    force: ForceMetrics
    max_drift_m: float            #: largest tangential distance of the tool point from its start, after contact
    max_orientation_error_rad: float  #: largest rotation from the start orientation on the held axes, after contact
    impact_speed_m_s: float | None    #: the tool's speed along n at first contact
    peak_torque_nm: list[float]       #: per joint, commanded (after clipping)
    peak_torque_rate_nm_s: list[float]
    saturation_time_s: float
    min_sigma: float                  #: the smallest σ(J) of the controlled rows
    max_posture_error_rad: float      #: largest ‖q − q0‖
    fault: str | None                 #: what ended the run before its duration, if anything

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["force"] = self.force.to_dict()
        return d


@dataclass(frozen=True)
class SpatialResult:
    scenario: SpatialScenario
    law: ForceLaw
    rate_hz: float
    inner: InnerGainChoice
    t: Vec            #: plant sample times [s]
    q: Mat            #: joint angles at t
    wrench: Mat       #: (len(t), 6) true contact wrench F_s, base axes, about the tool point
    ctrl_t: Vec       #: controller sample times
    tau: Mat          #: torque applied per control period (clipped)
    drift: Vec        #: tangential drift at t [m]
    orientation_error: Vec  #: rotation from the start orientation on the held axes at t [rad]
    metrics: SpatialMetrics

    @property
    def f_n(self) -> Vec:
        return np.asarray(self.wrench[:, :3] @ self.scenario.normal)


def controller(scenario: SpatialScenario, law: ForceLaw, rate_hz: float) -> tuple[SpatialForceController,
                                                                                   InnerGainChoice]:
    """The scenario's controller: the paper's inner gains on all six axes, the posture task if redundant."""
    period = periods(scenario, rate_hz)[0]
    choice = inner_gains(PAPER_KA, scenario.contact.k_f, 1.0 / period, n=6)
    n = scenario.arm.n_joints
    posture = PostureTask.make(np.array(scenario.q0), *scenario.posture) if n > 6 and scenario.posture else None
    return SpatialForceController(scenario.arm, law, choice.gains, period, scenario.modes,
                                  TaskFrame(scenario.task_rotation), posture), choice


def periods(scenario: SpatialScenario, rate_hz: float) -> tuple[float, int]:
    steps = round(1.0 / (positive("rate", rate_hz) * scenario.plant_dt))
    if steps < 1 or abs(steps * scenario.plant_dt * rate_hz - 1.0) > 1e-9:
        raise ConfigError(f"control rate must divide the plant rate {1 / scenario.plant_dt:g} Hz, got {rate_hz:g} Hz",
                          "rate")
    return steps * scenario.plant_dt, steps


def simulate_spatial(scenario: SpatialScenario, law: ForceLaw, rate_hz: float) -> SpatialResult:
    """Run ``law`` on ``scenario`` with the controller at ``rate_hz``; see the module docstring."""
    period, steps = periods(scenario, rate_hz)
    ctrl, choice = controller(scenario, law, rate_hz)
    arm = scenario.arm
    inf = np.full(arm.n_joints, np.inf)
    lim = arm.limits if scenario.limits else JointLimits(-inf, inf, inf, inf)
    plant = SpatialPlant(arm, scenario.contact, scenario.q0, dt=scenario.plant_dt)
    ctrl.reset(plant.q, plant.qd)
    total = round(scenario.duration / scenario.plant_dt)
    f_ref = scenario.f_ref
    ts, qs, qds, ws = [np.zeros(1)], [plant.q[None, :]], [plant.qd[None, :]], [plant.wrench[None, :]]
    taus: list[Vec] = []
    ctrl_t: list[float] = []
    sigma, saturated_for, saturated_total, fault = math.inf, 0.0, 0.0, None
    while plant.steps < total and fault is None:
        ctrl_t.append(plant.t)
        out = ctrl.step(plant.q, plant.qd, plant.wrench, f_ref)
        sigma = min(sigma, out.sigma_min)
        tau = np.clip(out.tau, -lim.tau_max, lim.tau_max)
        clipped = not np.array_equal(tau, out.tau)
        saturated_for = saturated_for + period if clipped else 0.0
        saturated_total += period if clipped else 0.0
        taus.append(tau)
        try:
            seg = plant.advance(tau, min(steps, total - plant.steps))
        except ModelError as exc:
            fault = f"diverged at t = {plant.t:.4f} s: {exc}"
            break
        ts.append(seg.t)
        qs.append(seg.q)
        qds.append(seg.qd)
        ws.append(seg.wrench)
        fault = _fault(lim, plant.q, plant.qd, saturated_for, plant.t)
    t, q, qd, w = np.concatenate(ts), np.concatenate(qs), np.concatenate(qds), np.concatenate(ws)
    drift, orient = _pose_errors(scenario, q)
    tau_arr = np.array(taus)
    metrics = _metrics(scenario, t, q, qd, w, drift, orient, tau_arr, period, saturated_total, sigma, fault)
    return SpatialResult(scenario, law, 1.0 / period, choice, t, q, w, np.array(ctrl_t), tau_arr, drift, orient,
                         metrics)


def _fault(lim: JointLimits, q: Vec, qd: Vec, saturated_for: float, t: float) -> str | None:
    if saturated_for > SATURATION_TIME * (1 + 1e-9):
        return f"torque_limit: a joint torque clipped for {saturated_for * 1e3:.0f} ms at t = {t:.4f} s"
    j = int(np.argmax((q < lim.q_min) | (q > lim.q_max)))
    if q[j] < lim.q_min[j] or q[j] > lim.q_max[j]:
        return f"joint_range: joint {j + 1} at {q[j]:.4f} rad at t = {t:.4f} s"
    j = int(np.argmax(np.abs(qd) - lim.qd_max))
    if abs(qd[j]) > lim.qd_max[j]:
        return f"velocity_limit: joint {j + 1} at {qd[j]:.3f} rad/s (limit {lim.qd_max[j]:g}) at t = {t:.4f} s"
    return None


def _pose_errors(scenario: SpatialScenario, q: Mat) -> tuple[Vec, Vec]:
    """Per sample: the tangential drift of the tool point from its start [m] and the rotation from the start
    orientation on the held rotational axes of the task frame [rad]."""
    arm = scenario.arm
    R0, p0 = arm.tool_pose(q[0])
    n = scenario.normal
    held = np.array([m is AxisMode.POSITION for m in scenario.modes[3:]])
    drift, orient = np.empty(len(q)), np.empty(len(q))
    for i, qi in enumerate(q):
        R, p = arm.tool_pose(qi)
        d = p - p0
        drift[i] = float(np.linalg.norm(d - (d @ n) * n))
        e = scenario.task_rotation.T @ log3(R @ R0.T)
        orient[i] = float(np.linalg.norm(e[held]))
    return drift, orient


def trace_metrics(scenario: SpatialScenario, t: Vec, w: Mat) -> ForceMetrics:
    """The planar study's metrics of a wrench trace (6-D, base axes): F_n = n·F against |F_r|, τ about the task
    frame's z."""
    return force_metrics(t, w[:, :3] @ scenario.normal, scenario.force, w[:, 3:] @ scenario.task_rotation[:, 2])


def _metrics(scenario: SpatialScenario, t: Vec, q: Mat, qd: Mat, w: Mat, drift: Vec, orient: Vec, tau: Mat,
             period: float, saturated: float, sigma: float, fault: str | None) -> SpatialMetrics:
    n = scenario.normal
    f_n = w[:, :3] @ n
    fm = trace_metrics(scenario, t, w)
    touching = np.flatnonzero(f_n > 0.0)
    after = slice(int(touching[0]), None) if touching.size else slice(0, 0)
    impact = None
    if touching.size:
        k = int(touching[0])
        impact = float(n @ (scenario.arm.terms(q[k], qd[k]).jacobian[:3] @ qd[k]))
    rate = np.abs(np.diff(tau, axis=0)) / period if len(tau) > 1 else np.zeros((1, tau.shape[1]))
    q0 = np.array(scenario.q0)
    return SpatialMetrics(fm, float(np.max(drift[after], initial=0.0)), float(np.max(orient[after], initial=0.0)),
                          impact, np.max(np.abs(tau), axis=0).tolist(), np.max(rate, axis=0).tolist(), saturated,
                          sigma, float(np.max(np.linalg.norm(q - q0, axis=1))), fault)
