"""The offline optimal bound of semi-active control on the quarter car, computed two ways.

With the whole road known in advance, the best current command sequence of a run
bounds what any causal semi-active controller can reach on that road (Savaresi & Spelta
2007; Poussot-Vassal et al. 2010, the "optimal" semi-active bound). The problem:

``min_u J(u) = mean_k sum_i w_i y_i(t_k)^2``  subject to  ``i_min <= u_k <= i_max``,

with ``J`` of :func:`design.objective.objective` over the outputs ``body_acc``
[m/s^2], ``suspension_travel`` [m] and ``tyre_load`` [N] at the control instants
``t_k = k / control_rate_hz`` of the simulator (:func:`workbench.simulate.closed_loop`):
the command ``u_k`` is held over ``[t_k, t_(k+1))``, the plant is integrated by
``integration_rate_hz / control_rate_hz`` RK4 steps per period with the road at the
stage times of :func:`workbench.simulate.stage_times`, and the outputs at ``t_k`` come
from the state there (and the command held before ``t_k``). The last command acts only
after the last control instant, so it does not enter ``J``: both methods optimise the
first ``n_steps - 1`` and return the last equal to the one before.

Two independent solutions of the same problem:

- :func:`bound_jax`: single shooting, ``J`` and its exact gradient by ``jax.value_and_grad``
  through the simulator's own loop with :class:`CommandSequence`, minimised by scipy's
  L-BFGS-B over the commands scaled to ``[0, 1]``;
- :func:`bound_casadi`: multiple shooting in CasADi, a symbolic copy of the plant's
  right-hand side (:func:`symbolic_rhs`), one function per control period mapped over the
  run, the states at the control instants as variables and one large sparse NLP solved
  by IPOPT (MUMPS) with the exact Hessian.

Both results are scored the same way: the currents are simulated by
:func:`workbench.simulate.simulate` and ``J`` taken on the trajectory's signals.
"""

from __future__ import annotations

import atexit
import contextlib
import functools
import math
import shutil
import tempfile
import time
import warnings
from collections.abc import Callable, Mapping
from typing import Any, NamedTuple

import casadi as ca
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.optimize

from design.objective import check_weights, objective
from workbench.controllers import Controller
from workbench.quarter_car import QuarterCar
from workbench.simulate import (
    INTEGRATION_RATE_HZ,
    check_road_length,
    closed_loop,
    loop_timing,
    simulate,
)
from workbench.validate import ParameterError, check_range

__all__ = [
    "BOUND_OUTPUTS",
    "BoundResult",
    "CommandSequence",
    "bound_casadi",
    "bound_jax",
    "sequence_cost",
    "stage_roads",
    "symbolic_period",
    "symbolic_rhs",
]

# The outputs J may weigh (design.objective's quarter-car outputs); the CasADi copy
# reproduces exactly these.
BOUND_OUTPUTS = ("body_acc", "suspension_travel", "tyre_load")

# L-BFGS-B keeps its iterates this fraction of the range inside the box: the plant clips
# the command to [i_min, i_max], and at the clip's kink JAX's derivative is the mean of
# the two one-sided ones (half the gradient). The shift changes J by ~1e-9 relative.
_BOX_MARGIN = 1e-9


class CommandSequence(Controller):
    """Plays a given current sequence back, one entry per control period.

    Traceable (``jit``, ``grad``, ``vmap`` through ``currents``): its state is the step
    counter. Past the end of the sequence it holds the last entry.

    Attributes
    ----------
    currents : jax.Array
        Command of each control period [A], shape ``(n_steps, *input_shape)``
        (``(n_steps,)`` on the quarter car); the plant clips it to ``[i_min, i_max]``.
    """

    currents: jax.Array = eqx.field(converter=jnp.asarray)

    def __check_init__(self) -> None:
        if jnp.ndim(self.currents) < 1 or jnp.shape(self.currents)[0] < 1:
            raise ParameterError(
                f"CommandSequence.currents has shape {jnp.shape(self.currents)}; "
                "need (n_steps, ...) with n_steps >= 1"
            )
        check_range("CommandSequence", "currents", self.currents, 0.0, 3.0)

    def init(self, plant: Any, params: Any) -> jax.Array:
        return jnp.zeros((), dtype=jnp.int32)

    def step(self, state, obs, ctx):
        i = jnp.minimum(state, self.currents.shape[0] - 1)
        return state + 1, self.currents[i]


