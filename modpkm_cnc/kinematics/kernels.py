"""Inverse kinematics with the first two path derivatives, compiled (:mod:`modpkm_cnc.jit`): the
planner's checks and the servo-rate sampler need q, dq/ds, d²q/ds² at every check point and sample.

The same formulas in the same order as :func:`~modpkm_cnc.kinematics.model.inverse` with
:func:`~modpkm_cnc.kinematics.legs.rotate` and :func:`~modpkm_cnc.kinematics.legs.solve_leg`, one pose
at a time instead of stacked arrays (bit for bit, tests/test_kinematics_kernels.py). Reach is left to
the caller: the discriminants come back with the joints.
"""

from __future__ import annotations

import math
import weakref

import numpy as np

from modpkm_cnc.jit import compiled

from .model import DEG


def _inverse_jet(x, b_col, g_col, has_z, rotation, tool_length, plane_offset, serial_joint, serial_dir,
                 attachment, origin, direction, length, sigma, leg_joint, puu, rotated,
                 nj):  # pragma: no cover (compiled)
    """q, dq/ds, d²q/ds² (3, N, nj) and the leg discriminants (N, K) of pose jets x (3, N, naxes);
    ``rotated``: the body vectors the rotation carries (tool axis z, then the PUU attachments, as
    ``Layout.rotated``)."""
    n, legs = x.shape[1], attachment.shape[0]
    q = np.zeros((3, n, nj))
    disc_out = np.empty((n, legs))
    rot = np.empty((1 + puu.size, 3, 3))
    b, g = np.zeros(3), np.zeros(3)
    p, base, w = np.empty((3, 3)), np.empty((3, 3)), np.empty((3, legs, 3))
    rho_s = np.zeros(3)
    for i in range(n):
        for o in range(3):
            b[o] = x[o, i, b_col] * DEG if b_col >= 0 else 0.0
            g[o] = x[o, i, g_col] * DEG if g_col >= 0 else 0.0
            p[o, 0], p[o, 1] = x[o, i, 0], x[o, i, 1]
            p[o, 2] = x[o, i, 2] if has_z else 0.0
        if rotation:
            # R(beta, gamma)·v and its two path derivatives per body vector (legs.rotate, vector by vector)
            cb, sb = math.cos(b[0]), math.sin(b[0])
            cg, sg = math.cos(g[0]), math.sin(g[0])
            b1, b2, g1, g2 = b[1], b[2], g[1], g[2]
            b1sq, g1sq = b1 * b1, g1 * g1
            for m in range(rotated.shape[0]):
                vx, vy, vz = rotated[m, 0], rotated[m, 1], rotated[m, 2]
                if g_col >= 0:
                    wy, wz = vy * cg - vz * sg, vy * sg + vz * cg
                else:
                    wy, wz = vy, vz
                rx = vx * cb + wz * sb
                rz = wz * cb - vx * sb
                out = rot[m]
                out[0, 0], out[0, 1], out[0, 2] = rx, wy, rz
                if g_col < 0:
                    out[1, 0], out[1, 1], out[1, 2] = rz * b1, 0.0, -rx * b1
                    out[2, 0], out[2, 1], out[2, 2] = rz * b2 - rx * b1sq, 0.0, -rz * b1sq - rx * b2
                    continue
                gx, gz = wy * sb, wy * cb
                out[1, 0] = rz * b1 + gx * g1
                out[1, 1] = -wz * g1
                out[1, 2] = -rx * b1 + gz * g1
                out[2, 0] = -rx * b1sq + 2.0 * gz * b1 * g1 - wz * sb * g1sq + rz * b2 + gx * g2
                out[2, 1] = -wy * g1sq - wz * g2
                out[2, 2] = -rz * b1sq - 2.0 * gx * b1 * g1 - wz * cb * g1sq - rx * b2 + gz * g2
            for o in range(3):
                for c in range(3):
                    p[o, c] += tool_length * rot[0, o, c]
        else:
            p[0, 2] += tool_length
        if not has_z:
            for o in range(3):
                p[o, 2] = plane_offset[o]
        for o in range(3):
            if serial_joint >= 0:
                rho_s[o] = (p[o, 2] - plane_offset[o]) / serial_dir[2]
                for c in range(3):
                    base[o, c] = p[o, c] - rho_s[o] * serial_dir[c]
            else:
                for c in range(3):
                    base[o, c] = p[o, c]
        for k in range(legs):
            for o in range(3):
                for c in range(3):
                    r = attachment[k, c] if o == 0 else 0.0
                    w[o, k, c] = base[o, c] + r
        for m in range(puu.size):
            k = puu[m]
            for o in range(3):
                for c in range(3):
                    w[o, k, c] = base[o, c] + rot[1 + m, o, c]
        for k in range(legs):
            for c in range(3):
                w[0, k, c] -= origin[k, c]
            e = direction[k]
            g0 = w[0, k, 0] * e[0] + w[0, k, 1] * e[1] + w[0, k, 2] * e[2]
            g1 = w[1, k, 0] * e[0] + w[1, k, 1] * e[1] + w[1, k, 2] * e[2]
            g2 = w[2, k, 0] * e[0] + w[2, k, 1] * e[1] + w[2, k, 2] * e[2]
            ww0 = w[0, k, 0] * w[0, k, 0] + w[0, k, 1] * w[0, k, 1] + w[0, k, 2] * w[0, k, 2]
            ww1 = w[0, k, 0] * w[1, k, 0] + w[0, k, 1] * w[1, k, 1] + w[0, k, 2] * w[1, k, 2]
            ww2 = w[0, k, 0] * w[2, k, 0] + w[0, k, 1] * w[2, k, 1] + w[0, k, 2] * w[2, k, 2]
            w11 = w[1, k, 0] * w[1, k, 0] + w[1, k, 1] * w[1, k, 1] + w[1, k, 2] * w[1, k, 2]
            disc = length[k] ** 2 - ww0 + g0 * g0
            disc_out[i, k] = disc
            root = math.sqrt(max(disc, 0.0))
            half1 = g0 * g1 - ww1
            half2 = (g1 * g1 + g0 * g2) - (w11 + ww2)
            inv_root = 1.0 / root if root != 0.0 else math.inf
            j = leg_joint[k]
            q[0, i, j] = g0 + sigma[k] * root
            q[1, i, j] = g1 + sigma[k] * half1 * inv_root
            # cubed by products, as legs.solve_leg: pow() was a third of this kernel's time
            q[2, i, j] = g2 + sigma[k] * (half2 * inv_root - half1 * half1 * (inv_root * inv_root * inv_root))
        if serial_joint >= 0:
            for o in range(3):
                q[o, i, serial_joint] = rho_s[o]
    return q, disc_out


