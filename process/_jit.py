"""numba's ``njit`` as the mesh path uses it: compiled on first use (or loaded from numba's cache
beside the module), no GIL, NumPy's error model (a float division by zero is inf or NaN, as
in the array code it replaces, not an exception)."""
from __future__ import annotations


def jit(f):
    import numba
    try:
        return numba.njit(cache=True, nogil=True, error_model="numpy")(f)
    except RuntimeError:                      # nowhere to write numba's cache: compile per process
        return numba.njit(nogil=True, error_model="numpy")(f)


def kernels(cache: dict, **functions) -> dict:
    """``cache`` filled once with ``functions`` compiled (:func:`jit`), and returned."""
    if not cache:
        cache.update({name: jit(f) for name, f in functions.items()})
    return cache
