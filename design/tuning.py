"""Gradient-based tuning of the rule controllers through the differentiable closed loop.

The pieces, each usable alone:

- :class:`TuningSpace`: the tunable parameters of one controller type (config key
  names and units, e.g. ``rho``, ``mu``, ``theta_threshold_deg``), their bounds and the
  transform to an unconstrained optimiser vector (a sigmoid for two bounds, from
  :class:`identification.params.ParameterSpace`), and how a value vector sets the
  controller's fields (:meth:`TuningSpace.apply`);
- :class:`Objective`: a weighted sum of trajectory metrics (RMS and peak body
  acceleration, RMS pitch and roll, suspension travel, tyre load), with the peak
  relaxed to an L^p norm for gradients (:func:`soft_peak`);
- :class:`ClosedLoopProblem`: the objective of a controller over a set of roads, by
  ``vmap`` over the roads and reverse (or forward) mode through the simulator's
  ``lax.scan``;
  per-road gradients give the standard error of the mean gradient (switching laws give
  noisy gradients, Suh et al., ICML 2022); every call counts its closed-loop runs;
- :func:`adam_tune` (optax Adam on the smooth surrogate with an annealed width,
  :func:`anneal_schedule`) and :func:`lbfgsb_tune` (SciPy's L-BFGS-B at a fixed
  width), both stopping with the last good parameters when the loss turns non-finite.

The smooth surrogates themselves live beside the exact laws
(:class:`workbench.attitude.SmoothMixedController`). Every reported number comes from
:meth:`ClosedLoopProblem.exact_values`, the exact law, on roads not used for tuning.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax

from design.lqr import LQR_WEIGHT_KEYS, OutputWeighted, WeightedLQR
from design.mpc import WeightedQPMPC
from identification.params import BoundsError, ParameterSpace
from workbench.attitude import MixedController, SmoothMixedController
from workbench.batch import stack_trees
from workbench.controllers import SMOOTH_LAW_OF, FuzzyController, smooth_surrogate
from workbench.simulate import closed_loop
from workbench.validate import ParameterError

__all__ = [
    "CONTINUOUS_LAWS",
    "GRADIENT_MODES",
    "METRICS",
    "ON_OFF_LAWS",
    "SMOOTH_WIDTHS",
    "TUNABLE",
    "ClosedLoopProblem",
    "Objective",
    "ParetoResult",
    "TunableParam",
    "TuningResult",
    "TuningSpace",
    "adam_pareto",
    "adam_tune",
    "anneal_schedule",
    "exact_law",
    "lbfgsb_tune",
    "soft_peak",
    "trajectory_objective",
]


@dataclass(frozen=True)
class TunableParam:
    """One tunable parameter: its config key (unit in the name), the controller field
    it sets, the factor from config unit to the field's SI unit, and the range any
    bound must lie in."""

    key: str
    field: str
    factor: float
    lo: float
    hi: float
    doc: str
    log: bool = False  # tuned in log coordinates (a weight over decades; bounds > 0)


_DEG = math.pi / 180.0


# Per registered controller type, the parameters a tuning run may free. The keys are
# the [[controllers]] table's own (experiments.controllers), so a gains.json merges
# into a table as it is.
def _currents() -> dict[str, TunableParam]:
    return {
        "i_max_a": TunableParam("i_max_a", "i_max", 1.0, 0.0, 3.0, "on-current [A]"),
        "i_min_a": TunableParam("i_min_a", "i_min", 1.0, 0.0, 3.0, "off-current [A]"),
    }


def _lqr_weights() -> dict[str, TunableParam]:
    # The clipped_lqr and qp_mpc tables' keys; each sets the field of design.lqr.
    # WeightedLQR or design.mpc.WeightedQPMPC, in log coordinates. Only ratios of the
    # weights matter (scaling all of them leaves the law unchanged), so a run should
    # keep one of them fixed.
    out = {
        k: TunableParam(k, f"w_{v}", 1.0, 0.0, math.inf, f"LQR weight on {v}", log=True)
        for k, v in LQR_WEIGHT_KEYS.items()
    }
    out["force_weight_per_n2"] = TunableParam(
        "force_weight_per_n2", "force_weight", 1.0, 0.0, math.inf, "LQR force weight", log=True
    )
    return out


TUNABLE: dict[str, dict[str, TunableParam]] = {
    # the on/off laws (surrogate: workbench.controllers.smooth_surrogate)
    "skyhook": _currents(),
    "groundhook": _currents(),
    "hybrid": {
        "weight": TunableParam("weight", "weight", 1.0, 0.0, 1.0, "1 sky-hook, 0 groundhook"),
        **_currents(),
    },
    "add": _currents(),
    "sh_add": {
        "alpha_hz": TunableParam(
            "alpha_hz", "alpha_rad_s", 2.0 * math.pi, 0.0, 50.0, "crossover frequency [Hz]"
        ),
        **_currents(),
    },
    # continuous laws: tuned on the exact law (exact_law), no surrogate needed
    "fuzzy": {
        "v_s_scale_m_per_s": TunableParam(
            "v_s_scale_m_per_s", "v_s_scale", 1.0, 1e-3, 10.0, "body velocity scale [m/s]"
        ),
        "v_rel_scale_m_per_s": TunableParam(
            "v_rel_scale_m_per_s",
            "v_rel_scale",
            1.0,
            1e-3,
            10.0,
            "relative velocity scale [m/s]",
        ),
        **_currents(),
    },
    "clipped_lqr": _lqr_weights(),
    # the QP-MPC's weights, on design.mpc.WeightedQPMPC (the QP solved in JAX)
    "qp_mpc": _lqr_weights(),
    "mixed": {
        "rho": TunableParam("rho", "rho", 1.0, 0.0, 1.0, "share of I_max, vertical only"),
        "mu": TunableParam("mu", "mu", 1.0, 0.0, 1.0, "share of I_max, attitude only"),
        "theta_threshold_deg": TunableParam(
            "theta_threshold_deg", "theta_threshold", _DEG, 0.0, 5.0, "pitch dead band"
        ),
        "phi_threshold_deg": TunableParam(
            "phi_threshold_deg", "phi_threshold", _DEG, 0.0, 5.0, "roll dead band"
        ),
    },
}


@dataclass(frozen=True)
class TuningSpace:
    """The free parameters of one controller type, their bounds and start values.

    Build with :meth:`create`. ``from_u`` maps the unconstrained optimiser vector to
    the parameters' values in config units (each strictly inside its bounds at every
    iterate), ``apply`` sets them on a controller.
    """

    controller: str
    params: tuple[TunableParam, ...]
    space: ParameterSpace

    @classmethod
    def create(
        cls,
        controller: str,
        start: Mapping[str, float],
        bounds: Mapping[str, Sequence[float]] | None = None,
    ) -> TuningSpace:
        """``start``: the value of every free parameter (config units); ``bounds``:
        ``[lower, upper]`` per parameter (default: the parameter's whole range).

        Raises
        ------
        BoundsError
            Unknown controller type or parameter name (listing the allowed ones), lower
            > upper, bounds outside the parameter's range, or a start value not strictly
            inside its bounds.
        """
        if controller not in TUNABLE:
            raise BoundsError(
                f"controller type {controller!r} has no tunable parameters; allowed: "
                f"{', '.join(sorted(TUNABLE))}"
            )
        known = TUNABLE[controller]
        if not start:
            raise BoundsError(f"no parameter to tune; allowed: {', '.join(known)}")
        bounds = dict(bounds or {})
        for name in (*start, *bounds):
            if name not in known:
                raise BoundsError(
                    f"unknown parameter {name!r} of controller type {controller!r}; "
                    f"allowed: {', '.join(known)}"
                )
        full: dict[str, tuple[float, float]] = {}
        for name in start:
            p = known[name]
            lo, hi = (float(v) for v in bounds.get(name, (p.lo, p.hi)))
            if not (math.isfinite(lo) and math.isfinite(hi)):
                raise BoundsError(f"bounds for {name!r} must be finite, got [{lo}, {hi}]")
            if lo > hi:
                raise BoundsError(
                    f"bounds for {name!r}: lower {lo:g} > upper {hi:g}; need lower <= upper"
                )
            if lo < p.lo or hi > p.hi:
                raise BoundsError(
                    f"bounds for {name!r} = [{lo:g}, {hi:g}] leave the parameter's range "
                    f"[{p.lo:g}, {p.hi:g}]"
                )
            if p.log and not lo > 0:
                raise BoundsError(
                    f"bounds for {name!r} = [{lo:g}, {hi:g}]: it is tuned in log "
                    "coordinates; need 0 < lower < upper"
                )
            full[name] = (lo, hi)
        space = ParameterSpace.create(dict(start), list(start), full)
        return cls(controller, tuple(known[n] for n in start), space)

    @property
    def names(self) -> tuple[str, ...]:
        return self.space.free

    @property
    def lower(self) -> np.ndarray:
        return self.space.lo

    @property
    def upper(self) -> np.ndarray:
        return self.space.hi

    @property
    def logs(self) -> tuple[bool, ...]:
        """Per parameter: tuned in log coordinates (:attr:`TunableParam.log`)."""
        return tuple(p.log for p in self.params)

    def from_u(self, u: jax.Array) -> jax.Array:
        """Values (config units) from the unconstrained vector: a sigmoid between the
        bounds, in log coordinates for a log parameter."""
        if not any(self.logs):
            return self.space.from_u(u)
        return _interval_from_u(self.lower, self.upper, self.logs, u)

    def to_u(self, values: Sequence[float]) -> np.ndarray:
        """Unconstrained vector from values strictly inside the bounds."""
        values = np.asarray(values, dtype=float)
        u = self.space.to_u(values)  # checks the bounds
        for i, is_log in enumerate(self.logs):
            if is_log:
                lo, hi = math.log(self.lower[i]), math.log(self.upper[i])
                p = (math.log(values[i]) - lo) / (hi - lo)
                u[i] = math.log(p / (1.0 - p))
        return u

    def apply(self, controller: Any, values: jax.Array) -> Any:
        """``controller`` with the free parameters set to ``values`` (config units;
        traceable, the fields become JAX scalars)."""
        values = jnp.asarray(values)
        fields = [p.field for p in self.params]
        new = [values[i] * p.factor for i, p in enumerate(self.params)]
        return eqx.tree_at(lambda c: tuple(getattr(c, f) for f in fields), controller, tuple(new))

    def as_dict(self, values: Sequence[float]) -> dict[str, float]:
        """``{name: value}`` in config units."""
        return {n: float(v) for n, v in zip(self.names, np.asarray(values), strict=True)}


def _transformed_bounds(lower, upper, logs) -> tuple[np.ndarray, np.ndarray]:
    """The bounds in the coordinates the sigmoid spans: their logs where ``logs``."""
    g = np.asarray(logs, bool)
    lo = np.where(g, np.log(np.where(g, lower, 1.0)), lower)
    hi = np.where(g, np.log(np.where(g, upper, 1.0)), upper)
    return lo, hi


def _interval_from_u(lower, upper, logs, u):
    """``lo + (hi - lo) sigmoid(u)`` per entry, between the logs of the bounds (then
    exponentiated) where ``logs`` says so."""
    g = np.asarray(logs, bool)
    lo, hi = (jnp.asarray(b) for b in _transformed_bounds(lower, upper, logs))
    x = lo + (hi - lo) * jax.nn.sigmoid(u)
    # exp only where wanted, so no other entry can overflow (and spoil the gradient)
    return jnp.where(g, jnp.exp(jnp.where(g, x, 0.0)), x)


# -- objective --------------------------------------------------------------------------
# metric -> (signal, reduction, factor to the reported unit)
METRICS: dict[str, tuple[str, str, float]] = {
    "rms_body_acc": ("body_acc", "rms", 1.0),
    "peak_body_acc": ("body_acc", "peak", 1.0),
    "rms_pitch_deg": ("pitch", "rms", 180.0 / math.pi),
    "rms_roll_deg": ("roll", "rms", 180.0 / math.pi),
    "rms_suspension_travel": ("suspension_travel", "rms", 1.0),
    "rms_tyre_load": ("tyre_load", "rms", 1.0),
}


def soft_peak(x: jax.Array, order: float) -> jax.Array:
    """``(mean |x|^p)^(1/p)``: a smooth stand-in for ``max |x|`` (it tends to it as
    ``p = order`` -> infinity; it is the RMS at ``p = 2``). Scaled by ``max |x|``
    inside, so a high order does not overflow; the gradient spreads over the samples
    near the peak instead of one sample."""
    a = jnp.abs(jnp.ravel(x))
    m = jax.lax.stop_gradient(jnp.max(a))
    m = jnp.where(m > 0, m, 1.0)
    return m * jnp.mean((a / m) ** order) ** (1.0 / order)


@dataclass(frozen=True)
class Objective:
    """``J = sum_i w_i m_i``: a weighted sum of :data:`METRICS` (each in its reported
    unit; a weight in 1/unit), mean over the roads. ``peak_order`` is the L^p order of
    :func:`soft_peak` that stands in for a peak in the smooth (tuning) objective.

    Raises
    ------
    ParameterError
        An unknown metric, a negative or non-finite weight, no positive weight, or a
        peak order below 2.
    """

    weights: Mapping[str, float]
    peak_order: float = 16.0

    def __post_init__(self) -> None:
        if not self.weights:
            raise ParameterError(f"objective has no weights; allowed metrics: {', '.join(METRICS)}")
        for k, w in self.weights.items():
            if k not in METRICS:
                raise ParameterError(
                    f"objective metric {k!r} is unknown; allowed: {', '.join(METRICS)}"
                )
            if not (isinstance(w, int | float) and math.isfinite(w) and w >= 0):
                raise ParameterError(
                    f"objective weight of {k!r} = {w!r}; allowed: a finite number >= 0"
                )
        if not any(w > 0 for w in self.weights.values()):
            raise ParameterError("objective: every weight is 0; at least one must be > 0")
        if not (math.isfinite(self.peak_order) and self.peak_order >= 2):
            raise ParameterError(f"objective peak_order = {self.peak_order!r}; allowed: >= 2")

    @property
    def signals(self) -> tuple[str, ...]:
        return tuple(sorted({METRICS[k][0] for k in self.weights}))


def trajectory_objective(signals: Mapping[str, jax.Array], objective: Objective, exact: bool):
    """``J`` of one run's signals; ``exact``: true peaks (reporting), else
    :func:`soft_peak` (tuning). Traceable."""
    total = 0.0
    for k, w in objective.weights.items():
        if w == 0:
            continue
        sig, red, factor = METRICS[k]
        x = signals[sig] * factor
        if red == "rms":
            m = jnp.sqrt(jnp.mean(x**2))
        elif exact:
            m = jnp.max(jnp.abs(x))
        else:
            m = soft_peak(x, objective.peak_order)
        total = total + w * m
    return total


# -- the closed-loop problem -------------------------------------------------------------
class _Setup(NamedTuple):
    """The static (hashable) part of a problem: two problems with equal setups and
    arrays of equal shapes share one compiled function."""

    fields: tuple[tuple[str, float], ...]
    lower: tuple[float, ...]
    upper: tuple[float, ...]
    weights: tuple[tuple[str, float], ...]
    peak_order: float
    duration_s: float
    control_rate_hz: float
    integration_rate_hz: float
    widths: tuple[tuple[str, float], ...]
    smooth: Callable[[Any, Any], Any] | None
    gradient: str
    logs: tuple[bool, ...] = ()
    checkpoint_every: int = 0


GRADIENT_MODES = ("reverse", "forward")
# Exact laws whose surrogate is workbench.controllers.smooth_surrogate (the default
# ``smooth`` of a ClosedLoopProblem on one of them).
ON_OFF_LAWS = tuple(SMOOTH_LAW_OF)
# Laws that are continuous in their inputs and parameters (piecewise linear or smooth:
# no switching), tuned on the exact law itself (the default ``smooth``: exact_law).
# The QP-MPC's first move is continuous (piecewise affine) in the QP's data.
CONTINUOUS_LAWS = (FuzzyController, WeightedLQR, WeightedQPMPC)


def exact_law(controller: Any, scale: Any = None) -> Any:
    """The controller itself: the "surrogate" of a continuous law (``scale`` unused)."""
    return controller


# The unit widths of SmoothMixedController (scale 1), its defaults.
SMOOTH_WIDTHS = {
    "width_sky_m2_per_s2": 1e-4,
    "width_m_per_s": 1e-2,
    "width_m": 1e-4,
    "width_rad": 1e-4,
}


def _set(setup: _Setup, ctrl, values):
    new = tuple(values[i] * f for i, (_, f) in enumerate(setup.fields))
    return eqx.tree_at(lambda c: tuple(getattr(c, n) for n, _ in setup.fields), ctrl, new)


def _from_u(setup: _Setup, u):
    if any(setup.logs):
        return _interval_from_u(setup.lower, setup.upper, setup.logs, u)
    lo, hi = jnp.asarray(setup.lower), jnp.asarray(setup.upper)
    return lo + (hi - lo) * jax.nn.sigmoid(u)


def _objective_of(setup: _Setup, args, ctrl, road, exact: bool):
    plant, params, _, observer, key = args
    traj = closed_loop(
        plant,
        params,
        ctrl,
        road,
        duration_s=setup.duration_s,
        control_rate_hz=setup.control_rate_hz,
        integration_rate_hz=setup.integration_rate_hz,
        observer=observer,
        key=key,
        checkpoint_every=setup.checkpoint_every,
    )
    obj = Objective(dict(setup.weights), setup.peak_order)
    return trajectory_objective(traj.signals, obj, exact=exact)


def _smooth_one(setup: _Setup, args, u, scale, road):
    return _smooth_at(setup, args, _from_u(setup, u), scale, road)


def _smooth_at(setup: _Setup, args, values, scale, road):
    ctrl = _set(setup, args[2], values)
    if setup.smooth is None:
        ctrl = SmoothMixedController.from_exact(ctrl, scale=scale, **dict(setup.widths))
    else:
        ctrl = setup.smooth(ctrl, scale)
    return _objective_of(setup, args, ctrl, road, exact=False)


def _exact_one(setup: _Setup, args, values, road):
    return _objective_of(setup, args, _set(setup, args[2], values), road, exact=True)


def _value_and_derivative(f, mode: str):
    """``x -> (f(x), df/dx)`` by reverse mode (one backward pass) or forward mode (one
    tangent per parameter, pushed through the scan with the primal: cheaper for a
    few parameters, as no trajectory is stored for a backward pass)."""
    if mode == "reverse":
        return jax.value_and_grad(f)

    def vg(x):
        basis = jnp.eye(x.shape[0], dtype=x.dtype)
        val, tangents = jax.vmap(lambda t: jax.jvp(f, (x,), (t,)), out_axes=(None, 0))(basis)
        return val, tangents

    return vg


@eqx.filter_jit
def _value_and_grad(loss_one, setup, args, x, scale, roads):
    """Per road: ``loss_one`` (``_smooth_one`` on unconstrained ``x``, or ``_smooth_at``
    on the values themselves) and its derivative in ``x``."""

    def one(x_, r):
        f = lambda y: loss_one(setup, args, y, scale, r)  # noqa: E731
        return _value_and_derivative(f, setup.gradient)(x_)

    return jax.vmap(one, in_axes=(None, 0))(x, roads)


@eqx.filter_jit
def _smooth_values(setup, args, u, scale, roads):
    return jax.vmap(lambda r: _smooth_one(setup, args, u, scale, r))(roads)


@eqx.filter_jit
def _exact_values(setup, args, values, roads):
    return jax.vmap(lambda r: _exact_one(setup, args, values, r))(roads)


def _metric_vector(signals, names: tuple[str, ...], exact: bool, order: float):
    out = []
    for k in names:
        sig, red, factor = METRICS[k]
        x = signals[sig] * factor
        if red == "rms":
            out.append(jnp.sqrt(jnp.mean(x**2)))
        elif exact:
            out.append(jnp.max(jnp.abs(x)))
        else:
            out.append(soft_peak(x, order))
    return jnp.stack(out)


def _run_metrics(setup: _Setup, args, values, scale, road, key, names, exact: bool):
    plant, params, ctrl, observer, _ = args
    ctrl = _set(setup, ctrl, values)
    if not exact:
        if setup.smooth is None:
            ctrl = SmoothMixedController.from_exact(ctrl, scale=scale, **dict(setup.widths))
        else:
            ctrl = setup.smooth(ctrl, scale)
    traj = closed_loop(
        plant,
        params,
        ctrl,
        road,
        duration_s=setup.duration_s,
        control_rate_hz=setup.control_rate_hz,
        integration_rate_hz=setup.integration_rate_hz,
        observer=observer,
        key=key,
        checkpoint_every=setup.checkpoint_every,
    )
    return _metric_vector(traj.signals, names, exact, setup.peak_order)


@eqx.filter_jit
def _metrics_and_jacobian(setup, args, points, scale, roads, keys, names):
    def one(v, r, k):
        f = lambda x: _run_metrics(setup, args, x, scale, r, k, names, False)  # noqa: E731
        basis = jnp.eye(v.shape[0], dtype=v.dtype)
        val, tan = jax.vmap(lambda t: jax.jvp(f, (v,), (t,)), out_axes=(None, 0))(basis)
        return val, tan.T

    return jax.vmap(lambda v: jax.vmap(one, in_axes=(None, 0, 0))(v, roads, keys))(points)


@eqx.filter_jit
def _metrics_exact(setup, args, points, roads, keys, names):
    one = lambda v, r, k: _run_metrics(setup, args, v, None, r, k, names, True)  # noqa: E731
    return jax.vmap(lambda v: jax.vmap(one, in_axes=(None, 0, 0))(v, roads, keys))(points)


@dataclass
class ClosedLoopProblem:
    """The objective of one controller over a set of roads, exact and smooth.

    Parameters
    ----------
    plant, params : the plant and its parameters (shared by every run).
    controller : the exact controller whose free parameters ``space`` sets.
    space : :class:`TuningSpace`.
    objective : :class:`Objective`.
    duration_s, control_rate_hz, integration_rate_hz : the simulator's settings [s, Hz].
    smooth : ``(controller, scale) -> surrogate``, hashable (it is part of the compiled
        function's static setup); default None: :class:`SmoothMixedController` for the
        mixed rule, :func:`workbench.controllers.smooth_surrogate` for the on/off laws
        (:data:`ON_OFF_LAWS`), :func:`exact_law` for the continuous laws
        (:data:`CONTINUOUS_LAWS`: the fuzzy law, :class:`design.lqr.WeightedLQR`,
        :class:`design.mpc.WeightedQPMPC`).
    observer, key : the simulator's observer and noise key (shared by every road).
    widths : unit widths of the default surrogate (keys of :data:`SMOOTH_WIDTHS`).
    gradient : ``"reverse"`` (reverse mode through the scan, one backward pass) or
        ``"forward"`` (one tangent per free parameter; cheaper for a few parameters,
        ``benchmarks/bench_tuning.py``). Both give the same gradient to rounding.
    checkpoint_every : reverse mode on long runs: periods per checkpointed block of the
        closed loop (:func:`workbench.simulate.closed_loop`; 0 off). Less memory, one
        more forward pass, the same numbers.

    Every call adds its closed-loop runs to ``n_simulations`` (a gradient run, forward
    and reverse pass, counts as one; ``n_gradient_runs`` counts those apart). Problems
    with equal settings and arrays of equal shapes share one compiled function.
    """

    plant: Any
    params: Any
    controller: Any
    space: TuningSpace
    objective: Objective
    duration_s: float
    control_rate_hz: float
    integration_rate_hz: float
    smooth: Callable[[Any, Any], Any] | None = None
    observer: Any = None
    key: Any = None
    widths: Mapping[str, float] = field(default_factory=dict)
    gradient: str = "reverse"
    checkpoint_every: int = 0
    n_simulations: int = 0
    n_gradient_runs: int = 0

    def __post_init__(self) -> None:
        if self.smooth is None and isinstance(self.controller, ON_OFF_LAWS):
            self.smooth = smooth_surrogate
        if self.smooth is None and isinstance(self.controller, CONTINUOUS_LAWS):
            self.smooth = exact_law
        if isinstance(self.controller, OutputWeighted):
            have = set(self.controller.output_bases)
            for p in self.space.params:
                if p.field.startswith("w_") and p.field[2:] not in have:
                    raise ParameterError(
                        f"{p.key} weighs {p.field[2:]!r}, which the plant's model does not "
                        f"output; allowed outputs: {', '.join(sorted(have - {''}))}"
                    )
        if self.smooth is None and not isinstance(self.controller, MixedController):
            raise ParameterError(
                f"no smooth surrogate known for {type(self.controller).__name__}; give "
                "smooth = (controller, scale) -> surrogate"
            )
        unknown = sorted(set(self.widths) - set(SMOOTH_WIDTHS))
        if unknown:
            raise ParameterError(
                f"unknown surrogate widths {unknown}; allowed: {', '.join(SMOOTH_WIDTHS)}"
            )
        if self.gradient not in GRADIENT_MODES:
            raise ParameterError(
                f"gradient = {self.gradient!r}; allowed: {', '.join(GRADIENT_MODES)}"
            )
        self.key = jax.random.PRNGKey(0) if self.key is None else self.key

    def _setup(self) -> _Setup:
        sp = self.space
        return _Setup(
            tuple((p.field, p.factor) for p in sp.params),
            tuple(float(v) for v in sp.lower),
            tuple(float(v) for v in sp.upper),
            tuple(sorted(self.objective.weights.items())),
            float(self.objective.peak_order),
            float(self.duration_s),
            float(self.control_rate_hz),
            float(self.integration_rate_hz),
            tuple((k, float(self.widths.get(k, v))) for k, v in SMOOTH_WIDTHS.items()),
            self.smooth,
            self.gradient,
            sp.logs,
            int(self.checkpoint_every),
        )

    def _args(self):
        return (self.plant, self.params, self.controller, self.observer, self.key)

    @staticmethod
    def stack(roads: Sequence[Any]) -> Any:
        """The roads as one batched pytree (leading axis: the road)."""
        if len(roads) == 0:
            raise ParameterError("the road set is empty; give at least one road")
        return stack_trees(list(roads))

    def _count(self, vals, grads) -> tuple[float, np.ndarray, np.ndarray]:
        vals, grads = np.asarray(vals), np.asarray(grads)
        n = vals.shape[0]
        self.n_simulations += n
        self.n_gradient_runs += n
        se = grads.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else np.zeros(grads.shape[1])
        return float(vals.mean()), grads.mean(axis=0), se

    def value_and_grad(
        self, u: Sequence[float], scale: float, roads: Any
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """Smooth objective (mean over ``roads``), its gradient w.r.t. the unconstrained
        ``u`` (reverse mode, per road) and the standard error of that mean gradient over
        the roads (0 for one road)."""
        u, s = jnp.asarray(u, float), jnp.asarray(scale, float)
        return self._count(*_value_and_grad(_smooth_one, self._setup(), self._args(), u, s, roads))

    def value_and_grad_at(
        self, values: Sequence[float], scale: float, roads: Any
    ) -> tuple[float, np.ndarray, np.ndarray]:
        """As :meth:`value_and_grad`, in the parameters' own coordinates (config units;
        bounds included, no transform): for box-constrained optimisers."""
        v, s = jnp.asarray(values, float), jnp.asarray(scale, float)
        return self._count(*_value_and_grad(_smooth_at, self._setup(), self._args(), v, s, roads))

    def smooth_values(self, u: Sequence[float], scale: float, roads: Any) -> np.ndarray:
        """Smooth objective per road at the unconstrained ``u`` (forward only)."""
        u, s = jnp.asarray(u, float), jnp.asarray(scale, float)
        out = np.asarray(_smooth_values(self._setup(), self._args(), u, s, roads))
        self.n_simulations += out.shape[0]
        return out

    def exact_values(self, values: Sequence[float], roads: Any) -> np.ndarray:
        """The exact law's objective per road at ``values`` (config units)."""
        v = jnp.asarray(values, float)
        out = np.asarray(_exact_values(self._setup(), self._args(), v, roads))
        self.n_simulations += out.shape[0]
        return out

    def exact_grid(self, points: np.ndarray, roads: Any) -> np.ndarray:
        """The exact law's objective at each of ``points`` (rows, config units) on each
        road: shape ``(n_points, n_roads)``."""
        # One point at a time through the same compiled function as exact_values (one
        # compile; the roads of each point are still one vmap).
        return np.stack([self.exact_values(p, roads) for p in np.asarray(points, float)])

    def metrics_and_jacobian(
        self,
        points: np.ndarray,
        scale: float,
        roads: Any,
        keys: Any,
        names: Sequence[str],
    ) -> tuple[np.ndarray, np.ndarray]:
        """Smooth-surrogate metrics ``names`` (keys of :data:`METRICS`, reported units)
        at each of ``points`` (rows, config units) on each road with its own noise key,
        and their derivatives w.r.t. the parameters (forward mode, one tangent per
        parameter): shapes ``(K, R, M)`` and ``(K, R, M, P)``; ``K * R`` runs counted.

        ``roads`` and ``keys`` are batched (leading axis: the road, as :meth:`stack`
        and ``jnp.stack`` of ``jax.random.PRNGKey``); a peak is its L^p stand-in."""
        pts = jnp.atleast_2d(jnp.asarray(points, float))
        s = jnp.asarray(scale, float)
        val, jac = _metrics_and_jacobian(
            self._setup(), self._args(), pts, s, roads, keys, tuple(names)
        )
        val, jac = np.asarray(val), np.asarray(jac)
        self.n_simulations += val.shape[0] * val.shape[1]
        self.n_gradient_runs += val.shape[0] * val.shape[1]
        return val, jac

    def exact_metrics(
        self, points: np.ndarray, roads: Any, keys: Any, names: Sequence[str]
    ) -> np.ndarray:
        """The exact law's metrics ``names`` at each of ``points`` on each road with its
        own noise key: shape ``(K, R, M)`` (reported units; true peaks)."""
        pts = jnp.atleast_2d(jnp.asarray(points, float))
        out = np.asarray(
            _metrics_exact(self._setup(), self._args(), pts, roads, keys, tuple(names))
        )
        self.n_simulations += out.shape[0] * out.shape[1]
        return out


# -- optimisers -------------------------------------------------------------------------
@dataclass(frozen=True)
class TuningResult:
    """What a tuning run found: the values (config units), the smooth objective's
    history, the width scales used, the standard error of each gradient, the number of
    closed-loop runs, and whether it stopped on a non-finite loss (``diverged``: the
    values are then the last good ones)."""

    values: np.ndarray
    names: tuple[str, ...]
    history: tuple[float, ...]
    scales: tuple[float, ...]
    gradient_se: tuple[tuple[float, ...], ...]
    n_simulations: int
    diverged: bool
    message: str

    def as_dict(self) -> dict[str, float]:
        return {n: float(v) for n, v in zip(self.names, self.values, strict=True)}


def anneal_schedule(start: float, end: float, n: int) -> np.ndarray:
    """Geometric width scales from ``start`` to ``end`` over ``n`` steps (both > 0)."""
    if not (start > 0 and end > 0 and n >= 1):
        raise ParameterError(
            f"anneal_schedule needs start, end > 0 and n >= 1; got {start}, {end}, {n}"
        )
    return np.geomspace(start, end, n) if n > 1 else np.array([end])


def adam_tune(
    problem: ClosedLoopProblem,
    start: Sequence[float],
    roads: Any,
    *,
    steps: int,
    learning_rate: float = 0.3,
    scale_start: float = 1.0,
    scale_end: float = 0.1,
    callback: Callable[[int, np.ndarray, float], None] | None = None,
) -> TuningResult:
    """optax Adam on the unconstrained vector, the width scale annealed geometrically
    from ``scale_start`` to ``scale_end``; returns the last iterate whose loss was
    measured (at the final, narrowest width). A non-finite loss or gradient stops the
    run with the last good values."""
    u = jnp.asarray(problem.space.to_u(start))
    opt = optax.adam(learning_rate)
    state = opt.init(u)
    scales = anneal_schedule(scale_start, scale_end, steps)
    history, ses = [], []
    best_u, diverged, message = u, False, f"{steps} Adam steps"
    n0 = problem.n_simulations
    for k, s in enumerate(scales):
        loss, g, se = problem.value_and_grad(u, float(s), roads)
        if not (math.isfinite(loss) and np.all(np.isfinite(g))):
            diverged = True
            message = f"non-finite loss at step {k}; stopped with the last good parameters"
            break
        history.append(loss)
        ses.append(tuple(float(v) for v in se))
        best_u = u
        if callback is not None:
            callback(k, np.asarray(problem.space.from_u(u)), loss)
        upd, state = opt.update(jnp.asarray(g), state, u)
        u = optax.apply_updates(u, upd)
    values = np.asarray(problem.space.from_u(best_u))
    return TuningResult(
        values,
        problem.space.names,
        tuple(history),
        tuple(float(s) for s in scales[: len(history)]),
        tuple(ses),
        problem.n_simulations - n0,
        diverged,
        message,
    )


def lbfgsb_tune(
    problem: ClosedLoopProblem,
    start: Sequence[float],
    roads: Any,
    *,
    scale: float,
    max_iter: int = 20,
    max_evaluations: int | None = None,
    callback: Callable[[int, np.ndarray, float], None] | None = None,
) -> TuningResult:
    """SciPy's L-BFGS-B on the parameters themselves, their bounds as box constraints
    (reachable: no transform), the smooth objective at a fixed width ``scale`` and its
    reverse-mode gradient (:meth:`ClosedLoopProblem.value_and_grad_at`).

    ``max_evaluations`` caps the gradient evaluations (each one closed loop per road);
    the run then returns the evaluated point of lowest loss. A non-finite loss stops
    the run with the last good values. ``callback(k, values, loss)`` follows each
    gradient evaluation ``k``.
    """
    from scipy.optimize import minimize

    space = problem.space
    lo, hi = space.lower, space.upper
    history, ses, good = [], [], [np.asarray(start, float)]
    n0 = problem.n_simulations

    class _Stop(Exception):
        pass

    class _Budget(Exception):
        pass

    def f(x):
        if max_evaluations is not None and len(history) >= max_evaluations:
            raise _Budget
        x = np.clip(x, lo, hi)
        loss, g, se = problem.value_and_grad_at(x, scale, roads)
        if not (math.isfinite(loss) and np.all(np.isfinite(g))):
            raise _Stop
        history.append(loss)
        ses.append(tuple(float(v) for v in se))
        good.append(x)
        if callback is not None:
            callback(len(history) - 1, x, loss)
        return loss, g

    diverged, message = False, ""
    try:
        res = minimize(
            f,
            np.asarray(start, float),
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(lo, hi, strict=True)),
            options={"maxiter": max_iter},
        )
        x, message = res.x, f"L-BFGS-B: {res.message}"
    except _Stop:
        diverged, x = True, good[-1]
        message = "non-finite loss; stopped with the last good parameters"
    except _Budget:
        x = good[1 + int(np.argmin(history))]
        message = f"L-BFGS-B: {max_evaluations} evaluations used; the lowest-loss point"
    return TuningResult(
        np.asarray(x, float),
        space.names,
        tuple(history),
        (float(scale),) * len(history),
        tuple(ses),
        problem.n_simulations - n0,
        diverged,
        str(message),
    )


