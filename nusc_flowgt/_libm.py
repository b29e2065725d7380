"""The C library's ``acos``, ``sin`` and ``atan2`` over float64 arrays, value by value.

numpy's ``arccos``, ``sin`` and ``arctan2`` switch to SIMD approximations on CPUs with AVX-512, which
differ from the C library in the last bit, so the same build run on two machines would write different
bytes. These loops call the C library for every value instead (numba compiles ``math.acos`` & co. to
calls of it, the functions :mod:`math` calls too), which gives the same bits on every x86-64 machine with
the same C library. Numba's own vector math (Intel SVML, used when the ``icc_rt`` package is installed)
would bring the problem back: :mod:`nusc_flowgt` sets ``NUMBA_DISABLE_INTEL_SVML``, and where numba was
configured before that, :mod:`math` is called from Python instead (slower, same values).
"""
from __future__ import annotations

import math
from typing import Callable

import numba
import numpy as np
import numpy.typing as npt

from nusc_flowgt._types import NDArrayF64


@numba.njit(cache=True, nogil=True)
def _acos_into(x: NDArrayF64, out: NDArrayF64) -> None:
    for i in range(x.shape[0]):
        out[i] = math.acos(x[i])


@numba.njit(cache=True, nogil=True)
def _sin_into(x: NDArrayF64, out: NDArrayF64) -> None:
    for i in range(x.shape[0]):
        out[i] = math.sin(x[i])


@numba.njit(cache=True, nogil=True)
def _atan2_into(y: NDArrayF64, x: NDArrayF64, out: NDArrayF64) -> None:
    for i in range(y.shape[0]):
        out[i] = math.atan2(y[i], x[i])


def _python_loop(scalar: Callable[..., float]) -> Callable[..., None]:
    def into(*args: NDArrayF64) -> None:
        *ins, out = args
        out[:] = [scalar(*v) for v in zip(*ins)]
    return into


_USING_SVML: bool = bool(getattr(numba.config, "USING_SVML", False))
if _USING_SVML:  # pragma: no cover - only where numba was configured with SVML before nusc_flowgt
    _acos_into, _sin_into, _atan2_into = (_python_loop(math.acos), _python_loop(math.sin),  # noqa: F811
                                          _python_loop(math.atan2))


def _apply(into: Callable[..., None], *args: npt.ArrayLike) -> NDArrayF64:
    arrays = np.broadcast_arrays(*(np.asarray(a, dtype=np.float64) for a in args))
    flat = [np.ascontiguousarray(a).reshape(-1) for a in arrays]
    out = np.empty(flat[0].shape, dtype=np.float64)
    into(*flat, out)
    return out.reshape(arrays[0].shape)


def arccos(x: npt.ArrayLike) -> NDArrayF64:
    """``acos`` of every value (any shape, float64; NaN outside ``[-1, 1]``, as numpy)."""
    return _apply(_acos_into, x)


def sin(x: npt.ArrayLike) -> NDArrayF64:
    """``sin`` of every value (any shape, float64)."""
    return _apply(_sin_into, x)


def arctan2(y: npt.ArrayLike, x: npt.ArrayLike) -> NDArrayF64:
    """``atan2(y, x)`` of every pair (``y`` and ``x`` broadcast; float64)."""
    return _apply(_atan2_into, y, x)
