"""Smooth surrogates of eq. (4), eq. (5)-(8) and the mixed rule of section 3.4.

Each surrogate must tend to its exact law as the width goes to 0 (away from the
switching surfaces, where the exact law is discontinuous), give the exact law's current
for decided (0/1) inputs, and have ``jax.grad`` equal to central finite differences at
a fixed width (1e-5 relative) at the law (through the closed loop:
tests/test_tuning.py, on the tuning kind's own problem).
"""

from __future__ import annotations

import dataclasses
import itertools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from design.lqr import weighted_lqr
from design.mpc import weighted_qp_mpc
from design.tuning import ClosedLoopProblem, Objective, TuningSpace, exact_law
from tests.conftest import assert_allclose, tuning_central_differences
from workbench.attitude import (
    MixedController,
    SmoothMixedController,
    attitude_active,
    attitude_demand,
    mixed_current,
    smooth_attitude_active,
    smooth_attitude_demand,
    smooth_mixed_current,
)
from workbench.controllers import (
    ADD,
    SHADD,
    SWITCH_WIDTHS,
    FuzzyController,
    Groundhook,
    HybridSkyGround,
    Passive,
    SkyHook,
    SmoothOnOff,
    SmoothSkyHook,
    smooth_surrogate,
)
from workbench.damper import TABLE1_CORRECTED
from workbench.full_vehicle import SUV_DEFAULT, FullVehicleObs
from workbench.quarter_car import SECTION41_SWAPPED, QuarterCar, QuarterCarObs
from workbench.roads import iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.simulate import FullStateObserver, closed_loop
from workbench.validate import ParameterError

N = 2000
MARGIN = 0.2  # every decision's argument at least this many unit widths from its surface


def _obs(seed: int = 7) -> FullVehicleObs:
    """Random signals at the four corners (SI), N samples per corner."""
    rng = np.random.default_rng(seed)
    z = jnp.zeros((N, 4))
    return FullVehicleObs(
        v_s=jnp.asarray(rng.normal(0, 0.05, (N, 4))),
        v_u=jnp.asarray(rng.normal(0, 0.2, (N, 4))),
        a_s=z,
        theta=jnp.asarray(rng.normal(0, 3e-3, (N, 1))),
        phi=jnp.asarray(rng.normal(0, 3e-3, (N, 1))),
        a_g=jnp.zeros((N, 1)),
    )


def _decided(obs, ctrl: SmoothMixedController) -> np.ndarray:
    """Mask of the samples whose every exact decision lies >= MARGIN unit widths away
    from its switching surface (the exact law is continuous there)."""
    a, b = ctrl.geometry.levers()
    v_rel = obs.v_s - obs.v_u
    p, r = a * obs.theta, b * obs.phi
    far = [
        jnp.abs(obs.v_s * v_rel) / ctrl.width_sky_m2_per_s2,
        jnp.abs(v_rel) / ctrl.width_m_per_s,
        jnp.abs(p) / ctrl.width_m,
        jnp.abs(r) / ctrl.width_m,
        jnp.abs(jnp.abs(p) - jnp.abs(r)) / ctrl.width_m,
        jnp.abs(jnp.abs(obs.theta) - ctrl.theta_threshold) / ctrl.width_rad * jnp.ones(4),
        jnp.abs(jnp.abs(obs.phi) - ctrl.phi_threshold) / ctrl.width_rad * jnp.ones(4),
    ]
    return np.asarray(jnp.all(jnp.stack(far) >= MARGIN, axis=0))


