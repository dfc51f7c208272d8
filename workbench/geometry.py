"""Double-wishbone geometry and the lever ratio lambda (Appendix B).

Coordinates are in the Y (lateral, outward) - Z (vertical) plane with the origin
O at the lower wishbone's body pivot (Table B1, figure B1). Angles in radians.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench.paper import TABLE_B1_M
from workbench.validate import check_positive, check_range

__all__ = [
    "TABLE_B1",
    "DoubleWishboneGeometry",
    "damper_dip_angle",
    "lambda_closed_form",
    "lambda_numeric",
    "lower_arm_angle",
    "upper_arm_angle",
]


class DoubleWishboneGeometry(eqx.Module):
    """Double-wishbone linkage; defaults are Table B1 of the seed (metres).

    ``M, N``: upper arm body and knuckle joints; ``A``: damper lower mount on the
    lower arm ``O-A-P``; ``B``: damper top mount; ``C``: wheel centre. The force
    arms ``d_*`` are the printed values of Table B1 (see ``force_arms_from_coordinates``
    in docs/seed-notes.md for why they are kept as given).
    """

    l_mn: float = TABLE_B1_M["l_mn"]
    l_oa: float = TABLE_B1_M["l_oa"]
    l_ap: float = TABLE_B1_M["l_ap"]
    a_y: float = TABLE_B1_M["a_y"]
    a_z: float = TABLE_B1_M["a_z"]
    b_y: float = TABLE_B1_M["b_y"]
    b_z: float = TABLE_B1_M["b_z"]
    c_y: float = TABLE_B1_M["c_y"]
    c_z: float = TABLE_B1_M["c_z"]
    m_y: float = TABLE_B1_M["m_y"]
    m_z: float = TABLE_B1_M["m_z"]
    n_y: float = TABLE_B1_M["n_y"]
    n_z: float = TABLE_B1_M["n_z"]
    p_y: float = TABLE_B1_M["p_y"]
    p_z: float = TABLE_B1_M["p_z"]
    d_cu: float = TABLE_B1_M["d_cu"]
    d_cly: float = TABLE_B1_M["d_cly"]
    d_clz: float = TABLE_B1_M["d_clz"]
    d_olz: float = TABLE_B1_M["d_olz"]
    d_oly: float = TABLE_B1_M["d_oly"]
    d_beta: float = TABLE_B1_M["d_beta"]

    def __check_init__(self) -> None:
        o = "DoubleWishboneGeometry"
        for name in ("l_mn", "l_oa", "l_ap", "d_cu", "d_olz", "d_beta"):
            check_positive(o, name, getattr(self, name))
        for name in ("d_cly", "d_clz", "d_oly"):
            check_range(o, name, getattr(self, name), 0.0)


TABLE_B1 = DoubleWishboneGeometry()


def damper_dip_angle(g: DoubleWishboneGeometry) -> jax.Array:
    """beta, eq. (B-1): ``arctan((A_y - B_y) / (B_z - A_z))``."""
    return jnp.arctan2(g.a_y - g.b_y, g.b_z - g.a_z)


def upper_arm_angle(g: DoubleWishboneGeometry) -> jax.Array:
    """theta1, eq. (B-2), with ``l_MN`` taken as the joint distance |MN|.

    The printed ``l_MN = 0.101 m`` equals ``N_y - M_y`` to the digit, so eq. (B-2)
    with the printed length gives ``arccos(1) = 0``; the 5.09 deg quoted in the
    paper is recovered with the exact distance, i.e. ``atan2(N_z - M_z, N_y - M_y)``.
    """
    return jnp.arctan2(g.n_z - g.m_z, g.n_y - g.m_y)


def lower_arm_angle(g: DoubleWishboneGeometry) -> jax.Array:
    """theta2, eq. (B-3), measured on the arm segment O-A.

    The 6.10 deg of the paper is the inclination of O-A (``atan(A_z / A_y)``); the
    segment O-P is inclined by only 3.09 deg, so eq. (B-3) as printed (with P) does
    not reproduce it.
    """
    return jnp.arctan2(g.a_z, g.a_y)


def lambda_closed_form(g: DoubleWishboneGeometry) -> jax.Array:
    """Lever ratio lambda of eq. (9)/(B-9), eliminated from (B-4)-(B-8) by hand.

    With ``D = d_CU - d_CLz sin(theta1) + d_CLy cos(theta1)`` (denominator of B-6),
    the moment balance of the lower arm (third line of B-7) gives
    ``lambda = d_beta D / ((d_CU + d_CLy cos(theta1)) d_OLz - d_CLz cos(theta1) d_OLy)``.
    """
    t1 = upper_arm_angle(g)
    den = g.d_cu - g.d_clz * jnp.sin(t1) + g.d_cly * jnp.cos(t1)
    moment = (g.d_cu + g.d_cly * jnp.cos(t1)) * g.d_olz - g.d_clz * jnp.cos(t1) * g.d_oly
    return g.d_beta * den / moment


def lambda_numeric(g: DoubleWishboneGeometry) -> float:
    """lambda from a numeric solve of the seven equilibrium equations (B-4), (B-7), (B-8).

    Unknowns ``[F_U, F_Ly, F_Lz, F_Oz, F_Oy, G, S]`` for a unit suspension force
    ``F_d = 1`` where ``G = k_t (z_r - z_u) - m_u z_u''`` and ``S = m_s z_s''``;
    returns ``S`` (and checks ``G = S``, which eq. (B-9) also states).
    """
    t1 = float(upper_arm_angle(g))
    beta = float(damper_dip_angle(g))
    s1, c1 = np.sin(t1), np.cos(t1)
    fd = 1.0
    # rows: B-4 (z, y, moment about C), B-7 (z, y, moment about O), B-8
    m = np.array(
        [
            [s1, 0.0, -1.0, 0.0, 0.0, 1.0, 0.0],
            [c1, -1.0, 0.0, 0.0, 0.0, 0.0, 0.0],
            [g.d_cu, g.d_cly, -g.d_clz, 0.0, 0.0, 0.0, 0.0],
            [0.0, 0.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            [0.0, 1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [0.0, g.d_oly, -g.d_olz, 0.0, 0.0, 0.0, 0.0],
            [s1, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0],
        ]
    )
    rhs = np.array(
        [0.0, 0.0, 0.0, fd * np.cos(beta), -fd * np.sin(beta), -fd * g.d_beta, fd * np.cos(beta)]
    )
    sol = np.linalg.solve(m, rhs)
    g_force, s_force = sol[5], sol[6]
    if not np.isclose(g_force, s_force, rtol=1e-12, atol=1e-14):
        raise AssertionError(f"equilibrium gives G = {g_force} != S = {s_force}")
    return float(s_force / fd)
