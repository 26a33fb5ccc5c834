"""The kinematic model of a composed machine: inverse kinematics with exact path derivatives, the
paper's matrices A and B in general form, Jacobians at P and at the tool tip, forward kinematics.

Frames and units: poses are tool-tip positions in the machine frame M (mm) and the angles A = gamma,
B = beta (deg) in the machine's axis order (X Y Z A B); joints are in mm. The translational module lives
in its own base frame, which coincides with M unless a serial axis carries it: P_base = P - rho_s·s.
Inside this module angles are radians and matrix columns follow the axis order with P instead of the tip.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property
from typing import NamedTuple

import numpy as np

from modpkm_cnc.errors import KinematicsError, ReachError

from . import biglide, orthoglide
from .legs import Jet, det, dot, leg_discriminant, rotate, ry_apply, solve_leg
from .rotation import one_leg_candidates, two_leg_newton

DEG = np.pi / 180.0
_Y = np.array([0.0, 1.0, 0.0])
_Z = np.array([[0.0, 0.0, 1.0]])


@dataclass(frozen=True, eq=False)
class Geometry:
    """Everything the kinematics needs, as arrays; K = number of PPa + PUU legs (file order).

    ``leg_joint[k]`` is the joint index of leg k; ``serial_joint`` is -1 without a serial axis.
    ``attachment`` is d (PPa, platform-fixed) or c (PUU, tool-body-fixed), mm, relative to P.
    """

    axes: tuple[str, ...]
    joint_names: tuple[str, ...]
    translation: str
    rotation: str
    plane_z: float
    lever_arm: float
    tool_length: float
    home: np.ndarray
    leg_joint: np.ndarray
    leg_puu: np.ndarray
    origin: np.ndarray
    direction: np.ndarray
    attachment: np.ndarray
    length: np.ndarray
    sigma: np.ndarray
    serial_joint: int
    serial_direction: np.ndarray

    def axis(self, letter: str) -> int | None:
        return self.axes.index(letter) if letter in self.axes else None

    @cached_property
    def translation_axes(self) -> list[int]:
        return [i for i, a in enumerate(self.axes) if a in "XYZ"]

    @cached_property
    def rotation_axes(self) -> list[int]:
        return [i for i, a in enumerate(self.axes) if a in "AB"]

    @cached_property
    def home_pivot(self) -> Pivot:
        """The home pose resolved (one pose): start and branch reference of the forward kinematics."""
        return pivot(self, self.home[None])

    @cached_property
    def home_links(self) -> np.ndarray:
        """b_k - a_k (K, 3) mm at the home pose: the reference for the assembly-mode signs."""
        return _home_leg_vectors(self, self.home_pivot)

    @cached_property
    def layout(self) -> Layout:
        """Index arrays and constants derived once per geometry (a small batch would rebuild them)."""
        puu = np.flatnonzero(self.leg_puu)
        scale = np.ones(len(self.joint_names))
        scale[self.leg_joint] = self.length * np.where(self.leg_puu, self.lever_arm, 1.0)
        angles = [self.axes.index(a) for a in "BA" if a in self.axes]
        return Layout(has_z="Z" in self.axes, has_beta="B" in self.axes, has_gamma="A" in self.axes,
                      angle_columns=angles, rotated=np.vstack([_Z, self.attachment[puu]]), puu=puu,
                      ppa=np.flatnonzero(~self.leg_puu), row_scale=scale,
                      axis_scale=np.where([a in "AB" for a in self.axes], self.lever_arm, 1.0),
                      plane_offset=np.array([[self.plane_z], [0.0], [0.0]]))


class Layout(NamedTuple):
    """Per-geometry constants of :func:`pivot` and :func:`forward`: which pose columns exist, the body
    vectors to rotate (tool axis z, then the PUU attachments c_k), the PUU and PPa leg indices, the row
    scale of :func:`normalised_rows`, the axis scale that makes J's angle rows dimensionless (h on A and
    B, 1 on X Y Z) and the plane offset per order (value, d/ds, d²/ds²), (3, 1) mm."""

    has_z: bool
    has_beta: bool
    has_gamma: bool
    angle_columns: list[int]
    rotated: np.ndarray
    puu: np.ndarray
    ppa: np.ndarray
    row_scale: np.ndarray
    axis_scale: np.ndarray
    plane_offset: np.ndarray


class Pivot(NamedTuple):
    """Poses resolved into the mechanism: P and P_base (N, 3), body vectors r = b - P_base (N, K, 3),
    w = b - o (N, K, 3), tool axis u (N, 3), angles (rad) and the serial joint, all as path jets."""

    p: Jet
    base: Jet
    r: Jet
    w: Jet
    u: Jet
    beta: Jet
    gamma: Jet
    rho_s: Jet | None


def pivot(geom: Geometry, poses: np.ndarray, d1: np.ndarray | None = None,
          d2: np.ndarray | None = None) -> Pivot:
    """Resolve tip poses (N, naxes) and optional path derivatives into the points of every leg."""
    return _pivot(geom, poses, d1, d2)[0]


def _pivot(geom: Geometry, poses: np.ndarray, d1: np.ndarray | None,
           d2: np.ndarray | None) -> tuple[Pivot, np.ndarray]:
    """:func:`pivot` and w stacked (O, N, K, 3) for :func:`legs.solve_leg`.

    The orders are stacked on a leading axis (value, d/ds, d²/ds²) so that every linear step is one
    array operation whatever the order; only the rotation is expanded by hand (see ``legs.rotate``).
    """
    x = _stack(poses, d1, d2)
    order, n = x.shape[:2]
    lay = geom.layout
    angles = x[..., lay.angle_columns] * DEG if lay.angle_columns else np.zeros((order, n, 0))
    beta = angles[..., 0] if lay.has_beta else np.zeros((order, n))
    gamma = angles[..., -1] if lay.has_gamma else np.zeros((order, n))
    p = np.empty((order, n, 3))
    p[..., :2] = x[..., :2]
    p[..., 2] = x[..., 2] if lay.has_z else 0.0
    if geom.rotation:
        rot = rotate(beta, gamma if lay.has_gamma else None, lay.rotated)
        u = rot[:, :, 0]
        p += geom.tool_length * u
    else:
        u = np.zeros((order, n, 3))
        u[0, :, 2] = 1.0
        p[0, :, 2] += geom.tool_length
    if not lay.has_z:  # planar module without a serial axis: P stays in its plane
        p[..., 2] = lay.plane_offset[:order]
    rho_s = None
    base = p
    if geom.serial_joint >= 0:
        s = geom.serial_direction
        rho_s = (p[..., 2] - lay.plane_offset[:order]) / s[2]
        base = p - rho_s[..., None] * s
    r = np.zeros((order, n, len(geom.leg_joint), 3))
    r[0] = geom.attachment
    if lay.puu.size:
        r[:, :, lay.puu] = rot[:, :, 1:]
    w = base[:, :, None, :] + r
    w[0] -= geom.origin
    jets = (_jet(a) for a in (p, base, r, w, u, beta, gamma))
    return Pivot(*jets, None if rho_s is None else _jet(rho_s)), w


def _jet(stacked: np.ndarray) -> Jet:
    """The Jet of views into an (O, ...) stack (indexing is cheaper than unpacking an array)."""
    order = len(stacked)
    return Jet(stacked[0], stacked[1] if order > 1 else None, stacked[2] if order > 2 else None)


def _stack(poses: np.ndarray, d1: np.ndarray | None, d2: np.ndarray | None) -> np.ndarray:
    """(O, N, naxes): the poses and the derivatives given (d2 only with d1), broadcast to the poses."""
    if d1 is None:
        return poses[None]
    x = np.empty((2 if d2 is None else 3, *poses.shape))
    x[0], x[1] = poses, d1
    if d2 is not None:
        x[2] = d2
    return x


def _mm(value: float) -> str:
    return f"{value:.3f}" if abs(value) < 1e9 else f"{value:.4g}"


def reach_check(geom: Geometry, piv: Pivot, disc: np.ndarray | None = None) -> None:
    """Raise :class:`ReachError` for the first pose where some leg's equation has no real root
    (``disc``: the leg discriminants when already known)."""
    if disc is None:
        disc = leg_discriminant(piv.w.value, geom.direction, geom.length)
    bad = ~(disc >= 0.0)  # NaN poses are out of reach too
    if not np.count_nonzero(bad):
        return
    index, leg = (int(v[0]) for v in np.nonzero(bad))
    w = piv.w.value[index, leg]
    off = float(np.sqrt(max(w @ w - (w @ geom.direction[leg]) ** 2, 0.0)))
    name = geom.joint_names[geom.leg_joint[leg]]
    length = float(geom.length[leg])
    where = (f"the attachment point is {_mm(off)} mm from the rail, {_mm(off - length)} mm beyond the "
             f"link length {length:g} mm" if np.isfinite(off) else
             f"the pose is too far out to compute (coordinates {np.max(np.abs(piv.p.value[index])):.4g})")
    raise ReachError(
        f"pose {index}: out of reach of leg {name}: {where}",
        index=index, what=f"leg {name}", value=off, bound=length, unit="mm")


def inverse(geom: Geometry, poses: np.ndarray, d1: np.ndarray | None = None,
            d2: np.ndarray | None = None) -> tuple[Jet, Pivot]:
    """Joint values (N, nj) mm and their path derivatives; always checks reach."""
    piv, w = _pivot(geom, poses, d1, d2)
    rho, disc = solve_leg(w, geom.direction, geom.length, geom.sigma)
    reach_check(geom, piv, disc)
    n, nj = len(poses), len(geom.joint_names)
    out = []
    for k, x in enumerate(rho):
        if x is None:
            out.append(None)
            continue
        q = np.empty((n, nj))
        q[:, geom.leg_joint] = x
        if piv.rho_s is not None:
            q[:, geom.serial_joint] = piv.rho_s[k]
        out.append(q)
    return Jet(*out), piv


def leg_vectors(geom: Geometry, piv: Pivot, q: np.ndarray) -> np.ndarray:
    """b_k - a_k (N, K, 3) mm."""
    rho = q[:, geom.leg_joint]
    return piv.w.value - rho[..., None] * geom.direction


def _omega_cross(geom: Geometry, beta: np.ndarray, v: np.ndarray) -> list[tuple[int, tuple]]:
    """(column, components of omega × v) per angle axis of the machine, with the unit angular
    velocities per unit rate B -> y and A -> R_y(beta)·x = (cos beta, 0, -sin beta) (exact, not the
    paper's i); ``v`` (N, ..., 3), ``beta`` (N,) broadcast on v[..., 0]. Closed form (np.cross is slow
    on small batches); a zero component is the float 0.0."""
    out = []
    col = geom.axis("B")
    if col is not None:
        out.append((col, (v[..., 2], 0.0, -v[..., 0])))
    col = geom.axis("A")
    if col is not None:
        cb, sb = np.cos(beta), np.sin(beta)
        if v.ndim == 3:
            cb, sb = cb[:, None], sb[:, None]
        out.append((col, (sb * v[..., 1], -sb * v[..., 0] - cb * v[..., 2], cb * v[..., 1])))
    return out


def matrices(geom: Geometry, piv: Pivot, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The paper's A (N, nj, naxes) and B (N, nj, nj): A·xdot_P = B·rhodot.

    Rows follow the joints, columns the axes with P for the tip and rad/s for angle rates (mm² and
    mm²/rad). A serial axis along s makes its own row n·Pdot = (n·s)·rhodot_s (n = z) and removes its
    share from the other legs through Pi = I - s nᵀ/(n·s).
    """
    n, nj, na = len(q), len(geom.joint_names), len(geom.axes)
    lay = geom.layout
    ba = leg_vectors(geom, piv, q)
    a_mat = np.zeros((n, nj, na))
    b_mat = np.zeros((n, nj, nj))
    ba_t = ba
    if geom.serial_joint >= 0:
        s = geom.serial_direction
        ba_t = ba.copy()
        ba_t[..., 2] -= dot(ba, s) / s[2]
        a_mat[:, geom.serial_joint, geom.axis("Z")] = 1.0
        b_mat[:, geom.serial_joint, geom.serial_joint] = s[2]
    rows = geom.leg_joint
    ncols = len(geom.translation_axes)  # X Y (Z) come first in the axis order
    a_mat[:, rows, :ncols] = ba_t[..., :ncols]
    if lay.puu.size:
        arm = ba[:, lay.puu]
        for col, (cx, cy, cz) in _omega_cross(geom, piv.beta.value, piv.r.value[:, lay.puu]):
            a_mat[:, rows[lay.puu], col] = arm[..., 0] * cx + arm[..., 1] * cy + arm[..., 2] * cz
    b_mat[:, rows, rows] = dot(ba, geom.direction)
    return a_mat, b_mat