@pytest.mark.parametrize("eq7", ["principle", "printed"])
def test_smooth_mixed_rule_tends_to_the_exact_law(eq7):
    """The surrogate's current at width scale s against the exact law's: the largest
    gap over decided samples shrinks with s and is below 1e-9 A at s = 1e-4 (for every
    decision ``sigmoid(-MARGIN / s)`` bounds the gap of one factor)."""
    exact = MixedController.for_vehicle(
        SUV_DEFAULT, rho=0.7, mu=0.1, theta_threshold=1e-3, phi_threshold=2e-3, eq7=eq7
    )
    obs = _obs()
    u_exact = np.asarray(jax.vmap(lambda o: exact.step((), o, None)[1])(obs))
    mask = _decided(obs, SmoothMixedController.from_exact(exact))
    assert mask.mean() > 0.3  # the check covers most of the samples
    gaps = []
    for s in (1.0, 1e-1, 1e-2, 1e-4):
        smooth = SmoothMixedController.from_exact(exact, scale=s)
        u = np.asarray(
            eqx.filter_jit(jax.vmap(lambda o, c: c.step((), o, None)[1], (0, None)))(obs, smooth)
        )
        gaps.append(float(np.max(np.abs(u - u_exact)[mask])))
    print(f"eq7 {eq7}: max gap per scale {gaps}")
    assert all(g1 < g0 for g0, g1 in itertools.pairwise(gaps))
    assert gaps[-1] < 1e-9
    # And the surrogate reports its exact law.
    assert smooth.exact().rho == exact.rho and smooth.exact().eq7 == eq7


def test_smooth_parts_equal_the_exact_parts_on_decided_inputs():
    """For 0/1 decisions the relaxed mixed rule is the exact table of section 3.4, and
    each relaxed decision at a tiny width is the exact boolean."""
    rng = np.random.default_rng(3)
    vert = rng.integers(0, 2, 64).astype(bool)
    att = rng.integers(0, 2, 64).astype(bool)
    act = rng.integers(0, 2, 64).astype(bool)
    exact = mixed_current(vert, att, act, 0.2, 2.5, 0.7, 0.1)
    smooth = smooth_mixed_current(vert * 1.0, att * 1.0, act * 1.0, 0.2, 2.5, 0.7, 0.1)
    assert_allclose(smooth, exact, rtol=0, atol=1e-15)

    obs = _obs(11)
    levers = MixedController.for_vehicle(SUV_DEFAULT).geometry.levers()
    v_rel = obs.v_s - obs.v_u
    d_exact = attitude_demand(obs.theta, obs.phi, v_rel, *levers)
    d_smooth = smooth_attitude_demand(obs.theta, obs.phi, v_rel, *levers, 1e-12, 1e-12)
    assert np.mean(np.asarray(d_exact) == (np.asarray(d_smooth) > 0.5)) == 1.0
    a_exact = attitude_active(obs.theta, obs.phi, 2e-3, 2e-3)
    a_smooth = smooth_attitude_active(obs.theta, obs.phi, 2e-3, 2e-3, 1e-12)
    assert np.mean(np.asarray(a_exact) == (np.asarray(a_smooth) > 0.5)) == 1.0


def test_smooth_skyhook_tends_to_eq4():
    """Eq. (4): the sigmoid surrogate's gap to on/off sky-hook, for ``|v_s v_rel|`` at
    least 1e-4 m^2/s^2 from the surface, is below sigmoid(-1e-4 / width) and below 1e-12
    A at width 1e-6 m^2/s^2."""
    obs = _obs(5)
    exact = np.asarray(SkyHook(0.1, 2.5).step((), obs, None)[1])
    prod = np.asarray(obs.v_s * (obs.v_s - obs.v_u))
    mask = np.abs(prod) >= 1e-4
    for w in (1e-3, 1e-4, 1e-5, 1e-6):
        u = np.asarray(SmoothSkyHook(w, 0.1, 2.5).step((), obs, None)[1])
        gap = np.max(np.abs(u - exact)[mask])
        assert gap <= 2.4 * jax.nn.sigmoid(-1e-4 / w) + 1e-15
    assert gap < 1e-12


