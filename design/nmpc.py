"""Nonlinear MPC of the quarter car on CasADi: multiple shooting, SQP, IPOPT or fatrop.

Model: a CasADi copy of :meth:`workbench.quarter_car.QuarterCar.rhs` (eq. 9 with the
damper's Bouc-Wen state, eq. 1-3, and the coil lag), its parameters read once from a
:class:`~workbench.quarter_car.QuarterCarParams` as floats (:func:`casadi_rhs`).

Problem, solved at every control instant ``t`` from the measured state ``x(t)``::

    min  1/N sum_{k=1..N} sum_i w_i y_i(x_k, r_k)^2  +  rho/N sum_{k=0..N-1} u_k^2
    s.t. x_0 = x(t),   x_{k+1} = Phi(x_k, u_k; r_k, r_{k+1}),   I_min <= u_k <= I_max

with ``y`` the outputs of :mod:`design.objective` (``body_acc`` [m/s^2], which reads
the coil state and not the command, ``suspension_travel = z_s - z_u`` [m], ``tyre_load
= k_t (r - z_u)`` [N]), ``u_k`` the current command [A] held over interval ``k`` of
length ``dt = 1 / control_rate_hz``, ``r_k`` the road height at ``t + k dt`` (the
preview, or the present height held) and ``Phi`` ``substeps`` RK4 steps with the road
linear between the samples. The first command ``u_0`` is applied.

Solvers (``solver``): CasADi's ``sqpmethod`` with a Gauss-Newton Hessian and the QP
solver ``qrqp`` (the default: the fastest measured, see the class docstring), IPOPT
(exact Hessian by default) and fatrop (IPOPT's algorithm on the stage structure of the
problem; exact Hessian only). The NLP is built once per run (:meth:`NonlinearMPC.init`)
and solved with parameters (initial state, road samples), warm started from the last
solution shifted by one interval (primal and dual). A solve that does not succeed
(solver status, iteration limit, non-finite result, an exception in the solver) falls
back to the on/off sky-hook of :func:`workbench.host.skyhook_fallback` and is counted
(:meth:`NonlinearMPC.stats`).
"""

from __future__ import annotations

import atexit
import contextlib
import dataclasses
import functools
import math
import shutil
import tempfile
from collections.abc import Mapping
from types import MappingProxyType
from typing import Any, ClassVar, NamedTuple

import casadi as ca
import numpy as np

from design.objective import check_weights
from workbench.host import HostController, skyhook_fallback
from workbench.quarter_car import QuarterCar, QuarterCarParams
from workbench.validate import ParameterError

__all__ = [
    "OUTPUT_NAMES",
    "NMPCState",
    "NonlinearMPC",
    "casadi_outputs",
    "casadi_rhs",
    "nonlinear_mpc",
]

# The outputs a weight may name, as design.objective and QuarterCar.signals name them.
OUTPUT_NAMES = ("body_acc", "suspension_travel", "tyre_load")
N_STATES = 6
SOLVERS = ("sqpmethod", "ipopt", "fatrop")
HESSIANS = ("auto", "exact", "gauss-newton")
QP_SOLVERS = ("qrqp", "hpipm", "osqp")
_JIT_FLAGS = ["-O1"]  # -O2 compiles the flat NLP ~3x slower for no measurable gain


# ---------------------------------------------------------------------- the model


def _floats(params: QuarterCarParams) -> dict[str, float]:
    d = params.damper
    names = ("c0", "c1", "k0", "k1", "alpha", "alpha1", "gamma", "zeta", "A", "n")
    out = {name: float(getattr(d, name)) for name in names}
    out.update(i_min=float(d.i_min), i_max=float(d.i_max), tau_coil=float(d.tau_coil))
    out.update(m_s=float(params.m_s), m_u=float(params.m_u))
    out.update(k_s=float(params.k_s), k_t=float(params.k_t))
    out.update(lam=float(params.lam), cos_beta=math.cos(float(params.beta)))
    return out