class BoundResult(NamedTuple):
    """An optimal command sequence and how it was found.

    Attributes
    ----------
    currents : np.ndarray
        Command of each control period [A], shape ``(n_steps,)``.
    cost : float
        ``J`` of ``currents`` re-evaluated by :func:`workbench.simulate.simulate` and
        :func:`design.objective.objective` (the same scoring for both methods).
    solver_cost : float
        ``J`` as the solver itself last evaluated it.
    iterations : int
        Solver iterations (L-BFGS-B or IPOPT).
    wall_time_s : float
        Wall time of the whole call [s], including compilation or NLP construction
        unless an earlier call of the same size left it cached.
    status : str
        The solver's exit message.
    success : bool
        Whether the solver reports convergence.
    """

    currents: np.ndarray
    cost: float
    solver_cost: float
    iterations: int
    wall_time_s: float
    status: str
    success: bool


# --------------------------------------------------------------------------- shared


class _Problem(NamedTuple):
    n_steps: int
    n_substeps: int
    dt: float  # control period [s]
    i_min: float
    i_max: float
    weights: dict[str, float]


def _problem(plant, params, road, duration_s, weights, control_rate_hz, integration_rate_hz, who):
    if not isinstance(plant, QuarterCar):
        raise ParameterError(f"{who}: plant is a {type(plant).__name__}; allowed: QuarterCar")
    timing = loop_timing(duration_s, control_rate_hz, integration_rate_hz)
    if timing.n_steps < 2:
        raise ParameterError(
            f"{who}: duration_s = {duration_s!r} s gives {timing.n_steps} control period(s); "
            "the bound needs at least 2 (the last command does not enter J)"
        )
    check_road_length(road, duration_s)
    w = check_weights(weights, BOUND_OUTPUTS, where=f"{who} weights")
    lo, hi = float(params.damper.i_min), float(params.damper.i_max)
    return _Problem(timing.n_steps, timing.n_substeps, timing.dt, lo, hi, w)


def _start(u0, prob: _Problem, who: str) -> np.ndarray:
    """The start commands of the first ``n_steps - 1`` periods [A]."""
    n = prob.n_steps - 1
    if u0 is None:
        # Mid-range: the same neutral start for both methods, away from the bounds where
        # an interior-point method would begin with tiny steps.
        return np.full(n, 0.5 * (prob.i_min + prob.i_max))
    u = np.asarray(u0, dtype=float)
    if u.ndim == 0:
        u = np.full(n, float(u))
    elif u.shape == (prob.n_steps,):
        u = u[:n]
    if u.shape != (n,):
        raise ParameterError(
            f"{who}: u0 has shape {np.shape(u0)}; need a number or shape ({prob.n_steps},)"
        )
    if not np.all(np.isfinite(u)):
        raise ParameterError(f"{who}: u0 has non-finite entries")
    return np.clip(u, prob.i_min, prob.i_max)


def _full(u: np.ndarray, prob: _Problem) -> np.ndarray:
    # The last command does not enter J; hold the one before so the sequence has no jump.
    u = np.clip(np.asarray(u, dtype=float), prob.i_min, prob.i_max)
    return np.concatenate([u, u[-1:]])


def _score(plant, params, road, duration_s, currents, prob, control_rate_hz, integration_rate_hz):
    traj = simulate(
        plant,
        params,
        CommandSequence(jnp.asarray(currents)),
        road,
        duration_s,
        control_rate_hz=control_rate_hz,
        integration_rate_hz=integration_rate_hz,
    )
    return float(objective(traj.signals, prob.weights))


