"""The study on real arms as ``nldamp simulate --robot ur5|panda`` runs it (nldamp.sim.spatial_scenario):
the paper's controllers on the robot's scenario, and what is written of it — metrics.json (:func:`payload`),
a plant-rate CSV per controller (:func:`write_csv`) and the pictures (:func:`write`).
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from nldamp.app import spatial_plots
from nldamp.app.spec import ControllerSpec
from nldamp.app.study import gains_dict, writing
from nldamp.control.force_loop import ForceLaw
from nldamp.model.robots import load_robot
from nldamp.sim.spatial_scenario import SpatialResult, SpatialScenario, simulate_spatial, table_scenario

AXES = ("x", "y", "z", "rx", "ry", "rz")  #: of the wrench in CSV headers


def preset_law(name: str, n: int = 6) -> ForceLaw:
    """The paper's controller ``name`` (nldamp.control.controller.PRESETS) on ``n`` axes: its gains are the
    same on every axis (nldamp.app.spec.ControllerSpec.law)."""
    return ControllerSpec(name).law(n)


def scenario(robot: str, variant: str = "A", **overrides: Any) -> SpatialScenario:
    """The fixed scenario of a named robot (nldamp.model.robots)."""
    arm, q0 = load_robot(robot)
    return table_scenario(robot, arm, q0, variant, **overrides)


def run(sc: SpatialScenario, names: list[str], rate_hz: float) -> dict[str, SpatialResult]:
    return {name: simulate_spatial(sc, preset_law(name), rate_hz) for name in names}


def payload(results: Mapping[str, SpatialResult]) -> dict[str, Any]:
    """metrics.json: the scenario with the control rate and gains, and each controller's metrics."""
    first = next(iter(results.values()))
    inner = first.inner.gains
    return {"scenario": {**first.scenario.to_dict(), "rate_hz": first.rate_hz,
                         "inner_gains": {"kp": inner.kp.tolist(), "kd": inner.kd.tolist(),
                                         "capped": first.inner.capped},
                         "gains": {name: gains_dict(r.law) for name, r in results.items()}},
            "controllers": {name: r.metrics.to_dict() for name, r in results.items()}}


def write_csv(result: SpatialResult, path: Path) -> None:
    """Plant-rate time series; the torque held between controller samples (zero-order hold)."""
    n = result.q.shape[1]
    idx = np.clip(np.searchsorted(result.ctrl_t, result.t, side="right") - 1, 0, result.ctrl_t.size - 1)
    kinds = ("f", "f", "f", "tau", "tau", "tau")
    cols = {"t_s": result.t, **{f"q{i + 1}_rad": result.q[:, i] for i in range(n)},
            **{f"{k}_{a}": result.wrench[:, i] for i, (k, a) in enumerate(zip(kinds, AXES, strict=True))},
            "f_normal_n": result.f_n, "drift_m": result.drift, "orientation_error_rad": result.orientation_error,
            **{f"tau{i + 1}_nm": result.tau[idx, i] for i in range(n)}}
    np.savetxt(path, np.column_stack(list(cols.values())), delimiter=",", header=",".join(cols), comments="",
               fmt="%.9g")


def write(results: Mapping[str, SpatialResult], out: Path, figures: bool) -> None:
    """Into ``out``: a CSV per controller and metrics.json; with ``figures``, F_n, the drift and orientation
    error against time, and the arm in 3-D (the nonlinear controller's run, else the first)."""
    with writing(out):
        for name, r in results.items():
            write_csv(r, out / f"{name}.csv")
        (out / "metrics.json").write_text(json.dumps(payload(results), indent=2) + "\n")
    if figures:
        spatial_plots.responses(results, out)
        name = "nonlinear_damping" if "nonlinear_damping" in results else next(iter(results))
        spatial_plots.arm_3d(results[name], out, name)


#: the columns of :func:`table`: (header, metric getter, format)
_COLUMNS: tuple[tuple[str, Any], ...] = (
    ("overshoot %", lambda m: m.force.overshoot_pct), ("peak N", lambda m: m.force.peak_force_n),
    ("contact s", lambda m: m.force.contact_time_s), ("settling s", lambda m: m.force.settling_time_s),
    ("final N", lambda m: m.force.final_force_n), ("impact m/s", lambda m: m.impact_speed_m_s),
    ("drift mm", lambda m: 1e3 * m.max_drift_m), ("orient mrad", lambda m: 1e3 * m.max_orientation_error_rad),
    ("max|τ|/τmax", None), ("saturated ms", lambda m: 1e3 * m.saturation_time_s),
    ("min σ(J)", lambda m: m.min_sigma), ("posture rad", lambda m: m.max_posture_error_rad))


def table(results: Mapping[str, SpatialResult]) -> str:
    """The metrics of each controller, one row each, and the fault that ended a run under it."""
    def cell(v: float | int | None) -> str:
        return "—" if v is None else f"{v:.4g}" if isinstance(v, float) else str(v)

    rows = [["controller", *(h for h, _ in _COLUMNS)]]
    for name, r in results.items():
        m, tau_max = r.metrics, r.scenario.arm.limits.tau_max
        rows.append([name, *(cell(float(np.max(np.asarray(m.peak_torque_nm) / tau_max))) if get is None
                             else cell(get(m)) for _, get in _COLUMNS)])
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.rjust(w) if i else c.ljust(w) for i, (c, w) in enumerate(zip(row, widths, strict=True)))
             for row in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    faults = [f"{name}: {r.metrics.fault}" for name, r in results.items() if r.metrics.fault]
    return "\n".join(lines + (["", "runs ended by a fault:", *faults] if faults else []))
