"""TOPP-RA by the ``toppra`` library: the reference for the closed-form solver of :mod:`.topp`.

``PlanOptions(solver="toppra")`` (``post --solver toppra``) plans with it instead: the same problem
(Interpolation scheme, the same stages and limits), solved by toppra's per-stage LPs (seidel). It is
about 3x slower; use it to cross-check a plan with the library of TOPP-RA's authors. The tests compare
the two solvers on random problems and on whole programs.

Inside toppra both the path parameter and time are rescaled (sigma = (s - s0) / Ls, tau = t / Ts) so
that sigma, dsigma/dtau and its square stay of order one (``../shared/notes/toppra.md``); toppra's
spline output is never used, and its forward pass is replaced (see :class:`_ExactTOPPRA`).
"""

from __future__ import annotations

import numpy as np
from toppra.algorithm import TOPPRA
from toppra.algorithm.algorithm import ParameterizationReturnCode
from toppra.constraint import DiscretizationType, LinearConstraint
from toppra.interpolator import AbstractGeometricPath

from modpkm_cnc.planning.topp import ToppFailure, stage_inputs


class _Grid(AbstractGeometricPath):
    """The path as toppra needs to see it here: an interval and a dimension (the constraint below
    carries every derivative already evaluated at the gridpoints)."""

    def __init__(self, end: float, dof: int) -> None:
        self._interval, self._dof = np.array([0.0, float(end)]), dof

    def __call__(self, path_positions, order: int = 0):
        return np.zeros((np.size(path_positions), self._dof))

    @property
    def dof(self) -> int:
        return self._dof

    @property
    def path_interval(self) -> np.ndarray:
        return self._interval


class _ActuatorConstraint(LinearConstraint):
    """|q'u + q''x| <= amax and x <= xcap, from arrays already evaluated at the gridpoints.

    Interpolation scheme: the constraint of stage i holds at s_i and at s_{i+1}. At its end the stage
    sees the left limits q'(s_{i+1}⁻), q''(s_{i+1}⁻) (``dq_left``, ``ddq_left``). Rows are divided by
    their limit so that F and g are the same at every gridpoint: the seidel wrapper silently returns
    zero speeds for per-gridpoint F.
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
        # Round-off coefficients such as 1e-14 make seidel's 2-D LP return NaN (an uncontrollable stage
        # that is not); they mean zero.
        for m in (a, b):
            m[np.abs(m) < 1e-10 * max(float(np.abs(m).max()), 1.0)] = 0.0
        eye = np.eye(dof)
        one = np.vstack([eye, -eye])
        F = np.block([[one, np.zeros_like(one)], [np.zeros_like(one), one]])
        xbound = np.column_stack([np.zeros(n), self._xcap])
        return a, b, np.zeros_like(a), F, np.ones(4 * dof), None, xbound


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
        # x_i often sits exactly on the edge of its controllable set (the braking curve), where the
        # stage LP is otherwise infeasible by 1 ulp: widen the target sets by rounding size.
        K_wide = np.column_stack([K[:, 0] * (1 - 1e-9) - 1e-15, K[:, 1] * (1 + 1e-9) + 1e-15])
        while i < self._N:
            res = self._forward_step(i, xs[i], K_wide[i + 1])
            if np.isnan(res[0]):
                # Infeasible by rounding at the edge: lower x_i by 1e-9 relative first, then 10x more
                # (toppra lowers it by 0.1 % at once: a large spurious deceleration on a short stage).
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

    def controllable(self, x_end: float) -> np.ndarray:
        """Controllable sets of a stop in [0, x_end] at the end."""
        K = self.compute_controllable_sets(0.0, np.sqrt(x_end))
        if np.isnan(K).any():
            raise ToppFailure(str(ParameterizationReturnCode.FailUncontrollable))
        return K

    def solve_from(self, x_start: float, K: np.ndarray) -> np.ndarray:
        self._problem_data.K = K
        if x_start > K[0, 1]:
            if x_start > K[0, 1] * (1 + 1e-6) + 1e-12:
                raise ToppFailure(f"start speed not controllable ({x_start:.6g} > {K[0, 1]:.6g})")
            x_start = K[0, 1]
        xs = self.forward_pass(max(x_start, K[0, 0]))
        if np.isnan(xs).any():
            raise ToppFailure(str(ParameterizationReturnCode.ErrForwardPassFail))
        return xs


def solve_stages_toppra(
    s: np.ndarray, dq: np.ndarray, ddq: np.ndarray, amax: np.ndarray, xcap: np.ndarray, sd_start: float,
    dq_left: np.ndarray | None = None, ddq_left: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, int]:
    """:func:`modpkm_cnc.planning.topp.solve_stages`, by toppra: same arguments, same results (ṡ, s̈ and
    ``free``, the last gridpoint whose speed does not depend on the stop at the end: where the
    controllable sets ending at rest and ending open agree, to 1e-9 relative)."""
    dq_left, ddq_left, xcap_max = stage_inputs(dq, ddq, dq_left, ddq_left, xcap)
    # sigma advances by 1 per stage on average and x = (dsigma/dtau)² <= 1. With sigma in [0, 1] instead,
    # slow feeds on long windows make u = d²sigma/dtau² ~ 1e4 and seidel reports them uncontrollable.
    stages = s.size - 1
    ls = float(s[-1] - s[0]) / stages
    vref = float(np.sqrt(xcap_max))
    ts = ls / vref
    sigma = (s - s[0]) / ls
    sigma[-1] = float(stages)
    amax = np.broadcast_to(amax, dq.shape)
    # dq/dsigma = Ls·dq/ds; limits per tau: a·Ts²; x_sigma = ṡ²·(Ts/Ls)².
    xcap_sigma = np.minimum(xcap / vref**2, 1e8)
    constraint = _ActuatorConstraint(dq * ls, ddq * ls**2, dq_left * ls, ddq_left * ls**2, amax * ts**2,
                                     xcap_sigma)
    algo = _ExactTOPPRA([constraint], _Grid(sigma[-1], dq.shape[1]), gridpoints=sigma,
                        solver_wrapper="seidel")
    K = algo.controllable(0.0)
    open_end = algo.controllable(float(xcap_sigma[-1]))
    same = np.isclose(K[:, 1], open_end[:, 1], rtol=1e-9, atol=1e-15)
    free = stages if same.all() else int(np.argmin(same)) - 1
    xs = np.maximum(algo.solve_from((sd_start / vref) ** 2, K), 0.0)
    return np.sqrt(xs) * vref, np.diff(xs) / (2 * np.diff(sigma)) * ls / ts**2, free
