"""Validation of numeric array arguments: one-line UsageErrors that name the argument."""

from __future__ import annotations

import numpy as np

from latentbench.errors import UsageError

__all__ = ["check_array"]


def check_array(name: str, x: object, ndim: int, *, finite: bool = True) -> np.ndarray:
    """Return `x` as a float64 array with `ndim` axes, or raise UsageError naming `name`."""
    if x is None:
        raise UsageError(f"{name} is None; expected an array with {ndim} axes")
    try:
        arr = np.asarray(x, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise UsageError(f"{name} is not a numeric array ({exc})") from None
    if arr.ndim != ndim:
        raise UsageError(f"{name} has shape {arr.shape}; expected {ndim} axes")
    if finite and not np.all(np.isfinite(arr)):
        raise UsageError(f"{name} contains NaN or inf")
    return arr
