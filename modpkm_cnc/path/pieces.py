"""Vectorised geometry kernels of the two piece families of a tool path.

Every pose is a row over the machine axes (mm for X Y Z, degrees for A B C). A piece is a function of
its local parameter ``u`` in [0, L] (tool-tip arc length in mm, or the rotary angle norm in degrees for
a piece whose tip stands still).

* Circular-linear family (lines, arcs, helices, rotary-only moves)::

      pose(u) = P0 + D u + R [(cos phi - cos th0) e_a1 + (sin phi - sin th0) e_a2],  phi = th0 + om u

  with ``e_a1``, ``e_a2`` the unit columns of the arc plane in right-handed order (XY: X, Y; XZ: Z, X;
  YZ: Y, Z) and ``R = 0`` for straight pieces. ``D`` carries the helical axis, the rotary axes (linear
  in the tip's progress, as TCP controllers interpolate them) and a tiny linear correction that makes an
  arc whose end radius differs slightly from its start radius end exactly on its programmed end.
* Quintic family (blends): ``pose(t) = sum_k c_k t^k`` with ``t = u / T`` in [0, 1].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Below this much tip travel (mm) a move is rotary-only; below both it is zero-length and dropped.
EPS_TIP = 1e-6
EPS_ROT = 1e-6

# Plane -> (first in-plane axis, second in-plane axis, normal) in right-handed order, so that a
# positive angle is counter-clockwise seen from the positive normal (the sign convention of ``turns``).
PLANE_AXES: dict[str, tuple[str, str, str]] = {"XY": ("X", "Y", "Z"), "XZ": ("Z", "X", "Y"),
                                               "YZ": ("Y", "Z", "X")}
# Order of ``Move.center`` for each plane (moves.py): XY -> (x, y), XZ -> (x, z), YZ -> (y, z).
CENTER_ORDER: dict[str, tuple[str, str]] = {"XY": ("X", "Y"), "XZ": ("X", "Z"), "YZ": ("Y", "Z")}


@dataclass(frozen=True, eq=False)
class CircLin:
    """Arrays of k circular-linear pieces: ``P0``, ``D`` (k, n); ``R``, ``th0``, ``om`` (k,); ``a1``, ``a2``
    (k,) column indices of the arc plane (any valid column when ``R == 0``)."""

    P0: np.ndarray
    D: np.ndarray
    R: np.ndarray
    th0: np.ndarray
    om: np.ndarray
    a1: np.ndarray
    a2: np.ndarray

    def take(self, idx: np.ndarray) -> CircLin:
        return CircLin(*(getattr(self, f)[idx] for f in ("P0", "D", "R", "th0", "om", "a1", "a2")))

    def slice(self, a: int, b: int) -> CircLin:
        """Pieces a..b-1 as views."""
        return CircLin(*(getattr(self, f)[a:b] for f in ("P0", "D", "R", "th0", "om", "a1", "a2")))

    def trimmed(self, start: np.ndarray) -> CircLin:
        """The same pieces re-based to start ``start`` (k,) further along (the curve is unchanged)."""
        return CircLin(circlin_eval(self, start, 0), self.D, self.R, self.th0 + self.om * start, self.om,
                       self.a1, self.a2)


def circlin_eval(c: CircLin, u: np.ndarray, order: int) -> np.ndarray:
    """Pose (order 0) or its derivative d^order/du^order, row i for piece i at local parameter u[i]."""
    k = u.shape[0]
    phi = c.th0 + c.om * u
    rows = np.arange(k)
    if order == 0:
        out = c.P0 + c.D * u[:, None]
        v1, v2 = c.R * (np.cos(phi) - np.cos(c.th0)), c.R * (np.sin(phi) - np.sin(c.th0))
    elif order == 1:
        out = c.D.copy()
        v1, v2 = -c.R * c.om * np.sin(phi), c.R * c.om * np.cos(phi)
    elif order == 2:
        out = np.zeros_like(c.D)
        w = -c.R * c.om**2
        v1, v2 = w * np.cos(phi), w * np.sin(phi)
    else:
        raise ValueError(f"order must be 0, 1 or 2, not {order}")
    # Each row has exactly one a1 and one distinct a2 column, so plain fancy-index adds are safe.
    out[rows, c.a1] += v1
    out[rows, c.a2] += v2
    return out


def quintic_coeffs(p0: np.ndarray, v0: np.ndarray, a0: np.ndarray, p1: np.ndarray, v1: np.ndarray,
                   a1: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Coefficients (b, 6, n) in t = u/T of the quintic matching value, d/du and d²/du² at both ends.

    Inputs are (b, n) rows of pose and derivatives with respect to u, ``T`` (b,) the parameter length.
    """
    T = T[:, None]
    v0, v1 = v0 * T, v1 * T
    a0, a1 = a0 * T**2, a1 * T**2
    dp = p1 - p0
    c3 = 10 * dp - 6 * v0 - 4 * v1 - 1.5 * a0 + 0.5 * a1
    c4 = -15 * dp + 8 * v0 + 7 * v1 + 1.5 * a0 - a1
    c5 = 6 * dp - 3 * v0 - 3 * v1 - 0.5 * a0 + 0.5 * a1
    return np.stack([p0, v0, 0.5 * a0, c3, c4, c5], axis=1)


