"""Performance indices and the checks built on them: velocity amplification factors psi, condition
number kappa, serial and parallel singularity margins, stroke and conditioning violations.

psi are the singular values of J (translation rows mm/mm; angle rows rad/mm multiplied by the lever arm
h, so dimensionless), largest first. The serial margin is min_k |(b_k - a_k)·e_k| / L_k (1 = link along
its rail, 0 = perpendicular: serial singularity); the parallel margin is |det A| with every leg row
divided by L_k (PPa) or L_k·h (PUU) (1 = orthogonal legs, 0 = parallel singularity).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modpkm_cnc.errors import ConditioningError, KinematicsError, StrokeError

from . import kernels, model
from .legs import det, dot


@dataclass(frozen=True, eq=False)
class Conditioning:
    """Indices per pose: ``psi`` (N, naxes) largest first, ``kappa`` (N,), ``serial_margin`` (N,) with the
    leg that sets it in ``serial_leg`` (N,) (joint index), ``parallel_margin`` (N,)."""

    psi: np.ndarray
    kappa: np.ndarray
    serial_margin: np.ndarray
    serial_leg: np.ndarray
    parallel_margin: np.ndarray


def conditioning(geom: model.Geometry, piv: model.Pivot, q: np.ndarray, at: str = "pivot") -> Conditioning:
    """Indices at P (``at="pivot"``, the mechanism's own) or at the tool tip (``at="tip"``), by LAPACK
    (the reference of :func:`pivot_conditioning`)."""
    a_mat, b_mat = model.matrices(geom, piv, q)
    a_norm = model.normalised_rows(geom, a_mat)
    parallel = np.abs(det(a_norm))
    singular = ~(parallel > 1e-13)
    a_safe = np.where(singular[:, None, None], np.eye(a_mat.shape[1]), a_mat)
    jac = model.jacobian_pivot(a_safe, b_mat)
    if at == "tip":
        jac = model.tip_transform(geom, piv) @ jac
    elif at != "pivot":
        raise ValueError(f"at must be 'pivot' or 'tip', not {at!r}")
    jac[:, geom.rotation_axes] *= geom.lever_arm
    return _indices(geom, piv, q, np.linalg.svd(jac, compute_uv=False), parallel)


def pivot_conditioning(geom: model.Geometry, piv: model.Pivot, q: np.ndarray) -> Conditioning:
    """:func:`conditioning` at P with compiled singular values (:func:`.kernels.pivot_indices`, about 3×
    faster): the dense checks of the planner. The same values to rounding."""
    a_mat, b_mat = model.matrices(geom, piv, q)
    psi, parallel, serial, _ = kernels.pivot_indices(a_mat, np.diagonal(b_mat, axis1=1, axis2=2),
                                                  geom.layout.row_scale, geom.layout.axis_scale)
    if serial.any():  # a leg exactly perpendicular to its rail: B is singular, leave it to LAPACK
        exact = conditioning(geom, model.Pivot(*(_rows(f, serial) for f in piv)), q[serial])
        psi[serial], parallel[serial] = exact.psi, exact.parallel_margin
    return _indices(geom, piv, q, psi, parallel)


def _rows(jet, rows: np.ndarray):
    return None if jet is None else type(jet)(*(None if v is None else v[rows] for v in jet))


def _indices(geom: model.Geometry, piv: model.Pivot, q: np.ndarray, psi: np.ndarray,
             parallel: np.ndarray) -> Conditioning:
    """The Conditioning of singular values ``psi`` (N, n) largest first and parallel margins (N,): a
    parallel singularity gets psi = inf and psi_min = 0."""
    singular = ~(parallel > 1e-13)
    psi[singular] = np.inf
    psi[singular, -1] = 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        kappa = psi[:, 0] / psi[:, -1]
    ba = model.leg_vectors(geom, piv, q)
    ratios = np.abs(dot(ba, geom.direction)) / geom.length
    worst = np.argmin(ratios, axis=-1)
    serial = np.take_along_axis(ratios, worst[:, None], axis=-1)[:, 0]
    return Conditioning(psi, kappa, serial, geom.leg_joint[worst], parallel)


def _mm4(value: float) -> str:
    return f"{value:.4f}" if abs(value) < 1e9 else f"{value:.4g}"  # not 300 digits for 1e300


def stroke_violation(names: tuple[str, ...], stroke: np.ndarray, q: np.ndarray) -> StrokeError | None:
    """The StrokeError of the first pose with a joint outside its stroke, or None."""
    below, above = q < stroke[:, 0], q > stroke[:, 1]
    bad = below | above
    if not bad.any():
        return None
    index, joint = (int(v[0]) for v in np.nonzero(bad))
    value = float(q[index, joint])
    lo, hi = stroke[joint]
    bound, side, by = (lo, "below its stroke min", lo - value) if below[index, joint] else (
        hi, "above its stroke max", value - hi)
    return StrokeError(
        f"pose {index}: joint {names[joint]} = {_mm4(value)} mm is {side} {bound:g} mm by {_mm4(by)} mm",
        index=index, what=f"joint {names[joint]}", value=value, bound=float(bound), unit="mm")


def conditioning_violation(cond: Conditioning, psi_bounds: tuple[float, float], kappa_max: float,
                           serial_min: float, parallel_min: float,
                           joint_names: tuple[str, ...]) -> ConditioningError | None:
    """The ConditioningError of the first pose outside the bounds (psi, kappa, margins), or None."""
    lo, hi = psi_bounds
    tests = [
        (cond.psi[:, 0] > hi, "psi max", cond.psi[:, 0], hi, "above"),
        (cond.psi[:, -1] < lo, "psi min", cond.psi[:, -1], lo, "below"),
        (~(cond.kappa <= kappa_max), "kappa", cond.kappa, kappa_max, "above"),
        (cond.serial_margin < serial_min, "serial margin", cond.serial_margin, serial_min, "below"),
        (cond.parallel_margin < parallel_min, "parallel margin", cond.parallel_margin, parallel_min, "below"),
    ]
    first: tuple[int, int] | None = None
    for k, (bad, *_rest) in enumerate(tests):
        if bad.any():
            i = int(np.argmax(bad))
            if first is None or i < first[0]:
                first = (i, k)
    if first is None:
        return None
    index, k = first
    _bad, what, values, bound, side = tests[k]
    value = float(values[index])
    if what == "serial margin":
        what = f"serial margin of leg {joint_names[int(cond.serial_leg[index])]}"
    return ConditioningError(
        f"pose {index}: {what} = {value:.4f} is {side} the bound {bound:g} by {abs(value - bound):.4f}",
        index=index, what=what, value=value, bound=float(bound))


def first_error(*errors: KinematicsError | None) -> KinematicsError | None:
    """The error with the lowest pose index (ties: the earlier argument)."""
    found = [e for e in errors if e is not None]
    return min(found, key=lambda e: e.index) if found else None


def grid(lo: np.ndarray, hi: np.ndarray, points: int) -> np.ndarray:
    """A full grid (points**n, n) over the box [lo, hi], corners included."""
    axes = [np.linspace(a, b, points) for a, b in zip(lo, hi, strict=True)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, len(lo))


@dataclass(frozen=True, eq=False)
class Field:
    """Indices over arbitrary poses for maps, NaN where out of reach: ``psi`` (N, naxes), ``kappa``,
    signed ``parallel`` (normalised det A), ``reach`` (N, K) the leg discriminants / L² (0 on the
    serial-singular curves, where a link is perpendicular to its rail) and ``in_stroke`` (N,) bool."""

    psi: np.ndarray
    kappa: np.ndarray
    parallel: np.ndarray
    reach: np.ndarray
    in_stroke: np.ndarray


def field(geom: model.Geometry, stroke: np.ndarray, poses: np.ndarray) -> Field:
    """Like :func:`conditioning` but never raises: unreachable poses give NaN (for workspace maps)."""
    piv = model.pivot(geom, poses)
    reach = model.leg_discriminant(piv.w.value, geom.direction, geom.length) / geom.length**2
    ok = (reach >= 0).all(axis=-1)
    safe = np.where(ok[:, None], poses, geom.home)
    q, piv = model.inverse(geom, safe)
    a_norm = model.normalised_rows(geom, model.matrices(geom, piv, q.value)[0])
    cond = conditioning(geom, piv, q.value)
    in_stroke = ((q.value >= stroke[:, 0]) & (q.value <= stroke[:, 1])).all(axis=-1)
    nan = np.where(ok, 1.0, np.nan)
    return Field(cond.psi * nan[:, None], cond.kappa * nan, det(a_norm) * nan, reach, in_stroke & ok)
