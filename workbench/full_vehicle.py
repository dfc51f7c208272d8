"""7-DOF full vehicle with four MR dampers (Appendix A), derived from first principles.

Generalised coordinates ``q = [z_g, theta, phi, z_u1, z_u2, z_u3, z_u4]``: body heave
at the centre of mass (m, up), pitch (rad, front up), roll (rad, left up) and the four
wheel displacements (m, up), all measured from static equilibrium. Corners follow the
paper's numbering: 1 left front, 2 right front, 3 left rear, 4 right rear. The body
point above corner ``i`` moves by

``z_si = z_g + a_i theta + b_i phi``, ``a = (l_f, l_f, -l_r, -l_r)``,
``b = (b_f/2, -b_f/2, b_r/2, -b_r/2)``,

which is the convention of figure 9 (``theta < 0, phi < 0`` compresses the left-front
suspension) and of the rows ``d``-``g`` of Appendix A. The small-angle kinematics make
the mass matrix diagonal, ``diag(m_s, I_yy, I_xx, m_u1..m_u4)``, and the stiffness
matrix ``K = sum_i k_si g_i g_i^T + sum_i k_ti e_ui e_ui^T`` with
``g_i = d(z_si - z_ui)/dq``. docs/full-vehicle.md has the derivation and the entry-by-entry
comparison with Appendix A.

State ``x`` (22 entries) = ``[q (7), dq/dt (7), z_bw (4), i_coil (4)]``: coordinates,
their rates, the Bouc-Wen state of each damper and each coil current (A). Input ``u``:
the four commanded currents (A), a scalar is broadcast. ``road``: the four road
displacements under the tyres (m).
"""

from __future__ import annotations

from typing import ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench.damper import (
    TABLE1_CORRECTED,
    MRDamperParams,
    bouc_wen_force,
    bouc_wen_zdot,
    coil_current_rate,
    equivalent_damping,
)
from workbench.paper import APPENDIX_A_FREQUENCIES_HZ, SECTION22_DAMPING
from workbench.plant import Plant
from workbench.validate import ParameterError, check_positive, check_range

__all__ = [
    "APPENDIX_A_FREQUENCIES_HZ",
    "CORNERS",
    "PASSIVE_DAMPER_1800",
    "SECTION22_LINEAR",
    "SUV_DEFAULT",
    "FullVehicle",
    "FullVehicleObs",
    "FullVehicleParams",
    "ModalResult",
    "appendix_a_printed",
    "damping_matrix",
    "energy",
    "mass_matrix",
    "modal_analysis",
    "modal_frequencies",
    "passive_damper",
    "section22_damper",
    "state_space",
    "static_equilibrium",
    "stiffness_matrix",
]

CORNERS = ("LF", "RF", "LR", "RR")
N_DOF = 7
N_STATES = 22
STATE_NAMES = (
    "z_g",
    "theta",
    "phi",
    *(f"z_u_{c}" for c in CORNERS),
    "v_g",
    "theta_rate",
    "phi_rate",
    *(f"v_u_{c}" for c in CORNERS),
    *(f"z_bw_{c}" for c in CORNERS),
    *(f"i_coil_{c}" for c in CORNERS),
)

# Section 2.2: the MR damper's viscous law c = c0 + c1 I between its two quoted points.
_C0_SECTION22 = SECTION22_DAMPING["mr_zero_field"]
_C1_SECTION22 = (SECTION22_DAMPING["mr_max"] - _C0_SECTION22) / SECTION22_DAMPING[
    "mr_max_current_a"
]


def passive_damper(c: float = SECTION22_DAMPING["passive"]) -> MRDamperParams:
    """A linear viscous damper ``F = c v`` as an MR parameter set (no hysteresis, no current).

    ``c = 1800 N s/m`` is the vehicle's original passive damper (section 2.2).
    """
    return MRDamperParams(
        c0=c, c1=0.0, k0=0.0, k1=0.0, alpha=0.0, gamma=0.0, zeta=0.0, A=0.0, i_min=0.0, i_max=0.0
    )


PASSIVE_DAMPER_1800 = passive_damper()