def _check_positive_int(who: str, name: str, value: Any) -> int:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
        raise ParameterError(f"{who}: {name} = {value!r} must be an integer >= 1")
    return value


def _check_tol(who: str, tol: Any) -> float:
    ok = isinstance(tol, int | float) and not isinstance(tol, bool)
    if not (ok and math.isfinite(tol) and tol > 0):
        raise ParameterError(f"{who}: tol = {tol!r} must be a finite number > 0")
    return float(tol)


# --------------------------------------------------------------------------- JAX


@eqx.filter_jit
def _cost_and_grad(plant, params, road, currents, weights, duration_s, control, integ):
    """``J`` of ``currents`` and its gradient [1/A]; compiled once per problem size."""

    def cost(u):
        traj = closed_loop(
            plant,
            params,
            CommandSequence(u),
            road,
            duration_s=duration_s,
            control_rate_hz=control,
            integration_rate_hz=integ,
        )
        return objective(traj.signals, dict(weights))

    return jax.value_and_grad(cost)(currents)


def sequence_cost(
    plant: QuarterCar,
    params,
    road: Callable,
    duration_s: float,
    weights: Mapping[str, float],
    *,
    control_rate_hz: float = 400.0,
    integration_rate_hz: float = INTEGRATION_RATE_HZ,
) -> Callable[[Any], tuple[float, np.ndarray]]:
    """``J`` of a command sequence and its gradient, through the simulator's own loop.

    Parameters
    ----------
    plant, params : the quarter car and its parameters.
    road : callable ``road(t)`` [m] covering ``duration_s``.
    duration_s : length of the run [s].
    weights : output name -> weight (:func:`design.objective.check_weights`; outputs
        :data:`BOUND_OUTPUTS`).
    control_rate_hz, integration_rate_hz : the simulator's rates [Hz].

    Returns
    -------
    ``f(currents) -> (J, dJ/dcurrents)``: ``currents`` [A] of shape ``(n_steps,)``, J
    dimensionless (units carried by the weights), the gradient in 1/A, both NumPy.
    Jitted by :func:`jax.value_and_grad` of :func:`workbench.simulate.closed_loop`; one
    compilation per problem size and weights.
    """
    prob = _problem(
        plant, params, road, duration_s, weights, control_rate_hz, integration_rate_hz,
        "sequence_cost",
    )  # fmt: skip
    w = tuple(sorted(prob.weights.items()))

    def f(currents):
        u = jnp.asarray(currents, dtype=float)
        if u.shape != (prob.n_steps,):
            raise ParameterError(
                f"sequence_cost: currents has shape {u.shape}; need ({prob.n_steps},)"
            )
        v, g = _cost_and_grad(
            plant, params, road, u, w, duration_s, control_rate_hz, integration_rate_hz
        )
        return float(v), np.asarray(g)

    return f


