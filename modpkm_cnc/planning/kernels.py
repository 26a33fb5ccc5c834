"""Compiled scalar kernels of the planning core (:mod:`modpkm_cnc.jit`).

TOPP-RA's passes are recursions over the stages, one scalar step per stage: in numpy they are Python
loops (~5 µs a stage with their row set-up), compiled they cost ~0.2 µs, the same arithmetic in the same
order, so the results are the same to the last bit. The dense check's worst ratio per stage is a
reduction over a few joints, where numpy's short-axis reductions cost more than the arithmetic.
"""

from __future__ import annotations

import math

import numpy as np

from modpkm_cnc.jit import compiled


def _stage_passes(s, dq, ddq, dq_left, ddq_left, amax, xcap, xcap_max, x0):  # pragma: no cover (compiled)
    """See :func:`modpkm_cnc.planning.topp.solve_stages`; returns (x (n+1,), K (n+1,), free, status),
    status 1 when the start x0 is outside the controllable set (x[0] = x0 then)."""
    n = s.size - 1
    nj = dq.shape[1]
    rows = 2 * nj
    C = np.empty((n, rows))
    M = np.empty((n, rows))
    X = np.empty(n)
    p = np.empty(rows)
    q = np.empty(rows)
    for i in range(n):
        # Stage i: |q'u + q''x| <= amax at its start (values at s_i) and at its end (left limits at
        # s_{i+1}), u = (y - x) / 2Δ, (x, y) = (x_i, x_{i+1}); each row reads |p·y + q·x| <= 1.
        td = 2.0 * (s[i + 1] - s[i])
        for j in range(nj):
            a0 = dq[i, j] / amax[i, j]
            b0 = ddq[i, j] / amax[i, j]
            a1 = dq_left[i + 1, j] / amax[i + 1, j]
            b1 = ddq_left[i + 1, j] / amax[i + 1, j]
            p[j] = a0 / td
            q[j] = b0 - a0 / td
            p[nj + j] = a1 / td + b1
            q[nj + j] = -a1 / td
        pmax = 0.0
        for r in range(rows):
            pmax = max(pmax, abs(p[r]))
        bound = xcap[i]
        for r in range(rows):
            # A row whose y coefficient is negligible against the stage's others bounds x alone:
            # solved for y it would be the difference of two huge numbers near x = 1/|q|.
            if abs(p[r]) <= 1e-10 * pmax:
                C[i, r] = np.inf
                M[i, r] = 0.0
                if q[r] != 0.0:
                    bound = min(bound, 1.0 / abs(q[r]))
            else:  # -c + m·x <= y <= c + m·x
                c = 1.0 / abs(p[r])
                m = -np.sign(p[r]) * q[r] * c
                C[i, r] = c
                M[i, r] = m
                if m < 0.0:  # the band's top stays >= 0
                    bound = min(bound, c / -m)
        for r in range(rows):  # every band's bottom under every band's top
            for k in range(rows):
                dm = M[i, r] - M[i, k]
                if dm > 0.0:
                    bound = min(bound, (C[i, r] + C[i, k]) / dm)
        X[i] = min(bound, xcap_max)
    # Backward: K_i = min(X_i, (K_{i+1} + c)/m over rows with m > 0), from K_n = 0 (the stop) and,
    # alongside until the two meet, from K_n = xcap_n (an open end).
    K = np.zeros(n + 1)
    k = 0.0
    kf = xcap[n]
    free = -1
    i = n - 1
    while i >= 0:
        h = X[i]
        hf = X[i]
        for r in range(rows):
            if M[i, r] > 0.0:
                w = 1.0 / M[i, r]
                v = (k + C[i, r]) * w
                if v < h:
                    h = v
                v = (kf + C[i, r]) * w
                if v < hf:
                    hf = v
        k = max(h, 0.0)
        K[i] = k
        kf = max(hf, 0.0)
        i -= 1
        if kf == k:
            free = i + 1
            break
    while i >= 0:
        h = X[i]
        for r in range(rows):
            if M[i, r] > 0.0:
                v = (k + C[i, r]) * (1.0 / M[i, r])
                if v < h:
                    h = v
        k = max(h, 0.0)
        K[i] = k
        i -= 1
    xs = np.empty(n + 1)
    if x0 > K[0]:
        # The caller keeps the previous window's grid on the overlap, so the start state is
        # controllable up to rounding; anything bigger is a real failure.
        if x0 > K[0] * (1 + 1e-6) + 1e-12:
            xs[0] = x0
            return xs, K, free, 1
        x0 = K[0]
    # Forward, greedy: x_{i+1} = min(K_{i+1}, c + m·x_i over the rows).
    x = x0
    xs[0] = x
    for i in range(n):
        y = K[i + 1]
        for r in range(rows):
            v = C[i, r] + M[i, r] * x
            if v < y:
                y = v
        x = max(y, 0.0)
        xs[i + 1] = x
    return xs, K, free, 0