def section22_damper(yield_share: float = 0.0, yield_gain_per_m: float = 500.0) -> MRDamperParams:
    """The MR damper of section 2.2: 1200 N s/m at zero field, 2700 N s/m at 3 A.

    Section 2.2 quotes damping coefficients only. With ``yield_share = 0`` they are
    taken as a viscous law ``c = 1200 + 500 I`` (no hysteresis, the default of the
    full-vehicle studies). With ``yield_share = s`` in ``(0, 1]`` the share ``s`` of the
    field-dependent part is a yield force ``alpha1 I z`` instead (Bouc-Wen with
    ``gamma = zeta = A / 2``, so ``|z| <= 1`` and the force reaches 63 % of its yield
    value after ``1 / A`` of stroke), sized so that the damper absorbs the energy of
    ``1200 + 500 I`` N s/m per cycle on the section 2.2 test (30 mm at 4.0 Hz) at
    every current; ``c1 = 500 (1 - s)``.

    Parameters
    ----------
    yield_share : float
        Share of the field-dependent damping carried by the yield force, ``[0, 1]``.
    yield_gain_per_m : float
        Bouc-Wen ``A`` [1/m], the inverse of the yield stroke (default: 2 mm).
    """
    check_range("section22_damper", "yield_share", yield_share, 0.0, 1.0)
    check_positive("section22_damper", "yield_gain_per_m", yield_gain_per_m)
    s = float(yield_share)
    if s == 0.0:
        return MRDamperParams(
            c0=_C0_SECTION22,
            c1=_C1_SECTION22,
            k0=0.0,
            k1=0.0,
            alpha=0.0,
            gamma=0.0,
            zeta=0.0,
            A=0.0,
        )
    a = float(yield_gain_per_m)
    shape = dict(k0=0.0, k1=0.0, gamma=a / 2, zeta=a / 2, A=a)
    # z does not depend on the current, so a unit yield force fixes alpha1 exactly.
    unit = equivalent_damping(MRDamperParams(c0=0.0, c1=0.0, alpha=1.0, **shape), 0.0)
    return MRDamperParams(
        c0=_C0_SECTION22,
        c1=_C1_SECTION22 * (1.0 - s),
        alpha=0.0,
        alpha1=_C1_SECTION22 * s / unit,
        **shape,
    )


# The default of the full-vehicle studies; Table 1 sets (with a calibrated alpha) and
# the yield-force variants of section22_damper are config choices (docs/full-vehicle.md).
SECTION22_LINEAR = section22_damper(0.0)


def _corner4(owner: str, name: str, value) -> jax.Array:
    arr = jnp.asarray(value, dtype=float)
    if arr.ndim == 0:
        arr = jnp.full((4,), arr)
    if arr.shape[-1:] != (4,):
        raise ParameterError(
            f"{owner}.{name} must be a scalar or have 4 entries (LF, RF, LR, RR); "
            f"got shape {tuple(arr.shape)}"
        )
    return arr