def bound_jax(
    plant: QuarterCar,
    params,
    road: Callable,
    duration_s: float,
    weights: Mapping[str, float],
    *,
    control_rate_hz: float = 400.0,
    integration_rate_hz: float = INTEGRATION_RATE_HZ,
    u0: Any = None,
    max_iter: int = 2000,
    tol: float = 1e-10,
    history: int = 20,
) -> BoundResult:
    """The offline optimal command sequence by L-BFGS-B with JAX gradients.

    Single shooting: the decision is the command of each control period, scaled to
    ``s = (u - i_min) / (i_max - i_min)`` in ``[0, 1]``, the cost ``J(u) / J(u0)`` (so
    that L-BFGS-B's tolerances are relative), its gradient exact by reverse mode through
    :func:`workbench.simulate.closed_loop`.

    Parameters
    ----------
    plant, params : the quarter car and its parameters (``i_min``, ``i_max`` [A] of the
        damper are the box).
    road : callable ``road(t)`` [m] covering ``duration_s``.
    duration_s : length of the run [s] (at least two control periods).
    weights : output name -> weight, e.g. ``{"body_acc": 1.0}`` (comfort); outputs
        :data:`BOUND_OUTPUTS`, see :func:`design.objective.check_weights`.
    control_rate_hz, integration_rate_hz : the simulator's rates [Hz].
    u0 : start commands [A], a number or shape ``(n_steps,)``; default mid-range
        ``(i_min + i_max) / 2``.
    max_iter : most L-BFGS-B iterations.
    tol : stop when ``J`` falls by less than ``tol`` (relative) over an iteration, or the
        largest projected-gradient entry of ``J / J(u0)`` w.r.t. ``s`` is below ``tol``.
    history : L-BFGS-B's number of stored correction pairs.

    Returns
    -------
    BoundResult, ``cost`` re-evaluated by :func:`workbench.simulate.simulate`.

    Raises
    ------
    ParameterError
        For another plant, a bad duration, rate, weight, start or solver setting.
    """
    t_start = time.perf_counter()
    who = "bound_jax"
    prob = _problem(
        plant, params, road, duration_s, weights, control_rate_hz, integration_rate_hz, who
    )
    max_iter = _check_positive_int(who, "max_iter", max_iter)
    history = _check_positive_int(who, "history", history)
    tol = _check_tol(who, tol)
    span = prob.i_max - prob.i_min
    u_start = _start(u0, prob, who)
    if span <= 0.0:  # nothing to choose
        u = _full(u_start, prob)
        j = _score(plant, params, road, duration_s, u, prob, control_rate_hz, integration_rate_hz)
        return BoundResult(u, j, j, 0, time.perf_counter() - t_start, "i_min = i_max", True)
    f = sequence_cost(
        plant, params, road, duration_s, prob.weights,
        control_rate_hz=control_rate_hz, integration_rate_hz=integration_rate_hz,
    )  # fmt: skip

    def currents(s):
        return _full(prob.i_min + span * s, prob)

    j0, _ = f(currents(np.clip((u_start - prob.i_min) / span, 0.0, 1.0)))
    scale = 1.0 / j0 if j0 > 0 else 1.0

    def fun(s):
        v, g = f(currents(s))
        # The last period's command does not enter J (its gradient is zero).
        return v * scale, g[:-1] * (span * scale)

    s0 = np.clip((u_start - prob.i_min) / span, _BOX_MARGIN, 1.0 - _BOX_MARGIN)
    res = scipy.optimize.minimize(
        fun,
        s0,
        jac=True,
        method="L-BFGS-B",
        bounds=scipy.optimize.Bounds(_BOX_MARGIN, 1.0 - _BOX_MARGIN),
        options={
            "maxiter": max_iter,
            "maxfun": 2 * max_iter,
            "maxcor": history,
            "ftol": tol,
            "gtol": tol,
        },
    )
    s = np.asarray(res.x)
    # Entries L-BFGS-B left on the (shrunk) box sit on the true bounds.
    s = np.where(s <= 2 * _BOX_MARGIN, 0.0, np.where(s >= 1.0 - 2 * _BOX_MARGIN, 1.0, s))
    u = currents(s)
    j = _score(plant, params, road, duration_s, u, prob, control_rate_hz, integration_rate_hz)
    return BoundResult(
        u,
        j,
        float(res.fun) / scale,
        int(res.nit),
        time.perf_counter() - t_start,
        str(res.message),
        bool(res.success),
    )


# --------------------------------------------------------------------------- CasADi


def _floats(params) -> tuple[float, ...]:
    """Every number the quarter car's rhs needs, as Python floats (a hashable key)."""
    d = params.damper
    return (
        float(params.m_s),
        float(params.m_u),
        float(params.k_s),
        float(params.k_t),
        float(params.lam),
        float(params.beta),
        *(float(getattr(d, n)) for n in _DAMPER_FIELDS),
    )


