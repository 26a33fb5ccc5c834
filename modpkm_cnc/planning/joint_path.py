"""Joint-space path of one run: q(s) = IK(x(s)) with exact q'(s), q''(s).

``s`` is the run's own path parameter (mm of tool path, as ``Run.length``); poses are in the machine
frame M (mm/deg): ``run.evaluate(s) + origin``. toppra is handed a rescaled parameter
``sigma = (s - s0) / scale`` so that its numbers stay of order one (it fails silently on s in [0, 1000]).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from toppra.interpolator import AbstractGeometricPath


@dataclass(frozen=True)
class JointSpace:
    """A run bound to a machine and to where the program zero sits in M.

    ``origin`` (naxes,) is added to ``run.evaluate(s, 0)`` (zeros on the rotary columns).
    """

    run: Any
    machine: Any
    origin: np.ndarray

    @property
    def length(self) -> float:
        return float(self.run.length)

    @property
    def dof(self) -> int:
        return len(self.machine.joint_names)

    def poses(self, s: np.ndarray) -> np.ndarray:
        """Tool poses in M (n, naxes), mm/deg."""
        return np.asarray(self.run.evaluate(np.atleast_1d(s), 0), dtype=float) + self.origin

    def derivatives(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Joint values q (n, nj) and exact dq/ds, d²q/ds² at path parameters ``s`` (n,)."""
        return self.derivatives_and_tangent(s)[:3]

    def derivatives_and_tangent(self, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """(q, dq/ds, d²q/ds², dx/ds): the joint derivatives and the pose tangent (n, naxes)."""
        s = np.atleast_1d(np.asarray(s, dtype=float))
        jet = getattr(self.run, "evaluate_jet", None)
        if jet is not None:  # one piece look-up for the three orders
            x0, d1, d2 = jet(s)
            poses = x0 + self.origin
        else:
            poses = self.poses(s)
            d1 = np.asarray(self.run.evaluate(s, 1), dtype=float)
            d2 = np.asarray(self.run.evaluate(s, 2), dtype=float)
        # Strokes and reach were checked densely before planning; skip the per-call stroke check.
        q, dq, ddq = self.machine.inverse_derivatives(poses, d1, d2, check=False)
        return np.asarray(q), np.asarray(dq), np.asarray(ddq), d1


class JointPath(AbstractGeometricPath):
    """toppra view of ``space`` on [s0, s1], parameter sigma = (s - s0) / scale in [0, (s1 - s0) / scale].

    Derivatives are with respect to sigma: dq/dsigma = scale · dq/ds, d²q/dsigma² = scale² · d²q/ds².
    """

    def __init__(
        self, space: JointSpace, s0: float, s1: float, scale: float, end: float | None = None,
    ) -> None:
        self.space, self.s0, self.s1, self.scale = space, float(s0), float(s1), float(scale)
        # ``end`` pins the last sigma exactly (toppra compares the grid ends with path_interval by ==)
        self._interval = np.array([0.0, (self.s1 - self.s0) / self.scale if end is None else float(end)])

    def to_s(self, sigma: np.ndarray) -> np.ndarray:
        return self.s0 + self.scale * np.asarray(sigma, dtype=float)

    def derivatives(self, sigma: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(q, dq/dsigma, d²q/dsigma²) at ``sigma`` (n,), each (n, dof)."""
        q, dq, ddq = self.space.derivatives(np.clip(self.to_s(sigma), self.s0, self.s1))
        return q, dq * self.scale, ddq * self.scale**2

    def __call__(self, path_positions: float | np.ndarray, order: int = 0) -> np.ndarray:
        scalar = np.isscalar(path_positions) or np.ndim(path_positions) == 0
        values = self.derivatives(np.atleast_1d(path_positions))[order]
        return values[0] if scalar else values

    @property
    def dof(self) -> int:
        return self.space.dof

    @property
    def path_interval(self) -> np.ndarray:
        return self._interval