def _signed_pow(z: ca.SX, n: float) -> tuple[ca.SX, ca.SX]:
    """``(|z|^n, z |z|^(n-1))`` as :func:`workbench.damper._signed_pow` forms them."""
    if n == 1.0:  # the calibrated damper: no power at all, as damper.py branches past it
        return ca.fabs(z), z
    a = ca.fabs(z)
    # pow of a guarded base, so that its derivative stays finite at z = 0 for n < 1 too
    a_safe = ca.if_else(a > 0.0, a, 1.0)
    p = ca.if_else(a > 0.0, a_safe**n, 0.0)
    return p, ca.sign(z) * p


def _rhs_expr(c: dict[str, float], x: ca.SX, u: ca.SX, road: ca.SX, *, clip: bool) -> ca.SX:
    # The operations in the order of QuarterCar.rhs, so that both round alike.
    z_s, z_u, v_s, v_u, z_bw, i_coil = (x[j] for j in range(N_STATES))
    stroke, v = z_s - z_u, v_s - v_u
    f_damper = (
        (c["c1"] * i_coil + c["c0"]) * v
        + (c["k1"] * i_coil + c["k0"]) * stroke
        + (c["alpha"] + c["alpha1"] * i_coil) * z_bw
    )
    f_d = (c["k_s"] * (z_u - z_s) - f_damper) / c["cos_beta"]
    f_tyre = c["k_t"] * (road - z_u)
    a_s = c["lam"] * f_d / c["m_s"]
    a_u = (-c["lam"] * f_d + f_tyre) / c["m_u"]
    abs_zn, signed_zn = _signed_pow(z_bw, c["n"])
    zdot = -c["gamma"] * ca.fabs(v) * signed_zn - c["zeta"] * v * abs_zn + c["A"] * v
    cmd = ca.fmin(ca.fmax(u, c["i_min"]), c["i_max"]) if clip else u
    idot = (cmd - i_coil) / c["tau_coil"]
    return ca.vertcat(v_s, v_u, a_s, a_u, zdot, idot)


def casadi_rhs(params: QuarterCarParams, *, clip_command: bool = True) -> ca.Function:
    """CasADi copy of :meth:`QuarterCar.rhs`: ``rhs(x[6], u, road) -> xdot[6]`` (SX).

    Parameters
    ----------
    params : QuarterCarParams
        Read once as floats (the lever ratio and dip angle from the geometry).
    clip_command : bool
        Clip the command to ``[I_min, I_max]`` as :func:`workbench.damper.
        coil_current_rate` does. The MPC's prediction leaves the clip out: the NLP
        bounds its commands, and ``fmin``/``fmax`` would put kinks on those bounds.

    Returns
    -------
    casadi.Function
        ``x`` (the plant's state, SI), ``u`` command [A], ``road`` [m] -> ``dx/dt``.
    """
    c = _floats(params)
    x, u, road = ca.SX.sym("x", N_STATES), ca.SX.sym("u"), ca.SX.sym("road")
    xdot = _rhs_expr(c, x, u, road, clip=clip_command)
    return ca.Function("quarter_car_rhs", [x, u, road], [xdot], ["x", "u", "road"], ["xdot"])


def casadi_outputs(params: QuarterCarParams) -> ca.Function:
    """``y(x[6], road) -> [body_acc, suspension_travel, tyre_load]`` [m/s^2, m, N] (SX):
    the outputs of :mod:`design.objective` in the order of :data:`OUTPUT_NAMES`, body
    acceleration as :meth:`QuarterCar.rhs` gives it (it reads the coil state only)."""
    c = _floats(params)
    x, road = ca.SX.sym("x", N_STATES), ca.SX.sym("road")
    a_s = _rhs_expr(c, x, ca.SX(0.0), road, clip=False)[2]
    y = ca.vertcat(a_s, x[0] - x[1], c["k_t"] * (road - x[1]))
    return ca.Function("quarter_car_outputs", [x, road], [y], ["x", "road"], ["y"])


# ---------------------------------------------------------------------- the controller


