"""Compiled scalar loops (numba), for the few places where numpy would need a Python loop per element.

Each kernel is plain Python over arrays and scalars; :func:`compiled` turns it into machine code on
first use (cached beside its module, or in numba's user cache when that folder is read-only). numba
is imported on first use: the interpreter and the service need none of it.
"""

from __future__ import annotations

import functools


@functools.cache
def compiled(fn):
    """``fn`` compiled with numba (nopython, no GIL), once per process."""
    import numba

    try:
        return numba.njit(cache=True, nogil=True)(fn)
    except RuntimeError:  # no writable cache location at all: compile in every process
        return numba.njit(nogil=True)(fn)