@dataclass(frozen=True)
class ParetoResult:
    """What :func:`adam_pareto` found for each of ``K`` weightings: the chosen values
    (config units, shape ``(K, P)``: per weighting the iterate of lowest exact
    objective on the tuning roads), that exact objective, the smooth and exact
    objectives per step (``(steps, K)``), the width scales, the closed-loop runs and
    which weightings stopped on a non-finite loss."""

    values: np.ndarray
    exact_objective: np.ndarray
    smooth_history: np.ndarray
    exact_history: np.ndarray
    scales: tuple[float, ...]
    n_simulations: int
    diverged: np.ndarray


def adam_pareto(
    problem: ClosedLoopProblem,
    start: Sequence[float],
    roads: Any,
    keys: Any,
    names: Sequence[str],
    coef: np.ndarray,
    *,
    steps: int,
    learning_rate: float = 0.3,
    scale_start: float = 1.0,
    scale_end: float = 0.3,
    callback: Callable[[int, np.ndarray], None] | None = None,
) -> ParetoResult:
    """Adam on ``K`` weightings at once, batched by ``vmap``: weighting ``k`` minimises
    ``J_k = sum_{r, m} coef[k, r, m] * metric_m(road r)`` (``coef`` of shape
    ``(K, R, M)``, ``M = len(names)``), each from ``start`` in the sigmoid space
    (between the logs of the bounds for a log parameter, as :meth:`TuningSpace.from_u`), the
    width scale annealed geometrically. Each step evaluates the smooth metrics and
    their forward-mode derivatives and the exact law's metrics at the same points;
    the returned values are, per weighting, the iterate of lowest exact ``J_k`` (all
    on ``roads``, the tuning roads). A weighting whose loss turns non-finite stops
    there (its last good iterate stays eligible). ``callback(k, exact_objectives)``
    follows step ``k`` (the exact ``J`` per weighting, ``inf`` where stopped)."""
    space = problem.space
    coef = np.asarray(coef, float)
    n_k = coef.shape[0]
    lo, hi = space.lower, space.upper
    u = np.repeat(space.to_u(start)[None, :], n_k, axis=0)
    opt = optax.adam(learning_rate)
    state = opt.init(jnp.asarray(u))
    scales = anneal_schedule(scale_start, scale_end, steps)
    smooth_h, exact_h, pts_h = [], [], []
    alive = np.ones(n_k, bool)
    n0 = problem.n_simulations
    logs = np.asarray(space.logs, bool)
    # a log parameter's sigmoid spans the logs of its bounds (TuningSpace.from_u)
    lo_t, hi_t = _transformed_bounds(lo, hi, logs)
    for s in scales:
        sig = 1.0 / (1.0 + np.exp(-u))
        if logs.any():
            y = lo_t + (hi_t - lo_t) * sig
            x = np.where(logs, np.exp(np.where(logs, y, 0.0)), y)
            dx_du = (hi_t - lo_t) * sig * (1.0 - sig) * np.where(logs, x, 1.0)
        else:
            x = lo + (hi - lo) * sig
        val, jac = problem.metrics_and_jacobian(x, float(s), roads, keys, names)
        ex = problem.exact_metrics(x, roads, keys, names)
        loss = np.einsum("krm,krm->k", coef, val)
        g_x = np.einsum("krm,krmp->kp", coef, jac)
        ok = np.isfinite(loss) & np.all(np.isfinite(g_x), axis=1)
        alive &= ok
        j_ex = np.einsum("krm,krm->k", coef, ex)
        smooth_h.append(np.where(alive, loss, np.nan))
        exact_h.append(np.where(alive & np.isfinite(j_ex), j_ex, np.inf))
        pts_h.append(x)
        if callback is not None:
            callback(len(exact_h) - 1, exact_h[-1])
        if not alive.any():
            break
        g_u = g_x * dx_du if logs.any() else g_x * (hi - lo) * sig * (1.0 - sig)
        g_u = np.where(alive[:, None], g_u, 0.0)
        upd, state = opt.update(jnp.asarray(g_u), state, jnp.asarray(u))
        u = np.where(alive[:, None], np.asarray(optax.apply_updates(jnp.asarray(u), upd)), u)
    exact_h_arr = np.asarray(exact_h)
    best = np.argmin(exact_h_arr, axis=0)
    pts = np.asarray(pts_h)
    return ParetoResult(
        pts[best, np.arange(n_k)],
        exact_h_arr[best, np.arange(n_k)],
        np.asarray(smooth_h),
        exact_h_arr,
        tuple(float(v) for v in scales[: len(smooth_h)]),
        problem.n_simulations - n0,
        ~alive,
    )
