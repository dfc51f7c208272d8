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
import os
import warnings
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import workbench._xla_flags  # noqa: F401  (must precede the first JAX computation)
from workbench.paper import SECTION51_SENSORS
from workbench.plant import STATE_LIMIT
from workbench.validate import ParameterError

__all__ = [
    "INTEGRATION_RATE_HZ",
    "RK4_STEP_MARGIN",
    "ControlContext",
    "FullStateObserver",
    "HeldController",
    "LoopTiming",
    "MemoryLimitError",
    "Observer",
    "SimulationDiverged",
    "StateObs",
    "StepTooCoarse",
    "Trajectory",
    "TrueStateObserver",
    "advance",
    "check_finite",
    "check_integration_step",
    "check_memory",
    "check_rates",
    "check_road_length",
    "closed_loop",
    "diverged_error",
    "estimate_memory_bytes",
    "first_bad_step",
    "loop_timing",
    "memory_limit_bytes",
    "numbers_as_arrays",
    "preview_seconds",
    "rk4_step",
    "rk4_step_limit",
    "road_reference",
    "simulate",
    "stage_times",
    "state_limits",
    "warn_if_not_x64",
]

# Default RK4 rate [Hz]: 5 steps per 400 Hz control period.
INTEGRATION_RATE_HZ = 2000.0

# The RK4 step must stay stable at this many times its length for every mode of the
# linearisation: |h lambda| <= 0.35 for a lightly damped mode, which then loses under
# 0.03 % of its amplitude per cycle to the integrator (at the stability bound itself,
# RK4 damps such a mode by tens of percent per cycle and the results are silently wrong).
RK4_STEP_MARGIN = 8.0
SUBSTEP_UNROLL = 1  # unrolling substeps: no faster, reverse mode compiles ~10x slower


class SimulationDiverged(RuntimeError):
    """The integration blew up; the message names the time and the state."""


class StepTooCoarse(ParameterError):
    """The integration step is too long for the plant's fastest mode.

    ``min_rate_hz`` is the smallest integration rate [Hz] that passes
    :func:`check_integration_step` (a whole multiple of the sensor rate when one
    was given).
    """

    def __init__(self, message: str, min_rate_hz: float):
        super().__init__(message)
        self.min_rate_hz = min_rate_hz


class MemoryLimitError(ParameterError):
    """A run would need more memory than :func:`memory_limit_bytes` allows."""


class Trajectory(NamedTuple):
    """Closed-loop result sampled at the control instants ``t`` [s]."""

    t: jax.Array
    states: jax.Array  # (n_steps, n_states), state at the start of each period
    commands: jax.Array  # current command held over each period [A]
    signals: dict[str, jax.Array]
    # the controller's state after the last period (its counters, such as a solver's
    # fallbacks, read with the controller's ``stats``); None where a loop keeps none
    controller_state: Any = None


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


class StateObs(NamedTuple):
    """The whole plant state and the road under each tyre, for state-feedback design
    (:class:`FullStateObserver`)."""

    x: jax.Array
    road: jax.Array


class FullStateObserver(Observer):
    """Hands the controller the plant state ``x`` and the road heights as a
    :class:`StateObs` (for model-based controllers such as clipped LQR; rule controllers
    read :meth:`Plant.observe`'s signals from :class:`TrueStateObserver`)."""

    def init(self, plant, params) -> Any:
        return ()

    def step(self, state, plant, x, xdot, road, t, key):
        return state, StateObs(x, plant.road_array(road))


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
        _check_command_shape(u, self.input_shape, type(self.inner).__name__)
        u = jnp.broadcast_to(jnp.asarray(u, dtype=jnp.result_type(float)), self.input_shape)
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


def stage_times(t: jax.Array, dt_control: float, n_substeps: int) -> jax.Array:
    """Road sample times of the RK4 stages of one period, shape ``(n_substeps, 3)`` [s].

    Row ``j`` is ``(t_j, t_j + h/2, t_j + h)`` with ``t_j = t + j h``, rounded exactly
    as :func:`rk4_step` rounds them, so both paths see identical road values.
    """
    h = dt_control / n_substeps
    t_j = t + jnp.asarray([j * h for j in range(n_substeps)])
    return jnp.stack([t_j, t_j + 0.5 * h, t_j + h], axis=-1)


