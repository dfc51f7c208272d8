"""Closed-loop simulator: ``lax.scan`` over control periods, RK4 substeps inside.

The controller runs every ``dt_control`` seconds (400 Hz default) and its
current command is held (zero-order hold) while the plant is integrated with
``n_substeps`` fixed RK4 steps (5 -> 2 kHz default). The same pure function is
``vmap``-able over roads, parameters and controller gains.

Speed: the road is evaluated once per period at all RK4 stage times (one
vectorised call), the substeps are an inner loop (flat compile time), the named
output signals are computed after the scan from the stored states (vectorised
over time, not inside the loop), and the divergence check runs inside the
compiled function so that only one integer comes back to the host. With the
XLA setting of :mod:`workbench._xla_flags` the loop compiles to one kernel
instead of ~50 runtime dispatches per control period.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import workbench._xla_flags  # noqa: F401  (must precede the first JAX computation)
from workbench.validate import ParameterError

__all__ = [
    "SimulationDiverged",
    "Trajectory",
    "TrueStateObserver",
    "closed_loop",
    "rk4_step",
    "simulate",
]

STATE_LIMIT = 1e3  # |state| beyond this is taken as divergence (m, m/s, A)
SUBSTEP_UNROLL = 1  # unrolling substeps: no faster, reverse mode compiles ~10x slower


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


def _rk4(rhs, x, u, r0, r1, r2, params, h):
    """Classical RK4 step with the road already sampled at t, t + h/2 and t + h."""
    k1 = rhs(x, u, r0, params)
    k2 = rhs(x + 0.5 * h * k1, u, r1, params)
    k3 = rhs(x + 0.5 * h * k2, u, r1, params)
    k4 = rhs(x + h * k3, u, r2, params)
    return x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_step(rhs, x, u, road, params, t, h):
    """One classical Runge-Kutta step of ``x' = rhs(x, u, road(t), params)``."""
    return _rk4(rhs, x, u, road(t), road(t + 0.5 * h), road(t + h), params, h)


def _stage_times(t: jax.Array, dt_control: float, n_substeps: int) -> jax.Array:
    """Road sample times of the RK4 stages of one period, shape ``(n_substeps, 3)`` [s].

    Row ``j`` is ``(t_j, t_j + h/2, t_j + h)`` with ``t_j = t + j h``, rounded exactly
    as :func:`rk4_step` rounds them, so both paths see identical road values.
    """
    h = dt_control / n_substeps
    t_j = t + jnp.asarray([j * h for j in range(n_substeps)])
    return jnp.stack([t_j, t_j + 0.5 * h, t_j + h], axis=-1)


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
    road_at = jax.vmap(road)

    def period(carry, k):
        x, u_prev, c_state, o_state = carry
        t = k * dt_control
        rs = jax.vmap(road_at)(_stage_times(t, dt_control, n_substeps))  # (n_substeps, 3, ...)
        r = rs[0, 0]  # road at t (first stage of the first substep)
        xdot = plant.rhs(x, u_prev, r, params)
        o_state, obs = observer.step(o_state, plant, x, xdot, r, t, jax.random.fold_in(key, k))
        c_state, u = controller.step(c_state, obs)
        u = jnp.asarray(u, dtype=x.dtype)

        def substep(xj, r3):
            return _rk4(plant.rhs, xj, u, r3[0], r3[1], r3[2], params, h), None

        # A loop, not an unrolled body: compile time stays flat in n_substeps.
        xn, _ = jax.lax.scan(substep, x, rs, unroll=min(n_substeps, SUBSTEP_UNROLL))
        return (xn, u, c_state, o_state), (x, u)

    u0 = jnp.asarray(plant.initial_command(params), dtype=x0.dtype)
    carry0 = (x0, u0, controller.init(), observer.init(plant, params))
    _, (xs, us) = jax.lax.scan(period, carry0, jnp.arange(n_steps))
    t = jnp.arange(n_steps) * dt_control
    # Signals need no loop: x, the command held before each instant and the road
    # there determine them (the same rhs call the observer saw).
    r_t = road_at(t)
    u_prev = jnp.concatenate([u0[None], us[:-1]])
    xdots = jax.vmap(plant.rhs, in_axes=(0, 0, 0, None))(xs, u_prev, r_t, params)
    sigs = jax.vmap(plant.signals, in_axes=(0, 0, 0, None))(xs, xdots, r_t, params)
    return Trajectory(t, xs, us, sigs)


def first_bad_step(traj: Trajectory, limit: float = STATE_LIMIT) -> jax.Array:
    """Index of the first control step with a non-finite or huge state or signal, else -1."""
    n = traj.states.shape[0]
    flat = traj.states.reshape(n, -1)
    bad = ~jnp.all(jnp.isfinite(flat), axis=1) | jnp.any(~(jnp.abs(flat) <= limit), axis=1)
    for s in traj.signals.values():
        bad = bad | ~jnp.all(jnp.isfinite(s.reshape(n, -1)), axis=1)
    return jnp.where(jnp.any(bad), jnp.argmax(bad), -1)


@functools.partial(jax.jit, static_argnums=(1, 2, 3, 4))
def _jitted_loop(dynamic, static, n_steps, dt_control, n_sub):
    plant, params, controller, road, x0, observer, key = eqx.combine(dynamic, static)
    traj = closed_loop(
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
    return traj, first_bad_step(traj)


def _raise_diverged(traj: Trajectory, i: int) -> None:
    flat = np.asarray(traj.states).reshape(traj.states.shape[0], -1)
    t = float(np.asarray(traj.t)[i])
    raise SimulationDiverged(
        f"simulation diverged at t = {t:.6g} s (control step {i}); state = "
        f"{np.array2string(flat[i], precision=4)}; previous state = "
        f"{np.array2string(flat[max(i - 1, 0)], precision=4)}"
    )


def check_finite(traj: Trajectory, limit: float = STATE_LIMIT) -> None:
    """Raise :class:`SimulationDiverged` at the first non-finite or huge state."""
    i = int(first_bad_step(traj, limit))
    if i >= 0:
        _raise_diverged(traj, i)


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
    if not (isinstance(dt_control, int | float) and math.isfinite(dt_control) and dt_control > 0):
        raise ParameterError(f"dt_control = {dt_control!r} s must be > 0")
    if not (isinstance(n_substeps, int) and not isinstance(n_substeps, bool) and n_substeps >= 1):
        raise ParameterError(f"n_substeps = {n_substeps!r} must be an integer >= 1")
    n_steps = round(duration / dt_control)
    if n_steps < 1:
        raise ParameterError(
            f"duration = {duration!r} s is shorter than one control period dt_control = "
            f"{dt_control!r} s"
        )
    # Numbers (Python or array) are traced, so new values reuse the compiled loop; anything
    # else (static fields, callables) is part of the cache key. jax.jit converts Python
    # scalars itself, far faster than converting every leaf here.
    dynamic, static = eqx.partition(
        (plant, params, controller, road, x0, observer, key), eqx.is_array_like
    )
    traj, bad = _jitted_loop(dynamic, static, n_steps, float(dt_control), n_substeps)
    i = int(bad)
    if i >= 0:
        _raise_diverged(traj, i)
    return traj
