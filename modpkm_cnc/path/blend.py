"""Corner classification and blend sizing, batched over all junctions of a run.

A blend replaces the last ``d`` of the incoming piece and the first ``d`` of the outgoing one (the same
``d`` in tip millimetres on both sides) by a quintic over T = 2d that matches pose, first and second
derivatives of both neighbours: position, tangent and curvature continuous in all axes.

Two deviations are bounded, both as a fraction of their tolerance:

* position: the distance (mm) of the blend's tool tip from the programmed tip path, at most P (G64 P, or
  the default path tolerance), as LinuxCNC defines G64 P;
* orientation: the rotary axes (deg) of the blend against the programmed orientation at the same path
  parameter, i.e. the rotary values the program interpolates linearly with the tip's progress; at most
  the orientation tolerance. The blend spans exactly the 2d of path parameter it replaces, so "the same
  parameter" is well defined.

* Line-line corners: the blend is ``V + d (alpha w1 + beta w2)`` (``quintic_unit_shape``), so both
  deviations are exactly ``d`` times those of the d = 1 shape (closest points on the straight
  neighbours in closed form); d = margin / that.
* Corners with an arc or helix: start from the tangent-line size, then verify densely against the true
  neighbours (tip distance to their chords plus the chord sagitta, an upper bound of the distance to the
  curve; orientation at the same parameter, exact) and shrink until the check passes.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from modpkm_cnc.path.pieces import CircLin, circlin_eval, quintic_coeffs, quintic_eval, quintic_unit_shape

SMOOTH, BLEND, STOP = 0, 1, 2
REASONS = ("", "", "corner", "reversal")  # index = reason code of a STOP junction (2 corner, 3 reversal)

_MARGIN = 0.97          # of the tolerance, for the sampling of the blend between its samples
_MIN_TIP_SPEED = 0.1    # |d tip/ds| a blend may dip to (1 on the neighbours); lower is a near-reversal
_REVERSAL_COS = np.cos(np.radians(170.0))
_D_MIN = 1e-6           # mm; a smaller blend is no blend, the corner becomes a stop
_SMOOTH_EPS = 1e-10     # per mm (and per mm² for second derivatives): junction already C2
_K = np.linspace(0.0, 1.0, 65)
_ALPHA, _BETA, _DALPHA, _DBETA = quintic_unit_shape(_K)
_KV, _MV = 33, 17       # blend samples, neighbour samples per side in the dense verification
_CHUNK = 512   # corners per batch: bounds the temporary arrays (a few MB)


@dataclass(frozen=True)
class Junctions:
    """Per junction j (between base pieces j and j + 1): ``kind`` SMOOTH/BLEND/STOP, ``reason`` (an index
    into ``REASONS`` for stops), ``d`` (mm trimmed on both sides for blends, else 0)."""

    kind: np.ndarray
    reason: np.ndarray
    d: np.ndarray


def classify(base: CircLin, L: np.ndarray, rot_only: np.ndarray, exact_path: np.ndarray, ptol: np.ndarray,
             otol: float, tip: np.ndarray, rot: np.ndarray, max_fraction: float) -> Junctions:
    """Decide every junction of a run of m base pieces and size the blends.

    ``L`` (m,) parameter lengths; ``rot_only`` (m,) pieces whose parameter is the rotary angle;
    ``exact_path`` (m,) G61.1 on the incoming piece; ``ptol`` (m,) position tolerance of each piece (mm,
    0 = keep the path exactly); ``tip``/``rot`` column indices of tip and rotary axes.
    """
    m = L.shape[0]
    nj = m - 1
    kind = np.full(nj, SMOOTH, dtype=np.int8)
    reason = np.zeros(nj, dtype=np.int8)
    d = np.zeros(nj)
    if nj <= 0:
        return Junctions(kind, reason, d)
    inc, out = base.slice(0, nj), base.slice(1, m)  # views: the incoming and outgoing piece of each junction
    w1 = circlin_eval(inc, L[:-1], 1)
    w2 = circlin_eval(out, np.zeros(nj), 1)
    k1 = circlin_eval(inc, L[:-1], 2)
    k2 = circlin_eval(out, np.zeros(nj), 2)
    tangent_jump = np.abs(w1 - w2).max(axis=1) > _SMOOTH_EPS
    smooth = ~tangent_jump & (np.abs(k1 - k2).max(axis=1) <= _SMOOTH_EPS)

    # Rotary-only pieces: continue only into a collinear rotary-only piece, stop otherwise.
    ro = rot_only[:-1] | rot_only[1:]
    both_ro = rot_only[:-1] & rot_only[1:]
    stop = ro & ~(both_ro & ~tangent_jump)
    P = np.minimum(ptol[:-1], ptol[1:])
    exact = exact_path[:-1] | (P <= 0)
    stop |= ~ro & exact & tangent_jump
    t1, t2 = w1[:, tip], w2[:, tip]
    cos_turn = np.einsum("ij,ij->i", t1, t2) / np.maximum(
        np.linalg.norm(t1, axis=1) * np.linalg.norm(t2, axis=1), 1e-300)
    rev = ~ro & ~exact & (cos_turn < _REVERSAL_COS)
    kind[stop | rev] = STOP
    reason[stop] = 2
    reason[rev] = 3
    cand = np.flatnonzero(~stop & ~rev & ~ro & ~exact & ~smooth)
    if cand.size == 0:
        return Junctions(kind, reason, d)

    tscale = 1.0 / P[cand]
    rscale = 1.0 / max(otol, 1e-12)
    dmax = max_fraction * np.minimum(L[cand], L[cand + 1])
    dc = np.empty(cand.size)
    okc = np.empty(cand.size, dtype=bool)
    for lo in range(0, cand.size, _CHUNK):
        sl = slice(lo, lo + _CHUNK)
        dc[sl], okc[sl] = _line_line_size(w1[cand[sl]], w2[cand[sl]], tscale[sl], rscale, tip, rot)
    dc = np.minimum(dc, dmax)
    curved = (base.R[cand] > 0) | (base.R[cand + 1] > 0)
    if curved.any():
        ci = np.flatnonzero(curved)
        for lo in range(0, ci.size, _CHUNK // 8):
            sel = ci[lo:lo + _CHUNK // 8]
            dc[sel], okc[sel] = _verify_shrink(base, L, cand[sel], dc[sel], tscale[sel], rscale, tip,
                                                rot)
    okc &= dc >= _D_MIN
    kind[cand[okc]] = BLEND
    d[cand[okc]] = dc[okc]
    kind[cand[~okc]] = STOP
    reason[cand[~okc]] = 2
    return Junctions(kind, reason, d)


def _line_line_size(w1: np.ndarray, w2: np.ndarray, tscale: np.ndarray, rscale: float, tip: np.ndarray,
                    rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Largest d within tolerance for straight neighbours with directions w1, w2 (c, n) (tip deviation
    scaled by ``tscale`` (c,) = 1/P, orientation by ``rscale`` = 1/tolerance), and whether the blend keeps
    a usable tip speed."""
    w1t, w2t = w1[:, tip], w2[:, tip]
    xt = _ALPHA[None, :, None] * w1t[:, None, :] + _BETA[None, :, None] * w2t[:, None, :]  # (c, K, 3), d = 1
    delta = np.minimum(_seg_dist(xt, -w1t), _seg_dist(xt, w2t)).max(axis=1) * tscale
    if rot.size:
        turning = np.flatnonzero(np.abs(w1[:, rot] - w2[:, rot]).max(axis=1) > 0)
        if turning.size:
            r1, r2 = w1[turning][:, rot], w2[turning][:, rot]
            xr = _ALPHA[None, :, None] * r1[:, None, :] + _BETA[None, :, None] * r2[:, None, :]
            prog = (2 * _K - 1)[None, :, None] * np.where((_K < 0.5)[None, :, None], r1[:, None, :],
                                                            r2[:, None, :])
            drot = np.sqrt(np.einsum("ckn,ckn->ck", xr - prog, xr - prog)).max(axis=1) * rscale
            delta[turning] = np.maximum(delta[turning], drot)
    d = _MARGIN / np.maximum(delta, 1e-300)
    vt = 0.5 * (_DALPHA[None, :, None] * w1t[:, None, :] + _DBETA[None, :, None] * w2t[:, None, :])
    ok = np.linalg.norm(vt, axis=2).min(axis=1) >= _MIN_TIP_SPEED
    return d, ok


