"""Clipped-optimal control: LQR on the plant's force model, clipped to the damper.

Tseng & Hedrick (1994): design an LQR for an ideal active force, then give the
damper the current whose force comes closest to it (:func:`design.semiactive.
current_for_force`); Giorgetti et al. (2006) show this is the horizon-1 hybrid MPC.

Model: :meth:`Plant.linearize` with ``input="force"`` (the mechanical states
``[q, dq/dt]`` with the damper forces as inputs), discretised exactly at the control
period. The state fed back is the deviation from the static equilibrium on the road
under the tyres, ``delta = x - x_static(road)``, so that the road's own height is not
regulated away (the road enters the deviation dynamics through its velocity only).

Cost, per control period: ``sum_k y_k' W y_k + rho |u_k|^2`` with ``y = C delta + D u``
the plant's linear outputs (``body_acc``, ``suspension_travel``, ``tyre_load``, ...;
``W`` diagonal, by output name) and ``u`` the damper forces [N] about their value at
the operating point. The output weighting has a cross term ``N = C' W D`` because body
acceleration depends directly on the damper force. The gain solves the discrete
algebraic Riccati equation with that cross term (scipy).

:class:`WeightedLQR` is the same controller with its weights as fields: it solves the
Riccati equation in JAX (:func:`dare`, the structure-preserving doubling algorithm) when
a closed loop starts, so the closed loop is differentiable in the weights (tuning,
:mod:`design.tuning`).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from design.semiactive import current_for_force
from workbench.controllers import Controller
from workbench.validate import ParameterError

__all__ = [
    "LQR_OUTPUTS",
    "LQR_WEIGHT_KEYS",
    "ClippedLQR",
    "LQRDesign",
    "OutputWeighted",
    "WeightedLQR",
    "clipped_current",
    "clipped_lqr",
    "dare",
    "force_model",
    "lqr_design",
    "output_bases",
    "output_weights",
    "weighted_lqr",
]


class LQRDesign(NamedTuple):
    """A discrete LQR: ``u = -K delta`` minimises ``sum x'Qx + 2 x'Nu + u'Ru``.

    ``F, B`` the discrete model (states x forces), ``P`` the Riccati solution.
    """

    K: np.ndarray
    P: np.ndarray
    F: np.ndarray
    B: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    N: np.ndarray

    def riccati_residual(self) -> float:
        """``|F'PF - P + Q - (F'PB + N)(R + B'PB)^-1 (B'PF + N')| / |P|`` (Frobenius)."""
        F, B, P, Q, R, N = self.F, self.B, self.P, self.Q, self.R, self.N
        s = F.T @ P @ B + N
        res = F.T @ P @ F - P + Q - s @ np.linalg.solve(R + B.T @ P @ B, s.T)
        return float(np.linalg.norm(res) / np.linalg.norm(P))


def output_weights(names: tuple[str, ...], weights: Mapping[str, float]) -> np.ndarray:
    """Diagonal of ``W`` over the outputs ``names``; a key names an output (``body_acc``)
    or every entry of a vector output (``tyre_load`` for ``tyre_load[0..3]``).

    Raises
    ------
    ParameterError
        For an unknown name or a weight that is negative or not finite.
    """
    w = np.zeros(len(names))
    bases = sorted({n.split("[")[0] for n in names})
    for key, value in weights.items():
        if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
            raise ParameterError(f"weight {key!r} = {value!r} must be a finite number >= 0")
        hit = [i for i, n in enumerate(names) if n == key or n.split("[")[0] == key]
        if not hit:
            raise ParameterError(f"weight {key!r} names no output; outputs: {', '.join(bases)}")
        w[hit] = float(value)
    return w


def lqr_design(
    plant, params, *, weights: Mapping[str, float], force_weight: float, dt: float
) -> LQRDesign:
    """The clipped-LQR gain of ``plant`` at ``params`` for sample period ``dt`` [s].

    ``weights``: output name -> weight (SI units of the output squared, inverse);
    ``force_weight`` [1/N^2] on each damper force, > 0 unless the outputs already
    weigh every force (``D' W D`` positive definite).
    """
    if not (isinstance(force_weight, int | float) and math.isfinite(force_weight)):
        raise ParameterError(f"force_weight = {force_weight!r} must be a finite number >= 0")
    if force_weight < 0:
        raise ParameterError(f"force_weight = {force_weight!r} must be >= 0")
    lin = force_model(plant, params)
    disc = lin.discretize(dt)
    w = output_weights(lin.output_names, weights)
    C, D = np.asarray(lin.C), np.asarray(lin.D)
    F, B = np.asarray(disc.F), np.asarray(disc.B)
    Q = C.T @ (w[:, None] * C)
    N = C.T @ (w[:, None] * D)
    R = D.T @ (w[:, None] * D) + force_weight * np.eye(D.shape[1])
    if np.min(np.linalg.eigvalsh(R)) <= 1e-12 * max(1.0, np.max(np.abs(R))):
        raise ParameterError(
            "the force weighting R = D'WD + force_weight I is singular: give force_weight > 0 "
            "or weigh an output that every damper force reaches directly (body_acc)"
        )
    # Q - N R^-1 N' >= 0 holds by construction (a Schur complement of [C D]' W [C D]).
    P = scipy.linalg.solve_discrete_are(F, B, Q, R, s=N)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ F + N.T)
    return LQRDesign(K, P, F, B, Q, R, N)


