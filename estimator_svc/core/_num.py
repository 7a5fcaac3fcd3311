"""Elementwise helpers that take a Python float or a NumPy array.

The observer is written once, "structure of arrays": each state component is
either a float (one corner, the live service) or an array of shape (N,) (a
batch of independent traces, playback). Python floats are much cheaper than
NumPy scalars, so the scalar path uses `math`.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np

Num = TypeVar("Num", float, np.ndarray)


def exp(x: Num) -> Num:
    """Elementwise exp."""
    if x.__class__ is float or isinstance(x, float):
        return math.exp(x)
    return np.exp(x)


def sqrt(x: Num) -> Num:
    """Elementwise square root of a non-negative input."""
    if x.__class__ is float or isinstance(x, float):
        return math.sqrt(x)
    return np.sqrt(x)


def sign(x: Num) -> Num:
    """Elementwise sign, with sign(0) = 0."""
    if x.__class__ is float or isinstance(x, float):
        return 1.0 if x > 0.0 else (-1.0 if x < 0.0 else 0.0)
    return np.sign(x)


def where(cond: bool | np.ndarray, a: Num, b: Num) -> Num:
    """``a`` where ``cond`` holds, else ``b``."""
    if cond.__class__ is bool:
        return a if cond else b
    if isinstance(cond, np.bool_) and not isinstance(a, np.ndarray) and not isinstance(b, np.ndarray):
        return a if cond else b
    return np.where(cond, a, b)


def logical_not(cond: bool | np.ndarray) -> bool | np.ndarray:
    """Elementwise not. (``~`` on a Python bool is an integer, -1 or -2, and always true.)"""
    if isinstance(cond, (bool, np.bool_)):
        return not cond
    return np.logical_not(cond)


def maximum(a: Num, b: float) -> Num:
    """Elementwise maximum with a scalar."""
    if a.__class__ is float or isinstance(a, float):
        return a if a > b else b
    return np.maximum(a, b)


def minimum(a: Num, b: float) -> Num:
    """Elementwise minimum with a scalar."""
    if a.__class__ is float or isinstance(a, float):
        return a if a < b else b
    return np.minimum(a, b)


def isfinite(x: Num) -> bool | np.ndarray:
    """Elementwise finiteness test."""
    if isinstance(x, float):
        return math.isfinite(x)
    return np.isfinite(x)
