"""Full-vehicle rule controllers: per-corner sky-hook (eq. 4), attitude compensation
(eq. 5-8 for all four corners) and the mixed rule of section 3.4.

Sign conventions of figure 9 and :mod:`workbench.full_vehicle`: pitch ``theta`` > 0
lifts the front, roll ``phi`` > 0 lifts the left side, and the body above corner ``i``
moves by ``a_i theta + b_i phi`` with ``a = (l_f, l_f, -l_r, -l_r)`` and
``b = (b_f/2, -b_f/2, b_r/2, -b_r/2)``. The relative velocity ``v = v_s - v_u`` is
negative in compression.

The attitude rule (section 3.3) keeps or forces each damper back towards its
undeformed stroke. With the angle-induced corner displacements ``p = a_i theta``
(pitch) and ``r = b_i phi`` (roll), the corner is taken as *compressed* when

- ``p < 0`` and ``r < 0`` (eq. 5), or
- ``p < 0 <= r`` and ``|p| >= |r|`` (eq. 7, first branch), or
- ``r < 0 <= p`` and ``|p| < |r|`` (eq. 8, second branch),

and as *extended* otherwise (eq. 6, eq. 7 second branch, eq. 8 first branch). The
comparison ``|p|`` vs ``|r|`` is the arc-length test ``|l_f theta|`` vs ``|b_f/2 phi|``
(``|l_r theta|``, ``|b_r/2 phi|`` at the rear). A compressed damper gets ``I_max``
while it keeps compressing (``v < 0``) and 0 otherwise; an extended one gets ``I_max``
while it keeps extending (``v >= 0``). For the left-front corner this reproduces
eq. (5), (6) and (8) literally; eq. (7)'s second branch is printed as
``v > 0 -> 0, v = 0 -> I_max``, which contradicts the principle; ``eq7="printed"``
reads it as ``v <= 0 -> I_max`` instead (docs/seed-notes.md). docs/full-vehicle.md
writes out the table of every corner.
"""

from __future__ import annotations

from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench.controllers import Controller, skyhook_on
from workbench.full_vehicle import FullVehicleParams
from workbench.paper import CURRENT_LIMITS_A, SECTION34_MIXED_RULE
from workbench.validate import ParameterError, check_nonnegative, check_positive, check_range

__all__ = [
    "AttitudeCompensation",
    "CornerSkyHook",
    "MixedController",
    "SmoothMixedController",
    "attitude_active",
    "attitude_demand",
    "corner_compressed",
    "mixed_current",
    "smooth_attitude_active",
    "smooth_attitude_demand",
    "smooth_corner_compressed",
    "smooth_mixed_current",
    "smooth_step",
]

EQ7_READINGS = ("principle", "printed")


def _check_currents(owner: str, i_min, i_max) -> None:
    check_range(owner, "i_min", i_min, 0.0, 3.0)
    check_range(owner, "i_max", i_max, 0.0, 3.0)
    try:
        lo, hi = np.asarray(i_min, dtype=float), np.asarray(i_max, dtype=float)
    except (TypeError, jax.errors.TracerArrayConversionError):
        return
    if np.any(lo > hi):
        raise ParameterError(f"{owner}.i_min = {lo} exceeds i_max = {hi}")


def _check_mixed(owner: str, c) -> None:
    """The invariants of the mixed rule's fields, shared by the exact law and its
    surrogate."""
    check_range(owner, "rho", c.rho, 0.0, 1.0)
    check_range(owner, "mu", c.mu, 0.0, 1.0)
    check_nonnegative(owner, "theta_threshold", c.theta_threshold)
    check_nonnegative(owner, "phi_threshold", c.phi_threshold)
    _check_currents(owner, c.i_min, c.i_max)
    if c.eq7 not in EQ7_READINGS:
        raise ParameterError(f"{owner}.eq7 = {c.eq7!r}; allowed: {', '.join(EQ7_READINGS)}")


def corner_compressed(theta, phi, pitch_levers, roll_levers) -> jax.Array:
    """Which corners the body angles compress (4,) bool, by the arc-length rule."""
    p = pitch_levers * theta
    r = roll_levers * phi
    ap, ar = jnp.abs(p), jnp.abs(r)
    both = (p < 0) & (r < 0)
    pitch_wins = (p < 0) & (r >= 0) & (ap >= ar)
    roll_wins = (p >= 0) & (r < 0) & (ap < ar)
    return both | pitch_wins | roll_wins