def stage_passes(s, dq, ddq, dq_left, ddq_left, amax, xcap, xcap_max: float, x0: float):
    """The compiled passes on C-contiguous, writable float64 arrays (one compiled signature: numba types
    a read-only array apart)."""
    arrays = (np.require(a, np.float64, ("C", "W")) for a in (s, dq, ddq, dq_left, ddq_left, amax, xcap))
    return compiled(_stage_passes)(*arrays, float(xcap_max), float(x0))


def _worst_ratios(x, u, dq, ddq, vmax, amax, points):  # pragma: no cover (compiled)
    """Per group of ``points`` rows: max over rows and joints of |dq|·√x / vmax and
    |ddq·x + dq·u| / amax (NaN wins, as with np.maximum)."""
    n, nj = dq.shape
    out = np.empty(n // points)
    for g in range(n // points):
        worst = -math.inf
        for i in range(g * points, (g + 1) * points):
            root = math.sqrt(x[i])
            for j in range(nj):
                vel = abs(dq[i, j]) * root / vmax[j]
                acc = abs(ddq[i, j] * x[i] + dq[i, j] * u[i]) / amax[j]
                r = vel if vel > acc or vel != vel else acc  # NaN wins, as in np.maximum
                if r > worst or r != r:  # a NaN worst stays (nothing compares greater)
                    worst = r
        out[g] = worst
    return out


def worst_ratios(x, u, dq, ddq, vmax, amax, points: int = 1) -> np.ndarray:
    """Worst actuator ratio (velocity or acceleration, to ``vmax``/``amax``) of each group of
    ``points`` consecutive rows (n // points,), from ṡ² ``x`` and s̈ ``u`` (n,) and dq/ds, d²q/ds²
    (n, nj): q̇ = q'·ṡ and q̈ = q''·ṡ² + q'·s̈."""
    arrays = (np.require(a, np.float64, ("C", "W")) for a in (x, u, dq, ddq, vmax, amax))
    return compiled(_worst_ratios)(*arrays, int(points))


def _stage_worst(sd0, u, ds, f, dq, ddq, vmax, amax):  # pragma: no cover (compiled)
    """See :func:`stage_worst`; the arithmetic of ``_worst_ratios`` after ṡ² at the points."""
    n, points, nj = sd0.size, f.size, dq.shape[1]
    out = np.empty(n)
    for g in range(n):
        worst = -math.inf
        for p in range(points):
            x = sd0[g] * sd0[g] + 2 * u[g] * ds[g] * f[p]
            if x < 0.0:  # rounding at a stop (a NaN stays)
                x = 0.0
            root = math.sqrt(x)
            i = g * points + p
            for j in range(nj):
                vel = abs(dq[i, j]) * root / vmax[j]
                acc = abs(ddq[i, j] * x + dq[i, j] * u[g]) / amax[j]
                r = vel if vel > acc or vel != vel else acc  # NaN wins, as in np.maximum
                if r > worst or r != r:  # a NaN worst stays (nothing compares greater)
                    worst = r
        out[g] = worst
    return out


def stage_worst(sd0, u, ds, f, dq, ddq, vmax, amax) -> np.ndarray:
    """Worst actuator ratio (velocity or acceleration, to ``vmax``/``amax``) per stage (n,) at its
    points: stage g starts at ṡ = ``sd0[g]`` with s̈ = ``u[g]`` over ``ds[g]`` mm, point p sits at
    fraction ``f[p]`` of it, so ṡ² = sd0² + 2·u·ds·f there; dq/ds and d²q/ds² (n·len(f), nj) hold
    the points stage by stage."""
    arrays = (np.require(a, np.float64, ("C", "W")) for a in (sd0, u, ds, f, dq, ddq, vmax, amax))
    return compiled(_stage_worst)(*arrays)


def _feed_worst(sd0, u, ds, f, caps):  # pragma: no cover (compiled)
    """See :func:`feed_worst`."""
    n, points = caps.shape
    out = np.empty(n)
    for g in range(n):
        worst = -math.inf
        for p in range(points):
            x = sd0[g] * sd0[g] + 2 * u[g] * ds[g] * f[p]
            if x < 0.0:
                x = 0.0
            c = caps[g, p]
            if c != 0.0:
                r = math.sqrt(x) / c
            else:  # as numpy's division (numba's would raise)
                r = math.inf if x > 0.0 else math.nan
            if r > worst or r != r:
                worst = r
        out[g] = worst
    return out


def feed_worst(sd0, u, ds, f, caps) -> np.ndarray:
    """Worst ṡ / feed cap per stage (n,) at the points ``f`` (as :func:`stage_worst`), the caps (n,
    len(f)) given there (mm/s, inf on rapids)."""
    arrays = (np.require(a, np.float64, ("C", "W")) for a in (sd0, u, ds, f, caps))
    return compiled(_feed_worst)(*arrays)


def _cap_sag(feed, f, caps, limit):  # pragma: no cover (compiled)
    """See :func:`cap_sag`."""
    n, points = caps.shape
    out = np.empty(n)
    for g in range(n):
        x0, x1 = feed[g] * feed[g], feed[g + 1] * feed[g + 1]
        worst = -math.inf
        for p in range(points):
            c = caps[g, p]
            d = (x0 * (1 - f[p]) + x1 * f[p]) - c * c
            if d != d:  # inf - inf on rapids
                worst = 0.0
                break
            if d > worst:
                worst = d
        sag = worst if 0.0 < worst < math.inf else 0.0
        out[g] = sag if sag <= limit * min(x0, x1) else 0.0
    return out


def cap_sag(feed, f, caps, limit: float) -> np.ndarray:
    """Per stage (n,): how far the feed cap² dips below the chord of its gridpoints' cap² at the
    fractions ``f`` of it (mm²/s²; ``feed`` (n+1,) the caps at the gridpoints, ``caps`` (n, len(f))
    inside, mm/s); 0 where nothing dips, where a rapid makes it undefined, or where the dip is over
    ``limit`` × the lower end's cap² (left to the refinement)."""
    arrays = (np.require(a, np.float64, ("C", "W")) for a in (feed, f, caps))
    return compiled(_cap_sag)(*arrays, float(limit))


def _block_stats(dq, ddq, vlim, alim, prev, has_prev, dt):  # pragma: no cover (compiled)
    """See :func:`block_stats`. NaN handling as numpy's: argmax stops at the first NaN, maxima
    propagate it."""
    n, nj = dq.shape
    worst = np.full(2, -math.inf)
    at = np.zeros((2, 2), dtype=np.int64)  # (k, j) of the worst velocity, acceleration ratio
    peak = np.full((2, nj), -math.inf)
    jerk = np.full(nj, -math.inf)
    for k in range(n):
        for j in range(nj):
            for m in range(2):
                v = dq[k, j] if m == 0 else ddq[k, j]
                a = abs(v)
                r = a / (vlim[j] if m == 0 else alim[j])
                w = worst[m]
                if w == w and (r > w or r != r):  # the first NaN, else the first maximum
                    worst[m], at[m, 0], at[m, 1] = r, k, j
                if a > peak[m, j] or a != a:  # a NaN peak stays (nothing compares greater)
                    peak[m, j] = a
            if k > 0 or has_prev:
                before = ddq[k - 1, j] if k > 0 else prev[j]
                d = abs(ddq[k, j] - before) / dt
                if d > jerk[j] or d != d:
                    jerk[j] = d
    return worst, at, peak, jerk


def block_stats(dq, ddq, vlim, alim, prev_acc, dt: float):
    """One pass over a block of samples' joint velocities and accelerations (n, nj): the worst
    |q̇|/vlim and |q̈|/alim (2,) with their (sample, joint) (2, 2), the peaks |q̇| and |q̈| per joint
    (2, nj), and the largest |Δq̈|/dt per joint (nj,) (-inf without two accelerations; ``prev_acc``
    (nj,) or None: the acceleration before the block)."""
    has_prev = prev_acc is not None
    prev = np.zeros(dq.shape[1]) if prev_acc is None else prev_acc
    arrays = (np.require(a, np.float64, ("C", "W")) for a in (dq, ddq, vlim, alim, prev))
    return compiled(_block_stats)(*arrays, has_prev, float(dt))


def warm() -> None:
    """Load (or compile) the kernels the planner runs (these, the path's, the kinematics', the output
    text's): a process about to fork planners does it once for all of them."""
    from modpkm_cnc.errors import ModpkmError
    from modpkm_cnc.interpreter.moves import Move
    from modpkm_cnc.kinematics import analysis, list_machines, load_machine, model
    from modpkm_cnc.output.text import Template
    from modpkm_cnc.path import PathOptions, Run, build_path

    s = np.array([0.0, 1.0])
    ones = np.ones((2, 1))
    stage_passes(s, ones, 0 * ones, ones, 0 * ones, ones, np.ones(2), 1.0, 0.0)
    worst_ratios(s, s, ones, ones, ones[0], ones[0])
    stage_worst(s, s, s, s, ones, ones, ones[0], ones[0])
    feed_worst(s, s, s, s, ones)
    cap_sag(s, s, ones[:1], 1.0)
    block_stats(ones, ones, ones[0], ones[0], None, 1.0)
    Template("{i0} {f1}").fill(ones @ ones.T)
    moves = [Move(line=1, kind="feed", end=(1.0, 0.0, 0.0, 0.0, 0.0, 0.0), axes=frozenset("X"), feed=60.0)]
    for item in build_path(moves, axes=("X", "Y", "Z"), options=PathOptions()):
        if isinstance(item, Run):
            item.evaluate_jet(s)
            item.speed_limit(s)
    try:  # any catalog machine: the compiled signature is the same for all
        machine = load_machine(list_machines()[0])
    except (ModpkmError, IndexError, OSError):
        return  # no catalog here: the planners load the kinematics kernel themselves
    home = np.asarray(machine.geometry.home, dtype=float)[None]
    machine.inverse_derivatives(home, 0 * home, 0 * home, check=False)
    q, piv = model.inverse(machine.geometry, home)
    analysis.pivot_conditioning(machine.geometry, piv, q.value)  # no bounds: nothing to raise here