class NMPCState(NamedTuple):
    """What changes during a run: the solver, its bounds, the warm start (primal ``w0``,
    bound and constraint multipliers), the last solution and the counters.

    ``solution`` is the NLP variable ``w`` of the last successful solve
    (:meth:`NonlinearMPC.unpack` splits it), ``None`` before one.
    """

    solver: Any
    rollout: Any
    lbx: np.ndarray
    ubx: np.ndarray
    w0: np.ndarray
    lam_x0: np.ndarray
    lam_g0: np.ndarray
    plant: Any
    params: Any
    i_min: float
    i_max: float
    solution: np.ndarray | None = None
    warm: bool = False
    solves: int = 0
    fallbacks: int = 0
    iterations: int = 0
    last_command: float = 0.0


def _check_int(name: str, value: Any, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < lo:
        raise ParameterError(f"NonlinearMPC.{name} = {value!r} must be an integer >= {lo}")
    return int(value)


def _check_number(name: str, value: Any, *, positive: bool) -> float:
    ok = isinstance(value, int | float | np.floating) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and (value > 0 if positive else value >= 0)):
        need = "> 0" if positive else ">= 0"
        raise ParameterError(f"NonlinearMPC.{name} = {value!r} must be a finite number {need}")
    return float(value)


def _check_choice(name: str, value: Any, allowed: tuple[str, ...]) -> None:
    if value not in allowed:
        raise ParameterError(f"NonlinearMPC.{name} = {value!r}; allowed: {', '.join(allowed)}")


