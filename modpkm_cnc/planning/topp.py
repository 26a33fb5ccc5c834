"""One TOPP-RA solve on a stretch of a run, and the plan it produces.

Units: s in mm of tool path (the run's parameter), ṡ in mm/s, s̈ in mm/s², joints in mm (or deg) and
their rates per s / s². Inside toppra both the path parameter and time are rescaled
(sigma = (s - s0) / Ls, tau = t / Ts) so that sigma, dsigma/dtau and its square stay of order one.

Between gridpoints the model is exact constant path acceleration: ṡ² is affine in s on each stage. We
never use toppra's spline output, and we run our own forward pass (see :class:`_ExactTOPPRA`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from toppra.algorithm import TOPPRA
from toppra.algorithm.algorithm import ParameterizationReturnCode
from toppra.constraint import DiscretizationType, LinearConstraint

from modpkm_cnc.planning.joint_path import JointPath, JointSpace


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
    window_stages: int = 600      # stages committed per window
    lookahead_factor: float = 1.5  # look-ahead >= this x the braking distance from the window's top speed
    max_window_stages: int = 20_000
    check_step: float = 0.5       # pose check spacing before planning, mm
    check_points_per_stage: int = 2  # interior points per stage of the planner's own limit check
    max_refinements: int = 12     # the first 4 halve offending stages, the rest tighten limits locally
    pose_chunk: int = 100_000     # poses per kinematics call in the dense checks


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
    solves: int = 0    # toppra solves, re-solves included
    solved_gridpoints: int = 0
    topp_seconds: float = 0.0  # wall time inside toppra (both passes), for benchmarks

    @property
    def duration(self) -> float:
        return float(self.t[-1])

    @property
    def gridpoints(self) -> int:
        return int(self.s.size)


class ToppFailure(Exception):
    """toppra gave no parametrisation; ``code`` is its return code (internal, wrapped by the caller);
    ``stage`` the stage whose LP failed, when known."""

    def __init__(self, code: str, stage: int | None = None) -> None:
        self.code, self.stage = code, stage
        super().__init__(code)


class _ActuatorConstraint(LinearConstraint):
    """|q'u + q''x| <= amax and x <= xcap, from arrays already evaluated at the gridpoints.

    Interpolation scheme: the constraint of stage i holds at s_i and at s_{i+1}. At its end the stage
    sees the left limits q'(s_{i+1}⁻), q''(s_{i+1}⁻) (``dq_left``, ``ddq_left``): on a piece break
    q'' jumps, and toppra's own converter would use the next piece's values there. ``xcap`` combines
    the actuator velocity limits and the feed cap (a bound on x at each gridpoint). Rows are divided by
    their (possibly locally tightened) limit so that F and g are the same at every gridpoint: the seidel
    wrapper silently returns zero speeds for per-gridpoint F.
    """

    def __init__(self, dq, ddq, dq_left, ddq_left, amax, xcap) -> None:
        super().__init__()
        self._a, self._b = dq / amax, ddq / amax
        self._a_left, self._b_left = dq_left / amax, ddq_left / amax
        self._xcap = xcap
        self.set_discretization_type(DiscretizationType.Interpolation)
        self.identical = True

    def compute_constraint_params(self, path, gridpoints, *args, **kwargs):
        n, dof = self._a.shape
        delta = np.diff(gridpoints)[:, None]
        # row i: stage i at its start (u, x_i) and at its end (x_{i+1} = x_i + 2·Δ_i·u)
        a = np.hstack([self._a, self._a])
        b = np.hstack([self._b, self._b])
        a[:-1, dof:] = self._a_left[1:] + 2 * delta * self._b_left[1:]
        b[:-1, dof:] = self._b_left[1:]
        # Rows are normalised (limits are 1): round-off coefficients such as 1e-14 make seidel's
        # 2-D LP return NaN (an uncontrollable stage that is not); they mean zero.
        for m in (a, b):
            m[np.abs(m) < 1e-10 * max(float(np.abs(m).max()), 1.0)] = 0.0
        eye = np.eye(dof)
        one = np.vstack([eye, -eye])
        F = np.block([[one, np.zeros_like(one)], [np.zeros_like(one), one]])
        xbound = np.column_stack([np.zeros(n), self._xcap])
        return a, b, np.zeros_like(a), F, np.ones(4 * dof), None, xbound  # (..., ubound, xbound)


class _ExactTOPPRA(TOPPRA):
    """TOPPRA whose forward pass keeps x_{i+1} = x_i + 2·Δ_i·u_i exactly.

    toppra 0.6.10 shaves x_{i+1} by 1e-4 relative after each step; recomputing u from the shaved x then
    over-brakes by about 1e-4·(braking distance)/Δs, i.e. several % on fine grids. We clip into the
    controllable set instead (a numerical-noise correction) and keep the rest of the algorithm.
    """

    def forward_pass(self, x_start: float) -> np.ndarray:
        K = self._problem_data.K
        deltas = self.solver_wrapper.get_deltas()
        xs = np.empty(self._N + 1)
        xs[0] = x_start
        self.solver_wrapper.setup_solver()
        i, tries = 0, 0
        # The target set of each stage is widened by rounding size: x_i often sits exactly on the edge of
        # its controllable set (the braking curve), where the stage LP is otherwise infeasible by 1 ulp.
        K_wide = np.column_stack([K[:, 0] * (1 - 1e-9) - 1e-15, K[:, 1] * (1 + 1e-9) + 1e-15])
        while i < self._N:
            res = self._forward_step(i, xs[i], K_wide[i + 1])
            if np.isnan(res[0]):
                # The stage LP is infeasible by rounding at the edge of the controllable set: lower x_i
                # a little (toppra lowers it by 0.1 % at once, which on a short stage means a large
                # spurious deceleration on the stage before), by 1e-9 relative first, then 10x more.
                if tries >= 7:
                    xs[i + 1:] = np.nan
                    break
                xs[i] *= 1 - 10.0 ** (tries - 9)
                tries += 1
                continue
            tries = 0
            xs[i + 1] = min(K[i + 1, 1], max(K[i + 1, 0], xs[i] + 2 * deltas[i] * res[0]))
            i += 1
        self.solver_wrapper.close_solver()
        return xs

    def solve(self, x_start: float, x_end: float) -> np.ndarray:
        """Squared path speeds at the gridpoints; raises :class:`ToppFailure`."""
        K = self.compute_controllable_sets(np.sqrt(x_end), np.sqrt(x_end))
        if np.isnan(K).any():
            stage = int(np.flatnonzero(np.isnan(K).any(axis=1)).max())
            raise ToppFailure(str(ParameterizationReturnCode.FailUncontrollable), stage)
        self._problem_data.K = K
        if x_start > K[0, 1]:
            # The caller keeps the previous window's grid on the overlap, so the start state is
            # controllable up to rounding; anything bigger is a real failure.
            if x_start > K[0, 1] * (1 + 1e-6) + 1e-12:
                raise ToppFailure(f"start speed not controllable ({x_start:.6g} > {K[0, 1]:.6g})")
            x_start = K[0, 1]
        if x_start < K[0, 0] - 1e-9 * (K[0, 1] + 1e-12):
            x_start = K[0, 0]  # a real lower bound (never at rest: the caller starts at rest or commits)
        xs = self.forward_pass(x_start)
        if np.isnan(xs).any():
            raise ToppFailure(str(ParameterizationReturnCode.ErrForwardPassFail))
        self._problem_data.return_code = ParameterizationReturnCode.Ok
        return xs


def speed_caps(dq: np.ndarray, vmax: np.ndarray, feed_cap: np.ndarray) -> np.ndarray:
    """Largest ṡ² (mm²/s²) allowed at each point by the actuator speeds and the feed cap."""
    with np.errstate(divide="ignore"):
        joint = np.min(vmax / np.abs(dq), axis=1)
    return np.minimum(joint, feed_cap) ** 2


def solve_stages(
    space: JointSpace, s: np.ndarray, dq: np.ndarray, ddq: np.ndarray, vmax: np.ndarray,
    amax: np.ndarray, xcap: np.ndarray, sd_start: float, sd_end: float = 0.0,
    dq_left: np.ndarray | None = None, ddq_left: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Time-optimal ṡ (N+1,) and s̈ (N,) on gridpoints ``s`` (mm) from ``sd_start`` to ``sd_end`` (mm/s).

    ``dq``/``ddq`` (N+1, nj) are dq/ds, d²q/ds² at ``s`` (``*_left``: their left limits, different on
    piece breaks; default the same); ``amax`` (N+1, nj) or (nj,) the acceleration limit, ``xcap``
    (N+1,) the bound on ṡ² from :func:`speed_caps`.
    """
    dq_left = dq if dq_left is None else dq_left
    ddq_left = ddq if ddq_left is None else ddq_left
    finite = xcap[np.isfinite(xcap)]
    if finite.size == 0 or finite.max() <= 0:
        raise ToppFailure("no finite speed bound on this stretch")
    # sigma advances by 1 per stage on average and x = (dsigma/dtau)² <= 1. With sigma in [0, 1] instead,
    # slow feeds on long windows make u = d²sigma/dtau² ~ 1e4 and seidel reports them uncontrollable.
    stages = s.size - 1
    ls = float(s[-1] - s[0]) / stages
    vref = float(np.sqrt(finite.max()))
    ts = ls / vref
    sigma = (s - s[0]) / ls
    sigma[-1] = float(stages)
    amax = np.broadcast_to(amax, dq.shape)
    # sigma and tau scaling: dq/dsigma = Ls·dq/ds, limits per tau: a·Ts², x_sigma = ṡ²·(Ts/Ls)².
    constraint = _ActuatorConstraint(dq * ls, ddq * ls**2, dq_left * ls, ddq_left * ls**2, amax * ts**2,
                                     np.minimum(xcap / vref**2, 1e8))
    algo = _ExactTOPPRA([constraint], JointPath(space, s[0], s[-1], ls, sigma[-1]), gridpoints=sigma,
                        solver_wrapper="seidel")
    xs = algo.solve((sd_start / vref) ** 2, (sd_end / vref) ** 2)
    xs = np.maximum(xs, 0.0)
    u = np.diff(xs) / (2 * np.diff(sigma))
    return np.sqrt(xs) * vref, u * ls / ts**2


def stage_times(s: np.ndarray, sd: np.ndarray) -> np.ndarray:
    """Cumulative time (N+1,) of the exact constant-acceleration stages, seconds."""
    speed_sum = sd[:-1] + sd[1:]
    if np.any(speed_sum <= 0):
        raise ToppFailure("the path speed stalls at zero inside a run")
    return np.concatenate([[0.0], np.cumsum(2 * np.diff(s) / speed_sum)])