def attitude_demand(
    theta, phi, v_rel, pitch_levers, roll_levers, *, eq7: str = "principle"
) -> jax.Array:
    """Attitude rule of eq. (5)-(8) at every corner: True where it asks for ``I_max``."""
    if eq7 not in EQ7_READINGS:
        raise ParameterError(f"eq7 = {eq7!r}; allowed: {', '.join(EQ7_READINGS)}")
    comp = corner_compressed(theta, phi, pitch_levers, roll_levers)
    on = jnp.where(comp, v_rel < 0, v_rel >= 0)
    if eq7 == "printed":
        p, r = pitch_levers * theta, roll_levers * phi
        branch = (p < 0) & (r >= 0) & (jnp.abs(p) < jnp.abs(r))
        on = jnp.where(branch, v_rel <= 0, on)
    return on


def attitude_active(theta, phi, theta_threshold, phi_threshold) -> jax.Array:
    """Trigger of section 3.3: the attitude rule acts when ``|theta|`` or ``|phi|``
    exceeds its threshold [rad]."""
    return (jnp.abs(theta) > theta_threshold) | (jnp.abs(phi) > phi_threshold)


def mixed_current(vertical_on, attitude_on, active, i_min, i_max, rho, mu) -> jax.Array:
    """Mixed rule of section 3.4.

    Both ``I_max`` -> ``I_max``; both ``I_min`` -> ``I_min``; vertical ``I_max`` and
    attitude ``I_min`` -> ``rho I_max``; vertical ``I_min`` and attitude ``I_max`` ->
    ``mu I_max``. Where the attitude rule is not triggered the vertical current is used.
    """
    both = jnp.where(vertical_on, i_max, i_min)
    split = jnp.where(vertical_on, rho * i_max, mu * i_max)
    mixed = jnp.where(vertical_on == attitude_on, both, split)
    return jnp.where(active, mixed, both)


class CornerSkyHook(Controller):
    """On/off sky-hook of eq. (4) at each corner: ``I_max`` when ``v_s (v_s - v_u) >= 0``."""

    i_min: Any = 0.0
    i_max: Any = CURRENT_LIMITS_A[1]

    def __check_init__(self) -> None:
        _check_currents("CornerSkyHook", self.i_min, self.i_max)

    def step(self, state, obs, ctx):
        on = skyhook_on(obs.v_s, obs.v_s - obs.v_u)
        return state, jnp.where(on, self.i_max, self.i_min)


class _Geometry(eqx.Module):
    l_f: Any
    l_r: Any
    b_f: Any
    b_r: Any

    def levers(self):
        a = jnp.stack([self.l_f, self.l_f, -self.l_r, -self.l_r])
        b = jnp.stack([self.b_f / 2, -self.b_f / 2, self.b_r / 2, -self.b_r / 2])
        return jnp.asarray(a, float), jnp.asarray(b, float)


def _geometry(owner: str, l_f, l_r, b_f, b_r) -> _Geometry:
    for name, v in (("l_f", l_f), ("l_r", l_r), ("b_f", b_f), ("b_r", b_r)):
        check_positive(owner, name, v)
    return _Geometry(l_f, l_r, b_f, b_r)


class AttitudeCompensation(Controller):
    """Attitude rule alone (section 3.3): ``I_max`` where eq. (5)-(8) ask, else ``I_min``.

    Attributes
    ----------
    geometry : corner levers (``l_f, l_r, b_f, b_r`` in m).
    theta_threshold, phi_threshold : trigger thresholds [rad]; below both, ``I_min``.
    eq7 : ``"principle"`` or ``"printed"`` reading of eq. (7), second branch.
    """

    geometry: _Geometry
    theta_threshold: Any = 0.0
    phi_threshold: Any = 0.0
    i_min: Any = 0.0
    i_max: Any = CURRENT_LIMITS_A[1]
    eq7: str = eqx.field(static=True, default="principle")

    def __check_init__(self) -> None:
        _check_currents("AttitudeCompensation", self.i_min, self.i_max)
        check_nonnegative("AttitudeCompensation", "theta_threshold", self.theta_threshold)
        check_nonnegative("AttitudeCompensation", "phi_threshold", self.phi_threshold)
        if self.eq7 not in EQ7_READINGS:
            raise ParameterError(
                f"AttitudeCompensation.eq7 = {self.eq7!r}; allowed: {', '.join(EQ7_READINGS)}"
            )

    @classmethod
    def for_vehicle(cls, params: FullVehicleParams, **kw) -> AttitudeCompensation:
        """Take the corner levers from the vehicle parameters."""
        g = _geometry("AttitudeCompensation", params.l_f, params.l_r, params.b_f, params.b_r)
        return cls(g, **kw)

    def step(self, state, obs, ctx):
        a, b = self.geometry.levers()
        v_rel = obs.v_s - obs.v_u
        on = attitude_demand(obs.theta, obs.phi, v_rel, a, b, eq7=self.eq7)
        on &= attitude_active(obs.theta, obs.phi, self.theta_threshold, self.phi_threshold)
        return state, jnp.where(on, self.i_max, self.i_min)