_DAMPER_FIELDS = (
    "c0", "c1", "k0", "k1", "alpha", "alpha1", "gamma", "zeta", "A", "n",
    "i_min", "i_max", "tau_coil",
)  # fmt: skip


def _rhs_function(key: tuple[float, ...], clip: bool) -> ca.Function:
    m_s, m_u, k_s, k_t, lam, beta, *dv = key
    d = dict(zip(_DAMPER_FIELDS, dv, strict=True))
    x = ca.SX.sym("x", 6)
    u = ca.SX.sym("u")
    r = ca.SX.sym("r")
    z_s, z_u, v_s, v_u, z_bw, i_coil = (x[j] for j in range(6))
    stroke, rate = z_s - z_u, v_s - v_u
    # Damper, eq. (1)-(3): viscous and stiffness terms affine in the coil current.
    f_damper = (
        (d["c1"] * i_coil + d["c0"]) * rate
        + (d["k1"] * i_coil + d["k0"]) * stroke
        + (d["alpha"] + d["alpha1"] * i_coil) * z_bw
    )
    # Eq. (9) through the linkage (Appendix B): force on the lower arm, lever ratio.
    f_arm = (k_s * (z_u - z_s) - f_damper) / math.cos(beta)
    f_tyre = k_t * (r - z_u)
    a_s = lam * f_arm / m_s
    a_u = (-lam * f_arm + f_tyre) / m_u
    # Bouc-Wen, eq. (1): |z|^n and z |z|^(n-1); n = 1 skips the power, as the JAX model.
    abs_z = ca.fabs(z_bw)
    abs_zn = abs_z if d["n"] == 1.0 else abs_z ** d["n"]
    signed_zn = z_bw if d["n"] == 1.0 else ca.sign(z_bw) * abs_zn
    zdot = -d["gamma"] * ca.fabs(rate) * signed_zn - d["zeta"] * rate * abs_zn + d["A"] * rate
    cmd = ca.fmin(ca.fmax(u, d["i_min"]), d["i_max"]) if clip else u
    idot = (cmd - i_coil) / d["tau_coil"]
    xdot = ca.vertcat(v_s, v_u, a_s, a_u, zdot, idot)
    return ca.Function("qc_rhs", [x, u, r], [xdot], ["x", "u", "road"], ["xdot"])


def symbolic_rhs(params, *, clip: bool = True) -> ca.Function:
    """Symbolic (CasADi SX) copy of :meth:`workbench.quarter_car.QuarterCar.rhs`.

    Parameters
    ----------
    params : QuarterCarParams with concrete numbers (taken as floats).
    clip : clip the command to ``[i_min, i_max]`` as the plant's coil does; the NLP
        leaves it out, where the bounds on the command make it the identity and its kink
        would only disturb the Hessian.

    Returns
    -------
    ``qc_rhs(x[6], u, road) -> xdot[6]``: state ``[z_s, z_u, v_s, v_u, z_bw, i_coil]``
    (m, m, m/s, m/s, -, A), command [A], road height [m].
    """
    return _rhs_function(_floats(params), clip)


@functools.cache
def _jit_directory() -> str:
    """One temporary directory per process for CasADi's jit sources and objects."""
    path = tempfile.mkdtemp(prefix="bound_jit_")
    atexit.register(shutil.rmtree, path, True)
    return path


def _in_jit_directory(jit: bool):
    # CasADi 3.8 leaves a copy of each jit source in the working directory (it cleans up
    # only its own directory): build and solve from the temporary one.
    return contextlib.chdir(_jit_directory()) if jit else contextlib.nullcontext()


def _jit_options(jit: bool) -> dict:
    if not jit:
        return {}
    one = {
        "jit": True,
        "compiler": "shell",
        "jit_cleanup": True,
        "jit_options": {
            "compiler": shutil.which("gcc") or "gcc",
            "flags": ["-O1"],  # -O0: ~25 % less compile time, twice the solve time
            "directory": _jit_directory() + "/",
            "verbose": False,
        },
    }
    # The NLP's Jacobian and Hessian are derivatives of the period function of first and
    # second order: compile those too (each is small; the whole NLP's code is not).
    return dict(one, der_options=dict(one, der_options=dict(one)))


