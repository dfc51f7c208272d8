"""Bouc-Wen MR damper, eq. (1)-(3) of the seed, Table 1."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.optimize

from tests.conftest import assert_allclose
from workbench import ParameterError
from workbench.damper import (
    TABLE1_CORRECTED,
    TABLE1_PRINTED,
    bouc_wen_force,
    bouc_wen_zdot,
    coil_current_rate,
    dissipation_check,
    energy_per_cycle,
    equivalent_damping,
    hysteretic_envelope,
    sinusoid_loop,
)
from workbench.full_vehicle import SECTION22_LINEAR, section22_damper


def test_force_is_eq_1_to_3():
    """F = (c1 I + c0) v + (k1 I + k0) x + alpha z with Table 1's printed coefficients."""
    p = TABLE1_PRINTED
    x, v, z, i = 0.012, -0.3, 0.4, 1.7
    expected = (329.5 * i + 2019.6) * v + (962.1 * i + 1876.1) * x + 1327.9 * z
    assert_allclose(bouc_wen_force(p, x, v, z, i), expected, rtol=1e-14)


@pytest.mark.parametrize("n", [1.0, 1.5, 2.0, 3.0])
@pytest.mark.parametrize(
    ("v", "z"), [(0.2, 0.7), (-0.2, 0.7), (0.2, -0.7), (-0.3, -1.2), (0.1, 0.0)]
)
def test_zdot_is_eq_1(n, v, z):
    """dz/dt = -gamma |v| z |z|^(n-1) - zeta v |z|^n + A v, every sign combination."""
    p = TABLE1_CORRECTED.replace(n=n)
    g, s, a = 950.9, -175.7, 1187.3
    expected = -g * abs(v) * z * abs(z) ** (n - 1) - s * v * abs(z) ** n + a * v
    assert_allclose(bouc_wen_zdot(p, v, z), expected, rtol=1e-13, atol=1e-12)


def test_zdot_derivative_in_n_at_default_exponent():
    """The n = 1 fast path must keep d(zdot)/dn = -|z|^n ln|z| (gamma |v| sign z + zeta v)."""
    v, z = 0.25, 0.8

    def f(n):
        return bouc_wen_zdot(TABLE1_CORRECTED.replace(n=n), v, z)

    g, s = 950.9, -175.7
    analytic = -(abs(z) * math.log(abs(z))) * (g * abs(v) * math.copysign(1.0, z) + s * v)
    assert_allclose(jax.grad(f)(1.0), analytic, rtol=1e-12)
    h = 1e-6
    assert_allclose(jax.grad(f)(1.0), (f(1.0 + h) - f(1.0 - h)) / (2 * h), rtol=1e-8)


def _stroke_z(params, x_end, n_out=7):
    """z along a monotonic stroke at constant velocity, by scipy (independent of our RK4)."""
    v = 1.0 if x_end > 0 else -1.0
    zdot = jax.jit(bouc_wen_zdot)

    def dz_dx(x, z):
        return [float(zdot(params, v, z[0])) / v]

    xs = np.linspace(0.0, x_end, n_out)
    sol = scipy.integrate.solve_ivp(
        dz_dx, (0.0, x_end), [0.0], method="DOP853", t_eval=xs, rtol=1e-12, atol=1e-14
    )
    assert sol.success
    return np.abs(xs), sol.y[0]


@pytest.mark.parametrize("n", [1.0, 2.0])
@pytest.mark.parametrize("direction", [1.0, -1.0])
def test_long_stroke_saturates_at_envelope(n, direction):
    """For v z > 0, dz/dx = A - (gamma + zeta) |z|^n, so z -> (A/(gamma + zeta))^(1/n)."""
    p = TABLE1_CORRECTED.replace(n=n)
    z_max = hysteretic_envelope(p)
    assert_allclose(z_max, (1187.3 / (950.9 - 175.7)) ** (1.0 / n), rtol=1e-14)
    _, z = _stroke_z(p, direction * 0.05)  # 50 mm >> 1/(gamma + zeta) = 1.3 mm
    assert_allclose(direction * z[-1], z_max, rtol=1e-9)


def test_monotonic_stroke_closed_form_n1():
    """n = 1 from z = 0: z(x) = z_max (1 - exp(-(gamma + zeta) x))."""
    p = TABLE1_CORRECTED
    s = 950.9 - 175.7
    x, z = _stroke_z(p, 0.006)
    assert_allclose(z, hysteretic_envelope(p) * (1.0 - np.exp(-s * x)), rtol=1e-9, atol=1e-12)


def test_monotonic_stroke_closed_form_n2():
    """n = 2 from z = 0: dz/dx = A - s z^2 gives z = sqrt(A/s) tanh(sqrt(A s) x)."""
    p = TABLE1_CORRECTED.replace(n=2.0)
    a, s = 1187.3, 950.9 - 175.7
    x, z = _stroke_z(p, 0.004)
    assert_allclose(z, math.sqrt(a / s) * np.tanh(math.sqrt(a * s) * x), rtol=1e-9, atol=1e-12)


def test_loop_peak_reaches_envelope():
    """A 30 mm stroke (section 2.2 protocol) saturates z within the RK4 loop as well."""
    loop = sinusoid_loop(
        TABLE1_CORRECTED.replace(alpha=1.0, c0=0.0, c1=0.0, k0=0.0, k1=0.0), 0.03, 4.0, 0.0
    )
    z_peak = float(jnp.max(jnp.abs(loop.force)))  # force = alpha z with alpha = 1
    assert_allclose(z_peak, hysteretic_envelope(TABLE1_CORRECTED), rtol=1e-6)