def test_grad_of_the_smooth_law_matches_central_differences():
    """d current / d (rho, mu, theta_threshold, phi_threshold) of the surrogate, summed
    over the samples, by jax.grad and by central differences (h = 1e-6): 1e-5 relative."""
    obs = _obs(13)
    base = SmoothMixedController.from_exact(MixedController.for_vehicle(SUV_DEFAULT), scale=3.0)

    @jax.jit
    def total(x):
        c = eqx.tree_at(lambda m: (m.rho, m.mu, m.theta_threshold, m.phi_threshold), base, tuple(x))
        return jnp.sum(jax.vmap(lambda o: c.step((), o, None)[1])(obs))

    x0 = jnp.array([0.6, 0.3, 2e-3, 1.5e-3])
    g = np.asarray(jax.grad(total)(x0))
    fd = []
    for i in range(4):
        h = 1e-6 * max(abs(float(x0[i])), 1e-3)
        e = jnp.zeros(4).at[i].set(h)
        fd.append((float(total(x0 + e)) - float(total(x0 - e))) / (2 * h))
    print("grad", g, "fd", fd)
    assert_allclose(g, fd, rtol=1e-5)


# -- the on/off laws of the quarter car (workbench.controllers.smooth_surrogate) ----------
def _corner_obs(seed: int):
    """Random quarter-car signals (SI), N samples: v_s, v_u [m/s], a_s [m/s^2]."""
    rng = np.random.default_rng(seed)
    return QuarterCarObs(
        v_s=jnp.asarray(rng.normal(0, 0.05, N)),
        v_u=jnp.asarray(rng.normal(0, 0.2, N)),
        a_s=jnp.asarray(rng.normal(0, 1.0, N)),
        x_rel=jnp.zeros(N),
    )


ON_OFF = {
    "skyhook": SkyHook(0.1, 2.5),
    "groundhook": Groundhook(0.1, 2.5),
    "hybrid": HybridSkyGround(0.3, 0.1, 2.5),
    "add": ADD(0.1, 2.5),
    "sh_add": SHADD(2 * np.pi * 1.5, 0.1, 2.5),
}


def _switching(obs, law: str, alpha: float) -> list[np.ndarray]:
    """Each decision's argument of the exact law over its unit width (SWITCH_WIDTHS)."""
    w = SWITCH_WIDTHS
    v_rel = obs.v_s - obs.v_u
    sky = obs.v_s * v_rel / w["sky_m2_per_s2"]
    ground = -obs.v_u * v_rel / w["ground_m2_per_s2"]
    add = obs.a_s * v_rel / w["add_m2_per_s3"]
    cross = ((alpha * obs.v_s) ** 2 - obs.a_s**2) / w["crossover_m2_per_s4"]
    return [
        np.asarray(x)
        for x in {
            "skyhook": [sky],
            "groundhook": [ground],
            "hybrid": [sky, ground],
            "add": [add],
            "sh_add": [sky, add, cross],
        }[law]
    ]


@pytest.mark.parametrize("law", list(ON_OFF))
def test_on_off_surrogates_tend_to_their_exact_laws(law):
    """Over samples at least 1 unit width from every switching surface, the surrogate's
    current tends to the exact law's as the scale goes to 0: the gap is at most
    ``(I_max - I_min) * k * sigmoid(-1 / scale)`` (k decisions), below 1e-12 A at scale
    1e-2, and every sample far from the surfaces is decided alike."""
    exact_law = ON_OFF[law]
    obs = _corner_obs(3)
    alpha = getattr(exact_law, "alpha_rad_s", 0.0)
    args = _switching(obs, law, alpha)
    mask = np.all([np.abs(x) >= 1.0 for x in args], axis=0)
    assert mask.mean() > 0.3  # enough samples away from the surfaces
    exact = np.asarray(exact_law.step((), obs, None)[1])
    gaps = []
    for scale in (1.0, 0.1, 0.03, 1e-2):
        u = np.asarray(smooth_surrogate(exact_law, scale).step((), obs, None)[1])
        gap = float(np.max(np.abs(u - exact)[mask]))
        assert gap <= 2.4 * len(args) * float(jax.nn.sigmoid(-1.0 / scale)) + 1e-15, scale
        gaps.append(gap)
    print(law, "gaps at scale 1, 0.1, 0.03, 0.01:", gaps)
    assert gaps[0] > 1e-3  # the surrogate differs from the law at scale 1
    assert gaps[-1] < 1e-12


