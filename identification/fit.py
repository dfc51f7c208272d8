"""Simulation-error fitting: Levenberg-Marquardt (JAX Jacobians), Adam, multi-start.

The loss is the free-run simulation error ``r = w (y_sim(theta) - y)`` over every
dataset (each simulated from its own initial state), with gradients and
Jacobians taken through the simulator. Parameters are optimised in the
unconstrained space of :class:`~identification.params.ParameterSpace`.
Standard errors come from the Gauss-Newton covariance
``sigma^2 (J^T J)^-1`` with ``sigma^2 = |r|^2 / (N - p)``.
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np
import optax

from identification.data import DataError, Dataset
from identification.models import IdentModel
from identification.params import BoundsError, ParameterSpace

__all__ = [
    "Covariance",
    "FitProblem",
    "FitResult",
    "LMResult",
    "adam",
    "covariance",
    "covariance_from_jacobian",
    "fit",
    "levenberg_marquardt",
    "multistart_points",
]

WEIGHTINGS = ("none", "peak", "rms")


@dataclass(frozen=True)
class _Group:
    """Datasets of equal length and step, simulated together by ``vmap``."""

    names: tuple[str, ...]
    dt: float
    inputs: dict[str, jax.Array]  # each (g, ...) stacked
    target: jax.Array  # (g, n)
    weight: jax.Array  # (g,)
    mask: jax.Array  # (g, n) 1 where the sample enters the loss


class FitProblem:
    """Free-run residuals of ``model`` on ``datasets`` over the free parameters of ``space``.

    Parameters
    ----------
    weighting
        Per-dataset residual scale: ``"none"``, ``"peak"`` (divide by max |y|) or
        ``"rms"`` (divide by the RMS of y), so records of different force levels
        count alike.
    skip_s
        Seconds at the start of every record left out of the loss (initial
        transient of unknown internal states); the simulation still starts at t = 0.
    """

    def __init__(
        self,
        model: IdentModel,
        datasets: Sequence[Dataset],
        space: ParameterSpace,
        *,
        weighting: str = "none",
        skip_s: float = 0.0,
    ) -> None:
        if not datasets:
            raise DataError("a fit needs at least one dataset")
        if weighting not in WEIGHTINGS:
            raise DataError(f"weighting = {weighting!r}; allowed: {', '.join(WEIGHTINGS)}")
        if not (skip_s >= 0.0 and math.isfinite(skip_s)):
            raise DataError(f"skip_s = {skip_s!r} must be a finite number >= 0")
        missing = set(model.param_names) - set(space.free) - set(space.fixed)
        if missing:
            raise BoundsError(
                f"parameters {sorted(missing)} have no value (neither free nor fixed)"
            )
        self.model = model
        self.space = space
        self.datasets = tuple(datasets)
        buckets: dict[tuple[int, float], list[tuple[Dataset, dict]]] = {}
        for ds in self.datasets:
            model.check_data(ds)
            buckets.setdefault((ds.n, ds.dt), []).append((ds, model.prepare(ds)))
        groups = []
        n_obs = 0
        for (n, dt), items in buckets.items():
            y = np.stack([getattr(ds, model.output) for ds, _ in items])
            if weighting == "peak":
                scale = np.max(np.abs(y), axis=1)
            elif weighting == "rms":
                scale = np.sqrt(np.mean(y**2, axis=1))
            else:
                scale = np.ones(len(items))
            if np.any(scale <= 0.0):
                raise DataError(f"weighting {weighting!r} needs a non-zero output in every dataset")
            k0 = round(skip_s / dt)
            if k0 >= n:
                raise DataError(f"skip_s = {skip_s} s leaves no samples of a {n * dt:g} s record")
            mask = np.zeros((len(items), n))
            mask[:, k0:] = 1.0
            n_obs += int(mask.sum())
            groups.append(
                _Group(
                    names=tuple(ds.name for ds, _ in items),
                    dt=float(dt),
                    inputs={k: jnp.stack([inp[k] for _, inp in items]) for k in items[0][1]},
                    target=jnp.asarray(y),
                    weight=jnp.asarray(1.0 / scale),
                    mask=jnp.asarray(mask),
                )
            )
        self.groups = tuple(groups)
        self.n_obs = n_obs
        self._data = [(g.inputs, g.target, g.weight, g.mask) for g in self.groups]
        dts = tuple(g.dt for g in self.groups)

        def resid_theta(theta, data):
            values = space.assemble(theta)
            out = []
            for dt, (inputs, target, weight, mask) in zip(dts, data, strict=True):
                yhat = jax.vmap(lambda inp, dt=dt: model.simulate(values, inp, dt))(inputs)
                out.append(((yhat - target) * weight[:, None] * mask).ravel())
            return jnp.concatenate(out)

        def resid_u(u, data):
            return resid_theta(space.from_u(u), data)

        def with_aux(f):
            def g(x, data):
                r = f(x, data)
                return r, r

            return g

        self._r_u = jax.jit(resid_u)
        self._rj_u = jax.jit(jax.jacfwd(with_aux(resid_u), has_aux=True))
        self._r_theta = jax.jit(resid_theta)
        self._rj_theta = jax.jit(jax.jacfwd(with_aux(resid_theta), has_aux=True))

        def cost_u(u, data):
            r = resid_u(u, data)
            return 0.5 * jnp.sum(r**2)

        self._cost_grad_u = jax.jit(jax.value_and_grad(cost_u))
        self._cost_u = cost_u
        self._adam_runs: dict[tuple[int, float], Callable] = {}

        def cost_theta(theta, data):
            r = resid_theta(theta, data)
            return 0.5 * jnp.sum(r**2)

        self._cost_theta = jax.jit(cost_theta)
        self._grad_theta = jax.jit(jax.grad(cost_theta))

    # ------------------------------------------------------------------ evaluation
    def residual(self, u: np.ndarray) -> np.ndarray:
        """Residual vector at optimiser point ``u``."""
        return np.asarray(self._r_u(jnp.asarray(u), self._data))

    def residual_and_jacobian(self, u: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(r, dr/du)`` by forward-mode differentiation through the simulator."""
        jac, r = self._rj_u(jnp.asarray(u), self._data)
        return np.asarray(r), np.asarray(jac)

    def residual_theta(self, theta: np.ndarray) -> np.ndarray:
        """Residual at physical free-parameter values."""
        return np.asarray(self._r_theta(jnp.asarray(theta), self._data))

    def jacobian_theta(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(r, dr/dtheta)`` in physical units."""
        jac, r = self._rj_theta(jnp.asarray(theta), self._data)
        return np.asarray(r), np.asarray(jac)

    def cost_and_grad(self, u: np.ndarray) -> tuple[float, np.ndarray]:
        """``0.5 |r|^2`` and its gradient w.r.t. ``u`` (reverse mode)."""
        c, g = self._cost_grad_u(jnp.asarray(u), self._data)
        return float(c), np.asarray(g)

    def adam(self, u0: np.ndarray, *, steps: int, learning_rate: float) -> LMResult:
        """Adam (optax), ``steps`` steps compiled as one ``lax.scan``; keeps the best iterate."""
        key = (int(steps), float(learning_rate))
        if key not in self._adam_runs:
            opt = optax.adam(learning_rate)
            vg = jax.value_and_grad(self._cost_u)

            def run(u0, data):
                def body(carry, _):
                    u, st, best_u, best_c = carry
                    c, g = vg(u, data)
                    better = jnp.isfinite(c) & (c < best_c)
                    best_u = jnp.where(better, u, best_u)
                    best_c = jnp.where(better, c, best_c)
                    g = jnp.where(jnp.isfinite(g), g, 0.0)
                    upd, st = opt.update(g, st, u)
                    return (optax.apply_updates(u, upd), st, best_u, best_c), c

                init = (u0, opt.init(u0), u0, jnp.asarray(jnp.inf, u0.dtype))
                (u, _, best_u, best_c), costs = jax.lax.scan(body, init, None, length=steps)
                c_last = self._cost_u(u, data)
                better = jnp.isfinite(c_last) & (c_last < best_c)
                return jnp.where(better, u, best_u), jnp.where(better, c_last, best_c), costs

            self._adam_runs[key] = jax.jit(run)
        u, c, costs = self._adam_runs[key](jnp.asarray(u0, dtype=float), self._data)
        return LMResult(
            np.asarray(u),
            float(c),
            steps,
            steps + 1,
            steps + 1,
            "Adam steps done",
            [float(x) for x in np.asarray(costs)],
        )

    def cost_theta(self, theta: np.ndarray) -> float:
        """``0.5 |r|^2`` at physical values."""
        return float(self._cost_theta(jnp.asarray(theta), self._data))

    def grad_theta(self, theta: np.ndarray) -> np.ndarray:
        """Gradient of ``0.5 |r|^2`` w.r.t. the physical free parameters."""
        return np.asarray(self._grad_theta(jnp.asarray(theta), self._data))

    def predictions(self, theta: np.ndarray) -> dict[str, np.ndarray]:
        """Dataset name -> free-run prediction at physical values ``theta``."""
        values = self.space.assemble(jnp.asarray(theta))
        values = {k: float(v) for k, v in values.items()}
        return {ds.name: self.model.predict(values, ds) for ds in self.datasets}


# ---------------------------------------------------------------------- optimisers


@dataclass
class LMResult:
    """Outcome of :func:`levenberg_marquardt`."""

    u: np.ndarray
    cost: float
    n_iter: int
    n_fev: int
    n_jev: int
    message: str
    history: list[float] = field(default_factory=list)


def levenberg_marquardt(
    fun: Callable[[np.ndarray], np.ndarray],
    fun_and_jac: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]],
    u0: np.ndarray,
    *,
    max_iter: int = 100,
    ftol: float = 1e-12,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    lambda0: float = 1e-3,
    callback: Callable[[int, float], None] | None = None,
) -> LMResult:
    """Minimise ``0.5 |fun(u)|^2`` by Levenberg-Marquardt with Marquardt scaling.

    The damping follows Nielsen (1999): ``lambda *= max(1/3, 1 - (2 rho - 1)^3)``
    after an accepted step, ``lambda *= nu, nu *= 2`` after a rejected one. Steps
    that make the simulation non-finite are rejected. Stops when the relative
    cost decrease is below ``ftol``, the step below ``xtol (|u| + xtol)``, or the
    largest cosine between the residual and a Jacobian column below ``gtol``.
    ``callback(iteration, cost)`` follows each accepted step.
    """
    u = np.asarray(u0, dtype=float).copy()
    r, J = fun_and_jac(u)
    n_fev, n_jev = 1, 1
    cost = 0.5 * float(r @ r)
    if not math.isfinite(cost):
        raise DataError("the simulation is not finite at the start point; choose another start")
    history = [cost]
    lam, nu = lambda0, 2.0
    D = np.zeros(u.size)
    message = "maximum number of iterations reached"
    it = 0
    for it in range(1, max_iter + 1):
        A = J.T @ J
        g = J.T @ r
        D = np.maximum(D, np.diag(A))
        Dd = np.where(D > 0.0, D, 1.0)
        col = np.sqrt(np.diag(A))
        cos = np.abs(g) / np.where(col > 0, col * math.sqrt(2.0 * cost) + 1e-300, 1.0)
        if np.max(cos) < gtol:
            message = "gradient tolerance reached"
            it -= 1
            break
        while True:
            try:
                step = np.linalg.solve(A + lam * np.diag(Dd), -g)
            except np.linalg.LinAlgError:
                step = np.linalg.lstsq(A + lam * np.diag(Dd), -g, rcond=None)[0]
            u_new = u + step
            r_new = fun(u_new)
            n_fev += 1
            cost_new = 0.5 * float(r_new @ r_new)
            pred = 0.5 * float(step @ (lam * Dd * step - g))
            actual = cost - cost_new if math.isfinite(cost_new) else -math.inf
            rho = actual / pred if pred > 0 else -math.inf
            small_step = np.linalg.norm(step) < xtol * (np.linalg.norm(u) + xtol)
            if rho > 0.0:
                lam *= max(1.0 / 3.0, 1.0 - (2.0 * rho - 1.0) ** 3)
                nu = 2.0
                break
            lam *= nu
            nu *= 2.0
            if small_step or lam > 1e16:
                break
        if rho <= 0.0:
            message = "no further decrease possible (step tolerance)"
            break
        u = u_new
        rel = actual / max(cost, 1e-300)
        cost = cost_new
        history.append(cost)
        if callback is not None:
            callback(it, cost)
        if small_step:
            message = "step tolerance reached"
            break
        if rel < ftol and pred / max(cost, 1e-300) < ftol:
            message = "cost tolerance reached"
            break
        r, J = fun_and_jac(u)
        n_jev += 1
    return LMResult(u, cost, it, n_fev, n_jev, message, history)


def adam(
    cost_and_grad: Callable[[np.ndarray], tuple[float, np.ndarray]],
    u0: np.ndarray,
    *,
    steps: int = 500,
    learning_rate: float = 0.02,
) -> LMResult:
    """Minimise a cost by Adam (optax) from ``u0``; keeps the best iterate.

    Generic host loop for any ``cost_and_grad``; :meth:`FitProblem.adam` is the compiled
    version that :func:`fit` uses.
    """
    opt = optax.adam(learning_rate)
    u = jnp.asarray(u0, dtype=float)
    state = opt.init(u)
    best_u, best_c = np.asarray(u), math.inf
    history = []
    update = jax.jit(opt.update)
    for _ in range(steps):
        c, g = cost_and_grad(np.asarray(u))
        history.append(c)
        if math.isfinite(c) and c < best_c:
            best_c, best_u = c, np.asarray(u)
        if not np.all(np.isfinite(g)):
            break
        upd, state = update(jnp.asarray(g), state, u)
        u = optax.apply_updates(u, upd)
    c, _ = cost_and_grad(np.asarray(u))
    if math.isfinite(c) and c < best_c:
        best_c, best_u = c, np.asarray(u)
    return LMResult(best_u, best_c, steps, steps + 1, steps + 1, "Adam steps done", history)


# ---------------------------------------------------------------------- covariance


@dataclass
class Covariance:
    """Gauss-Newton covariance of the free parameters at the optimum."""

    names: tuple[str, ...]
    cov: np.ndarray
    stderr: np.ndarray
    corr: np.ndarray
    sigma2: float
    singular_values: np.ndarray  # of the Jacobian scaled by |theta| (relative sensitivities)
    null_direction: dict[str, float]  # right singular vector of the smallest singular value
    rank_deficient: bool

    @property
    def condition(self) -> float:
        s = self.singular_values
        return float(s[0] / s[-1]) if s[-1] > 0 else math.inf


def covariance_from_jacobian(
    names: Sequence[str],
    theta: np.ndarray,
    r: np.ndarray,
    J: np.ndarray,
    n_obs: int,
    *,
    rtol: float = 1e-8,
) -> Covariance:
    """Gauss-Newton covariance from a residual ``r`` and its Jacobian ``J = dr/dtheta``.

    ``sigma^2 = |r|^2 / (n_obs - p)``. The Jacobian is scaled by ``|theta|`` so its
    singular values compare relative sensitivities; a smallest/largest ratio below
    ``rtol`` marks the problem rank-deficient (a parameter combination the data
    cannot fix): its direction is returned and the standard errors of the
    parameters in it are infinite.
    """
    theta = np.asarray(theta, dtype=float)
    p = J.shape[1]
    dof = max(int(n_obs) - p, 1)
    sigma2 = float(r @ r) / dof
    scale = np.where(np.abs(theta) > 0, np.abs(theta), 1.0)
    _, s, vt = np.linalg.svd(J * scale[None, :], full_matrices=False)
    rank_def = bool(s[-1] <= rtol * s[0])
    keep = s > rtol * s[0]
    inv_s2 = np.zeros_like(s)
    inv_s2[keep] = 1.0 / s[keep] ** 2
    cov = sigma2 * ((vt.T * inv_s2) @ vt) * np.outer(scale, scale)
    stderr = np.sqrt(np.abs(np.diag(cov)))
    if rank_def:
        in_null = np.any(np.abs(vt[~keep]) > 1e-3, axis=0)
        stderr = np.where(in_null, np.inf, stderr)
    d = np.sqrt(np.abs(np.diag(cov)))
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(d, d)
    null_dir = {nm: float(c) for nm, c in zip(names, vt[-1], strict=True)}
    return Covariance(tuple(names), cov, stderr, corr, sigma2, s, null_dir, rank_def)


def covariance(problem: FitProblem, theta: np.ndarray, *, rtol: float = 1e-8) -> Covariance:
    """Gauss-Newton covariance of ``problem``'s free parameters at physical values ``theta``
    (see :func:`covariance_from_jacobian`)."""
    r, J = problem.jacobian_theta(np.asarray(theta, dtype=float))
    return covariance_from_jacobian(problem.space.free, theta, r, J, problem.n_obs, rtol=rtol)


# ---------------------------------------------------------------------- driver


@dataclass
class FitResult:
    """A finished fit: every parameter (SI), standard errors of the free ones, diagnostics."""

    model: str
    params: dict[str, float]
    free: tuple[str, ...]
    stderr: dict[str, float]
    cost: float
    rmse: float
    n_obs: int
    n_iter: int
    n_fev: int
    n_jev: int
    message: str
    time_s: float
    method: str
    start_costs: list[float]
    best_start: int
    covariance: Covariance | None
    history: list[float]
    at_bound: tuple[str, ...] = ()

    def summary(self) -> dict:
        """JSON-ready summary (no arrays larger than p x p); deterministic: the wall-clock
        ``time_s`` is left out."""
        cov = self.covariance
        out = {
            "model": self.model,
            "method": self.method,
            "cost": self.cost,
            "rmse_weighted": self.rmse,
            "n_obs": self.n_obs,
            "n_iter": self.n_iter,
            "n_fev": self.n_fev,
            "n_jev": self.n_jev,
            "message": self.message,
            "start_costs": self.start_costs,
            "best_start": self.best_start,
            "stderr": self.stderr,
            "at_bound": list(self.at_bound),
            "cost_history": self.history,
        }
        if cov is not None:
            out["jacobian_singular_values_rel"] = (
                cov.singular_values / cov.singular_values[0]
            ).tolist()
            out["condition_number"] = cov.condition
            out["rank_deficient"] = cov.rank_deficient
            out["null_direction"] = cov.null_direction
            out["correlation"] = {
                a: {b: float(cov.corr[i, j]) for j, b in enumerate(cov.names)}
                for i, a in enumerate(cov.names)
            }
        return out


def multistart_points(
    space: ParameterSpace, theta0: np.ndarray, n_starts: int, spread: float, seed: int
) -> list[np.ndarray]:
    """``theta0`` and ``n_starts - 1`` points ``theta0 * exp(U(-s, s))``, ``s = ln(1 + spread)``.

    Signs are kept; points are pulled inside finite bounds. Deterministic in ``seed``.
    """
    if n_starts < 1:
        raise BoundsError(f"n_starts = {n_starts}; need >= 1")
    if not spread >= 0.0:
        raise BoundsError(f"start spread = {spread}; need >= 0")
    rng = np.random.default_rng(seed)
    s = math.log1p(spread)
    pts = [np.asarray(theta0, dtype=float)]
    for _ in range(n_starts - 1):
        pts.append(space.clip_inside(theta0 * np.exp(rng.uniform(-s, s, size=theta0.size))))
    return pts


def fit(
    model: IdentModel,
    datasets: Sequence[Dataset],
    *,
    init: Mapping[str, float] | None = None,
    free: Sequence[str] | None = None,
    bounds: Mapping[str, Sequence[float]] | None = None,
    method: str = "lm",
    n_starts: int = 1,
    start_spread: float = 0.5,
    seed: int = 0,
    weighting: str = "none",
    skip_s: float = 0.0,
    max_iter: int = 100,
    adam_steps: int = 300,
    learning_rate: float = 0.02,
    ftol: float = 1e-12,
    xtol: float = 1e-10,
    gtol: float = 1e-10,
    with_covariance: bool = True,
    callback: Callable[[int, int, float], None] | None = None,
) -> tuple[FitResult, FitProblem]:
    """Fit ``model`` to ``datasets`` by free-run simulation error.

    Parameters
    ----------
    init
        Start values (default: the model's defaults); parameters not in ``free`` stay fixed.
    free
        Names to fit (default: all).
    bounds
        Name -> ``(lower, upper)``, merged over the model's default bounds.
    method
        ``"lm"`` (Levenberg-Marquardt), ``"adam"`` or ``"adam+lm"`` (Adam, then LM polish).
    n_starts, start_spread, seed
        Multi-start: the best of ``n_starts`` runs from :func:`multistart_points`.
    callback
        ``callback(start, iteration, cost)`` after each Levenberg-Marquardt step, and
        with ``iteration = -1`` when start ``start`` has finished (progress display).
    """
    if method not in ("lm", "adam", "adam+lm"):
        raise DataError(f"method = {method!r}; allowed: 'lm', 'adam', 'adam+lm'")
    values = model.defaults()
    if init is not None:
        unknown = set(init) - set(values)
        if unknown:
            raise BoundsError(
                f"start values for unknown parameter(s) {sorted(unknown)} of model "
                f"{model.name!r}; known: {', '.join(model.param_names)}"
            )
        values.update({k: float(v) for k, v in init.items()})
    model.make_params(values)  # validate the start point
    b = dict(model.default_bounds())
    if bounds is not None:
        from identification.params import check_bounds

        check_bounds(bounds, model.param_names)
        b.update({k: tuple(v) for k, v in bounds.items()})
    free = tuple(model.param_names if free is None else free)
    b = {k: v for k, v in b.items() if k in free}
    space = ParameterSpace.create(values, free, b)
    problem = FitProblem(model, datasets, space, weighting=weighting, skip_s=skip_s)
    t0 = time.perf_counter()
    theta0 = space.vector(values)
    results = []
    for k_start, th in enumerate(multistart_points(space, theta0, n_starts, start_spread, seed)):
        u0 = space.to_u(th)
        step_cb = None if callback is None else functools.partial(callback, k_start)
        if method in ("adam", "adam+lm"):
            res = problem.adam(u0, steps=adam_steps, learning_rate=learning_rate)
            if method == "adam+lm":
                hist = res.history
                res = levenberg_marquardt(
                    problem.residual,
                    problem.residual_and_jacobian,
                    res.u,
                    max_iter=max_iter,
                    ftol=ftol,
                    xtol=xtol,
                    gtol=gtol,
                    callback=step_cb,
                )
                res.history = hist + res.history
        else:
            res = levenberg_marquardt(
                problem.residual,
                problem.residual_and_jacobian,
                u0,
                max_iter=max_iter,
                ftol=ftol,
                xtol=xtol,
                gtol=gtol,
                callback=step_cb,
            )
        results.append(res)
        if callback is not None:
            callback(k_start, -1, res.cost)
    costs = [r.cost for r in results]
    best = int(np.nanargmin(np.where(np.isfinite(costs), costs, np.nan)))
    res = results[best]
    elapsed = time.perf_counter() - t0
    theta = np.asarray(space.from_u(jnp.asarray(res.u)))
    params = {k: float(v) for k, v in space.assemble(jnp.asarray(theta)).items()}
    params = {k: params[k] for k in model.param_names}
    # On a bound (within 1e-4 of the start value's magnitude): no Gauss-Newton error there.
    at_bound = tuple(
        f
        for f, th, lo, hi, sc in zip(
            space.free, theta, space.lo, space.hi, space.scale, strict=True
        )
        if (math.isfinite(lo) and th - lo <= 1e-4 * sc)
        or (math.isfinite(hi) and hi - th <= 1e-4 * sc)
    )
    cov = covariance(problem, theta) if with_covariance else None
    stderr = (
        {n: float(s) for n, s in zip(space.free, cov.stderr, strict=True)}
        if cov is not None
        else {}
    )
    result = FitResult(
        model=model.name,
        params=params,
        free=space.free,
        stderr=stderr,
        cost=res.cost,
        rmse=math.sqrt(2.0 * res.cost / problem.n_obs),
        n_obs=problem.n_obs,
        n_iter=sum(r.n_iter for r in results),
        n_fev=sum(r.n_fev for r in results),
        n_jev=sum(r.n_jev for r in results),
        message=res.message,
        time_s=elapsed,
        method=method,
        start_costs=costs,
        best_start=best,
        covariance=cov,
        history=res.history,
        at_bound=at_bound,
    )
    return result, problem