@eqx.filter_jit
def force_model(plant, params):
    """``plant.linearize(params, input="force")``, jitted."""
    # jitted: op-by-op jacfwd of the full vehicle takes ~10 s, compiled ~2 s once
    return plant.linearize(params, input="force")


class ClippedLQR(Controller):
    """Clipped-optimal controller: LQR force on the deviation from the static
    equilibrium on the road, turned into currents by the damper's inverse.

    Needs the plant state and the road (:class:`workbench.simulate.FullStateObserver`).
    ``x_rest`` and ``sens`` give that equilibrium, ``x_rest + sens @ road``
    (:meth:`Plant.static_response`), so a step costs no Newton solve.
    """

    observation: ClassVar[str] = "state"

    gain: jax.Array  # (n_dampers, 2 n_positions)
    x_rest: jax.Array  # (n_states,)
    sens: jax.Array  # (n_states, n_roads)
    plant: Any = eqx.field(static=True)
    params: Any

    def step(self, state, obs, ctx):
        return state, clipped_current(self, self.gain, obs)


def clipped_current(ctrl, gain, obs) -> jax.Array:
    """The currents of the clipped LQR ``ctrl`` (its ``plant``, ``params``, ``x_rest``,
    ``sens``) with gain ``gain`` at the state observation ``obs``: the LQR force on the
    deviation from the static equilibrium on the road, through the damper's inverse."""
    n2 = gain.shape[1]
    x_static = ctrl.x_rest + ctrl.sens @ jnp.reshape(obs.road, (-1,))
    delta = obs.x[:n2] - x_static[:n2]
    f_eq = ctrl.plant.damper_force(x_static, ctrl.params)
    force = f_eq - jnp.reshape(gain @ delta, jnp.shape(f_eq))
    return current_for_force(ctrl.plant, ctrl.params, obs.x, force)


def _check_rate(control_rate_hz) -> None:
    if not (isinstance(control_rate_hz, int | float) and control_rate_hz > 0):
        raise ParameterError(f"control_rate_hz = {control_rate_hz!r} must be a number > 0")


def clipped_lqr(
    plant,
    params,
    *,
    weights: Mapping[str, float],
    force_weight: float = 0.0,
    control_rate_hz: float = 400.0,
) -> ClippedLQR:
    """A :class:`ClippedLQR` designed by :func:`lqr_design` at the control rate [Hz]."""
    _check_rate(control_rate_hz)
    d = lqr_design(
        plant, params, weights=weights, force_weight=force_weight, dt=1.0 / control_rate_hz
    )
    x_rest, sens = plant.static_response(params)
    return ClippedLQR(jnp.asarray(d.K), x_rest, sens, plant, params)


