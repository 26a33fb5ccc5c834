"""Maximum and minimum along the short last axis of (n, k) arrays, k a few joints or check points.

numpy's ``axis=1`` reductions cost 5-10x the arithmetic when k is small (an inner loop per row);
``np.maximum`` over the k columns does not. Same values, NaN propagating as ``np.max``/``np.min``.
"""

from __future__ import annotations

import functools

import numpy as np


def row_max(a: np.ndarray) -> np.ndarray:
    """``np.max(a, axis=1)`` of a 2-D ``a`` (n, k), k >= 1 (a new array, as numpy's)."""
    columns = np.asarray(a).T
    return functools.reduce(np.maximum, columns[1:], columns[0].copy())


def row_min(a: np.ndarray) -> np.ndarray:
    """``np.min(a, axis=1)`` of a 2-D ``a`` (n, k), k >= 1 (a new array, as numpy's)."""
    columns = np.asarray(a).T
    return functools.reduce(np.minimum, columns[1:], columns[0].copy())
