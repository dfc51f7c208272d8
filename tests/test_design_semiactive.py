"""The semi-active force model (design.semiactive): interval, inverse and passivity.

References: eq. (1)-(3) of the seed paper, F = (c1 I + c0) v + (k1 I + k0) x +
(alpha + alpha1 I) z, affine in the coil current I at a given state; section 2.2's
linear damper (workbench.section22_damper) is F = c(I) v with c(I) >= 0.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from design import coil_state_indices, current_for_force, force_interval
from tests.conftest import assert_allclose
from workbench.damper import TABLE1_CORRECTED
from workbench.full_vehicle import SECTION22_LINEAR, SUV_DEFAULT, FullVehicle
from workbench.quarter_car import CALIBRATED, QuarterCar

VELOCITIES = (-1.0, -0.3, -0.05, 0.02, 0.4, 1.2)  # relative (damper) velocity [m/s]
STROKES = (-0.03, 0.0, 0.05)  # deflection from the static position [m]
Z_BW = (-1.0, 0.0, 0.6)  # Bouc-Wen state


def _qc_state(v, x, z, i=1.0):
    # z_s - z_u = x, v_s - v_u = v (wheel at rest)
    return jnp.array([x, 0.0, v, 0.0, z, i])


def _qc_cases():
    damper = TABLE1_CORRECTED.replace(alpha1=150.0)  # a current-dependent yield term too
    params = CALIBRATED.replace(damper=damper)
    return [
        (QuarterCar(), params, _qc_state(v, x, z))
        for v, x, z in itertools.product(VELOCITIES, STROKES, Z_BW)
    ]


def _fv_state(v, z, i=1.0):
    plant = FullVehicle()
    x = jnp.zeros(plant.n_states)
    # body heave velocity v with the wheels at rest: every corner strokes at about v
    x = x.at[plant.state_index("v_g")].set(v)
    for c in ("LF", "RF", "LR", "RR"):
        x = x.at[plant.state_index(f"z_bw_{c}")].set(z)
        x = x.at[plant.state_index(f"i_coil_{c}")].set(i)
    return x


def _fv_cases():
    params = SUV_DEFAULT.replace(damper=TABLE1_CORRECTED)
    return [
        (FullVehicle(), params, _fv_state(v, z)) for v, z in itertools.product(VELOCITIES, Z_BW)
    ]


CASES = _qc_cases() + _fv_cases()


@pytest.mark.parametrize(("plant", "params", "x"), CASES[::5])
def test_interval_is_the_affine_law_of_eq_1_3(plant, params, x):
    fi = force_interval(plant, params, x)
    d = params.damper
    f_now = np.asarray(plant.damper_force(x, params))
    # eq. (1)-(3): F(I) = F(I_now) + (I - I_now) (c1 v + k1 x + alpha1 z)
    i_now = 1.0
    slope = (np.asarray(fi.at_i_max) - np.asarray(fi.at_i_min)) / (d.i_max - d.i_min)
    assert_allclose(
        np.asarray(fi.at_i_min), f_now + (d.i_min - i_now) * slope, rtol=1e-12, atol=1e-9
    )
    if isinstance(plant, QuarterCar):
        v, stroke, z = float(x[2]), float(x[0]), float(x[4])
        assert_allclose(slope, d.c1 * v + d.k1 * stroke + d.alpha1 * z, rtol=1e-12, atol=1e-9)
    assert np.all(np.asarray(fi.lo) <= np.asarray(fi.hi))


def test_round_trip_force_current_force_on_a_grid():
    worst = 0.0
    for plant, params, x in CASES:
        fi = force_interval(plant, params, x)
        for share in (0.0, 0.25, 0.5, 0.9, 1.0):
            want = fi.lo + share * (fi.hi - fi.lo)
            current = current_for_force(plant, params, x, want)
            i_min, i_max = params.damper.i_min, params.damper.i_max
            assert np.all((np.asarray(current) >= i_min) & (np.asarray(current) <= i_max))
            idx = jnp.asarray(coil_state_indices(plant))
            got = plant.damper_force(x.at[idx].set(jnp.broadcast_to(current, idx.shape)), params)
            scale = 1.0 + np.abs(np.asarray(fi.hi))
            worst = max(worst, float(np.max(np.abs(np.asarray(got) - np.asarray(want)) / scale)))
    assert worst < 1e-12


def test_forces_outside_the_interval_are_clipped_to_the_nearest_limit():
    plant, params, x = QuarterCar(), CALIBRATED, _qc_state(0.4, 0.01, 0.3)
    fi = force_interval(plant, params, x)
    above = current_for_force(plant, params, x, fi.hi + 500.0)
    below = current_for_force(plant, params, x, fi.lo - 500.0)
    # at v > 0 the force grows with the current (c1 > 0): above -> I_max, below -> I_min
    assert float(above) == params.damper.i_max and float(below) == params.damper.i_min
    # no relative motion, no stroke, no hysteretic state: the current has no effect
    flat = current_for_force(plant, params, _qc_state(0.0, 0.0, 0.0), 100.0)
    assert float(flat) == params.damper.i_min


def test_every_feasible_force_of_the_section22_damper_is_passive():
    # F = c(I) v with c(I) >= 0 on [I_min, I_max]: F v >= 0 for every current.
    plant, params = FullVehicle(), SUV_DEFAULT.replace(damper=SECTION22_LINEAR)
    for v in VELOCITIES:
        x = _fv_state(v, 0.0)
        fi = force_interval(plant, params, x)
        for share in np.linspace(0.0, 1.0, 11):
            f = fi.lo + share * (fi.hi - fi.lo)
            # the corner stroke velocity has the sign of the heave velocity here
            assert np.all(np.asarray(f) * v >= 0.0), (v, share)
    qc = CALIBRATED.replace(damper=SECTION22_LINEAR)
    for v in VELOCITIES:
        fi = force_interval(QuarterCar(), qc, _qc_state(v, 0.0, 0.0))
        assert float(fi.lo) * v >= 0.0 and float(fi.hi) * v >= 0.0


def test_force_model_traces_and_vmaps():
    plant, params = QuarterCar(), CALIBRATED
    xs = jnp.stack([_qc_state(v, 0.0, 0.1) for v in VELOCITIES])
    want = jnp.linspace(-800.0, 800.0, len(VELOCITIES))
    f = jax.jit(jax.vmap(lambda x, w: current_for_force(plant, params, x, w)))
    got = f(xs, want)
    ref = jnp.stack([current_for_force(plant, params, x, w) for x, w in zip(xs, want, strict=True)])
    assert_allclose(got, ref, rtol=0, atol=0)
    assert got.shape == (len(VELOCITIES),)
