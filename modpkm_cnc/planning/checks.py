"""Dense checks along a run: poses before planning, limits between gridpoints, sampled output after.

Everything is vectorised over points; failures raise :class:`PlanningError` naming the G-code file and
line (``run.line_at``), the actuator or index, the value and the bound.
"""

from __future__ import annotations

import functools
import re
from dataclasses import dataclass, field

import numpy as np

from modpkm_cnc.errors import KinematicsError, PlanningError
from modpkm_cnc.planning.joint_path import JointSpace
from modpkm_cnc.planning.kernels import block_stats, feed_worst, stage_worst, worst_ratios


def piece_breaks(run) -> np.ndarray:
    """Piece boundaries of ``run`` including 0 and its length, strictly increasing (mm)."""
    length = float(run.length)
    b = np.asarray(getattr(run, "breaks", ()), dtype=float)
    b = np.unique(np.clip(np.concatenate([[0.0], b, [length]]), 0.0, length))
    keep = np.concatenate([[True], np.diff(b) > 1e-9 * max(length, 1.0)])
    b = b[keep]
    b[-1] = length
    return b


def subdivide(breaks: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Points splitting piece k = [breaks[k], breaks[k+1]] into ``counts[k]`` equal parts; all breaks kept."""
    # Capped: a piece that long (a coordinate near 1e37) is outside every machine, and its first points
    # fail the reach check.
    counts = np.asarray(np.nan_to_num(np.clip(counts, 1, 2**20), nan=1.0), dtype=np.int64)
    start = np.repeat(breaks[:-1], counts)
    step = np.repeat(np.diff(breaks) / counts, counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return np.concatenate([start + k * step, breaks[-1:]])


def dense_parameters(run, step: float, rotary: tuple[int, ...] = (), deg_step: float = np.inf) -> np.ndarray:
    """Path parameters every <= ``step`` of the path parameter (mm of tip travel, deg on rotary-only
    pieces) and every <= ``deg_step`` deg of motion of the pose columns ``rotary`` (A, B), and at every
    piece break. The path parameter alone would put two points on a reorientation about a tip that
    moves 1 µm, whatever its angle (a bug hunt ran an actuator 10 mm past its stroke through one)."""
    b = piece_breaks(run)
    counts = np.ceil(np.diff(b) / step)
    if rotary and b.size > 1:
        f = np.linspace(0.0, 1.0, 5)  # the angles' variation over each piece (blends need not be linear)
        ang = run.evaluate((b[:-1, None] + np.diff(b)[:, None] * f).ravel())[:, list(rotary)]
        span = np.abs(np.diff(ang.reshape(b.size - 1, f.size, len(rotary)), axis=1)).sum(axis=1).max(axis=1)
        counts = np.maximum(counts, np.ceil(span / deg_step))
    return subdivide(b, counts)


def _line(run, s: float) -> int:
    try:
        return int(run.line_at(float(s)))
    except Exception:  # a run without line information still gets a useful message
        return 0


def fail(run, file: str, s: float, message: str) -> PlanningError:
    where = f"{s:.3f}" if abs(s) < 1e9 else f"{s:.4g}"
    return PlanningError(f"{message} (at s = {where} {_unit(run, s)} of the run)", file=file,
                         line=_line(run, s))


def _unit(run, s: float) -> str:
    """The path parameter's unit at ``s``: deg on a rotary-only piece (the tip at rest), else mm."""
    try:
        return "deg" if run.kinds[int(run.piece_index(np.array([float(s)]))[0])] == "rotary" else "mm"
    except Exception:  # a run without piece kinds: its parameter is the tip's arc length
        return "mm"


@dataclass(frozen=True)
class Extremes:
    """Worst conditioning over a run's checked poses: each as (value, s in mm where it occurs); values
    are psi (dimensionless, see :mod:`~modpkm_cnc.kinematics.analysis`) and kappa = psi_max/psi_min."""

    psi_max: tuple[float, float] = (-np.inf, 0.0)
    psi_min: tuple[float, float] = (np.inf, 0.0)
    kappa_max: tuple[float, float] = (-np.inf, 0.0)

    def merged(self, cond, s: np.ndarray) -> Extremes:
        """These and those of ``cond`` (a :class:`~modpkm_cnc.kinematics.analysis.Conditioning` of the
        poses at ``s``), whichever is worse."""
        def worse(old, values, pick, better):
            i = int(pick(values))
            return (float(values[i]), float(s[i])) if better(values[i], old[0]) else old

        # psi rows are sorted, largest first; the check passed, so every value is finite
        return Extremes(worse(self.psi_max, cond.psi[:, 0], np.argmax, np.greater),
                        worse(self.psi_min, cond.psi[:, -1], np.argmin, np.less),
                        worse(self.kappa_max, cond.kappa, np.argmax, np.greater))


def check_poses(space: JointSpace, file: str, step: float = 0.5, chunk: int = 100_000) -> Extremes:
    """Every pose every <= ``step`` mm (and every ``step`` mm of the rotation module's lever arm turned)
    reachable, inside the strokes and the conditioning bounds; returns the worst conditioning over those
    poses (the summary's, at no extra kinematics).

    Delegates to ``machine.check`` (reach, stroke, psi/kappa, singularity margins) in chunks.
    """
    mach = space.machine
    rotary = tuple(i for i, a in enumerate(mach.axes) if a in ("A", "B", "C"))
    # a degree moves the parts by about the lever arm's arc: as many degrees as make ``step`` mm there
    deg_step = step / (float(getattr(mach, "lever_arm", 1.0)) * np.pi / 180.0)
    s_all = dense_parameters(space.run, step, rotary, deg_step)
    worst = Extremes()
    for k in range(0, s_all.size, chunk):
        s = s_all[k:k + chunk]
        with np.errstate(over="ignore", invalid="ignore"):  # huge poses are out of reach, not warnings
            exc, cond = _first_error(space.machine, space.poses(s))
        if exc is not None:
            where = s[min(max(int(exc.index), 0), s.size - 1)]
            unit = f" {exc.unit}" if exc.unit else ""
            detail = re.sub(r"^pose \d+: ", "", str(exc))  # the batch index means nothing to a user
            kind = _KIND.get(type(exc).__name__, "kinematics")
            # The models' own messages name the value and the bound ("joint q1 = 660.5 mm is above its
            # stroke max 660 mm by ..."; "out of reach of leg q1: the attachment point is ..."): once.
            if detail.startswith(kind):
                text = detail
            elif exc.what and f"{exc.what} = " in detail:
                text = f"{kind}: {detail}"
            else:
                text = f"{kind}: {exc.what} = {exc.value:.6g}{unit}, bound {exc.bound:.6g}{unit}: {detail}"
            raise fail(space.run, file, where, text) from exc
        if cond is not None:  # a machine model may check without reporting its conditioning
            worst = worst.merged(cond, s)
    return worst


_KIND = {"ReachError": "out of reach", "StrokeError": "actuator stroke", "ConditioningError": "conditioning"}


def _first_error(machine, poses: np.ndarray):
    """(the violation at the lowest pose index, None) or (None, the conditioning of all poses):
    ``check`` may report reach over the whole batch before strokes or conditioning, so the poses before
    a reported index are checked again."""
    found = None
    while poses.shape[0]:
        try:
            cond = machine.check(poses)
            return found, (cond if found is None else None)
        except KinematicsError as exc:
            found = exc
            poses = poses[:max(int(exc.index), 0)]
    return found, None


def check_corners(space: JointSpace, file: str, tol: float = 1e-3) -> None:
    """Path tangent x'(s) continuous across every interior piece break (relative jump <= ``tol``).

    TOPP-RA crosses an unblended corner at full speed (an infinite acceleration), so a run must not
    contain one: the tool path stage blends corners or ends the run there. The joint tangent
    q' = J⁻¹·x' jumps exactly when x' does (IK is smooth inside the checked workspace), so the cheaper
    pose tangent is compared.
    """
    edges = piece_breaks(space.run)
    b = edges[1:-1]
    if b.size == 0:
        return
    # Step off each break by a tiny fraction of its shorter neighbour: a tight blend turns fast, so an
    # absolute step could itself look like a corner; never below the float resolution of s.
    pieces = np.diff(edges)
    eps = np.maximum(1e-6 * np.minimum(pieces[:-1], pieces[1:]), 64 * np.spacing(max(space.length, 1.0)))
    before = np.asarray(space.run.evaluate(b - eps, 1), dtype=float)
    after = np.asarray(space.run.evaluate(b + eps, 1), dtype=float)
    scale = np.maximum(np.linalg.norm(before, axis=1), np.linalg.norm(after, axis=1))
    jump = np.linalg.norm(after - before, axis=1) / np.where(scale > 0, scale, 1.0)
    bad = np.flatnonzero(jump > tol)
    if bad.size:
        k = bad[0]
        raise fail(space.run, file, b[k], f"corner not blended: path tangent jumps by {jump[k]:.3g} "
                   f"(relative, bound {tol:g}); blend it (G64) or stop there (G61)")


@functools.cache
def stage_fractions(points: int, clustered: bool = False) -> np.ndarray:
    """Where the check points of a stage sit, as fractions of it (points,): evenly spaced, or
    clustered towards both ends (read-only: one array per arguments)."""
    k = np.arange(1, points + 1)
    f = 0.5 * (1 - np.cos(np.pi * k / (points + 1))) if clustered else k / (points + 1)
    f.setflags(write=False)
    return f


def _end_ratios(sd, sdd, vmax, amax, ends) -> np.ndarray:
    """Worst ratio per stage at its two gridpoints (start: right values, end: left limits)."""
    dq, ddq, dq_left, ddq_left = ends
    x = sd**2
    return np.maximum(worst_ratios(x[:-1], sdd, dq[:-1], ddq[:-1], vmax, amax),
                      worst_ratios(x[1:], sdd, dq_left[1:], ddq_left[1:], vmax, amax))


class _Rows:
    """Evaluated values of one kind, a row per stage, appended as they come; ``slot`` (N,) maps the
    stages of the bound window to their rows (-1: not evaluated yet)."""

    def __init__(self, shapes: list[tuple[int, ...]]) -> None:
        self.arrays = [np.empty((0, *shape)) for shape in shapes]
        self.used = 0
        self.slot = np.zeros(0, dtype=np.int64)
        self.whole = False  # row k is stage k of the bound window, for every stage

    def rebind(self, slot: np.ndarray) -> None:
        """Take a new slot map; rows no window stage maps to any more are dropped once they are most
        of the store (the store stays a few windows long)."""
        self.slot, self.whole = slot, False
        if self.used > 4096:
            live = np.flatnonzero(slot >= 0)
            if self.used > 4 * max(live.size, 1024):
                rows = slot[live]
                self.arrays = [a[rows] for a in self.arrays]
                slot[live] = np.arange(live.size)
                self.used = live.size

    def add(self, stages: np.ndarray, values: list[np.ndarray]) -> None:
        if self.used == 0 and stages.size == self.slot.size and np.all(np.diff(stages) > 0):
            # every stage of a fresh window, in order: the values become the store, no copy
            self.arrays, self.used, self.whole = values, stages.size, True
            self.slot = np.arange(stages.size)
            return
        end = self.used + stages.size
        if end > self.arrays[0].shape[0]:
            size = max(2 * self.arrays[0].shape[0], end)
            grown = [np.empty((size, *a.shape[1:])) for a in self.arrays]
            for g, a in zip(grown, self.arrays, strict=True):
                g[:self.used] = a[:self.used]
            self.arrays = grown
        for a, v in zip(self.arrays, values, strict=True):
            a[self.used:end] = v
        self.slot[stages] = np.arange(self.used, end)
        self.used = end


class StageGeometry:
    """What the check between gridpoints needs of a stage that depends only on its two gridpoints:
    dq/ds and d²q/ds² at its ``points`` sparse and ``near_points`` dense check points, and the feed cap
    (mm/s, inf on rapids) at ``feed_points`` evenly spaced interior points.

    A re-solve after a refinement, and the next window on its overlap, leave most stages as they were:
    their values are looked up by (s_i, s_{i+1}) (exact floats) instead of evaluated again. Values are
    evaluated on first use, for the stages of the window last bound (:meth:`bind`).
    ``feed_cap(s)``: the cap at path parameters ``s`` (n,).
    """

    def __init__(self, space: JointSpace, feed_cap, points: int = 2, near_points: int = 9,
                 feed_points: int = 7) -> None:
        self.space, self.feed_cap = space, feed_cap
        self.fractions = {"sparse": stage_fractions(points), "dense": stage_fractions(near_points, True),
                          "caps": stage_fractions(feed_points)}
        nj = space.dof
        self.rows = {"sparse": _Rows([(points, nj)] * 2), "dense": _Rows([(near_points, nj)] * 2),
                     "caps": _Rows([(feed_points,)])}
        self.s = self.ds = np.zeros(0)

    def bind(self, s: np.ndarray) -> None:
        """Take the stages of gridpoints ``s`` (strictly increasing), keeping the values of those
        already evaluated."""
        old, n = self.s, s.size - 1
        if old.size > 1 and n > 0:
            i = np.minimum(np.searchsorted(old[:-1], s[:-1]), old.size - 2)
            same = (old[i] == s[:-1]) & (old[i + 1] == s[1:])
            for rows in self.rows.values():
                rows.rebind(np.where(same, rows.slot[i], -1))
        else:
            for rows in self.rows.values():
                rows.rebind(np.full(max(n, 0), -1, dtype=np.int64))
        self.s, self.ds = s, np.diff(s)

    def get(self, kind: str, idx: np.ndarray, also: tuple[str, np.ndarray] | None = None) -> tuple:
        """Values of ``kind`` at the points of stages ``idx``, flattened to (len(idx)·k, ...): (dq, ddq)
        for "sparse" and "dense", (caps,) for "caps". ``also``: another derivative kind and its stages,
        whose missing values are evaluated in the same kinematics call (a call costs as much as a few
        hundred points)."""
        self._fill([(kind, idx)] if also is None else [(kind, idx), also])
        rows = self.rows[kind]
        if rows.whole and idx.size == rows.slot.size and np.all(np.diff(idx) > 0):  # idx = every stage
            return tuple(a.reshape(-1, *a.shape[2:]) for a in rows.arrays)
        at = rows.slot[idx]
        return tuple(a[at].reshape(-1, *a.shape[2:]) for a in rows.arrays)

    def _fill(self, requests) -> None:
        todo = []
        for kind, idx in requests:
            missing = idx[self.rows[kind].slot[idx] < 0]
            if missing.size:
                todo.append((kind, missing))
        if not todo:
            return
        s0, ds = self.s[:-1], self.ds
        points = [(s0[m][:, None] + ds[m][:, None] * self.fractions[kind]).ravel() for kind, m in todo]
        if todo[0][0] == "caps":
            results = [(np.asarray(self.feed_cap(points[0]), dtype=float),)]
        elif len(todo) == 1:
            results = [self.space.derivatives(points[0])[1:]]
        else:
            dq, ddq = self.space.derivatives(np.concatenate(points))[1:]
            cut = points[0].size
            results = [(dq[:cut], ddq[:cut]), (dq[cut:], ddq[cut:])]
        for (kind, m), arrays in zip(todo, results, strict=True):
            k = self.fractions[kind].size
            self.rows[kind].add(m, [a.reshape(m.size, k, *a.shape[1:]) for a in arrays])


def stage_ratios(
    geometry: StageGeometry, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray, vmax: np.ndarray,
    amax: np.ndarray, inside_caps: np.ndarray, near: float = 0.99, ends: tuple | None = None,
    todo: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Worst |q̇|/vmax or |q̈|/amax, and worst ṡ/feed cap, per stage (N,) at interior points.

    Exact constant-acceleration model: ṡ² = ṡ_i² + 2·s̈_i·(s - s_i) on stage i. Stages whose ratio
    at the sparse interior points of ``geometry`` (bound to ``s``), or at their gridpoints (``ends`` =
    (dq, ddq, dq_left, ddq_left) at ``s``, when given), exceeds ``near`` are looked at again on its
    dense points: a stage that starts on an active limit often peaks just after it. ``inside_caps``
    (N, F): the feed cap at the geometry's F feed points of every stage (it can vary fast inside a blend,
    so it gets points of its own). ``todo`` (N,) bool: only these stages are checked, the others get 0.
    """
    n = s.size - 1
    idx = np.arange(n) if todo is None else np.flatnonzero(todo)
    ds, sd0, u = np.diff(s)[idx], sd[:-1][idx], sdd[idx]
    at_ends = np.zeros(idx.size) if ends is None else _end_ratios(sd, sdd, vmax, amax, ends)[idx]
    # The dense points of the stages already close at their gridpoints come along with everyone's
    # sparse points.
    pre = np.flatnonzero(at_ends > near)
    dq, ddq = geometry.get("sparse", idx, also=("dense", idx[pre]))
    j = stage_worst(sd0, u, ds, geometry.fractions["sparse"], dq, ddq, vmax, amax)
    close = np.flatnonzero(np.maximum(j, at_ends) > near)  # pre and those the sparse points found
    if close.size:
        dq, ddq = geometry.get("dense", idx[close])
        j[close] = np.maximum(j[close], stage_worst(sd0[close], u[close], ds[close],
                                                    geometry.fractions["dense"], dq, ddq, vmax, amax))
    joint, feed = np.zeros(n), np.zeros(n)
    joint[idx] = j
    feed[idx] = feed_worst(sd0, u, ds, stage_fractions(inside_caps.shape[1]), inside_caps[idx])
    return joint, feed


@dataclass
class SampleReport:
    """Running maxima over sampled blocks (joint units per s, s², s³); ratios are to the machine's own
    limits (so with a 2 % margin they stay <= 0.98)."""

    joint_names: tuple[str, ...]
    vmax: np.ndarray          # machine limits (without the margin)
    amax: np.ndarray
    samples: int = 0
    max_vel: np.ndarray = field(default=None)
    max_acc: np.ndarray = field(default=None)
    max_jerk: np.ndarray = field(default=None)
    max_feed_ratio: float = 0.0   # sampled ṡ / programmed cap (x override)
    max_tip_speed: float = 0.0    # mm/s, X Y Z of the tool tip

    def __post_init__(self) -> None:
        nj = len(self.joint_names)
        for name in ("max_vel", "max_acc", "max_jerk"):
            if getattr(self, name) is None:
                setattr(self, name, np.zeros(nj))

    @property
    def vel_ratio(self) -> float:
        return float(np.max(self.max_vel / self.vmax))

    @property
    def acc_ratio(self) -> float:
        return float(np.max(self.max_acc / self.amax))


def check_block(
    report: SampleReport, run, file: str, s: np.ndarray, sd: np.ndarray, dq: np.ndarray, ddq: np.ndarray,
    dt: float, feed_cap: np.ndarray | None = None, tip_speed: np.ndarray | None = None,
    tol: float = 1e-6, prev_acc: np.ndarray | None = None, limits: tuple | None = None,
) -> None:
    """Check one block of samples, update ``report``; raise :class:`PlanningError` on a violation.

    ``limits`` = (vmax, amax) to hold within relative ``tol`` (default the report's machine limits; the
    sampler passes the plan's, i.e. after the margin). ``dq``/``ddq`` (n, nj) are sampled joint velocity
    and acceleration; jerk is their finite difference (``prev_acc`` the last acceleration of the previous
    block, to difference across blocks).
    """
    if s.size == 0:
        return
    report.samples += s.size
    vlim, alim = limits if limits is not None else (report.vmax, report.amax)
    worst, at, peak, jerk = block_stats(dq, ddq, vlim, alim, prev_acc, dt)
    for m, (what, values, limit) in enumerate((("velocity", dq, vlim), ("acceleration", ddq, alim))):
        k, j = at[m]
        if worst[m] > 1 + tol:
            raise fail(run, file, s[k], f"actuator {report.joint_names[j]} {what} {values[k, j]:.6g} "
                       f"exceeds its limit {limit[j]:.6g} (after the margin) in the sampled trajectory")
    report.max_vel = np.maximum(report.max_vel, peak[0])
    report.max_acc = np.maximum(report.max_acc, peak[1])
    if s.size + (prev_acc is not None) > 1:
        report.max_jerk = np.maximum(report.max_jerk, jerk)
    if feed_cap is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(np.isfinite(feed_cap), sd / feed_cap, 0.0)
        k = int(np.argmax(ratio))
        if ratio[k] > 1 + tol:
            raise fail(run, file, s[k], f"path speed {sd[k]:.6g} mm/s exceeds the programmed feed "
                       f"{feed_cap[k]:.6g} mm/s")
        report.max_feed_ratio = max(report.max_feed_ratio, float(ratio[k]))
    if tip_speed is not None:
        report.max_tip_speed = max(report.max_tip_speed, float(np.max(tip_speed)))
