"""Biglide translational module: two PPa legs with rails in a plane z = const of the module frame.

The platform point P moves in the plane z = ``plane_z``; its forward kinematics is the intersection of
two circles (each leg's sphere |P - C_k| = L_k cut by that plane), a closed form with two roots
(the two assembly modes, mirror images about the line C1 C2).
"""

from __future__ import annotations

import numpy as np

AXES = ("X", "Y")
LEGS = 2


def candidates(centers: np.ndarray, lengths: np.ndarray, plane_z: float) -> tuple[np.ndarray, np.ndarray]:
    """Both roots P (N, 2, 3) of |P - C_k| = L_k, P_z = plane_z, and the discriminant h² (N,) in mm².

    ``centers`` (N, 2, 3) are C_k = o_k + rho_k e_k - d_k. A negative discriminant means the joint
    values cannot be assembled.
    """
    c1, c2 = centers[:, 0, :2], centers[:, 1, :2]
    r2 = lengths**2 - (plane_z - centers[..., 2]) ** 2  # squared circle radii in the plane, (N, 2)
    delta = c2 - c1
    d2 = np.einsum("ni,ni->n", delta, delta)
    a = (r2[:, 0] - r2[:, 1] + d2) / (2.0 * d2)
    h2 = r2[:, 0] - a * a * d2
    h = np.sqrt(np.maximum(h2, 0.0))
    mid = c1 + a[:, None] * delta
    perp = np.stack([-delta[:, 1], delta[:, 0]], axis=-1) / np.sqrt(d2)[:, None]
    roots = np.stack([mid + h[:, None] * perp, mid - h[:, None] * perp], axis=1)
    z = np.full(roots.shape[:2] + (1,), plane_z)
    return np.concatenate([roots, z], axis=-1), h2