class FullVehicleParams(eqx.Module):
    """Parameters of the 7-DOF full vehicle (SI units).

    Attributes
    ----------
    m_s : float
        Sprung (body) mass M [kg].
    i_yy, i_xx : float
        Pitch and roll moments of inertia about the centre of mass [kg m^2].
    l_f, l_r : float
        Distances from the centre of mass to the front and rear axles [m].
    b_f, b_r : float
        Front and rear track widths [m].
    k_s, k_t, m_u : array (4,)
        Suspension (wheel-rate) stiffness [N/m], tyre stiffness [N/m] and unsprung
        mass [kg] per corner (LF, RF, LR, RR); a scalar is used at all four.
    damper : MRDamperParams
        Damper at every corner; fields may be scalars (shared) or have 4 entries.
    g : float
        Gravity [m/s^2] (static loads for tyre lift-off).
    tyre_liftoff : bool
        Tyres push but do not pull: the tyre force is clipped at zero total load.
    """

    m_s: jax.Array
    i_yy: jax.Array
    i_xx: jax.Array
    l_f: jax.Array
    l_r: jax.Array
    b_f: jax.Array
    b_r: jax.Array
    k_s: jax.Array
    k_t: jax.Array
    m_u: jax.Array
    damper: MRDamperParams
    g: jax.Array
    tyre_preload: jax.Array  # static tyre loads [N], derived in __init__
    tyre_liftoff: bool = eqx.field(static=True)

    def __init__(
        self,
        m_s,
        i_yy,
        i_xx,
        l_f,
        l_r,
        b_f,
        b_r,
        k_s,
        k_t,
        m_u,
        damper: MRDamperParams = TABLE1_CORRECTED,
        g=9.81,
        tyre_liftoff: bool = True,
    ):
        o = "FullVehicleParams"
        self.m_s = jnp.asarray(m_s, dtype=float)
        self.i_yy = jnp.asarray(i_yy, dtype=float)
        self.i_xx = jnp.asarray(i_xx, dtype=float)
        self.l_f = jnp.asarray(l_f, dtype=float)
        self.l_r = jnp.asarray(l_r, dtype=float)
        self.b_f = jnp.asarray(b_f, dtype=float)
        self.b_r = jnp.asarray(b_r, dtype=float)
        self.k_s = _corner4(o, "k_s", k_s)
        self.k_t = _corner4(o, "k_t", k_t)
        self.m_u = _corner4(o, "m_u", m_u)
        self.damper = damper
        self.g = jnp.asarray(g, dtype=float)
        self.tyre_liftoff = bool(tyre_liftoff)
        self.__check_fields__()
        self.tyre_preload = _static_tyre_loads(self)

    def __check_fields__(self) -> None:
        o = "FullVehicleParams"
        for name in ("m_s", "i_yy", "i_xx", "l_f", "l_r", "b_f", "b_r", "k_s", "k_t", "m_u"):
            check_positive(o, name, getattr(self, name))
        check_range(o, "g", self.g, 0.0, 100.0)
        if not isinstance(self.damper, MRDamperParams):
            raise ParameterError(f"{o}.damper must be an MRDamperParams, got {type(self.damper)}")

    # -- derived geometry -------------------------------------------------------------
    @property
    def pitch_levers(self) -> jax.Array:
        """``a_i``: longitudinal lever of each corner (+ front) [m]."""
        return jnp.stack([self.l_f, self.l_f, -self.l_r, -self.l_r])

    @property
    def roll_levers(self) -> jax.Array:
        """``b_i``: lateral lever of each corner (+ left) [m]."""
        return jnp.stack([self.b_f / 2, -self.b_f / 2, self.b_r / 2, -self.b_r / 2])

    @property
    def wheelbase(self) -> jax.Array:
        """``l_f + l_r`` [m]."""
        return self.l_f + self.l_r

    @property
    def mass_vector(self) -> jax.Array:
        """Diagonal of the mass matrix ``[m_s, I_yy, I_xx, m_u1..m_u4]``."""
        return jnp.concatenate([jnp.stack([self.m_s, self.i_yy, self.i_xx]), self.m_u])

    def replace(self, **changes) -> FullVehicleParams:
        """A copy with some fields changed (validated, derived loads recomputed)."""
        names = ("m_s", "i_yy", "i_xx", "l_f", "l_r", "b_f", "b_r", "k_s", "k_t", "m_u")
        fields = {n: getattr(self, n) for n in (*names, "damper", "g", "tyre_liftoff")}
        unknown = set(changes) - set(fields)
        if unknown:
            raise ParameterError(
                f"FullVehicleParams has no field(s) {sorted(unknown)}; allowed: {sorted(fields)}"
            )
        fields.update(changes)
        return FullVehicleParams(**fields)

    def with_damper(self, damper: MRDamperParams) -> FullVehicleParams:
        """The same vehicle with another damper parameter set."""
        return self.replace(damper=damper)


def _corner_gradients(p: FullVehicleParams) -> jax.Array:
    """``G`` (4 x 7): row ``i`` is ``d(z_si - z_ui)/dq``."""
    body = jnp.stack([jnp.ones(4), p.pitch_levers, p.roll_levers], axis=1)
    return jnp.concatenate([body, -jnp.eye(4)], axis=1)


def mass_matrix(p: FullVehicleParams) -> jax.Array:
    """Mass matrix (7 x 7), ``diag(M, I_yy, I_xx, m_u1..m_u4)``."""
    return jnp.diag(p.mass_vector)


def stiffness_matrix(p: FullVehicleParams) -> jax.Array:
    """Stiffness matrix (7 x 7): suspension springs between body corners and wheels, tyres."""
    g = _corner_gradients(p)
    k = g.T @ (p.k_s[:, None] * g)
    return k.at[3:, 3:].add(jnp.diag(p.k_t))


def damping_matrix(p: FullVehicleParams, c) -> jax.Array:
    """Damping matrix (7 x 7) of linear dampers ``c`` [N s/m] (scalar or 4) at the corners."""
    g = _corner_gradients(p)
    c4 = jnp.broadcast_to(jnp.asarray(c, dtype=float), (4,))
    return g.T @ (c4[:, None] * g)


