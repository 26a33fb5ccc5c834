"""The pose of a run and its first two derivatives at many path parameters, compiled
(:mod:`modpkm_cnc.jit`): the planner's checks and the servo-rate sampler evaluate the path at every
check point and sample, where numpy's per-piece-family gathers cost more than the formulas. Same
formulas and operation order as :func:`~modpkm_cnc.path.pieces.circlin_eval` and
:func:`~modpkm_cnc.path.pieces.quintic_eval` (bit for bit on lines and blends; libm's sin/cos may differ
from numpy's in the last place on arcs)."""

from __future__ import annotations

import math

import numpy as np

from modpkm_cnc.jit import compiled

BLEND = 4  # path.run.BLEND (not imported: run.py imports this module)


def _run_jet(s, breaks, codes, sub, P0, D, R, th0, om, a1, a2, coef, T):  # pragma: no cover (compiled)
    n, k, na = s.size, codes.size, P0.shape[1]
    length = breaks[k]
    x0, d1, d2 = np.empty((n, na)), np.empty((n, na)), np.empty((n, na))
    for p in range(n):
        sp = min(max(s[p], 0.0), length)
        i = min(max(np.searchsorted(breaks, sp, side="right") - 1, 0), k - 1)
        u = sp - breaks[i]
        j = sub[i]
        if codes[i] == BLEND:
            Tj = T[j]
            t = u / Tj
            for a in range(na):
                v = coef[j, 5, a]
                for m in range(4, -1, -1):
                    v = v * t + coef[j, m, a]
                x0[p, a] = v
                v = coef[j, 5, a] * 5.0
                for m in range(3, -1, -1):
                    v = v * t + coef[j, m + 1, a] * (m + 1.0)
                d1[p, a] = v / Tj
                v = coef[j, 5, a] * 20.0
                v = v * t + coef[j, 4, a] * 12.0
                v = v * t + coef[j, 3, a] * 6.0
                v = v * t + coef[j, 2, a] * 2.0
                d2[p, a] = v / (Tj * Tj)
        else:
            phi = th0[j] + om[j] * u
            for a in range(na):
                x0[p, a] = P0[j, a] + D[j, a] * u
                d1[p, a] = D[j, a]
                d2[p, a] = 0.0
            r, w = R[j], om[j]
            c, sn = math.cos(phi), math.sin(phi)
            x0[p, a1[j]] += r * (c - math.cos(th0[j]))
            x0[p, a2[j]] += r * (sn - math.sin(th0[j]))
            d1[p, a1[j]] += -r * w * sn
            d1[p, a2[j]] += r * w * c
            d2[p, a1[j]] += -r * (w * w) * c
            d2[p, a2[j]] += -r * (w * w) * sn
    return x0, d1, d2


def _speed_caps(s, breaks, codes, sub, P0, D, R, th0, om, a1, a2, coef, T, cap, varying,
                tip):  # pragma: no cover (compiled)
    """Run.speed_limit without a tangent at hand: the piece's cap, divided on ``varying`` pieces by
    |d tip/ds| from the same derivative formulas as :func:`_run_jet`."""
    n, k, na = s.size, codes.size, P0.shape[1]
    length = breaks[k]
    out = np.empty(n)
    d1 = np.empty(na)
    for p in range(n):
        sp = min(max(s[p], 0.0), length)
        i = min(max(np.searchsorted(breaks, sp, side="right") - 1, 0), k - 1)
        c = cap[i]
        if varying[i]:
            u = sp - breaks[i]
            j = sub[i]
            if codes[i] == BLEND:
                Tj = T[j]
                t = u / Tj
                for a in range(na):
                    v = coef[j, 5, a] * 5.0
                    for m in range(3, -1, -1):
                        v = v * t + coef[j, m + 1, a] * (m + 1.0)
                    d1[a] = v / Tj
            else:
                phi = th0[j] + om[j] * u
                for a in range(na):
                    d1[a] = D[j, a]
                r, w = R[j], om[j]
                d1[a1[j]] += -r * w * math.sin(phi)
                d1[a2[j]] += r * w * math.cos(phi)
            norm2 = 0.0
            for a in tip:
                norm2 += d1[a] * d1[a]
            c = c / max(math.sqrt(norm2), 1e-12)
        out[p] = c
    return out


def speed_caps(s: np.ndarray, arrays: tuple, cap: np.ndarray, varying: np.ndarray,
               tip: np.ndarray) -> np.ndarray:
    """Feed cap on ds/dt (n,) at ``s`` (n,): ``cap`` per piece, over |d tip/ds| on the ``varying``
    pieces (bool per piece); ``tip`` the pose columns of the tip (int64); ``arrays`` as for
    :func:`run_jet`."""
    return compiled(_speed_caps)(np.require(s, np.float64, ("C", "W")), *arrays, cap, varying, tip)


def run_jet(s: np.ndarray, arrays: tuple) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(pose, d/ds, d²/ds²) (n, naxes) at ``s`` (n,), clipped to the run; ``arrays`` from
    :meth:`~modpkm_cnc.path.run.Run.kernel_arrays`."""
    return compiled(_run_jet)(np.require(s, np.float64, ("C", "W")), *arrays)
