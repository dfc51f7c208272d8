"""Quarter car of eq. (9)-(10) against scipy eigenvalues and the analytic 2-DOF modes."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from tests.conftest import assert_allclose
from workbench import ParameterError
from workbench.damper import TABLE1_CORRECTED
from workbench.quarter_car import (
    SECTION41_PRINTED,
    SECTION41_SWAPPED,
    QuarterCar,
    QuarterCarParams,
    linear_state_space,
)

PLANT = QuarterCar()
RHS_JAC = jax.jit(jax.jacfwd(PLANT.rhs, argnums=(0, 2)))  # d/dx and d/d(road)
I0 = 1.5  # constant coil current [A]
MECH = [1, 0, 3, 2]  # rhs state order -> eq. (10) order X = [z_u, z_s, z_u', z_s']


def _linear_damper_params(base: QuarterCarParams) -> QuarterCarParams:
    # alpha = 0 removes the Bouc-Wen force: what is left is linear about equilibrium.
    return base.replace(damper=TABLE1_CORRECTED.replace(alpha=0.0))


def _jacobian(params: QuarterCarParams) -> np.ndarray:
    x0 = jnp.zeros(6).at[5].set(I0)  # static equilibrium with the coil at I0
    return np.asarray(RHS_JAC(x0, jnp.asarray(I0), jnp.asarray(0.0), params)[0])


def _sorted(ev: np.ndarray) -> np.ndarray:
    return ev[np.lexsort((ev.imag, np.round(ev.real, 9)))]


@pytest.mark.parametrize("base", [SECTION41_PRINTED, SECTION41_SWAPPED], ids=["printed", "swapped"])
def test_eq10_matches_jacobian_of_nonlinear_rhs(base):
    """A of eq. (10) with c = c1 I0 + c0 folded in through c_lin (and the damper's own
    stiffness k = k1 I0 + k0 added to k_s) equals jacfwd of the nonlinear rhs; so do the
    eigenvalues, by scipy.linalg.eigvals."""
    params = _linear_damper_params(base)
    jac = _jacobian(params)
    c_lin = 329.5 * I0 + 2019.6
    k_damper = 962.1 * I0 + 1876.1
    a_lin, _, c_mat, d_mat = linear_state_space(params.replace(k_s=base.k_s + k_damper), c_lin)
    a_lin = np.asarray(a_lin)
    block = jac[np.ix_(MECH, MECH)]
    assert_allclose(block, a_lin, rtol=1e-12, atol=1e-9)
    # The mechanical rows do not see z_bw (alpha = 0) or i_coil (dF/dI = c1 v + k1 x = 0 here).
    assert_allclose(jac[np.ix_(MECH, [4, 5])], 0.0, atol=1e-12)
    ev_nl = _sorted(scipy.linalg.eigvals(block))
    ev_lin = _sorted(scipy.linalg.eigvals(a_lin))
    assert_allclose(ev_nl, ev_lin, rtol=1e-10)
    # Full 6-state Jacobian: the four modes, a neutral Bouc-Wen state and the coil pole.
    ev_full = scipy.linalg.eigvals(jac)
    extra = [e for e in ev_full if min(abs(e - ev_lin)) > 1e-6 * max(abs(ev_lin))]
    assert_allclose(np.sort(np.real(extra)), [-1.0 / 0.01, 0.0], atol=1e-9)
    assert_allclose(c_mat, np.eye(4), rtol=0)
    assert_allclose(d_mat, np.zeros((4, 2)), rtol=0)
    assert np.all(ev_lin.real < 0.0)  # damped, stable


@pytest.mark.parametrize("base", [SECTION41_PRINTED, SECTION41_SWAPPED], ids=["printed", "swapped"])
def test_eq10_input_matrix_matches_rhs(base):
    """B of eq. (10): d(rhs)/d(z_r) and d(rhs)/dF, the latter through F = alpha z (alpha = 1)."""
    params = base.replace(damper=TABLE1_CORRECTED.replace(alpha=1.0))
    x0 = jnp.zeros(6).at[5].set(I0)
    d_x, d_road = RHS_JAC(x0, jnp.asarray(I0), jnp.asarray(0.0), params)
    d_force = d_x[:, 4]
    _, b_lin, _, _ = linear_state_space(params)
    assert_allclose(np.asarray(d_road)[MECH], np.asarray(b_lin)[:, 0], rtol=1e-13)
    assert_allclose(np.asarray(d_force)[MECH], np.asarray(b_lin)[:, 1], rtol=1e-13)


@pytest.mark.parametrize("base", [SECTION41_PRINTED, SECTION41_SWAPPED], ids=["printed", "swapped"])
def test_undamped_frequencies_are_the_2dof_closed_form(base):
    """c = 0: m_s m_u w^4 - (m_s (k + k_t) + m_u k) w^2 + k k_t = 0, k = lambda k_s / cos(beta)."""
    a_lin, *_ = linear_state_space(base, 0.0)
    ev = scipy.linalg.eigvals(np.asarray(a_lin))
    assert_allclose(ev.real, 0.0, atol=1e-9)
    k = float(base.lam) * base.k_s / math.cos(float(base.beta))
    ms, mu, kt = base.m_s, base.m_u, base.k_t
    b = ms * (k + kt) + mu * k
    disc = math.sqrt(b * b - 4 * ms * mu * k * kt)
    w2 = np.array([(b - disc) / (2 * ms * mu), (b + disc) / (2 * ms * mu)])
    assert_allclose(np.sort(np.abs(ev.imag))[::2], np.sqrt(w2), rtol=1e-12)


def test_static_equilibrium_is_at_rest():
    """x = 0 with the coil at the command and a flat road is an equilibrium of eq. (9)."""
    params = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
    x0 = PLANT.initial_state(params)
    xdot = jax.jit(PLANT.rhs)(x0, PLANT.initial_command(params), jnp.asarray(0.0), params)
    assert_allclose(xdot, np.zeros(6), atol=0)


def test_signals_are_consistent_with_the_state():
    params = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
    x = jnp.array([0.01, -0.004, 0.2, -0.5, 0.9, 1.2])
    r = jnp.asarray(0.003)
    xdot = jax.jit(PLANT.rhs)(x, jnp.asarray(2.0), r, params)
    sig = jax.jit(PLANT.signals)(x, xdot, r, params)
    assert_allclose(sig["suspension_travel"], 0.014, rtol=1e-14)
    assert_allclose(sig["relative_velocity"], 0.7, rtol=1e-14)
    assert_allclose(sig["tyre_load"], params.k_t * (0.003 + 0.004), rtol=1e-14)
    # eq. (9): m_s z_s'' = lambda F_d and m_u z_u'' = -lambda F_d + k_t (z_r - z_u)
    f_d = (params.k_s * (-0.014) - sig["damper_force"]) / math.cos(float(params.beta))
    assert_allclose(sig["body_acc"] * params.m_s, float(params.lam) * f_d, rtol=1e-12)
    assert_allclose(
        sig["wheel_acc"] * params.m_u, -float(params.lam) * f_d + sig["tyre_load"], rtol=1e-12
    )


def test_params_validation_names_the_field():
    with pytest.raises(ParameterError, match=r"QuarterCarParams\.m_s"):
        QuarterCarParams(m_s=0.0)
    with pytest.raises(ParameterError, match=r"QuarterCarParams\.k_t"):
        SECTION41_SWAPPED.replace(k_t=-1.0)
