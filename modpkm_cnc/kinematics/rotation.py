"""Rotation module: a tool body on a revolute (beta, one PUU leg) or universal (beta, gamma, two PUU legs)
joint at P. Forward kinematics of the orientation once P is known (decoupled, as the paper promises).

Leg k: b_k = P + R·c_k on a rod of length L_k from the slider a_k, i.e. |v_k + R c_k|² = L_k² with
v_k = P - a_k. Angles are in radians here.
"""

from __future__ import annotations

import numpy as np

from modpkm_cnc.errors import KinematicsError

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
    return (roots + np.pi) % (2 * np.pi) - np.pi, 1.0 - np.abs(ratio)


def _residuals(v: np.ndarray, c: np.ndarray, lengths: np.ndarray, beta: np.ndarray, gamma: np.ndarray):
    """f_k = (|v_k + R c_k|² - L_k²) / L_k² and its 2×2 Jacobian in (beta, gamma): three (2, N) arrays,
    both legs in one array operation each."""
    cb, sb, cg, sg = np.cos(beta), np.sin(beta), np.cos(gamma), np.sin(gamma)
    cx, cy, cz = c.T[..., None]  # (2, 1): the arrays below are (2, N), one contiguous row per leg
    vx, vy, vz = v.T
    wy, wz = cy * cg - cz * sg, cy * sg + cz * cg  # R_x(gamma)·c; its d/dgamma is (0, -wz, wy)
    bx = vx + cx * cb + wz * sb
    by = vy + wy
    bz = vz - cx * sb + wz * cb
    scale = 1.0 / lengths[:, None] ** 2
    f = (bx * bx + by * by + bz * bz) * scale - 1.0
    jb = 2.0 * scale * (bx * (wz * cb - cx * sb) + bz * (-cx * cb - wz * sb))
    jg = 2.0 * scale * (bx * wy * sb - by * wz + bz * wy * cb)
    return f, jb, jg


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
    index = np.arange(len(x))  # poses still iterating
    for _ in range(max_iter):
        if not len(index):
            return x
        every = len(index) == len(x)  # the usual case: no fancy indexing while all poses iterate
        active = slice(None) if every else index
        (f0, f1), (b0, b1), (g0, g1) = _residuals(v[active], c, lengths, x[active, 0], x[active, 1])
        det = b0 * g1 - g0 * b1
        with np.errstate(divide="ignore", invalid="ignore"):
            step_b = (g1 * f0 - g0 * f1) / det
            step_g = (b0 * f1 - b1 * f0) / det
        bad = ~(np.isfinite(step_b) & np.isfinite(step_g))
        if np.count_nonzero(bad):
            first = int(index[np.flatnonzero(bad)[0]])
            raise KinematicsError(
                f"pose {first}: orientation forward kinematics hit a singular Jacobian "
                "(rotation legs at a parallel singularity)", index=first, what="rotation legs")
        norm = np.maximum(np.abs(step_b), np.abs(step_g))
        damp = np.minimum(1.0, max_step / np.maximum(norm, 1e-300))
        x[active, 0] -= damp * step_b
        x[active, 1] -= damp * step_g
        index = index[norm >= tol]  # the step just taken was tiny: quadratic convergence makes x exact
    if len(index):
        first = int(index[0])
        raise KinematicsError(
            f"pose {first}: orientation forward kinematics did not converge in {max_iter} Newton steps "
            "(joint values not assemblable near the seed)", index=first, what="rotation legs")
    return x