class MixedController(Controller):
    """The paper's combined controller: sky-hook and attitude compensation mixed by
    ``rho`` and ``mu`` (section 3.4; defaults 0.70 and 0.10).

    ``rho = 1, mu = 0`` is exactly the per-corner sky-hook of eq. (4); ``i_max = 0``
    makes a constant 0 A (passive) controller. Both let one compiled loop ``vmap``
    over passive, sky-hook and combined runs.
    """

    geometry: _Geometry
    rho: Any = SECTION34_MIXED_RULE["rho"]
    mu: Any = SECTION34_MIXED_RULE["mu"]
    theta_threshold: Any = 0.0
    phi_threshold: Any = 0.0
    i_min: Any = 0.0
    i_max: Any = CURRENT_LIMITS_A[1]
    eq7: str = eqx.field(static=True, default="principle")

    def __check_init__(self) -> None:
        _check_mixed("MixedController", self)

    @classmethod
    def for_vehicle(cls, params: FullVehicleParams, **kw) -> MixedController:
        """Take the corner levers from the vehicle parameters."""
        g = _geometry("MixedController", params.l_f, params.l_r, params.b_f, params.b_r)
        return cls(g, **kw)

    def step(self, state, obs, ctx):
        a, b = self.geometry.levers()
        v_rel = obs.v_s - obs.v_u
        vertical = skyhook_on(obs.v_s, v_rel)
        att = attitude_demand(obs.theta, obs.phi, v_rel, a, b, eq7=self.eq7)
        active = attitude_active(obs.theta, obs.phi, self.theta_threshold, self.phi_threshold)
        u = mixed_current(vertical, att, active, self.i_min, self.i_max, self.rho, self.mu)
        return state, u


# -- smooth surrogates (gradient-based tuning) ------------------------------------------
# Each relaxes one switching decision of the exact laws above by a logistic step of
# a width in the decision's own unit; every one tends to the exact decision as its width
# goes to 0, away from the switching surface (tests/test_tuning_surrogates.py). The
# exact laws are untouched: the reproduction's numbers come from them alone.


def smooth_step(x, width) -> jax.Array:
    """``sigmoid(x / width)``, the relaxation of ``x >= 0`` (or ``x > 0``) of width
    ``width`` (same unit as ``x``); in [0, 1], 1/2 on the switching surface."""
    return jax.nn.sigmoid(x / width)


def smooth_corner_compressed(theta, phi, pitch_levers, roll_levers, width_m) -> jax.Array:
    """Relaxation of :func:`corner_compressed`: the degree [0, 1] to which the body
    angles compress each corner (eq. 5, eq. 7 first and eq. 8 second branch).

    ``width_m`` [m] relaxes the signs of the corner displacements ``p = a theta`` and
    ``r = b phi`` and the arc-length test ``|p| >= |r|``. The three exact cases are
    disjoint, so their relaxed indicators add up.
    """
    p = pitch_levers * theta
    r = roll_levers * phi
    neg_p = smooth_step(-p, width_m)
    neg_r = smooth_step(-r, width_m)
    pitch_ge = smooth_step(jnp.abs(p) - jnp.abs(r), width_m)
    both = neg_p * neg_r
    pitch_wins = neg_p * (1.0 - neg_r) * pitch_ge
    roll_wins = (1.0 - neg_p) * neg_r * (1.0 - pitch_ge)
    return both + pitch_wins + roll_wins


def smooth_attitude_demand(
    theta,
    phi,
    v_rel,
    pitch_levers,
    roll_levers,
    width_m,
    width_m_per_s,
    *,
    eq7: str = "principle",
) -> jax.Array:
    """Relaxation of :func:`attitude_demand` (eq. 5-8): the degree [0, 1] to which the
    attitude rule asks for ``I_max`` at every corner; ``width_m_per_s`` [m/s] relaxes
    the sign of the relative velocity ``v_rel``, ``width_m`` [m] the geometry tests."""
    if eq7 not in EQ7_READINGS:
        raise ParameterError(f"eq7 = {eq7!r}; allowed: {', '.join(EQ7_READINGS)}")
    comp = smooth_corner_compressed(theta, phi, pitch_levers, roll_levers, width_m)
    compressing = smooth_step(-v_rel, width_m_per_s)
    on = comp * compressing + (1.0 - comp) * (1.0 - compressing)
    if eq7 == "printed":
        p, r = pitch_levers * theta, roll_levers * phi
        branch = (
            smooth_step(-p, width_m)
            * (1.0 - smooth_step(-r, width_m))
            * (1.0 - smooth_step(jnp.abs(p) - jnp.abs(r), width_m))
        )
        on = branch * compressing + (1.0 - branch) * on
    return on


