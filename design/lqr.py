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
    "ClippedLQR",
    "LQRDesign",
    "clipped_lqr",
    "force_model",
    "lqr_design",
    "output_weights",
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
        n2 = self.gain.shape[1]
        x_static = self.x_rest + self.sens @ jnp.reshape(obs.road, (-1,))
        delta = obs.x[:n2] - x_static[:n2]
        f_eq = self.plant.damper_force(x_static, self.params)
        force = f_eq - jnp.reshape(self.gain @ delta, jnp.shape(f_eq))
        return state, current_for_force(self.plant, self.params, obs.x, force)


def clipped_lqr(
    plant,
    params,
    *,
    weights: Mapping[str, float],
    force_weight: float = 0.0,
    control_rate_hz: float = 400.0,
) -> ClippedLQR:
    """A :class:`ClippedLQR` designed by :func:`lqr_design` at the control rate [Hz]."""
    if not (isinstance(control_rate_hz, int | float) and control_rate_hz > 0):
        raise ParameterError(f"control_rate_hz = {control_rate_hz!r} must be a number > 0")
    d = lqr_design(
        plant, params, weights=weights, force_weight=force_weight, dt=1.0 / control_rate_hz
    )
    x_rest, sens = plant.static_response(params)
    return ClippedLQR(jnp.asarray(d.K), x_rest, sens, plant, params)
