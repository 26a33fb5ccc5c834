"""The compiled reductions of the dense check (planning/kernels.py) against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from modpkm_cnc.planning.kernels import block_stats, cap_sag, feed_worst, stage_worst, worst_ratios
from modpkm_cnc.planning.rows import row_max, row_min


def reference(x, u, dq, ddq, vmax, amax, points):
    vel = np.abs(dq) * np.sqrt(x)[:, None] / vmax
    acc = np.abs(ddq * x[:, None] + dq * u[:, None]) / amax
    return np.maximum(vel, acc).max(axis=1).reshape(-1, points).max(axis=1)


@pytest.mark.parametrize(("points", "nj"), [(1, 3), (2, 5), (9, 4)])
def test_worst_ratios_are_numpys_bit_for_bit(points, nj):
    rng = np.random.default_rng(points * 10 + nj)
    n = 400 * points
    x = rng.uniform(0, 1e4, n) * (rng.random(n) > 0.1)  # some at rest
    u = rng.normal(0, 500, n)
    dq, ddq = rng.normal(size=(n, nj)), rng.normal(0, 0.1, (n, nj))
    vmax, amax = rng.uniform(50, 200, nj), rng.uniform(500, 5000, nj)
    got = worst_ratios(x, u, dq, ddq, vmax, amax, points)
    np.testing.assert_array_equal(got, reference(x, u, dq, ddq, vmax, amax, points))
    assert got.shape == (400,) and np.all(got >= 0)


def test_a_nan_anywhere_in_a_group_makes_its_ratio_nan_as_in_numpy():
    # The kernel must not change what the check sees: a NaN is never hidden behind a finite maximum.
    x, u = np.full(6, 4.0), np.zeros(6)
    dq, ddq = np.ones((6, 2)), np.zeros((6, 2))
    dq[1, 1] = np.nan      # group 0, velocity
    ddq[5, 0] = np.nan     # group 2, acceleration, last row
    one = np.ones(2)
    got = worst_ratios(x, u, dq, ddq, one, one, 2)
    ref = reference(x, u, dq, ddq, one, one, 2)
    assert np.isnan(got[0]) and got[1] == 2.0 and np.isnan(got[2])
    np.testing.assert_array_equal(got, ref)


def stats_reference(dq, ddq, vlim, alim, prev_acc, dt):
    """The sampled check's numpy formulation (checks.check_block before the kernel)."""
    worst, at = [], []
    for values, limit in ((dq, vlim), (ddq, alim)):
        ratio = np.abs(values) / limit
        k, j = np.unravel_index(np.argmax(ratio), ratio.shape)
        worst.append(ratio[k, j])
        at.append((k, j))
    acc = ddq if prev_acc is None else np.vstack([prev_acc[None], ddq])
    jerk = (np.abs(np.diff(acc, axis=0)) / dt).max(axis=0) if acc.shape[0] > 1 else None
    return np.array(worst), np.array(at), np.stack([np.abs(dq).max(axis=0), np.abs(ddq).max(axis=0)]), jerk


@pytest.mark.parametrize(("n", "with_prev", "nan_at"), [(1, False, None), (1, True, None), (777, False, None),
                                                        (777, True, (5, 1)), (40, False, (0, 2))])
def test_block_stats_are_the_numpy_check_bit_for_bit(n, with_prev, nan_at):
    rng = np.random.default_rng(n)
    nj = 3
    dq, ddq = rng.normal(0, 50, (n, nj)), rng.normal(0, 900, (n, nj))
    dq[rng.random((n, nj)) < 0.05] = -0.0
    if nan_at is not None:
        ddq[nan_at] = np.nan  # a NaN is found first by argmax and propagates through the maxima
    vlim, alim = np.array([100.0, 80.0, 120.0]), np.array([1000.0, 2000.0, 1500.0])
    prev = rng.normal(0, 900, nj) if with_prev else None
    worst, at, peak, jerk = block_stats(dq, ddq, vlim, alim, prev, 1e-3)
    ref_worst, ref_at, ref_peak, ref_jerk = stats_reference(dq, ddq, vlim, alim, prev, 1e-3)
    np.testing.assert_array_equal(worst, ref_worst)
    np.testing.assert_array_equal(at, ref_at)
    np.testing.assert_array_equal(peak, ref_peak)
    if ref_jerk is None:
        assert np.all(jerk == -np.inf)
    else:
        np.testing.assert_array_equal(jerk, ref_jerk)
    if nan_at is not None:
        assert np.isnan(worst[1]) and tuple(at[1]) == nan_at


