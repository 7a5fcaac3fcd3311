"""Elementwise helpers that take a Python float or a NumPy array.

The observer is written once, "structure of arrays": each state component is
either a float (one corner, the live service) or an array of shape (N,) (a
batch of independent traces, playback). Python floats are much cheaper than
NumPy scalars, so the scalar path uses `math`.

The helpers are overloaded so that a float gives a float, an array an array and
a value typed as either (`FloatOrArray`) either.
"""

from __future__ import annotations

import math
from typing import Protocol, TypeAlias, TypeVar, overload

import numpy as np

Num = TypeVar("Num", float, np.ndarray)

FloatOrArray: TypeAlias = float | np.ndarray
"""A float (one trace) or an array of shape (N,) (a batch of traces)."""


class _Abs(Protocol):
    @overload
    def __call__(self, x: float, /) -> float: ...
    @overload
    def __call__(self, x: np.ndarray, /) -> np.ndarray: ...


absolute: _Abs = abs
"""The builtin `abs`, typed per input: the builtin's own signature makes the absolute
value of a `FloatOrArray` an ``object``."""


@overload
def exp(x: float) -> float: ...
@overload
def exp(x: np.ndarray) -> np.ndarray: ...
def exp(x: Num) -> Num:
    """Elementwise exp."""
    if x.__class__ is float or isinstance(x, float):
        return math.exp(x)
    return np.exp(x)


@overload
def sqrt(x: float) -> float: ...
@overload
def sqrt(x: np.ndarray) -> np.ndarray: ...
def sqrt(x: Num) -> Num:
    """Elementwise square root of a non-negative input."""
    if x.__class__ is float or isinstance(x, float):
        return math.sqrt(x)
    return np.sqrt(x)


@overload
def sign(x: float) -> float: ...
@overload
def sign(x: np.ndarray) -> np.ndarray: ...
def sign(x: Num) -> Num:
    """Elementwise sign, with sign(0) = 0."""
    if x.__class__ is float or isinstance(x, float):
        return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)
    return np.sign(x)


@overload
def where(cond: bool, a: float, b: float) -> float: ...
@overload
def where(cond: bool | np.ndarray, a: np.ndarray, b: FloatOrArray) -> np.ndarray: ...
@overload
def where(cond: bool | np.ndarray, a: FloatOrArray, b: np.ndarray) -> np.ndarray: ...
@overload
def where(cond: np.ndarray, a: FloatOrArray, b: FloatOrArray) -> np.ndarray: ...
def where(cond: bool | np.ndarray, a: FloatOrArray, b: FloatOrArray) -> FloatOrArray:
    """``a`` where ``cond`` holds, else ``b``."""
    if cond.__class__ is bool:
        return a if cond else b
    if (
        isinstance(cond, np.bool_)
        and not isinstance(a, np.ndarray)
        and not isinstance(b, np.ndarray)
    ):
        return a if cond else b
    return np.where(cond, a, b)


def logical_not(cond: bool | np.ndarray) -> bool | np.ndarray:
    """Elementwise not. (``~`` on a Python bool is an integer, -1 or -2, and always true.)"""
    if isinstance(cond, (bool, np.bool_)):
        return not cond
    return np.logical_not(cond)


@overload
def maximum(a: float, b: float) -> float: ...
@overload
def maximum(a: np.ndarray, b: FloatOrArray) -> np.ndarray: ...
@overload
def maximum(a: FloatOrArray, b: FloatOrArray) -> FloatOrArray: ...
def maximum(a: FloatOrArray, b: FloatOrArray) -> FloatOrArray:
    """Elementwise maximum (of two floats, or of an array and a float or array)."""
    if a.__class__ is float or isinstance(a, float):
        return a if a > b else b
    return np.maximum(a, b)


@overload
def minimum(a: float, b: float) -> float: ...
@overload
def minimum(a: np.ndarray, b: FloatOrArray) -> np.ndarray: ...
@overload
def minimum(a: FloatOrArray, b: FloatOrArray) -> FloatOrArray: ...
def minimum(a: FloatOrArray, b: FloatOrArray) -> FloatOrArray:
    """Elementwise minimum (of two floats, or of an array and a float or array)."""
    if a.__class__ is float or isinstance(a, float):
        return a if a < b else b
    return np.minimum(a, b)


def isfinite(x: FloatOrArray) -> bool | np.ndarray:
    """Elementwise finiteness test."""
    if isinstance(x, float):
        return math.isfinite(x)
    return np.isfinite(x)
