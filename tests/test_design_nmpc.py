"""Nonlinear MPC on CasADi (design.nmpc): the CasADi model against the JAX plant, the
first solve against an independent rollout, the closed loop against the passive damper,
the sky-hook fallback of a failed solve and the input checks.

The independent check of a solve: the predicted commands are run through the JAX plant
(``QuarterCar.rhs``, RK4 at the prediction step, the road linear between its samples)
and the cost of design.objective is evaluated on those states; the solution must cost
no more than feasible alternatives (constant currents, random sequences, the solution
with one command moved).
"""

from __future__ import annotations

import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from design.nmpc import NonlinearMPC, casadi_outputs, casadi_rhs, nonlinear_mpc
from tests.conftest import assert_allclose
from workbench.controllers import Passive
from workbench.full_vehicle import FullVehicle
from workbench.host import simulate_host
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar
from workbench.roads import iso8608_white_noise, kmh_to_ms
from workbench.simulate import ControlContext, FullStateObserver, StateObs
from workbench.validate import ParameterError

ALL_WEIGHTS = {"body_acc": 1.0, "suspension_travel": 1e2, "tyre_load": 1e-6}
# A state in motion: the body rising, the wheel falling, the coil at 1 A.
X_MOVING = np.array([0.01, -0.004, 0.3, -0.25, 0.2, 1.0])


def _random_states(rng, n):
    x = rng.normal(size=(n, 6)) * np.array([0.02, 0.01, 0.3, 0.5, 0.8, 1.0])
    x[:, 5] = rng.uniform(0.0, 3.0, n)
    return x


@pytest.mark.parametrize(
    "params",
    [
        CALIBRATED,  # n = 1 and alpha = 0: the Bouc-Wen state does not reach the force
        CALIBRATED.replace(damper=CALIBRATED.damper.replace(n=1.7, alpha=80.0, alpha1=20.0)),
        CALIBRATED.replace(damper=CALIBRATED.damper.replace(n=0.6, alpha=80.0)),
    ],
    ids=["calibrated", "n=1.7", "n=0.6"],
)
def test_casadi_model_equals_the_jax_plant(params):
    rng = np.random.default_rng(7)
    x = _random_states(rng, 64)
    x[:4, 4] = 0.0  # z = 0: the guarded power of n != 1
    u = rng.uniform(-1.0, 4.0, 64)  # commands beyond the limits: the clip
    road = rng.normal(size=64) * 0.01
    plant = QuarterCar()
    ref = jax.vmap(plant.rhs, in_axes=(0, 0, 0, None))(
        jnp.asarray(x), jnp.asarray(u), jnp.asarray(road), params
    )
    f = casadi_rhs(params)
    mine = np.asarray(f.map(64)(x.T, u, road)).T
    assert_allclose(mine, ref, rtol=1e-12)

    sig = jax.vmap(plant.signals, in_axes=(0, 0, 0, None))(
        jnp.asarray(x), ref, jnp.asarray(road), params
    )
    y = np.asarray(casadi_outputs(params).map(64)(x.T, road)).T
    for i, name in enumerate(("body_acc", "suspension_travel", "tyre_load")):
        assert_allclose(y[:, i], sig[name], rtol=1e-12, err_msg=name)

    # finite derivatives at z = 0 for every exponent
    jac = f.jacobian()
    j0 = np.asarray(jac(x[0], u[0], road[0], f(x[0], u[0], road[0]))[0])
    assert np.all(np.isfinite(j0))


def _jax_rollout(params, dt):
    """``(x0, us (N,), roads (N+1,)) -> xs (N+1, 6)``: RK4 at ``dt``, the road linear."""
    rhs = QuarterCar().rhs

    def step(x, inp):
        u, r_a, r_b = inp
        r_h = 0.5 * (r_a + r_b)
        k1 = rhs(x, u, r_a, params)
        k2 = rhs(x + dt / 2 * k1, u, r_h, params)
        k3 = rhs(x + dt / 2 * k2, u, r_h, params)
        k4 = rhs(x + dt * k3, u, r_b, params)
        xn = x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        return xn, xn

    @jax.jit
    def rollout(x0, us, roads):
        _, xs = jax.lax.scan(step, x0, (us, roads[:-1], roads[1:]))
        return jnp.concatenate([x0[None], xs])

    return rollout


