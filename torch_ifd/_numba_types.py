"""Typing helpers for the numba kernels.

numba types ``float32 op int64`` (and ``float32 op`` a Python float) as float64, so a kernel that
mixes its float32 data with integer indices or literals silently computes in double precision:
half the SIMD lanes, and a conversion at each mixed operation. :func:`as_type` converts a value to
the float type of another inside compiled code, so that a float32 stack is read with float32
arithmetic and a float64 one with float64, from one source.
"""
from __future__ import annotations

__all__ = ["as_type"]


def as_type(like, value):
    """``value`` converted to the float type of ``like`` (in Python: ``type(like)(value)``)."""
    return type(like)(value)


try:
    from numba import types
    from numba.extending import overload
except ImportError:  # pragma: no cover - numba is a core dependency
    pass
else:

    @overload(as_type, inline="always")
    def _as_type_impl(like, value):
        if isinstance(like, types.Float):
            target = like

            def impl(like, value):
                return target(value)
            return impl
        return None
