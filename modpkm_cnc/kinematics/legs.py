"""The one leg equation shared by every actuated leg, and the tool-body rotation with its derivatives.

A leg is a slider a(rho) = o + rho·e on a fixed rail (origin o, unit direction e, mm) joined to an
attachment point b on the moving body by a link of length L: |b - a(rho)| = L, hence with w = b - o

    rho = e·w + sigma·sqrt(L² - |w|² + (e·w)²)

(sigma = ±1 is the working mode). Everything here works on stacked arrays: points are (N, K, 3) for N
poses and K legs, so a batch never loops in Python over poses.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Jet(NamedTuple):
    """A quantity and its first and second derivatives along a path parameter (``None`` when unused)."""

    value: np.ndarray
    d1: np.ndarray | None = None
    d2: np.ndarray | None = None


def dot(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Dot product over the last axis (of length 3), broadcasting like ``*``; summed in the order
    x + y + z (a reduction or einsum may sum otherwise)."""
    ab = a * b
    return ab[..., 0] + ab[..., 1] + ab[..., 2]


def det(m: np.ndarray) -> np.ndarray:
    """Determinants of stacked 2×2 or 3×3 matrices (..., n, n), in closed form (LAPACK is slow here)."""
    if m.shape[-1] == 2:
        return m[..., 0, 0] * m[..., 1, 1] - m[..., 0, 1] * m[..., 1, 0]
    if m.shape[-1] == 3:  # row 0 · (row 1 × row 2), the cross product as np.cross forms it
        r, a, b = m[..., 0, :], m[..., 1, :], m[..., 2, :]
        return (r[..., 0] * (a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1])
                + r[..., 1] * (a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2])
                + r[..., 2] * (a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]))
    return np.linalg.det(m)


def leg_discriminant(w: np.ndarray, e: np.ndarray, length: np.ndarray) -> np.ndarray:
    """L² - |w|² + (e·w)² (mm²): negative when the attachment point is out of the leg's reach."""
    g = dot(w, e)
    return length**2 - dot(w, w) + g * g


def solve_leg(w: np.ndarray, e: np.ndarray, length: np.ndarray, sigma: np.ndarray) -> tuple[Jet, np.ndarray]:
    """Joint value rho (and its path derivatives) of legs with ``w = b - o``: (O, N, K, 3) -> (N, K)
    each, ``w`` stacking the value and its derivatives along the path (O = 1, 2 or 3); also the
    discriminants L² - |w|² + (e·w)² (N, K) mm² for the caller's reach check.

    The discriminant is clipped at 0 so that a grazing pose gives the serial-singular value instead of
    NaN; an unreachable pose gives a value the caller must reject.
    """
    g = dot(w, e)  # e·w and its derivatives
    ww = dot(w[0], w)  # w·w, w·w', w·w''
    disc = length**2 - ww[0] + g[0] * g[0]
    root = np.sqrt(np.maximum(disc, 0.0))
    rho = g[0] + sigma * root
    if len(w) == 1:
        return Jet(rho), disc
    half1 = g[0] * g[1] - ww[1]  # disc' / 2
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_root = 1.0 / root
        rho1 = g[1] + sigma * half1 * inv_root
        if len(w) == 2:
            return Jet(rho, rho1), disc
        half2 = (g[1] * g[1] + g[0] * g[2]) - (dot(w[1], w[1]) + ww[2])  # disc'' / 2
        rho2 = g[2] + sigma * (half2 * inv_root - half1 * half1 * (inv_root * inv_root * inv_root))  # not pow
    return Jet(rho, rho1, rho2), disc


def ry_apply(p: np.ndarray, c: np.ndarray, s: np.ndarray, order: int = 0) -> np.ndarray:
    """R_y(beta)·p (order 0) or d/dbeta, d²/dbeta² of it; c, s = cos, sin of beta, broadcast on p[..., 0]."""
    x, y, z = p[..., 0], p[..., 1], p[..., 2]
    if order == 0:
        return np.stack([x * c + z * s, np.broadcast_to(y, np.broadcast(x, c).shape), z * c - x * s], -1)
    zero = np.zeros(np.broadcast(x, c).shape)
    if order == 1:
        return np.stack([z * c - x * s, zero, -x * c - z * s], -1)
    return np.stack([-x * c - z * s, zero, x * s - z * c], -1)


def rotate(beta: np.ndarray, gamma: np.ndarray | None, vectors: np.ndarray) -> np.ndarray:
    """R(beta, gamma)·v for fixed body vectors v (M, 3) along a path: (O, N, M, 3).

    ``beta``/``gamma`` (O, N) stack the angles (rad) and their path derivatives (O = 1, 2 or 3);
    ``gamma`` None is 0 (one rotation). The exact jets R_β β' + R_γ γ' and R_ββ β'² + 2 R_βγ β'γ' +
    R_γγ γ'² + R_β β'' + R_γ γ'', component by component in closed form: every partial is ± a product
    already formed for R·v, so a small batch costs a few dozen array operations.
    """
    order, n = beta.shape
    x, y, z = vectors.T
    cb, sb = np.cos(beta[0])[:, None], np.sin(beta[0])[:, None]
    if gamma is None:
        wy, wz = y, z  # R_x(0)·v
    else:
        cg, sg = np.cos(gamma[0])[:, None], np.sin(gamma[0])[:, None]
        wy, wz = y * cg - z * sg, y * sg + z * cg
    out = np.empty((order, n, len(vectors), 3))
    rx = out[0, ..., 0] = x * cb + wz * sb  # R·v = (rx, wy, rz); R_β·v = (rz, 0, -rx)
    rz = out[0, ..., 2] = wz * cb - x * sb
    out[0, ..., 1] = wy
    if order == 1:
        return out
    b1 = beta[1][:, None]
    if gamma is None:
        out[1, ..., 0] = rz * b1
        out[1, ..., 1] = 0.0
        out[1, ..., 2] = -rx * b1
        if order == 3:
            b2, b1sq = beta[2][:, None], b1**2
            out[2, ..., 0] = rz * b2 - rx * b1sq  # R_ββ·v = -(rx, 0, rz)
            out[2, ..., 1] = 0.0
            out[2, ..., 2] = -rz * b1sq - rx * b2
        return out
    g1 = gamma[1][:, None]
    gx, gz = wy * sb, wy * cb  # R_γ·v = (gx, -wz, gz), R_βγ·v = (gz, 0, -gx)
    out[1, ..., 0] = rz * b1 + gx * g1
    out[1, ..., 1] = -wz * g1
    out[1, ..., 2] = -rx * b1 + gz * g1
    if order == 3:
        b2, g2, b1sq, g1sq = beta[2][:, None], gamma[2][:, None], b1**2, g1**2
        # R_γγ·v = (-wz sb, -wy, -wz cb); sums in the order of the formula above
        out[2, ..., 0] = -rx * b1sq + 2.0 * gz * b1 * g1 - wz * sb * g1sq + rz * b2 + gx * g2
        out[2, ..., 1] = -wy * g1sq - wz * g2
        out[2, ..., 2] = -rz * b1sq - 2.0 * gx * b1 * g1 - wz * cb * g1sq - rx * b2 + gz * g2
    return out
