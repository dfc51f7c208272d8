"""The host loop: closed loops with controllers that cannot be traced by JAX.

Solver-based controllers (OSQP, DAQP, CasADi/IPOPT) run in Python on NumPy arrays, so
they cannot sit inside :func:`workbench.simulate.simulate`'s ``lax.scan``. The host
loop steps the same plant with the same jitted code: one compiled call per control
period integrates the plant over the period (the RK4 substeps of the scan, the road
sampled at the same stage times) and returns the observation at the next instant; the
controller is called in Python between them. A traceable controller is jitted and gives
the same trajectory as the scan (``tests/test_host_loop.py``).

Interfaces
----------
:class:`HostController`: ``init(plant, params) -> state``, ``step(state, obs, ctx) ->
(state, currents)`` with NumPy arrays in ``obs`` (for ``observation = "state"`` a
:class:`workbench.simulate.StateObs`) and ``ctx`` (a
:class:`workbench.simulate.ControlContext` with ``t`` a float and ``preview`` an array);
``stats(state) -> dict`` the run's counters (fallbacks to the safe law, solver
iterations), reported with the run. The wall time of every controller step is measured.
"""

from __future__ import annotations

import abc
import functools
import time
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench.paper import SECTION51_SENSORS
from workbench.simulate import (
    INTEGRATION_RATE_HZ,
    ControlContext,
    LoopTiming,
    Trajectory,
    TrueStateObserver,
    advance,
    check_memory,
    check_road_length,
    diverged_error,
    loop_timing,
    preview_seconds,
    road_reference,
    stage_times,
    state_limits,
    warn_if_not_x64,
)
from workbench.validate import ParameterError

__all__ = [
    "HostController",
    "HostRun",
    "is_traceable",
    "simulate_host",
    "skyhook_fallback",
]


class HostController(abc.ABC):
    """Interface of a controller that runs on the host (NumPy and solver calls).

    Subclasses are immutable settings; whatever changes during a run (solver
    workspaces, warm starts, counters) lives in the state that :meth:`init` returns.
    """

    traceable: ClassVar[bool] = False
    # What it reads, as for workbench.controllers.Controller: "signals" or "state".
    observation: ClassVar[str] = "state"
    preview_steps: int = 0

    def init(self, plant: Any, params: Any) -> Any:
        return {}

    @abc.abstractmethod
    def step(self, state: Any, obs: Any, ctx: ControlContext):
        """One control period: the new state and the current command(s) [A] (NumPy)."""

    def stats(self, state: Any) -> dict[str, float]:
        """Counters of the run so far (``fallbacks``: steps that used the safe law)."""
        return {}


def is_traceable(controller: Any) -> bool:
    """Whether ``controller`` runs inside the jitted loop (every
    :class:`workbench.controllers.Controller`) or needs :func:`simulate_host`."""
    return bool(getattr(controller, "traceable", True))


def skyhook_fallback(plant, params, x, road, i_min: float, i_max: float) -> np.ndarray:
    """The safe law of the solver-based controllers: on/off sky-hook, eq. (4), from the
    plant state (``I_max`` where ``v_s (v_s - v_u) >= 0``, else ``I_min``), one current
    per damper."""
    obs = _observe_jit(plant, params, jnp.asarray(x), jnp.asarray(road))
    v_s, v_u = np.asarray(obs.v_s), np.asarray(obs.v_u)
    return np.where(v_s * (v_s - v_u) >= 0.0, i_max, i_min).astype(float)


@eqx.filter_jit
def _observe_jit(plant, params, x, road):
    xdot = jnp.zeros_like(x)  # velocities are states: the sky-hook needs no xdot
    return plant.observe(x, xdot, plant.road_array(road), params)


class HostRun(NamedTuple):
    """A host-loop run: the trajectory, the controller's wall time per call [s] and its
    counters (:meth:`HostController.stats`)."""

    trajectory: Trajectory
    step_time_s: np.ndarray
    stats: dict[str, float]