def _seg_dist(x: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Distance of points x (c, K, n) to the segments {sigma g, sigma in [0, 2]} (g (c, n))."""
    gg = np.maximum(np.einsum("cn,cn->c", g, g), 1e-300)
    sig = np.clip(np.einsum("ckn,cn->ck", x, g) / gg[:, None], 0.0, 2.0)
    r = x - sig[:, :, None] * g[:, None, :]
    return np.sqrt(np.einsum("ckn,ckn->ck", r, r))


def blend_coefficients(base: CircLin, L: np.ndarray, j: np.ndarray, d: np.ndarray) -> np.ndarray:
    """Quintic coefficients (b, 6, n) of the blends at junctions j (b,) with trims d (b,)."""
    inc, out = base.take(j), base.take(j + 1)
    ue, us = L[j] - d, d
    return quintic_coeffs(circlin_eval(inc, ue, 0), circlin_eval(inc, ue, 1), circlin_eval(inc, ue, 2),
                          circlin_eval(out, us, 0), circlin_eval(out, us, 1), circlin_eval(out, us, 2), 2 * d)


def deviation(base: CircLin, L: np.ndarray, j: np.ndarray, d: np.ndarray, tscale: np.ndarray,
              rscale: float, tip: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Upper bound of the deviation (fraction of tolerance, see the module doc) of the blends at
    junctions j from the true neighbours, and the smallest tip speed |d tip/ds| along each blend."""
    b = j.size
    coef = blend_coefficients(base, L, j, d)
    T = 2 * d
    tk = np.linspace(0.0, 1.0, _KV)
    uu = (tk[None, :] * T[:, None]).ravel()
    rep = np.repeat(np.arange(b), _KV)
    X = quintic_eval(coef[rep], T[rep], uu, 0).reshape(b, _KV, -1)
    V = quintic_eval(coef[rep], T[rep], uu, 1).reshape(b, _KV, -1)
    # Tip: distance to the chords of the neighbours sampled over the 2d next to the corner.
    sm = np.linspace(0.0, 1.0, _MV)
    side = 2 * d  # d <= L / 2, so [L - 2d, L] and [0, 2d] lie on the pieces
    u_in = (L[j] - side)[:, None] + sm[None, :] * side[:, None]
    u_out = sm[None, :] * side[:, None]
    rm = np.repeat(np.arange(b), _MV)
    Y1 = circlin_eval(base.take(j[rm]), u_in.ravel(), 0).reshape(b, _MV, -1)
    Y2 = circlin_eval(base.take(j[rm] + 1), u_out.ravel(), 0).reshape(b, _MV, -1)
    Y = np.concatenate([Y1, Y2], axis=1)[:, :, tip]
    A, B = Y[:, :-1], Y[:, 1:]
    x = X[:, :, tip]
    g = B - A                                                          # (b, S, 3)
    gg = np.maximum(np.einsum("bsn,bsn->bs", g, g), 1e-300)
    rel = x[:, :, None, :] - A[:, None, :, :]                          # (b, K, S, 3)
    sig = np.clip(np.einsum("bksn,bsn->bks", rel, g) / gg[:, None, :], 0.0, 1.0)
    dist = np.linalg.norm(rel - sig[..., None] * g[:, None, :, :], axis=3).min(axis=2)
    # A chord of a circle of radius R over arc h stays within h²/(8R) = kappa h²/8 of it.
    h = side / (_MV - 1)
    kap = np.maximum(base.R[j] * base.om[j] ** 2, base.R[j + 1] * base.om[j + 1] ** 2)
    dev = (dist.max(axis=1) + kap * h**2 / 8) * tscale
    if rot.size:
        # Orientation: the programmed pose at the same parameter, exactly.
        first = uu < np.repeat(d, _KV)
        prog = np.empty((b * _KV, base.D.shape[1]))
        jj = j[rep]
        if first.any():
            prog[first] = circlin_eval(base.take(jj[first]), (L[jj] - d[rep] + uu)[first], 0)
        if (~first).any():
            prog[~first] = circlin_eval(base.take(jj[~first] + 1), (uu - d[rep])[~first], 0)
        drot = np.linalg.norm(X[:, :, rot] - prog.reshape(b, _KV, -1)[:, :, rot], axis=2).max(axis=1)
        dev = np.maximum(dev, drot * rscale)
    speed = np.linalg.norm(V[:, :, tip], axis=2).min(axis=1)
    return dev, speed


def _verify_shrink(base: CircLin, L: np.ndarray, j: np.ndarray, d: np.ndarray, tscale: np.ndarray,
                   rscale: float, tip: np.ndarray, rot: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    d = d.copy()
    ok = np.zeros(j.size, dtype=bool)
    todo = np.arange(j.size)
    for _ in range(16):
        dev, speed = deviation(base, L, j[todo], d[todo], tscale[todo], rscale, tip, rot)
        good = dev <= _MARGIN
        ok[todo[good]] = speed[good] >= _MIN_TIP_SPEED
        bad = todo[~good]
        if bad.size == 0:
            break
        d[bad] *= np.clip(_MARGIN / np.maximum(dev[~good], 1e-300), 0.1, 0.8)
        todo = bad[d[bad] >= _D_MIN]
        if todo.size == 0:
            break
    return d, ok