# -- the same design, differentiable in the weights --------------------------------------
# The weighable outputs of Plant.linearize (design.lqr.output_weights keys); a
# WeightedLQR has one field ``w_<name>`` per entry.
LQR_OUTPUTS = (
    "body_acc",
    "suspension_travel",
    "tyre_load",
    "body_vel",
    "pitch_acc",
    "roll_acc",
    "pitch_rate",
    "roll_rate",
)

# Config key (unit in the name) -> output of LQR_OUTPUTS it weighs: the keys of a
# ``clipped_lqr`` [[controllers]] table and of its tuning space.
LQR_WEIGHT_KEYS = {
    "weight_body_acc_s4_per_m2": "body_acc",
    "weight_suspension_travel_per_m2": "suspension_travel",
    "weight_tyre_load_per_n2": "tyre_load",
    "weight_pitch_acc_s4_per_rad2": "pitch_acc",
    "weight_roll_acc_s4_per_rad2": "roll_acc",
    "weight_body_vel_s2_per_m2": "body_vel",
    "weight_pitch_rate_s2_per_rad2": "pitch_rate",
    "weight_roll_rate_s2_per_rad2": "roll_rate",
}


def dare(F, B, Q, R, N=None, *, iterations: int = 48) -> jax.Array:
    """Stabilising solution ``P`` of the discrete algebraic Riccati equation with cross
    term ``N`` (as :func:`scipy.linalg.solve_discrete_are` with ``s=N``), in JAX and
    differentiable in every argument.

    The cross term is removed first (``A = F - B R^-1 N'``, ``H = Q - N R^-1 N'``), then
    the structure-preserving doubling algorithm (Chu, Fan & Lin, Linear Algebra Appl.
    396, 2005, eq. 2.4) runs a fixed number of steps: ``H_k -> P`` quadratically, the
    error falls as ``rho(A_cl)^(2^k)``, so 48 steps reach rounding for any closed-loop
    spectral radius below ``1 - 1e-12`` (a fixed count keeps forward and reverse mode
    simple). Needs ``(F, B)`` stabilisable and the usual detectability.
    """
    F, B, Q, R = (jnp.asarray(a) for a in (F, B, Q, R))
    N = jnp.zeros((F.shape[0], B.shape[1]), F.dtype) if N is None else jnp.asarray(N)
    eye = jnp.eye(F.shape[0], dtype=F.dtype)
    rinv_nt = jnp.linalg.solve(R, N.T)
    a0 = F - B @ rinv_nt
    h0 = Q - N @ rinv_nt
    g0 = B @ jnp.linalg.solve(R, B.T)

    def sym(m):
        return 0.5 * (m + m.T)

    def step(_, c):
        a, g, h = c
        w = eye + g @ h
        wa = jnp.linalg.solve(w, a)  # (I + G H)^-1 A
        wg = jnp.linalg.solve(w, g)  # (I + G H)^-1 G
        return a @ wa, sym(g + a @ wg @ a.T), sym(h + a.T @ h @ wa)

    _, _, p = jax.lax.fori_loop(0, iterations, step, (a0, sym(g0), sym(h0)))
    return p


def output_bases(output_names: tuple[str, ...]) -> tuple[str, ...]:
    """The :data:`LQR_OUTPUTS` entry of each output name (``tyre_load[2]`` ->
    ``tyre_load``), "" for the others."""
    return tuple(n.split("[")[0] if n.split("[")[0] in LQR_OUTPUTS else "" for n in output_names)