_DERIV = (np.array([1, 1, 1, 1, 1, 1.0]), np.array([1, 2, 3, 4, 5.0]), np.array([2, 6, 12, 20.0]))


def quintic_eval(coef: np.ndarray, T: np.ndarray, u: np.ndarray, order: int) -> np.ndarray:
    """d^order/du^order of quintics ``coef`` (b, 6, n) at local parameters u (b,), rows per piece."""
    t = (u / T)[:, None]
    if order == 0:
        c = coef
    elif order == 1:
        c = coef[:, 1:] * _DERIV[1][None, :, None]
    elif order == 2:
        c = coef[:, 2:] * _DERIV[2][None, :, None]
    else:
        raise ValueError(f"order must be 0, 1 or 2, not {order}")
    out = c[:, -1].copy()
    for j in range(c.shape[1] - 2, -1, -1):  # Horner over at most 6 coefficients, vectorised over rows
        out = out * t + c[:, j]
    return out / T[:, None] ** order


def quintic_unit_shape(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Weights alpha, beta (and d/dt) of the symmetric blend of two straight lines.

    For lines through a corner V with unit-parameter directions w1 (in) and w2 (out), trimmed by d on
    both sides and joined by the quintic over T = 2d with zero second derivatives at the ends, the blend is
    exactly ``V + d (alpha(t) w1 + beta(t) w2)``: the shape scales linearly with d, which is what makes the
    tolerance bound for line-line corners exact.
    """
    one = np.ones(1)
    zero = np.zeros(1)
    ca = quintic_coeffs(-one[:, None], one[:, None], zero[:, None], zero[:, None], zero[:, None],
                        zero[:, None], 2 * one)[0, :, 0]
    cb = quintic_coeffs(zero[:, None], zero[:, None], zero[:, None], one[:, None], one[:, None],
                        zero[:, None], 2 * one)[0, :, 0]
    pw = t[:, None] ** np.arange(6)
    dpw = np.concatenate([np.zeros((t.size, 1)), pw[:, :5] * np.arange(1, 6)], axis=1)
    return pw @ ca, pw @ cb, dpw @ ca, dpw @ cb


def arc_geometry(start: dict[str, float], end: dict[str, float], center: tuple[float, float], plane: str,
                 turns: int) -> tuple[float, float, float, float, float, str, str, str] | None:
    """Arc or helix from the tip positions ``start``/``end`` (letters X Y Z -> mm).

    Returns (R, th0, sweep, axial, length, e1, e2, normal) with sweep signed in radians (+ CCW about the
    positive normal), axial the travel along the normal (mm) and length the tip arc length (mm), or None
    for a degenerate arc (zero radius), which the caller treats as a straight move.
    """
    e1, e2, nrm = PLANE_AXES[plane]
    cc = dict(zip(CENTER_ORDER[plane], center, strict=True))
    s1, s2 = start[e1] - cc[e1], start[e2] - cc[e2]
    f1, f2 = end[e1] - cc[e1], end[e2] - cc[e2]
    R = math.hypot(s1, s2)
    if R < EPS_TIP or turns == 0:
        return None
    th0, th1 = math.atan2(s2, s1), math.atan2(f2, f1)
    two_pi = 2 * math.pi
    if turns > 0:
        sweep = (th1 - th0) % two_pi
    else:
        sweep = -((th0 - th1) % two_pi)
    if abs(sweep) * R < EPS_TIP:  # start == end: a full circle, not a zero arc
        sweep = math.copysign(two_pi, turns)
    sweep += math.copysign(two_pi * (abs(turns) - 1), turns)
    axial = end[nrm] - start[nrm]
    return R, th0, sweep, axial, math.hypot(R * sweep, axial), e1, e2, nrm
