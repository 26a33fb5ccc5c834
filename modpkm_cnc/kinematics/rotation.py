"""Rotation module: a tool body on a revolute (beta, one PUU leg) or universal (beta, gamma, two PUU legs)
joint at P. Forward kinematics of the orientation once P is known (decoupled, as the paper promises).

Leg k: b_k = P + R·c_k on a rod of length L_k from the slider a_k, i.e. |v_k + R c_k|² = L_k² with
v_k = P - a_k. Angles are in radians here.
"""

from __future__ import annotations

import numpy as np

from modpkm_cnc.errors import KinematicsError

from .legs import _rx, _ry

KINDS = {"revolute": (("B",), 1), "universal": (("A", "B"), 2)}


def one_leg_candidates(v: np.ndarray, c: np.ndarray, length: float) -> tuple[np.ndarray, np.ndarray]:
    """Both roots beta (N, 2) of P cos(beta) + Q sin(beta) = S and the reach margin 1 - |S|/sqrt(P²+Q²).

    ``v`` (N, 3) = P - a, ``c`` (3,) the lever in the tool body. The two roots merge exactly at the
    rotational parallel singularity (rod in line with the lever); a negative margin means unreachable.
    """
    p = v[:, 0] * c[0] + v[:, 2] * c[2]
    q = v[:, 0] * c[2] - v[:, 2] * c[0]
    s = 0.5 * (length**2 - np.einsum("ni,ni->n", v, v) - c @ c) - v[:, 1] * c[1]
    amp = np.hypot(p, q)
    ratio = s / amp
    spread = np.arccos(np.clip(ratio, -1.0, 1.0))
    phase = np.arctan2(q, p)
    roots = np.stack([phase + spread, phase - spread], axis=-1)
    return np.angle(np.exp(1j * roots)), 1.0 - np.abs(ratio)


def two_leg_newton(
    v: np.ndarray, c: np.ndarray, lengths: np.ndarray, seed: np.ndarray, *, tol: float = 1e-12,
    max_iter: int = 40, max_step: float = 0.25,
) -> np.ndarray:
    """(beta, gamma) (N, 2) solving |v_k + R c_k|² = L_k², k = 1, 2, by a damped 2×2 Newton iteration.

    ``v`` (N, 2, 3), ``c`` (2, 3), ``seed`` (N, 2) rad (the previous sample or the nominal pose). Steps
    are limited to ``max_step`` rad so that a poor seed does not jump to another assembly mode. Raises
    :class:`KinematicsError` naming the first pose that did not converge (singular or unassemblable).
    """
    x = np.array(seed, dtype=float, copy=True)
    scale = lengths**2
    active = np.ones(len(x), dtype=bool)
    for _ in range(max_iter):
        if not active.any():
            break
        xa, va = x[active], v[active]
        ry0, rx0 = _ry(xa[:, 0], 0), _rx(xa[:, 1], 0)
        rc = np.einsum("nij,kj->nki", ry0 @ rx0, c)
        rb = np.einsum("nij,kj->nki", _ry(xa[:, 0], 1) @ rx0, c)
        rg = np.einsum("nij,kj->nki", ry0 @ _rx(xa[:, 1], 1), c)
        bv = va + rc
        f = (np.einsum("nki,nki->nk", bv, bv) - lengths**2) / scale
        jac = 2.0 * np.stack([np.einsum("nki,nki->nk", bv, rb), np.einsum("nki,nki->nk", bv, rg)], -1)
        jac /= scale[None, :, None]
        det = jac[:, 0, 0] * jac[:, 1, 1] - jac[:, 0, 1] * jac[:, 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            step = np.stack([
                (jac[:, 1, 1] * f[:, 0] - jac[:, 0, 1] * f[:, 1]) / det,
                (jac[:, 0, 0] * f[:, 1] - jac[:, 1, 0] * f[:, 0]) / det,
            ], axis=-1)
        bad = ~np.isfinite(step).all(axis=-1)
        step[bad] = 0.0
        norm = np.abs(step).max(axis=-1)
        step *= np.minimum(1.0, max_step / np.maximum(norm, 1e-300))[:, None]
        x[active] = xa - step
        done = norm < tol  # the step just taken was tiny: quadratic convergence makes x exact
        if bad.any():
            index = int(np.flatnonzero(active)[np.flatnonzero(bad)[0]])
            raise KinematicsError(
                f"pose {index}: orientation forward kinematics hit a singular Jacobian "
                "(rotation legs at a parallel singularity)", index=index, what="rotation legs")
        idx = np.flatnonzero(active)
        active[idx[done]] = False
    if active.any():
        index = int(np.flatnonzero(active)[0])
        raise KinematicsError(
            f"pose {index}: orientation forward kinematics did not converge in {max_iter} Newton steps "
            "(joint values not assemblable near the seed)", index=index, what="rotation legs")
    return x
