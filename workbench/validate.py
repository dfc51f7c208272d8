"""Invariant checks for parameter objects.

Checks run only on concrete values: inside ``jit``/``grad`` the fields are
tracers and the object was already validated when it was built outside.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import numpy as np

__all__ = [
    "FINITE",
    "NONNEGATIVE",
    "POSITIVE",
    "ParameterError",
    "check_fields",
    "check_nonnegative",
    "check_positive",
    "check_range",
    "is_concrete",
]

# (lo, hi, lo_open) bounds for check_fields
POSITIVE = (0.0, math.inf, True)
NONNEGATIVE = (0.0, math.inf, False)
FINITE = (-math.inf, math.inf, False)


class ParameterError(ValueError):
    """A parameter, config key or input is outside its allowed range."""


def is_concrete(value: Any) -> bool:
    """True when ``value`` holds numbers rather than JAX tracers."""
    leaves = jax.tree_util.tree_leaves(value)
    return not any(isinstance(v, jax.core.Tracer) for v in leaves)


def _as_float_array(value: Any) -> np.ndarray:
    return np.asarray(value, dtype=float)


def check_range(
    owner: str,
    name: str,
    value: Any,
    lo: float = -math.inf,
    hi: float = math.inf,
    *,
    lo_open: bool = False,
    hi_open: bool = False,
) -> None:
    """Raise :class:`ParameterError` unless every entry of ``value`` is in range.

    The message names ``owner.name``, the offending value and the allowed range.
    """
    if not is_concrete(value):
        return
    arr = _as_float_array(value)
    bad = ~np.isfinite(arr)
    if lo_open:
        bad |= arr <= lo
    else:
        bad |= arr < lo
    if hi_open:
        bad |= arr >= hi
    else:
        bad |= arr > hi
    if np.any(bad):
        shown = arr if arr.ndim == 0 else arr[bad]
        left = "(" if lo_open else "["
        right = ")" if hi_open else "]"
        raise ParameterError(
            f"{owner}.{name} = {np.array2string(np.asarray(shown), precision=6)} is outside "
            f"the allowed range {left}{lo}, {hi}{right}"
        )


def check_positive(owner: str, name: str, value: Any) -> None:
    """Strictly positive and finite."""
    check_range(owner, name, value, 0.0, math.inf, lo_open=True)


def check_nonnegative(owner: str, name: str, value: Any) -> None:
    """Non-negative and finite."""
    check_range(owner, name, value, 0.0, math.inf)


def check_fields(owner: str, obj: Any, bounds: dict[str, tuple[float, float, bool]]) -> None:
    """Check each field ``name`` of ``obj`` against ``bounds[name] = (lo, hi, lo_open)``,
    in the order of ``bounds`` (:data:`POSITIVE`, :data:`NONNEGATIVE`, :data:`FINITE`)."""
    for name, (lo, hi, lo_open) in bounds.items():
        check_range(owner, name, getattr(obj, name), lo, hi, lo_open=lo_open)