def state_space(p: FullVehicleParams, c_lin=0.0):
    """Appendix A form: ``X' = A X + B U``, ``X = [q, q']``, ``U = [z_r1..z_r4, F_1..F_4]``.

    ``F_i`` is the damper force, positive when it resists extension (pushes the body
    down and the wheel up). ``c_lin`` adds linear dampers inside ``A``. Returns
    ``(A, B, C, D)`` with ``C = I`` and ``D = 0`` as in eq. (A-1).
    """
    m_inv = 1.0 / p.mass_vector
    k = stiffness_matrix(p)
    c = damping_matrix(p, c_lin)
    a = jnp.block([[jnp.zeros((7, 7)), jnp.eye(7)], [-m_inv[:, None] * k, -m_inv[:, None] * c]])
    road_in = jnp.zeros((7, 4)).at[3:, :].set(jnp.diag(p.k_t))
    force_in = -_corner_gradients(p).T
    b2 = m_inv[:, None] * jnp.concatenate([road_in, force_in], axis=1)
    b = jnp.concatenate([jnp.zeros((7, 8)), b2], axis=0)
    return a, b, jnp.eye(14), jnp.zeros((14, 8))


def appendix_a_printed(p: FullVehicleParams) -> tuple[np.ndarray, np.ndarray]:
    """``A_2`` (7 x 7) and ``B_2`` (7 x 8) of Appendix A exactly as printed.

    Used only to compare the paper's matrices with :func:`state_space` entry by entry;
    the disagreements are listed in docs/seed-notes.md.
    """
    ks1, ks2, ks3, ks4 = (float(v) for v in p.k_s)
    kt1, kt2, kt3, kt4 = (float(v) for v in p.k_t)
    m1, m2, m3, m4 = (float(v) for v in p.m_u)
    M, iy, ix = float(p.m_s), float(p.i_yy), float(p.i_xx)
    lf, lr, bf, br = float(p.l_f), float(p.l_r), float(p.b_f), float(p.b_r)
    a = [
        -(ks1 + ks2 + ks3 + ks4) / M,
        (-lf * (ks1 + ks2) + lr * (ks3 + ks4)) / M,
        (-bf / 2 * (ks1 - ks2) - br / 2 * (ks3 - ks4)) / M,
        ks1 / M,
        ks2 / M,
        ks3 / M,
        ks4 / M,
    ]
    b = [
        (-lf * (ks1 + ks2) + lr * (ks3 + ks4)) / iy,
        (-(lf**2) * (ks1 + ks2) - lr**2 * (ks3 + ks4)) / iy,
        (-bf * lf / 2 * (ks1 - ks2) - br * lr / 2 * (ks3 - ks4)) / iy,
        lf * ks1 / iy,
        lf * ks2 / iy,
        -lr * ks3 / iy,
        -lr * ks4 / iy,
    ]
    c = [
        (-bf / 2 * (ks1 - ks2) - br / 2 * (ks3 - ks4)) / ix,
        (-bf * lf / 2 * (ks1 - ks2) + br * lr / 2 * (ks3 - ks4)) / ix,
        (-(bf**2) / 4 * (ks1 + ks2) - br**2 / 4 * (ks3 + ks4)) / ix,
        bf * ks1 / (2 * ix),
        bf * ks2 / (2 * ix),
        br * ks3 / (2 * ix),
        -br * ks4 / (2 * ix),
    ]
    d = [ks1 / m1, ks1 * lf / m1, ks1 * bf / (2 * m1), -(ks1 + kt1) / m1, 0, 0, 0]
    e = [ks2 / m2, ks2 * lf / m2, -ks2 * bf / (2 * m2), 0, -(ks2 + kt2) / m2, 0, 0]
    f = [ks3 / m3, -ks3 * lr / m3, ks3 * br / (2 * m3), 0, 0, -(ks3 + kt3) / m3, 0]
    g = [ks4 / m4, -ks4 * lr / m4, -ks4 * br / (2 * m4), 0, 0, 0, -(ks4 + kt4) / m4]
    a2 = np.array([a, b, c, d, e, f, g], dtype=float)
    b2 = np.array(
        [
            [0, 0, 0, 0, -1 / M, -1 / M, -1 / M, -1 / M],
            [0, 0, 0, 0, -lf / iy, -lf / iy, lr / iy, lr / iy],
            [0, 0, 0, 0, -bf / (2 * ix), bf / (2 * ix), -br / (2 * ix), br / (2 * ix)],
            [kt1 / m1, 0, 0, 0, 1 / m1, 0, 0, 0],
            [0, kt2 / m2, 0, 0, 0, 1 / m2, 0, 0],
            [0, 0, kt3 / m3, 0, 0, 0, 1 / m3, 0],
            [0, 0, 0, kt4 / m4, 0, 0, 0, 1 / m4],
        ],
        dtype=float,
    )
    return a2, b2


