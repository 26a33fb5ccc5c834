"""One TOPP-RA solve on a stretch of a run, and the plan it produces.

Units: s in mm of tool path (the run's parameter), ṡ in mm/s, s̈ in mm/s², joints in mm (or deg) and
their rates per s / s². x = ṡ² (mm²/s²), u = s̈.

Between gridpoints the model is exact constant path acceleration: ṡ² is affine in s on each stage. The
reachability analysis (Pham & Pham, TOPP-RA, 2018) is solved in closed form for our constraints (see
:func:`solve_stages`) instead of by toppra's per-stage LPs: the same algorithm, about 3x faster;
toppra itself stays available as the reference (``PlanOptions.solver``, :mod:`.reference`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modpkm_cnc.planning.joint_path import JointSpace

SOLVERS = ("closed-form", "toppra")


@dataclass(frozen=True)
class PlanOptions:
    """Planner settings (mm, s, rad; ``margin`` and ``feed_override`` are fractions)."""

    margin: float = 0.02          # every sample stays within (1 - margin) x the machine's vmax / amax
    grid_slack: float = 1e-3      # planned a further (1 - grid_slack) below: room for what happens
                                  # between gridpoints, where TOPP-RA does not hold the limits
    feed_margin: float = 2e-4     # the feed cap is planned at (1 - feed_margin) x the programmed value
    feed_override: float = 1.0    # multiplies the programmed feed cap (not rapids)
    ds_max: float = 2.0           # longest stage, mm of path
    dtheta: float = 0.05          # joint-space turning per stage, rad (curved pieces get more stages)
    min_stages_per_piece: int = 1
    stages_per_limited_blend: int = 12  # on blends where the acceleration limits bind (run_gridpoints)
    min_stages_per_run: int = 32  # short runs are all acceleration: a coarse grid would cost ~1 % of time
    max_stages_per_piece: int = 20_000
    window_stages: int = 600      # stages committed per window (the look-ahead adapts, see window.py)
    max_window_stages: int = 20_000
    check_step: float = 0.5       # pose check spacing before planning, mm
    check_points_per_stage: int = 2  # interior points per stage of the planner's own limit check
    max_refinements: int = 12     # the first 4 halve offending stages, the rest tighten limits locally
    pose_chunk: int = 100_000     # poses per kinematics call in the dense checks
    solver: str = "closed-form"   # or "toppra": the library's per-stage LPs (planning.reference)

    def __post_init__(self) -> None:
        if self.solver not in SOLVERS:
            raise ValueError(f"solver must be one of {', '.join(SOLVERS)}, not {self.solver!r}")


@dataclass(frozen=True)
class RunPlan:
    """Time parametrisation of one run, rest to rest.

    ``s`` (N+1,) gridpoints in mm of path, ``sd`` (N+1,) path speed mm/s at them, ``sdd`` (N,) the constant
    path acceleration mm/s² on each stage, ``t`` (N+1,) seconds from the start of the run. Exact model on
    stage i: s(t) = s_i + sd_i·tau + sdd_i·tau²/2, tau = t - t_i.
    """

    space: JointSpace
    s: np.ndarray
    sd: np.ndarray
    sdd: np.ndarray
    t: np.ndarray
    vmax: np.ndarray   # limits every sample of the plan respects: machine x (1 - margin), per joint
    amax: np.ndarray
    margin: float
    feed_override: float = 1.0
    file: str = ""
    solves: int = 0    # TOPP-RA solves, re-solves included
    solved_gridpoints: int = 0
    topp_seconds: float = 0.0  # wall time inside the solver (both passes), for benchmarks

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def gridpoints(self) -> int:
        return int(self.s.size)


class ToppFailure(Exception):
    """No parametrisation (internal, wrapped by the caller)."""

    def __init__(self, code: str) -> None:
        self.code = code
        super().__init__(code)


def speed_caps(dq: np.ndarray, vmax: np.ndarray, feed_cap: np.ndarray) -> np.ndarray:
    """Largest ṡ² (mm²/s²) allowed at each point by the actuator speeds and the feed cap."""
    with np.errstate(divide="ignore"):
        joint = np.min(vmax / np.abs(dq), axis=1)
    return np.minimum(joint, feed_cap) ** 2


def stage_rows(s, dq, ddq, dq_left, ddq_left, amax, xcap) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The constraints of each stage i in the plane (x, y) = (x_i, x_{i+1}), as ``c``, ``m`` (N, 2·nj)
    and a bound ``X`` (N,) on x: every row r reads  -c_r + m_r·x <= y <= c_r + m_r·x,  and x <= X.

    Stage i holds |q'u + q''x| <= amax at its start (q', q'' at s_i) and at its end (left limits at
    s_{i+1}, where the next piece's q'' may differ), with u = (y - x) / (2Δ_i): each row is
    |p·y + q·x| <= 1 after division by the row's (possibly locally tightened) limit. ``X`` also holds
    ``xcap`` (N+1,) and what makes the rows satisfiable together with y >= 0 (that y range non-empty).
    """
    two_delta = 2 * np.diff(s)[:, None]
    a0, b0 = dq[:-1] / amax[:-1], ddq[:-1] / amax[:-1]
    a1, b1 = dq_left[1:] / amax[1:], ddq_left[1:] / amax[1:]
    # start: a0·u + b0·x;  end: a1·u + b1·y  (u = (y - x) / 2Δ)
    p = np.hstack([a0 / two_delta, a1 / two_delta + b1])
    q = np.hstack([b0 - a0 / two_delta, -a1 / two_delta])
    # A row whose y coefficient is negligible against the stage's others bounds x alone: solved for y it
    # would be the difference of two huge numbers (c + m·x with c, |m| ~ 1/|p|) near x = 1/|q|.
    flat = np.abs(p) <= 1e-10 * np.abs(p).max(axis=1, keepdims=True)
    with np.errstate(divide="ignore", invalid="ignore"):
        c = np.where(flat, np.inf, 1 / np.abs(p))
        m = np.where(flat, 0.0, -np.sign(p) * q * c)
        bound = [xcap[:-1], np.min(np.where(flat, 1 / np.abs(q), np.inf), axis=1),
                 # y_hi(x) >= 0
                 np.min(np.where(m < 0, c / -m, np.inf), axis=1)]
        # y_lo,r(x) <= y_hi,k(x) for every pair: (m_r - m_k)·x <= c_r + c_k
        dm = m[:, :, None] - m[:, None, :]
        bound.append(np.min(np.where(dm > 0, (c[:, :, None] + c[:, None, :]) / dm, np.inf), axis=(1, 2)))
    return c, m, np.minimum.reduce(bound)