def _split(x: jax.Array) -> tuple:
    return tuple(x.reshape(-1)[i] for i in range(x.size))


def _join(parts: tuple, shape: tuple[int, ...]) -> jax.Array:
    return jnp.stack(parts).reshape(shape)


def advance(
    plant,
    params,
    x: jax.Array,
    u: jax.Array,
    rs: jax.Array,
    h: float,
    *,
    split_state: bool = False,
) -> jax.Array:
    """The state after ``len(rs)`` RK4 steps of length ``h`` [s] with the command ``u`` held
    and the road at the stage times of :func:`stage_times` (``rs``, shape
    ``(n_substeps, 3, ...)``); the one integrator of the scan and the host loop.

    ``split_state`` carries the state through the substep loop as separate scalars (the
    same arithmetic): under ``vmap`` each entry is then one contiguous array over the
    runs, which XLA vectorises, instead of a column of a ``(runs, n_states)`` array.
    """
    shape = jnp.shape(x)

    def substep(xj, r3):
        xj = _join(xj, shape) if split_state else xj
        xn = _rk4(plant.rhs, xj, u, r3[0], r3[1], r3[2], params, h)
        return (_split(xn) if split_state else xn), None

    x = _split(x) if split_state else x
    # A loop, not an unrolled body: compile time stays flat in n_substeps.
    xn, _ = jax.lax.scan(substep, x, rs, unroll=min(rs.shape[0], SUBSTEP_UNROLL))
    return _join(xn, shape) if split_state else xn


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


def rk4_step_limit(eigenvalues: Any) -> float:
    """Longest step ``h`` [s] with ``|R(h lambda)| <= 1`` for every eigenvalue [1/s].

    ``R(z) = 1 + z + z^2/2 + z^3/6 + z^4/24`` is the stability function of classical
    RK4. Eigenvalues in the right half-plane are taken on the imaginary axis (their
    growth is the plant's, not the integrator's) and zero eigenvalues impose no
    limit; ``inf`` when none does. Resolution: 1e-3 in ``|h lambda|``.
    """
    lam = np.ravel(np.asarray(eigenvalues, dtype=complex))
    lam = np.minimum(lam.real, 0.0) + 1j * lam.imag
    lam = lam[np.abs(lam) > 1e-9]
    if lam.size == 0:
        return math.inf
    s = np.linspace(0.0, 4.0, 4001)[1:]  # |z| along each eigenvalue's ray
    z = s[None, :] * (lam / np.abs(lam))[:, None]
    bad = np.abs(1 + z + z**2 / 2 + z**3 / 6 + z**4 / 24) > 1.0 + 1e-12
    k = np.argmax(bad, axis=1)
    reach = np.where(bad.any(axis=1), np.where(k > 0, s[np.maximum(k - 1, 0)], 0.0), s[-1])
    return float(np.min(reach / np.abs(lam)))


def numbers_as_arrays(tree):
    """``tree`` with its Python numbers as float arrays, so that a compiled function
    traces them instead of compiling one program per value (the batched runner stacks
    them; the step check reuses one compiled linearisation for every parameter set)."""
    return jax.tree_util.tree_map(
        lambda v: jnp.asarray(v, dtype=float) if isinstance(v, float | int) else v, tree
    )


@eqx.filter_jit
def _rest_state_matrix(plant, params):
    # Compiled once per plant and parameter structure: op by op, the Jacobians of one
    # full-vehicle linearisation take about 0.5 s of dispatch.
    return plant.linearize(params).A


