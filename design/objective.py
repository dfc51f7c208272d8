"""The control objective shared by the MPCs, the offline bound and the benchmark.

``J = mean_k sum_i w_i y_i(t_k)^2``: the mean over the control instants ``t_k`` of a
weighted sum of squared outputs ``y_i``, named as the plant's signals and linear
outputs (``body_acc`` [m/s^2], ``suspension_travel`` [m], ``tyre_load`` [N], on the
full vehicle also ``pitch_acc``, ``roll_acc`` [rad/s^2], ``pitch``, ``roll`` [rad]); a
vector output (one entry per corner) counts every entry. With ``{"body_acc": 1}`` the
cost is the mean square body acceleration, the comfort-only objective of the bound of
Poussot-Vassal et al. (2010). The weights carry the units: ``w_i`` in 1/(unit of y_i)^2,
so J is dimensionless.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

import jax.numpy as jnp

from workbench.validate import ParameterError

__all__ = ["COMFORT", "check_weights", "objective"]

COMFORT = {"body_acc": 1.0}  # J = mean square body acceleration [(m/s^2)^2]


def check_weights(weights: Mapping[str, Any], names: tuple[str, ...], where: str = "weights"):
    """The weights as ``{name: float}``; each must name an output in ``names`` (bases of
    vector outputs, ``tyre_load`` for ``tyre_load[0]``...) and be a finite number >= 0,
    and at least one must be > 0.

    Raises
    ------
    ParameterError
        Naming ``where``, the key, the value and what is allowed.
    """
    bases = sorted({n.split("[")[0] for n in names})
    out: dict[str, float] = {}
    for key, value in weights.items():
        if key not in bases:
            raise ParameterError(f"{where}: {key!r} names no output; allowed: {', '.join(bases)}")
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        if not (ok and math.isfinite(value) and value >= 0):
            raise ParameterError(f"{where}: {key} = {value!r} must be a finite number >= 0")
        out[key] = float(value)
    if not any(v > 0 for v in out.values()):
        raise ParameterError(f"{where}: every weight is zero; give at least one > 0")
    return out


def objective(signals: Mapping[str, Any], weights: Mapping[str, float]) -> jnp.ndarray:
    """``J`` of one run from its signals (arrays with time on the first axis; traceable,
    differentiable)."""
    total = 0.0
    for name, w in weights.items():
        if w == 0:
            continue
        y = jnp.asarray(signals[name])
        sq = jnp.reshape(y, (y.shape[0], -1)) ** 2
        total = total + w * jnp.mean(jnp.sum(sq, axis=1))
    return jnp.asarray(total)