def test_on_off_surrogates_keep_the_exact_laws_settings():
    """The surrogate copies the currents, the hybrid weight and the crossover; a law
    without a surrogate, an unknown width key and a bad law name are refused."""
    s = smooth_surrogate(ON_OFF["hybrid"], 0.5, sky_m2_per_s2=2e-4)
    assert (s.law, s.weight, s.i_min, s.i_max) == ("hybrid", 0.3, 0.1, 2.5)
    assert_allclose(s.width_sky, 1e-4, rtol=1e-15)
    assert_allclose(s.width_ground, 0.5 * SWITCH_WIDTHS["ground_m2_per_s2"], rtol=1e-15)
    assert_allclose(smooth_surrogate(ON_OFF["sh_add"]).alpha_rad_s, 2 * np.pi * 1.5, rtol=0)
    with pytest.raises(ParameterError, match="no surrogate for Passive; allowed: SkyHook"):
        smooth_surrogate(Passive(1.0))
    with pytest.raises(ParameterError, match=r"unknown widths \['sky'\]; allowed: sky_m2"):
        smooth_surrogate(ON_OFF["skyhook"], sky=1.0)
    with pytest.raises(ParameterError, match=r"SmoothOnOff\.law = 'bang'; allowed: skyhook"):
        SmoothOnOff("bang")


@pytest.mark.parametrize(
    ("law", "field", "x0"),
    [("hybrid", "weight", 0.3), ("sh_add", "alpha_rad_s", 2 * np.pi * 1.5), ("add", "i_max", 2.5)],
)
def test_grad_of_the_on_off_surrogates_matches_central_differences(law, field, x0):
    """d (summed current) / d (hybrid weight, SH-ADD crossover, ADD on-current) of the
    surrogate at scale 0.3, by jax.grad and by central differences (h = 1e-6 x0): 1e-5
    relative."""
    obs = _corner_obs(11)
    base = ON_OFF[law]

    @jax.jit
    def total(x):
        ctrl = eqx.tree_at(lambda c: getattr(c, field), base, x)
        return jnp.sum(smooth_surrogate(ctrl, 0.3).step((), obs, None)[1])

    g = float(jax.grad(total)(jnp.asarray(x0)))
    h = 1e-6 * x0
    fd = float((total(jnp.asarray(x0 + h)) - total(jnp.asarray(x0 - h))) / (2 * h))
    print(law, field, g, fd)
    assert abs(g) > 1e-3
    assert_allclose(g, fd, rtol=1e-5)


def _check_gradients(prob, u, batch) -> float:
    """Reverse mode against central differences (1e-5 relative, width scale 1) and
    forward mode against reverse mode (1e-9); returns the smooth objective."""
    loss, g, _ = prob.value_and_grad(u, 1.0, batch)
    fd = tuning_central_differences(prob, u, 1.0, batch)
    print(f"loss {loss:.6f}, grad {g}, fd {fd}")
    assert np.all(np.abs(g) > 1e-6)
    assert_allclose(g, fd, rtol=1e-5)
    fwd = dataclasses.replace(prob, gradient="forward")
    assert_allclose(fwd.value_and_grad(u, 1.0, batch)[1], g, rtol=1e-9)
    return loss


def test_quarter_car_closed_loop_gradient_of_the_hybrid_law():
    """The hybrid law on the quarter car (ISO class B at 20 km/h, 0.5 s, two roads; RMS
    body acceleration + 1e-4 RMS tyre load): ClosedLoopProblem takes the on/off law's
    surrogate by default. Its reverse-mode gradient w.r.t. (weight, i_max_a) equals
    central differences (h = 1e-5 in the optimiser's coordinates) to 1e-5 relative at
    width scale 1, forward mode equals reverse mode to 1e-9, and the exact objective
    equals the exact law's own closed loop to 1e-12."""
    params = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
    plant = QuarterCar()
    roads = [
        iso8608_white_noise(jax.random.PRNGKey(k), iso8608_gd("B"), kmh_to_ms(20.0), 0.5, 5e-4)
        for k in (1, 2)
    ]
    exact = HybridSkyGround(0.4, 0.0, 2.0)
    space = TuningSpace.create("hybrid", {"weight": 0.4, "i_max_a": 2.0})
    objective = Objective({"rms_body_acc": 1.0, "rms_tyre_load": 1e-4})
    prob = ClosedLoopProblem(plant, params, exact, space, objective, 0.5, 400.0, 2000.0)
    assert prob.smooth is smooth_surrogate
    batch = prob.stack(roads)
    _check_gradients(prob, space.to_u([0.4, 2.0]), batch)
    j = []
    for r in roads:
        sig = closed_loop(plant, params, exact, r, duration_s=0.5).signals
        j.append(
            np.sqrt(np.mean(np.asarray(sig["body_acc"]) ** 2))
            + 1e-4 * np.sqrt(np.mean(np.asarray(sig["tyre_load"]) ** 2))
        )
    assert_allclose(prob.exact_values([0.4, 2.0], batch), j, rtol=1e-12)


