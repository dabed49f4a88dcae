"""Compiled kernels: numba's ``njit``, compiled once per signature and cached on disk.

A few loops of the identification (``shared.nima.kernels``) and of the temporal TFE
(``follower.tfe.kernels``) touch a handful of numbers per sample, dozens of times a window or
twice a tick: in numpy each of those is a call costing microseconds, in compiled code
nanoseconds. A kernel here is compiled eagerly, for the one signature it is written for, when
its module is first imported, never at a call: the identification's kernels are imported when
a model stream is built (in the identification process before it reports ready, in the lab
before its first window), the TFE's with the extractor, before the follower's loop starts.

The compiled code is cached beside the source (``__pycache__``), or, where that is not
writable (a read-only install), in numba's user-wide cache (``NUMBA_CACHE_DIR``, else
``~/.cache``). Where neither is writable the kernels are compiled in every process that imports
them (about 4 s in all, before the loops start) and nothing is written.

No ``fastmath``: the kernels do the arithmetic they are written with, in that order, so an
elementwise kernel gives numpy's answer bit for bit; a sum over samples may round
differently from numpy's BLAS, which orders its additions its own way.
"""

from __future__ import annotations

import warnings
from collections.abc import Callable

import numba
import numpy as np
from numba.core.errors import NumbaWarning


def kernel(signature: str) -> Callable[[Callable], Callable]:
    """``numba.njit(signature, cache=True, nogil=True)``; without the cache where no cache
    location can be written."""

    def compile_(fn: Callable) -> Callable:
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("error", NumbaWarning)  # "cannot cache": compile without
                return numba.njit(signature, cache=True, nogil=True)(fn)
        except (RuntimeError, NumbaWarning, OSError):
            return numba.njit(signature, cache=False, nogil=True)(fn)

    return compile_


def _first_call(values) -> None:
    """Nothing: called once at import with an array, so that numba's one-time set-up on a
    process's first call with arrays (about 10 ms, the typing of numpy's arrays) happens here,
    not at a loop's first tick."""


kernel("void(float64[:, :, :, ::1])")(_first_call)(np.zeros((1, 1, 1, 1)))
