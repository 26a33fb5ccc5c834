"""Dense checks along a run: poses before planning, limits between gridpoints, sampled output after.

Everything is vectorised over points; failures raise :class:`PlanningError` naming the G-code file and
line (``run.line_at``), the actuator or index, the value and the bound.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from modpkm_cnc.errors import KinematicsError, PlanningError
from modpkm_cnc.planning.joint_path import JointSpace
from modpkm_cnc.planning.kernels import block_stats, worst_ratios
from modpkm_cnc.planning.rows import row_max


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
    counts = np.maximum(np.asarray(counts, dtype=np.int64), 1)
    start = np.repeat(breaks[:-1], counts)
    step = np.repeat(np.diff(breaks) / counts, counts)
    k = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    return np.concatenate([start + k * step, breaks[-1:]])


def dense_parameters(run, step: float) -> np.ndarray:
    """Path parameters every <= ``step`` mm and at every piece break."""
    b = piece_breaks(run)
    return subdivide(b, np.ceil(np.diff(b) / step))


def _line(run, s: float) -> int:
    try:
        return int(run.line_at(float(s)))
    except Exception:  # a run without line information still gets a useful message
        return 0


def fail(run, file: str, s: float, message: str) -> PlanningError:
    return PlanningError(f"{message} (at s = {s:.3f} mm of the run)", file=file, line=_line(run, s))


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
    """Every pose every <= ``step`` mm reachable, inside the strokes and the conditioning bounds; returns
    the worst conditioning over those poses (the summary's, at no extra kinematics).

    Delegates to ``machine.check`` (reach, stroke, psi/kappa, singularity margins) in chunks.
    """
    s_all = dense_parameters(space.run, step)
    worst = Extremes()
    for k in range(0, s_all.size, chunk):
        s = s_all[k:k + chunk]
        exc, cond = _first_error(space.machine, space.poses(s))
        if exc is not None:
            where = s[min(max(int(exc.index), 0), s.size - 1)]
            unit = f" {exc.unit}" if exc.unit else ""
            detail = re.sub(r"^pose \d+: ", "", str(exc))  # the batch index means nothing to a user
            raise fail(space.run, file, where, f"{_KIND.get(type(exc).__name__, 'kinematics')}: "
                       f"{exc.what} = {exc.value:.6g}{unit}, bound {exc.bound:.6g}{unit}: {detail}") from exc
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


def stage_fractions(points: int, clustered: bool = False) -> np.ndarray:
    """Where the check points of a stage sit, as fractions of it (points,): evenly spaced, or
    clustered towards both ends."""
    k = np.arange(1, points + 1)
    return 0.5 * (1 - np.cos(np.pi * k / (points + 1))) if clustered else k / (points + 1)


def _interior_of(s0, ds, sd0, sdd, points: int, clustered: bool = False):
    """Path parameters and ṡ² at ``points`` interior points of every stage ((N·points,) each), for
    stages given by their start ``s0``, length ``ds``, start speed and s̈.

    ``clustered`` puts them at Chebyshev-like fractions, denser towards both ends, where a stage
    that ends on an active limit peaks.
    """
    f = stage_fractions(points, clustered)
    sp = (s0[:, None] + ds[:, None] * f).ravel()
    x = np.maximum((sd0[:, None] ** 2 + 2 * sdd[:, None] * ds[:, None] * f).ravel(), 0.0)
    return sp, x


def _end_ratios(sd, sdd, vmax, amax, ends) -> np.ndarray:
    """Worst ratio per stage at its two gridpoints (start: right values, end: left limits)."""
    dq, ddq, dq_left, ddq_left = ends
    x = sd**2
    return np.maximum(worst_ratios(x[:-1], sdd, dq[:-1], ddq[:-1], vmax, amax),
                      worst_ratios(x[1:], sdd, dq_left[1:], ddq_left[1:], vmax, amax))


def stage_ratios(
    space: JointSpace, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray, vmax: np.ndarray,
    amax: np.ndarray, inside_caps: np.ndarray, points: int = 2, near: float = 0.99,
    near_points: int = 9, ends: tuple | None = None, todo: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Worst |q̇|/vmax or |q̈|/amax, and worst ṡ/feed cap, per stage (N,) at interior points.

    Exact constant-acceleration model: ṡ² = ṡ_i² + 2·s̈_i·(s - s_i) on stage i. Stages whose ratio
    at ``points`` interior points, or at their gridpoints (``ends`` = (dq, ddq, dq_left, ddq_left) at
    ``s``, when given), exceeds ``near`` are looked at again on ``near_points`` points: a stage that
    starts on an active limit often peaks just after it. ``inside_caps`` (N, F) is the cap on ṡ (mm/s,
    inf on rapids) at F evenly spaced interior points of every stage (k / (F + 1) of the way, k = 1..F):
    it can vary fast inside a blend, so it gets more points. ``todo`` (N,) bool: only these stages are
    checked, the others get 0.
    """
    n = s.size - 1
    idx = np.arange(n) if todo is None else np.flatnonzero(todo)
    s0, ds, sd0, u = s[:-1][idx], np.diff(s)[idx], sd[:-1][idx], sdd[idx]
    at_ends = np.zeros(idx.size) if ends is None else _end_ratios(sd, sdd, vmax, amax, ends)[idx]

    def derivs(sp):
        return space.derivatives(sp)[1:]

    # The dense points of the stages already close at their gridpoints come along with everyone's
    # sparse points: one kinematics call instead of two (a call costs as much as a few hundred points).
    pre = np.flatnonzero(at_ends > near)
    sp, x = _interior_of(s0, ds, sd0, u, points)
    sp_pre, x_pre = _interior_of(s0[pre], ds[pre], sd0[pre], u[pre], near_points, True)
    dq, ddq = derivs(np.concatenate([sp, sp_pre]))
    m = sp.size
    j = worst_ratios(x, np.repeat(u, points), dq[:m], ddq[:m], vmax, amax, points)
    close = np.flatnonzero(np.maximum(j, at_ends) > near)  # pre and those the sparse points found
    if close.size:
        dense = np.empty(close.size)
        was_pre = np.isin(close, pre)
        dense[was_pre] = worst_ratios(x_pre, np.repeat(u[pre], near_points), dq[m:], ddq[m:], vmax, amax,
                                    near_points)
        more = close[~was_pre]
        if more.size:
            sp_more, x_more = _interior_of(s0[more], ds[more], sd0[more], u[more], near_points, True)
            dq_more, ddq_more = derivs(sp_more)
            dense[~was_pre] = worst_ratios(x_more, np.repeat(u[more], near_points), dq_more, ddq_more, vmax,
                                         amax, near_points)
        j[close] = np.maximum(j[close], dense)
    feed_points = inside_caps.shape[1]
    _, x = _interior_of(s0, ds, sd0, u, feed_points)
    joint, feed = np.zeros(n), np.zeros(n)
    joint[idx] = j
    feed[idx] = row_max(np.sqrt(x).reshape(idx.size, feed_points) / inside_caps[idx])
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
