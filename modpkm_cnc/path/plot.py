"""Picture of a tool path: programmed polyline, blended path, stops; whole part and one corner zoomed.

Matplotlib with the Agg backend (no display needed). XY projection of the tool tip (mm).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from modpkm_cnc.interpreter.moves import Move
from modpkm_cnc.path.build import PathOptions, build_path
from modpkm_cnc.path.run import Run, Stop

_SAMPLES = {"line": 2, "rotary": 2, "arc": 48, "helix": 48, "blend": 24}


@dataclass
class Drawn:
    """Polylines (NaN separated, (k, naxes)) of a built path, its blends and its stops."""

    feed: np.ndarray
    rapid: np.ndarray
    blends: np.ndarray
    turns: list[tuple[float, np.ndarray, float, int]]  # (XY turn rad, mid pose, XY chord mm, blend index)
    profiles: list[tuple[np.ndarray, np.ndarray, np.ndarray]]  # per blend: s - s_corner, blended, programmed
    stops: list[tuple[Stop, np.ndarray]]
    counts: Counter
    n_runs: int
    n_pieces: int


def sample_run(run: Run, which: np.ndarray) -> np.ndarray:
    """Poses along the pieces selected by ``which`` (bool per piece), NaN rows between pieces."""
    idx = np.flatnonzero(which)
    if idx.size == 0:
        return np.empty((0, len(run.axes)))
    n = np.array([_SAMPLES[run.kinds[i]] for i in idx])
    a, b = run.breaks[idx], run.breaks[idx + 1]
    f = np.concatenate([np.linspace(0, 1, k) for k in n])
    rep = np.repeat(np.arange(idx.size), n)
    X = run.evaluate(a[rep] + f * (b - a)[rep])
    # A NaN row after each piece keeps matplotlib from joining separate pieces.
    ends = np.cumsum(n)
    return np.insert(X, ends, np.nan, axis=0)


def draw(moves: Iterable[Move], axes: tuple[str, ...], options: PathOptions, source: str) -> Drawn:
    feed, rapid, blends, turns, stops, profiles = [], [], [], [], [], []
    counts: Counter = Counter()
    last_end = None
    n_runs = n_pieces = 0
    # Corners are ranked as seen in the picture: by the turn of the XY projection of the tip.
    tip = [axes.index("X"), axes.index("Y")]
    for item in build_path(moves, axes=axes, options=options, source=source):
        if isinstance(item, Stop):
            counts[item.reason] += 1
            if last_end is not None:
                stops.append((item, last_end))
            continue
        n_runs += 1
        n_pieces += item.n_pieces
        isb = np.array(item.kinds) == "blend"
        feed.append(sample_run(item, ~item.rapid))
        rapid.append(sample_run(item, item.rapid))
        blends.append(sample_run(item, isb))
        k = np.flatnonzero(isb)
        if k.size:
            a, b = item.breaks[k], item.breaks[k + 1]
            t0, t1 = item.evaluate(a, 1)[:, tip], item.evaluate(b, 1)[:, tip]
            nn = np.linalg.norm(t0, axis=1) * np.linalg.norm(t1, axis=1)
            # A corner with a (nearly) vertical neighbour does not show in XY: rank it last.
            cosang = np.where(nn > 1e-2, np.einsum("ij,ij->i", t0, t1) / np.maximum(nn, 1e-300), 1.0)
            mid = item.evaluate((a + b) / 2)
            chord = np.linalg.norm(item.evaluate(b)[:, tip] - item.evaluate(a)[:, tip], axis=1)
            first = len(profiles)
            turns.extend(zip(np.arccos(np.clip(cosang, -1, 1)), mid, chord, range(first, first + k.size),
                             strict=True))
            profiles.extend(_profiles(item, a, b))
        last_end = item.evaluate(np.array([item.length]))[0]

    def cat(xs: list[np.ndarray]) -> np.ndarray:
        return np.concatenate(xs) if xs else np.empty((0, len(axes)))
    return Drawn(cat(feed), cat(rapid), cat(blends), turns, profiles, stops, counts, n_runs, n_pieces)


def _profiles(run: Run, a: np.ndarray, b: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Rotary axes around each blend [a, b]: blended, and programmed (linear on each straight neighbour,
    continued from the blend ends to the corner at the middle), against s minus the corner's s."""
    rot = [i for i, ax in enumerate(run.axes) if ax not in "XYZ"]
    out = []
    for lo, hi in zip(a, b, strict=True):
        w = hi - lo
        s = np.linspace(max(lo - w, 0.0), min(hi + w, run.length), 121)
        X = run.evaluate(s)[:, rot]
        mid = (lo + hi) / 2
        p0, d0 = run.evaluate(np.array([lo]))[0, rot], run.evaluate(np.array([lo]), 1)[0, rot]
        p1, d1 = run.evaluate(np.array([hi]))[0, rot], run.evaluate(np.array([hi]), 1)[0, rot]
        prog = np.where((s < mid)[:, None], p0 + (s - lo)[:, None] * d0, p1 + (s - hi)[:, None] * d1)
        prog = np.where(((s < lo) | (s > hi))[:, None], X, prog)
        out.append((s - mid, X, prog))
    return out


