"""The paper's study (Section IV) as a reproducible scenario, and the runner that simulates it.

The paper leaves the geometry open; these values are fixed so results are comparable:
start at rest at q0 = (0.3, 0.9, 0.6) rad, tool angle φ0 = Σq0 = 1.8 rad; the workpiece's inward
normal at φ_n = φ0 − tilt (tilt = 0.1 rad); its surface ``gap`` = 0.05 m ahead of the tool tip
along n; k_f = 10 000 N/m, k_τ = 50 N m/rad; F_r = 20 N along n, τ_zr = 0; 1.5 s simulated.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from nldamp._validate import positive
from nldamp.control.controller import ControlOutput, ForceController
from nldamp.control.force_loop import ForceLaw
from nldamp.control.metrics import ForceMetrics, force_metrics
from nldamp.control.position import InnerGainChoice, PositionGains, inner_gains
from nldamp.errors import ConfigError, NldampError
from nldamp.model.base import ArmModel, Mat, Vec
from nldamp.model.planar import PAPER_ARM, PlanarArm
from nldamp.sim.contact import FlatWorkpiece
from nldamp.sim.plant import MAX_STEP, IdealSensor, Plant, WrenchSensor


@dataclass(frozen=True)
class Scenario:
    """An approach-and-press task for a planar arm; the defaults are the paper's study."""

    arm: PlanarArm = PAPER_ARM
    q0: tuple[float, ...] = (0.3, 0.9, 0.6)
    gap: float = 0.05          #: distance from the tool tip to the surface along n [m]
    tilt: float = 0.1          #: φ0 − φ_n: how far the tool starts from perpendicular [rad]
    #: F_r's direction (x, y) in the base frame, the workpiece's inward normal: if given, φ_n = its
    #: angle and ``tilt`` is set to φ0 − φ_n
    direction: tuple[float, float] | None = None
    force: float = 20.0        #: |F_r| along n [N]
    k_f: float = 10_000.0      #: [N/m]
    k_tau: float = 50.0        #: [N m/rad]
    duration: float = 1.5      #: [s]
    plant_dt: float = MAX_STEP  #: [s]
    workpiece: FlatWorkpiece = field(init=False)

    def __post_init__(self) -> None:
        if len(self.q0) != self.arm.n_joints or not all(map(math.isfinite, self.q0)):
            raise ConfigError(f"q0 must be {self.arm.n_joints} finite angles, got {self.q0}", "q0")
        positive("gap", self.gap)
        positive("force", self.force)
        positive("duration", self.duration)
        positive("plant_dt", self.plant_dt)
        tip = self.arm.pose(np.array(self.q0))
        if self.direction is None:
            if not math.isfinite(self.tilt) or abs(self.tilt) >= math.pi / 2:
                raise ConfigError(f"tilt must be within ±π/2 rad, got {self.tilt!r}", "tilt")
            phi_n = float(tip[2]) - self.tilt
        else:
            d = tuple(float(x) for x in self.direction)
            if len(d) != 2 or not all(map(math.isfinite, d)) or math.hypot(*d) == 0.0:
                raise ConfigError(f"the force direction must be a finite, non-zero (x, y), got {self.direction!r}",
                                  "direction")
            object.__setattr__(self, "direction", d)
            # atan2 of the unit normal of an angle gives that angle back: a direction written from
            # this scenario's own normal reproduces it exactly
            phi_n = math.atan2(d[1], d[0])
            tilt = math.remainder(float(tip[2]) - phi_n, 2.0 * math.pi)
            if abs(tilt) >= math.pi / 2:
                raise ConfigError(f"the force direction {d} is {tilt:+.3f} rad from the tool's angle at the start "
                                  "pose: the tool would press with its side (within ±π/2 rad)", "direction")
            object.__setattr__(self, "tilt", tilt)
        n = np.array([math.cos(phi_n), math.sin(phi_n)])
        point = tip[:2] + self.gap * n
        reach = float(n @ point)  # the base's distance to the surface along its normal
        if reach >= self.arm.reach:
            raise ConfigError(f"the surface is {reach:.3f} m from the base along its normal, beyond the arm's "
                              f"reach of {self.arm.reach:.3f} m: use a smaller gap (got {self.gap} m)", "gap")
        object.__setattr__(self, "workpiece",
                           FlatWorkpiece(phi_n, (float(point[0]), float(point[1])), self.k_f, self.k_tau))

    @property
    def normal(self) -> Vec:
        return self.workpiece.normal

    @property
    def f_ref(self) -> Vec:
        """F_r = (|F_r| cos φ_n, |F_r| sin φ_n, 0) [N, N, N m]."""
        n = self.normal
        return np.array([self.force * n[0], self.force * n[1], 0.0])

    def to_dict(self) -> dict[str, Any]:
        wp = self.workpiece
        return {
            "arm": {"masses_kg": list(self.arm.masses), "lengths_m": list(self.arm.lengths),
                    "gravity_m_s2": self.arm.gravity_accel},
            "q0_rad": list(self.q0), "phi0_rad": float(np.sum(self.q0)), "tilt_rad": self.tilt,
            "normal_angle_rad": wp.normal_angle, "surface_point_m": list(wp.point), "gap_m": self.gap,
            "k_f_n_per_m": self.k_f, "k_tau_nm_per_rad": self.k_tau,
            "f_ref": self.f_ref.tolist(), "force_n": self.force,
            "duration_s": self.duration, "plant_dt_s": self.plant_dt,
        }


