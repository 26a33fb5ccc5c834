"""The workspace map of ``modpkm-cnc analyze`` (the paper's Figure 5, for any machine file).

Translation panels: a slice through home (XY; for the Orthoglide also XZ) coloured by the condition
number kappa, with the psi bound contours, the singular curves (parallel: det A = 0; serial: a link
perpendicular to its rail, the reach boundary of a leg), the stroke limits, the declared workspace box
and the isotropic home. Rotary machines get a panel over the angles at home XY.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from . import analysis
from .machine import Machine

KAPPA_LEVELS = [1.0, 1.25, 1.5, 1.75, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0]


def _slice(m: Machine, cols: tuple[int, int], extent: np.ndarray, n: int):
    """Poses on an n×n grid over two axes, the others at home; returns the axes grids and the field."""
    u = np.linspace(extent[0, 0], extent[0, 1], n)
    v = np.linspace(extent[1, 0], extent[1, 1], n)
    uu, vv = np.meshgrid(u, v)
    poses = np.tile(m.home, (uu.size, 1))
    poses[:, cols[0]], poses[:, cols[1]] = uu.ravel(), vv.ravel()
    return uu, vv, analysis.field(m.geometry, m.stroke, poses)


def _extent(m: Machine, cols: tuple[int, int]) -> np.ndarray:
    rot = [m.axes[c] in "AB" for c in cols]
    reach = float(m.geometry.length[~m.geometry.leg_puu].max())
    out = []
    for c, is_rot in zip(cols, rot, strict=True):
        half = max(m.workspace_hi[c] - m.home[c], m.home[c] - m.workspace_lo[c])
        pad = min(2.5 * half, 89.0) if is_rot else max(1.05 * reach, 1.6 * half)
        out.append([m.home[c] - pad, m.home[c] + pad])
    return np.array(out)


def _panel(ax, m: Machine, cols: tuple[int, int], n: int = 301):
    import matplotlib.pyplot as plt

    extent = _extent(m, cols)
    uu, vv, f = _slice(m, cols, extent, n)
    shape = uu.shape
    kappa = np.clip(f.kappa, 1.0, KAPPA_LEVELS[-1]).reshape(shape)
    filled = ax.contourf(uu, vv, kappa, levels=KAPPA_LEVELS, cmap="viridis_r", extend="max")
    lo, hi = m.psi_bounds
    psi_max, psi_min = f.psi[:, 0].reshape(shape), f.psi[:, -1].reshape(shape)
    ax.contour(uu, vv, psi_max, levels=[hi], colors="tab:orange", linewidths=1.6)
    ax.contour(uu, vv, psi_min, levels=[lo], colors="tab:orange", linewidths=1.6, linestyles="dashed")
    ax.contour(uu, vv, f.parallel.reshape(shape), levels=[0.0], colors="red", linewidths=2.2)
    for k in range(f.reach.shape[1]):
        ax.contour(uu, vv, f.reach[:, k].reshape(shape), levels=[0.0], colors="black", linewidths=1.2,
                   linestyles="dotted")
    ax.contourf(uu, vv, (~f.in_stroke).reshape(shape).astype(float), levels=[0.5, 1.5], colors="none",
                hatches=["////"])
    ax.contour(uu, vv, f.in_stroke.reshape(shape).astype(float), levels=[0.5], colors="0.35",
               linewidths=0.8)
    (a, b) = cols
    corner = (m.workspace_lo[a], m.workspace_lo[b])
    size = (m.workspace_hi[a] - m.workspace_lo[a], m.workspace_hi[b] - m.workspace_lo[b])
    ax.add_patch(plt.Rectangle(corner, *size, fill=False, ec="white", lw=2.2))
    ax.add_patch(plt.Rectangle(corner, *size, fill=False, ec="black", lw=1.0, ls="--"))
    ax.plot(m.home[a], m.home[b], marker="*", ms=14, mfc="white", mec="black")
    unit = lambda c: "deg" if m.axes[c] in "AB" else "mm"  # noqa: E731
    ax.set_xlabel(f"{m.axes[a]} ({unit(a)})")
    ax.set_ylabel(f"{m.axes[b]} ({unit(b)})")
    others = [f"{m.axes[c]}={m.home[c]:g}" for c in range(len(m.axes)) if c not in cols]
    where = f" at {', '.join(others)}" if others else ""
    ax.set_title(f"{m.axes[a]}{m.axes[b]} slice{where}", fontsize=10)
    ax.set_aspect("equal" if all(m.axes[c] in "XYZ" for c in cols) else "auto")
    return filled


def _angle_curve(ax, m: Machine, col: int, n: int = 721) -> None:
    extent = _extent(m, (col, col))[0]
    poses = np.tile(m.home, (n, 1))
    poses[:, col] = np.linspace(extent[0], extent[1], n)
    f = analysis.field(m.geometry, m.stroke, poses)
    for k in range(f.psi.shape[1]):
        ax.plot(poses[:, col], f.psi[:, k], lw=1.4, label="psi" if k == 0 else None, color="tab:blue")
    ax.plot(poses[:, col], f.kappa, color="tab:green", lw=1.6, label="kappa")
    ax.plot(poses[:, col], np.abs(f.parallel), color="red", lw=1.2, label="|det A| (normalised)")
    for bound in m.psi_bounds:
        ax.axhline(bound, color="tab:orange", ls="--", lw=1)
    ax.axvspan(m.workspace_lo[col], m.workspace_hi[col], color="0.85", zorder=0, label="declared range")
    ax.set_ylim(0, 4.5)
    ax.set_xlabel(f"{m.axes[col]} (deg) at home X Y Z")
    ax.set_ylabel("psi, kappa")
    ax.set_title(f"rotation {m.axes[col]}", fontsize=10)
    ax.legend(fontsize=8, loc="upper center")


def draw(m: Machine, out: Path) -> None:
    """Write the map of machine ``m`` to ``out`` (PNG, Agg backend)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    axes = m.axes
    panels: list[tuple[int, int] | int] = [(axes.index("X"), axes.index("Y"))]
    if m.geometry.translation == "orthoglide":
        panels.append((axes.index("X"), axes.index("Z")))
    rot = m.geometry.rotation_axes
    if len(rot) == 2:
        panels.append((rot[1], rot[0]))  # B across, A up
    elif len(rot) == 1:
        panels.append(rot[0])
    count = len(panels)
    fig = plt.figure(figsize=(5.4 * count + 1.6, 7.2 if count == 1 else 6.6))
    spec = fig.add_gridspec(1, count + 1, width_ratios=[1.0] * count + [0.045], wspace=0.28)
    axs = [fig.add_subplot(spec[0, i]) for i in range(count)]
    filled = None
    with plt.rc_context({"hatch.color": "0.55", "hatch.linewidth": 0.5}):
        for ax, panel in zip(axs, panels, strict=True):
            if isinstance(panel, tuple):
                filled = _panel(ax, m, panel)
            else:
                _angle_curve(ax, m, panel)
    fig.colorbar(filled, cax=fig.add_subplot(spec[0, count]), label="condition number kappa (at P)")
    grid = analysis.grid(m.workspace_lo, m.workspace_hi, 9 if len(axes) > 3 else 21)
    cond = m.conditioning(grid)
    bounds = f"{m.psi_bounds[0]:g}..{m.psi_bounds[1]:g}"
    fig.suptitle(f"{m.name}: {m.description}\nover the declared workspace: psi in "
                 f"[{cond.psi.min():.3f}, {cond.psi.max():.3f}] (bounds {bounds}), "
                 f"kappa <= {cond.kappa.max():.2f}", fontsize=11)
    handles = [
        Line2D([], [], color="red", lw=2.2, label="parallel singularity (det A = 0)"),
        Line2D([], [], color="black", ls="dotted", lw=1.2,
               label="serial singularity (link normal to rail = reach limit)"),
        Line2D([], [], color="tab:orange", lw=1.6, label=f"psi max = {m.psi_bounds[1]:g}"),
        Line2D([], [], color="tab:orange", ls="dashed", lw=1.6, label=f"psi min = {m.psi_bounds[0]:g}"),
        Line2D([], [], color="0.35", lw=0.8, label="stroke limit (hatched: outside)"),
        Line2D([], [], color="black", ls="--", lw=1.0, label="declared workspace"),
        Line2D([], [], marker="*", ms=12, mfc="white", mec="black", ls="none", label="home (isotropic)"),
    ]
    fig.legend(handles=handles, loc="lower center", ncol=2 if count == 1 else 4, fontsize=9, frameon=False)
    fig.subplots_adjust(bottom=0.2 if count == 1 else 0.17, top=0.86, left=0.1 if count == 1 else 0.065,
                        right=0.93)
    fig.savefig(out, dpi=110)
    plt.close(fig)