def check_integration_step(
    plant,
    params,
    integration_rate_hz: float,
    *,
    sensor_rate_hz: float | None = None,
    margin: float = RK4_STEP_MARGIN,
    rate_name: str = "integration_rate_hz",
) -> float:
    """Check the RK4 step against the plant's fastest mode; returns the smallest rate.

    The modes are the eigenvalues of :meth:`Plant.linearize` at ``params`` (static
    equilibrium on a level road, current at its initial value). The step
    ``1 / integration_rate_hz`` must keep RK4 stable at ``margin`` times its length
    (:data:`RK4_STEP_MARGIN`, 8). State-dependent rates that the linearisation at rest
    does not see (the Bouc-Wen state at speed, tyre lift-off) are left to the state
    limit of the loop.

    Returns
    -------
    The smallest integration rate [Hz] that passes (rounded up to a whole multiple of
    ``sensor_rate_hz`` when given).

    Raises
    ------
    StepTooCoarse
        If ``integration_rate_hz`` is below that rate; the message names
        ``rate_name``, the mode and the smallest rate that works.
    """
    rate = _check_rate(rate_name, integration_rate_hz)
    if not (isinstance(margin, int | float) and math.isfinite(margin) and margin >= 1):
        raise ParameterError(f"margin = {margin!r} must be a number >= 1")
    lam = np.linalg.eigvals(
        np.asarray(_rest_state_matrix(plant, numbers_as_arrays(params)), dtype=float)
    )
    h_lim = rk4_step_limit(lam)
    need = margin / h_lim if math.isfinite(h_lim) else 0.0
    base = None if sensor_rate_hz is None else _check_rate("sensor_rate_hz", sensor_rate_hz)
    min_rate = need if base is None else base * max(1, math.ceil(need / base * (1 - 1e-12)))
    if rate < need * (1 - 1e-12):
        limits = [rk4_step_limit([v]) for v in lam]
        fast = lam[int(np.argmin(limits))]
        raise StepTooCoarse(
            f"{rate_name} = {rate:g} Hz is too low for the fastest mode of the plant "
            f"({abs(fast) / (2 * math.pi):.4g} Hz, eigenvalue {fast:.4g} 1/s of the "
            f"linearisation at rest): RK4 must stay stable at {margin:g} times its step, "
            f"which needs >= {need:.4g} Hz; allowed: {rate_name} >= {min_rate:g}"
            + ("" if base is None else f" (a whole multiple of the sensor rate {base:g} Hz)"),
            min_rate,
        )
    return min_rate


_MEMORY_ENV = "WORKBENCH_MEMORY_LIMIT_GB"


def memory_limit_bytes() -> int:
    """Memory a run may take [bytes]: ``$WORKBENCH_MEMORY_LIMIT_GB`` GB if set, else half
    of the machine's physical memory."""
    env = os.environ.get(_MEMORY_ENV)
    if env is not None:
        try:
            gb = float(env)
        except ValueError:
            gb = math.nan
        if not (math.isfinite(gb) and gb > 0):
            raise ParameterError(f"{_MEMORY_ENV} = {env!r} must be a number of GB > 0")
        return int(gb * 1e9)
    try:
        return int(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES") // 2)
    except (ValueError, OSError, AttributeError):  # pragma: no cover - non-POSIX
        return 8 * 10**9


@functools.lru_cache(maxsize=256)
def _values_per_step(plant, treedef, shapes) -> int:
    params = jax.tree_util.tree_unflatten(treedef, [jax.ShapeDtypeStruct(s, float) for s in shapes])
    n_x = len(plant.state_names)
    x = jax.ShapeDtypeStruct((n_x,), float)
    r = jax.ShapeDtypeStruct(jnp.shape(plant.road_array(0.0)), float)
    sig = jax.eval_shape(plant.signals, x, x, r, params)
    n_sig = sum(math.prod(v.shape) for v in jax.tree_util.tree_leaves(sig))
    # states, their derivatives, commands, roads and signals, each stored per step
    return 2 * n_x + len(plant.input_names) + 4 * len(plant.road_names) + n_sig


def estimate_memory_bytes(plant, params, n_steps: int, n_runs: int = 1) -> int:
    """Estimated peak memory [bytes] of ``n_runs`` closed loops of ``n_steps`` samples.

    Counts the float64 arrays stored per sample (states, derivatives, commands, road
    samples, output signals) and doubles them for the compiler's temporaries; good to
    a factor of about 2.
    """
    leaves, treedef = jax.tree_util.tree_flatten(params)
    shapes = tuple(getattr(v, "shape", ()) for v in leaves)
    try:
        per_step = _values_per_step(plant, treedef, shapes)
    except TypeError:  # an unhashable plant: no cache
        per_step = _values_per_step.__wrapped__(plant, treedef, shapes)
    return int(2 * 8 * per_step * int(n_steps) * int(n_runs))


def check_memory(plant, params, n_steps: int, n_runs: int = 1) -> int:
    """The estimate of :func:`estimate_memory_bytes`; raises :class:`MemoryLimitError`
    past :func:`memory_limit_bytes`, naming both and what sets them."""
    need = estimate_memory_bytes(plant, params, n_steps, n_runs)
    limit = memory_limit_bytes()
    if need > limit:
        raise MemoryLimitError(
            f"{n_runs} run(s) of {n_steps} samples need about {need / 1e9:.3g} GB; the limit is "
            f"{limit / 1e9:.3g} GB (half the physical memory, or ${_MEMORY_ENV}); shorten "
            f"duration_s or run fewer cases at once"
        )
    return need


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
    split_state: bool = False,
    checkpoint_every: int = 0,
) -> Trajectory:
    """Pure closed loop (traceable, ``vmap``-able; no divergence check).

    See :func:`simulate` for the arguments. The rates and the duration are static
    (Python numbers); everything else may be traced. ``split_state`` carries the plant
    state through the loops as separate scalars (see :func:`advance`) and, without
    checkpoints, stores the trajectory in buffers the loop carries
    (:func:`_periods_run_major`): the same arithmetic, faster under ``vmap``, rounded
    to within 1e-12 relative of the plain loop; :func:`workbench.batch.run_batch` sets it.

    ``checkpoint_every = k > 0`` (static) is for reverse mode on long runs: the control
    periods run in blocks of ``k`` under :func:`jax.checkpoint`, so the backward pass
    keeps one carry per block and recomputes each block's periods when it reaches them
    (memory about ``n / k`` carries plus ``k`` periods' intermediates instead of ``n``
    periods', for one more forward pass; ``k`` near ``sqrt(n)`` is the classic choice).
    The numbers are the plain loop's to rounding (1e-12 relative: a test).
    """
    if not (isinstance(checkpoint_every, int) and checkpoint_every >= 0):
        raise ParameterError(
            f"checkpoint_every = {checkpoint_every!r}; allowed: a whole number >= 0 (0: off)"
        )
    timing = loop_timing(duration_s, control_rate_hz, integration_rate_hz, observer)
    check_road_length(road, duration_s)
    return _scan(
        plant,
        params,
        controller,
        road,
        timing,
        x0,
        observer,
        key,
        preview,
        split_state,
        checkpoint_every,
    )


