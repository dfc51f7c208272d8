"""The one closed-loop simulator, for every plant: ``lax.scan`` with RK4 substeps inside.

Three rates, in Hz: the plant is integrated by fixed RK4 steps at
``integration_rate_hz`` (2 kHz default); the observer samples its sensors at its own
``rate_hz`` (the control rate when it has none); the controller runs at
``control_rate_hz`` (400 Hz default) and its current command is held (zero-order
hold) in between (:class:`HeldController` when the sensors run faster). The integration
rate must be a whole multiple of the sensor rate, and that of the control rate.

Interfaces (see ``docs/architecture.md``):

- plant: :class:`workbench.plant.Plant`;
- controller: ``init(plant, params) -> state``, ``step(state, obs, ctx) -> (state,
  currents)`` with ``ctx`` a :class:`ControlContext` (time, road preview);
- observer: ``init(plant, params) -> state``, ``step(state, plant, x, xdot, road, t,
  key) -> (state, obs)``, an optional ``rate_hz`` and ``prepare(key, n_samples)``.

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
import inspect
import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import workbench._xla_flags  # noqa: F401  (must precede the first JAX computation)
from workbench.paper import SECTION51_SENSORS
from workbench.validate import ParameterError

__all__ = [
    "INTEGRATION_RATE_HZ",
    "ControlContext",
    "HeldController",
    "LoopTiming",
    "Observer",
    "SimulationDiverged",
    "Trajectory",
    "TrueStateObserver",
    "check_finite",
    "check_rates",
    "closed_loop",
    "diverged_error",
    "first_bad_step",
    "loop_timing",
    "rk4_step",
    "simulate",
]

# Default RK4 rate [Hz]: 5 steps per 400 Hz control period.
INTEGRATION_RATE_HZ = 2000.0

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


class ControlContext(NamedTuple):
    """What a controller knows besides its observation.

    ``t`` [s] is the time of the step; ``preview`` the road ahead, shape
    ``(controller.preview_steps, *road_shape)`` [m], sampled every control period
    from ``t + 1/control_rate_hz`` on (zeros where the run gives no preview).
    """

    t: jax.Array
    preview: jax.Array


class Observer(eqx.Module):
    """Interface of an observer (true state, sensors + estimator, Kalman filter).

    An observer may have a ``rate_hz`` attribute, its sample rate [Hz]; without one
    it runs at the control rate.
    """

    def init(self, plant, params) -> Any:  # pragma: no cover - interface
        raise NotImplementedError

    def step(self, state, plant, x, xdot, road, t, key):  # pragma: no cover - interface
        raise NotImplementedError

    def prepare(self, key: jax.Array, n_samples: int) -> Observer:
        """A copy ready for a run of ``n_samples`` samples (noise tables, ...)."""
        return self


class TrueStateObserver(Observer):
    """Hands the controller the true plant signals (:meth:`Plant.observe`)."""

    def init(self, plant, params) -> Any:
        return params

    def step(self, state, plant, x, xdot, road, t, key):
        return state, plant.observe(x, xdot, road, state)


class HeldController(eqx.Module):
    """Runs ``inner`` every ``hold`` calls and holds its command in between.

    The simulator steps at the sensor rate; this makes the controller run at
    ``sensor rate / hold``. The command is broadcast to ``input_shape``.
    """

    inner: Any
    hold: int = eqx.field(static=True, default=1)
    input_shape: tuple[int, ...] = eqx.field(static=True, default=(4,))

    def __check_init__(self) -> None:
        if not (isinstance(self.hold, int) and self.hold >= 1):
            raise ParameterError(f"HeldController.hold = {self.hold!r} must be an integer >= 1")

    @property
    def preview_steps(self) -> int:
        return int(getattr(self.inner, "preview_steps", 0))

    def init(self, plant, params):
        return (
            self.inner.init(plant, params),
            jnp.zeros((), dtype=jnp.int32),
            jnp.zeros(self.input_shape),
        )

    def step(self, state, obs, ctx: ControlContext):
        c_state, count, last = state
        new_c, u = self.inner.step(c_state, obs, ctx)
        u = jnp.broadcast_to(jnp.asarray(u, dtype=jnp.result_type(obs.v_s)), self.input_shape)
        if self.hold == 1:
            return (new_c, count, u), u
        fire = count % self.hold == 0
        u = jnp.where(fire, u, last)
        c_state = jax.tree_util.tree_map(lambda n, o: jnp.where(fire, n, o), new_c, c_state)
        return (c_state, count + 1, u), u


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


class LoopTiming(NamedTuple):
    """The static step counts of one run (see :func:`loop_timing`)."""

    n_steps: int  # observer samples in the run
    dt: float  # observer sample period [s]
    n_substeps: int  # RK4 steps per sample
    hold: int  # samples per control period
    control_dt: float  # control period [s]


def _whole_ratio(fast_name: str, fast: float, slow_name: str, slow: float) -> int:
    ratio = fast / slow
    k = round(ratio)
    if k < 1 or abs(ratio - k) > 1e-9 * max(ratio, 1.0):
        raise ParameterError(
            f"{fast_name} = {fast:g} is not an integer multiple of {slow_name} = {slow:g} "
            f"(ratio {ratio:.6g}); allowed: k x {slow:g} Hz for a whole k >= 1"
        )
    return k


def check_rates(sensor_rate_hz: float, control_rate_hz: float) -> int:
    """Number of sensor samples per control period; the ratio must be a whole number.

    Raises
    ------
    ParameterError
        If either rate is not positive or ``sensor_rate_hz`` is not an integer
        multiple of ``control_rate_hz``.
    """
    sensor = _check_rate("sensor_rate_hz", sensor_rate_hz)
    control = _check_rate("control_rate_hz", control_rate_hz)
    return _whole_ratio("sensor_rate_hz", sensor, "control_rate_hz", control)


def _check_rate(name: str, v: Any) -> float:
    if not (isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v) and v > 0):
        raise ParameterError(f"{name} = {v!r} must be a number > 0 (Hz)")
    return float(v)


def loop_timing(
    duration_s: float,
    control_rate_hz: float,
    integration_rate_hz: float,
    observer=None,
) -> LoopTiming:
    """Step counts of a run; checks every rate and that the ratios are whole numbers.

    Raises
    ------
    ParameterError
        If a rate or ``duration_s`` is not a positive number, the sensor rate is not
        a whole multiple of the control rate, the integration rate not one of the
        sensor rate, or the run is shorter than one control period.
    """
    control = _check_rate("control_rate_hz", control_rate_hz)
    integ = _check_rate("integration_rate_hz", integration_rate_hz)
    rate = getattr(observer, "rate_hz", None)
    sensor = control if rate is None else _check_rate("observer rate_hz", rate)
    est_rate = getattr(getattr(observer, "estimator", None), "rate_hz", None)
    if est_rate is not None and rate is not None and est_rate != sensor:
        raise ParameterError(
            f"estimator rate_hz = {est_rate:g} differs from sensor rate_hz = {sensor:g}; "
            f"allowed: the sensor rate"
        )
    hold = _whole_ratio("sensor_rate_hz", sensor, "control_rate_hz", control)
    n_sub = _whole_ratio("integration_rate_hz", integ, "the sensor rate", sensor)
    if not (isinstance(duration_s, int | float) and math.isfinite(duration_s) and duration_s > 0):
        raise ParameterError(f"duration_s = {duration_s!r} must be a number > 0 (s)")
    dt = 1.0 / sensor
    n_steps = round(duration_s * sensor)
    if n_steps < hold:
        raise ParameterError(
            f"duration_s = {duration_s!r} s is shorter than one control period "
            f"(1 / control_rate_hz = {1.0 / control:g} s)"
        )
    return LoopTiming(n_steps, dt, n_sub, hold, 1.0 / control)


def _input_shape(plant) -> tuple[int, ...]:
    names = getattr(plant, "input_names", ("current",))
    return () if len(names) == 1 else (len(names),)


def _prepare(plant, controller, observer, key, timing: LoopTiming):
    observer = TrueStateObserver() if observer is None else observer
    key = jax.random.PRNGKey(0) if key is None else key
    prepare = getattr(observer, "prepare", None)
    if prepare is not None:
        observer = prepare(jax.random.fold_in(key, 0x5E45), timing.n_steps)
    if timing.hold > 1 or len(_input_shape(plant)) > 0:
        controller = HeldController(controller, timing.hold, _input_shape(plant))
    return controller, observer, key


def closed_loop(
    plant,
    params,
    controller,
    road,
    *,
    duration_s: float,
    control_rate_hz: float = SECTION51_SENSORS["rate_hz"],
    integration_rate_hz: float = INTEGRATION_RATE_HZ,
    observer=None,
    key: jax.Array | None = None,
    x0: jax.Array | None = None,
    preview: bool = True,
) -> Trajectory:
    """Pure closed loop (traceable, ``vmap``-able; no divergence check).

    See :func:`simulate` for the arguments. The rates and the duration are static
    (Python numbers); everything else may be traced.
    """
    timing = loop_timing(duration_s, control_rate_hz, integration_rate_hz, observer)
    return _scan(plant, params, controller, road, timing, x0, observer, key, preview)


def _preview(road, t, n: int, dt: float, on: bool):
    if n == 0:
        return jnp.zeros((0, *jnp.shape(road(t))))
    ts = t + dt * jnp.arange(1, n + 1)
    vals = jax.vmap(road)(ts)
    return vals if on else jnp.zeros_like(vals)


def _scan(plant, params, controller, road, timing: LoopTiming, x0, observer, key, preview):
    controller, observer, key = _prepare(plant, controller, observer, key, timing)
    n_steps, dt_control, n_substeps = timing.n_steps, timing.dt, timing.n_substeps
    # On the road: static equilibrium at the road's first height (a car at rest on a
    # level reference while the road starts elsewhere would take a tyre-force step).
    x0 = plant.initial_state(params, road(0.0)) if x0 is None else x0
    h = dt_control / n_substeps
    road_at = jax.vmap(road)
    n_preview = int(getattr(controller, "preview_steps", 0))

    def period(carry, k):
        x, u_prev, c_state, o_state = carry
        t = k * dt_control
        rs = jax.vmap(road_at)(_stage_times(t, dt_control, n_substeps))  # (n_substeps, 3, ...)
        r = rs[0, 0]  # road at t (first stage of the first substep)
        xdot = plant.rhs(x, u_prev, r, params)
        o_state, obs = observer.step(o_state, plant, x, xdot, r, t, jax.random.fold_in(key, k))
        ctx = ControlContext(t, _preview(road, t, n_preview, timing.control_dt, preview))
        c_state, u = controller.step(c_state, obs, ctx)
        u = jnp.asarray(u, dtype=x.dtype)

        def substep(xj, r3):
            return _rk4(plant.rhs, xj, u, r3[0], r3[1], r3[2], params, h), None

        # A loop, not an unrolled body: compile time stays flat in n_substeps.
        xn, _ = jax.lax.scan(substep, x, rs, unroll=min(n_substeps, SUBSTEP_UNROLL))
        return (xn, u, c_state, o_state), (x, u)

    u0 = jnp.asarray(plant.initial_command(params), dtype=x0.dtype)
    carry0 = (x0, u0, controller.init(plant, params), observer.init(plant, params))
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


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _jitted_loop(dynamic, static, timing, preview):
    plant, params, controller, road, x0, observer, key = eqx.combine(dynamic, static)
    traj = _scan(plant, params, controller, road, timing, x0, observer, key, preview)
    return traj, first_bad_step(traj)


def diverged_error(
    t: float, i: int, state, previous, plant=None, prefix: str = ""
) -> SimulationDiverged:
    """The :class:`SimulationDiverged` for a run that blew up at step ``i`` (time ``t``),
    naming the state (by entry name when ``plant`` is given) and the one before."""
    x, xp = np.ravel(np.asarray(state)), np.ravel(np.asarray(previous))
    names = getattr(plant, "state_names", None)
    worst = ""
    if names is not None and len(names) == x.size:
        bad = ~np.isfinite(x) | ~(np.abs(x) <= STATE_LIMIT)
        if bad.any():
            j = int(np.argmax(bad))
            worst = f" ({names[j]} = {x[j]:.4g}; limit |x| <= {STATE_LIMIT:g})"
    return SimulationDiverged(
        f"{prefix}simulation diverged at t = {t:.6g} s (control step {i}){worst}; state = "
        f"{np.array2string(x, precision=4)}; previous state = "
        f"{np.array2string(xp, precision=4)}"
    )


def _raise_diverged(traj: Trajectory, i: int, plant=None) -> None:
    flat = np.asarray(traj.states).reshape(traj.states.shape[0], -1)
    t = float(np.asarray(traj.t)[i])
    raise diverged_error(t, i, flat[i], flat[max(i - 1, 0)], plant)


def check_finite(traj: Trajectory, limit: float = STATE_LIMIT) -> None:
    """Raise :class:`SimulationDiverged` at the first non-finite or huge state."""
    i = int(first_bad_step(traj, limit))
    if i >= 0:
        _raise_diverged(traj, i)


def simulate(plant, params, controller, road, duration_s: float, **options) -> Trajectory:
    """Run a closed loop for ``duration_s`` seconds and check that it stayed bounded.

    Parameters
    ----------
    plant : a :class:`workbench.plant.Plant`.
    params : the plant's parameter pytree.
    controller : ``init(plant, params)`` / ``step(state, obs, ctx)``.
    road : callable ``road(t)`` giving the road displacement(s) [m].
    duration_s : simulated time [s].
    **options : the keywords of :func:`closed_loop`: ``control_rate_hz`` (controller
        rate [Hz], 400 as in section 5.1), ``integration_rate_hz`` (RK4 rate [Hz], a
        whole multiple of the sensor rate; 2000), ``observer`` (what the controller
        sees; default :class:`TrueStateObserver`), ``key`` (PRNG key of the sensor
        noise), ``x0`` (initial state; default static equilibrium on the road at
        ``t = 0``, ``plant.initial_state(params, road(0.0))``) and ``preview`` (give
        controllers with ``preview_steps > 0`` the road ahead, else zeros).

    Returns
    -------
    Trajectory sampled at the observer's rate.

    Raises
    ------
    SimulationDiverged
        If any state becomes non-finite or exceeds ``STATE_LIMIT``.
    ParameterError
        For rates, durations or ratios that do not fit (see :func:`loop_timing`).
    """
    bound = _CLOSED_LOOP.bind(plant, params, controller, road, duration_s=duration_s, **options)
    bound.apply_defaults()
    a = bound.arguments
    control_rate_hz, integration_rate_hz = a["control_rate_hz"], a["integration_rate_hz"]
    observer, key, x0, preview = a["observer"], a["key"], a["x0"], a["preview"]
    timing = loop_timing(duration_s, control_rate_hz, integration_rate_hz, observer)
    # Numbers (Python or array) are traced, so new values reuse the compiled loop; anything
    # else (static fields, callables) is part of the cache key. jax.jit converts Python
    # scalars itself, far faster than converting every leaf here.
    dynamic, static = eqx.partition(
        (plant, params, controller, road, x0, observer, key), eqx.is_array_like
    )
    traj, bad = _jitted_loop(dynamic, static, timing, bool(preview))
    i = int(bad)
    if i >= 0:
        _raise_diverged(traj, i, plant)
    return traj


_CLOSED_LOOP = inspect.signature(closed_loop)