def _exact(moves: list[Move]) -> list[Move]:
    """The programmed path: the same moves kept exactly (no blending, no G64 Q merging)."""
    return [m._replace(path_mode="exact_path", q_tol=0.0) if m.kind in ("feed", "arc", "rapid")
            else m for m in moves]


def _sharpest_blend(d: Drawn, P: float, ix: int, iy: int) -> tuple[tuple[float, float, float], int] | None:
    """Zoom window on the blend turning the tip the most (the most telling corner), and its index."""
    if not d.turns:
        return None
    _, mid, chord, k = max(d.turns, key=lambda t: t[0])
    return (float(mid[ix]), float(mid[iy]), float(max(1.2 * chord, 8 * P))), k


def plot_path(moves: list[Move], out: Path, *, axes: tuple[str, ...], options: PathOptions,
              source: str = "<program>", zoom: tuple[float, float, float] | None = None,
              title: str = "") -> dict:
    """Write the picture to ``out`` (PNG); returns a summary (counts, zoom window)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    ix, iy = axes.index("X"), axes.index("Y")
    blended = draw(moves, axes, options, source)
    programmed = draw(_exact(moves), axes, options, source)
    # The band shows the tolerance the program mostly runs under (G64 P, else the default).
    tols = Counter(m.p_tol if m.p_tol > 0 else options.path_tolerance for m in moves
                   if m.kind in ("feed", "arc", "rapid"))
    P = tols.most_common(1)[0][0] if tols else options.path_tolerance
    blend_k = None
    if zoom is None:
        found = _sharpest_blend(blended, P, ix, iy)
        if found is not None:
            zoom, blend_k = found
    elif blended.turns:
        # The blend nearest the requested window centre gets the orientation strip.
        blend_k = min(blended.turns, key=lambda t: np.hypot(t[1][ix] - zoom[0], t[1][iy] - zoom[1]))[3]
    profile = blended.profiles[blend_k] if blend_k is not None else None
    show_rot = profile is not None and profile[1].size and np.ptp(profile[1], axis=0).max() > 1e-9

    fig = plt.figure(figsize=(15, 9.5 if show_rot else 7.5), layout="constrained")
    grid = fig.add_gridspec(2 if show_rot else 1, 2, height_ratios=[3, 1] if show_rot else [1])
    full, near = fig.add_subplot(grid[:, 0]), fig.add_subplot(grid[0, 1])
    if show_rot:
        _orientation(fig.add_subplot(grid[1, 1]), profile, [a for a in axes if a not in "XYZ"],
                     options.orientation_tolerance)
    c = blended.counts
    stop_text = ", ".join(f"{k} {v}" for k, v in sorted(c.items(), key=lambda kv: -kv[1]))
    full.set_title(f"{title or source}\n{blended.n_runs} runs, {blended.n_pieces} pieces, "
                   f"{len(blended.turns)} blends; stops: {stop_text}", fontsize=9)
    _panel(full, programmed, blended, ix, iy, None, P)
    if zoom is not None:
        x0, y0, r = zoom
        full.add_patch(plt.Rectangle((x0 - r, y0 - r), 2 * r, 2 * r, fill=False, ec="tab:green", lw=1.2))
        origin = "G64 P of the program" if P != options.path_tolerance else "default"
        near.set_title(f"zoom at X{x0:.5g} Y{y0:.5g} (±{r:.3g} mm)\ngreen band: programmed path ± P "
                       f"(P = {P:g} mm, {origin})",
                       fontsize=9)
        _panel(near, programmed, blended, ix, iy, zoom, P)
    else:
        near.set_title("no blended corner to zoom on")
        near.axis("off")
    full.legend(loc="best", fontsize=7, framealpha=0.85)
    near.legend(loc="upper right", fontsize=7, framealpha=0.85)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return {"runs": blended.n_runs, "pieces": blended.n_pieces, "blends": len(blended.turns),
            "stops": dict(blended.counts), "zoom": zoom}


def _orientation(ax, profile, names: list[str], otol: float) -> None:
    """Rotary axes through the zoomed corner: blended vs programmed (at the same path parameter)."""
    s, X, prog = profile
    for i, name in enumerate(names):
        if np.ptp(X[:, i]) <= 1e-9 and np.ptp(prog[:, i]) <= 1e-9:
            continue
        (line,) = ax.plot(s, X[:, i], lw=1.5, label=f"{name} tool path")
        ax.plot(s, prog[:, i], color=line.get_color(), lw=0.8, ls="--", label=f"{name} programmed")
    dev = np.linalg.norm(X - prog, axis=1).max()
    ax.set_title(f"rotary axes through the zoomed corner: largest deviation {dev:.3g} deg "
                 f"(tolerance {otol:g} deg)", fontsize=9)
    ax.set_xlabel("path parameter from the corner (mm of tip travel)")
    ax.set_ylabel("deg")
    ax.grid(True, lw=0.3, alpha=0.5)
    ax.legend(fontsize=7, loc="best")


def _panel(ax, programmed: Drawn, blended: Drawn, ix: int, iy: int,
           zoom: tuple[float, float, float] | None, P: float) -> None:
    zoomed = zoom is not None
    if zoomed:
        x0, y0, r = zoom
        ax.set_xlim(x0 - r, x0 + r)
        ax.set_ylim(y0 - r, y0 + r)
        ax.set_aspect("equal", adjustable="box")
        # A stroke of width 2P with round caps and joins is exactly the set of points within P of the
        # programmed path: the tolerance tube, drawn to scale.
        fig = ax.figure
        fig.canvas.draw()
        width_pt = ax.get_window_extent().width * 72 / fig.dpi * (2 * P) / (2 * r)
        p = programmed.feed
        ax.plot(p[:, ix], p[:, iy], color="tab:green", alpha=0.25, lw=max(width_pt, 0.5),
                solid_capstyle="round", solid_joinstyle="round")
        ax.plot([], [], color="tab:green", alpha=0.25, lw=8, label=f"programmed ± P (P = {P:g} mm)")
    else:
        ax.set_aspect("equal", adjustable="datalim")
    p, pr = programmed.feed, programmed.rapid
    ax.plot(p[:, ix], p[:, iy], color="0.45", lw=0.8, label="programmed (feed)")
    ax.plot(pr[:, ix], pr[:, iy], color="0.6", lw=0.8, ls=":", label="programmed (rapid)")
    ax.plot(blended.feed[:, ix], blended.feed[:, iy], color="tab:blue", lw=1.4 if zoomed else 0.7,
            label="tool path (feed)")
    ax.plot(blended.rapid[:, ix], blended.rapid[:, iy], color="tab:orange", lw=1.0, ls="--",
            label="tool path (rapid)")
    if zoomed:
        b = blended.blends
        ax.plot(b[:, ix], b[:, iy], color="tab:red", lw=2.0, label="corner blends (G2 quintic)")
    groups = {"corner": [], "reversal": [], "other": []}
    for st, pos in blended.stops:
        groups[st.reason if st.reason in groups else "other"].append((st, pos))
    style = {"corner": ("X", "crimson", "stop: unblendable corner"),
             "reversal": ("X", "purple", "stop: reversal"),
             "other": ("o", "black", "stop: event, exact stop or rapid/feed")}
    for key, items in groups.items():
        if not items:
            continue
        mk, col, label = style[key]
        xy = np.array([pos[[ix, iy]] for _, pos in items])
        ax.plot(xy[:, 0], xy[:, 1], mk, color=col, ms=8 if zoomed else 4,
                mfc="none" if mk == "o" else col, ls="none", label=label)
        if zoomed:
            x0, y0, r = zoom
            for st, pos in items:
                if abs(pos[ix] - x0) < r and abs(pos[iy] - y0) < r:
                    ax.annotate(f"{st.reason} (line {st.line})", (pos[ix], pos[iy]), xytext=(6, 6),
                                textcoords="offset points", fontsize=8)
    ax.set_xlabel("X (mm)")
    ax.set_ylabel("Y (mm)")
    ax.grid(True, lw=0.3, alpha=0.5)