_X64_WARNED = False


def warn_if_not_x64() -> None:
    """Warn once when 64-bit JAX was turned off after ``import workbench`` (which turns
    it on): float32 runs give other numbers for the same seed."""
    global _X64_WARNED
    if not jax.config.jax_enable_x64 and not _X64_WARNED:
        _X64_WARNED = True
        warnings.warn(
            "64-bit JAX is off (jax_enable_x64 = False): the workbench's models and "
            "references are float64, and float32 runs give other numbers for the same "
            "seed; turn it back on with jax.config.update('jax_enable_x64', True)",
            RuntimeWarning,
            stacklevel=3,
        )


def check_road_length(road, duration_s: float, preview_s: float = 0.0) -> None:
    """Refuse a road with a :attr:`duration` shorter than the run, or than the run and
    the controller's road preview ``preview_s`` [s] (unless it says ``extend``); the
    simulator calls it for every run."""
    covered = getattr(road, "duration", None)
    if covered is None or getattr(road, "extend", False):
        return
    covered = float(covered)
    if covered < duration_s * (1.0 - 1e-9):
        raise ParameterError(
            f"the road covers {covered:g} s but the run lasts duration_s = {duration_s:g} s; "
            "give a longer road, or SampledRoad(..., extend=True) to hold its last value"
        )
    need = duration_s + preview_s
    if preview_s > 0 and covered < need * (1.0 - 1e-9):
        raise ParameterError(
            f"the road covers {covered:g} s but the run (duration_s = {duration_s:g} s) and "
            f"the controller's preview ({preview_s:g} s ahead) need {need:g} s; give a "
            "longer road, a shorter preview (horizon), or run without preview"
        )


def preview_seconds(controller, control_rate_hz: float, preview: bool = True) -> float:
    """How far ahead [s] the controller reads the road (0 without preview)."""
    n = int(getattr(controller, "preview_steps", 0))
    return n / float(control_rate_hz) if (preview and n > 0) else 0.0


def _broadcasts_to(shape: tuple[int, ...], expected: tuple[int, ...]) -> bool:
    try:
        return jnp.broadcast_shapes(shape, expected) == expected
    except ValueError:
        return False


