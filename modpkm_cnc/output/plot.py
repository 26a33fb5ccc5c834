"""``modpkm-cnc plot``: the pre-flight report of a posted file as one PNG (matplotlib, Agg).

Panels, all from the file alone (positions by forward kinematics, rates by finite differences):
actuator positions within their strokes, velocities and accelerations as fractions of their limits
(the limit at ±1), the tool-tip speed against the programmed feed, and ψ (max and min) and κ along
the path against the machine's bounds. The title carries the verification verdict.
"""

from __future__ import annotations

import os

import numpy as np

from modpkm_cnc.output.export import atomic_write
from modpkm_cnc.output.verify import Replayed, Verification, check, replay

MAX_POINTS = 200_000  # per curve; longer streams are thinned evenly
_LEGEND = {"fontsize": 8, "loc": "upper left", "bbox_to_anchor": (1.005, 1.0), "borderaxespad": 0.0}


def _thin(n: int) -> np.ndarray:
    return np.arange(n) if n <= MAX_POINTS else np.linspace(0, n - 1, MAX_POINTS).round().astype(int)


def figure(rp: Replayed, verdict: Verification | None = None):
    """The report figure (a matplotlib Figure; nothing is shown or saved)."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.figure import Figure

    rec, mach = rp.rec, rp.rec.machine
    rate = rec.servo_rate
    t, q = rec.t, rec.q
    # the same differences as verify: (q[k+1] - q[k])·rate and (q[k+1] - 2 q[k] + q[k-1])·rate²
    vel = np.zeros_like(q)
    vel[:-1] = np.diff(q, axis=0) * rate
    acc = np.zeros_like(q)
    acc[1:-1] = (q[2:] - 2.0 * q[1:-1] + q[:-2]) * rate**2
    step = np.linalg.norm(rp.tip_steps(), axis=1)  # of the tool in use (G43): what the feed is for
    speed = np.concatenate([[0.0], step * rate])
    override = float(rec.job.get("options", {}).get("feed_override", 1.0))
    feed = rp.pmap.tip_feed(rp.located, override)
    travelled = np.concatenate([[0.0], np.cumsum(step)])

    fig = Figure(figsize=(16, 15), dpi=100, layout="constrained")
    axes = fig.subplots(5, 1)
    k = _thin(len(t))
    stroke = np.asarray(mach.stroke, float)
    vmax, amax = np.asarray(mach.vmax, float), np.asarray(mach.amax, float)
    for j, name in enumerate(rec.joint_names):
        lo, hi = stroke[j]
        used = (q[:, j] - lo) / (hi - lo)
        axes[0].plot(t[k], used[k], lw=1, label=f"{name} [{q[:, j].min():.1f}, {q[:, j].max():.1f}] of "
                     f"[{lo:g}, {hi:g}] mm")
        peak_v, peak_a = np.abs(vel[:, j]).max(initial=0), np.abs(acc[:, j]).max(initial=0)
        axes[1].plot(t[k], vel[k, j] / vmax[j], lw=1,
                     label=f"{name} peak {peak_v:.0f} of {vmax[j]:g} mm/s ({peak_v / vmax[j]:.0%})")
        axes[2].plot(t[k], acc[k, j] / amax[j], lw=0.8,
                     label=f"{name} peak {peak_a:.0f} of {amax[j]:g} mm/s² ({peak_a / amax[j]:.0%})")
    panels = ((axes[0], "actuator position within its stroke (0 = low end, 1 = high end)", (0, 1)),
              (axes[1], "actuator velocity / limit (finite differences)", (-1, 1)),
              (axes[2], "actuator acceleration / limit (finite differences)", (-1, 1)))
    for ax, title, lims in panels:
        for y in lims:
            ax.axhline(y, color="red", lw=1.2, ls="--")
        ax.set_title(title, loc="left")
        ax.set_xlabel("time (s)")
        ax.legend(**_LEGEND)
        ax.set_ylim(lims[0] - 0.1, lims[1] + 0.1)

    programmed = np.where(np.isfinite(feed), feed, np.nan) * 60.0
    axes[3].plot(t[k], speed[k] * 60.0, lw=1, label="tool-tip speed (from the actuator positions)")
    axes[3].plot(t[k], programmed[k], lw=1.2, color="black", ls="--",
                 label=f"programmed feed × override {override:g} (gaps: rapids)")
    axes[3].set_title("tool-tip speed against the programmed feed", loc="left")
    axes[3].set_xlabel("time (s)")
    axes[3].set_ylabel("mm/min")
    axes[3].legend(**_LEGEND)

    moving = np.concatenate([[True], np.any(np.diff(q, axis=0) != 0, axis=1)])
    idx = np.flatnonzero(moving)
    idx = idx[_thin(idx.size)]
    cond = mach.conditioning(rp.poses[idx])
    lo, hi = mach.psi_bounds
    ax = axes[4]
    ax.plot(travelled[idx], cond.psi[:, 0], lw=1, label=f"ψ max (peak {cond.psi[:, 0].max():.3f})")
    ax.plot(travelled[idx], cond.psi[:, -1], lw=1, label=f"ψ min (lowest {cond.psi[:, -1].min():.3f})")
    ax.plot(travelled[idx], cond.kappa, lw=1, label=f"κ (peak {cond.kappa.max():.3f}, bound "
            f"{mach.kappa_max:g})")
    for y in (lo, hi):
        ax.axhline(y, color="red", lw=1.2, ls="--")
    ax.set_title(f"conditioning along the path (ψ bounds [{lo:g}, {hi:g}] dashed)", loc="left")
    ax.set_xlabel("tool-tip distance travelled (mm)")
    ax.legend(**_LEGEND)

    verdict_text = ""
    if verdict is not None:
        failed = ", ".join(c.name for c in verdict.failed)
        verdict_text = "  —  verify: PASSED" if verdict.ok else f"  —  verify: FAILED ({failed})"
    fig.suptitle(f"{rec.job.get('program', rec.program_name)} on {mach.name}: {len(t)} samples at "
                 f"{rate:g} Hz, {float(t[-1] - t[0]) if len(t) else 0:.2f} s{verdict_text}",
                 fontsize=12, color="black" if verdict is None or verdict.ok else "red")
    return fig


def plot(path: str | os.PathLike, output: str | os.PathLike) -> Verification:
    """Write the report of ``path`` to ``output`` (PNG, atomically); returns the verification shown."""
    rp = replay(path)
    verdict = check(rp)
    fig = figure(rp, verdict)
    with atomic_write(output, "wb", (path,)) as f:
        fig.savefig(f, format="png")
    return verdict


__all__ = ["figure", "plot"]