@dataclasses.dataclass(frozen=True, kw_only=True, eq=False)
class NonlinearMPC(HostController):
    """Nonlinear MPC of the quarter car (module docstring), a host controller.

    Reads the plant state and the road under the tyre
    (:class:`workbench.simulate.FullStateObserver`); with ``preview`` also the road
    ahead from ``ctx.preview`` (``horizon`` samples from ``t + dt`` on).

    Wall time of :meth:`step` (N = 20, 2 s closed loop on the calibrated ISO 8608 road
    at 20 km/h, comfort weights, median / p99, on a shared 2-core machine):
    ``sqpmethod`` with the Gauss-Newton Hessian and ``qrqp`` 2.9 / 12 ms (the
    default), with ``hpipm`` 3.4 / 13 ms, with ``osqp`` 7.5 / 380 ms; IPOPT 13 / 18 ms
    (exact Hessian; 14 / 20 ms Gauss-Newton); fatrop 6.6 / 12 ms. With ``jit``:
    ``sqpmethod`` 2.3 / 15 ms, IPOPT 9.6 / 13 ms, fatrop 2.7 / 8 ms, after 15-30 s of
    compilation in :meth:`init`. On that road N = 20 (50 ms, one coil time constant)
    gives 6 % less mean square body acceleration than the damper at 0 A, about what
    the on/off sky-hook gives; N = 80 gives 10 % less, at 16 ms a step.

    Attributes
    ----------
    weights : Mapping[str, float]
        Output name -> weight, as :func:`design.objective.check_weights` takes them
        (``body_acc`` [1/(m/s^2)^2], ``suspension_travel`` [1/m^2], ``tyre_load``
        [1/N^2]).
    horizon : int
        Prediction intervals N (>= 1).
    control_rate_hz : float
        Rate of the control instants [Hz]. Must be the run's control rate.
    interval_steps : int
        Control periods per prediction interval (>= 1): the prediction step is
        ``interval_steps / control_rate_hz`` [s] and the horizon covers
        ``horizon * interval_steps`` periods (a longer look ahead for the same NLP
        size); the command is still recomputed every period.
    substeps : int
        RK4 steps per prediction interval (>= 1).
    current_weight : float
        Weight rho on the squared command [1/A^2] (>= 0); it keeps the command unique
        where the outputs do not depend on it (late in the horizon, through the lag).
    solver : str
        ``"sqpmethod"`` (CasADi's SQP on the QP solver ``qpsol``), ``"ipopt"``
        (interior point, warm started with primal and dual) or ``"fatrop"``.
    hessian : str
        ``"gauss-newton"`` (``2 J'J`` of the cost's residuals: positive semi-definite,
        no second derivatives of the dynamics), ``"exact"`` (of the Lagrangian) or
        ``"auto"``: Gauss-Newton for ``sqpmethod`` (the exact Hessian is indefinite and
        its regularised SQP diverged in tests), exact for IPOPT and fatrop (whose
        CasADi interface takes no user Hessian).
    qpsol : str
        QP solver of ``sqpmethod``: ``"qrqp"`` (active set), ``"hpipm"`` (Riccati
        interior point on the stage structure) or ``"osqp"`` (ADMM; slow tails).
    preview : bool
        Predict on the previewed road; without it the present road height is held.
    max_iter : int
        Iteration limit of one solve (>= 0); a solve that reaches it falls back to the
        sky-hook law (0 makes every step fall back).
    tol : float
        Convergence tolerance (> 0): IPOPT's and fatrop's ``tol``, the SQP's primal and
        dual infeasibility tolerances.
    jit : bool
        Compile the NLP's functions with the system C compiler (CasADi ``jit``,
        ``-O1``): seconds more in :meth:`init`, fewer per step.
    model_params : QuarterCarParams or None
        Parameters of the prediction model; ``None`` uses the plant's (those
        :meth:`init` receives).
    """

    observation: ClassVar[str] = "state"

    weights: Mapping[str, float]
    horizon: int = 20
    control_rate_hz: float = 400.0
    interval_steps: int = 1
    substeps: int = 1
    current_weight: float = 1e-6
    solver: str = "sqpmethod"
    hessian: str = "auto"
    qpsol: str = "qrqp"
    preview: bool = False
    max_iter: int = 50
    tol: float = 1e-6
    jit: bool = False
    model_params: QuarterCarParams | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.weights, Mapping):
            raise ParameterError(
                f"NonlinearMPC.weights = {self.weights!r} must be a mapping output -> weight"
            )
        w = check_weights(self.weights, OUTPUT_NAMES, "NonlinearMPC.weights")
        object.__setattr__(self, "weights", MappingProxyType(w))
        _check_int("horizon", self.horizon, 1)
        _check_int("substeps", self.substeps, 1)
        _check_int("interval_steps", self.interval_steps, 1)
        _check_int("max_iter", self.max_iter, 0)
        _check_number("control_rate_hz", self.control_rate_hz, positive=True)
        _check_number("current_weight", self.current_weight, positive=False)
        _check_number("tol", self.tol, positive=True)
        _check_choice("solver", self.solver, SOLVERS)
        _check_choice("hessian", self.hessian, HESSIANS)
        _check_choice("qpsol", self.qpsol, QP_SOLVERS)
        if self.solver == "fatrop" and self.hessian == "gauss-newton":
            raise ParameterError(
                "NonlinearMPC.hessian = 'gauss-newton' is not available with solver = "
                "'fatrop' (CasADi's fatrop interface takes no user Hessian); use 'exact'"
            )
        for name in ("preview", "jit"):
            if not isinstance(getattr(self, name), bool):
                raise ParameterError(
                    f"NonlinearMPC.{name} = {getattr(self, name)!r} must be True or False"
                )
        if self.model_params is not None and not isinstance(self.model_params, QuarterCarParams):
            raise ParameterError(
                f"NonlinearMPC.model_params is a {type(self.model_params).__name__}; "
                "give QuarterCarParams or None"
            )

    @property
    def preview_steps(self) -> int:  # type: ignore[override]
        """Road samples read ahead, one per control period: ``horizon *
        interval_steps`` with preview, else 0."""
        return self.horizon * self.interval_steps if self.preview else 0

    @property
    def dt(self) -> float:
        """Prediction step [s]."""
        return self.interval_steps / self.control_rate_hz

    @property
    def hessian_used(self) -> str:
        """The Hessian the solver gets (``"auto"`` resolved)."""
        if self.hessian != "auto":
            return self.hessian
        return "gauss-newton" if self.solver == "sqpmethod" else "exact"

    # ------------------------------------------------------------------ the NLP

    def nlp(self, params: QuarterCarParams) -> dict[str, ca.SX]:
        """The NLP as CasADi expressions: ``{"x": w, "p": p, "f": cost, "g": g,
        "res": res}``.

        ``w = [x_0, u_0, x_1, u_1, ..., u_{N-1}, x_N]`` (interleaved, so that the KKT
        matrix is banded), ``p = [x(t), r_0, ..., r_N]`` (state, road heights [m]),
        ``g`` the continuity constraints ``x_{k+1} - Phi_k`` with the initial-state
        constraint ``x_0 - x(t)`` after the first of them (all equal to zero) and
        ``res`` the residuals whose sum of squares is the cost (``f = res' res``).
        """
        n, m = self.horizon, self.substeps
        h = self.dt / m
        f = casadi_rhs(params, clip_command=False).expand()
        y = casadi_outputs(params).expand()
        sw = np.sqrt([self.weights.get(name, 0.0) / n for name in OUTPUT_NAMES])
        su = math.sqrt(self.current_weight / n)
        xs = [ca.SX.sym(f"x{k}", N_STATES) for k in range(n + 1)]
        us = [ca.SX.sym(f"u{k}") for k in range(n)]
        x_meas = ca.SX.sym("x_meas", N_STATES)
        r = ca.SX.sym("road", n + 1)
        w, g, res = [], [], []
        for k in range(n):
            w += [xs[k], us[k]]
            xk = _rk4_interval(f, xs[k], us[k], r[k], r[k + 1], h, m)
            # x_{k+1} - Phi_k first, then the stage's other constraints: the layout that
            # fatrop's structure detection reads (the other solvers do not mind)
            g.append(xs[k + 1] - xk)
            if k == 0:
                g.append(xs[0] - x_meas)
            yk = y(xs[k + 1], r[k + 1])
            res += [sw[i] * yk[i] for i in range(len(OUTPUT_NAMES)) if sw[i] > 0]
            if su > 0:
                res.append(su * us[k])
        w.append(xs[n])
        res_v = ca.vertcat(*res)
        return {
            "x": ca.vertcat(*w),
            "p": ca.vertcat(x_meas, r),
            "f": ca.dot(res_v, res_v),
            "g": ca.vertcat(*g),
            "res": res_v,
        }

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Split an NLP variable ``w`` into the predicted states ``(N+1, 6)`` and the
        commands ``(N,)`` [A]."""
        w = np.asarray(w, dtype=float).ravel()
        n, nb = self.horizon, N_STATES + 1
        blocks = w[: n * nb].reshape(n, nb)
        xs = np.vstack([blocks[:, :N_STATES], w[n * nb :][None, :]])
        return xs, blocks[:, N_STATES].copy()

    def _hess_lag(self, nlp: dict[str, ca.SX]) -> ca.Function:
        """Gauss-Newton Hessian of the Lagrangian, ``lam_f 2 J'J`` with ``J = dres/dw``
        (the curvature of the dynamics and of the outputs left out), in the output
        layout each solver asks for (IPOPT: upper triangle; SQP: symmetric)."""
        w, p = nlp["x"], nlp["p"]
        lam_f, lam_g = ca.SX.sym("lam_f"), ca.SX.sym("lam_g", nlp["g"].shape[0])
        jac = ca.jacobian(nlp["res"], w)
        hess = lam_f * 2.0 * ca.mtimes(jac.T, jac)
        args, names = [w, p, lam_f, lam_g], ["x", "p", "lam_f", "lam_g"]
        if self.solver == "ipopt":
            return ca.Function("nlp_hess_l", args, [ca.triu(hess)], names, ["hess"])
        return ca.Function("nlp_hess_l", args, [hess], names, ["hess"])

    def _solver_options(self, nlp: dict[str, ca.SX]) -> dict[str, Any]:
        opts: dict[str, Any] = {"expand": True, "print_time": False, "error_on_fail": False}
        if self.hessian_used == "gauss-newton":
            opts["hess_lag"] = self._hess_lag(nlp)
        if self.jit:
            opts.update(
                jit=True,
                compiler="shell",
                jit_options={
                    "flags": _JIT_FLAGS,
                    "verbose": False,
                    "directory": _jit_directory(),
                },
                jit_cleanup=True,
            )
        if self.solver == "ipopt":
            opts["ipopt"] = {
                "print_level": 0,
                "sb": "yes",
                "max_iter": self.max_iter,
                "tol": self.tol,
                "acceptable_tol": 1e2 * self.tol,
                "acceptable_iter": 3,
                # a warm start is only worth its multipliers if IPOPT starts from them
                # close to the bounds, not pushed back into the interior
                "warm_start_init_point": "yes",
                "warm_start_bound_push": 1e-6,
                "warm_start_mult_bound_push": 1e-6,
                "mu_init": 1e-3,
            }
        elif self.solver == "fatrop":
            opts.update(
                structure_detection="auto",
                equality=[True] * nlp["g"].shape[0],
                fatrop={"print_level": 0, "max_iter": self.max_iter, "tol": self.tol},
            )
        else:
            opts.update(
                qpsol=self.qpsol,
                qpsol_options=self._qp_options(),
                print_header=False,
                print_iteration=False,
                print_status=False,
                max_iter=self.max_iter,
                tol_pr=self.tol,
                tol_du=self.tol,
                # a zero step is no failure: from a start on a bound (a cold start at
                # I_min) the first QP moves nothing and only its multipliers are new
                min_step_size=0.0,
            )
            if self.hessian_used == "exact":
                opts["convexify_strategy"] = "regularize"
        return opts

    def _qp_options(self) -> dict[str, Any]:
        qp: dict[str, Any] = {"error_on_fail": False}
        if self.qpsol == "qrqp":
            qp.update(print_iter=False, print_header=False, print_info=False)
        elif self.qpsol == "hpipm":
            n = self.horizon
            # the stage structure of w and g (see nlp): x_0 - x(t) is stage 0's constraint
            qp.update(N=n, nx=[N_STATES] * (n + 1), nu=[1] * n + [0], ng=[N_STATES] + [0] * n)
            qp["hpipm"] = {"iter_max": 50}
        else:
            qp["osqp"] = {"verbose": False, "eps_abs": 1e-8, "eps_rel": 1e-8}
            qp["warm_start_primal"] = True
        return qp

    def build_solver(self, params: QuarterCarParams) -> ca.Function:
        """The CasADi NLP solver of :meth:`nlp` at ``params`` (what :meth:`init` builds)."""
        nlp = self.nlp(params)
        opts = self._solver_options(nlp)
        problem = {k: nlp[k] for k in ("x", "p", "f", "g")}
        if not self.jit:
            return ca.nlpsol("nmpc", self.solver, problem, opts)
        # CasADi 3.8 leaves a copy of the jit source in the working directory (it removes
        # only the one in jit_options' directory): build from the temporary directory
        with contextlib.chdir(_jit_directory()):
            return ca.nlpsol("nmpc", self.solver, problem, opts)

    def _rollout(self, params: QuarterCarParams) -> ca.Function:
        """``(x0, u, road[N+1]) -> w``: the model run forward with the command ``u``
        held, as a dynamically consistent cold start."""
        n, m = self.horizon, self.substeps
        f = casadi_rhs(params, clip_command=False).expand()
        x0, u, r = ca.SX.sym("x0", N_STATES), ca.SX.sym("u"), ca.SX.sym("road", n + 1)
        w, xk = [], x0
        for k in range(n):
            w += [xk, u]
            xk = _rk4_interval(f, xk, u, r[k], r[k + 1], self.dt / m, m)
        w.append(xk)
        return ca.Function("rollout", [x0, u, r], [ca.vertcat(*w)])

    # ------------------------------------------------------------------ interface

    def init(self, plant: Any, params: Any) -> NMPCState:
        """Build the NLP and its solver for the run; the cold state.

        Raises
        ------
        ParameterError
            For a plant other than :class:`~workbench.quarter_car.QuarterCar`.
        """
        _check_plant(plant)
        model = params if self.model_params is None else self.model_params
        i_min, i_max = float(model.damper.i_min), float(model.damper.i_max)
        n = self.horizon
        n_w = (N_STATES + 1) * n + N_STATES
        lbx, ubx = np.full(n_w, -np.inf), np.full(n_w, np.inf)
        iu = np.arange(n) * (N_STATES + 1) + N_STATES
        lbx[iu], ubx[iu] = i_min, i_max
        return NMPCState(
            solver=self.build_solver(model),
            rollout=self._rollout(model),
            lbx=lbx,
            ubx=ubx,
            w0=np.zeros(n_w),
            lam_x0=np.zeros(n_w),
            lam_g0=np.zeros(N_STATES * (n + 1)),
            plant=plant,
            params=params,
            i_min=i_min,
            i_max=i_max,
            last_command=i_min,
        )

    def parameters(self, obs: Any, ctx: Any) -> np.ndarray:
        """The NLP parameter ``p = [x(t), r_0, ..., r_N]`` of an observation and context."""
        x = np.asarray(obs.x, dtype=float).reshape(N_STATES)
        r0 = float(np.asarray(obs.road, dtype=float).reshape(-1)[0])
        n = self.horizon
        if self.preview:
            every = self.interval_steps  # the samples at the interval ends
            ahead = np.asarray(ctx.preview, dtype=float).reshape(-1)[every - 1 :: every][:n]
        else:
            ahead = np.full(n, r0)
        return np.concatenate([x, [r0], ahead])

    def step(self, state: NMPCState, obs: Any, ctx: Any) -> tuple[NMPCState, float]:
        """Solve the NLP from ``obs.x`` and return the first command [A].

        Falls back to the on/off sky-hook (and counts it) when the solve fails.
        """
        p = self.parameters(obs, ctx)
        x = p[:N_STATES]
        sol, stats = None, {}
        if np.all(np.isfinite(p)):
            if state.warm:
                w0, lam_x0, lam_g0 = state.w0, state.lam_x0, state.lam_g0
            else:
                rollout = state.rollout(x, state.last_command, p[N_STATES:])
                w0 = np.asarray(rollout).ravel()
                if not np.all(np.isfinite(w0)):
                    w0 = _hold_start(x, self.horizon, state.last_command)
                lam_x0, lam_g0 = np.zeros_like(state.lam_x0), np.zeros_like(state.lam_g0)
            try:
                sol = state.solver(
                    x0=w0,
                    p=p,
                    lbx=state.lbx,
                    ubx=state.ubx,
                    lbg=0.0,
                    ubg=0.0,
                    lam_x0=lam_x0,
                    lam_g0=lam_g0,
                )
                stats = state.solver.stats()
            except RuntimeError:  # a solver that raises in spite of error_on_fail
                sol = None
        state = state._replace(
            solves=state.solves + 1, iterations=state.iterations + int(stats.get("iter_count", 0))
        )
        w = lam_x = lam_g = None
        if sol is not None and stats.get("success", False):
            w = np.asarray(sol["x"]).ravel()
            lam_x = np.asarray(sol["lam_x"]).ravel()
            lam_g = np.asarray(sol["lam_g"]).ravel()
            if not (np.all(np.isfinite(w)) and np.all(np.isfinite(lam_g))):
                w = None
        if w is None:
            u = float(
                skyhook_fallback(
                    state.plant, state.params, x, p[N_STATES], state.i_min, state.i_max
                )
            )
            # the next solve starts cold: a failed iterate is no guess to start from
            state = state._replace(fallbacks=state.fallbacks + 1, warm=False, last_command=u)
            return state, u
        # the solver may leave a command a rounding error outside its bounds
        u = float(np.clip(w[N_STATES], state.i_min, state.i_max))
        nb = N_STATES + 1
        # shift by one interval: node k+1 becomes node k, the last node is repeated
        if self.interval_steps > 1:  # a period is a fraction of an interval: no shift
            w_next, lx_next, lg_next = w, lam_x, lam_g
        else:
            w_next = np.concatenate([w[nb:], w[-nb:]])
            lx_next = np.concatenate([lam_x[nb:], lam_x[-nb:]])
            lg_next = _shift_lam_g(lam_g)
        state = state._replace(
            w0=w_next,
            lam_x0=lx_next,
            lam_g0=lg_next,
            solution=w,
            warm=True,
            last_command=u,
        )
        return state, u

    def stats(self, state: NMPCState) -> dict[str, float]:
        """``fallbacks`` (steps that used the sky-hook law), ``solves`` (steps) and
        ``mean_iterations`` (solver iterations per solve)."""
        mean = state.iterations / state.solves if state.solves else 0.0
        return {"fallbacks": state.fallbacks, "solves": state.solves, "mean_iterations": mean}


@functools.cache
def _jit_directory() -> str:
    """One temporary directory per process for CasADi's jit sources and objects."""
    path = tempfile.mkdtemp(prefix="nmpc_jit_")
    atexit.register(shutil.rmtree, path, True)  # the process's own; nothing else in it
    return path + "/"


