"""Calling a compiled kernel without numba's dispatch, for kernels called once per small batch.

numba's dispatcher types every argument on every call to pick the compiled version: ~50 ns an
array (~120 a structured one) called back to back, and far more between other work, whose
caches it then misses: the calibrator's ``production_core.update`` (twelve arguments, four of
them structured) cost ~1 us called back to back but ~5 us a call in 10-sample batches, ~0.5
without it. ``entry_point`` picks the version once; calling it skips that.

It does not check its arguments: each must have exactly the type (dtype, ndim, layout) it was
picked with, or the compiled code reads memory wrongly. Callers pass only arrays they made with
a fixed dtype and shape (their own buffers, or ``np.ascontiguousarray(...).reshape(...)``).
With NUMBA_DISABLE_JIT (the reference runs) the kernel is a plain function: it is returned as is.
"""
from __future__ import annotations

from typing import Callable


def entry_point(kernel, *args) -> Callable:
    """The compiled ``kernel`` for exactly these arguments' types, compiled (or loaded from
    numba's cache) now if need be; ``kernel`` itself when it is not compiled."""
    if not hasattr(kernel, "get_overload"):  # NUMBA_DISABLE_JIT: the Python function
        return kernel
    sig = tuple(kernel.typeof_pyval(a) for a in args)  # the types the dispatcher would give them
    kernel.compile(sig)
    return kernel.get_overload(sig)