@dataclass(frozen=True)
class SimResult:
    """One simulated run: plant samples at every plant step, controller samples every period."""

    scenario: Scenario
    law: ForceLaw
    rate_hz: float
    inner: InnerGainChoice
    t: Vec            #: plant sample times [s], t[0] = 0
    q: Mat            #: joint angles at t [rad]
    wrench: Mat       #: true contact wrench (F_x, F_y, τ_z) at t
    ctrl_t: Vec       #: controller sample times [s]
    ctrl: dict[str, Mat]  #: per controller sample: tau, p_r, v_r, a_r, rho, p_e, damped
    metrics: ForceMetrics

    @property
    def f_n(self) -> Vec:
        """Normal force n·F_xy [N] at every plant sample."""
        return np.asarray(self.wrench[:, :2] @ self.scenario.normal)


#: K_Ap of the paper's study, from which the scenario's inner gains are derived (ω_p = 5·√(k_f/K_Ap))
PAPER_KA = 1.0


def scenario_inner_gains(scenario: Scenario, rate_hz: float) -> InnerGainChoice:
    """The scenario's inner gains: the paper's K_Pp = 250 000, K_Dp = 1000 (ω_p = 5·√(k_f/K_Ap) with
    K_Ap = 1) on every axis whatever the force-loop gains, capped by the control rate (ω_p·T ≤ 0.5)."""
    return inner_gains(PAPER_KA, scenario.k_f, rate_hz)


def periods(scenario: Scenario, rate_hz: float | None) -> tuple[float, int]:
    """Control period and plant steps per period; the rate must divide the plant rate."""
    plant_rate = 1.0 / scenario.plant_dt
    rate = plant_rate if rate_hz is None else positive("rate", rate_hz)
    ratio = plant_rate / rate
    steps = round(ratio)
    if steps < 1 or abs(ratio - steps) > 1e-9 * ratio:
        raise ConfigError(f"control rate must divide the plant rate {plant_rate:g} Hz "
                          f"(e.g. 10000, 2000, 1000, 500), got {rate:g} Hz", "rate")
    if round(scenario.duration / scenario.plant_dt) < steps:
        raise ConfigError(f"duration must be at least one control period ({steps * scenario.plant_dt:g} s), "
                          f"got {scenario.duration:g} s", "duration")
    return steps * scenario.plant_dt, steps


def simulate(scenario: Scenario, law: ForceLaw, rate_hz: float | None = None,
             inner: PositionGains | None = None, model: ArmModel | None = None,
             sensor: WrenchSensor | None = None) -> SimResult:
    """Run ``law`` on ``scenario``; the controller runs at ``rate_hz`` (default: the plant rate).

    ``inner`` defaults to :func:`scenario_inner_gains` at that rate; ``model`` is
    the controller's arm model (default the closed-form arm the plant uses); ``sensor`` what the
    controller sees of the contact wrench (default exact).
    """
    period, steps = periods(scenario, rate_hz)
    choice = scenario_inner_gains(scenario, 1.0 / period)
    if inner is not None:
        choice = InnerGainChoice(inner, np.sqrt(inner.kp), choice.omega_wanted, False)
    sensor = sensor or IdealSensor()
    plant = Plant(scenario.arm, scenario.workpiece, scenario.q0, dt=scenario.plant_dt)
    ctrl = ForceController(model or scenario.arm, law, choice.gains, period)
    ctrl.reset(plant.q, plant.qd)
    total = round(scenario.duration / scenario.plant_dt)
    f_ref = scenario.f_ref
    ts, qs, ws = [np.zeros(1)], [plant.q[None, :]], [plant.wrench[None, :]]
    outs: list[ControlOutput] = []
    ctrl_t: list[float] = []
    while plant.steps < total:
        ctrl_t.append(plant.t)
        out = ctrl.step(plant.q, plant.qd, sensor.measure(plant.t, plant.wrench), f_ref)
        outs.append(out)
        what = "torques" if not np.all(np.isfinite(out.tau)) else None
        if what is None:
            seg = plant.advance(out.tau, min(steps, total - plant.steps))
            what = None if np.all(np.isfinite(seg.q[-1])) else "joint angles"
        if what is not None:
            raise NldampError(f"the simulation diverged at t = {plant.t:.4f} s ({what} not finite): the "
                              "controller cannot hold this scenario; check the gains, the gap and the tilt")
        ts.append(seg.t)
        qs.append(seg.q)
        ws.append(seg.wrench)
    t, q, w = np.concatenate(ts), np.concatenate(qs), np.concatenate(ws)
    ctrl_arrays = {name: np.array([getattr(o, name) for o in outs], dtype=float)
                   for name in ("tau", "p_r", "v_r", "a_r", "rho", "p_e", "damped")}
    return SimResult(scenario, law, 1.0 / period, choice, t, q, w, np.array(ctrl_t), ctrl_arrays,
                     trace_metrics(scenario, t, w))


def trace_metrics(scenario: Scenario, t: Vec, wrench: Mat) -> ForceMetrics:
    """The metrics of a plant trace: normal force n·F_xy against |F_r|, τ_z at the end."""
    return force_metrics(t, wrench[:, :2] @ scenario.normal, scenario.force, wrench[:, 2])