def _rk4_interval(f: ca.Function, x: ca.SX, u: ca.SX, r_a: ca.SX, r_b: ca.SX, h: float, m: int):
    """``m`` RK4 steps of length ``h`` [s] over one interval, the road linear from ``r_a``
    to ``r_b`` [m] (its values at the stage times, as the plant's RK4 samples the road)."""
    for j in range(m):
        r0 = r_a + (r_b - r_a) * (j / m)
        r_half = r_a + (r_b - r_a) * ((j + 0.5) / m)
        r1 = r_a + (r_b - r_a) * ((j + 1) / m)
        k1 = f(x, u, r0)
        k2 = f(x + h / 2 * k1, u, r_half)
        k3 = f(x + h / 2 * k2, u, r_half)
        k4 = f(x + h * k3, u, r1)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def _shift_lam_g(lam_g: np.ndarray) -> np.ndarray:
    """Constraint multipliers shifted by one interval. Layout ``[gap_0, x_0, gap_1, ...,
    gap_{N-1}]`` (six each): gap ``k+1`` becomes gap ``k``, the last is repeated, and the
    initial-state multiplier takes that of the old gap 0 (the costate at the new first
    node, up to the stage cost's gradient there)."""
    s = N_STATES
    gaps = np.concatenate([lam_g[:s], lam_g[2 * s :]]).reshape(-1, s)
    new = np.concatenate([gaps[1:], gaps[-1:]])
    return np.concatenate([new[0], gaps[0], new[1:].ravel()])


