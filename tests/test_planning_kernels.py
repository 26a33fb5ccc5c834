"""The compiled worst-ratio reduction of the dense check (planning/kernels.py) against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from modpkm_cnc.planning.kernels import block_stats, worst_ratios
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
