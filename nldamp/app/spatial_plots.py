"""Pictures of the study on real arms: F_n, the tangential drift and the orientation error against time, the
controllers overlaid; and the arm in 3-D at a few instants, a stick figure through its joint frames.

Needs matplotlib (``pip install 'nldamp[plot]'``); imported only when a picture is drawn (nldamp.app.plots).
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from nldamp.app.plots import COLORS, LABELS, _pyplot
from nldamp.sim.spatial_scenario import SpatialResult


def responses(results: Mapping[str, SpatialResult], out: Path) -> Path:
    """One figure, three panels: F_n with its reference, the drift [mm] and the orientation error [mrad]."""
    plt = _pyplot()
    first = next(iter(results.values()))
    sc = first.scenario
    fig, axes = plt.subplots(3, 1, figsize=(8, 9), sharex=True, constrained_layout=True)
    for name, r in results.items():
        style = {"color": COLORS.get(name), "lw": 1.2, "label": LABELS.get(name, name)}
        axes[0].plot(r.t, r.f_n, **style)
        axes[1].plot(r.t, 1e3 * r.drift, **style)
        axes[2].plot(r.t, 1e3 * r.orientation_error, **style)
        if r.metrics.fault:
            axes[0].axvline(r.t[-1], color=COLORS.get(name), ls=":", lw=1)
    axes[0].axhline(sc.force, color="k", ls="--", lw=0.8, label="reference")
    for ax, label in zip(axes, ("F_n = n·F [N]", "tangential drift [mm]", "orientation error, held axes [mrad]"),
                         strict=True):
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    axes[2].set_xlabel("t [s]")
    axes[0].set_title(f"{sc.name} (variant {sc.variant}): pressing on a table, control at {first.rate_hz:g} Hz"
                      + ("; dotted: the run ended with a fault" if any(r.metrics.fault for r in results.values())
                         else ""))
    path = out / "responses.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def arm_3d(result: SpatialResult, out: Path, label: str) -> Path:
    """The arm at the start, at first contact, shortly after and at the end, above the table."""
    plt = _pyplot()
    sc = result.scenario
    touching = np.flatnonzero(result.f_n > 0)
    t_c = float(result.t[touching[0]]) if touching.size else float(result.t[-1])
    instants = [0.0, t_c, t_c + 0.05, float(result.t[-1])]
    fig = plt.figure(figsize=(8, 7), constrained_layout=True)
    ax: Any = fig.add_subplot(projection="3d")
    cmap = plt.get_cmap("viridis")
    pts_all = []
    for j, tt in enumerate(instants):
        k = min(int(np.searchsorted(result.t, tt)), result.t.size - 1)
        pts = sc.arm.points(result.q[k])
        pts_all.append(pts)
        ax.plot(pts[:, 0], pts[:, 1], pts[:, 2], "-o", color=cmap(j / (len(instants) - 1)), lw=2, ms=3,
                label=f"t = {result.t[k]:.3f} s")
    allp = np.concatenate(pts_all)
    c = np.asarray(sc.contact.point, dtype=float)
    span = 0.25
    xx, yy = np.meshgrid([c[0] - span, c[0] + span], [c[1] - span, c[1] + span])
    ax.plot_surface(xx, yy, np.full_like(xx, c[2]), color="burlywood", alpha=0.4)
    lo, hi = np.minimum(allp.min(axis=0), c - span), np.maximum(allp.max(axis=0), c + span)
    mid, half = (lo + hi) / 2, float(np.max(hi - lo)) / 2
    ax.set(xlim=(mid[0] - half, mid[0] + half), ylim=(mid[1] - half, mid[1] + half),
           zlim=(mid[2] - half, mid[2] + half), xlabel="x [m]", ylabel="y [m]", zlabel="z [m]")
    ax.set_title(f"{sc.name}, {LABELS.get(label, label)}: contact at t = {t_c:.3f} s")
    ax.legend(fontsize=8)
    path = out / "arm3d.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
