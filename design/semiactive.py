"""The semi-active force model: what force a damper can give now, and the current for it.

The force of every damper of the workbench's plants (eq. 1-3) is affine in its coil
current ``I`` at a given state: ``F = F_0 + I (c_1 v + k_1 x + alpha_1 z)``. So at a
plant state ``x`` the force a damper can give lies between its forces at ``I_min``
and ``I_max``, and a desired force maps back to one current by the same affine law,
clipped to ``[I_min, I_max]``. Both are computed through :meth:`Plant.damper_force`
with the coil-current states replaced, so they hold for any plant whose coil states
are named ``i_coil*``.

Coil lag: the interval is that of the *current in the coil* (the state ``i_coil``),
which the command reaches through the first-order lag ``tau_coil`` (eq. 3's current
is the lagged one). The controllers of :mod:`design` command the current that gives
the desired force at once (quasi-static): the lag delays it by ``tau_coil``, as it
delays every controller of the paper.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from workbench.validate import ParameterError

__all__ = ["ForceInterval", "coil_state_indices", "current_for_force", "force_interval"]


class ForceInterval(NamedTuple):
    """Forces [N] of each damper at the two current limits, and their order.

    ``at_i_min``/``at_i_max`` are the forces with the coil at ``I_min``/``I_max``;
    ``lo``/``hi`` the smaller and larger of the two (the feasible interval). Each has
    the shape of the plant's command (a scalar for one damper).
    """

    at_i_min: jax.Array
    at_i_max: jax.Array
    lo: jax.Array
    hi: jax.Array


def coil_state_indices(plant) -> tuple[int, ...]:
    """Positions of the coil-current states (``i_coil``, ``i_coil_fl``, ...) in ``x``."""
    idx = tuple(i for i, n in enumerate(plant.state_names) if n.startswith("i_coil"))
    if len(idx) != len(plant.input_names):
        raise ParameterError(
            f"{type(plant).__name__} has {len(idx)} coil-current states (named i_coil*) for "
            f"{len(plant.input_names)} dampers; the force model needs one per damper"
        )
    return idx


def _limits(params) -> tuple[jax.Array, jax.Array]:
    damper = params.damper
    return jnp.asarray(damper.i_min, dtype=float), jnp.asarray(damper.i_max, dtype=float)


def _force_at(plant, params, x, current) -> jax.Array:
    idx = jnp.asarray(coil_state_indices(plant))
    xc = jnp.asarray(x, dtype=float).at[idx].set(jnp.broadcast_to(current, idx.shape))
    # the shape of the plant's command: a scalar for one damper
    return jnp.reshape(plant.damper_force(xc, params), () if idx.size == 1 else idx.shape)


def force_interval(plant, params, x: jax.Array) -> ForceInterval:
    """The forces each damper can give at state ``x`` [N] (traceable).

    Parameters
    ----------
    plant : a :class:`workbench.plant.Plant` with one ``i_coil*`` state per damper.
    params : its parameters; the current limits are ``params.damper.i_min``/``i_max``.
    x : the plant state (its coil states are ignored: they are set to each limit).
    """
    i_min, i_max = _limits(params)
    f0 = _force_at(plant, params, x, i_min)
    f1 = _force_at(plant, params, x, i_max)
    return ForceInterval(f0, f1, jnp.minimum(f0, f1), jnp.maximum(f0, f1))


def current_for_force(plant, params, x: jax.Array, force: jax.Array) -> jax.Array:
    """The current [A] that brings each damper's force at state ``x`` closest to
    ``force`` [N]: the affine law solved for ``I`` and clipped to ``[I_min, I_max]``.

    Where the force does not depend on the current (zero relative velocity, stroke and
    hysteretic state) any current gives the same force; ``I_min`` is returned. The
    shape is that of the plant's command (scalar for one damper).
    """
    i_min, i_max = _limits(params)
    fi = force_interval(plant, params, x)
    span = jnp.where(i_max > i_min, i_max - i_min, 1.0)
    slope = jnp.where(i_max > i_min, (fi.at_i_max - fi.at_i_min) / span, 0.0)
    f = jnp.broadcast_to(jnp.asarray(force, dtype=float), jnp.shape(fi.at_i_min))
    flat = jnp.abs(slope) <= 1e-12 * (1.0 + jnp.abs(fi.at_i_min))
    safe = jnp.where(flat, 1.0, slope)
    current = jnp.clip(i_min + (f - fi.at_i_min) / safe, i_min, i_max)
    return jnp.where(flat, i_min, current)