def inverse_jet(geom, poses: np.ndarray, d1: np.ndarray, d2: np.ndarray):
    """(q, dq/ds, d²q/ds²) (N, nj) each and the leg discriminants (N, K) (mm²) of tip poses and their
    path derivatives (N, naxes) on ``geom`` (a :class:`~modpkm_cnc.kinematics.model.Geometry`)."""
    x = np.empty((3, *poses.shape))
    x[0], x[1], x[2] = poses, d1, d2
    q, disc = compiled(_inverse_jet)(x, *_geometry_args(geom))
    return q[0], q[1], q[2], disc


_ARGS: weakref.WeakKeyDictionary = weakref.WeakKeyDictionary()


def _geometry_args(geom) -> tuple:
    """The kernel's arguments after the poses, made once per geometry: building them (typed, contiguous)
    cost ~11 µs a call, as much as 100 poses of the kernel."""
    args = _ARGS.get(geom)
    if args is None:
        lay = geom.layout
        f8, i8 = np.float64, np.int64

        def arr(a, dtype=f8):
            return np.require(a, dtype, ("C", "W"))

        args = _ARGS[geom] = (
            geom.axis("B") if lay.has_beta else -1, geom.axis("A") if lay.has_gamma else -1,
            bool(lay.has_z), bool(geom.rotation), float(geom.tool_length), arr(lay.plane_offset[:, 0]),
            int(geom.serial_joint), arr(geom.serial_direction), arr(geom.attachment), arr(geom.origin),
            arr(geom.direction), arr(geom.length), arr(geom.sigma), arr(geom.leg_joint, i8),
            arr(lay.puu, i8), arr(lay.rotated), len(geom.joint_names))
    return args


