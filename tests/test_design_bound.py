"""Offline optimal bound (design.bound): the command player in the simulator, the CasADi copy
of the quarter car against the JAX model, the two independent bound methods against each
other and against causal controllers on the same road, the JAX gradient against finite
differences, and input checks.

Short runs (1 s of ISO class B road at 20 km/h) keep the file fast; the 20 s figures are
measured outside the suite.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from design.bound import (
    BOUND_OUTPUTS,
    CommandSequence,
    bound_casadi,
    bound_jax,
    sequence_cost,
    stage_roads,
    symbolic_period,
    symbolic_rhs,
)
from design.objective import objective
from tests.conftest import assert_allclose
from workbench.controllers import Passive, SkyHook
from workbench.full_vehicle import FullVehicle
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar
from workbench.roads import iso8608_white_noise, kmh_to_ms
from workbench.simulate import simulate
from workbench.validate import ParameterError

PLANT = QuarterCar()
DURATION = 1.0  # s: 400 control periods
COMFORT = {"body_acc": 1.0}
SEEDS = (3, 4)


def _road(seed: int, duration: float = DURATION):
    # As the benchmark: calibrated class B road, 20 km/h, sampled at the RK4 rate.
    return iso8608_white_noise(
        jax.random.PRNGKey(seed), CALIBRATED_GD, kmh_to_ms(20.0), duration + 2 / 2000, 1 / 2000
    )


def _cost(controller, road, weights=COMFORT) -> float:
    traj = simulate(PLANT, CALIBRATED, controller, road, DURATION)
    return float(objective(traj.signals, weights))


@pytest.fixture(scope="module")
def bounds():
    """Both bounds on each seed's road (computed once for the tests that compare them)."""
    out = {}
    for seed in SEEDS:
        road = _road(seed)
        out[seed] = (
            road,
            bound_jax(PLANT, CALIBRATED, road, DURATION, COMFORT),
            bound_casadi(PLANT, CALIBRATED, road, DURATION, COMFORT),
        )
    return out


# --------------------------------------------------------------------------- CommandSequence


def test_constant_sequence_reproduces_a_passive_run_exactly():
    road = _road(0)
    ref = simulate(PLANT, CALIBRATED, Passive(1.7), road, DURATION)
    n = ref.t.shape[0]
    run = simulate(PLANT, CALIBRATED, CommandSequence(jnp.full(n, 1.7)), road, DURATION)
    np.testing.assert_array_equal(run.commands, ref.commands)
    np.testing.assert_array_equal(run.states, ref.states)
    for name in ("body_acc", "suspension_travel", "tyre_load"):
        np.testing.assert_array_equal(run.signals[name], ref.signals[name])


def test_sequence_replays_a_skyhook_run():
    road = _road(1)
    ref = simulate(PLANT, CALIBRATED, SkyHook(), road, DURATION)
    assert 0 < float(jnp.mean(ref.commands)) < 3.0  # switches, not constant
    run = simulate(PLANT, CALIBRATED, CommandSequence(ref.commands), road, DURATION)
    np.testing.assert_array_equal(run.commands, ref.commands)
    np.testing.assert_array_equal(run.states, ref.states)
    assert _cost(CommandSequence(ref.commands), road) == _cost(SkyHook(), road)


def test_sequence_counts_periods_and_holds_its_last_entry():
    ctrl = CommandSequence([0.5, 1.0, 2.0])
    state = ctrl.init(PLANT, CALIBRATED)
    step = jax.jit(lambda s: ctrl.step(s, None, None))
    got = []
    for _ in range(5):
        state, u = step(state)
        got.append(float(u))
    assert got == [0.5, 1.0, 2.0, 2.0, 2.0]
    with pytest.raises(ParameterError, match="currents"):
        CommandSequence([0.5, 3.5])
    with pytest.raises(ParameterError, match="n_steps"):
        CommandSequence(1.0)


# --------------------------------------------------------------------------- CasADi model

# A damper with every term of eq. (1)-(3) active (the calibrated one has alpha = 0, so its
# Bouc-Wen state carries no force) and a non-unit exponent.
FULL_TERMS = CALIBRATED.replace(damper=CALIBRATED.damper.replace(alpha=900.0, alpha1=300.0, n=1.5))


@pytest.mark.parametrize("params", [CALIBRATED, FULL_TERMS], ids=["calibrated", "all-terms"])
def test_casadi_rhs_matches_the_jax_rhs(params):
    rng = np.random.default_rng(7)
    n = 200
    x = rng.normal(size=(n, 6)) * np.array([0.05, 0.02, 0.5, 1.0, 1.0, 1.5])
    x[:, 5] = rng.uniform(0.0, 3.0, n)
    u = rng.uniform(-1.0, 4.0, n)  # outside [i_min, i_max] too: the coil clips it
    r = rng.normal(size=n) * 0.02
    ref = np.asarray(jax.jit(jax.vmap(PLANT.rhs, in_axes=(0, 0, 0, None)))(x, u, r, params))
    got = np.asarray(symbolic_rhs(params).map(n)(x.T, u[None, :], r[None, :])).T
    scale = np.max(np.abs(ref), axis=0)  # per state entry: units differ
    assert_allclose(got / scale, ref / scale, rtol=1e-12, atol=1e-12)