def _lower_envelope(c, m, lo, hi, cap) -> np.ndarray:
    """Rows (mask (N, R)) of the affine functions c + m·z that can be the smallest on [lo, hi] (N,) and
    below ``cap`` (N,) there: the others never bind, and the scalar loops skip them."""
    v0, v1 = c + m * lo[:, None], c + m * hi[:, None]
    low = np.minimum(v0, v1) < cap[:, None]
    # r dominates k where r is no larger at both ends (ties: the lower index wins)
    r_le = (v0[:, :, None] <= v0[:, None, :]) & (v1[:, :, None] <= v1[:, None, :])
    strict = (v0[:, :, None] < v0[:, None, :]) | (v1[:, :, None] < v1[:, None, :])
    order = np.arange(c.shape[1])
    tie_first = order[:, None] < order[None, :]
    dominated = (r_le & (strict | tie_first) & low[:, :, None]).any(axis=1)
    return low & ~dominated


def _ragged(mask, *arrays) -> tuple[list, ...]:
    """Per stage, the lists of the masked entries of each (N, R) array."""
    rows, cols = np.nonzero(mask)
    cuts = np.searchsorted(rows, np.arange(mask.shape[0] + 1)).tolist()
    flat = [a[rows, cols].tolist() for a in arrays]
    return tuple([f[cuts[i]:cuts[i + 1]] for i in range(mask.shape[0])] for f in flat)


def stage_inputs(dq, ddq, dq_left, ddq_left, xcap) -> tuple[np.ndarray, np.ndarray, float]:
    """The left limits (default: the values themselves) and the largest finite ṡ² bound of a stretch;
    :class:`ToppFailure` if nothing bounds the speed (shared by every solver of the same problem)."""
    finite = xcap[np.isfinite(xcap)]
    if finite.size == 0 or finite.max() <= 0:
        raise ToppFailure("no finite speed bound on this stretch")
    return (dq if dq_left is None else dq_left, ddq if ddq_left is None else ddq_left, float(finite.max()))