def smooth_attitude_active(theta, phi, theta_threshold, phi_threshold, width_rad) -> jax.Array:
    """Relaxation of :func:`attitude_active` (section 3.3's trigger): the degree [0, 1]
    to which ``|theta| > theta_threshold`` or ``|phi| > phi_threshold`` [rad]."""
    below_theta = 1.0 - smooth_step(jnp.abs(theta) - theta_threshold, width_rad)
    below_phi = 1.0 - smooth_step(jnp.abs(phi) - phi_threshold, width_rad)
    return 1.0 - below_theta * below_phi


def smooth_mixed_current(vertical, attitude, active, i_min, i_max, rho, mu) -> jax.Array:
    """The mixed rule of section 3.4 on relaxed decisions in [0, 1].

    The exact rule's four cases (both on, both off, vertical only -> ``rho I_max``,
    attitude only -> ``mu I_max``) weighted by the products of the degrees; with 0/1
    decisions it is :func:`mixed_current` exactly.
    """
    both = i_min + (i_max - i_min) * vertical
    split = vertical * (1.0 - attitude) * rho * i_max + (1.0 - vertical) * attitude * mu * i_max
    mixed = vertical * attitude * i_max + (1.0 - vertical) * (1.0 - attitude) * i_min + split
    return active * mixed + (1.0 - active) * both


class SmoothMixedController(Controller):
    """Differentiable surrogate of :class:`MixedController` (eq. 4, eq. 5-8 and the mixed
    rule of section 3.4), for gradient-based tuning of ``rho``, ``mu`` and the dead bands.

    Every switching decision is a logistic step (:func:`smooth_step`) whose width is
    ``scale`` times its own unit width: ``width_sky_m2_per_s2`` for eq. (4)'s
    ``v_s (v_s - v_u)``, ``width_m_per_s`` for the sign of ``v_s - v_u`` in eq. (5)-(8),
    ``width_m`` for the corner displacements and the arc-length test, ``width_rad`` for
    the trigger thresholds. ``scale`` is what an annealing schedule lowers; as it goes
    to 0 the controller tends to :class:`MixedController` with the same fields
    (:meth:`exact`). Reported numbers always come from the exact law.
    """

    geometry: _Geometry
    rho: Any = SECTION34_MIXED_RULE["rho"]
    mu: Any = SECTION34_MIXED_RULE["mu"]
    theta_threshold: Any = 0.0
    phi_threshold: Any = 0.0
    i_min: Any = 0.0
    i_max: Any = CURRENT_LIMITS_A[1]
    scale: Any = 1.0
    width_sky_m2_per_s2: Any = 1e-4
    width_m_per_s: Any = 1e-2
    width_m: Any = 1e-4
    width_rad: Any = 1e-4
    eq7: str = eqx.field(static=True, default="principle")

    def __check_init__(self) -> None:
        o = "SmoothMixedController"
        _check_mixed(o, self)
        for name in ("scale", "width_sky_m2_per_s2", "width_m_per_s", "width_m", "width_rad"):
            check_positive(o, name, getattr(self, name))

    @classmethod
    def from_exact(cls, ctrl: MixedController, **widths) -> SmoothMixedController:
        """The surrogate of an exact :class:`MixedController` (same geometry, gains and
        dead bands); ``widths`` sets ``scale`` and the unit widths."""
        return cls(
            ctrl.geometry,
            rho=ctrl.rho,
            mu=ctrl.mu,
            theta_threshold=ctrl.theta_threshold,
            phi_threshold=ctrl.phi_threshold,
            i_min=ctrl.i_min,
            i_max=ctrl.i_max,
            eq7=ctrl.eq7,
            **widths,
        )

    def exact(self) -> MixedController:
        """The exact law with this controller's gains and dead bands (width 0)."""
        return MixedController(
            self.geometry,
            rho=self.rho,
            mu=self.mu,
            theta_threshold=self.theta_threshold,
            phi_threshold=self.phi_threshold,
            i_min=self.i_min,
            i_max=self.i_max,
            eq7=self.eq7,
        )

    def step(self, state, obs, ctx):
        a, b = self.geometry.levers()
        v_rel = obs.v_s - obs.v_u
        s = self.scale
        vertical = smooth_step(obs.v_s * v_rel, s * self.width_sky_m2_per_s2)
        att = smooth_attitude_demand(
            obs.theta, obs.phi, v_rel, a, b, s * self.width_m, s * self.width_m_per_s, eq7=self.eq7
        )
        active = smooth_attitude_active(
            obs.theta, obs.phi, self.theta_threshold, self.phi_threshold, s * self.width_rad
        )
        u = smooth_mixed_current(vertical, att, active, self.i_min, self.i_max, self.rho, self.mu)
        return state, u