def test_casadi_period_reproduces_the_simulated_states():
    # The multiple-shooting model is the simulator's discretisation: the period function
    # accumulated over a sky-hook run, with the road at the stage times, gives its states.
    road = _road(2)
    ref = simulate(PLANT, CALIBRATED, SkyHook(), road, DURATION)
    n = ref.t.shape[0]
    rs = stage_roads(road, n, 1 / 400, 5)
    # Same times, same interpolation; XLA may fuse the arithmetic differently (last bit).
    assert_allclose(rs[:, 0, 0], ref.signals["road"], rtol=1e-12, atol=1e-15)
    period = symbolic_period(CALIBRATED)
    states, commands = np.asarray(ref.states), np.asarray(ref.commands)
    roads = rs[:-1].reshape(n - 1, 15).T
    xs = np.asarray(period.mapaccum(n - 1)(states[0], commands[None, :-1], roads)).T
    ref_x = states[1:]
    scale = np.max(np.abs(ref_x), axis=0)
    assert_allclose(xs / scale, ref_x / scale, rtol=0.0, atol=1e-12)


# --------------------------------------------------------------------------- the bound


@pytest.mark.parametrize("seed", SEEDS)
def test_the_two_methods_agree(bounds, seed):
    _, bj, bc = bounds[seed]
    for b in (bj, bc):
        assert b.success, b.status
        assert b.currents.shape == (400,)
        assert np.all((b.currents >= 0.0) & (b.currents <= 3.0))
        # The solver's own J is the simulator's: both model the same loop.
        assert_allclose(b.solver_cost, b.cost, rtol=1e-6)
    assert abs(bj.cost - bc.cost) <= 0.02 * min(bj.cost, bc.cost)


@pytest.mark.parametrize("seed", SEEDS)
def test_the_bound_beats_passive_and_skyhook(bounds, seed):
    road, bj, bc = bounds[seed]
    others = {
        "passive 0 A": _cost(Passive(0.0), road),
        "passive 3 A": _cost(Passive(3.0), road),
        "sky-hook": _cost(SkyHook(), road),
    }
    for name, j in others.items():
        assert bj.cost <= j, name
        assert bc.cost <= j, name


def test_jax_gradient_matches_central_differences():
    road = _road(SEEDS[0])
    f = sequence_cost(PLANT, CALIBRATED, road, DURATION, COMFORT)
    u = np.random.default_rng(3).uniform(0.5, 2.5, 400)  # inside the box: no clip active
    _, g = f(u)
    assert g[-1] == 0.0  # the last command acts after the last control instant
    eps = 1e-3  # A
    for i in (0, 57, 211, 398):
        e = np.zeros_like(u)
        e[i] = eps
        fd = (f(u + e)[0] - f(u - e)[0]) / (2 * eps)
        assert_allclose(g[i], fd, rtol=1e-5, err_msg=f"entry {i}")


def test_casadi_cost_of_every_output_is_the_simulators():
    # J of the NLP (its own copy of the outputs) against J on the simulated signals, with
    # all three outputs weighed; the JAX method takes J from the simulator itself.
    road = _road(SEEDS[0])
    w = {"body_acc": 1.0, "suspension_travel": 1e2, "tyre_load": 1e-6}
    bc = bound_casadi(PLANT, CALIBRATED, road, DURATION, w)
    assert bc.success, bc.status
    assert_allclose(bc.solver_cost, bc.cost, rtol=1e-6)
    assert bc.cost <= min(_cost(SkyHook(), road, w), _cost(Passive(0.0), road, w))


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize("method", [bound_jax, bound_casadi])
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"weights": {"body_acc": -1.0}}, "must be a finite number >= 0"),
        ({"weights": {"wheel_hop": 1.0}}, "names no output"),
        ({"weights": {"body_acc": 0.0}}, "every weight is zero"),
        ({"duration_s": 0.0}, "duration_s"),
        ({"duration_s": -1.0}, "duration_s"),
        ({"duration_s": 1 / 400}, "at least 2"),
        ({"u0": np.ones(3)}, "u0"),
        ({"max_iter": 0}, "max_iter"),
        ({"tol": -1.0}, "tol"),
    ],
)
def test_bad_input_is_rejected(method, kwargs, match):
    options = dict(kwargs)
    duration = options.pop("duration_s", DURATION)
    weights = options.pop("weights", COMFORT)
    with pytest.raises(ParameterError, match=match):
        method(PLANT, CALIBRATED, _road(0), duration, weights, **options)


def test_only_the_quarter_car_and_its_outputs():
    assert BOUND_OUTPUTS == ("body_acc", "suspension_travel", "tyre_load")
    with pytest.raises(ParameterError, match="QuarterCar"):
        bound_jax(FullVehicle(), CALIBRATED, _road(0), DURATION, COMFORT)
    with pytest.raises(ParameterError, match="hessian"):
        bound_casadi(PLANT, CALIBRATED, _road(0), DURATION, COMFORT, hessian="bfgs")
    with pytest.raises(ParameterError, match="covers"):
        bound_casadi(PLANT, CALIBRATED, _road(0, 0.5), DURATION, COMFORT)