def _cost(params, weights, rho, xs, us, roads):
    """design.objective's J over k = 1..N on the predicted states, plus rho mean u^2."""
    plant = QuarterCar()
    x, r = xs[1:], roads[1:]
    xdot = jax.vmap(plant.rhs, in_axes=(0, None, 0, None))(x, 0.0, r, params)
    sig = jax.vmap(plant.signals, in_axes=(0, 0, 0, None))(x, xdot, r, params)
    total = sum(w * jnp.mean(sig[name] ** 2) for name, w in weights.items())
    return total + rho * jnp.mean(us**2)


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt", "fatrop"])
def test_first_solve_respects_the_bounds_and_beats_feasible_alternatives(solver):
    ctrl = nonlinear_mpc(QuarterCar(), CALIBRATED, weights=ALL_WEIGHTS, preview=True, solver=solver)
    n, dt = ctrl.horizon, ctrl.dt
    ahead = 0.004 * np.sin(2 * np.pi * 3.0 * dt * np.arange(1, n + 1))  # a 3 Hz preview
    obs, ctx = StateObs(X_MOVING, np.asarray(0.0)), ControlContext(0.0, ahead)
    state = ctrl.init(QuarterCar(), CALIBRATED)
    state, u = ctrl.step(state, obs, ctx)
    stats = ctrl.stats(state)
    assert set(stats) == {"fallbacks", "solves", "mean_iterations"}
    assert stats["fallbacks"] == 0 and stats["solves"] == 1 and stats["mean_iterations"] >= 1
    xs_nlp, us = ctrl.unpack(state.solution)
    i_min, i_max = float(CALIBRATED.damper.i_min), float(CALIBRATED.damper.i_max)
    assert np.all(us >= i_min - 1e-9) and np.all(us <= i_max + 1e-9)
    assert u == pytest.approx(float(np.clip(us[0], i_min, i_max)), abs=0.0)
    assert_allclose(xs_nlp[0], X_MOVING, atol=1e-9)

    roads = np.concatenate([[0.0], ahead])
    rollout = _jax_rollout(CALIBRATED, dt)
    us_c = np.clip(us, i_min, i_max)
    xs_jax = np.asarray(rollout(jnp.asarray(X_MOVING), jnp.asarray(us_c), jnp.asarray(roads)))
    # the multiple-shooting solution is a trajectory of the plant
    scale = np.maximum(np.max(np.abs(xs_jax), axis=0), 1e-3)
    assert np.max(np.abs(xs_nlp - xs_jax) / scale) < 1e-6

    @jax.jit
    def cost(seq):
        xs = rollout(jnp.asarray(X_MOVING), seq, jnp.asarray(roads))
        return _cost(CALIBRATED, ALL_WEIGHTS, ctrl.current_weight, xs, seq, jnp.asarray(roads))

    j_opt = float(cost(jnp.asarray(us_c)))
    rng = np.random.default_rng(3)
    alternatives = [np.full(n, c) for c in (i_min, 0.5, 1.5, i_max)]
    alternatives += [rng.uniform(i_min, i_max, n) for _ in range(8)]
    alternatives += [np.where(rng.random(n) < 0.5, i_min, i_max) for _ in range(4)]
    for k in range(n):  # one command moved, the rest as solved
        for d in (-0.1, 0.1):
            alt = us_c.copy()
            alt[k] = np.clip(alt[k] + d, i_min, i_max)
            alternatives.append(alt)
    costs = np.asarray(jax.vmap(cost)(jnp.asarray(np.array(alternatives))))
    # the SQP ends on the bounds; the interior-point solvers a barrier's width inside
    slack = (1e-9 if solver == "sqpmethod" else 1e-6) * (1.0 + j_opt)
    assert np.all(j_opt <= costs + slack), (j_opt, costs.min())
    assert j_opt < np.max(costs)  # the command matters on this state


def _road(seed, duration):
    return iso8608_white_noise(
        jax.random.PRNGKey(seed), CALIBRATED_GD, kmh_to_ms(20.0), duration + 0.01, 1 / 2000
    )