@pytest.mark.parametrize("shape", [(1, 1), (5, 3), (1000, 7), (3, 1)])
def test_row_reductions_are_numpys(shape):
    rng = np.random.default_rng(shape[0])
    a = rng.normal(size=shape)
    a[rng.random(shape) < 0.1] = -0.0
    if shape[0] > 2:
        a[2, -1] = np.nan  # propagates, as in np.max / np.min
    np.testing.assert_array_equal(row_max(a), np.max(a, axis=1))
    np.testing.assert_array_equal(row_min(a), np.min(a, axis=1))


def speeds_inside(sd0, u, ds, f):
    """ṡ² at fractions ``f`` of every stage, as the numpy check computed it (stage by stage)."""
    return np.maximum((sd0[:, None] ** 2 + 2 * u[:, None] * ds[:, None] * f).ravel(), 0.0)


@pytest.mark.parametrize(("points", "nj"), [(1, 3), (2, 5), (9, 4)])
def test_stage_worst_is_the_numpy_check_bit_for_bit(points, nj):
    # The speeds inside each stage come from its start speed and acceleration in the kernel; the
    # result is what ṡ² computed by numpy and then reduced gives, to the last bit, stops included.
    rng = np.random.default_rng(points + 7 * nj)
    n = 500
    sd0 = rng.uniform(0, 100, n) * (rng.random(n) > 0.1)
    ds = rng.uniform(1e-3, 1.0, n)
    u = rng.normal(0, 3000, n)
    u[:20] = -sd0[:20] ** 2 / (2 * ds[:20])  # stops at the stage's end: ṡ² rounds to about 0
    f = np.sort(rng.uniform(0, 1, points))
    dq, ddq = rng.normal(size=(n * points, nj)), rng.normal(0, 0.1, (n * points, nj))
    vmax, amax = rng.uniform(50, 200, nj), rng.uniform(500, 5000, nj)
    x = speeds_inside(sd0, u, ds, f)
    want = reference(x, np.repeat(u, points), dq, ddq, vmax, amax, points)
    np.testing.assert_array_equal(stage_worst(sd0, u, ds, f, dq, ddq, vmax, amax), want)


def test_feed_worst_is_numpys_with_rapids_and_a_zero_cap():
    rng = np.random.default_rng(3)
    n, points = 300, 7
    sd0, ds, u = rng.uniform(0, 100, n), rng.uniform(1e-3, 1.0, n), rng.normal(0, 3000, n)
    sd0[-1], u[-1] = 0.0, 0.0  # at rest on a stage whose cap is 0: 0/0, NaN as in numpy
    f = np.arange(1, points + 1) / (points + 1)
    caps = rng.uniform(10, 200, (n, points))
    caps[:10] = np.inf  # rapids
    caps[10, 3] = 0.0  # moving where the cap is 0: inf
    caps[-1, :] = 0.0
    with np.errstate(divide="ignore", invalid="ignore"):
        want = (np.sqrt(speeds_inside(sd0, u, ds, f)).reshape(n, points) / caps).max(axis=1)
    got = feed_worst(sd0, u, ds, f, caps)
    np.testing.assert_array_equal(got, want)
    assert np.all(got[:10] == 0) and got[10] == np.inf and np.isnan(got[-1])


def test_cap_sag_is_the_numpy_formula_with_rapids_and_big_dips():
    rng = np.random.default_rng(11)
    n, points, limit = 400, 7, 1e-3
    f = np.arange(1, points + 1) / (points + 1)
    feed = 55 * (1 + rng.uniform(0, 1e-5, n + 1))
    feed[5:8] = np.inf  # a rapid: inf - inf inside its stages
    dip = rng.uniform(0, 1e-4, (n, points)) * np.where(np.arange(n) % 2, 1, 50)[:, None]
    caps = np.minimum(feed[:-1], feed[1:])[:, None] * (1 - dip)
    caps[100:110] = np.inf  # caps above the chord: no dip
    x = feed**2
    with np.errstate(invalid="ignore"):
        chord = x[:-1, None] * (1 - f) + x[1:, None] * f
        sag = np.nan_to_num(np.max(chord - caps**2, axis=1), nan=0.0, posinf=0.0, neginf=0.0).clip(0.0)
    want = np.where(sag <= limit * np.minimum(x[:-1], x[1:]), sag, 0.0)
    got = cap_sag(feed, f, caps, limit)
    np.testing.assert_array_equal(got, want)
    assert np.all(got[4:8] == 0) and np.all(got[100:110] == 0)
    assert 0 < np.count_nonzero(got) < n  # some dips kept, the big ones left to the refinement
