"""MR damper: Bouc-Wen model with current-dependent coefficients, eq. (1)-(3).

``F = c(I) v + k(I) x + alpha z`` with ``c = c1 I + c0`` (eq. 2), ``k = k1 I + k0``
(eq. 3) and the hysteretic state

``dz/dt = -gamma |v| z |z|^(n-1) - zeta v |z|^n + A v``  (eq. 1).

``x`` is the damper extension (m), ``v`` its rate (m/s), ``I`` the coil current (A).
The coil is a first-order lag ``dI/dt = (I_cmd - I) / tau_coil``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench.paper import CURRENT_LIMITS_A, SECTION22_RIG, TABLE1
from workbench.validate import ParameterError, check_nonnegative, check_positive, check_range

_I_MIN, _I_MAX = CURRENT_LIMITS_A

__all__ = [
    "TABLE1_CORRECTED",
    "TABLE1_PRINTED",
    "DissipationReport",
    "LoopData",
    "MRDamperParams",
    "bouc_wen_force",
    "bouc_wen_zdot",
    "coil_current_rate",
    "dissipation_check",
    "energy_per_cycle",
    "equivalent_damping",
    "hysteretic_envelope",
    "sinusoid_loop",
]


class MRDamperParams(eqx.Module):
    """Bouc-Wen MR damper parameters (SI units).

    Attributes
    ----------
    c0, c1 : float
        Viscous coefficient ``c = c1 I + c0`` [N s/m, N s/(m A)], eq. (2).
    k0, k1 : float
        Stiffness ``k = k1 I + k0`` [N/m, N/(m A)], eq. (3).
    alpha : float
        Hysteretic force scale [N] at zero current.
    alpha1 : float
        Current slope of the hysteretic force scale [N/A]: the force is
        ``(alpha + alpha1 I) z``. The paper's eq. (1)-(3) keep ``alpha`` constant
        (``alpha1 = 0``, the default); a field-dependent yield force is the form of
        Spencer et al. (1997), ``alpha_a + alpha_b u``.
    gamma, zeta : float
        Loop shape [1/m^n] (paper's gamma and zeta, eq. 1).
    A : float
        Hysteretic gain [1/m].
    n : float
        Bouc-Wen exponent (not given by the paper; default 1).
    i_min, i_max : float
        Current limits [A] (paper: 0 and 3 A).
    tau_coil : float
        Coil current lag time constant [s].
    """

    c0: float | jax.Array = TABLE1["c0"]
    c1: float | jax.Array = TABLE1["c1"]
    k0: float | jax.Array = TABLE1["k0"]
    k1: float | jax.Array = TABLE1["k1"]
    alpha: float | jax.Array = TABLE1["alpha"]
    gamma: float | jax.Array = TABLE1["gamma"]
    zeta: float | jax.Array = TABLE1["zeta"]
    A: float | jax.Array = TABLE1["A"]
    n: float | jax.Array = 1.0
    i_min: float | jax.Array = _I_MIN
    i_max: float | jax.Array = _I_MAX
    tau_coil: float | jax.Array = 0.01
    alpha1: float | jax.Array = 0.0

    def __check_init__(self) -> None:
        o = "MRDamperParams"
        check_nonnegative(o, "c0", self.c0)
        check_range(o, "n", self.n, 0.5, 10.0)
        check_range(o, "i_min", self.i_min, _I_MIN, _I_MAX)
        check_range(o, "i_max", self.i_max, _I_MIN, _I_MAX)
        check_positive(o, "tau_coil", self.tau_coil)
        for name in ("c1", "k0", "k1", "alpha", "alpha1", "gamma", "zeta", "A"):
            check_range(o, name, getattr(self, name))
        try:
            lo, hi = float(self.i_min), float(self.i_max)
        except (TypeError, jax.errors.ConcretizationTypeError):
            return
        if lo > hi:
            raise ParameterError(
                f"MRDamperParams.i_min = {lo} exceeds i_max = {hi}; need 0 <= i_min <= i_max <= 3"
            )

    def replace(self, **changes: float) -> MRDamperParams:
        """A copy with some fields changed (validated)."""
        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        fields.update(changes)
        return MRDamperParams(**fields)


# Table 1 exactly as printed. With alpha > 0 and A < 0 the hysteretic force opposes
# the velocity and the loop injects energy at low speed (docs/seed-notes.md).
TABLE1_PRINTED = MRDamperParams(**TABLE1)

# Sign of A corrected so that alpha*z dissipates; the magnitude of the hysteretic
# force is calibrated against Table 3 by ``experiments/quarter_car_table3.toml``.
TABLE1_CORRECTED = MRDamperParams(A=-TABLE1["A"])


@jax.custom_jvp
def _pos_pow(a: jax.Array, n: jax.Array) -> jax.Array:
    """``a^n`` for ``a > 0``; the default exponent n = 1 branches past the power function.

    ``pow`` is about half the cost of a quarter-car RK4 stage, and a branch (not a
    ``where``, which would evaluate both sides) is what lets compiled loops skip it.
    """
    return jax.lax.cond(n == 1.0, lambda a, n: a, lambda a, n: a**n, a, n)


@_pos_pow.defjvp
def _pos_pow_jvp(primals, tangents):
    # d(a^n) = n a^(n-1) da + a^n ln(a) dn; the branch must not hide the dn term at n = 1.
    a, n = primals
    da, dn = tangents
    p = _pos_pow(a, n)
    return p, n * (p / a) * da + p * jnp.log(a) * dn


def _signed_pow(z: jax.Array, n: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Return ``(|z|^n, z |z|^(n-1))`` with finite gradients at ``z = 0``."""
    a = jnp.abs(z)
    nz = a > 0.0
    a_safe = jnp.where(nz, a, 1.0)
    p = jnp.where(nz, _pos_pow(a_safe, jnp.asarray(n, a_safe.dtype)), 0.0)
    return p, jnp.sign(z) * p


def bouc_wen_zdot(params: MRDamperParams, v: jax.Array, z: jax.Array) -> jax.Array:
    """Rate of the hysteretic state, eq. (1) [1/s]."""
    abs_zn, signed_zn = _signed_pow(z, params.n)
    return -params.gamma * jnp.abs(v) * signed_zn - params.zeta * v * abs_zn + params.A * v


def bouc_wen_force(
    params: MRDamperParams, x: jax.Array, v: jax.Array, z: jax.Array, current: jax.Array
) -> jax.Array:
    """Damper force [N], eq. (1)-(3), positive when it resists extension."""
    c = params.c1 * current + params.c0
    k = params.k1 * current + params.k0
    return c * v + k * x + (params.alpha + params.alpha1 * current) * z


def coil_current_rate(params: MRDamperParams, current: jax.Array, command: jax.Array) -> jax.Array:
    """First-order coil lag [A/s]; the command is clipped to the current limits."""
    cmd = jnp.clip(command, params.i_min, params.i_max)
    return (cmd - current) / params.tau_coil


def hysteretic_envelope(params: MRDamperParams) -> float:
    """Saturation amplitude of ``z`` for large monotonic strokes.

    For ``v > 0`` and ``z > 0``: ``dz/dx = A - (gamma + zeta) z^n`` so
    ``z_max = (A / (gamma + zeta))^(1/n)``. Requires ``A > 0`` and ``gamma + zeta > 0``.
    """
    a = float(params.A)
    s = float(params.gamma) + float(params.zeta)
    if a <= 0.0 or s <= 0.0:
        raise ParameterError(
            f"hysteretic envelope needs A > 0 and gamma + zeta > 0; got A = {a}, gamma + zeta = {s}"
        )
    return (a / s) ** (1.0 / float(params.n))


class LoopData(NamedTuple):
    """One steady-state cycle of a sinusoidal stroke."""

    t: jax.Array
    x: jax.Array
    v: jax.Array
    force: jax.Array


def sinusoid_loop(
    params: MRDamperParams,
    amplitude: float,
    frequency: float,
    current: float,
    *,
    n_cycles: int = 3,
    samples_per_cycle: int = 2000,
) -> LoopData:
    """Force under ``x = amplitude sin(2 pi f t)`` at a constant current.

    ``z`` is integrated by RK4 from rest; the last cycle is returned, which is
    the steady loop for the default three cycles (section 2.2 protocol:
    30 mm at 4.0 and 5.5 Hz, 0-3 A). Compiled once per ``(n_cycles,
    samples_per_cycle)``; amplitude, frequency, current and parameters are traced.
    """
    return _sinusoid_loop(params, amplitude, frequency, current, n_cycles, samples_per_cycle)


@functools.partial(jax.jit, static_argnums=(4, 5))
def _sinusoid_loop(params, amplitude, frequency, current, n_cycles, samples_per_cycle):
    w = 2.0 * jnp.pi * frequency
    h = 1.0 / (frequency * samples_per_cycle)

    def vel(t):
        return amplitude * w * jnp.cos(w * t)

    def step(z, k):
        t = k * h
        k1 = bouc_wen_zdot(params, vel(t), z)
        k2 = bouc_wen_zdot(params, vel(t + h / 2), z + h / 2 * k1)
        k3 = bouc_wen_zdot(params, vel(t + h / 2), z + h / 2 * k2)
        k4 = bouc_wen_zdot(params, vel(t + h), z + h * k3)
        z_next = z + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return z_next, z_next

    n_total = n_cycles * samples_per_cycle
    _, zs = jax.lax.scan(step, jnp.zeros(()), jnp.arange(n_total))
    zs = jnp.concatenate([jnp.zeros((1,)), zs])
    t = jnp.arange(n_total + 1) * h
    last = slice((n_cycles - 1) * samples_per_cycle, None)
    t, z = t[last], zs[last]
    x = amplitude * jnp.sin(w * t)
    v = vel(t)
    return LoopData(t - t[0], x, v, bouc_wen_force(params, x, v, z, current))


def energy_per_cycle(loop: LoopData) -> jax.Array:
    """Energy the damper absorbs over one cycle, ``closed integral F dx`` [J] (trapezoid)."""
    p = loop.force * loop.v
    return jnp.sum(0.5 * (p[1:] + p[:-1]) * jnp.diff(loop.t))


def equivalent_damping(
    params: MRDamperParams,
    current: float,
    amplitude: float = SECTION22_RIG["amplitude_m"],
    frequency: float = SECTION22_RIG["frequencies_hz"][0],
) -> float:
    """Viscous coefficient that absorbs the same energy per cycle [N s/m].

    ``c_eq = E / (pi omega X^2)`` for ``x = X sin(omega t)``; the defaults are the
    section 2.2 test (30 mm at 4.0 Hz), the condition a damper's quoted damping
    coefficient refers to.
    """
    w = 2.0 * np.pi * frequency
    e = float(energy_per_cycle(sinusoid_loop(params, amplitude, frequency, current)))
    return e / (np.pi * w * amplitude**2)


class DissipationReport(NamedTuple):
    """Energy per cycle on a grid of strokes; ``ok`` when every entry is positive."""

    ok: bool
    min_energy: float
    worst_case: tuple[float, float, float]
    energies: np.ndarray  # shape (len(amplitudes), len(frequencies), len(currents))


def dissipation_check(
    params: MRDamperParams,
    amplitudes: tuple[float, ...] = (0.5e-3, 2e-3, 1e-2, 3e-2),
    frequencies: tuple[float, ...] = (0.5, 1.5, 4.0, 5.5, 10.0),
    currents: tuple[float, ...] | None = None,
) -> DissipationReport:
    """Tell a passive (dissipative) damper parameter set from one that injects energy.

    A passive device absorbs energy on every closed stroke; the check evaluates
    ``closed integral F dx`` for sinusoids on a grid of amplitude (m), frequency (Hz)
    and current (A, default ``i_min`` and ``i_max``) and requires it to be > 0 on
    every one of them.
    """
    if currents is None:
        currents = (float(params.i_min), float(params.i_max))
    e = np.empty((len(amplitudes), len(frequencies), len(currents)))
    for i, a in enumerate(amplitudes):
        for j, f in enumerate(frequencies):
            for k, c in enumerate(currents):
                e[i, j, k] = float(energy_per_cycle(sinusoid_loop(params, a, f, c)))
    idx = np.unravel_index(np.argmin(e), e.shape)
    worst = (amplitudes[idx[0]], frequencies[idx[1]], currents[idx[2]])
    return DissipationReport(bool(np.all(e > 0.0)), float(e[idx]), worst, e)
