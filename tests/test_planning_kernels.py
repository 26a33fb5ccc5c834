"""The compiled worst-ratio reduction of the dense check (planning/kernels.py) against numpy."""

from __future__ import annotations

import numpy as np
import pytest

from modpkm_cnc.planning.kernels import worst_ratios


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
