"""Elementwise math that runs on Python floats or on NumPy arrays.

The plant models and the control law are written once against the small
namespace below.  A node evaluates them on plain floats through
:data:`SCALAR` (``math`` functions, no array allocation, a few microseconds a
sample); a parameter sweep evaluates the very same code on arrays of shape
``(S,)`` through :data:`ARRAY`.  There is no second, faster copy of any
formula: only the backend differs.
"""

from __future__ import annotations

import math
from typing import Any, Callable

import numpy as np

__all__ = ["Ops", "SCALAR", "ARRAY", "ops_for"]


def _scalar_sign(x: float) -> float:
    if x > 0.0:
        return 1.0
    if x < 0.0:
        return -1.0
    return 0.0


def _scalar_clip(x: float, lo: float, hi: float) -> float:
    if x < lo:
        return lo
    if x > hi:
        return hi
    return x


def _scalar_where(condition: bool, if_true: Any, if_false: Any) -> Any:
    return if_true if condition else if_false


def _scalar_all_finite(*values: float) -> bool:
    isfinite = math.isfinite
    for v in values:
        if not isfinite(v):
            return False
    return True


def _array_all_finite(*values: Any) -> bool:
    isfinite = math.isfinite
    for v in values:
        if isinstance(v, float):  # a reference sample is a float even in a batch
            if not isfinite(v):
                return False
        elif not np.isfinite(v).all():
            return False
    return True


def _array_clip(x: Any, lo: Any, hi: Any) -> Any:
    """Clip ``x`` to ``[lo, hi]`` as ``minimum(maximum(x, lo), hi)``.

    The same values as ``np.clip`` (NaN propagates, ``hi`` wins where ``lo > hi``),
    without np.clip's per-call overhead.
    """
    return np.minimum(np.maximum(x, lo), hi)


class Ops:
    """A backend: the handful of elementwise functions the models need."""

    __slots__ = ("name", "sin", "cos", "tanh", "sqrt", "abs", "sign", "clip",
                 "where", "minimum", "maximum", "all_finite")

    def __init__(self, name: str, *, sin: Callable[..., Any], cos: Callable[..., Any],
                 tanh: Callable[..., Any], sqrt: Callable[..., Any],
                 abs: Callable[..., Any], sign: Callable[..., Any],
                 clip: Callable[..., Any], where: Callable[..., Any],
                 minimum: Callable[..., Any], maximum: Callable[..., Any],
                 all_finite: Callable[..., bool]) -> None:
        self.name = name
        self.sin = sin
        self.cos = cos
        self.tanh = tanh
        self.sqrt = sqrt
        self.abs = abs
        self.sign = sign
        self.clip = clip
        self.where = where
        self.minimum = minimum
        self.maximum = maximum
        self.all_finite = all_finite

    def __repr__(self) -> str:
        return f"Ops({self.name!r})"


SCALAR = Ops(
    "scalar", sin=math.sin, cos=math.cos, tanh=math.tanh, sqrt=math.sqrt,
    abs=abs, sign=_scalar_sign, clip=_scalar_clip, where=_scalar_where,
    minimum=min, maximum=max, all_finite=_scalar_all_finite,
)

ARRAY = Ops(
    "array", sin=np.sin, cos=np.cos, tanh=np.tanh, sqrt=np.sqrt,
    abs=np.abs, sign=np.sign, clip=_array_clip, where=np.where,
    minimum=np.minimum, maximum=np.maximum, all_finite=_array_all_finite,
)


def ops_for(batch_shape: tuple[int, ...]) -> Ops:
    """Return the scalar backend for a single system, the array backend for a batch."""
    return SCALAR if batch_shape == () else ARRAY