@functools.lru_cache(maxsize=8)
def _period_function(key, h, n_substeps, clip, jit) -> ca.Function:
    rhs = _rhs_function(key, clip)
    x = ca.SX.sym("x", 6)
    u = ca.SX.sym("u")
    r = ca.SX.sym("r", 3 * n_substeps)
    xj = x
    for j in range(n_substeps):
        # Road at t_j, t_j + h/2, t_j + h (stage_roads' layout), arithmetic as the simulator.
        r0, r1, r2 = r[3 * j], r[3 * j + 1], r[3 * j + 2]
        k1 = rhs(xj, u, r0)
        k2 = rhs(xj + 0.5 * h * k1, u, r1)
        k3 = rhs(xj + 0.5 * h * k2, u, r1)
        k4 = rhs(xj + h * k3, u, r2)
        xj = xj + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return ca.Function("qc_period", [x, u, r], [xj], ["x", "u", "roads"], ["x_next"],
                       _jit_options(jit))  # fmt: skip


def symbolic_period(
    params,
    *,
    control_rate_hz: float = 400.0,
    integration_rate_hz: float = INTEGRATION_RATE_HZ,
    clip: bool = True,
    jit: bool = False,
) -> ca.Function:
    """One control period of the simulator in CasADi: RK4 substeps with the command held.

    Returns
    -------
    ``qc_period(x[6], u, roads[3 n_substeps]) -> x_next[6]``: the state one control
    period later; ``roads`` the road heights [m] at the RK4 stage times of the period,
    ``(t_j, t_j + h/2, t_j + h)`` for substep ``j`` in order (a row of
    :func:`stage_roads`, flattened). ``jit`` compiles it and its derivatives with gcc.
    """
    timing = loop_timing(1.0 / control_rate_hz, control_rate_hz, integration_rate_hz)
    h = timing.dt / timing.n_substeps
    return _period_function(_floats(params), h, timing.n_substeps, clip, bool(jit))


def stage_roads(road: Callable, n_steps: int, dt: float, n_substeps: int) -> np.ndarray:
    """Road heights [m] at the RK4 stage times of every control period.

    Returns
    -------
    Array of shape ``(n_steps, n_substeps, 3)``: entry ``[k, j]`` is the road at
    ``(t_j, t_j + h/2, t_j + h)``, ``t_j = k dt + j h``, ``h = dt / n_substeps`` [s], the
    times computed with the same floating-point operations as
    :func:`workbench.simulate.stage_times`; ``[k, 0, 0]`` is the road at ``t_k``.
    """
    h = dt / n_substeps
    t = np.arange(n_steps) * dt
    t_j = t[:, None] + np.asarray([j * h for j in range(n_substeps)])[None, :]
    ts = np.stack([t_j, t_j + 0.5 * h, t_j + h], axis=-1)
    return np.asarray(_road_at(road, jnp.asarray(ts.ravel()))).reshape(ts.shape)


@eqx.filter_jit
def _road_at(road, t):
    return jax.vmap(road)(t)


def _output_function(key, weights: tuple[tuple[str, float], ...]) -> ca.Function:
    """``sum_i w_i y_i^2`` at one control instant from ``(x, u_prev, road)``."""
    rhs = _rhs_function(key, False)
    k_t = key[3]
    x = ca.SX.sym("x", 6)
    u = ca.SX.sym("u")
    r = ca.SX.sym("r")
    outputs = {
        # The body acceleration of the derivative at t_k with the command held before
        # t_k, as the simulator's signals (the command reaches it only via the coil).
        "body_acc": rhs(x, u, r)[2],
        "suspension_travel": x[0] - x[1],
        "tyre_load": k_t * (r - x[1]),
    }
    total = 0
    for name, w in weights:
        if w != 0.0:
            total = total + w * outputs[name] ** 2
    return ca.Function("qc_stage_cost", [x, u, r], [total])


