"""Closed-loop simulator: ``lax.scan`` over control periods, RK4 substeps inside.

The controller runs every ``dt_control`` seconds (400 Hz default) and its
current command is held (zero-order hold) while the plant is integrated with
``n_substeps`` fixed RK4 steps (5 -> 2 kHz default). The same pure function is
``vmap``-able over roads, parameters and controller gains.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench._validate import ParameterError

__all__ = [
    "SimulationDiverged",
    "Trajectory",
    "TrueStateObserver",
    "closed_loop",
    "rk4_step",
    "simulate",
]

STATE_LIMIT = 1e3  # |state| beyond this is taken as divergence (m, m/s, A)


class SimulationDiverged(RuntimeError):
    """The integration blew up; the message names the time and the state."""


class Trajectory(NamedTuple):
    """Closed-loop result sampled at the control instants ``t`` [s]."""

    t: jax.Array
    states: jax.Array  # (n_steps, n_states), state at the start of each period
    commands: jax.Array  # current command held over each period [A]
    signals: dict[str, jax.Array]


class TrueStateObserver(eqx.Module):
    """Observer that hands the controller the true plant signals."""

    def init(self, plant, params) -> Any:
        return ()

    def step(self, state, plant, x, xdot, road_value, t, key):
        return state, plant.observe(x, xdot)


def rk4_step(rhs, x, u, road, params, t, h):
    """One classical Runge-Kutta step of ``x' = rhs(x, u, road(t), params)``."""
    r0, r1, r2 = road(t), road(t + 0.5 * h), road(t + h)
    k1 = rhs(x, u, r0, params)
    k2 = rhs(x + 0.5 * h * k1, u, r1, params)
    k3 = rhs(x + 0.5 * h * k2, u, r1, params)
    k4 = rhs(x + h * k3, u, r2, params)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def closed_loop(
    plant,
    params,
    controller,
    road,
    *,
    n_steps: int,
    dt_control: float,
    n_substeps: int,
    x0: jax.Array | None = None,
    observer=None,
    key: jax.Array | None = None,
) -> Trajectory:
    """Pure closed loop (traceable; no divergence check). See :func:`simulate`."""
    observer = TrueStateObserver() if observer is None else observer
    key = jax.random.PRNGKey(0) if key is None else key
    x0 = plant.initial_state(params) if x0 is None else x0
    h = dt_control / n_substeps

    def period(carry, k):
        x, u_prev, c_state, o_state = carry
        t = k * dt_control
        r = road(t)
        xdot = plant.rhs(x, u_prev, r, params)
        o_state, obs = observer.step(o_state, plant, x, xdot, r, t, jax.random.fold_in(key, k))
        c_state, u = controller.step(c_state, obs)
        u = jnp.asarray(u, dtype=x.dtype)
        sig = plant.signals(x, xdot, r, params)
        xn = x
        for j in range(n_substeps):
            xn = rk4_step(plant.rhs, xn, u, road, params, t + j * h, h)
        return (xn, u, c_state, o_state), (x, u, sig)

    u0 = jnp.asarray(plant.initial_command(params), dtype=x0.dtype)
    carry0 = (x0, u0, controller.init(), observer.init(plant, params))
    _, (xs, us, sigs) = jax.lax.scan(period, carry0, jnp.arange(n_steps))
    t = jnp.arange(n_steps) * dt_control
    return Trajectory(t, xs, us, sigs)


@eqx.filter_jit
def _jitted_loop(plant, params, controller, road, x0, observer, key, n_steps, dt_control, n_sub):
    return closed_loop(
        plant,
        params,
        controller,
        road,
        n_steps=n_steps,
        dt_control=dt_control,
        n_substeps=n_sub,
        x0=x0,
        observer=observer,
        key=key,
    )


def _as_arrays(tree):
    """Turn Python-float leaves into arrays so values are traced, not baked in."""
    return jax.tree_util.tree_map(
        lambda v: jnp.asarray(v) if isinstance(v, float | int | np.ndarray) else v, tree
    )


def check_finite(traj: Trajectory, limit: float = STATE_LIMIT) -> None:
    """Raise :class:`SimulationDiverged` at the first non-finite or huge state."""
    xs = np.asarray(traj.states)
    flat = xs.reshape(xs.shape[0], -1)
    bad = ~np.isfinite(flat).all(axis=1) | (np.abs(np.nan_to_num(flat, nan=np.inf)) > limit).any(
        axis=1
    )
    for s in traj.signals.values():
        bad |= ~np.isfinite(np.asarray(s).reshape(xs.shape[0], -1)).all(axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        t = float(np.asarray(traj.t)[i])
        raise SimulationDiverged(
            f"simulation diverged at t = {t:.6g} s (control step {i}); state = "
            f"{np.array2string(flat[i], precision=4)}; previous state = "
            f"{np.array2string(flat[max(i - 1, 0)], precision=4)}"
        )


def simulate(
    plant,
    params,
    controller,
    road,
    duration: float,
    *,
    dt_control: float = 1.0 / 400.0,
    n_substeps: int = 5,
    x0: jax.Array | None = None,
    observer=None,
    key: jax.Array | None = None,
) -> Trajectory:
    """Run a closed loop for ``duration`` seconds and check it stayed finite.

    Parameters
    ----------
    plant : a plant module (``rhs(x, u, road, params)``, ``observe``, ``signals``).
    params : the plant's parameter pytree.
    controller : module with ``init()`` / ``step(state, obs)``.
    road : callable ``road(t)`` giving the road displacement(s) [m].
    duration : simulated time [s]; dt_control : control period [s];
    n_substeps : RK4 steps per control period.

    Raises
    ------
    SimulationDiverged
        If any state becomes non-finite or exceeds ``STATE_LIMIT``.
    """
    if not (isinstance(duration, int | float) and math.isfinite(duration) and duration > 0):
        raise ParameterError(f"duration = {duration!r} s must be > 0")
    if not (dt_control > 0 and math.isfinite(dt_control)):
        raise ParameterError(f"dt_control = {dt_control!r} s must be > 0")
    if not (isinstance(n_substeps, int) and n_substeps >= 1):
        raise ParameterError(f"n_substeps = {n_substeps!r} must be an integer >= 1")
    n_steps = round(duration / dt_control)
    key = jax.random.PRNGKey(0) if key is None else key
    traj = _jitted_loop(
        plant,
        _as_arrays(params),
        _as_arrays(controller),
        _as_arrays(road),
        x0,
        observer,
        key,
        n_steps,
        float(dt_control),
        n_substeps,
    )
    check_finite(traj)
    return traj