def test_closed_loop_is_finite_and_more_comfortable_than_the_passive_damper():
    """1 s on the calibrated ISO 8608 road at 20 km/h, comfort weights: mean square body
    acceleration below that of the damper at 0 A (measured 0.1496 against 0.1558
    (m/s^2)^2 on seed 1)."""
    plant, p, road = QuarterCar(), CALIBRATED, _road(1, 1.0)
    passive = simulate_host(plant, p, Passive(current=0.0), road, 1.0)
    ctrl = nonlinear_mpc(plant, p, weights={"body_acc": 1.0})
    run = simulate_host(plant, p, ctrl, road, 1.0, observer=FullStateObserver())
    tr = run.trajectory
    assert np.all(np.isfinite(np.asarray(tr.states)))
    cur = np.asarray(tr.commands)
    assert cur.min() >= 0.0 and cur.max() <= 3.0
    assert run.stats["fallbacks"] == 0 and run.stats["solves"] == 400
    assert 1.0 <= run.stats["mean_iterations"] <= 10.0
    ms = float(np.mean(np.asarray(tr.signals["body_acc"]) ** 2))
    ms0 = float(np.mean(np.asarray(passive.trajectory.signals["body_acc"]) ** 2))
    assert ms < 0.99 * ms0, (ms, ms0)
    assert run.step_time_s.shape == (400,) and np.all(run.step_time_s > 0)


@pytest.mark.parametrize("solver", ["sqpmethod", "ipopt"])
def test_a_failing_solver_falls_back_to_the_skyhook_law(solver):
    """max_iter = 0 stops every solve at its limit: each step must give the sky-hook
    current of eq. (4) on the measured state, never NaN, and count the fallback."""
    plant, p, road = QuarterCar(), CALIBRATED, _road(2, 0.1)
    ctrl = nonlinear_mpc(plant, p, weights=ALL_WEIGHTS, solver=solver, max_iter=0)
    x0 = X_MOVING + np.array([float(road(0.0)), float(road(0.0)), 0, 0, 0, 0])
    run = simulate_host(plant, p, ctrl, road, 0.1, observer=FullStateObserver(), x0=x0)
    xs, cur = np.asarray(run.trajectory.states), np.asarray(run.trajectory.commands)
    assert np.all(np.isfinite(cur))
    v_s, v_u = xs[:, 2], xs[:, 3]
    assert_allclose(cur, np.where(v_s * (v_s - v_u) >= 0.0, 3.0, 0.0))
    assert run.stats["fallbacks"] == run.stats["solves"] == 40


def test_a_non_finite_measurement_falls_back_without_calling_the_solver():
    ctrl = NonlinearMPC(weights={"body_acc": 1.0}, horizon=4)
    state = ctrl.init(QuarterCar(), CALIBRATED)
    x = X_MOVING.copy()
    x[2] = np.nan
    state, u = ctrl.step(state, StateObs(x, np.asarray(0.0)), ControlContext(0.0, np.zeros(0)))
    assert np.isfinite(u) and u in (0.0, 3.0)
    assert ctrl.stats(state)["fallbacks"] == 1
    # the next, finite, step solves again from a cold start
    obs = StateObs(X_MOVING, np.asarray(0.0))
    state, u = ctrl.step(state, obs, ControlContext(0.0, np.zeros(0)))
    assert ctrl.stats(state)["fallbacks"] == 1 and state.warm and 0.0 <= u <= 3.0


@pytest.mark.skipif(shutil.which("gcc") is None, reason="jit needs a C compiler (gcc)")
def test_jit_compiled_functions_give_the_same_solve():
    """CasADi's jit (gcc) changes how the functions run, not what they compute."""
    sols = []
    for jit in (False, True):
        ctrl = NonlinearMPC(weights=ALL_WEIGHTS, horizon=3, jit=jit)
        state = ctrl.init(QuarterCar(), CALIBRATED)
        obs, ctx = StateObs(X_MOVING, np.asarray(0.0)), ControlContext(0.0, np.zeros(0))
        state, _ = ctrl.step(state, obs, ctx)
        sols.append(state.solution)
    assert_allclose(sols[1], sols[0], rtol=1e-9, atol=1e-12)


