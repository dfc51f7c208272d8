"""Double-wishbone geometry and lever ratio (seed Appendix B, Table B1)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.optimize

from tests.conftest import assert_allclose
from workbench import ParameterError
from workbench.geometry import (
    TABLE_B1,
    DoubleWishboneGeometry,
    damper_dip_angle,
    lambda_closed_form,
    lambda_numeric,
    lower_arm_angle,
    upper_arm_angle,
)

DEG_TOL = 0.02  # the paper prints the angles to 0.01 deg


def test_angles_match_appendix_b_text():
    """Appendix B: 'the MRF damper dip angle is calculated as 6.22 deg; ... theta1 and theta2
    ... 5.09 deg and 6.10 deg' (from Table B1 by eq. B-1 to B-3)."""
    assert abs(math.degrees(float(damper_dip_angle(TABLE_B1))) - 6.22) <= DEG_TOL
    assert abs(math.degrees(float(upper_arm_angle(TABLE_B1))) - 5.09) <= DEG_TOL
    assert abs(math.degrees(float(lower_arm_angle(TABLE_B1))) - 6.10) <= DEG_TOL


def test_printed_equations_b2_b3_do_not_give_the_quoted_angles():
    """Documents the trap (docs/seed-notes.md): eq. (B-2) with the printed l_MN = N_y - M_y
    gives arccos(1) = 0, and eq. (B-3) on the segment O-P gives 3.09 deg, not 6.10 deg."""
    g = TABLE_B1
    assert math.degrees(math.acos(min(1.0, (g.n_y - g.m_y) / g.l_mn))) == 0.0
    theta2_op = math.degrees(math.atan2(g.p_z, g.p_y))
    assert abs(theta2_op - 3.09) <= DEG_TOL
    # The printed force arm d_OLy = l_OP |sin theta2| (text under Table B1) fits 3.09 deg:
    l_op = math.hypot(g.p_y, g.p_z)
    assert abs(l_op * math.sin(math.radians(theta2_op)) - g.d_oly) < 5e-4


def test_lambda_closed_form_equals_numeric_solve():
    """lambda eliminated by hand (B-6 into B-7) equals a linear solve of B-4, B-7, B-8."""
    lam_cf = float(lambda_closed_form(TABLE_B1))
    lam_num = lambda_numeric(TABLE_B1)
    assert_allclose(lam_cf, lam_num, rtol=1e-10)
    # DESIGN.md: 'our derivation gives lambda ~ 0.554'
    assert round(lam_cf, 3) == 0.554


def _equilibrium_residuals(u, g, theta1, beta, f_d):
    """The seven equilibrium equations transcribed term by term from the seed.

    u = (F_U, F_Ly, F_Lz, F_Oz, F_Oy, Fz_minus_mu_zu_dd, ms_zs_dd).
    """
    f_u, f_ly, f_lz, f_oz, f_oy, g_force, s_force = u
    s1, c1 = math.sin(theta1), math.cos(theta1)
    return [
        # (B-4) unsprung mass: F_z + F_U sin(theta1) - F_Lz = m_u z_u''
        g_force + f_u * s1 - f_lz,
        # F_U cos(theta1) - F_Ly = 0
        f_u * c1 - f_ly,
        # F_U d_CU + F_Ly d_CLy - F_Lz d_CLz = 0
        f_u * g.d_cu + f_ly * g.d_cly - f_lz * g.d_clz,
        # (B-7) lower wishbone: F_Oz = F_d cos(beta) - F_Lz
        f_oz - (f_d * math.cos(beta) - f_lz),
        # F_Oy = -F_Ly - F_d sin(beta)
        f_oy - (-f_ly - f_d * math.sin(beta)),
        # F_d d_beta + F_Ly d_OLy - F_Lz d_OLz = 0
        f_d * g.d_beta + f_ly * g.d_oly - f_lz * g.d_olz,
        # (B-8) sprung mass: -F_Oz + F_d cos(beta) - F_U sin(theta1) = m_s z_s''
        -f_oz + f_d * math.cos(beta) - f_u * math.sin(theta1) - s_force,
    ]


@pytest.mark.parametrize("f_d", [1.0, -2500.0])
def test_lambda_from_independent_root_find(f_d):
    """Eq. (B-9): m_s z_s'' = lambda F_d and F_z - m_u z_u'' = lambda F_d, found by a
    root finder on the equations written out independently of ``lambda_numeric``."""
    g = TABLE_B1
    theta1 = float(upper_arm_angle(g))
    beta = float(damper_dip_angle(g))
    sol = scipy.optimize.root(
        _equilibrium_residuals, np.ones(7), args=(g, theta1, beta, f_d), method="lm"
    )
    residual = np.abs(_equilibrium_residuals(sol.x, g, theta1, beta, f_d))
    assert residual.max() < 1e-12 * abs(f_d)
    g_force, s_force = sol.x[5], sol.x[6]
    lam = float(lambda_closed_form(g))
    assert_allclose(s_force / f_d, lam, rtol=1e-10)
    assert_allclose(g_force / f_d, lam, rtol=1e-10)


def test_lambda_is_insensitive_to_the_inconsistent_force_arms():
    """Table B1's d_CU (0.135 m) disagrees with eq. (B-5) evaluated on the printed coordinates
    (0.195 m) and d_OLy fits theta2 = 3.09 deg; lambda moves by < 1 % either way."""
    g = TABLE_B1
    t1 = float(upper_arm_angle(g))
    tt = math.tan(t1)
    d_cu_b5 = abs(-g.c_y * tt + g.m_y * tt + g.c_z - g.m_z) / math.sqrt(1 + tt**2)
    assert abs(d_cu_b5 - 0.195) < 1e-3
    d_oly_610 = math.hypot(g.p_y, g.p_z) * math.sin(float(lower_arm_angle(g)))
    base = float(lambda_closed_form(g))
    alt = float(lambda_closed_form(DoubleWishboneGeometry(d_cu=d_cu_b5, d_oly=d_oly_610)))
    assert abs(alt / base - 1.0) < 0.01
    assert alt != base


def test_geometry_validation_names_the_field():
    with pytest.raises(ParameterError, match=r"DoubleWishboneGeometry\.d_beta"):
        DoubleWishboneGeometry(d_beta=-0.1)
    with pytest.raises(ParameterError, match=r"DoubleWishboneGeometry\.d_cly"):
        DoubleWishboneGeometry(d_cly=float("nan"))