def _input_shape(plant) -> tuple[int, ...]:
    names = getattr(plant, "input_names", ("current",))
    return () if len(names) == 1 else (len(names),)


@functools.lru_cache(maxsize=32)
def _period_fn(static, timing: LoopTiming):
    """Jitted ``(dynamic, x, u, o_state, k) -> (x_next, o_state, obs, xdot, r)``: the
    RK4 substeps of sample period ``k`` (road at the scan's stage times), then the
    observer at sample ``k + 1``. Cached per static part, so runs reuse it."""

    def advance_k(dynamic, x, u, k):
        plant, params, road, _, _ = eqx.combine(dynamic, static)
        h = timing.dt / timing.n_substeps
        rs = jax.vmap(jax.vmap(road))(stage_times(k * timing.dt, timing.dt, timing.n_substeps))
        return advance(plant, params, x, u, rs, h)

    def sample(dynamic, x, u_prev, o_state, k):
        plant, params, road, observer, key = eqx.combine(dynamic, static)
        t = k * timing.dt
        r = jax.vmap(jax.vmap(road))(stage_times(t, timing.dt, timing.n_substeps))[0, 0]
        xdot = plant.rhs(x, u_prev, r, params)
        o_state, obs = observer.step(o_state, plant, x, xdot, r, t, jax.random.fold_in(key, k))
        return o_state, obs, r

    def period(dynamic, x, u, o_state, k):
        xn = advance_k(dynamic, x, u, k)
        o_state, obs, r = sample(dynamic, xn, u, o_state, k + 1)
        return xn, o_state, obs, r

    return jax.jit(sample), jax.jit(period)


@functools.lru_cache(maxsize=32)
def _signals_fn(static):
    def signals(dynamic, xs, us, u0, t):
        plant, params, road, _, _ = eqx.combine(dynamic, static)
        r_t = jax.vmap(road)(t)
        u_prev = jnp.concatenate([u0[None], us[:-1]])
        xdots = jax.vmap(plant.rhs, in_axes=(0, 0, 0, None))(xs, u_prev, r_t, params)
        sigs = jax.vmap(plant.signals, in_axes=(0, 0, 0, None))(xs, xdots, r_t, params)
        ref = road_reference(plant, params, road, t)
        return sigs, ref

    return jax.jit(signals)


def _preview_values(road, t_next: np.ndarray, n: int, on: bool, shape) -> np.ndarray:
    if n == 0:
        return np.zeros((0, *shape))
    if not on:
        return np.zeros((n, *shape))
    return np.asarray(_road_at(road, jnp.asarray(t_next)))


@eqx.filter_jit
def _road_at(road, ts):
    return jax.vmap(road)(ts)


