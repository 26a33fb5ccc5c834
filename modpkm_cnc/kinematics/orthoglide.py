"""Orthoglide translational module: three PPa legs, P moves in 3-D (Chablat & Wenger's isotropic design).

Forward kinematics is the intersection of three spheres |P - C_k| = L_k (trilateration), a closed form
with two roots mirrored about the plane through the three centres.
"""

from __future__ import annotations

import numpy as np

AXES = ("X", "Y", "Z")
LEGS = 3


def _unit(v: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    n = np.sqrt(np.einsum("ni,ni->n", v, v))
    return v / n[:, None], n


def candidates(centers: np.ndarray, lengths: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Both roots P (N, 2, 3) of |P - C_k| = L_k for k = 1..3 and the discriminant (N,) in mm².

    ``centers`` (N, 3, 3) are C_k = o_k + rho_k e_k - d_k; a negative discriminant means the joint
    values cannot be assembled.
    """
    c1, c2, c3 = centers[:, 0], centers[:, 1], centers[:, 2]
    r1, r2, r3 = lengths**2
    ex, d = _unit(c2 - c1)
    i = np.einsum("ni,ni->n", ex, c3 - c1)
    ey, j = _unit(c3 - c1 - i[:, None] * ex)
    ez = np.cross(ex, ey)
    x = (r1 - r2 + d * d) / (2.0 * d)
    y = (r1 - r3 + i * i + j * j) / (2.0 * j) - i * x / j
    z2 = r1 - x * x - y * y
    z = np.sqrt(np.maximum(z2, 0.0))
    base = c1 + x[:, None] * ex + y[:, None] * ey
    return np.stack([base + z[:, None] * ez, base - z[:, None] * ez], axis=1), z2