def _check_shapes(plant, x0, r0) -> None:
    name = type(plant).__name__
    names = getattr(plant, "state_names", None)
    if x0 is not None and names is not None and jnp.shape(x0) != (len(names),):
        raise ParameterError(
            f"x0 has shape {jnp.shape(x0)}; {name} expects ({len(names)},): {', '.join(names)}"
        )
    roads = getattr(plant, "road_names", None)
    if roads is not None:
        expected = () if len(roads) == 1 else (len(roads),)
        if not _broadcasts_to(jnp.shape(r0), expected):
            raise ParameterError(
                f"road(t) has shape {jnp.shape(r0)}; {name} expects {expected} ({', '.join(roads)})"
            )


def _check_command_shape(u, expected: tuple[int, ...], who: str) -> None:
    if not _broadcasts_to(jnp.shape(u), expected):
        raise ParameterError(
            f"the controller's command has shape {jnp.shape(u)}; the plant expects "
            f"{expected} (one current per damper) from {who}.step"
        )


def _preview(road, t, n: int, dt: float, on: bool):
    if n == 0:
        return jnp.zeros((0, *jnp.shape(road(t))))
    ts = t + dt * jnp.arange(1, n + 1)
    vals = jax.vmap(road)(ts)
    return vals if on else jnp.zeros_like(vals)


def _periods(period, carry0, n_steps: int, every: int):
    """``lax.scan`` of ``period`` over ``k = 0 .. n_steps - 1``; with ``every > 0``, in
    checkpointed blocks of ``every`` periods (and a plain scan of the remainder)."""
    ks = jnp.arange(n_steps)
    if every <= 0 or every >= n_steps:
        return jax.lax.scan(period, carry0, ks)
    nb = n_steps // every

    # prevent_cse=False: the scan already keeps the recomputation apart (JAX's advice).
    @functools.partial(jax.checkpoint, prevent_cse=False)
    def block(c, kb):
        return jax.lax.scan(period, c, kb)

    carry, outs = jax.lax.scan(block, carry0, ks[: nb * every].reshape(nb, every))
    outs = jax.tree.map(lambda a: a.reshape(nb * every, *a.shape[2:]), outs)
    if nb * every < n_steps:
        carry, rest = jax.lax.scan(period, carry, ks[nb * every :])
        outs = jax.tree.map(lambda a, b: jnp.concatenate([a, b]), outs, rest)
    return carry, outs


def _periods_run_major(period, carry0, n_steps: int, x0, u0):
    """The periods of :func:`_periods` (no checkpoints), each period's state and command
    written into buffers that the loop carries instead of stacked by the scan.

    Under ``vmap`` a scan's stacked outputs are time-major (periods, then runs) and take a
    transpose to the batch's run-major layout after the loop; the buffers are run-major
    from the start. Used for the chunks of :func:`workbench.batch.run_batch`
    (``split_state``), where those transposes were a sixth of a chunk's time
    (docs/scaling.md). The arithmetic is the same; the loop compiles to another kernel,
    whose fused multiply-adds can round differently (about 1e-13 relative in the states).
    """

    def step(c, k):
        carry, (xb, ub) = c
        carry, (x, u) = period(carry, k)
        return (carry, (xb.at[k].set(x), ub.at[k].set(u))), None

    bufs = (
        jnp.zeros((n_steps, *jnp.shape(x0)), x0.dtype),
        jnp.zeros((n_steps, *jnp.shape(u0)), u0.dtype),
    )
    (carry, outs), _ = jax.lax.scan(step, (carry0, bufs), jnp.arange(n_steps))
    return carry, outs


