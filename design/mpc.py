"""QP model-predictive control of the semi-active dampers (OSQP, DAQP, ProxQP).

Prediction model: :meth:`Plant.linearize` with ``input="force"`` (the mechanical states
with the damper forces as inputs; exact for the quarter car, whose mechanics are
linear). The damper force is split as eq. (1)-(3) give it, affine in the coil current
at a given state: ``F = F(I_min, x) + f_c`` with ``F(I_min, x)`` the force at the
lowest current, which responds to the state at once and is part of the prediction
model's dynamics, and ``f_c`` the controllable part, between 0 and
``F(I_max, x) - F(I_min, x)``. With the coil lag (default) ``f_c`` follows its command
through the coil's first-order lag ``tau_coil`` (exact while the velocity that scales
it changes slowly on that scale); without it, ``f_c`` is the decision itself. The
augmented continuous model is discretised exactly at the control period, the commands
held; the damper's own states (Bouc-Wen ``z``) enter ``F(I_min, x)`` as a constant
over the horizon.

Objective, over the horizon ``N``: ``sum_{k<N} |e_k|_W^2 + rho |u_k|^2 + |d_N|_P^2`` with
``e = C x + D F`` the linear outputs (``body_acc``, ``suspension_travel``,
``tyre_load``...) about their static values on the road at step ``k``, ``d_k`` the
state's deviation from the static equilibrium on that road, ``u_k`` the commanded
controllable force [N] and ``P`` the infinite-horizon cost of the same problem (the
discrete Riccati equation with the cross term; with ``N = 1``, no coil lag and no
constraint the law is the clipped LQR's). The road over the horizon is the preview
(the road heights at the next ``N`` control instants) when the controller has one,
else the road under the tyres now, held: a measured disturbance either way.

Semi-active constraint, made convex per step: ``u_k`` lies between 0 and
``F(I_max, x_k) - F(I_min, x_k)``, which depends on the state. At the first step this
is the exact interval at the measured state; along the rest of the horizon it is the
interval at the states predicted by the previous solution shifted by one step (the
damper's own states frozen at their measured values). This gives box constraints: the
QP is built once, with fixed matrices (the Hessian is constant, the constraint matrix
the identity), and each step updates only the vectors ``q``, ``l``, ``u`` and
warm-starts. Forces are scaled to kN and the cost to a unit Hessian diagonal inside the
QP. The first command goes to the damper through the exact inverse of the affine law
(:func:`design.semiactive.current_for_force`).

A solver failure (status other than solved, or a non-finite solution) never gives a
NaN current: the step falls back to on/off sky-hook (eq. 4) and counts it
(``stats()["fallbacks"]``).
"""

from __future__ import annotations

import inspect
import math
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.sparse as sp

from design.boxqp import box_qp
from design.lqr import LQR_OUTPUTS, OutputWeighted, force_model, output_bases, output_weights
from design.semiactive import coil_state_indices
from workbench.controllers import Controller
from workbench.host import HostController, skyhook_fallback
from workbench.validate import ParameterError

__all__ = [
    "QPMPC",
    "QP_SOLVERS",
    "QPData",
    "QPMPCJax",
    "WeightedQPMPC",
    "qp_mpc",
    "qp_mpc_jax",
    "weighted_qp_mpc",
]

QP_SOLVERS = ("osqp", "daqp", "proxqp")
_KN = 1e3  # forces in kN inside the QP


class QPData(NamedTuple):
    """The condensed QP of one step, ``min 1/2 U'HU + q'U`` s.t. ``lo <= U <= hi``, in kN."""

    H: np.ndarray
    q: np.ndarray
    lo: np.ndarray
    hi: np.ndarray


@dataclass(frozen=True, eq=False)
class _Model:
    """What a step needs, all NumPy (built once by :func:`qp_mpc`)."""

    m: int
    lag: bool
    x_eq: np.ndarray  # full operating state (static equilibrium on a level road)
    r_eq: np.ndarray
    r_eq_n: np.ndarray  # r_eq tiled over the preview
    hold_idx: np.ndarray  # indices that tile r_0 over r_0..r_N
    H: np.ndarray  # (N m, N m), kN, scaled
    n_u: int  # N m
    g_z: np.ndarray  # [q; span] = g_c + g_z z (see QPMPC._qp)
    g_c: np.ndarray
    # the damper force at I_min and I_max: f(I) = f_at(I) + J(I) (x - x_eq); their
    # difference (the span of the controllable force) f_span + j_span (x - x_eq)
    f_at_min: np.ndarray
    f_at_max: np.ndarray
    j_at_min: np.ndarray
    j_at_max: np.ndarray
    f_span: np.ndarray
    j_span: np.ndarray
    i_min: np.ndarray
    i_max: np.ndarray
    inv_span: np.ndarray  # 1 / (I_max - I_min), 0 where they coincide
    i_span: np.ndarray  # I_max - I_min
    i_gain: np.ndarray  # (I_max - I_min) * 1e3: the current per unit of span, from kN
    span_tol: np.ndarray  # spans below this [N] leave the damper at I_min
    coil_idx: np.ndarray