def _hold_start(x: np.ndarray, n: int, u: float) -> np.ndarray:
    """Every node at the measured state, every command at ``u``."""
    return np.concatenate([np.tile(np.concatenate([x, [u]]), n), x])


def _check_plant(plant: Any) -> None:
    if not isinstance(plant, QuarterCar):
        raise ParameterError(
            f"NonlinearMPC models the quarter car only; got the plant {type(plant).__name__} "
            "(give workbench.quarter_car.QuarterCar())"
        )


def nonlinear_mpc(plant: Any, params: QuarterCarParams, **settings: Any) -> NonlinearMPC:
    """A :class:`NonlinearMPC` of ``plant`` with ``params`` as its prediction model.

    Parameters
    ----------
    plant : QuarterCar
        The plant; any other is refused.
    params : QuarterCarParams
        Parameters of the prediction model (the controller's ``model_params``).
    **settings
        The other fields of :class:`NonlinearMPC` (``weights`` is required).

    Raises
    ------
    ParameterError
        For another plant, parameters that are not :class:`QuarterCarParams`, an
        unknown setting or one out of range.
    """
    _check_plant(plant)
    if not isinstance(params, QuarterCarParams):
        raise ParameterError(
            f"nonlinear_mpc: params is a {type(params).__name__}; give QuarterCarParams"
        )
    allowed = [f.name for f in dataclasses.fields(NonlinearMPC) if f.name != "model_params"]
    unknown = sorted(set(settings) - set(allowed))
    if unknown:
        raise ParameterError(
            f"nonlinear_mpc: unknown setting(s) {', '.join(unknown)}; allowed: "
            + ", ".join(allowed)
        )
    return NonlinearMPC(model_params=params, **settings)