def test_dissipation_check_rejects_table1_as_printed():
    """Table 1 printed (alpha > 0, A < 0): the hysteretic force opposes the velocity and the
    loop injects energy (docs/seed-notes.md); the corrected sign dissipates everywhere."""
    printed = dissipation_check(TABLE1_PRINTED)
    corrected = dissipation_check(TABLE1_CORRECTED)
    assert not printed.ok
    assert printed.min_energy < -100.0  # J per cycle at 30 mm, 0.5 Hz, 0 A
    assert corrected.ok
    assert corrected.min_energy > 0.0
    assert np.all(corrected.energies > 0.0)


@pytest.mark.parametrize(
    ("amplitude", "frequency", "current"), [(0.03, 4.0, 0.0), (0.01, 5.5, 2.0)]
)
def test_viscous_energy_per_cycle(amplitude, frequency, current):
    """Pure viscous + spring damper: closed integral F dx = pi c omega X^2 (the spring adds 0)."""
    p = TABLE1_CORRECTED.replace(alpha=0.0)
    c = 329.5 * current + 2019.6
    e = energy_per_cycle(sinusoid_loop(p, amplitude, frequency, current))
    assert_allclose(e, math.pi * c * 2.0 * math.pi * frequency * amplitude**2, rtol=1e-10)


def test_current_dependent_yield_force():
    """F = c v + k x + (alpha + alpha1 I) z (Spencer et al. 1997's alpha_a + alpha_b u)."""
    p = TABLE1_CORRECTED.replace(alpha1=250.0)
    x, v, z, i = 0.012, -0.3, 0.4, 1.7
    expected = (329.5 * i + 2019.6) * v + (962.1 * i + 1876.1) * x + (1327.9 + 250.0 * i) * z
    assert_allclose(bouc_wen_force(p, x, v, z, i), expected, rtol=1e-14)


def _closed_form_unit_hysteresis_damping(a: float, amplitude: float, frequency: float) -> float:
    """Equivalent damping [N s/m] of the force ``1 * z``, Bouc-Wen n = 1, gamma = zeta = a/2.

    Over a half stroke s in [0, 2X] from the reversal value -z_r: dz/ds = a while z < 0,
    then dz/ds = a (1 - z); so the integral of z ds is 2X - 2 z_r / a - z_r^2 / (2 a),
    with z_r = 1 - exp(-a (2X - z_r / a)) (steady loop).
    """
    x2 = 2.0 * amplitude
    z_r = scipy.optimize.brentq(lambda z: 1.0 - math.exp(-a * (x2 - z / a)) - z, 0.1, 1.0)
    energy = 2.0 * (x2 - 2.0 * z_r / a - z_r**2 / (2.0 * a))
    return energy / (math.pi * 2.0 * math.pi * frequency * amplitude**2)


@pytest.mark.parametrize("share", [0.25, 1.0])
@pytest.mark.parametrize("gain", [200.0, 500.0, 2000.0])
def test_section22_yield_damper(share, gain):
    """Section 2.2's range with a share of it as a yield force: its yield slope against the
    closed-form loop, 1200 + 500 I N s/m on the section 2.2 test (30 mm, 4 Hz), and a
    hysteretic part that is rate independent (its equivalent damping scales as 1/f)."""
    d = section22_damper(share, gain)
    unit = _closed_form_unit_hysteresis_damping(gain, 0.03, 4.0)
    assert_allclose(d.alpha1, 500.0 * share / unit, rtol=1e-5)
    assert_allclose(d.c1, 500.0 * (1.0 - share), rtol=1e-14)
    for i in (0.0, 1.5, 3.0):
        assert_allclose(equivalent_damping(d, i), 1200.0 + 500.0 * i, rtol=1e-5)
        hyst_55 = equivalent_damping(d, i, frequency=5.5) - 1200.0 - float(d.c1) * i
        assert_allclose(hyst_55, 500.0 * share * i * 4.0 / 5.5, rtol=1e-4, atol=1e-6)
    assert dissipation_check(d).ok


def test_section22_viscous_default_and_bad_share():
    d = section22_damper(0.0)
    for name in ("c0", "c1", "k0", "k1", "alpha", "alpha1", "gamma", "zeta", "A"):
        assert float(getattr(d, name)) == float(getattr(SECTION22_LINEAR, name)), name
    assert (float(d.c0), float(d.c1), float(d.alpha1)) == (1200.0, 500.0, 0.0)
    with pytest.raises(ParameterError, match=r"yield_share"):
        section22_damper(1.5)
    with pytest.raises(ParameterError, match=r"yield_gain_per_m"):
        section22_damper(0.5, 0.0)


def test_coil_lag_clips_the_command():
    p = TABLE1_CORRECTED
    assert_allclose(coil_current_rate(p, 1.0, 5.0), (3.0 - 1.0) / 0.01, rtol=1e-14)
    assert_allclose(coil_current_rate(p, 1.0, -1.0), (0.0 - 1.0) / 0.01, rtol=1e-14)


def test_envelope_needs_dissipative_signs():
    with pytest.raises(ParameterError, match="A > 0"):
        hysteretic_envelope(TABLE1_PRINTED)


@pytest.mark.parametrize(
    ("field", "value", "pattern"),
    [
        ("n", 0.1, r"MRDamperParams\.n"),
        ("tau_coil", 0.0, r"MRDamperParams\.tau_coil"),
        ("i_max", 4.0, r"MRDamperParams\.i_max"),
        ("c0", -1.0, r"MRDamperParams\.c0"),
    ],
)
def test_parameter_validation(field, value, pattern):
    with pytest.raises(ParameterError, match=pattern):
        TABLE1_CORRECTED.replace(**{field: value})
    with pytest.raises(ParameterError, match="i_min"):
        TABLE1_CORRECTED.replace(i_min=2.0, i_max=1.0)