@dataclass(frozen=True, eq=False)
class QPMPC(HostController):
    """QP-MPC of the semi-active dampers (module docstring); built by :func:`qp_mpc`.

    Reads the plant state and the road (:class:`workbench.simulate.FullStateObserver`).
    """

    plant: Any
    params: Any
    horizon: int
    preview: bool
    solver: str
    model: _Model = field(repr=False)
    settings: Mapping[str, Any] = field(default_factory=dict)

    @property
    def preview_steps(self) -> int:  # type: ignore[override]
        return self.horizon if self.preview else 0

    # -- the QP of one step ----------------------------------------------------------

    def _at_limits(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Forces at ``I_min`` and ``I_max`` at the state(s) ``x`` (..., n_states)."""
        md = self.model
        dx = x - md.x_eq
        return md.f_at_min + dx @ md.j_at_min.T, md.f_at_max + dx @ md.j_at_max.T

    def _roads(self, obs, ctx) -> np.ndarray:
        """Road heights r_0..r_N about the operating point, flattened."""
        md = self.model
        r0 = np.ravel(obs.road) - md.r_eq
        if self.preview:
            return np.concatenate([r0, np.ravel(ctx.preview) - md.r_eq_n])
        return r0[md.hold_idx]  # r_0 held over the horizon

    def qp_data(self, state, obs, ctx) -> QPData:
        """The QP the step solves at ``obs`` (for checks against other solvers)."""
        return self._qp(state, np.asarray(obs.x, dtype=float), self._roads(obs, ctx))[0]

    def _qp(self, state, x, rr):
        """The QP at ``x`` and the span ``F(I_max) - F(I_min)`` [N] of each damper.

        Few NumPy calls on purpose: at N = 20 each costs about as much as the arithmetic.
        """
        md, m = self.model, self.model.m
        dx = x - md.x_eq
        span_now = md.f_span + md.j_span @ dx
        u_prev = state["u"]
        # z = [x - x_eq, f_c now (with the coil lag), r_0..r_N, the previous plan shifted
        # by one step]: the plan sets the predicted states at which the span of steps
        # 1..N-1 is evaluated; q and the spans [kN] are one product
        if md.lag:  # the controllable force now, from the coil's own current
            fc = span_now * ((x[md.coil_idx] - md.i_min) * md.inv_span)
            z = np.concatenate([dx, fc, rr, u_prev[m:], u_prev[-m:]])
        else:
            z = np.concatenate([dx, rr, u_prev[m:], u_prev[-m:]])
        out = md.g_c + md.g_z @ z
        q, span = out[: md.n_u], out[md.n_u :]
        return QPData(md.H, q, np.minimum(span, 0.0), np.maximum(span, 0.0)), span_now

    # -- HostController --------------------------------------------------------------

    def init(self, plant, params) -> dict:
        md, n = self.model, self.horizon
        nu = n * md.m
        state: dict[str, Any] = {
            "u": np.zeros(nu),
            "fallbacks": 0,
            "solves": 0,
            "iterations": 0,
            "solve_time_s": 0.0,
        }
        lo, hi = -np.ones(nu), np.ones(nu)
        if self.solver == "osqp":
            import osqp

            prob = osqp.OSQP()
            opts = {
                "verbose": False,
                "eps_abs": 1e-7,
                "eps_rel": 1e-7,
                "polishing": True,
                "max_iter": 4000,
                "warm_starting": True,
                "adaptive_rho": True,
            }
            opts.update(self.settings)
            prob.setup(
                sp.csc_matrix(np.triu(md.H)),
                np.zeros(nu),
                sp.identity(nu, format="csc"),
                lo,
                hi,
                **opts,
            )
            state["osqp"] = prob
        elif self.solver == "daqp":
            import daqp

            # one workspace for the run: H is factorised once, each step updates the
            # vectors, and the active set of the last solve is the warm start
            model = daqp.Model()
            flag, _ = model.setup(
                md.H, np.zeros(nu), np.zeros((0, nu)), hi, lo, np.zeros(nu, dtype=np.int32)
            )
            if flag < 0:
                raise ParameterError(f"DAQP refused the QP's Hessian (exit flag {flag})")
            if self.settings:
                model.settings = dict(self.settings)
            state["daqp"] = model
        elif self.solver == "proxqp":
            import proxsuite

            qp = proxsuite.proxqp.dense.QP(nu, 0, 0, True)
            qp.settings.eps_abs = float(self.settings.get("eps_abs", 1e-9))
            qp.settings.eps_rel = 0.0
            qp.settings.max_iter = int(self.settings.get("max_iter", 1000))
            qp.settings.verbose = False
            qp.init(md.H, np.zeros(nu), None, None, None, None, None, lo, hi)
            qp.solve()
            # set after the first solve: before init, proxsuite 0.8.0 crashes in update()
            guess = proxsuite.proxqp.InitialGuess.WARM_START_WITH_PREVIOUS_RESULT
            qp.settings.initial_guess = guess
            state["proxqp"] = qp
        return state

    def solve(self, state, data: QPData) -> tuple[np.ndarray | None, int]:
        """Solve ``data`` with the configured solver, warm-started from the plan in
        ``state``: the solution [kN] (``None`` when the solver did not report success)
        and its iteration count."""
        if self.solver == "osqp":
            prob = state["osqp"]
            prob.update(q=data.q, l=data.lo, u=data.hi)
            prob.warm_start(
                x=np.concatenate([state["u"][self.model.m :], state["u"][-self.model.m :]])
            )
            res = prob.solve(raise_error=False)
            ok = res.info.status_val == 1
            return (res.x if ok else None), int(res.info.iter)
        if self.solver == "daqp":
            model = state["daqp"]
            model.update(f=data.q, bupper=data.hi, blower=data.lo)
            x, _, flag, info = model.solve()
            return (np.asarray(x) if flag >= 1 else None), int(info.get("iterations", 0))
        qp = state["proxqp"]
        qp.update(g=data.q, l_box=data.lo, u_box=data.hi)
        qp.solve()
        import proxsuite

        ok = qp.results.info.status == proxsuite.proxqp.QPSolverOutput.PROXQP_SOLVED
        return (np.array(qp.results.x) if ok else None), int(qp.results.info.iter)

    def step(self, state, obs, ctx):
        md = self.model
        x = np.asarray(obs.x, dtype=float)
        data, d = self._qp(state, x, self._roads(obs, ctx))
        start = time.perf_counter()
        sol, iters = self.solve(state, data)
        state["solve_time_s"] += time.perf_counter() - start
        state["solves"] += 1
        state["iterations"] += iters
        # a NaN or inf anywhere makes the sum non-finite (one call, not two)
        if sol is None or not math.isfinite(sol.sum()):
            state["fallbacks"] += 1
            u = skyhook_fallback(
                self.plant, self.params, x, obs.road, float(md.i_min[0]), float(md.i_max[0])
            )
            return state, _shape(u, md.m)
        state["u"] = sol
        # the affine law solved for the current; no authority (a zero span): I_min
        i = md.i_min + sol[: md.m] * md.i_gain / np.where(np.abs(d) > md.span_tol, d, np.inf)
        i = np.minimum(np.maximum(i, md.i_min), md.i_max)  # np.clip costs more at this size
        return state, (i.reshape(()) if md.m == 1 else i)

    def stats(self, state) -> dict[str, float]:
        solves = max(state["solves"], 1)
        return {
            "fallbacks": float(state["fallbacks"]),
            "solves": float(state["solves"]),
            "mean_iterations": state["iterations"] / solves,
            "mean_solve_time_s": state["solve_time_s"] / solves,
        }


def _shape(u: np.ndarray, m: int) -> np.ndarray:
    u = np.asarray(u, dtype=float).reshape(m)
    return u.reshape(()) if m == 1 else u


def _check_int(name: str, value: Any, lo: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int) or value < lo:
        raise ParameterError(f"{name} = {value!r} must be an integer >= {lo}")
    return value


def _affine_damper(plant, params, x_eq, current):
    """``f(I) = a + J (x - x_eq)`` of every damper at the fixed current ``I`` (the force
    is affine in the state for the workbench's dampers at fixed current and Bouc-Wen
    state; checked in the tests against the damper model)."""
    idx = jnp.asarray(coil_state_indices(plant))

    def f(x):
        xc = x.at[idx].set(jnp.broadcast_to(current, idx.shape))
        return jnp.reshape(plant.damper_force(xc, params), (-1,))

    return np.asarray(f(x_eq)), np.asarray(jax.jacfwd(f)(x_eq))


def qp_mpc(
    plant,
    params,
    *,
    weights: Mapping[str, float],
    force_weight: float = 1e-8,
    horizon: int = 20,
    control_rate_hz: float = 400.0,
    preview: bool = False,
    solver: str = "osqp",
    coil_lag: bool = True,
    settings: Mapping[str, Any] | None = None,
) -> QPMPC:
    """A :class:`QPMPC` for ``plant`` at ``params``.

    Parameters
    ----------
    weights : output name -> weight on its square (1/unit^2), as :func:`design.lqr.
        output_weights`; ``force_weight`` [1/N^2] on each commanded force.
    horizon : prediction steps N (>= 1) at the control period ``1/control_rate_hz``.
    preview : use the road ahead (``ctx.preview``, N samples) as a known disturbance.
    solver : ``"osqp"`` (default), ``"daqp"`` or ``"proxqp"``; ``settings`` go to it.
    coil_lag : model the coil lag on the force (else the force follows at once).
    """
    return _build(
        plant,
        params,
        weights=weights,
        force_weight=force_weight,
        horizon=horizon,
        control_rate_hz=control_rate_hz,
        preview=preview,
        solver=solver,
        coil_lag=coil_lag,
        settings=settings,
    )[0]


class _CostPieces(NamedTuple):
    """The parts of :func:`qp_mpc`'s QP that do not depend on the weights (NumPy): the
    stage rows ``A_k U + Z_k z`` of the outputs (before the weights), the terminal state
    ``gam U + z_n z``, the prediction model (``Fd``, ``Bd``, ``Cs``, ``Du``) the terminal
    cost's Riccati equation needs, and the map ``T``, ``t0`` from the step's vector to
    ``z`` (its first ``n_s + n_rr + m`` rows)."""

    A: np.ndarray  # (N, n_e, N m)
    Z: np.ndarray  # (N, n_e, n_s + n_rr + m)
    gam: np.ndarray  # (n_s, N m)
    z_n: np.ndarray  # (n_s, n_s + n_rr + m)
    Fd: np.ndarray
    Bd: np.ndarray
    Cs: np.ndarray
    Du: np.ndarray
    T: np.ndarray
    t0: np.ndarray
    output_names: tuple[str, ...]


def _build(
    plant,
    params,
    *,
    weights,
    force_weight,
    horizon,
    control_rate_hz,
    preview,
    solver,
    coil_lag,
    settings,
) -> tuple[QPMPC, _CostPieces]:
    """:func:`qp_mpc`'s controller and the weight-free parts of its QP (every argument
    given: :func:`qp_mpc` holds the defaults)."""
    horizon = _check_int("horizon", horizon, 1)
    if solver not in QP_SOLVERS:
        raise ParameterError(f"solver = {solver!r}; allowed: {', '.join(QP_SOLVERS)}")
    if not (isinstance(control_rate_hz, int | float) and control_rate_hz > 0):
        raise ParameterError(f"control_rate_hz = {control_rate_hz!r} must be a number > 0")
    ok = isinstance(force_weight, int | float) and math.isfinite(force_weight)
    if not (ok and force_weight >= 0):
        raise ParameterError(f"force_weight = {force_weight!r} must be a finite number >= 0")
    dt = 1.0 / float(control_rate_hz)
    lin = force_model(plant, params)
    w = output_weights(lin.output_names, weights)
    n2 = 2 * plant.n_positions
    m = len(plant.input_names)
    A, B, G = (np.asarray(a) for a in (lin.A, lin.B, lin.G))
    # D_road cancels: the outputs are taken about their static values on the road
    C, D = np.asarray(lin.C), np.asarray(lin.D)
    n_r = G.shape[1]
    x_eq = np.asarray(plant.initial_state(params, plant.road_array(0.0)))  # lin's point
    f_eq = np.asarray(lin.u_eq, dtype=float).reshape(m)
    damper = params.damper
    i_min = np.broadcast_to(np.asarray(damper.i_min, dtype=float), (m,)).copy()
    i_max = np.broadcast_to(np.asarray(damper.i_max, dtype=float), (m,)).copy()
    tau = np.broadcast_to(np.asarray(damper.tau_coil, dtype=float), (m,))

    # static equilibrium on a road at height r: mechanical state and damper force
    x_rest, sens = (np.asarray(a) for a in plant.static_response(params))
    idx = np.asarray(coil_state_indices(plant))

    def static_force(r):
        xs = jnp.asarray(x_rest) + jnp.asarray(sens) @ r
        return jnp.reshape(plant.damper_force(xs, params), (-1,))

    uf_sens = np.asarray(jax.jacfwd(static_force)(jnp.zeros(n_r)))
    f_min, j_min = _affine_damper(plant, params, jnp.asarray(x_eq), i_min)
    f_max, j_max = _affine_damper(plant, params, jnp.asarray(x_eq), i_max)
    jm_min = j_min[:, :n2]

    # dx' = A dx + B dF + G dr with dF = jm_min dx + f_c + w: the force at I_min moves
    # into the dynamics; u is the (commanded) controllable force f_c, w a disturbance
    a_m = A + B @ jm_min
    c_m = C + D @ jm_min
    if coil_lag:
        n_s = n2 + m
        Ac = np.zeros((n_s, n_s))
        Ac[:n2, :n2], Ac[:n2, n2:] = a_m, B
        Ac[n2:, n2:] = -np.diag(1.0 / tau)
        Bc = np.vstack([np.zeros((n2, m)), np.diag(1.0 / tau)])
        Gc = np.vstack([G, np.zeros((m, n_r))])
        Wc = np.vstack([B, np.zeros((m, m))])
        Cs, Du = np.hstack([c_m, D]), np.zeros_like(D)
        s_sens = np.vstack([sens[:n2], np.zeros((m, n_r))])
    else:
        n_s = n2
        Ac, Bc, Gc, Wc, Cs, Du = a_m, B, G, B, c_m, D
        s_sens = sens[:n2]
    Dw = D
    # outputs about their static values on the road: e = Cs s + Du u + Dw w - E r
    E = C @ sens[:n2] + D @ uf_sens
    n_in = m + n_r + m
    big = np.zeros((n_s + n_in, n_s + n_in))
    big[:n_s, :n_s] = Ac
    big[:n_s, n_s:] = np.hstack([Bc, Gc, Wc])
    e = scipy.linalg.expm(big * dt)
    Fd = e[:n_s, :n_s]
    Bd, Gd, Wd = e[:n_s, n_s : n_s + m], e[:n_s, n_s + m : n_s + m + n_r], e[:n_s, n_s + m + n_r :]

    Q = Cs.T @ (w[:, None] * Cs)
    Nx = Cs.T @ (w[:, None] * Du)
    R = Du.T @ (w[:, None] * Du) + force_weight * np.eye(m)
    if np.min(np.linalg.eigvalsh(R)) <= 1e-12 * max(1.0, float(np.max(np.abs(R)))):
        raise ParameterError(
            "the force weighting R = D'WD + force_weight I is singular: give force_weight > 0"
            + (" (with the coil lag the force reaches no output directly)" if coil_lag else "")
        )
    try:
        P = scipy.linalg.solve_discrete_are(Fd, Bd, Q, R, s=Nx)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ParameterError(
            f"no terminal cost: the Riccati equation of the prediction model has no "
            f"stabilising solution with these weights ({exc})"
        ) from exc

    n = horizon
    n_rr = (n + 1) * n_r
    # s_k = phi_k s_0 + gam_k U + psi_k r + om_k w
    powers = [np.eye(n_s)]
    for _ in range(n):
        powers.append(Fd @ powers[-1])

    def s_k_maps(k):
        gam = np.zeros((n_s, n * m))
        psi = np.zeros((n_s, n_rr))
        om = np.zeros((n_s, m))
        for j in range(k):
            pj = powers[k - 1 - j]
            gam[:, j * m : (j + 1) * m] = pj @ Bd
            psi[:, j * n_r : (j + 1) * n_r] = pj @ Gd
            om += pj @ Wd
        return powers[k], gam, psi, om

    # the cost as |M_u U + M_s s_0 + M_r r + M_w w|^2 (U in N)
    wh = np.sqrt(w)
    ev, V = np.linalg.eigh(0.5 * (P + P.T))
    L = np.sqrt(np.maximum(ev, 0.0))[:, None] * V.T  # L'L = P (P may be singular)
    n_e = len(w)
    rows_e = n * n_e + n_s + n * m
    M_u = np.zeros((rows_e, n * m))
    M_s = np.zeros((rows_e, n_s))
    M_r = np.zeros((rows_e, n_rr))
    M_w = np.zeros((rows_e, m))
    maps = [s_k_maps(k) for k in range(n + 1)]
    a_st, z_st = [], []  # the stage rows before the weights (_CostPieces)
    for k, (ms, mu_, mr, mw) in enumerate(maps):
        rk = np.zeros((n_r, n_rr))
        rk[:, k * n_r : (k + 1) * n_r] = np.eye(n_r)
        if k < n:
            uk = np.zeros((m, n * m))
            uk[:, k * m : (k + 1) * m] = np.eye(m)
            rows = slice(k * n_e, (k + 1) * n_e)
            a_st.append(Cs @ mu_ + Du @ uk)
            z_st.append(np.hstack([Cs @ ms, Cs @ mr - E @ rk, Cs @ mw + Dw]))
            M_s[rows] = wh[:, None] * (Cs @ ms)
            M_u[rows] = wh[:, None] * (Cs @ mu_ + Du @ uk)
            M_r[rows] = wh[:, None] * (Cs @ mr - E @ rk)
            M_w[rows] = wh[:, None] * (Cs @ mw + Dw)
            if force_weight > 0:
                rows = slice(n * n_e + n_s + k * m, n * n_e + n_s + (k + 1) * m)
                M_u[rows] = math.sqrt(force_weight) * uk
        else:  # terminal: the deviation from the static equilibrium on r_N
            rows = slice(n * n_e, n * n_e + n_s)
            M_s[rows], M_u[rows] = L @ ms, L @ mu_
            M_r[rows], M_w[rows] = L @ (mr - s_sens @ rk), L @ mw
            gam, z_n = mu_, np.hstack([ms, mr - s_sens @ rk, mw])
    H = 2.0 * M_u.T @ M_u * _KN**2
    H = 0.5 * (H + H.T)
    if np.min(np.linalg.eigvalsh(H)) <= 1e-12 * np.max(np.abs(np.diag(H))):
        raise ParameterError(
            "the QP's Hessian is singular: give force_weight > 0 or weigh an output that "
            "every damper force reaches (body_acc)"
        )
    # the cost scaled to a unit Hessian diagonal: the solvers' tolerances are absolute
    scale = float(np.max(np.diag(H)))
    q_z = 2.0 * M_u.T @ np.hstack([M_s, M_r, M_w]) * _KN / scale

    # span of the controllable force at step k, at the mechanical state of the plan:
    # z = [s_0, r_0..r_N, w, U_guess]
    n_z = n_s + n_rr + m + n * m
    j_span = (j_max - j_min)[:, :n2]
    k_span = np.zeros((n * m, n_z))
    k_span[:m, :n2] = j_span
    for k in range(1, n):
        ms, mu_, mr, mw = maps[k]
        mech = np.hstack([ms[:n2], mr[:n2], mw[:n2], mu_[:n2]])
        k_span[k * m : (k + 1) * m] = j_span @ mech
    # one map from z = [x - x_eq, f_c (lag), r, U_guess] to [q; span]: the old blocks
    # read s_0 = [dx_mech, f_c], r, w = w0 + Jd dx_damp, U
    n_st = plant.n_states
    n_fc = m if coil_lag else 0
    n_znew = n_st + n_fc + n_rr + n * m
    T = np.zeros((n_z, n_znew))
    t0 = np.zeros(n_z)
    T[:n2, :n2] = np.eye(n2)
    T[n2:n_s, n_st : n_st + n_fc] = np.eye(n_fc)
    T[n_s : n_s + n_rr, n_st + n_fc : n_st + n_fc + n_rr] = np.eye(n_rr)
    T[n_s + n_rr : n_s + n_rr + m, n2:n_st] = j_min[:, n2:]
    t0[n_s + n_rr : n_s + n_rr + m] = f_min - f_eq
    T[n_s + n_rr + m :, n_st + n_fc + n_rr :] = np.eye(n * m)
    q_full = np.hstack([q_z, np.zeros((n * m, n * m))])
    jd_span = np.zeros((n * m, n_znew))
    jd_span[:, n2:n_st] = np.tile((j_max - j_min)[:, n2:], (n, 1))
    g_z = np.vstack([q_full @ T, k_span @ T + jd_span])
    g_c = np.concatenate([q_full @ t0, np.tile(f_max - f_min, n) + k_span @ t0])
    g_z[n * m :] /= _KN  # the spans in kN, as the QP's bounds
    g_c[n * m :] /= _KN
    model = _Model(
        m=m,
        lag=coil_lag,
        x_eq=x_eq,
        r_eq=np.asarray(lin.r_eq, dtype=float).reshape(-1),
        r_eq_n=np.tile(np.asarray(lin.r_eq, dtype=float).reshape(-1), n),
        hold_idx=np.tile(np.arange(n_r), n + 1),
        H=H / scale,
        n_u=n * m,
        g_z=g_z,
        g_c=g_c,
        f_at_min=f_min,
        f_at_max=f_max,
        j_at_min=j_min,
        j_at_max=j_max,
        f_span=f_max - f_min,
        j_span=j_max - j_min,
        i_min=i_min,
        i_max=i_max,
        inv_span=np.where(i_max > i_min, 1.0 / np.where(i_max > i_min, i_max - i_min, 1.0), 0.0),
        i_span=i_max - i_min,
        i_gain=(i_max - i_min) * _KN,
        span_tol=1e-9 * (1.0 + np.abs(f_min)),
        coil_idx=idx,
    )
    nz = n_s + n_rr + m
    pieces = _CostPieces(
        A=np.stack(a_st),
        Z=np.stack(z_st),
        gam=gam,
        z_n=z_n,
        Fd=Fd,
        Bd=Bd,
        Cs=Cs,
        Du=Du,
        T=T[:nz],
        t0=t0[:nz],
        output_names=tuple(lin.output_names),
    )
    host = QPMPC(plant, params, horizon, bool(preview), solver, model, dict(settings or {}))
    return host, pieces


class QPMPCJax(Controller):
    """The QP-MPC of :func:`qp_mpc` with its QP solved in JAX (:func:`design.boxqp.
    box_qp`): traceable, so it runs inside the jitted and vmapped loop
    (:func:`workbench.simulate.simulate`, :func:`workbench.batch.run_batch`).

    The same QP as :class:`QPMPC` (built from its model) and the same law around it:
    the plan and the active sets of the last step, shifted by one step, are the warm
    start; a step whose active sets have not settled after ``iterations`` set updates
    gives the on/off sky-hook current (eq. 4) and is counted in the state. Reads the
    plant state and the road (:class:`workbench.simulate.FullStateObserver`).
    """

    observation: ClassVar[str] = "state"

    H: jax.Array
    g_z: jax.Array
    g_c: jax.Array
    x_eq: jax.Array
    r_eq: jax.Array
    r_eq_n: jax.Array
    hold_idx: jax.Array
    f_span: jax.Array
    j_span: jax.Array
    i_min: jax.Array
    i_max: jax.Array
    i_gain: jax.Array
    span_tol: jax.Array
    inv_span: jax.Array
    coil_idx: jax.Array
    plant: Any = eqx.field(static=True)
    params: Any
    m: int = eqx.field(static=True)
    horizon: int = eqx.field(static=True)
    preview: bool = eqx.field(static=True)
    lag: bool = eqx.field(static=True)
    iterations: int = eqx.field(static=True)

    @property
    def preview_steps(self) -> int:  # type: ignore[override]
        return self.horizon if self.preview else 0

    def init(self, plant, params):
        n_u = self.horizon * self.m
        none = jnp.zeros(n_u, bool)
        return {"u": jnp.zeros(n_u), "at_lo": none, "at_hi": none, "fallbacks": jnp.int32(0)}

    def step(self, state, obs, ctx):
        return _jax_step(self, self.H, self.g_z, self.g_c, state, obs, ctx, implicit=False)

    def stats(self, state) -> dict[str, float]:
        """``fallbacks``: steps that used the sky-hook law."""
        return {"fallbacks": float(state["fallbacks"])}


class WeightedQPMPC(OutputWeighted):
    """:class:`QPMPCJax` with its weights as fields (:class:`design.lqr.
    OutputWeighted`). ``init`` assembles the QP from them in JAX, once
    per closed loop: the terminal cost by :func:`design.lqr.dare`, the Hessian and the
    linear term from the weight-free stage rows of :func:`qp_mpc`'s build. Each step
    solves its QP by :func:`design.boxqp.box_qp` with ``implicit=True``, so a closed
    loop is differentiable in the weights (forward and reverse mode; tuning,
    :mod:`design.tuning`). With the same weights it is :func:`qp_mpc_jax`'s controller
    (the QP's data agree to rounding: a test). Build with :func:`weighted_qp_mpc`.
    """

    observation: ClassVar[str] = "state"

    Hs: jax.Array  # (n_e, N m, N m): per output, sum_k A_k[e]' A_k[e]
    Qs: jax.Array  # (n_e, N m, n_z): per output, sum_k A_k[e]' Z_k[e]
    gam: jax.Array
    z_n: jax.Array
    Fd: jax.Array
    Bd: jax.Array
    Cs: jax.Array
    Du: jax.Array
    T: jax.Array
    t0: jax.Array
    law: QPMPCJax  # the twin at the build's weights: every part of the step but its QP

    @property
    def preview_steps(self) -> int:  # type: ignore[override]
        return self.law.preview_steps

    def qp(self) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``H``, ``g_z``, ``g_c`` of the current weights (as :func:`qp_mpc` builds
        them: kN, the cost scaled to a unit Hessian diagonal)."""
        w = self.weight_vector()
        P = self.riccati(self.Fd, self.Bd, self.Cs, self.Du)[0]
        n_u = self.Hs.shape[1]
        h = jnp.einsum("e,eij->ij", w, self.Hs) + self.force_weight * jnp.eye(n_u)
        h = 2.0 * (h + self.gam.T @ P @ self.gam) * _KN**2
        h = 0.5 * (h + h.T)
        scale = jnp.max(jnp.diag(h))
        q_z = jnp.einsum("e,eij->ij", w, self.Qs) + self.gam.T @ P @ self.z_n
        q_z = 2.0 * q_z * _KN / scale
        # the span rows of g_z, g_c: no weight reaches them
        g_z = jnp.concatenate([q_z @ self.T, self.law.g_z[n_u:]])
        g_c = jnp.concatenate([q_z @ self.t0, self.law.g_c[n_u:]])
        return h / scale, g_z, g_c

    def fixed(self) -> QPMPCJax:
        """The :class:`QPMPCJax` of the current weights' QP."""
        qp = self.qp()
        return eqx.tree_at(lambda c: (c.H, c.g_z, c.g_c), self.law, qp)

    def init(self, plant, params):
        return {**self.law.init(plant, params), "qp": self.qp()}

    def step(self, state, obs, ctx):
        H, g_z, g_c = state["qp"]
        new, u = _jax_step(self.law, H, g_z, g_c, state, obs, ctx, implicit=True)
        return {**new, "qp": state["qp"]}, u

    def stats(self, state) -> dict[str, float]:
        """``fallbacks``: steps that used the sky-hook law."""
        return self.law.stats(state)


def _jax_step(c, H, g_z, g_c, state, obs, ctx, *, implicit: bool):
    """One step of the JAX QP-MPC ``c`` with the QP ``H``, ``g_z``, ``g_c`` (of
    :class:`QPMPCJax` or :class:`WeightedQPMPC`)."""
    m, n_u = c.m, c.horizon * c.m
    x = jnp.asarray(obs.x)
    dx = x - c.x_eq
    span_now = c.f_span + c.j_span @ dx
    r0 = jnp.reshape(obs.road, (-1,)) - c.r_eq
    if c.preview:
        rr = jnp.concatenate([r0, jnp.reshape(ctx.preview, (-1,)) - c.r_eq_n])
    else:
        rr = r0[c.hold_idx]
    u_prev = state["u"]
    shift = lambda v: jnp.concatenate([v[m:], v[-m:]])  # noqa: E731
    parts = [dx, rr, shift(u_prev)]
    if c.lag:
        parts.insert(1, span_now * ((x[c.coil_idx] - c.i_min) * c.inv_span))
    out = g_c + g_z @ jnp.concatenate(parts)
    q, span = out[:n_u], out[n_u:]
    res = box_qp(
        H,
        q,
        jnp.minimum(span, 0.0),
        jnp.maximum(span, 0.0),
        shift(state["at_lo"]),
        shift(state["at_hi"]),
        iterations=c.iterations,
        implicit=implicit,
    )
    safe = jnp.where(jnp.abs(span_now) > c.span_tol, span_now, jnp.inf)
    i = jnp.clip(c.i_min + res.x[:m] * c.i_gain / safe, c.i_min, c.i_max)
    o = c.plant.observe(x, jnp.zeros_like(x), c.plant.road_array(obs.road), c.params)
    v_s = jnp.reshape(o.v_s, (-1,))
    i_sh = jnp.where(v_s * (v_s - jnp.reshape(o.v_u, (-1,))) >= 0.0, c.i_max, c.i_min)
    ok = res.converged
    state = {
        "u": jnp.where(ok, res.x, u_prev),
        "at_lo": res.at_lo,
        "at_hi": res.at_hi,
        "fallbacks": state["fallbacks"] + jnp.where(ok, 0, 1).astype(jnp.int32),
    }
    u = jnp.where(ok, i, i_sh)
    return state, (u.reshape(()) if m == 1 else u)


def qp_mpc_jax(plant, params, *, iterations: int = 20, **options) -> QPMPCJax:
    """A :class:`QPMPCJax`: the QP of :func:`qp_mpc` (same ``options``, without
    ``solver`` and ``settings``) solved by ``iterations`` active-set updates in JAX."""
    for key in ("solver", "settings"):
        if key in options:
            raise ParameterError(f"{key} does not apply to the JAX QP-MPC (it has one solver)")
    iterations = _check_int("iterations", iterations, 1)
    return _twin(qp_mpc(plant, params, solver="daqp", **options), iterations)


def _twin(host: QPMPC, iterations: int) -> QPMPCJax:
    """The :class:`QPMPCJax` of ``host``'s QP."""
    md = host.model
    a = jnp.asarray
    return QPMPCJax(
        H=a(md.H), g_z=a(md.g_z), g_c=a(md.g_c), x_eq=a(md.x_eq), r_eq=a(md.r_eq),
        r_eq_n=a(md.r_eq_n), hold_idx=a(md.hold_idx), f_span=a(md.f_span),
        j_span=a(md.j_span), i_min=a(md.i_min), i_max=a(md.i_max), i_gain=a(md.i_gain),
        span_tol=a(md.span_tol), inv_span=a(md.inv_span), coil_idx=a(md.coil_idx),
        plant=host.plant, params=host.params, m=md.m, horizon=host.horizon,
        preview=host.preview, lag=md.lag, iterations=iterations,
    )  # fmt: skip


def weighted_qp_mpc(
    plant,
    params,
    *,
    weights: Mapping[str, float],
    iterations: int = 20,
    **options,
) -> WeightedQPMPC:
    """A :class:`WeightedQPMPC` of ``plant`` at ``params``: ``weights`` (keys from
    :data:`design.lqr.LQR_OUTPUTS` that the plant's model has) and ``options`` as
    :func:`qp_mpc_jax`.

    Raises
    ------
    ParameterError
        As :func:`qp_mpc` (which builds and checks the same QP at these weights).
    """
    for key in ("solver", "settings"):
        if key in options:
            raise ParameterError(f"{key} does not apply to the JAX QP-MPC (it has one solver)")
    iterations = _check_int("iterations", iterations, 1)
    defaults = {
        k: p.default
        for k, p in inspect.signature(qp_mpc).parameters.items()
        if p.default is not inspect.Parameter.empty
    }
    opts = {**defaults, **options, "solver": "daqp"}
    host, pc = _build(plant, params, weights=weights, **opts)
    a = jnp.asarray
    w = {f"w_{b}": float(weights.get(b, 0.0)) for b in LQR_OUTPUTS}
    return WeightedQPMPC(
        **w,
        force_weight=float(opts["force_weight"]),
        Hs=a(np.einsum("kei,kej->eij", pc.A, pc.A)),
        Qs=a(np.einsum("kei,kej->eij", pc.A, pc.Z)),
        gam=a(pc.gam), z_n=a(pc.z_n), Fd=a(pc.Fd), Bd=a(pc.Bd), Cs=a(pc.Cs), Du=a(pc.Du),
        T=a(pc.T), t0=a(pc.t0), law=_twin(host, iterations),
        output_bases=output_bases(pc.output_names),
    )  # fmt: skip