def jacobian_pivot(a_mat: np.ndarray, b_mat: np.ndarray) -> np.ndarray:
    """J = A⁻¹B at P (N, naxes, nj): mm/mm for translation rows, rad/mm for angle rows."""
    return np.linalg.solve(a_mat, b_mat)


def tip_transform(geom: Geometry, piv: Pivot) -> np.ndarray:
    """T (N, naxes, naxes) with xdot_tip = T·xdot_P: tdot = Pdot + omega × (t - P) = Pdot - l·omega × u."""
    n, na = len(piv.u.value), len(geom.axes)
    t_mat = np.zeros((n, na, na))
    t_mat.reshape(n, na * na)[:, :: na + 1] = 1.0
    ncols = len(geom.translation_axes)
    for col, parts in _omega_cross(geom, piv.beta.value, piv.u.value):
        for row in range(ncols):
            t_mat[:, row, col] = -geom.tool_length * parts[row]
    return t_mat


def normalised_rows(geom: Geometry, a_mat: np.ndarray) -> np.ndarray:
    """A with each leg row divided by L_k (PPa) or L_k·h (PUU): dimensionless parallel margin."""
    return a_mat / geom.layout.row_scale[None, :, None]


# ---------------------------------------------------------------------------------------------------
# Forward kinematics