def _scan(
    plant,
    params,
    controller,
    road,
    timing: LoopTiming,
    x0,
    observer,
    key,
    preview,
    split=False,
    checkpoint_every: int = 0,
):
    given = controller
    controller, observer, key = _prepare(plant, controller, observer, key, timing)
    n_steps, dt_control, n_substeps = timing.n_steps, timing.dt, timing.n_substeps
    # On the road: static equilibrium at the road's first height (a car at rest on a
    # level reference while the road starts elsewhere would take a tyre-force step).
    r0 = road(0.0)
    _check_shapes(plant, x0, r0)
    x0 = plant.initial_state(params, r0) if x0 is None else jnp.asarray(x0)
    h = dt_control / n_substeps
    road_at = jax.vmap(road)
    n_preview = int(getattr(controller, "preview_steps", 0))

    shape = jnp.shape(x0)

    def period(carry, k):
        x, u_prev, c_state, o_state = carry
        x = _join(x, shape) if split else x
        t = k * dt_control
        rs = jax.vmap(road_at)(stage_times(t, dt_control, n_substeps))  # (n_substeps, 3, ...)
        r = rs[0, 0]  # road at t (first stage of the first substep)
        xdot = plant.rhs(x, u_prev, r, params)
        o_state, obs = observer.step(o_state, plant, x, xdot, r, t, jax.random.fold_in(key, k))
        ctx = ControlContext(t, _preview(road, t, n_preview, timing.control_dt, preview))
        c_state, u = controller.step(c_state, obs, ctx)
        _check_command_shape(u, _input_shape(plant), type(controller).__name__)
        u = jnp.asarray(u, dtype=x.dtype)
        xn = advance(plant, params, x, u, rs, h, split_state=split)
        return ((_split(xn) if split else xn), u, c_state, o_state), (x, u)

    u0 = jnp.asarray(plant.initial_command(params), dtype=x0.dtype)
    c0, o0 = controller.init(plant, params), observer.init(plant, params)
    carry0 = ((_split(x0) if split else x0), u0, c0, o0)
    if split and checkpoint_every == 0:
        (_, _, c_final, _), (xs, us) = _periods_run_major(period, carry0, n_steps, x0, u0)
    else:
        (_, _, c_final, _), (xs, us) = _periods(period, carry0, n_steps, checkpoint_every)
    t = jnp.arange(n_steps) * dt_control
    # Signals need no loop: x, the command held before each instant and the road
    # there determine them (the same rhs call the observer saw).
    r_t = road_at(t)
    u_prev = jnp.concatenate([u0[None], us[:-1]])
    xdots = jax.vmap(plant.rhs, in_axes=(0, 0, 0, None))(xs, u_prev, r_t, params)
    sigs = jax.vmap(plant.signals, in_axes=(0, 0, 0, None))(xs, xdots, r_t, params)
    if controller is not given:  # the HeldController's state wraps the controller's own
        c_final = c_final[0]
    return Trajectory(t, xs, us, sigs, c_final)


def state_limits(plant) -> np.ndarray:
    """Bound on ``|x|`` per state entry (:meth:`Plant.state_limits`; ``STATE_LIMIT`` for a
    plant without its own)."""
    own = getattr(plant, "state_limits", None)
    if callable(own):
        return np.asarray(own(), dtype=float)
    n = len(getattr(plant, "state_names", ())) or 1
    return np.full(n, STATE_LIMIT)


def road_reference(plant, params, road, t: jax.Array) -> jax.Array:
    """Static equilibrium on the road at each time ``t`` [s], shape ``(len(t), n_states)``
    (traceable): the state the limits of :meth:`Plant.state_limits` are measured from,
    so that a car on a high or sloping road is not taken for a diverged one
    (:meth:`Plant.static_response`). Zeros for a plant without it.
    """
    if not hasattr(plant, "static_response"):
        return jnp.zeros((jnp.shape(t)[0], 1))
    x_rest, sens = plant.static_response(params)
    r_t = jax.vmap(lambda tk: plant.road_array(road(tk)))(t).reshape(jnp.shape(t)[0], -1)
    return x_rest + r_t @ sens.T


def first_bad_step(traj: Trajectory, limit: Any = STATE_LIMIT, reference=None) -> jax.Array:
    """Index of the first control step with a non-finite state or signal, or a state
    farther than ``limit`` (a number, or one bound per state entry) from ``reference``
    (default 0; :func:`road_reference` in the simulator), else -1."""
    n = traj.states.shape[0]
    flat = traj.states.reshape(n, -1)
    if reference is not None:
        flat = flat - reference
    bad = ~jnp.all(jnp.isfinite(flat), axis=1) | jnp.any(~(jnp.abs(flat) <= limit), axis=1)
    for s in traj.signals.values():
        bad = bad | ~jnp.all(jnp.isfinite(s.reshape(n, -1)), axis=1)
    return jnp.where(jnp.any(bad), jnp.argmax(bad), -1)