LAW_WEIGHTS = {"body_acc": 1.0, "suspension_travel": 1e4, "tyre_load": 1e-6}


def _lqr_law(plant, params):
    return weighted_lqr(plant, params, weights=LAW_WEIGHTS, force_weight=1e-6)


def _mpc_law(plant, params):
    return weighted_qp_mpc(plant, params, weights=LAW_WEIGHTS, force_weight=1e-6, horizon=5)


@pytest.mark.parametrize(
    ("law", "start", "bounds"),
    [
        (
            "fuzzy",
            {"v_s_scale_m_per_s": 0.1, "v_rel_scale_m_per_s": 0.2, "i_max_a": 2.0},
            None,
        ),
        (
            "clipped_lqr",
            {"weight_tyre_load_per_n2": 1e-6, "force_weight_per_n2": 1e-6},
            {"weight_tyre_load_per_n2": [1e-9, 1e-3], "force_weight_per_n2": [1e-9, 1e-3]},
        ),
        (
            "qp_mpc",
            {"weight_tyre_load_per_n2": 1e-6, "force_weight_per_n2": 1e-6},
            {"weight_tyre_load_per_n2": [1e-9, 1e-3], "force_weight_per_n2": [1e-9, 1e-3]},
        ),
    ],
)
def test_quarter_car_closed_loop_gradient_of_the_continuous_laws(law, start, bounds):
    """The fuzzy law's scales and on-current, and the weights (in log coordinates) of
    the clipped LQR (gain by design.lqr.dare in each run) and of the QP-MPC (horizon 5,
    QP assembled in JAX, its solution differentiated on its active sets), on the
    quarter car (ISO class B, 20 km/h, 0.5 s, two roads; RMS body acceleration + 1e-4
    RMS tyre load). No law switches (the QP's minimiser is piecewise affine in its
    data), so ClosedLoopProblem tunes the exact law (``exact_law``). Reverse mode
    equals central differences (h = 1e-5 in the optimiser's coordinates) to 1e-5
    relative, forward mode equals reverse mode to 1e-9, the smooth objective is the
    exact one (to 1e-12), and the log transform round-trips."""
    params = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
    plant = QuarterCar()
    roads = [
        iso8608_white_noise(jax.random.PRNGKey(k), iso8608_gd("B"), kmh_to_ms(20.0), 0.5, 5e-4)
        for k in (1, 2)
    ]
    space = TuningSpace.create(law, start, bounds)
    x0 = list(start.values())
    assert_allclose(space.from_u(space.to_u(x0)), x0, rtol=1e-12)
    if law == "fuzzy":
        exact, observer = FuzzyController(0.1, 0.2, 0.0, 2.0), None
    elif law == "clipped_lqr":
        exact, observer = _lqr_law(plant, params), FullStateObserver()
        assert space.logs == (True, True)
    else:
        exact, observer = _mpc_law(plant, params), FullStateObserver()
    objective = Objective({"rms_body_acc": 1.0, "rms_tyre_load": 1e-4})
    prob = ClosedLoopProblem(
        plant, params, exact, space, objective, 0.5, 400.0, 2000.0, observer=observer
    )
    assert prob.smooth is exact_law
    batch = prob.stack(roads)
    loss = _check_gradients(prob, space.to_u(x0), batch)
    assert_allclose(prob.exact_values(x0, batch).mean(), loss, rtol=1e-12)
