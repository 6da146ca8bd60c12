"""Pictures of simulated runs: force responses (the paper's Figs. 5–7) and arm snapshots (Figs. 3–4).

Needs matplotlib (``pip install 'nldamp[plot]'``); it is imported only when a picture is drawn.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nldamp.errors import NldampError
from nldamp.sim.scenario import SimResult

COLORS = {"high_damping": "tab:blue", "low_damping": "tab:orange", "nonlinear_damping": "tab:green",
          "improved": "tab:red", "linear": "tab:purple", "nonlinear": "tab:green"}
LABELS = {"high_damping": "high damping (K_Vp = 150)", "low_damping": "low damping (K_Vp = 20)",
          "nonlinear_damping": "nonlinear damping (K_Vp = 20, α = 400, σ = 0.3)",
          "improved": "improved (ours: ρ on the predicted force F_s + h Ḟ_s)"}


def _pyplot() -> Any:
    try:
        import matplotlib  # extra plot
    except ImportError:
        raise NldampError("plots need matplotlib: pip install 'nldamp[plot]' (or pass --no-plots)") from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt  # extra plot

    return plt


def force_responses(results: Mapping[str, SimResult], out: Path) -> list[Path]:
    """F_x, F_y, τ_z (Figs. 5–7) and the normal force F_n vs time, controllers overlaid."""
    plt = _pyplot()
    first = next(iter(results.values()))
    f_ref = first.scenario.f_ref
    series: list[tuple[str, str, Callable[[SimResult], np.ndarray], float]] = [
              ("fx", "F_x [N]", lambda r: r.wrench[:, 0], f_ref[0]),
              ("fy", "F_y [N]", lambda r: r.wrench[:, 1], f_ref[1]),
              ("tau_z", "τ_z [N m]", lambda r: r.wrench[:, 2], f_ref[2]),
              ("f_normal", "F_n = n·F_xy [N]", lambda r: r.f_n, first.scenario.force)]
    paths = []
    for key, ylabel, get, ref in series:
        fig, ax = plt.subplots(figsize=(8, 4.2), constrained_layout=True)
        for name, r in results.items():
            ax.plot(r.t, get(r), color=COLORS.get(name), lw=1.2, label=LABELS.get(name, name))
        ax.axhline(ref, color="k", ls="--", lw=0.8, label="reference")
        ax.set_xlabel("t [s]")
        ax.set_ylabel(ylabel)
        ax.set_title(f"{ylabel.split(' [')[0]} response, control at {first.rate_hz:g} Hz")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        path = out / f"{key}.png"
        fig.savefig(path, dpi=120)
        plt.close(fig)
        paths.append(path)
    return paths


def _draw_arm(ax: Any, joints: np.ndarray, color: Any, alpha: float, label: str | None = None) -> None:
    ax.plot(joints[:, 0], joints[:, 1], "-o", color=color, alpha=alpha, lw=2, ms=4, label=label)


def arm_snapshots(result: SimResult, out: Path, label: str,
                  instants: Sequence[float] | None = None) -> Path:
    """The arm approaching the workpiece (Fig. 3) and turning perpendicular to it (Fig. 4)."""
    plt = _pyplot()
    sc, arm = result.scenario, result.scenario.arm
    wp = sc.workpiece
    n = wp.normal
    tangent = np.array([-n[1], n[0]])
    touching = np.flatnonzero(result.f_n > 0)
    t_contact = result.t[touching[0]] if touching.size else result.t[-1]
    approach = np.linspace(0.0, t_contact, 4)
    after = instants or [float(t_contact), float(t_contact) + 0.05, float(t_contact) + 0.2,
                         float(result.t[-1])]
    fig, axes = plt.subplots(1, 3, figsize=(15, 5.2), constrained_layout=True)
    cmap = plt.get_cmap("viridis")
    panels: list[tuple[Any, Sequence[float], str]] = [
        (axes[0], [0.0, float(result.t[-1])], "whole arm: start and end"),
        (axes[1], approach.tolist(), "approaching the workpiece (Fig. 3)"),
        (axes[2], after, "turning perpendicular to it (Fig. 4)")]
    for ax, times, title in panels:
        for j, tt in enumerate(times):
            k = int(np.searchsorted(result.t, tt))
            k = min(k, result.t.size - 1)
            _draw_arm(ax, arm.joint_positions(result.q[k]), cmap(j / max(len(times) - 1, 1)), 0.9,
                      f"t = {result.t[k]:.3f} s")
        p = np.asarray(wp.point)
        span = 0.4 if ax is axes[0] else 0.15
        seg = np.array([p - span * tangent, p + span * tangent])
        ax.plot(seg[:, 0], seg[:, 1], color="saddlebrown", lw=3, label="workpiece surface")
        ax.fill([seg[0, 0], seg[1, 0], seg[1, 0] + 0.05 * n[0], seg[0, 0] + 0.05 * n[0]],
                [seg[0, 1], seg[1, 1], seg[1, 1] + 0.05 * n[1], seg[0, 1] + 0.05 * n[1]],
                color="burlywood", alpha=0.5)
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, loc="lower left")
        if ax is not axes[0]:
            ax.set_xlim(p[0] - 0.15, p[0] + 0.15)
            ax.set_ylim(p[1] - 0.25, p[1] + 0.08)
    fig.suptitle(f"{LABELS.get(label, label)}: contact at t = {t_contact:.3f} s")
    path = out / "arm.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path



def recording_plots(recording: Any, out: Path) -> list[Path]:
    """One PNG per robot of a recording (:func:`nldamp.remote.recording.read_recording`): measured
    force vs reference, the nonlinear damping ρ, the joint torques and the loop timing, faults marked."""
    plt = _pyplot()
    out.mkdir(parents=True, exist_ok=True)
    paths = []
    for robot, r in recording.robots.items():
        if not r.t.size:
            continue
        t = r.t - r.t[0]
        fig, axes = plt.subplots(4, 1, figsize=(9, 10), sharex=True, constrained_layout=True)
        planar = r.arrays["f_meas"].shape[1] == 3  # else SE(3): (F; τ), F_r and ρ in the task frame's axes
        wrench = ("F_x [N]", "F_y [N]", "τ_z [N m]") if planar else \
            ("F_x [N]", "F_y [N]", "F_z [N]", "τ_x [N m]", "τ_y [N m]", "τ_z [N m]")
        colors = ("tab:blue", "tab:orange", "tab:green", "tab:red", "tab:purple", "tab:brown")
        for i, (name, color) in enumerate(zip(wrench, colors, strict=False)):
            axes[0].plot(t, r.arrays["f_meas"][:, i], color=color, lw=1.1, label=f"{name} measured")
            axes[0].plot(t, r.arrays["f_ref"][:, i], color=color, lw=0.9, ls="--", label=f"{name} reference")
        axes[0].set_ylabel("wrench" if planar else "wrench (measured: base axes; reference: task axes)")
        axes[0].legend(fontsize=7, ncol=3)
        for i, name in enumerate(("x", "y", "φ") if planar else ("x", "y", "z", "rx", "ry", "rz")):
            axes[1].plot(t, r.arrays["rho"][:, i], lw=1.0, label=f"ρ_{name}")
        axes[1].set_ylabel("ρ [N s/m]")
        axes[1].legend(fontsize=7)
        for j in range(r.arrays["tau"].shape[1]):
            axes[2].plot(t, r.arrays["tau"][:, j], lw=1.0, label=f"τ_{j + 1}")
        axes[2].set_ylabel("τ [N m]")
        axes[2].legend(fontsize=7)
        timing = {"period error": "period_error", "compute": "compute"}
        for label, key in timing.items():
            axes[3].plot(t, r.scalars[key] * 1e6, lw=0.8, label=label)
        axes[3].set_ylabel("[µs]")
        axes[3].set_xlabel("t [s] from the first recorded sample")
        axes[3].legend(fontsize=7)
        for f in r.faults:
            for ax in axes:
                ax.axvline(f["t"] - r.t[0], color="red", lw=0.8)
            axes[0].annotate(f["code"], (f["t"] - r.t[0], 0), color="red", fontsize=8, rotation=90,
                             xycoords=("data", "axes fraction"), va="bottom")
        for ax in axes:
            ax.grid(alpha=0.3)
        axes[0].set_title(f"robot {robot}: {r.t.size} samples" + (", recording cut short" if not recording.complete
                                                                   else ""))
        path = out / f"{robot}.png"
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def pareto(sweeps: Mapping[str, Any], bound: Any, marks: Mapping[str, tuple[float, float]], path: Path,
           title: str) -> Path:
    """Settling time vs overshoot of every swept controller, each family's Pareto front, the bang-bang
    schedules (every switch time tried, the fastest overshoot-free one as a vertical line) and ``marks``
    (name → point: ★ for "…, best", ◆ for the rest)."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(12.5, 5.6), constrained_layout=True)
    for fam, sw in sweeps.items():
        color = COLORS.get(fam)
        ok = np.isfinite(sw.settling)
        ax.scatter(sw.settling[ok], sw.overshoot[ok], s=5, color=color, alpha=0.25, lw=0)
        front = sw.front()
        ax.step(sw.settling[front], sw.overshoot[front], "o-", where="post", color=color, lw=1.6, ms=3,
                label=f"{fam}: Pareto front ({ok.sum()} of {len(sw.laws)} settle)")
    ok = np.isfinite(bound.settling)
    ax.scatter(bound.settling[ok], bound.overshoot[ok], s=4, color="k", alpha=0.5, lw=0,
               label=f"bang-bang, c ∈ [{bound.c_min:.4g}, {bound.c_max:.4g}]: every switch time tried")
    if bound.best is not None:
        t = bound.settling[bound.best]
        ax.axvline(t, color="k", lw=1.2, ls="--", label=f"its fastest without overshoot: {t:.4g} s")
    for name, (t, os_) in marks.items():
        fam = name.removesuffix(", best")
        ax.plot([t], [os_], marker="*" if fam != name else "D", ms=13 if fam != name else 7, ls="none",
                color=COLORS.get(fam, "k"), mec="k", label=f"{LABELS.get(name, name)}: {t:.4g} s, {os_:.3g} %")
    ax.set_xscale("log")
    ax.set_yscale("symlog", linthresh=1.0)
    ax.set_ylim(bottom=-0.05)
    ax.set_xlabel("settling time (±2 %) [s]")
    ax.set_ylabel("overshoot [%]")
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=7.5, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