class OutputWeighted(Controller):
    """Base of the laws tuned by their output weights (:class:`WeightedLQR`,
    :class:`design.mpc.WeightedQPMPC`): ``w_<output>`` (one per :data:`LQR_OUTPUTS`, SI
    units of the output squared, inverse; 0 leaves it out), ``force_weight`` [1/N^2],
    and ``output_bases``, the :data:`LQR_OUTPUTS` entry of each row of the model's
    outputs (:func:`output_bases`). The tuning sets the weight fields by name."""

    w_body_acc: Any
    w_suspension_travel: Any
    w_tyre_load: Any
    w_body_vel: Any
    w_pitch_acc: Any
    w_roll_acc: Any
    w_pitch_rate: Any
    w_roll_rate: Any
    force_weight: Any
    output_bases: tuple[str, ...] = eqx.field(static=True)

    def weight_vector(self) -> jax.Array:
        """Diagonal of ``W`` over the model's outputs; traceable."""
        return jnp.stack(
            [jnp.asarray(getattr(self, f"w_{b}"), float) if b else 0.0 for b in self.output_bases]
        )

    def riccati(self, F, B, C, D) -> tuple[jax.Array, jax.Array, jax.Array]:
        """``(P, R, N)`` of the discrete model ``F, B`` with outputs ``y = C x + D u``
        weighted by :meth:`weight_vector` and ``force_weight`` on each input:
        ``Q = C'WC``, ``N = C'WD``, ``R = D'WD + force_weight I`` and ``P`` by
        :func:`dare` (as :func:`lqr_design`, in JAX)."""
        w = self.weight_vector()
        Q = C.T @ (w[:, None] * C)
        N = C.T @ (w[:, None] * D)
        R = D.T @ (w[:, None] * D) + self.force_weight * jnp.eye(D.shape[1])
        return dare(F, B, Q, R, N), R, N


class WeightedLQR(OutputWeighted):
    """:class:`ClippedLQR` with its weights as fields (:class:`OutputWeighted`).
    ``init`` designs the gain from them (:func:`dare`), once per closed loop, so a
    closed loop is differentiable in the weights. With the same weights it is
    :func:`clipped_lqr`'s controller (the gains agree to rounding: a test). Build with
    :func:`weighted_lqr`."""

    observation: ClassVar[str] = "state"

    F: jax.Array  # discrete force model at the control period
    B: jax.Array
    C: jax.Array
    D: jax.Array
    x_rest: jax.Array
    sens: jax.Array
    plant: Any = eqx.field(static=True)
    params: Any

    def gain(self) -> jax.Array:
        """The LQR gain ``K`` of the current weights (as :func:`lqr_design`)."""
        P, R, N = self.riccati(self.F, self.B, self.C, self.D)
        return jnp.linalg.solve(R + self.B.T @ P @ self.B, self.B.T @ P @ self.F + N.T)

    def clipped(self) -> ClippedLQR:
        """The :class:`ClippedLQR` of the current weights' gain (for export)."""
        return ClippedLQR(self.gain(), self.x_rest, self.sens, self.plant, self.params)

    def init(self, plant, params):
        return self.gain()

    def step(self, state, obs, ctx):
        return state, clipped_current(self, state, obs)


def weighted_lqr(
    plant,
    params,
    *,
    weights: Mapping[str, float],
    force_weight: float = 0.0,
    control_rate_hz: float = 400.0,
) -> WeightedLQR:
    """A :class:`WeightedLQR` of ``plant`` at ``params`` (arguments as
    :func:`clipped_lqr`; ``weights`` keys from :data:`LQR_OUTPUTS` that the plant's
    model has).

    Raises
    ------
    ParameterError
        As :func:`lqr_design`: an unknown output, a negative or non-finite weight, a
        bad control rate, or a singular force weighting.
    """
    _check_rate(control_rate_hz)
    # The scipy design checks every argument (and that the Riccati equation is solvable)
    # and gives the discrete model.
    d = lqr_design(
        plant, params, weights=weights, force_weight=force_weight, dt=1.0 / control_rate_hz
    )
    lin = force_model(plant, params)
    bases = output_bases(tuple(lin.output_names))
    x_rest, sens = plant.static_response(params)
    w = {f"w_{b}": float(weights.get(b, 0.0)) for b in LQR_OUTPUTS}
    return WeightedLQR(
        **w,
        force_weight=float(force_weight),
        F=jnp.asarray(d.F),
        B=jnp.asarray(d.B),
        C=jnp.asarray(lin.C),
        D=jnp.asarray(lin.D),
        x_rest=x_rest,
        sens=sens,
        plant=plant,
        params=params,
        output_bases=bases,
    )
