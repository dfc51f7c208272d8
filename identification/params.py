"""Flat optimiser view of named parameters, with bounds enforced by transforms.

The optimiser works on an unconstrained vector ``u``; each free parameter is
``theta = lo + (hi - lo) * sigmoid(u)`` (both bounds), ``lo + exp(u)`` (lower
only), ``hi - exp(u)`` (upper only) or ``s * u`` with ``s = |theta_0|`` (no bound),
so positivity and bounds hold at every iterate and ``u`` is of order one.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from workbench.validate import ParameterError

__all__ = ["BoundsError", "ParameterSpace", "check_bounds"]


class BoundsError(ParameterError):
    """Bounds are inconsistent (lower > upper) or a start value lies outside them."""


def check_bounds(bounds: Mapping[str, Sequence[float]], names: Sequence[str]) -> None:
    """Raise :class:`BoundsError` for unknown names, malformed pairs or ``lo > hi``."""
    for name, pair in bounds.items():
        if name not in names:
            raise BoundsError(
                f"bounds given for unknown parameter {name!r}; known: {', '.join(names)}"
            )
        if len(pair) != 2:
            raise BoundsError(f"bounds for {name!r} must be [lower, upper], got {list(pair)!r}")
        lo, hi = float(pair[0]), float(pair[1])
        if math.isnan(lo) or math.isnan(hi):
            raise BoundsError(f"bounds for {name!r} must not be NaN, got [{lo}, {hi}]")
        if lo > hi:
            raise BoundsError(
                f"bounds for {name!r}: lower {lo:g} > upper {hi:g}; need lower <= upper"
            )


@dataclass(frozen=True)
class ParameterSpace:
    """Free parameters (in order), fixed ones, and their bounds.

    Build with :meth:`create`; ``to_u``/``from_u`` map between the physical values
    of the free parameters and the unconstrained optimiser vector.
    """

    free: tuple[str, ...]
    fixed: dict[str, float]
    lo: np.ndarray
    hi: np.ndarray
    scale: np.ndarray

    @classmethod
    def create(
        cls,
        init: Mapping[str, float],
        free: Sequence[str],
        bounds: Mapping[str, Sequence[float]] | None = None,
    ) -> ParameterSpace:
        """``init``: every parameter's start value; ``free``: the ones to fit."""
        names = tuple(init)
        bounds = dict(bounds or {})
        check_bounds(bounds, names)
        free = tuple(free)
        for f in free:
            if f not in init:
                raise BoundsError(f"free parameter {f!r} is not known; known: {', '.join(names)}")
        if len(set(free)) != len(free):
            raise BoundsError(f"free parameters listed twice: {free}")
        lo = np.array([float(bounds.get(f, (-np.inf, np.inf))[0]) for f in free])
        hi = np.array([float(bounds.get(f, (-np.inf, np.inf))[1]) for f in free])
        for i, f in enumerate(free):
            v = float(init[f])
            if not math.isfinite(v):
                raise BoundsError(f"start value of {f!r} = {v} is not finite")
            if lo[i] == hi[i]:
                raise BoundsError(
                    f"bounds for {f!r} are equal ({lo[i]:g}); fix the parameter instead of "
                    "freeing it"
                )
            if not (lo[i] < v < hi[i]):
                raise BoundsError(
                    f"start value of {f!r} = {v:g} is not strictly inside its bounds "
                    f"[{lo[i]:g}, {hi[i]:g}]"
                )
        scale = np.array([max(abs(float(init[f])), 1e-12) for f in free])
        fixed = {k: float(v) for k, v in init.items() if k not in free}
        return cls(free, fixed, lo, hi, scale)

    @property
    def n_free(self) -> int:
        return len(self.free)

    def _kinds(self) -> list[str]:
        kinds = []
        for lo, hi in zip(self.lo, self.hi, strict=True):
            fl, fh = math.isfinite(lo), math.isfinite(hi)
            kinds.append("interval" if fl and fh else "lower" if fl else "upper" if fh else "free")
        return kinds

    def from_u(self, u: jax.Array) -> jax.Array:
        """Physical values of the free parameters from the optimiser vector."""
        out = []
        for i, kind in enumerate(self._kinds()):
            ui = u[i]
            if kind == "interval":
                out.append(self.lo[i] + (self.hi[i] - self.lo[i]) * jax.nn.sigmoid(ui))
            elif kind == "lower":
                out.append(self.lo[i] + jnp.exp(ui))
            elif kind == "upper":
                out.append(self.hi[i] - jnp.exp(ui))
            else:
                out.append(self.scale[i] * ui)
        return jnp.stack(out)

    def to_u(self, theta: Sequence[float] | np.ndarray) -> np.ndarray:
        """Optimiser vector from physical values (each strictly inside its bounds)."""
        theta = np.asarray(theta, dtype=float)
        u = np.empty(self.n_free)
        for i, kind in enumerate(self._kinds()):
            v, lo, hi = theta[i], self.lo[i], self.hi[i]
            if kind != "free" and not (lo < v < hi):
                raise BoundsError(
                    f"value of {self.free[i]!r} = {v:g} is not strictly inside its bounds "
                    f"[{lo:g}, {hi:g}]"
                )
            if kind == "interval":
                p = (v - lo) / (hi - lo)
                u[i] = math.log(p / (1.0 - p))
            elif kind == "lower":
                u[i] = math.log(v - lo)
            elif kind == "upper":
                u[i] = math.log(hi - v)
            else:
                u[i] = v / self.scale[i]
        return u

    def vector(self, values: Mapping[str, float]) -> np.ndarray:
        """Free-parameter vector (physical) from a name -> value mapping."""
        return np.array([float(values[f]) for f in self.free])

    def assemble(self, theta_free: jax.Array) -> dict[str, jax.Array]:
        """All parameters (name -> value) from the free vector and the fixed values."""
        out: dict[str, jax.Array] = {k: jnp.asarray(v) for k, v in self.fixed.items()}
        for i, f in enumerate(self.free):
            out[f] = theta_free[i]
        return out

    def clip_inside(self, theta: np.ndarray, margin: float = 1e-6) -> np.ndarray:
        """Pull values strictly inside finite bounds (for random multi-start points)."""
        theta = np.array(theta, dtype=float)
        for i in range(self.n_free):
            lo, hi = self.lo[i], self.hi[i]
            width = hi - lo if math.isfinite(hi - lo) else max(abs(theta[i]), 1.0)
            if math.isfinite(lo):
                theta[i] = max(theta[i], lo + margin * width)
            if math.isfinite(hi):
                theta[i] = min(theta[i], hi - margin * width)
        return theta