def _gravity_load(p: FullVehicleParams) -> jax.Array:
    """Generalised gravity force (7,) for coordinates measured upward."""
    return -p.g * jnp.concatenate([jnp.stack([p.m_s, 0.0 * p.m_s, 0.0 * p.m_s]), p.m_u])


def static_equilibrium(p: FullVehicleParams):
    """Static deflection under gravity and the corner loads.

    Solves ``K q_st = f_gravity`` for unloaded springs at ``q = 0``. Returns
    ``(q_st (7,), spring_loads (4,), tyre_loads (4,))`` with loads in N, positive in
    compression (the force each spring and tyre carries).
    """
    q = jnp.linalg.solve(stiffness_matrix(p), _gravity_load(p))
    defl = _corner_gradients(p) @ q
    spring = -p.k_s * defl
    tyre = -p.k_t * q[3:]
    return q, spring, tyre


def _static_tyre_loads(p: FullVehicleParams) -> jax.Array:
    return static_equilibrium(p)[2]


class ModalResult(NamedTuple):
    """Undamped modes, sorted by frequency."""

    frequencies_hz: jax.Array  # (7,)
    shapes: jax.Array  # (7, 7), column j is mode j, normalised to unit max |entry|
    energy_fractions: jax.Array  # (7, 7), [dof, mode] share of modal kinetic energy
    labels: tuple[str, ...]


DOF_NAMES = ("heave", "pitch", "roll", "wheel_LF", "wheel_RF", "wheel_LR", "wheel_RR")


def _mode_label(frac: np.ndarray, shape: np.ndarray) -> str:
    body = frac[:3].sum()
    if body >= 0.5:
        return DOF_NAMES[int(np.argmax(frac[:3]))]
    front, rear = frac[3:5].sum(), frac[5:7].sum()
    axle, (i, j) = ("front", (3, 4)) if front >= rear else ("rear", (5, 6))
    kind = "hop" if shape[i] * shape[j] > 0 else "tramp"
    return f"{axle}_axle_{kind}"


def modal_frequencies(p: FullVehicleParams) -> jax.Array:
    """Undamped natural frequencies [Hz], ascending (differentiable)."""
    s = 1.0 / jnp.sqrt(p.mass_vector)
    k = stiffness_matrix(p) * s[:, None] * s[None, :]
    w2 = jnp.linalg.eigvalsh(0.5 * (k + k.T))
    return jnp.sqrt(jnp.clip(w2, 0.0)) / (2.0 * jnp.pi)


def modal_analysis(p: FullVehicleParams) -> ModalResult:
    """Natural frequencies and mode shapes of the undamped model ``M q'' + K q = 0``.

    Solved as the symmetric problem ``M^-1/2 K M^-1/2 v = w^2 v``; shapes are
    ``M^-1/2 v``. Labels name each mode by the coordinate holding most of its
    kinetic energy (``heave``, ``pitch``, ``roll``) or, for wheel modes, by axle and
    in-phase (``hop``) or anti-phase (``tramp``) motion.
    """
    s = 1.0 / jnp.sqrt(p.mass_vector)
    k = stiffness_matrix(p) * s[:, None] * s[None, :]
    w2, v = jnp.linalg.eigh(0.5 * (k + k.T))
    shapes = s[:, None] * v
    shapes = shapes / jnp.max(jnp.abs(shapes), axis=0, keepdims=True)
    frac = v**2
    freqs = jnp.sqrt(jnp.clip(w2, 0.0)) / (2.0 * jnp.pi)
    try:
        fr, sh = np.asarray(frac), np.asarray(shapes)
        labels = tuple(_mode_label(fr[:, j], sh[:, j]) for j in range(N_DOF))
    except jax.errors.TracerArrayConversionError:
        labels = ()
    return ModalResult(freqs, shapes, frac, labels)