def _mode_ok(geom: Geometry, legs: np.ndarray, links: np.ndarray) -> np.ndarray:
    """Working mode of candidates with link vectors b_k - a_k (..., K, 3): sigma_k·e_k·(a_k - b_k) >= 0
    (to rounding) for all legs -> (...)."""
    e, sig, length = geom.direction[legs], geom.sigma[legs], geom.length[legs]
    return (sig * dot(links, e) <= 1e-9 * length).all(axis=-1)


def _pick(ok: np.ndarray, score: np.ndarray) -> np.ndarray:
    """Index (N,) of the best of two candidates: valid working mode first, then lowest score."""
    return np.argmin(np.where(ok, 0.0, 1e30) + score, axis=-1)


def forward(geom: Geometry, q: np.ndarray, seed: np.ndarray | None = None) -> np.ndarray:
    """Tip poses (N, naxes) from joints (N, nj). ``seed`` (N, naxes) picks the branch / starts Newton."""
    n = len(q)
    lay = geom.layout
    rho = q[:, geom.leg_joint]
    sliders = geom.origin + rho[..., None] * geom.direction  # a_k (N, K, 3)
    trans, puu = lay.ppa, lay.puu
    home_piv = geom.home_pivot
    seed_piv = pivot(geom, seed) if seed is not None else None

    centers = sliders[:, trans] - geom.attachment[trans]
    if geom.translation == "biglide":
        cand, disc = biglide.candidates(centers, geom.length[trans], geom.plane_z)
    else:
        cand, disc = orthoglide.candidates(centers, geom.length[trans])
    _unassemblable(geom, disc, trans, "translation")
    links = cand[:, :, None, :] - centers[:, None]  # b - a = (P + d) - a for both roots, (N, 2, K, 3)
    ok = _mode_ok(geom, trans, links)
    if seed_piv is not None:
        score = np.linalg.norm(cand - seed_piv.base.value[:, None], axis=-1)
    else:
        dims = 2 if geom.translation == "biglide" else 3
        home_det = det(geom.home_links[trans][:, :dims])
        dets = det(links[..., :dims])
        score = (np.sign(dets) != np.sign(home_det)).astype(float)
    rows = np.arange(n)
    base = cand[rows, _pick(ok, score)]

    beta, gamma = np.zeros(n), np.zeros(n)
    if geom.rotation == "revolute":
        beta = _revolute(geom, base, sliders, puu, seed_piv)
    elif geom.rotation == "universal":
        if seed_piv is not None:
            start = np.stack([seed_piv.beta.value, seed_piv.gamma.value], axis=-1)
        else:
            start = np.tile([home_piv.beta.value[0], home_piv.gamma.value[0]], (n, 1))
        v = base[:, None, :] - sliders[:, puu]
        beta, gamma = two_leg_newton(v, geom.attachment[puu], geom.length[puu], start).T
        rc = rotate(beta[None], gamma[None], geom.attachment[puu])[0]
        bad = ~_mode_ok(geom, puu, base[:, None, :] + rc - sliders[:, puu])
        if np.count_nonzero(bad):
            index = int(np.flatnonzero(bad)[0])
            raise KinematicsError(
                f"pose {index}: orientation forward kinematics converged to another working mode "
                "(give a seed closer to the pose)", index=index, what="rotation legs")

    p = base.copy()
    if geom.serial_joint >= 0:
        p += q[:, geom.serial_joint, None] * geom.serial_direction
    u = rotate(beta[None], gamma[None], _Z)[0, :, 0] if geom.rotation else _Z[0]
    tip = p - geom.tool_length * u
    out = np.empty((n, len(geom.axes)))
    out[:, : len(geom.translation_axes)] = tip[:, : len(geom.translation_axes)]
    for i in geom.rotation_axes:
        out[:, i] = (gamma if geom.axes[i] == "A" else beta) / DEG
    return out