class _NLP(NamedTuple):
    solver: ca.Function
    period: ca.Function
    stage: ca.Function


@functools.lru_cache(maxsize=4)
def _build_nlp(key, h, n_substeps, n_steps, weights, jit, hessian, tol, max_iter) -> _NLP:
    n = n_steps - 1  # periods whose command enters J
    period = _period_function(key, h, n_substeps, False, jit)
    stage = _output_function(key, weights)
    # Decision: column k = [u_k; x_(k+1)], so the NLP's variables run period by period.
    w_flat = ca.MX.sym("w", 7 * n)
    w = ca.reshape(w_flat, 7, n)
    u, x_next = w[0, :], w[1:, :]
    roads = ca.MX.sym("roads", 3 * n_substeps, n)  # stage roads of periods 0 .. n-1
    road_t = ca.MX.sym("road_t", 1, n_steps)  # road at every control instant
    x0 = ca.MX.sym("x0", 6)
    u_before = ca.MX.sym("u_before")  # command held before t_0
    scale = ca.MX.sym("scale")  # n_steps / J of the start (see bound_casadi)
    x_all = ca.horzcat(x0, x_next)  # x_0 .. x_(n_steps - 1)
    defects = period.map(n)(x_all[:, :n], u, roads) - x_next
    u_prev = ca.horzcat(u_before, u)  # command held before each instant
    cost = ca.sum2(stage.map(n_steps)(x_all, u_prev, road_t)) / n_steps
    nlp = {
        "x": w_flat,
        "f": scale * cost,
        "g": ca.vec(defects),
        "p": ca.vertcat(ca.vec(roads), ca.vec(road_t), x0, u_before, scale),
    }
    opts = {
        "print_time": False,
        "ipopt.print_level": 0,
        "ipopt.sb": "yes",
        "ipopt.linear_solver": "mumps",
        "ipopt.tol": tol,
        "ipopt.max_iter": max_iter,
        "ipopt.hessian_approximation": hessian,
    }
    return _NLP(ca.nlpsol("qc_bound", "ipopt", nlp, opts), period, stage)