def energy(x: jax.Array, road: jax.Array, p: FullVehicleParams) -> jax.Array:
    """Kinetic plus elastic energy of springs and tyres about equilibrium [J].

    Conserved when the dampers are switched off (zero coefficients), the road is
    still and the tyres stay in contact.
    """
    q, qd = x[..., :7], x[..., 7:14]
    kin = 0.5 * jnp.sum(p.mass_vector * qd**2, axis=-1)
    defl = q @ _corner_gradients(p).T
    spring = 0.5 * jnp.sum(p.k_s * defl**2, axis=-1)
    tyre = 0.5 * jnp.sum(p.k_t * (q[..., 3:] - road) ** 2, axis=-1)
    return kin + spring + tyre


class FullVehicleObs(NamedTuple):
    """What a full-vehicle controller sees (true or estimated), SI units, corners LF..RR."""

    v_s: jax.Array  # (4,) body velocity above each damper [m/s]
    v_u: jax.Array  # (4,) wheel velocity [m/s]
    a_s: jax.Array  # (4,) body acceleration above each damper [m/s^2]
    theta: jax.Array  # pitch angle [rad], front up positive
    phi: jax.Array  # roll angle [rad], left up positive
    a_g: jax.Array  # body vertical acceleration at the centre of mass [m/s^2]


SIGNAL_SETS = {
    "full": (
        "body_acc",
        "pitch",
        "roll",
        "pitch_acc",
        "roll_acc",
        "body_vel",
        "pitch_rate",
        "roll_rate",
        "sprung_acc",
        "wheel_acc",
        "sprung_vel",
        "wheel_vel",
        "suspension_travel",
        "relative_velocity",
        "tyre_load",
        "damper_force",
        "current",
        "road",
    ),
    "metrics": (
        "body_acc",
        "pitch",
        "roll",
        "suspension_travel",
        "tyre_load",
        "current",
    ),
    "body_acc": ("body_acc",),
}


