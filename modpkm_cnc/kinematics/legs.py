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
    """Dot product over the last axis."""
    return np.einsum("...i,...i->...", a, b)


def leg_discriminant(w: np.ndarray, e: np.ndarray, length: np.ndarray) -> np.ndarray:
    """L² - |w|² + (e·w)² (mm²): negative when the attachment point is out of the leg's reach."""
    g = dot(w, e)
    return length**2 - dot(w, w) + g * g


def solve_leg(w: Jet, e: np.ndarray, length: np.ndarray, sigma: np.ndarray) -> Jet:
    """Joint value rho (and its path derivatives) of legs with ``w = b - o``: (N, K, 3) -> (N, K).

    The caller has checked reach; the discriminant is clipped at 0 so that a grazing pose gives the
    serial-singular value instead of NaN.
    """
    g = dot(w.value, e)
    disc = np.maximum(length**2 - dot(w.value, w.value) + g * g, 0.0)
    root = np.sqrt(disc)
    rho = g + sigma * root
    if w.d1 is None:
        return Jet(rho)
    g1 = dot(w.d1, e)
    disc1 = -2.0 * dot(w.value, w.d1) + 2.0 * g * g1
    with np.errstate(divide="ignore", invalid="ignore"):
        inv_root = 1.0 / root
        rho1 = g1 + sigma * 0.5 * disc1 * inv_root
        if w.d2 is None:
            return Jet(rho, rho1)
        g2 = dot(w.d2, e)
        disc2 = -2.0 * (dot(w.d1, w.d1) + dot(w.value, w.d2)) + 2.0 * (g1 * g1 + g * g2)
        rho2 = g2 + sigma * (0.5 * disc2 * inv_root - 0.25 * disc1 * disc1 * inv_root**3)
    return Jet(rho, rho1, rho2)


def _ry(beta: np.ndarray, order: int) -> np.ndarray:
    """R_y(beta) (order 0) or its first/second derivative in beta, (N, 3, 3)."""
    c, s = np.cos(beta), np.sin(beta)
    z, one = np.zeros_like(beta), np.ones_like(beta)
    if order == 0:
        rows = [[c, z, s], [z, one, z], [-s, z, c]]
    elif order == 1:
        rows = [[-s, z, c], [z, z, z], [-c, z, -s]]
    else:
        rows = [[-c, z, -s], [z, z, z], [s, z, -c]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def _rx(gamma: np.ndarray, order: int) -> np.ndarray:
    """R_x(gamma) (order 0) or its first/second derivative in gamma, (N, 3, 3)."""
    c, s = np.cos(gamma), np.sin(gamma)
    z, one = np.zeros_like(gamma), np.ones_like(gamma)
    if order == 0:
        rows = [[one, z, z], [z, c, -s], [z, s, c]]
    elif order == 1:
        rows = [[z, z, z], [z, -s, -c], [z, c, -s]]
    else:
        rows = [[z, z, z], [z, -c, s], [z, -s, -c]]
    return np.stack([np.stack(r, axis=-1) for r in rows], axis=-2)


def rotation(beta: np.ndarray) -> np.ndarray:
    """R_y(beta), (N, 3, 3); beta in rad."""
    return _ry(beta, 0)


def tool_rotation(beta: np.ndarray, gamma: np.ndarray) -> np.ndarray:
    """R = R_y(beta)·R_x(gamma), (N, 3, 3); angles in rad."""
    return _ry(beta, 0) @ _rx(gamma, 0)


def rotate(beta: Jet, gamma: Jet, vectors: np.ndarray) -> Jet:
    """R(beta, gamma)·v for fixed body vectors v (K, 3): (N, K, 3) with path derivatives.

    ``beta``/``gamma`` hold rad, rad/s-of-path, rad/s²-of-path; second derivatives use the exact
    products R_ββ β'² + 2 R_βγ β'γ' + R_γγ γ'² + R_β β'' + R_γ γ''.
    """
    b, g = beta.value, gamma.value
    ry0, rx0 = _ry(b, 0), _rx(g, 0)
    val = np.einsum("nij,kj->nki", ry0 @ rx0, vectors)
    if beta.d1 is None:
        return Jet(val)
    ry1, rx1 = _ry(b, 1), _rx(g, 1)
    r_b = np.einsum("nij,kj->nki", ry1 @ rx0, vectors)
    r_g = np.einsum("nij,kj->nki", ry0 @ rx1, vectors)
    b1, g1 = beta.d1[:, None, None], gamma.d1[:, None, None]
    d1 = r_b * b1 + r_g * g1
    if beta.d2 is None:
        return Jet(val, d1)
    r_bb = np.einsum("nij,kj->nki", _ry(b, 2) @ rx0, vectors)
    r_bg = np.einsum("nij,kj->nki", ry1 @ rx1, vectors)
    r_gg = np.einsum("nij,kj->nki", ry0 @ _rx(g, 2), vectors)
    b2, g2 = beta.d2[:, None, None], gamma.d2[:, None, None]
    d2 = r_bb * b1**2 + 2.0 * r_bg * b1 * g1 + r_gg * g1**2 + r_b * b2 + r_g * g2
    return Jet(val, d1, d2)