def _home_leg_vectors(geom: Geometry, home_piv: Pivot) -> np.ndarray:
    """b_k - a_k (K, 3) at the home pose: the reference for the assembly-mode signs."""
    rho = solve_leg(home_piv.w.value[None], geom.direction, geom.length, geom.sigma)[0].value
    return (home_piv.w.value - rho[..., None] * geom.direction)[0]


def _y_arm(r: np.ndarray, links: np.ndarray) -> np.ndarray:
    """(y × r)·links over the last axis: the moment arm of a link about the beta axis."""
    return r[..., 2] * links[..., 0] - r[..., 0] * links[..., 2]


def _unassemblable(geom: Geometry, disc: np.ndarray, legs: np.ndarray, what: str) -> None:
    bad = ~(disc >= 0.0)
    if bad.any():
        index = int(np.flatnonzero(bad)[0])
        names = ", ".join(geom.joint_names[geom.leg_joint[k]] for k in legs)
        raise ReachError(
            f"pose {index}: joint values {names} cannot be assembled ({what} legs do not meet; "
            f"discriminant {float(disc[index]):.4g})", index=index, what=names, value=float(disc[index]),
            bound=0.0)


def _revolute(geom: Geometry, base: np.ndarray, sliders: np.ndarray, puu: np.ndarray,
              seed_piv: Pivot | None) -> np.ndarray:
    """beta (N,) from the single PUU leg, closed form; the root of the home (or seed) branch."""
    k = int(puu[0])
    c = geom.attachment[k]
    v = base - sliders[:, k]
    cand, margin = one_leg_candidates(v, c, float(geom.length[k]))
    _unassemblable(geom, margin, puu, "rotation")
    r = ry_apply(c, np.cos(cand), np.sin(cand))  # R_y(beta)·c for both roots, (N, 2, 3)
    links = v[:, None, :] + r  # b - a for both roots
    ok = _mode_ok(geom, puu, links[:, :, None, :])
    if seed_piv is not None:
        score = np.abs((cand - seed_piv.beta.value[:, None] + np.pi) % (2 * np.pi) - np.pi)
    else:
        home_arm = _y_arm(geom.home_pivot.r.value[0, k], geom.home_links[k])
        arms = _y_arm(r, links)
        score = (np.sign(arms) != np.sign(home_arm)).astype(float)
    return cand[np.arange(len(cand)), _pick(ok, score)]
