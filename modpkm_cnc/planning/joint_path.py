"""Joint-space path of one run: q(s) = IK(x(s)) with exact q'(s), q''(s).

``s`` is the run's own path parameter (mm of tool path, as ``Run.length``); poses are in the machine
frame M (mm/deg): ``run.evaluate(s) + origin``.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np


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
        return self.jet(s)[1:]

    def jet(self, s: np.ndarray) -> tuple[np.ndarray, ...]:
        """(poses, q, dq/ds, d²q/ds², dx/ds) at path parameters ``s`` (n,): the tool poses in M (n, naxes)
        mm/deg, then as :meth:`derivatives_and_tangent`."""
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
        return poses, np.asarray(q), np.asarray(dq), np.asarray(ddq), d1