@functools.partial(jax.jit, static_argnums=(1, 2, 3))
def _jitted_loop(dynamic, static, timing, preview):
    plant, params, controller, road, x0, observer, key = eqx.combine(dynamic, static)
    traj = _scan(plant, params, controller, road, timing, x0, observer, key, preview)
    ref = road_reference(plant, params, road, traj.t)
    bad = first_bad_step(traj, state_limits(plant), ref)
    return traj, bad, ref[jnp.maximum(bad, 0)]


def diverged_error(
    t: float, i: int, state, previous, plant=None, prefix: str = "", reference=None
) -> SimulationDiverged:
    """The :class:`SimulationDiverged` for a run that blew up at step ``i`` (time ``t``),
    naming the state (by entry name when ``plant`` is given; its distance from
    ``reference``, the static equilibrium on the road, when given) and the one before."""
    x, xp = np.ravel(np.asarray(state)), np.ravel(np.asarray(previous))
    names = getattr(plant, "state_names", None)
    worst = ""
    if names is not None and len(names) == x.size:
        limits = state_limits(plant)
        ref = np.zeros_like(x) if reference is None else np.ravel(np.asarray(reference))
        dev = x - ref
        bad = ~np.isfinite(dev) | ~(np.abs(dev) <= limits)
        if bad.any():
            j = int(np.argmax(bad))
            where = (
                "" if reference is None else f", {dev[j]:+.4g} from static equilibrium on the road"
            )
            worst = f" ({names[j]} = {x[j]:.4g}{where}; limit {limits[j]:g})"
        else:  # the state is bounded: a signal went non-finite
            worst = " (a non-finite output signal)"
    return SimulationDiverged(
        f"{prefix}simulation diverged at t = {t:.6g} s (control step {i}){worst}; state = "
        f"{np.array2string(x, precision=4)}; previous state = "
        f"{np.array2string(xp, precision=4)}"
    )


def _raise_diverged(traj: Trajectory, i: int, plant=None, reference=None) -> None:
    flat = np.asarray(traj.states).reshape(traj.states.shape[0], -1)
    t = float(np.asarray(traj.t)[i])
    raise diverged_error(t, i, flat[i], flat[max(i - 1, 0)], plant, reference=reference)


def check_finite(traj: Trajectory, limit: Any = STATE_LIMIT, plant=None) -> None:
    """Raise :class:`SimulationDiverged` at the first non-finite or huge state (bounds:
    ``plant``'s :func:`state_limits` when given, else ``limit``; measured from 0, as the
    trajectory alone does not say the road)."""
    i = int(first_bad_step(traj, limit if plant is None else state_limits(plant)))
    if i >= 0:
        _raise_diverged(traj, i, plant)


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
        If any state or signal becomes non-finite or a state leaves its bound
        (:meth:`Plant.state_limits`); names the time and the state.
    ParameterError
        For rates, durations or ratios that do not fit (see :func:`loop_timing`);
        :class:`MemoryLimitError` for a run past :func:`memory_limit_bytes`.
    """
    bound = _CLOSED_LOOP.bind(plant, params, controller, road, duration_s=duration_s, **options)
    bound.apply_defaults()
    a = bound.arguments
    control_rate_hz, integration_rate_hz = a["control_rate_hz"], a["integration_rate_hz"]
    observer, key, x0, preview = a["observer"], a["key"], a["x0"], a["preview"]
    if a["checkpoint_every"]:
        raise ParameterError(
            "simulate runs forward only; checkpoint_every is for gradients through closed_loop"
        )
    timing = loop_timing(duration_s, control_rate_hz, integration_rate_hz, observer)
    warn_if_not_x64()
    check_road_length(road, duration_s, preview_seconds(controller, control_rate_hz, preview))
    check_memory(plant, params, timing.n_steps)
    # Numbers (Python or array) are traced, so new values reuse the compiled loop; anything
    # else (static fields, callables) is part of the cache key. jax.jit converts Python
    # scalars itself, far faster than converting every leaf here.
    dynamic, static = eqx.partition(
        (plant, params, controller, road, x0, observer, key), eqx.is_array_like
    )
    traj, bad, ref_bad = _jitted_loop(dynamic, static, timing, bool(preview))
    i = int(bad)
    if i >= 0:
        _raise_diverged(traj, i, plant, ref_bad)
    return traj


_CLOSED_LOOP = inspect.signature(closed_loop)