class FullVehicle(Plant):
    """Nonlinear 7-DOF plant with four Bouc-Wen MR dampers and coil lags.

    Attributes
    ----------
    signal_set : str
        Named outputs of :meth:`signals` (``"full"``, ``"metrics"`` or ``"body_acc"``);
        smaller sets save memory in large batches.
    bw_n : int or None
        When the Bouc-Wen exponent ``n`` of every damper is this integer, eq. (1) is
        evaluated with integer powers instead of ``|z|^n = exp(n log|z|)`` (a third
        of the plant's cost). :meth:`initial_state` checks that ``params.damper.n``
        equals it. ``None`` uses the general power. :meth:`for_params` picks it.
    """

    state_names: ClassVar[tuple[str, ...]] = STATE_NAMES
    n_positions: ClassVar[int] = N_DOF
    input_names: ClassVar[tuple[str, ...]] = tuple(f"current_{c}" for c in CORNERS)
    road_names: ClassVar[tuple[str, ...]] = tuple(f"road_{c}" for c in CORNERS)

    signal_set: str = eqx.field(static=True, default="full")
    bw_n: int | None = eqx.field(static=True, default=None)

    def __check_init__(self) -> None:
        if self.signal_set not in SIGNAL_SETS:
            raise ParameterError(
                f"FullVehicle.signal_set = {self.signal_set!r}; allowed: {', '.join(SIGNAL_SETS)}"
            )
        if self.bw_n is not None and not (isinstance(self.bw_n, int) and 1 <= self.bw_n <= 10):
            raise ParameterError(f"FullVehicle.bw_n = {self.bw_n!r} must be None or an int 1..10")

    def state_limits(self) -> tuple[float, ...]:
        """Heave and wheel travel 2 m, pitch and roll 1 rad (57 deg), velocities 50 m/s,
        angular rates 50 rad/s, Bouc-Wen states 1e3, coil currents 100 A."""
        return (2.0, 1.0, 1.0, *(2.0,) * 4, *(50.0,) * 7, *(1e3,) * 4, *(100.0,) * 4)

    @classmethod
    def for_params(cls, params: FullVehicleParams, signal_set: str = "full") -> FullVehicle:
        """A plant with ``bw_n`` set when the (concrete) damper exponent is an integer."""
        try:
            n = np.unique(np.asarray(params.damper.n, dtype=float))
        except jax.errors.TracerArrayConversionError:
            return cls(signal_set=signal_set)
        integer = n.size == 1 and float(n[0]).is_integer() and 1 <= n[0] <= 10
        return cls(signal_set=signal_set, bw_n=int(n[0]) if integer else None)

    def rest_state(self, params: FullVehicleParams) -> jax.Array:
        """Static equilibrium, zero Bouc-Wen states, coil currents at ``i_min``."""
        i0 = jnp.broadcast_to(jnp.asarray(params.damper.i_min, dtype=float), (4,))
        x0 = jnp.zeros(N_STATES).at[18:22].set(i0)
        if self.bw_n is not None:
            x0 = eqx.error_if(
                x0,
                jnp.any(jnp.asarray(params.damper.n) != self.bw_n),
                f"FullVehicle.bw_n = {self.bw_n} but the damper exponent n differs",
            )
        return x0

    def _bouc_wen_zdot(self, damper: MRDamperParams, v: jax.Array, z: jax.Array) -> jax.Array:
        """Eq. (1); with ``bw_n`` set, ``|z|^n`` by repeated multiplication."""
        if self.bw_n is None:
            return bouc_wen_zdot(damper, v, z)
        az = jnp.abs(z)
        abs_zn = az**self.bw_n
        signed = z * az ** (self.bw_n - 1) if self.bw_n > 1 else z
        return -damper.gamma * jnp.abs(v) * signed - damper.zeta * v * abs_zn + damper.A * v

    def initial_command(self, params: FullVehicleParams) -> jax.Array:
        """Current commands (4,) before the first control instant."""
        return jnp.broadcast_to(jnp.asarray(params.damper.i_min, dtype=float), (4,))

    def corner_kinematics(self, x: jax.Array, params: FullVehicleParams):
        """Deflection ``z_si - z_ui`` and its rate at the four corners."""
        a, b = params.pitch_levers, params.roll_levers
        z_s = x[0] + a * x[1] + b * x[2]
        v_s = x[7] + a * x[8] + b * x[9]
        return z_s, v_s, z_s - x[3:7], v_s - x[10:14]

    def tyre_force(self, x: jax.Array, road: jax.Array, params: FullVehicleParams) -> jax.Array:
        """Dynamic tyre force (4,) [N, up on the wheel], zero total load at lift-off."""
        f = params.k_t * (road - x[3:7])
        if params.tyre_liftoff:
            f = jnp.maximum(f, -params.tyre_preload)
        return f

    def damper_force(self, x: jax.Array, params: FullVehicleParams) -> jax.Array:
        """Force of the four dampers (4,) [N], positive when resisting extension."""
        _, _, defl, v_rel = self.corner_kinematics(x, params)
        return bouc_wen_force(params.damper, defl, v_rel, x[14:18], x[18:22])

    def _forces(self, x, road, params):
        _, v_s, defl, v_rel = self.corner_kinematics(x, params)
        f_damper = bouc_wen_force(params.damper, defl, v_rel, x[14:18], x[18:22])
        f_body = -params.k_s * defl - f_damper  # force on the body at each corner, up
        return v_s, defl, v_rel, f_damper, f_body, self.tyre_force(x, road, params)

    def _accelerations(self, x, f_body, f_tyre, params):
        a, b = params.pitch_levers, params.roll_levers
        # Elementwise sums, not a dot product: a fused multiply-add would leave a
        # rounding residue that excites roll on a symmetric vehicle and road.
        acc_body = jnp.stack(
            [
                jnp.sum(f_body) / params.m_s,
                jnp.sum(a * f_body) / params.i_yy,
                jnp.sum(b * f_body) / params.i_xx,
            ]
        )
        acc_wheel = (f_tyre - f_body) / params.m_u
        return acc_body, acc_wheel

    def accelerations(self, x, f_damper, road, params: FullVehicleParams) -> jax.Array:
        """``q''`` (7,) by Newton-Euler, eq. (A-1), with the damper forces given."""
        _, _, defl, _ = self.corner_kinematics(x, params)
        f_body = -params.k_s * defl - f_damper
        acc_body, acc_wheel = self._accelerations(
            x, f_body, self.tyre_force(x, road, params), params
        )
        return jnp.concatenate([acc_body, acc_wheel])

    def rhs(self, x: jax.Array, u: jax.Array, road: jax.Array, params: FullVehicleParams):
        """State derivative: Newton-Euler for the body and the wheels, eq. (A-1) with MR forces."""
        _, _, v_rel, _, f_body, f_tyre = self._forces(x, road, params)
        acc_body, acc_wheel = self._accelerations(x, f_body, f_tyre, params)
        zdot = self._bouc_wen_zdot(params.damper, v_rel, x[14:18])
        cmd = jnp.broadcast_to(u, (4,))
        idot = coil_current_rate(params.damper, x[18:22], cmd)
        return jnp.concatenate([x[7:14], acc_body, acc_wheel, zdot, idot])

    def sprung_acc(self, xdot: jax.Array, params: FullVehicleParams) -> jax.Array:
        """Body acceleration above each damper (4,) [m/s^2]."""
        return xdot[7] + params.pitch_levers * xdot[8] + params.roll_levers * xdot[9]

    def observe(self, x: jax.Array, xdot: jax.Array, road, params: FullVehicleParams):
        """True-state observation for the controller (corner signals need the levers)."""
        _, v_s, _, _ = self.corner_kinematics(x, params)
        return FullVehicleObs(
            v_s=v_s,
            v_u=x[10:14],
            a_s=self.sprung_acc(xdot, params),
            theta=x[1],
            phi=x[2],
            a_g=xdot[7],
        )

    def linear_outputs(self, x, acc, f_damper, road, params: FullVehicleParams) -> dict:
        """Heave, pitch and roll accelerations (m/s^2, rad/s^2), pitch and roll (rad),
        their rates (m/s, rad/s: the sky-hook quantities), suspension travel (4, m),
        dynamic tyre load (4, N), relative velocity (4, m/s) and damper force (4, N)."""
        _, _, defl, v_rel = self.corner_kinematics(x, params)
        return {
            "body_acc": acc[0],
            "pitch_acc": acc[1],
            "roll_acc": acc[2],
            "pitch": x[1],
            "roll": x[2],
            "body_vel": x[7],
            "pitch_rate": x[8],
            "roll_rate": x[9],
            "suspension_travel": defl,
            "tyre_load": params.k_t * (road - x[3:7]),
            "relative_velocity": v_rel,
            "damper_force": f_damper,
        }

    def signals(self, x: jax.Array, xdot: jax.Array, road: jax.Array, params: FullVehicleParams):
        """Named output signals (SI, angles in rad) at one instant."""
        names = SIGNAL_SETS[self.signal_set]
        v_s, defl, v_rel, f_damper, _, f_tyre = self._forces(x, road, params)
        every = {
            "body_acc": lambda: xdot[7],
            "pitch": lambda: x[1],
            "roll": lambda: x[2],
            "pitch_acc": lambda: xdot[8],
            "roll_acc": lambda: xdot[9],
            "body_vel": lambda: x[7],
            "pitch_rate": lambda: x[8],
            "roll_rate": lambda: x[9],
            "sprung_acc": lambda: self.sprung_acc(xdot, params),
            "wheel_acc": lambda: xdot[10:14],
            "sprung_vel": lambda: v_s,
            "wheel_vel": lambda: x[10:14],
            "suspension_travel": lambda: defl,
            "relative_velocity": lambda: v_rel,
            "tyre_load": lambda: f_tyre,
            "damper_force": lambda: f_damper,
            "current": lambda: x[18:22],
            "road": lambda: jnp.broadcast_to(road, (4,)),
        }
        return {n: every[n]() for n in names}


# Calibrated to the modal frequencies of Appendix A by ``identification.modal.calibrate``
# from the SUV priors documented in docs/full-vehicle.md (front axle 6.31/6.32 Hz,
# rear axle 6.78/6.79 Hz). tests/test_full_vehicle_modal.py checks the frequencies and
# that the calibration reproduces these numbers.
SUV_DEFAULT = FullVehicleParams(
    m_s=2040.09,
    i_yy=3626.19,
    i_xx=894.047,
    l_f=1.31720,
    l_r=1.47682,
    b_f=1.59740,
    b_r=1.59808,
    k_s=(31080.8, 31080.8, 28526.0, 28526.0),
    k_t=(265881.0, 265881.0, 279397.0, 279397.0),
    m_u=(189.301, 189.301, 169.894, 169.894),
    damper=TABLE1_CORRECTED,
)
