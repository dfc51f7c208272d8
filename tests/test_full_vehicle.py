"""7-DOF full vehicle: matrices, energy, statics, symmetry, Appendix A, independent solver."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from tests.conftest import assert_allclose
from workbench.damper import TABLE1_CORRECTED, MRDamperParams, bouc_wen_zdot
from workbench.full_vehicle import (
    PASSIVE_DAMPER_1800,
    SUV_DEFAULT,
    FullVehicle,
    FullVehicleParams,
    appendix_a_printed,
    energy,
    mass_matrix,
    modal_analysis,
    passive_damper,
    state_space,
    static_equilibrium,
    stiffness_matrix,
)
from workbench.simulate import TrueStateObserver, closed_loop, simulate
from workbench.validate import ParameterError

ZERO_DAMPER = MRDamperParams(
    c0=0.0, c1=0.0, k0=0.0, k1=0.0, alpha=0.0, gamma=0.0, zeta=0.0, A=0.0, i_max=0.0
)


def asymmetric(**kw) -> FullVehicleParams:
    """A vehicle with four different corners (reveals sign errors that symmetry hides)."""
    base = dict(
        m_s=1800.0,
        i_yy=3100.0,
        i_xx=750.0,
        l_f=1.2,
        l_r=1.55,
        b_f=1.52,
        b_r=1.58,
        k_s=(31e3, 27e3, 35e3, 29e3),
        k_t=(250e3, 262e3, 281e3, 295e3),
        m_u=(160.0, 171.0, 152.0, 148.0),
    )
    base.update(kw)
    return FullVehicleParams(**base)


class _Zero:
    def init(self, plant, params):
        return ()

    def step(self, state, obs, ctx):
        return state, jnp.zeros(4)


@pytest.mark.parametrize("p", [SUV_DEFAULT, asymmetric()], ids=["suv", "asymmetric"])
def test_mass_and_stiffness_symmetric_positive_definite(p):
    m, k = np.asarray(mass_matrix(p)), np.asarray(stiffness_matrix(p))
    for mat in (m, k):
        assert_allclose(mat, mat.T, rtol=0, atol=1e-9 * np.abs(mat).max())
        assert np.linalg.eigvalsh(mat).min() > 0.0
    # independent generalised eigen-solver gives the same frequencies as modal_analysis
    w2 = scipy.linalg.eigh(k, m, eigvals_only=True)
    assert_allclose(
        np.asarray(modal_analysis(p).frequencies_hz), np.sqrt(w2) / (2 * np.pi), rtol=1e-10
    )


def test_energy_conserved_without_damping():
    """Zero damping, still road: kinetic + elastic energy is constant to 1e-6 over 10 s."""
    p = asymmetric(damper=ZERO_DAMPER, tyre_liftoff=False)
    x0 = (
        jnp.zeros(22)
        .at[0]
        .set(0.02)
        .at[1]
        .set(0.01)
        .at[2]
        .set(-0.012)
        .at[3:7]
        .set(jnp.array([0.005, -0.004, 0.003, -0.006]))
        .at[8]
        .set(0.05)
    )
    traj = simulate(
        FullVehicle(), p, _Zero(), lambda t: jnp.zeros(4), 10.0, x0=x0, observer=TrueStateObserver()
    )
    e = np.asarray(energy(traj.states, jnp.zeros(4), p))
    assert e[0] > 1.0
    assert np.max(np.abs(e / e[0] - 1.0)) < 1e-6


def test_static_equilibrium_corner_loads_lever_rule():
    p = SUV_DEFAULT
    q, spring, tyre = (np.asarray(v) for v in static_equilibrium(p))
    g, L = float(p.g), float(p.wheelbase)
    ms, mu = float(p.m_s), np.asarray(p.m_u)
    # left/right symmetric vehicle: each front spring carries m_s g l_r / (2 L)
    expect_spring = np.array([1, 1, 0, 0]) * ms * g * float(p.l_r) / (2 * L) + np.array(
        [0, 0, 1, 1]
    ) * ms * g * float(p.l_f) / (2 * L)
    assert_allclose(spring, expect_spring, rtol=1e-10)
    assert_allclose(tyre, expect_spring + mu * g, rtol=1e-10)
    assert_allclose(tyre.sum(), (ms + mu.sum()) * g, rtol=1e-12)
    assert_allclose(p.tyre_preload, tyre, rtol=1e-12)
    assert q[0] < 0 and abs(q[2]) < 1e-15  # body sinks, no roll
    # asymmetric vehicle: loads still balance weight and the pitch/roll moments about the CoM
    pa = asymmetric()
    _, sa, _ta = (np.asarray(v) for v in static_equilibrium(pa))
    assert_allclose(sa.sum(), float(pa.m_s) * g, rtol=1e-12)
    assert_allclose(np.dot(np.asarray(pa.pitch_levers), sa), 0.0, atol=1e-8)
    assert_allclose(np.dot(np.asarray(pa.roll_levers), sa), 0.0, atol=1e-8)


def _sym_vehicle(**kw):
    base = dict(
        m_s=2000.0,
        i_yy=3600.0,
        i_xx=900.0,
        l_f=1.4,
        l_r=1.4,
        b_f=1.6,
        b_r=1.6,
        k_s=30e3,
        k_t=270e3,
        m_u=180.0,
        damper=TABLE1_CORRECTED,
    )
    base.update(kw)
    return FullVehicleParams(**base)


def test_pure_heave_input_excites_no_pitch_or_roll_on_symmetric_vehicle():
    road = lambda t: 0.03 * jnp.sin(2 * jnp.pi * 1.3 * t) * jnp.ones(4)  # noqa: E731
    from workbench.attitude import CornerSkyHook

    traj = simulate(
        FullVehicle(), _sym_vehicle(), CornerSkyHook(), road, 3.0, observer=TrueStateObserver()
    )
    s = traj.signals
    heave = np.max(np.abs(np.asarray(traj.states)[:, 0]))
    assert heave > 0.01 and np.max(np.abs(np.asarray(s["body_acc"]))) > 1.0
    # rounding level only (the static tyre loads come from a linear solve): the angle
    # times a lever stays below 1e-12 of the heave displacement
    assert 1.4 * np.max(np.abs(np.asarray(s["pitch"]))) < 1e-12 * heave
    assert 0.8 * np.max(np.abs(np.asarray(s["roll"]))) < 1e-12 * heave
    # the calibrated SUV is left/right symmetric: heave input, no roll (pitch is coupled)
    traj = simulate(
        FullVehicle(), SUV_DEFAULT, CornerSkyHook(), road, 3.0, observer=TrueStateObserver()
    )
    assert np.max(np.abs(np.asarray(traj.signals["roll"]))) < 1e-12 * heave
    assert np.max(np.abs(np.asarray(traj.signals["pitch"]))) > 1e-4


def test_appendix_a_entry_by_entry():
    """Our A_2, B_2 agree with Appendix A except b3 and c5 (docs/seed-notes.md)."""
    p = asymmetric()
    a, b, c, d = (np.asarray(v) for v in state_space(p))
    a2, b2 = a[7:, :7], b[7:, :]
    pa2, pb2 = appendix_a_printed(p)
    names = [f"{r}{j + 1}" for r in "abcdefg" for j in range(7)]
    differ = {
        n
        for n, x, y in zip(names, a2.ravel(), pa2.ravel(), strict=True)
        if not np.isclose(x, y, rtol=1e-12, atol=1e-12)
    }
    assert differ == {"b3", "c5"}
    assert_allclose(b2, pb2, rtol=1e-12, atol=1e-15)
    assert_allclose(a[:7], np.hstack([np.zeros((7, 7)), np.eye(7)]), rtol=0)
    assert_allclose(c, np.eye(14), rtol=0)
    assert_allclose(d, np.zeros((14, 8)), rtol=0)
    # the reason: M A_2 must be -K, symmetric; the printed b3 and c5 break that symmetry
    m = np.diag(np.asarray(p.mass_vector))
    pk = -(m @ pa2)
    assert not np.isclose(pk[1, 2], pk[2, 1])  # printed b3 I_y != c2 I_x
    assert not np.isclose(pk[2, 4], pk[4, 2])  # printed c5 I_x != e3 m_2
    assert_allclose(-(m @ a2), (-(m @ a2)).T, rtol=1e-12, atol=1e-6)


def test_rhs_linearisation_is_the_state_space():
    p = asymmetric(damper=passive_damper(1500.0), tyre_liftoff=False)
    plant = FullVehicle()
    x0, u0, r0 = jnp.zeros(22), jnp.zeros(4), jnp.zeros(4)
    jx, jr = jax.jit(jax.jacfwd(plant.rhs, argnums=(0, 2)))(x0, u0, r0, p)
    jx, jr = np.asarray(jx), np.asarray(jr)
    a, b, _, _ = (np.asarray(v) for v in state_space(p, c_lin=1500.0))
    assert_allclose(jx[:14, :14], a, rtol=1e-12, atol=1e-12)
    assert_allclose(jr[:14], b[:, :4], rtol=1e-12, atol=1e-12)


def test_closed_loop_matches_scipy_solve_ivp_of_state_space():
    """Independent check: RK4 closed loop vs scipy's adaptive solver on X' = A X + B U."""
    p = asymmetric(damper=PASSIVE_DAMPER_1800, tyre_liftoff=False)
    amp = jnp.array([0.01, 0.012, 0.008, 0.011])
    freq = jnp.array([1.3, 2.1, 6.5, 0.9])
    road = lambda t: amp * jnp.sin(2 * jnp.pi * freq * t)  # noqa: E731
    traj = simulate(FullVehicle(), p, _Zero(), road, 2.0, observer=TrueStateObserver())
    a, b, _, _ = (np.asarray(v) for v in state_space(p, c_lin=1800.0))
    am, fr = np.asarray(amp), np.asarray(freq)
    sol = scipy.integrate.solve_ivp(
        lambda t, x: a @ x + b[:, :4] @ (am * np.sin(2 * np.pi * fr * t)),
        (0.0, 2.0),
        np.zeros(14),
        t_eval=np.asarray(traj.t),
        rtol=1e-10,
        atol=1e-13,
        method="DOP853",
    )
    ours = np.asarray(traj.states)[:, :14]
    scale = np.abs(sol.y.T).max(axis=0) + 1e-12
    assert np.max(np.abs(ours - sol.y.T) / scale) < 1e-5


@pytest.mark.parametrize("n", [1, 2])
def test_integer_power_fast_path_matches_eq1(n):
    d = TABLE1_CORRECTED.replace(n=float(n))
    plant = FullVehicle(bw_n=n)
    rng = np.random.default_rng(n)
    v, z = rng.normal(size=4), rng.normal(scale=0.8, size=4)
    assert_allclose(
        plant._bouc_wen_zdot(d, jnp.asarray(v), jnp.asarray(z)),
        bouc_wen_zdot(d, jnp.asarray(v), jnp.asarray(z)),
        rtol=1e-13,
    )
    assert FullVehicle.for_params(SUV_DEFAULT.with_damper(d)).bw_n == n
    assert FullVehicle.for_params(SUV_DEFAULT.with_damper(d.replace(n=1.5))).bw_n is None


def test_integer_power_mismatch_is_an_error():
    p = SUV_DEFAULT.with_damper(TABLE1_CORRECTED.replace(n=2.0))
    with pytest.raises(Exception, match="bw_n"):
        jax.block_until_ready(FullVehicle(bw_n=1).initial_state(p))


def test_passive_damper_is_linear_and_tyre_cannot_pull():
    p = SUV_DEFAULT.with_damper(PASSIVE_DAMPER_1800)
    plant = FullVehicle()
    x = jnp.zeros(22).at[7].set(0.1)  # body moving up at 0.1 m/s: all dampers extend
    sig = plant.signals(x, plant.rhs(x, jnp.zeros(4), jnp.zeros(4), p), jnp.zeros(4), p)
    assert_allclose(sig["damper_force"], 180.0 * np.ones(4), rtol=1e-12)
    # wheel 0.2 m above the road: the tyre force is clipped at zero total load
    x = jnp.zeros(22).at[3].set(0.2)
    f = plant.tyre_force(x, jnp.zeros(4), p)
    assert_allclose(f[0], -p.tyre_preload[0], rtol=1e-12)
    assert_allclose(
        FullVehicle().tyre_force(x, jnp.zeros(4), p.replace(tyre_liftoff=False))[0],
        -float(p.k_t[0]) * 0.2,
        rtol=1e-12,
    )


def test_bad_parameters_are_clear_errors():
    with pytest.raises(ParameterError, match=r"FullVehicleParams\.i_xx"):
        SUV_DEFAULT.replace(i_xx=-900.0)
    with pytest.raises(ParameterError, match=r"FullVehicleParams\.i_yy"):
        SUV_DEFAULT.replace(i_yy=0.0)
    with pytest.raises(ParameterError, match="4 entries"):
        SUV_DEFAULT.replace(k_s=(1.0, 2.0, 3.0))
    with pytest.raises(ParameterError, match="no field"):
        SUV_DEFAULT.replace(mass=1.0)
    with pytest.raises(TypeError, match="params"):
        FullVehicle().observe(jnp.zeros(22), jnp.zeros(22))  # the corner levers are needed
    with pytest.raises(ParameterError, match="signal_set"):
        FullVehicle(signal_set="everything")


def test_vmap_over_parameters_matches_single_runs():
    plant = FullVehicle(signal_set="body_acc", bw_n=1)
    road = lambda t: 0.01 * jnp.sin(2 * jnp.pi * 1.2 * t) * jnp.array([1.0, 0.5, 1.0, 0.5])  # noqa: E731
    ps = [SUV_DEFAULT.with_damper(passive_damper(c)) for c in (1000.0, 2500.0)]
    stacked = jax.tree_util.tree_map(lambda *xs: jnp.stack(xs), *ps)

    def run(p):
        return closed_loop(
            plant,
            p,
            _Zero(),
            road,
            duration_s=0.5,
            observer=TrueStateObserver(),
        ).signals["body_acc"]

    batch = jax.jit(jax.vmap(run))(stacked)
    for i, p in enumerate(ps):
        assert_allclose(batch[i], run(p), rtol=1e-10, atol=1e-12)