def simulate_host(
    plant,
    params,
    controller,
    road,
    duration_s: float,
    *,
    control_rate_hz: float = SECTION51_SENSORS["rate_hz"],
    integration_rate_hz: float = INTEGRATION_RATE_HZ,
    observer=None,
    key: jax.Array | None = None,
    x0: jax.Array | None = None,
    preview: bool = True,
) -> HostRun:
    """Run a closed loop with the controller called from Python every control period.

    The arguments are those of :func:`workbench.simulate.simulate`; ``controller`` is a
    :class:`HostController` or any traceable controller (jitted here). The plant, the
    road, the observer and the divergence check are the simulator's.

    Returns
    -------
    HostRun : the trajectory (as :func:`workbench.simulate.simulate` returns it), the
        wall time [s] of each controller call and the controller's counters.

    Raises
    ------
    SimulationDiverged
        At the first control step whose state is non-finite or beyond
        :meth:`Plant.state_limits`; the run stops there.
    ParameterError
        For rates and durations that do not fit, or a command of the wrong shape.
    """
    timing = loop_timing(duration_s, control_rate_hz, integration_rate_hz, observer)
    warn_if_not_x64()
    check_road_length(road, duration_s, preview_seconds(controller, control_rate_hz, preview))
    check_memory(plant, params, timing.n_steps)
    observer = TrueStateObserver() if observer is None else observer
    key = jax.random.PRNGKey(0) if key is None else key
    if getattr(observer, "prepare", None) is not None:
        observer = observer.prepare(jax.random.fold_in(key, 0x5E45), timing.n_steps)
    r0 = road(0.0)
    x = plant.initial_state(params, r0) if x0 is None else jnp.asarray(x0, dtype=float)
    if x.shape != (plant.n_states,):
        raise ParameterError(
            f"x0 has shape {x.shape}; {type(plant).__name__} expects ({plant.n_states},)"
        )
    dynamic, static = eqx.partition((plant, params, road, observer, key), eqx.is_array_like)
    sample, period = _period_fn(static, timing)
    traceable = is_traceable(controller)
    c_step = eqx.filter_jit(controller.step) if traceable else controller.step
    shape = _input_shape(plant)
    n_preview = int(getattr(controller, "preview_steps", 0))
    road_shape = np.shape(np.asarray(r0))

    u0 = jnp.asarray(plant.initial_command(params), dtype=x.dtype)
    c_state = controller.init(plant, params)
    o_state = observer.init(plant, params)
    n = timing.n_steps
    limits = state_limits(plant)
    xs = np.full((n, plant.n_states), np.nan)  # rows after a blow-up stay NaN
    us = np.full((n, *shape), np.nan)
    times = np.empty(n // timing.hold + 1)
    n_calls = 0
    u_held = np.broadcast_to(np.asarray(u0), shape).astype(float)
    o_state, obs, _ = sample(dynamic, x, u0, o_state, 0)
    for k in range(n):
        x_np = np.asarray(x)
        xs[k] = x_np
        if not np.all(np.isfinite(x_np)):
            break
        t = k * timing.dt
        if k % timing.hold == 0:
            t_next = t + timing.control_dt * np.arange(1, n_preview + 1)
            pv = _preview_values(road, t_next, n_preview, preview, road_shape)
            if traceable:  # arrays, not Python floats: a float would be a static argument
                ctx, obs_in = ControlContext(np.asarray(t), pv), obs
            else:
                ctx, obs_in = ControlContext(t, pv), jax.tree_util.tree_map(np.asarray, obs)
            start = time.perf_counter()
            c_state, u = c_step(c_state, obs_in, ctx)
            u = np.asarray(u, dtype=float)
            times[n_calls] = time.perf_counter() - start
            n_calls += 1
            if np.broadcast_shapes(u.shape, shape) != shape:
                raise ParameterError(
                    f"the controller's command has shape {u.shape}; the plant expects "
                    f"{shape} (one current per damper) from {type(controller).__name__}.step"
                )
            u_held = np.broadcast_to(u, shape).astype(float)
        us[k] = u_held
        x, o_state, obs, _ = period(dynamic, x, jnp.asarray(u_held), o_state, k)
    t_all = jnp.arange(n) * timing.dt
    sigs, ref = _signals_fn(static)(dynamic, jnp.asarray(xs), jnp.asarray(us), u0, t_all)
    traj = Trajectory(t_all, jnp.asarray(xs), jnp.asarray(us), sigs)
    dev = np.abs(xs - np.asarray(ref))
    bad = ~np.all(np.isfinite(dev), axis=1) | np.any(~(dev <= limits), axis=1)
    for s in sigs.values():
        bad |= ~np.all(np.isfinite(np.asarray(s).reshape(n, -1)), axis=1)
    if bad.any():
        i = int(np.argmax(bad))
        raise diverged_error(
            i * timing.dt, i, xs[i], xs[max(i - 1, 0)], plant, reference=np.asarray(ref)[i]
        )
    stats = controller.stats(c_state) if hasattr(controller, "stats") else {}
    return HostRun(traj, times[:n_calls], dict(stats))