def bound_casadi(
    plant: QuarterCar,
    params,
    road: Callable,
    duration_s: float,
    weights: Mapping[str, float],
    *,
    control_rate_hz: float = 400.0,
    integration_rate_hz: float = INTEGRATION_RATE_HZ,
    u0: Any = None,
    max_iter: int = 500,
    tol: float = 1e-8,
    hessian: str = "exact",
    jit: bool | None = None,
) -> BoundResult:
    """The offline optimal command sequence as one sparse NLP, CasADi + IPOPT (MUMPS).

    Multiple shooting on the simulator's grid: the commands ``u_0 .. u_(n-2)`` and the
    states at the control instants ``x_1 .. x_(n-1)`` are the variables, one period of
    RK4 substeps (:func:`symbolic_period`, the road at the stage times as NLP parameters
    from :func:`stage_roads`) links consecutive states, and ``J`` is evaluated from those
    states with the command held before each instant. The start: the commands ``u0`` and
    the states they give (the period function accumulated over the run).

    Parameters
    ----------
    plant, params, road, duration_s, weights, control_rate_hz, integration_rate_hz, u0
        As :func:`bound_jax`.
    max_iter : most IPOPT iterations.
    tol : IPOPT's ``tol``, on the NLP with the cost ``n_steps J / J(u0)`` (each command's
        gradient of order one) and the shooting defects in SI units.
    hessian : ``"exact"`` (CasADi's second derivatives: ~20 iterations on 20 s, the
        fastest) or ``"limited-memory"`` (~30 iterations, slower).
    jit : compile the period function and its first and second derivatives with gcc
        (10-15 s, once per process and parameter set; then a 20 s run solves in ~10 s
        instead of ~60 s); default: when gcc is on the PATH. Falls back to no jit, with
        a warning, when compiling fails.

    Returns
    -------
    BoundResult, ``cost`` re-evaluated by :func:`workbench.simulate.simulate`.

    Raises
    ------
    ParameterError
        For another plant, a bad duration, rate, weight, start or solver setting.
    """
    t_start = time.perf_counter()
    who = "bound_casadi"
    prob = _problem(
        plant, params, road, duration_s, weights, control_rate_hz, integration_rate_hz, who
    )
    max_iter = _check_positive_int(who, "max_iter", max_iter)
    tol = _check_tol(who, tol)
    if hessian not in ("exact", "limited-memory"):
        raise ParameterError(f"{who}: hessian = {hessian!r}; allowed: 'exact', 'limited-memory'")
    jit = shutil.which("gcc") is not None if jit is None else bool(jit)
    u_start = _start(u0, prob, who)
    key = _floats(params)
    n_sub = prob.n_substeps
    h = prob.dt / n_sub
    weights_key = tuple(sorted(prob.weights.items()))
    try:
        with _in_jit_directory(jit):
            nlp = _build_nlp(key, h, n_sub, prob.n_steps, weights_key, jit, hessian, tol, max_iter)
    except RuntimeError as err:  # no working C toolchain after all
        if not jit:
            raise
        warnings.warn(
            f"{who}: compiling the NLP's functions failed ({err}); solving without jit",
            RuntimeWarning,
            stacklevel=2,
        )
        jit = False
        nlp = _build_nlp(key, h, n_sub, prob.n_steps, weights_key, jit, hessian, tol, max_iter)
    n = prob.n_steps - 1
    rs = stage_roads(road, prob.n_steps, prob.dt, n_sub)
    roads = rs[:n].reshape(n, 3 * n_sub).T
    road_t = rs[:, 0, 0]
    # The plant's initial state: static equilibrium on the road at t = 0, coil at i_min.
    x0 = np.array([road_t[0], road_t[0], 0.0, 0.0, 0.0, prob.i_min])
    u_before = prob.i_min  # QuarterCar.initial_command
    with _in_jit_directory(jit):
        x_start = np.asarray(nlp.period.mapaccum(n)(x0, u_start[None, :], roads))
        x_all = np.hstack([x0[:, None], x_start])
        u_prev = np.concatenate([[u_before], u_start])[None, :]
        j0 = float(ca.sum2(nlp.stage.map(prob.n_steps)(x_all, u_prev, road_t[None, :])))
        j0 /= prob.n_steps
        # J relative to the start, times the number of periods: each command's gradient is
        # then of order one, and IPOPT's complementarity tolerance leaves the commands on
        # their bounds to ~tol (with J itself, ~n_steps x tol: J 2e-5 high at 20 s).
        scale = prob.n_steps / j0 if j0 > 0 else float(prob.n_steps)
        w0 = np.vstack([u_start[None, :], x_start])
        lbw = np.full((7, n), -np.inf)
        ubw = np.full((7, n), np.inf)
        lbw[0], ubw[0] = prob.i_min, prob.i_max
        p = np.concatenate([roads.ravel(order="F"), road_t, x0, [u_before, scale]])
        sol = nlp.solver(
            x0=w0.ravel(order="F"),
            lbx=lbw.ravel(order="F"),
            ubx=ubw.ravel(order="F"),
            lbg=0.0,
            ubg=0.0,
            p=p,
        )
        stats = nlp.solver.stats()
    w_opt = np.asarray(sol["x"]).reshape(7, n, order="F")
    u = _full(w_opt[0], prob)
    j = _score(plant, params, road, duration_s, u, prob, control_rate_hz, integration_rate_hz)
    return BoundResult(
        u,
        j,
        float(sol["f"]) / scale,
        int(stats.get("iter_count", -1)),
        time.perf_counter() - t_start,
        str(stats.get("return_status", "")),
        bool(stats.get("success", False)),
    )
