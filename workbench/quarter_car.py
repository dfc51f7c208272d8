"""Quarter car with double-wishbone geometry and an MR damper, eq. (9)-(10).

State ``x = [z_s, z_u, v_s, v_u, z_bw, i_coil]``: sprung and unsprung
displacement from static equilibrium (m), their velocities (m/s), the damper's
Bouc-Wen state and the coil current (A). Input ``u``: commanded current (A).
``road``: road displacement under the tyre (m).
"""

from __future__ import annotations

import dataclasses
from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from workbench.damper import (
    TABLE1_CORRECTED,
    TABLE1_PRINTED,
    MRDamperParams,
    bouc_wen_force,
    bouc_wen_zdot,
    coil_current_rate,
)
from workbench.geometry import (
    TABLE_B1,
    DoubleWishboneGeometry,
    damper_dip_angle,
    lambda_closed_form,
)
from workbench.paper import SECTION41
from workbench.plant import Plant
from workbench.validate import check_positive

__all__ = [
    "CALIBRATED",
    "CALIBRATED_DAMPER",
    "SECTION41_PRINTED",
    "SECTION41_SWAPPED",
    "QuarterCar",
    "QuarterCarObs",
    "QuarterCarParams",
    "linear_state_space",
]


class QuarterCarParams(eqx.Module):
    """Quarter-car parameters (section 4.1, Table B1, Table 1).

    Attributes
    ----------
    m_s, m_u : float
        Sprung and unsprung mass [kg].
    k_s, k_t : float
        Suspension spring and tyre stiffness [N/m].
    geometry : DoubleWishboneGeometry
        Linkage of Appendix B; gives lambda and beta.
    damper : MRDamperParams
        MR damper model.
    """

    m_s: float | jax.Array = SECTION41["m_s"]
    m_u: float | jax.Array = SECTION41["m_u"]
    k_s: float | jax.Array = SECTION41["k_s"]
    k_t: float | jax.Array = SECTION41["k_t"]
    geometry: DoubleWishboneGeometry = TABLE_B1
    damper: MRDamperParams = TABLE1_PRINTED

    def __check_init__(self) -> None:
        for name in ("m_s", "m_u", "k_s", "k_t"):
            check_positive("QuarterCarParams", name, getattr(self, name))

    @property
    def lam(self) -> jax.Array:
        """Lever ratio lambda (eq. B-9)."""
        return lambda_closed_form(self.geometry)

    @property
    def beta(self) -> jax.Array:
        """Damper dip angle beta [rad] (eq. B-1)."""
        return damper_dip_angle(self.geometry)

    def replace(self, **changes) -> QuarterCarParams:
        """A copy with some fields changed (validated)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(changes)
        return QuarterCarParams(**fields)


# Section 4.1 as printed (ks = 278 kN/m, kt = 110 kN/m) and with the two swapped,
# which is what a 510.6 kg corner of an SUV needs (docs/seed-notes.md).
SECTION41_PRINTED = QuarterCarParams()
SECTION41_SWAPPED = QuarterCarParams(k_s=SECTION41["k_t"], k_t=SECTION41["k_s"])

# Embedded defaults: the values that ``experiments/quarter_car_table3.toml``
# (experiments.table3) calibrates against Table 3; that experiment recomputes
# them on every reproduction and reports any drift from these numbers.
# Both alpha and tau_coil end on a bound of the search box (0 N and 50 ms).
CALIBRATED_DAMPER = TABLE1_CORRECTED.replace(alpha=0.0, tau_coil=0.05)
CALIBRATED = SECTION41_SWAPPED.replace(damper=CALIBRATED_DAMPER)
CALIBRATED_GD = 4.372e-5  # m^3, G_d(0.1) of the calibrated road


class QuarterCarObs(NamedTuple):
    """What a quarter-car controller sees (true or estimated)."""

    v_s: jax.Array  # sprung mass velocity [m/s]
    v_u: jax.Array  # unsprung mass velocity [m/s]
    a_s: jax.Array  # sprung mass acceleration [m/s^2]
    x_rel: jax.Array  # suspension deflection z_s - z_u [m]


class QuarterCar(Plant):
    """Nonlinear quarter-car plant of eq. (9) with the damper's internal states."""

    state_names: ClassVar[tuple[str, ...]] = ("z_s", "z_u", "v_s", "v_u", "z_bw", "i_coil")
    n_positions: ClassVar[int] = 2
    input_names: ClassVar[tuple[str, ...]] = ("current",)
    road_names: ClassVar[tuple[str, ...]] = ("road",)

    def state_limits(self) -> tuple[float, ...]:
        """2 m, 50 m/s, 1e3 for the Bouc-Wen state (its envelope is ~1.5), 100 A."""
        return (2.0, 2.0, 50.0, 50.0, 1e3, 100.0)

    def rest_state(self, params: QuarterCarParams) -> jax.Array:
        """Static equilibrium, zero Bouc-Wen state, current at ``i_min``."""
        return jnp.zeros(6).at[5].set(params.damper.i_min)

    def initial_state(self, params: QuarterCarParams, road0=None) -> jax.Array:
        """Static equilibrium on the road at height ``road0`` [m] (level road at 0 if
        ``None``): both masses at the road height, so spring, damper and tyre are
        unloaded by the road, zero velocities and Bouc-Wen state, current at ``i_min``."""
        x = self.rest_state(params)
        if road0 is None:
            return x
        r0 = jnp.asarray(road0, dtype=x.dtype)
        return x.at[0].set(r0).at[1].set(r0)

    def initial_command(self, params: QuarterCarParams) -> jax.Array:
        """Current command before the first control instant."""
        return jnp.asarray(params.damper.i_min)

    def damper_force(self, x: jax.Array, params: QuarterCarParams) -> jax.Array:
        """Damper force F [N] of eq. (1)-(3)."""
        z_s, z_u, v_s, v_u, z_bw, i_coil = x
        return bouc_wen_force(params.damper, z_s - z_u, v_s - v_u, z_bw, i_coil)

    def forces(self, x: jax.Array, road: jax.Array, params: QuarterCarParams):
        """Damper force F, suspension force F_d on the lower arm (B-7) and tyre force."""
        f_damper = self.damper_force(x, params)
        return (f_damper, *self._arm_and_tyre(x, f_damper, road, params))

    def _arm_and_tyre(self, x, f_damper, road, params):
        z_s, z_u = x[0], x[1]
        f_d = (params.k_s * (z_u - z_s) - f_damper) / jnp.cos(params.beta)
        f_tyre = params.k_t * (road - z_u)
        return f_d, f_tyre

    def accelerations(self, x, f_damper, road, params: QuarterCarParams) -> jax.Array:
        """Eq. (9): ``m_s z_s'' = lambda F_d`` and ``m_u z_u'' = -lambda F_d + k_t (z_r - z_u)``."""
        f_d, f_tyre = self._arm_and_tyre(x, f_damper, road, params)
        lam = params.lam
        return jnp.stack([lam * f_d / params.m_s, (-lam * f_d + f_tyre) / params.m_u])

    def rhs(self, x: jax.Array, u: jax.Array, road: jax.Array, params: QuarterCarParams):
        """State derivative, eq. (9), with the damper's Bouc-Wen state and coil lag."""
        _, _, v_s, v_u, z_bw, i_coil = x
        a_s, a_u = self.accelerations(x, self.damper_force(x, params), road, params)
        zdot = bouc_wen_zdot(params.damper, v_s - v_u, z_bw)
        idot = coil_current_rate(params.damper, i_coil, u)
        return jnp.stack([v_s, v_u, a_s, a_u, zdot, idot])

    def observe(self, x: jax.Array, xdot: jax.Array, road, params) -> QuarterCarObs:
        """True-state observation for the controller."""
        return QuarterCarObs(v_s=x[2], v_u=x[3], a_s=xdot[2], x_rel=x[0] - x[1])

    def signals(self, x: jax.Array, xdot: jax.Array, road: jax.Array, params: QuarterCarParams):
        """Named output signals (SI) at one instant."""
        f_damper, _, f_tyre = self.forces(x, road, params)
        return {
            "body_acc": xdot[2],
            "wheel_acc": xdot[3],
            "body_vel": x[2],
            "wheel_vel": x[3],
            "suspension_travel": x[0] - x[1],
            "relative_velocity": x[2] - x[3],
            "tyre_load": f_tyre,
            "damper_force": f_damper,
            "current": x[5],
            "road": road,
        }

    def linear_outputs(self, x, acc, f_damper, road, params: QuarterCarParams) -> dict:
        """Body acceleration [m/s^2], body velocity [m/s] (the sky-hook quantity),
        suspension travel [m], dynamic tyre load [N], relative velocity [m/s] and damper
        force [N]."""
        return {
            "body_acc": acc[0],
            "body_vel": x[2],
            "suspension_travel": x[0] - x[1],
            "tyre_load": params.k_t * (road - x[1]),
            "relative_velocity": x[2] - x[3],
            "damper_force": f_damper,
        }


def linear_state_space(params: QuarterCarParams, c_lin: float = 0.0):
    """Matrices of eq. (10), ``X = [z_u, z_s, z_u', z_s']``, ``U = [z_r, F]``.

    ``c_lin`` [N s/m] adds a linear damper inside A (the paper's A has none:
    there the damper force is the input F). Returns ``(A, B, C, D)``.
    """
    lam, cb = params.lam, jnp.cos(params.beta)
    ks, kt, ms, mu = params.k_s, params.k_t, params.m_s, params.m_u
    g = lam / cb
    a = jnp.array(
        [
            [0.0, 0.0, 1.0, 0.0],
            [0.0, 0.0, 0.0, 1.0],
            [-g * ks / mu - kt / mu, g * ks / mu, -g * c_lin / mu, g * c_lin / mu],
            [g * ks / ms, -g * ks / ms, g * c_lin / ms, -g * c_lin / ms],
        ]
    )
    b = jnp.array([[0.0, 0.0], [0.0, 0.0], [kt / mu, g / mu], [0.0, -g / ms]])
    return a, b, jnp.eye(4), jnp.zeros((4, 2))
