"""The paper's study (Section IV) as ``nldamp simulate`` runs it: a controller on the task in
simulation (:func:`simulate_spec`), and what is written of it — the scenario, the gains and the
metrics (:func:`payload`, metrics.json), the plant-rate time series (:func:`write_csv`) and the
figures (Figs. 3–7), all in :func:`write` — built here, printed by :mod:`nldamp.cli.simulate`.
"""

from __future__ import annotations

import json
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from nldamp.app import plots
from nldamp.app.spec import RunSpec
from nldamp.control.force_loop import ForceLaw
from nldamp.errors import NldampError
from nldamp.sim.scenario import SimResult, simulate

AXES = ("x", "y", "phi")  #: task axes in CSV headers (ASCII, for every tool that reads CSV)


def simulate_spec(spec: RunSpec) -> SimResult:
    """The spec's controller on its task, the controller at ``spec.loop.rate`` (None: the plant rate)."""
    return simulate(spec.scenario(), spec.controller.law(), spec.loop.rate)


def gains_dict(law: ForceLaw) -> dict[str, list[float]]:
    """The law's gains per task axis (x, y, φ), as the flags and the config file give them."""
    gains = {"ka": law.ka.tolist(), "kv": law.kv.tolist(), "alpha": law.damping.alpha.tolist(),
             "sigma": law.damping.sigma.tolist()}
    if law.damping.horizon is not None:
        gains["horizon"] = law.damping.horizon.tolist()
    return gains


def payload(results: Mapping[str, SimResult]) -> dict[str, Any]:
    """metrics.json: the scenario with the control rate, the inner gains and each controller's gains,
    and each controller's metrics."""
    first = next(iter(results.values()))
    inner = first.inner
    return {"scenario": {**first.scenario.to_dict(), "rate_hz": first.rate_hz,
                         "inner_gains": {"kp": inner.gains.kp.tolist(), "kd": inner.gains.kd.tolist(),
                                         "capped": inner.capped},
                         "gains": {name: gains_dict(r.law) for name, r in results.items()}},
            "controllers": {name: r.metrics.to_dict() for name, r in results.items()}}


def write_csv(result: SimResult, path: Path) -> None:
    """Plant-rate time series; controller signals held between their samples (zero-order hold)."""
    n = result.q.shape[1]
    idx = np.searchsorted(result.ctrl_t, result.t, side="right") - 1
    idx = np.clip(idx, 0, result.ctrl_t.size - 1)
    c = result.ctrl
    cols = {"t_s": result.t, **{f"q{i + 1}_rad": result.q[:, i] for i in range(n)},
            "fx_n": result.wrench[:, 0], "fy_n": result.wrench[:, 1], "tau_z_nm": result.wrench[:, 2],
            "f_normal_n": result.f_n,
            **{f"p_e_{a}": c["p_e"][idx, i] for i, a in enumerate(AXES)},
            **{f"p_r_{a}": c["p_r"][idx, i] for i, a in enumerate(AXES)},
            **{f"rho_{a}": c["rho"][idx, i] for i, a in enumerate(AXES)},
            **{f"tau{i + 1}_nm": c["tau"][idx, i] for i in range(n)}}
    data = np.column_stack(list(cols.values()))
    np.savetxt(path, data, delimiter=",", header=",".join(cols), comments="", fmt="%.9g")


@contextmanager
def writing(out: Path) -> Iterator[None]:
    """Make the directory ``out`` for the writes inside; an OSError there is a clear NldampError."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        yield
    except OSError as exc:
        msg = f"cannot write the results to {out}: {exc.strerror or exc}; choose another output directory"
        raise NldampError(msg) from exc


def write(results: Mapping[str, SimResult], out: Path, figures: bool) -> None:
    """Into ``out``: a CSV per controller and metrics.json; with ``figures``, the force responses
    (Figs. 5–7) and the arm snapshots (Figs. 3–4) of the nonlinear controller (else the first)."""
    with writing(out):
        for name, r in results.items():
            write_csv(r, out / f"{name}.csv")
        (out / "metrics.json").write_text(json.dumps(payload(results), indent=2) + "\n")
    if figures:
        plots.force_responses(results, out)
        arm_name = "nonlinear_damping" if "nonlinear_damping" in results else next(iter(results))
        plots.arm_snapshots(results[arm_name], out, arm_name)
