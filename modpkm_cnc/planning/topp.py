"""One TOPP-RA solve on a stretch of a run, and the plan it produces.

Units: s in mm of tool path (the run's parameter), ṡ in mm/s, s̈ in mm/s², joints in mm (or deg) and
their rates per s / s². x = ṡ² (mm²/s²), u = s̈.

Between gridpoints the model is exact constant path acceleration: ṡ² is affine in s on each stage. The
reachability analysis (Pham & Pham, TOPP-RA, 2018) is solved in closed form for our constraints (see
:func:`solve_stages`) instead of by toppra's per-stage LPs: the same algorithm, much faster;
toppra itself stays available as the reference (``PlanOptions.solver``, :mod:`.reference`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np

from modpkm_cnc.planning.joint_path import JointSpace
from modpkm_cnc.planning.kernels import stage_passes
from modpkm_cnc.planning.rows import row_min

if TYPE_CHECKING:
    from modpkm_cnc.planning.checks import Extremes

SOLVERS = ("closed-form", "toppra")


@dataclass(frozen=True)
class PlanOptions:
    """Planner settings (mm, s, rad; ``margin`` and ``feed_override`` are fractions)."""

    margin: float = 0.02          # every sample stays within (1 - margin) x the machine's vmax / amax
    grid_slack: float = 1e-3      # planned a further (1 - grid_slack) below: room for what happens
                                  # between gridpoints, where TOPP-RA does not hold the limits
    feed_margin: float = 2e-4     # the feed cap is planned at (1 - feed_margin) x the programmed value
    feed_override: float = 1.0    # multiplies the programmed feed cap (not rapids)
    ds_max: float = 1.0           # longest stage, mm of path
    dtheta: float = 0.05          # joint-space turning per stage, rad (curved pieces get more stages)
    min_stages_per_piece: int = 3  # ṡ² is affine on a stage: a short line between two slow corners
                                  # needs stages to speed up and slow down (one cost 2 % on LHchips4)
    stages_per_limited_blend: int = 12  # on blends where the acceleration limits bind (run_gridpoints)
    min_stages_per_run: int = 32  # short runs are all acceleration: a coarse grid would cost ~1 % of time
    max_stages_per_piece: int = 20_000
    window_stages: int = 1600     # stages committed per window (the look-ahead adapts, see window.py);
                                  # 600 cost 11-16 % more planning time on dense CAM (re-checked look-ahead)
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
    conditioning: Extremes | None = None  # worst psi/kappa over the poses checked before planning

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
        joint = row_min(vmax / np.abs(dq))
    return np.minimum(joint, feed_cap) ** 2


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
    of a stage is a band -c + m·x <= y <= c + m·x: stage i holds |q'u + q''x| <= amax at its start
    (q', q'' at s_i) and at its end (left limits at s_{i+1}), u = (y - x) / (2Δ_i), and a bound X_i on x
    holds ``xcap`` and what keeps the bands satisfiable together with y >= 0. Backward pass, the controllable
    sets [0, K_i]: the largest x with some admissible y <= K_{i+1}, i.e. K_i = min(X_i, min over rows
    with m > 0 of (K_{i+1} + c)/m) (x = y = 0 is always admissible, so the lower end is 0). Forward
    pass, greedy: x_{i+1} = min(K_{i+1}, min over rows of c + m·x_i). Exact up to rounding, never
    infeasible. The passes are compiled (:mod:`.kernels`).

    ``free``: a second backward pass ends at K_N = xcap_N instead of 0. The recursion is monotone, so
    any continuation of the path past s_N gives K_i between the two; where they meet (and from there
    back to the start, the recursion being the same) K_i, hence the forward pass up to i, is that of
    the whole run, whatever follows.
    """
    dq_left, ddq_left, xcap_max = stage_inputs(dq, ddq, dq_left, ddq_left, xcap)
    amax = np.broadcast_to(amax, dq.shape)
    xs, K, free, status = stage_passes(s, dq, ddq, dq_left, ddq_left, amax, xcap, xcap_max,
                                       float(sd_start) ** 2)
    if status:
        raise ToppFailure(f"start speed not controllable ({xs[0]:.6g} > {K[0]:.6g})")
    return np.sqrt(xs), np.diff(xs) / (2 * np.diff(s)), int(free)


def stage_times(s: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """Cumulative time (N+1,) of the exact constant-acceleration stages, seconds."""
    speed_sum = sd[:-1] + sd[1:]
    if np.any(speed_sum <= 0):
        raise ToppFailure("the path speed stalls at zero inside a run")
    return np.concatenate([[0.0], np.cumsum(2 * np.diff(s) / speed_sum)])