def _pivot_indices(a, bd, row_scale, col_scale, psi, parallel, serial,
                   sweeps):  # pragma: no cover (compiled)
    """psi (N, n) largest first and |det A| over the row scales (N,) of A (N, n, n) and B = diag(bd)
    (N, n), from the singular values of M = J'⁻¹ = B⁻¹·A·S⁻¹ (J' = S·J, S = diag(col_scale)): no solve.
    One-sided Jacobi (Hestenes) rotates column pairs of M until all are orthogonal to rounding; ``sweeps``
    (N,) counts the passes over the pairs. ``serial`` (N,) is set where some bd is 0 (J' has a zero
    column, M does not exist): the caller computes those its own way.
    """
    n, dim = a.shape[0], a.shape[1]
    u = np.empty((dim, dim))
    sig = np.empty(dim)
    tol = dim * 2.220446049250313e-16
    for i in range(n):
        scale = 1.0
        zero = False
        for k in range(dim):
            if bd[i, k] == 0.0:
                zero = True
            scale *= abs(bd[i, k]) / row_scale[k]
        serial[i] = zero
        sweeps[i] = 0
        if zero:
            continue
        for k in range(dim):
            for c in range(dim):
                u[k, c] = a[i, k, c] / bd[i, k] / col_scale[c]
            scale *= col_scale[k]
        for _sweep in range(60):
            sweeps[i] += 1
            rotated = False
            for p in range(dim - 1):
                for r in range(p + 1, dim):
                    alpha = beta = gamma = 0.0
                    for k in range(dim):
                        alpha += u[k, p] * u[k, p]
                        beta += u[k, r] * u[k, r]
                        gamma += u[k, p] * u[k, r]
                    # orthogonal to rounding: a tighter test than n·eps can fail forever on rounding alone
                    if abs(gamma) <= tol * math.sqrt(alpha * beta):
                        continue
                    rotated = True
                    zeta = (beta - alpha) / (2.0 * gamma)
                    t = math.copysign(1.0, zeta) / (abs(zeta) + math.sqrt(1.0 + zeta * zeta))
                    cos = 1.0 / math.sqrt(1.0 + t * t)
                    sin = cos * t
                    for k in range(dim):
                        up, ur = u[k, p], u[k, r]
                        u[k, p] = cos * up - sin * ur
                        u[k, r] = sin * up + cos * ur
            if not rotated:
                break
        for c in range(dim):
            total = 0.0
            for k in range(dim):
                total += u[k, c] * u[k, c]
            sig[c] = math.sqrt(total)
        for c in range(1, dim):  # ascending: psi = 1/sigma comes out largest first
            v = sig[c]
            k = c - 1
            while k >= 0 and sig[k] > v:
                sig[k + 1] = sig[k]
                k -= 1
            sig[k + 1] = v
        det = scale
        for c in range(dim):
            det *= sig[c]
            psi[i, c] = 1.0 / sig[c] if sig[c] > 0.0 else math.inf
        parallel[i] = det


def pivot_indices(a_mat: np.ndarray, b_diag: np.ndarray, row_scale: np.ndarray,
                  col_scale: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """(psi (N, n) largest first, parallel margin |det A|/prod(row_scale) (N,), serially singular (N,)
    bool, Jacobi sweeps (N,)) of the paper's A (N, n, n) and diagonal B (N, n) at P, rotation rows of J
    scaled by ``col_scale``; rows where ``serial`` is set are left for the caller."""
    n, dim = a_mat.shape[:2]
    psi, parallel, serial = np.empty((n, dim)), np.empty(n), np.empty(n, dtype=np.bool_)
    sweeps = np.empty(n, dtype=np.int64)
    f8 = np.float64
    compiled(_pivot_indices)(np.require(a_mat, f8, "C"), np.require(b_diag, f8, "C"),
                             np.require(row_scale, f8, "C"), np.require(col_scale, f8, "C"),
                             psi, parallel, serial, sweeps)
    return psi, parallel, serial, sweeps