def solve_stages(
    s: np.ndarray, dq: np.ndarray, ddq: np.ndarray, amax: np.ndarray, xcap: np.ndarray, sd_start: float,
    dq_left: np.ndarray | None = None, ddq_left: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """Time-optimal ṡ (N+1,) and s̈ (N,) on gridpoints ``s`` (mm) from ``sd_start`` (mm/s) to rest, and
    ``free``: ṡ at gridpoints 0..free does not depend on the stop at the end (-1 if every one does).

    ``dq``/``ddq`` (N+1, nj) are dq/ds, d²q/ds² at ``s`` (``*_left``: their left limits, different on
    piece breaks; default the same); ``amax`` (N+1, nj) or (nj,) the acceleration limit, ``xcap``
    (N+1,) the bound on ṡ² from :func:`speed_caps`.

    TOPP-RA in the plane of consecutive squared speeds (x, y) = (x_i, x_{i+1}), where every constraint
    of a stage is a band -c + m·x <= y <= c + m·x (:func:`stage_rows`). Backward pass, the controllable
    sets [0, K_i]: the largest x with some admissible y <= K_{i+1}, i.e. K_i = min(X_i, min over rows
    with m > 0 of (K_{i+1} + c)/m) (x = y = 0 is always admissible, so the lower end is 0). Forward
    pass, greedy: x_{i+1} = min(K_{i+1}, min over rows of c + m·x_i). Exact up to rounding, never
    infeasible; rows that cannot bind on a stage are dropped first (vectorised), so the scalar loops
    see one or two rows per stage.

    ``free``: a second backward pass ends at K_N = xcap_N instead of 0. The recursion is monotone, so
    any continuation of the path past s_N gives K_i between the two; where they meet (and from there
    back to the start, the recursion being the same) K_i, hence the forward pass up to i, is that of
    the whole run, whatever follows.
    """
    dq_left, ddq_left, xcap_max = stage_inputs(dq, ddq, dq_left, ddq_left, xcap)
    n = s.size - 1
    amax = np.broadcast_to(amax, dq.shape)
    c, m, X = stage_rows(s, dq, ddq, dq_left, ddq_left, amax, xcap)
    X = np.minimum(X, xcap_max)  # a stretch bounded by nothing but the feed elsewhere (rapids)
    # Backward: K_i = min(X_i, (K_{i+1} + c)/m) over rows with m > 0, K_{i+1} in [0, X_{i+1}].
    up = m > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        w = np.where(up, 1 / m, 0.0)
        X_next = np.append(X[1:], 0.0)
        X_next[-1] = xcap[-1]  # the open end of the second pass
        keep = up & _lower_envelope(np.where(up, c * w, np.inf), w, np.zeros(n), X_next, X)
    cs, ws = _ragged(keep, c, w)
    Xl = X.tolist()
    K = [0.0] * (n + 1)
    k, kf, free = 0.0, float(xcap[-1]), -1
    for i in range(n - 1, -1, -1):
        h = hf = Xl[i]
        for ci, wi in zip(cs[i], ws[i], strict=True):
            v = (k + ci) * wi
            if v < h:
                h = v
            v = (kf + ci) * wi
            if v < hf:
                hf = v
        K[i] = k = max(h, 0.0)
        kf = max(hf, 0.0)
        if kf == k:
            free = i
            break
    for i in range(free - 1, -1, -1):  # the two passes have met: one is enough
        h = Xl[i]
        for ci, wi in zip(cs[i], ws[i], strict=True):
            v = (k + ci) * wi
            if v < h:
                h = v
        K[i] = k = max(h, 0.0)
    K = np.asarray(K)
    x0 = float(sd_start) ** 2
    if x0 > K[0]:
        # The caller keeps the previous window's grid on the overlap, so the start state is
        # controllable up to rounding; anything bigger is a real failure.
        if x0 > K[0] * (1 + 1e-6) + 1e-12:
            raise ToppFailure(f"start speed not controllable ({x0:.6g} > {K[0]:.6g})")
        x0 = float(K[0])
    # Forward: x_{i+1} = min(K_{i+1}, c + m·x_i) over the rows, x_i in [0, K_i].
    keep = _lower_envelope(c, m, np.zeros(n), K[:-1], K[1:])
    cs, ms = _ragged(keep, c, m)
    Kl = K.tolist()
    xs = [x0] * (n + 1)
    x = x0
    for i in range(n):
        y = Kl[i + 1]
        for ci, mi in zip(cs[i], ms[i], strict=True):
            v = ci + mi * x
            if v < y:
                y = v
        xs[i + 1] = x = max(y, 0.0)
    xs = np.asarray(xs)
    return np.sqrt(xs), np.diff(xs) / (2 * np.diff(s)), free


def stage_times(s: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """Cumulative time (N+1,) of the exact constant-acceleration stages, seconds."""
    speed_sum = sd[:-1] + sd[1:]
    if np.any(speed_sum <= 0):
        raise ToppFailure("the path speed stalls at zero inside a run")
    return np.concatenate([[0.0], np.cumsum(2 * np.diff(s) / speed_sum)])