def test_settings_and_preview_steps():
    ctrl = NonlinearMPC(weights={"tyre_load": 1e-6}, horizon=7, control_rate_hz=200.0)
    assert ctrl.preview_steps == 0 and ctrl.dt == pytest.approx(5e-3)
    assert NonlinearMPC(weights={"body_acc": 1}, horizon=7, preview=True).preview_steps == 7
    assert ctrl.observation == "state" and ctrl.hessian_used == "gauss-newton"
    assert NonlinearMPC(weights={"body_acc": 1}, solver="ipopt").hessian_used == "exact"
    with pytest.raises(TypeError):
        ctrl.weights["body_acc"] = 2.0  # immutable


def test_interval_steps_stretch_the_horizon_and_read_the_preview_at_interval_ends():
    ctrl = NonlinearMPC(weights={"body_acc": 1.0}, horizon=4, interval_steps=3, preview=True)
    assert ctrl.dt == pytest.approx(3 / 400) and ctrl.preview_steps == 12
    x = np.zeros(6)
    preview = np.arange(1, 13) * 1e-3  # road at t + k / 400, k = 1..12
    p = ctrl.parameters(StateObs(x, np.asarray(0.0)), ControlContext(0.0, preview))
    # p = [x, r_0, r_1..r_4] with r_j at t + 3 j / 400
    assert_allclose(p[6:], np.r_[0.0, preview[[2, 5, 8, 11]]], rtol=0, atol=0)


@pytest.mark.parametrize(
    ("settings", "match"),
    [
        ({"weights": {"body_acc": 1.0}, "horizon": 0}, r"NonlinearMPC\.horizon = 0 must be"),
        ({"weights": {"body_acc": 1.0}, "horizon": 2.5}, r"horizon = 2\.5 must be an integer"),
        ({"weights": {"body_acc": 1.0}, "horizon": True}, r"horizon = True must be"),
        ({"weights": {"body_acc": -1.0}}, r"body_acc = -1\.0 must be a finite number >= 0"),
        ({"weights": {"pitch_acc": 1.0}}, r"'pitch_acc' names no output; allowed: body_acc"),
        ({"weights": {"body_acc": 0.0}}, r"every weight is zero"),
        ({"weights": {"body_acc": 1.0}, "current_weight": -1e-3}, r"current_weight = -0\.001"),
        ({"weights": {"body_acc": 1.0}, "control_rate_hz": 0}, r"control_rate_hz = 0 must"),
        ({"weights": {"body_acc": 1.0}, "substeps": 0}, r"substeps = 0 must be"),
        ({"weights": {"body_acc": 1.0}, "interval_steps": 0}, r"interval_steps = 0 must be"),
        ({"weights": {"body_acc": 1.0}, "solver": "snopt"}, r"solver = 'snopt'; allowed"),
        ({"weights": {"body_acc": 1.0}, "qpsol": "gurobi"}, r"qpsol = 'gurobi'; allowed"),
        (
            {"weights": {"body_acc": 1.0}, "solver": "fatrop", "hessian": "gauss-newton"},
            r"not available with solver = 'fatrop'",
        ),
        ({"weights": {"body_acc": 1.0}, "preview": 1}, r"preview = 1 must be True or False"),
    ],
)
def test_bad_settings_are_named(settings, match):
    with pytest.raises(ParameterError, match=match):
        NonlinearMPC(**settings)


def test_other_plants_and_unknown_settings_are_refused():
    with pytest.raises(ParameterError, match="quarter car only; got the plant FullVehicle"):
        nonlinear_mpc(FullVehicle(), CALIBRATED, weights={"body_acc": 1.0})
    with pytest.raises(ParameterError, match="quarter car only; got the plant FullVehicle"):
        NonlinearMPC(weights={"body_acc": 1.0}).init(FullVehicle(), CALIBRATED)
    with pytest.raises(ParameterError, match=r"unknown setting\(s\) horizn; allowed: weights"):
        nonlinear_mpc(QuarterCar(), CALIBRATED, weights={"body_acc": 1.0}, horizn=10)
    with pytest.raises(ParameterError, match="params is a dict; give QuarterCarParams"):
        nonlinear_mpc(QuarterCar(), {}, weights={"body_acc": 1.0})
