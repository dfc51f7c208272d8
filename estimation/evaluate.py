"""Running observers in and after the closed loop, and their estimation errors.

:func:`replay_observer` re-runs an observer over a recorded trajectory with the
keys :func:`workbench.simulate.closed_loop` used, so it reproduces the estimates
the controller saw (or what another estimator would have seen on the same motion
and the same sensor noise).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench.batch import Batched, run_batch
from workbench.metrics import rms
from workbench.paper import SECTION51_SENSORS
from workbench.quarter_car import QuarterCar, QuarterCarParams
from workbench.roads import SampledRoad
from workbench.simulate import Trajectory
from workbench.validate import ParameterError

__all__ = [
    "check_observer_rate",
    "estimation_errors",
    "replay_batch",
    "replay_observer",
    "run_observed_batch",
    "true_quarter_car_signals",
]


def check_observer_rate(observer, control_rate_hz: float) -> None:
    """Raise :class:`ParameterError` if the observer's sensor rate is not the control rate."""
    rate = getattr(observer, "rate_hz", None)
    if rate is None:
        return
    if abs(float(rate) - float(control_rate_hz)) > 1e-9 * float(control_rate_hz):
        raise ParameterError(
            f"observer sensor rate {float(rate):g} Hz does not match control_rate_hz = "
            f"{float(control_rate_hz):g} Hz (the observer is sampled once per control period); "
            f"allowed: {float(control_rate_hz):g} Hz"
        )


def _replay_impl(observer, plant, params, states, commands, road, key, dt_control):
    u0 = jnp.asarray(plant.initial_command(params), dtype=states.dtype)
    u_prev = jnp.concatenate([u0[None], commands[:-1]])
    detail = hasattr(observer, "step_detail")

    def step(o_state, inp):
        k, x, u = inp
        t = k * dt_control
        r = road(t)
        xdot = plant.rhs(x, u, r, params)
        sub = jax.random.fold_in(key, k)
        if detail:
            o_state, obs, info = observer.step_detail(o_state, plant, x, xdot, r, t, sub)
        else:
            o_state, obs = observer.step(o_state, plant, x, xdot, r, t, sub)
            info = {}
        return o_state, (obs, info)

    o0 = observer.init(plant, params)
    ks = jnp.arange(states.shape[0])
    _, (obs, info) = jax.lax.scan(step, o0, (ks, states, u_prev))
    return obs, info


_replay = eqx.filter_jit(_replay_impl)


def replay_observer(observer, plant, params, traj: Trajectory, road, key, dt_control: float):
    """Observer outputs along a recorded (single) trajectory: ``(obs, info)`` stacked in time.

    ``key`` and ``dt_control`` must be those of the closed loop that made ``traj``.
    """
    check_observer_rate(observer, 1.0 / dt_control)
    return _replay(
        observer, plant, params, traj.states, traj.commands, road, key, float(dt_control)
    )


@eqx.filter_jit
def _replay_batch(observer, plant, params, states, commands, values, dt_road, seeds, dt_control):
    def one(x, u, v, seed):
        return _replay_impl(
            observer.with_seed(seed),
            plant,
            params,
            x,
            u,
            SampledRoad(v, dt_road),
            jax.random.PRNGKey(0),
            dt_control,
        )

    return jax.vmap(one)(states, commands, values, seeds)


def replay_batch(
    observer,
    params,
    traj: Trajectory,
    roads: SampledRoad,
    sensor_seeds,
    control_rate_hz: float = SECTION51_SENSORS["rate_hz"],
):
    """:func:`replay_observer` over a batch made by :func:`run_observed_batch`.

    Run ``i`` replays ``observer.with_seed(sensor_seeds[i])`` on road ``i``; returns
    ``(obs, info)`` with leading axes (batch, time).
    """
    check_observer_rate(observer, control_rate_hz)
    to_arr = lambda t: jax.tree_util.tree_map(  # noqa: E731
        lambda v: jnp.asarray(v) if isinstance(v, float | int) else v, t
    )
    return _replay_batch(
        observer,
        QuarterCar(),
        to_arr(params),
        traj.states,
        traj.commands,
        roads.values,
        roads.dt,
        jnp.asarray(sensor_seeds, dtype=jnp.uint32),
        1.0 / control_rate_hz,
    )


def _seeded(observer, seeds):
    """``observer.with_seed`` over all ``seeds`` as one :class:`Batched` observer: the
    leaves that the seed replaces are batched, every other leaf stays shared."""
    tree = observer.with_seed(seeds)
    axes = jax.tree_util.tree_map(lambda new, old: None if new is old else 0, tree, observer)
    return Batched(tree, axes)


def run_observed_batch(
    params: QuarterCarParams,
    controller,
    roads: SampledRoad,
    sensor_seeds,
    duration: float,
    *,
    observer=None,
    control_rate_hz: float = SECTION51_SENSORS["rate_hz"],
    substeps: int = 5,
    labels=None,
) -> Trajectory:
    """Quarter-car closed loops over a batch of roads, each with its own sensor noise.

    Run ``i`` uses ``observer.with_seed(sensor_seeds[i])`` and the loop key
    ``PRNGKey(0)``. The car starts at rest on each road's first height; ``observer``
    ``None`` feeds the controller the true states; ``labels`` name the runs in the error
    of a run that blows up (see :func:`workbench.batch.run_batch`). Raises
    :class:`ParameterError` when the observer's sensor rate is not ``control_rate_hz``
    and :class:`workbench.simulate.SimulationDiverged` when a run blows up.
    """
    if observer is not None:
        check_observer_rate(observer, control_rate_hz)
    to_arr = lambda t: jax.tree_util.tree_map(  # noqa: E731
        lambda v: jnp.asarray(v) if isinstance(v, float | int) else v, t
    )
    seeds = jnp.asarray(sensor_seeds, dtype=jnp.uint32)
    rate = float(control_rate_hz)
    traj = run_batch(
        QuarterCar(),
        to_arr(params),
        to_arr(controller),
        [SampledRoad(v, roads.dt) for v in roads.values],
        duration_s=float(duration),
        control_rate_hz=rate,
        integration_rate_hz=rate * substeps,
        observers=_seeded(observer, seeds) if hasattr(observer, "with_seed") else observer,
        labels=labels,
    )
    return traj


def true_quarter_car_signals(states) -> dict[str, np.ndarray]:
    """The estimated quantities' true values from plant states ``(..., 6)``."""
    s = np.asarray(states)
    return {
        "relative_velocity": s[..., 2] - s[..., 3],
        "body_velocity": s[..., 2],
        "wheel_velocity": s[..., 3],
        "suspension_travel": s[..., 0] - s[..., 1],
    }


def estimation_errors(obs, states, *, skip: int = 0) -> dict[str, float]:
    """RMS errors [SI] of an observer's outputs against the truth, after ``skip`` samples.

    Also the truth's RMS (``rms_true_*``) and the error relative to it (``rel_err_*``).
    """
    truth = true_quarter_car_signals(states)
    est = {
        "relative_velocity": np.asarray(obs.v_s) - np.asarray(obs.v_u),
        "body_velocity": np.asarray(obs.v_s),
        "wheel_velocity": np.asarray(obs.v_u),
        "suspension_travel": np.asarray(obs.x_rel),
    }
    out = {}
    for name, true in truth.items():
        e = (est[name] - true)[..., skip:]
        tr = true[..., skip:]
        out[f"rms_err_{name}"] = rms(e)
        out[f"rms_true_{name}"] = rms(tr)
        out[f"rel_err_{name}"] = rms(e) / rms(tr)
    return out
