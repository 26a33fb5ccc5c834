"""Plan a whole run: gridpoints, dense pre-checks, then TOPP-RA in windows with look-ahead.

Each window is solved with a guaranteed stop at its end; only its first part is committed and the next
window starts from the committed speed. A point is committed only where the speed does not depend on
that stop (the solver's ``free`` index: a second backward pass from an open end meets the first), so
the windowed plan is the single solve's whatever follows; the look-ahead adapts to twice the reach of
the last window's stop. The next window reuses the previous window's (possibly refined) gridpoints and
limits on the overlap, so the committed state is controllable there by construction. The solver's
memory and time are per window, so a long run costs linear time and bounded solver memory.

Limits: every sample must stay within machine x (1 - margin) (``checked_limits``); TOPP-RA is
given that x (1 - grid_slack) because it holds limits only at gridpoints. After each solve the committed
stages are checked between gridpoints (exact constant-acceleration model); offending stages are halved,
then their limits tightened locally, and the window is solved again. If that makes the committed start
speed uncontrollable, the previous commit is re-opened and solved together with the window.
Units: mm of path, s, mm/s, mm/s² (joint units per s, s²).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from modpkm_cnc.planning.checks import (
    StageGeometry,
    check_corners,
    check_poses,
    fail,
    piece_breaks,
    stage_fractions,
    stage_ratios,
    subdivide,
)
from modpkm_cnc.planning.joint_path import JointSpace
from modpkm_cnc.planning.kernels import cap_sag
from modpkm_cnc.planning.rows import row_max, row_min
from modpkm_cnc.planning.topp import (
    PlanOptions,
    RunPlan,
    ToppFailure,
    solve_stages,
    speed_caps,
    stage_times,
)


def feed_caps(run, s: np.ndarray, override: float, tangent: np.ndarray | None = None) -> np.ndarray:
    """Programmed cap on ṡ (mm/s) at ``s`` times the feed override; inf on rapids. ``tangent``: the pose
    derivative at ``s`` if at hand (a :class:`~modpkm_cnc.path.Run` then skips evaluating it)."""
    try:
        cap = np.broadcast_to(np.asarray(_speed_limit(run, s, tangent), dtype=float), s.shape)
    except (TypeError, ValueError):
        cap = np.array([float(run.speed_limit(float(v))) for v in s])
    return np.where(np.isfinite(cap), cap * override, np.inf)


def _speed_limit(run, s: np.ndarray, tangent: np.ndarray | None):
    if tangent is not None:
        try:
            return run.speed_limit(s, tangent)
        except TypeError:  # a run whose speed_limit takes no tangent
            pass
    return run.speed_limit(s)


def run_gridpoints(space: JointSpace, opts: PlanOptions) -> np.ndarray:
    """Gridpoints (mm): every piece break, stages <= ``ds_max`` and <= ``dtheta`` of joint-space turning,
    and ``stages_per_limited_blend`` on blends where the actuator accelerations limit the speed.

    The turning of a piece is estimated at its midpoint as |q''|/|q'| x length (1/mm x mm). A blend's
    curvature rises from zero to its peak and back, so where it limits the speed (|q''| x the speed cap²
    reaches amax at the midpoint) the optimal ṡ² dips across it; with a few stages the affine ṡ² of each
    stage cannot follow the dip and costs time (1.7 % on simultaneous5 with one stage per blend).
    """
    b = piece_breaks(space.run)
    length = np.diff(b)
    mid = 0.5 * (b[:-1] + b[1:])
    ds_max = min(opts.ds_max, b[-1] / opts.min_stages_per_run)
    kinds, index = getattr(space.run, "kinds", None), getattr(space.run, "piece_index", None)
    blend = np.zeros(length.size, dtype=bool)
    if kinds is not None and index is not None:
        blend = np.array([k == "blend" for k in kinds])[index(mid)]
    vmax = np.asarray(space.machine.vmax, dtype=float)
    amax = np.asarray(space.machine.amax, dtype=float)
    counts = np.empty(length.size, dtype=np.int64)
    for k in range(0, length.size, opts.pose_chunk):
        sl = slice(k, k + opts.pose_chunk)
        # The run's two ends come along with the first chunk (one kinematics call on a short run).
        pts = np.concatenate([mid[sl], b[[0, -1]]]) if k == 0 else mid[sl]
        _, dq, ddq, tangent = space.derivatives_and_tangent(pts)
        feed = feed_caps(space.run, pts, opts.feed_override, tangent)
        if k == 0:
            ends = dq[-2:], feed[-2:]
            dq, ddq, feed = dq[:-2], ddq[:-2], feed[:-2]
        bend = row_max(np.abs(ddq)) / np.maximum(row_max(np.abs(dq)), 1e-300)
        n = np.maximum(np.ceil(length[sl] / ds_max), np.ceil(bend * length[sl] / opts.dtheta))
        xcap = speed_caps(dq, vmax, feed)
        limited = blend[sl] & (row_max(np.abs(ddq) / amax) * xcap >= 1.0)
        n = np.where(limited, np.maximum(n, opts.stages_per_limited_blend), n)
        counts[sl] = np.clip(n, opts.min_stages_per_piece, opts.max_stages_per_piece)
    grid = subdivide(b, counts)
    return np.union1d(grid, _end_grading(grid, opts, vmax, amax, *ends))


def _end_grading(grid: np.ndarray, opts: PlanOptions, vmax: np.ndarray, amax: np.ndarray, dq: np.ndarray,
                 feed: np.ndarray) -> np.ndarray:
    """Extra gridpoints near both ends of the run, halving towards the stop (``dq``, ``feed``: dq/ds and
    the feed cap at the two ends).

    A stage's s̈ is constant, so a first stage longer than the distance needed to reach the cap
    (slow feeds) would stretch the start-up over the whole stage; halve until a quarter of that distance.
    """
    ends = grid[[0, -1]]
    with np.errstate(divide="ignore"):
        speed = np.sqrt(speed_caps(dq, vmax, feed))
        accel = row_min(amax / np.abs(dq))
    reach = speed**2 / (2 * accel) / 4
    first = np.diff(grid)[[0, -1]]
    points = []
    for end, sign, stage, r in zip(ends, (1.0, -1.0), first, reach, strict=True):
        d = stage / 2
        while d > max(r, 1e-4 * opts.ds_max) and len(points) < 64:
            points.append(end + sign * d)
            d /= 2
    return np.asarray(points)


@dataclass
class _Window:
    """Gridpoints of the current window with their arrays (all (n,) or (n, nj)).

    ``dq_left``/``ddq_left`` are the left limits (the previous piece's values on a piece break);
    ``feed`` is the lower of the two sides' caps there.
    """

    s: np.ndarray
    dq: np.ndarray
    ddq: np.ndarray
    dq_left: np.ndarray
    ddq_left: np.ndarray
    feed: np.ndarray
    tight: np.ndarray  # local factor on the limits, 1 unless a refinement tightened it

    def fields(self) -> tuple[np.ndarray, ...]:
        return (self.s, self.dq, self.ddq, self.dq_left, self.ddq_left, self.feed, self.tight)

    def take(self, sl) -> _Window:
        return _Window(*(x[sl] for x in self.fields()))

    @staticmethod
    def join(a: _Window | None, b: _Window) -> _Window:
        if a is None:
            return b
        return _Window(*(np.concatenate([x, y]) for x, y in zip(a.fields(), b.fields(), strict=True)))


def _window_arrays(space: JointSpace, s: np.ndarray, override: float, breaks: np.ndarray) -> _Window:
    # A gridpoint on a piece break belongs to both pieces: keep the left piece's values too (evaluated
    # in the same kinematics call, whose fixed cost matters on short runs).
    inner = breaks[1:-1]  # sorted: a search instead of np.isin's sort
    on_break = np.zeros(0, dtype=np.int64)
    if inner.size:
        on_break = np.flatnonzero(inner[np.minimum(np.searchsorted(inner, s), inner.size - 1)] == s)
    before = s[on_break] - 64 * np.spacing(max(space.length, 1.0))
    _, dq_all, ddq_all, tangent = space.derivatives_and_tangent(np.concatenate([s, before]))
    feed_all = feed_caps(space.run, np.concatenate([s, before]), override, tangent)
    n = s.size
    dq, ddq, feed = dq_all[:n], ddq_all[:n], feed_all[:n].copy()
    dq_left, ddq_left = dq.copy(), ddq.copy()
    dq_left[on_break], ddq_left[on_break] = dq_all[n:], ddq_all[n:]
    feed[on_break] = np.minimum(feed[on_break], feed_all[n:])
    return _Window(s, dq, ddq, dq_left, ddq_left, feed, np.ones(n))


def _insert_midpoints(space: JointSpace, w: _Window, stages: np.ndarray, override: float,
                      parts: int = 6) -> _Window:
    """Split each of ``stages`` into ``parts`` equal stages (one halving rarely suffices: each re-solve
    costs the whole window; 6 instead of 4 parts cut the solves of stellabee1's dense windows by a
    fifth, for about 10 % more gridpoints and no loss of time)."""
    f = np.arange(1, parts) / parts
    lo, hi = w.s[stages][:, None], w.s[stages + 1][:, None]
    mids = _window_arrays(space, (lo + (hi - lo) * f).ravel(), override, np.zeros(0))
    mids.tight = np.repeat(np.minimum(w.tight[stages], w.tight[stages + 1]), parts - 1)
    merged = _Window.join(w, mids)
    order = np.argsort(merged.s, kind="stable")
    return merged.take(order)


def plan_run(run, machine, origin: np.ndarray, options: PlanOptions | None = None, file: str = "") -> RunPlan:
    """Time-optimal rest-to-rest plan of ``run`` on ``machine`` (origin: program zero in M, (naxes,)).

    Checks the poses densely first (fail fast), then plans in windows. Raises :class:`PlanningError`.
    """
    opts = options or PlanOptions()
    space = JointSpace(run, machine, np.asarray(origin, dtype=float))
    worst = check_poses(space, file, opts.check_step, opts.pose_chunk)
    if not space.length > 0:
        plan = plan_grid(space, np.zeros(1), opts, file)  # nothing to move: an empty plan at rest
    else:
        check_corners(space, file)
        plan = plan_grid(space, run_gridpoints(space, opts), opts, file)
    return dataclasses.replace(plan, conditioning=worst)


class _StartUncontrollable(Exception):
    """The committed start speed is outside the controllable set of the (refined) window ``w``."""

    def __init__(self, w: _Window) -> None:
        super().__init__("start speed not controllable")
        self.w = w


@dataclass
class _Commit:
    """A committed stretch: gridpoints 0..c of its window (``w`` dropped once old), start speed ``sd0``,
    ṡ (c+1,) and s̈ (c,)."""

    w: _Window | None
    sd0: float
    s: np.ndarray
    sd: np.ndarray
    sdd: np.ndarray


FEED_POINTS = 7  # interior points per stage where the feed cap is checked (it varies fast in blends)
FEED_SAG = 1e-3  # the largest sag of cap² inside a stage (relative) taken off its ends' cap (stage_feed)


class _CheckMemo:
    """The ratios of the last dense check per stage. A stage's check depends only on its two gridpoints,
    start speed and s̈, and a re-solve after refining a window (or the next window on the overlap) leaves
    most stages exactly as they were: only the changed ones are checked again."""

    def __init__(self) -> None:
        self.last: tuple[np.ndarray, ...] | None = None

    def lookup(self, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray) -> tuple[np.ndarray, ...]:
        """(todo (N,) bool, joint ratios, feed ratios) for the stages of ``s``, ``sd``, ``sdd``."""
        n = s.size - 1
        if self.last is None or self.last[0].size == 0:
            return np.ones(n, dtype=bool), np.zeros(n), np.zeros(n)
        s0, s1, v0, u, joint, feed = self.last
        i = np.minimum(np.searchsorted(s0, s[:-1]), s0.size - 1)
        same = (s0[i] == s[:-1]) & (s1[i] == s[1:]) & (v0[i] == sd[:-1]) & (u[i] == sdd)
        return ~same, joint[i], feed[i]

    def store(self, s: np.ndarray, sd: np.ndarray, sdd: np.ndarray, joint: np.ndarray,
              feed: np.ndarray) -> None:
        self.last = (s[:-1], s[1:], sd[:-1], sdd, joint, feed)


class _Planner:
    """State of one windowed plan (see the module docstring)."""

    KEEP = 64  # commits whose window arrays are kept for backtracking (a few MB at most)

    def __init__(self, space: JointSpace, opts: PlanOptions, file: str) -> None:
        self.space, self.opts, self.file = space, opts, file
        self.solver = solve_stages
        if opts.solver == "toppra":
            from modpkm_cnc.planning.reference import solve_stages_toppra  # imports toppra (~1 s)

            self.solver = solve_stages_toppra
        machine = space.machine
        self.vlim, self.alim = checked_limits(machine, opts)
        self.vplan = self.vlim * (1 - opts.grid_slack)
        self.aplan = self.alim * (1 - opts.grid_slack)
        # The planner's own check between gridpoints keeps half of each slack for what it cannot see.
        self.target = 1 - opts.grid_slack / 2
        self.feed_target = 1 - opts.feed_margin / 2
        self.solves = self.solved = 0
        self.topp_seconds = 0.0
        self.breaks = piece_breaks(space.run)
        self.checked = _CheckMemo()
        self.geometry = StageGeometry(space, self.feed_cap, opts.check_points_per_stage,
                                      feed_points=FEED_POINTS)

    def feed_cap(self, s: np.ndarray) -> np.ndarray:
        return feed_caps(self.space.run, s, self.opts.feed_override)

    @staticmethod
    def stage_feed(w: _Window, inside: np.ndarray) -> np.ndarray:
        """Feed cap at each gridpoint, lowered so that ṡ² (affine on a stage) stays under the cap inside
        its stages too (``inside`` (N, FEED_POINTS): the cap at the interior points of every stage where
        the dense check (:func:`stage_ratios`) looks at it too): ṡ² at both ends of a stage down by the sag of
        cap² below its chord, at the points of the dense check. On blends |d tip/ds| is not quite 1 and
        the cap varies a little; a refinement and re-solve would cost more than that little time. Sags
        over ``FEED_SAG`` of cap² are left to the refinement, which loses less time there."""
        sag = cap_sag(w.feed, stage_fractions(FEED_POINTS), inside, FEED_SAG)
        x = w.feed**2
        drop = np.maximum(np.append(sag, 0.0), np.insert(sag, 0, 0.0))
        return np.sqrt(np.maximum(x - drop, 0.0))

    def window(self, grid: np.ndarray, g: int, stop: int, carry: _Window | None) -> _Window:
        """``carry`` (kept gridpoints, refined) followed by grid[g:stop]."""
        return _Window.join(carry, _window_arrays(self.space, grid[g:stop], self.opts.feed_override,
                                                  self.breaks))

    def solve(self, w: _Window, sd0: float, s_commit: float) -> tuple[_Window, np.ndarray, np.ndarray, int]:
        """Solve ``w`` from ``sd0`` to rest; refine until the stages up to ``s_commit`` pass the dense
        check. Returns the refined window, ṡ, s̈ and the index up to which ṡ is free of the stop at
        the window's end (:func:`solve_stages`)."""
        opts, space = self.opts, self.space
        for attempt in range(opts.max_refinements + 1):
            tight = w.tight[:, None]
            self.geometry.bind(w.s)
            inside = self.geometry.get("caps", np.arange(w.s.size - 1))[0].reshape(-1, FEED_POINTS)
            feed = self.stage_feed(w, inside) * (1 - opts.feed_margin) * w.tight
            xcap = np.minimum(speed_caps(w.dq, self.vplan * tight, feed),
                              speed_caps(w.dq_left, self.vplan * tight, feed))
            started = time.perf_counter()
            try:
                sd, sdd, free = self.solver(w.s, w.dq, w.ddq, self.aplan * tight, xcap, sd0,
                                            dq_left=w.dq_left, ddq_left=w.ddq_left)
            except ToppFailure as exc:
                if exc.code.startswith("start speed"):
                    raise _StartUncontrollable(w) from exc
                raise fail(space.run, self.file, w.s[0],
                           f"TOPP-RA failed on this stretch: {exc.code}") from exc
            self.topp_seconds += time.perf_counter() - started
            self.solves, self.solved = self.solves + 1, self.solved + w.s.size
            c = int(np.searchsorted(w.s, s_commit))
            # The look-ahead is checked too: it is not committed (its speeds are re-solved by the next
            # window), but its offenders are split along with the committed ones. Found only by the next
            # window, they would cost it a re-solve and often a backtrack into this commit.
            todo, joint_known, feed_known = self.checked.lookup(w.s, sd, sdd)
            joint, feed = stage_ratios(self.geometry, w.s, sd, sdd, self.vlim, self.alim, inside,
                                       ends=(w.dq, w.ddq, w.dq_left, w.ddq_left), todo=todo)
            joint, feed = np.where(todo, joint, joint_known), np.where(todo, feed, feed_known)
            self.checked.store(w.s, sd, sdd, joint, feed)
            ratios_all = np.maximum(joint / self.target, feed / self.feed_target)
            ratios = ratios_all[:c]
            bad = np.flatnonzero(ratios > 1 + 1e-7)  # rounding; the sample check allows 1e-6
            if bad.size == 0:
                return w, sd, sdd, free
            if attempt == opts.max_refinements:
                k = bad[np.argmax(ratios[bad])]
                raise fail(space.run, self.file, w.s[k], f"limits exceeded between gridpoints by "
                           f"{(ratios[k] - 1) * 100:.3g} % (of the check bound) after {attempt} refinements")
            if attempt < min(4, opts.max_refinements // 2):
                w = _insert_midpoints(space, w, np.flatnonzero(ratios_all > 1 + 1e-7), opts.feed_override)
            else:
                # Grid refinement converges like 1/N; past a few halvings shrink the limits locally, on
                # the stage and its neighbours (the optimum moves its peaks to the next stage otherwise).
                factor = np.clip(ratios[bad] ** -2, 0.5, 0.999)
                for shift in (-1, 0, 1, 2):
                    k = np.clip(bad + shift, 0, w.tight.size - 1)
                    np.minimum.at(w.tight, k, w.tight[k] * factor)
        raise AssertionError("unreachable")

    def plan(self, grid: np.ndarray) -> RunPlan:
        opts = self.opts
        commits: list[_Commit] = []
        carry: _Window | None = None
        g, sd0 = 0, 0.0
        ahead = max(opts.window_stages // 8, 16)  # look-ahead past the commit point, stages
        while True:
            held = 0 if carry is None else carry.s.size
            stop = min(grid.size, g + max(opts.window_stages + ahead - held, 16))
            w = self.window(grid, g, stop, carry)
            s_commit = None
            while True:
                end = stop == grid.size
                if end or s_commit is None:
                    s_commit = w.s[-1] if end else w.s[min(opts.window_stages, w.s.size - 2)]
                try:
                    w, sd, sdd, free = self.solve(w, sd0, s_commit)
                except _StartUncontrollable as exc:
                    # Refining the window's first stages shrank its controllable set below the committed
                    # speed: re-open the previous commit and solve both together from its start. The
                    # window keeps its refinement (solving it unrefined would only find it again).
                    if not commits or commits[-1].w is None:
                        raise fail(self.space.run, self.file, w.s[0], "TOPP-RA: the committed speed is "
                                   "not controllable after refinement") from None
                    prev = commits.pop()
                    w, sd0 = _Window.join(prev.w.take(slice(0, -1)), exc.w), prev.sd0
                    continue
                c = int(np.searchsorted(w.s, s_commit))
                if end or free >= c:
                    break
                if free >= c // 2 or w.s.size > opts.max_window_stages:
                    c = max(free, 1)
                    break
                # The stop at the window's end still shapes the speed before the commit point: look
                # further ahead (the refined gridpoints are kept).
                ahead *= 2
                more = min(grid.size, stop + ahead)
                w, stop = self.window(grid, stop, more, w), more
            if not end:
                # The next window looks ahead by twice the reach of this one's stop.
                ahead = max(16, 2 * (w.s.size - 1 - free))
            commits.append(_Commit(w.take(slice(0, c + 1)), sd0, w.s[:c + 1], sd[:c + 1], sdd[:c]))
            if len(commits) > self.KEEP:
                commits[-self.KEEP - 1].w = None
            if end and c == w.s.size - 1:
                break
            sd0, carry, g = float(sd[c]), w.take(slice(c, None)), stop
        s = np.concatenate([*(k.s[:-1] for k in commits), grid[-1:]])
        sd = np.concatenate([*(k.sd[:-1] for k in commits), [0.0]])
        sdd = np.concatenate([k.sdd for k in commits])
        try:
            t = stage_times(s, sd)
        except ToppFailure as exc:
            k = int(np.argmax(sd[:-1] + sd[1:] <= 0))
            raise fail(self.space.run, self.file, s[k], str(exc)) from exc
        opts = self.opts
        return RunPlan(space=self.space, s=s, sd=sd, sdd=sdd, t=t, vmax=self.vlim, amax=self.alim,
                       margin=opts.margin, feed_override=opts.feed_override, file=self.file,
                       solves=self.solves, solved_gridpoints=self.solved, topp_seconds=self.topp_seconds)


def checked_limits(machine, opts: PlanOptions) -> tuple[np.ndarray, np.ndarray]:
    """Actuator velocity and acceleration limits every sample must respect: machine x (1 - margin)."""
    keep = 1 - float(opts.margin)
    return np.asarray(machine.vmax, dtype=float) * keep, np.asarray(machine.amax, dtype=float) * keep


def plan_grid(space: JointSpace, grid: np.ndarray, opts: PlanOptions, file: str = "") -> RunPlan:
    """Windowed TOPP-RA on the given gridpoints (mm, strictly increasing, from 0 to the run length)."""
    if grid.size < 2:
        z = np.zeros(1)
        vlim, alim = checked_limits(space.machine, opts)
        return RunPlan(space=space, s=grid[:1].copy(), sd=z, sdd=np.zeros(0), t=z.copy(), vmax=vlim,
                       amax=alim, margin=opts.margin, feed_override=opts.feed_override, file=file)
    return _Planner(space, opts, file).plan(grid)
