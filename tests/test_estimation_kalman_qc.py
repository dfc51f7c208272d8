"""Quarter-car Kalman estimator (estimation issue, Done-when 1-3 and 6, quarter-car scope).

References: the nonlinear plant itself (Jacobian of ``QuarterCar.rhs`` by forward
differentiation), filterpy's ``KalmanFilter`` (the reference the JAX twin must equal),
``scipy.linalg.solve_discrete_are`` (steady-state gain), the simulated truth.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from estimation.baseline import QuarterCarBaseline
from estimation.evaluate import (
    estimation_errors,
    replay_batch,
    replay_observer,
    run_observed_batch,
)
from estimation.kalman import ReferenceKalman, kf_update, steady_state_gain
from estimation.kalman_qc import (
    QuarterCarKalman,
    filterpy_reference_run,
    quarter_car_kalman,
    quarter_car_model,
)
from tests.conftest import assert_allclose
from workbench.controllers import SkyHook
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar
from workbench.roads import SampledRoad, iso8608_white_noise
from workbench.sensors import QuarterCarSensors
from workbench.simulate import simulate
from workbench.validate import ParameterError

SPEED = 20.0 / 3.6  # m/s, B-level road at 20 km/h (section 4.4)


def _road(seed: int, duration: float) -> SampledRoad:
    return iso8608_white_noise(
        jax.random.PRNGKey(seed), CALIBRATED_GD, SPEED, duration + 0.01, 1.0 / 2000.0
    )


def _x0(road):
    return (
        QuarterCar().initial_state(CALIBRATED).at[0].set(road.values[0]).at[1].set(road.values[0])
    )


@pytest.mark.parametrize(("nominal", "current"), [(0.0, 0.0), (0.0, 2.5), (1.5, 0.7)])
def test_filter_mechanics_equal_the_plant_jacobian(nominal, current):
    """A(I_n) + B dF/ds at current I equals d(rhs)/dx of the plant, in relative coordinates."""
    sensors = QuarterCarSensors()
    m = quarter_car_model(
        CALIBRATED, sensors, road_gd=CALIBRATED_GD, speed=SPEED, nominal_current=nominal
    )
    plant = QuarterCar()
    x = jnp.zeros(6).at[5].set(current)
    jac = np.asarray(jax.jacfwd(lambda x: plant.rhs(x, current, 0.0, CALIBRATED))(x))
    jr = np.asarray(jax.jacfwd(lambda r: plant.rhs(x, current, r, CALIBRATED))(0.0))
    d = CALIBRATED.damper
    di = current - nominal
    a = np.asarray(m.A)
    b = np.asarray(m.B)[:, 0]
    # dF/d[x_rel, x_tyre, v_s, v_u] of the input dF = c1 dI v_rel + k1 dI x_rel
    dfds = np.array([d.k1 * di, 0.0, d.c1 * di, -d.c1 * di])
    for row, plant_row in ((2, 2), (3, 3)):
        # z_s = z_r + x_tyre + x_rel, z_u = z_r + x_tyre
        ref = np.array(
            [
                jac[plant_row, 0],
                jac[plant_row, 0] + jac[plant_row, 1],
                jac[plant_row, 2],
                jac[plant_row, 3],
            ]
        )
        assert_allclose(a[row, :4] + b[row] * dfds, ref, rtol=1e-12, atol=1e-9)
        # translation invariance: the road enters only through x_tyre
        assert_allclose(jac[plant_row, 0] + jac[plant_row, 1] + jr[plant_row], 0.0, atol=1e-8)
    assert a[0, 2] == 1.0 and a[0, 3] == -1.0 and a[1, 3] == 1.0


@pytest.fixture(scope="module")
def loop10():
    """10 s of sky-hook fed by the full-covariance Kalman twin, ISO B at 20 km/h."""
    sensors = QuarterCarSensors(seed=11)
    kf = quarter_car_kalman(CALIBRATED, sensors, road_gd=CALIBRATED_GD, speed=SPEED, mode="full")
    road = _road(3, 10.0)
    key = jax.random.PRNGKey(0)
    tr = simulate(
        QuarterCar(), CALIBRATED, SkyHook(), road, 10.0, x0=_x0(road), observer=kf, key=key
    )
    obs, info = replay_observer(kf, QuarterCar(), CALIBRATED, tr, road, key, 1.0 / 400.0)
    return kf, tr, obs, info


def test_replay_reproduces_the_estimates_the_controller_saw(loop10):
    _, tr, obs, _ = loop10
    _, u = jax.vmap(lambda o: SkyHook().step((), o, None))(obs)
    assert np.array_equal(np.asarray(u), np.asarray(tr.commands))
    assert 0.2 < float(np.mean(np.asarray(tr.commands) > 0)) < 0.8  # the input dF is exercised


def test_jax_twin_equals_filterpy_step_by_step(loop10):
    """Done-when 1 (quarter car): same posteriors as filterpy to 1e-9 over 10 s (4000 steps)."""
    kf, _, _, info = loop10
    xs, ps, us = filterpy_reference_run(kf, info["y"], info["current"])
    xj, pj, uj = (np.asarray(info[k]) for k in ("x_post", "P_post", "u"))
    x_scale = np.abs(xs).max(axis=0)  # each state against its own range
    assert_allclose(xj / x_scale, xs / x_scale, rtol=0.0, atol=1e-9)
    d = np.sqrt(np.einsum("kii->ki", ps))
    scale = np.outer(d.max(axis=0), d.max(axis=0))
    assert np.max(np.abs(pj - ps) / scale) < 1e-9
    assert_allclose(uj, us, rtol=1e-9, atol=1e-9 * np.abs(us).max())
    assert np.abs(us).max() > 10.0  # N: the damper input is not trivially zero


def test_filterpy_gain_converges_to_the_dare_gain():
    """Done-when 2 (quarter car): filterpy's gain after 30 s equals the DARE gain to 1e-6."""
    kf = quarter_car_kalman(CALIBRATED, QuarterCarSensors(), road_gd=CALIBRATED_GD, speed=SPEED)
    ref = ReferenceKalman(kf.model, np.asarray(kf.x0), np.asarray(kf.P0))
    z = np.zeros(kf.model.n_outputs)
    for _ in range(30 * 400):
        ref.update(z)
        ref.predict(0.0)
    k_dare, p_dare = steady_state_gain(kf.model)
    k_fp = ref.K
    assert np.max(np.abs(k_fp - k_dare)) <= 1e-6 * np.abs(k_dare).max()
    col = np.abs(k_dare).max(axis=0)  # each measurement's gains against their own range
    assert_allclose(k_fp / col, k_dare / col, rtol=0.0, atol=1e-6)
    # and the DARE solution is the prior covariance filterpy reaches
    assert np.max(np.abs(ref.P - p_dare)) <= 1e-6 * np.abs(p_dare).max()
    assert_allclose(np.asarray(kf.gain), k_dare, rtol=1e-12)


def test_filter_is_consistent_on_the_passive_quarter_car():
    """With the damper at 0 A the plant is the filter's model: errors match its covariance."""
    sensors = QuarterCarSensors(seed=21)
    kf = quarter_car_kalman(CALIBRATED, sensors, road_gd=CALIBRATED_GD, speed=SPEED, mode="full")
    road = _road(5, 20.0)
    tr = simulate(QuarterCar(), CALIBRATED, SkyHook(0.0, 0.0), road, 20.0, x0=_x0(road))
    _, info = replay_observer(
        kf, QuarterCar(), CALIBRATED, tr, road, jax.random.PRNGKey(0), 1.0 / 400.0
    )
    st = np.asarray(tr.states)
    xs, ps = np.asarray(info["x_post"]), np.asarray(info["P_post"])
    skip = 2 * 400
    z_r = np.asarray(road(jnp.asarray(tr.t)))
    truth = {0: st[:, 0] - st[:, 1], 1: st[:, 1] - z_r, 2: st[:, 2], 3: st[:, 3]}
    for i, true in truth.items():
        err = np.sqrt(np.mean((xs[skip:, i] - true[skip:]) ** 2))
        pred = np.sqrt(np.mean(ps[skip:, i, i]))
        assert 0.5 < err / pred < 1.5, (i, err, pred)
    v_rel_err = (xs[skip:, 2] - xs[skip:, 3]) - (st[skip:, 2] - st[skip:, 3])
    v_rel_pred = np.sqrt(np.mean(ps[skip:, 2, 2] + ps[skip:, 3, 3] - 2 * ps[skip:, 2, 3]))
    assert 0.5 < np.sqrt(np.mean(v_rel_err**2)) / v_rel_pred < 1.5
    # the biases are found: within 4 predicted standard deviations at the end
    bias = np.asarray(sensors.accel.bias)
    for i, b in ((4, bias[0]), (5, bias[1])):
        assert abs(xs[-1, i] - b) < 4 * np.sqrt(ps[-1, i, i]), (i, xs[-1, i], b)


def test_kalman_halves_the_baseline_relative_velocity_error_on_iso_b():
    """Done-when 3 (quarter car): >= 50 % lower RMS damper relative-velocity error, ISO B 20 km/h.

    Two road seeds, 20 s each, sky-hook on the true states; both estimators see the
    same sensor noise; first 2 s left out.
    """
    sensors = QuarterCarSensors()
    kf = quarter_car_kalman(CALIBRATED, sensors, road_gd=CALIBRATED_GD, speed=SPEED)
    base = QuarterCarBaseline.build(sensors)
    roads = SampledRoad(jnp.stack([_road(s, 20.0).values for s in (0, 1)]), 1.0 / 2000.0)
    seeds = np.array([1000, 1001])
    tr = run_observed_batch(CALIBRATED, SkyHook(), roads, seeds, 20.0)
    ok, _ = replay_batch(kf, CALIBRATED, tr, roads, seeds)
    ob, _ = replay_batch(base, CALIBRATED, tr, roads, seeds)
    for i in range(2):
        pick = lambda o, i=i: jax.tree_util.tree_map(lambda a: a[i], o)  # noqa: E731
        ek = estimation_errors(pick(ok), tr.states[i], skip=800)
        eb = estimation_errors(pick(ob), tr.states[i], skip=800)
        assert ek["rms_err_relative_velocity"] <= 0.5 * eb["rms_err_relative_velocity"], (ek, eb)
        # and the Kalman relative-velocity error is a few % of the signal
        assert ek["rel_err_relative_velocity"] < 0.05


def test_wrong_measurement_size_is_rejected():
    kf = quarter_car_kalman(CALIBRATED, QuarterCarSensors(), road_gd=CALIBRATED_GD, speed=SPEED)
    with pytest.raises(
        ParameterError,
        match=r"measurement z has shape \(3,\); the filter expects"
        r" a vector of 2 entries, shape \(2,\)",
    ):
        kf_update(kf.model, kf.init().kf, jnp.zeros(3))
    ref = ReferenceKalman(kf.model, np.asarray(kf.x0), np.asarray(kf.P0))
    with pytest.raises(ParameterError, match=r"ReferenceKalman.update: measurement z has shape"):
        ref.update(np.zeros(1))
    with pytest.raises(ParameterError, match=r"input u has shape \(2,\); expected \(1,\)"):
        ref.predict(np.zeros(2))
    # a filter built without the travel sensor cannot run on sensors that have one
    with pytest.raises(ParameterError, match=r"model has 2 measurements but the sensors give 3"):
        QuarterCarKalman(
            model=kf.model,
            sensors=QuarterCarSensors(travel_sensor=True),
            damper=kf.damper,
            nominal_current=0.0,
            x0=kf.x0,
            P0=kf.P0,
            acc_rows=kf.acc_rows,
            acc_input=kf.acc_input,
            gain=kf.gain,
            step_matrix=kf.step_matrix,
            mode="steady",
        )


def test_sensor_rate_mismatch_is_rejected():
    with pytest.raises(
        ParameterError,
        match=r"sensors.rate_hz = 500 Hz does not match the filter, "
        r"discretised at 400 Hz; allowed: 400 Hz",
    ):
        kf = quarter_car_kalman(
            CALIBRATED, QuarterCarSensors(), road_gd=CALIBRATED_GD, speed=SPEED, rate_hz=400.0
        )
        QuarterCarKalman(
            model=kf.model,
            sensors=QuarterCarSensors(rate_hz=500.0),
            damper=kf.damper,
            nominal_current=0.0,
            x0=kf.x0,
            P0=kf.P0,
            acc_rows=kf.acc_rows,
            acc_input=kf.acc_input,
            gain=kf.gain,
            step_matrix=kf.step_matrix,
            mode="steady",
        )
    with pytest.raises(ParameterError, match=r"sensors.rate_hz = 400 Hz does not match the filter"):
        quarter_car_kalman(
            CALIBRATED, QuarterCarSensors(), road_gd=CALIBRATED_GD, speed=SPEED, rate_hz=1000.0
        )
    kf = quarter_car_kalman(CALIBRATED, QuarterCarSensors(), road_gd=CALIBRATED_GD, speed=SPEED)
    roads = SampledRoad(_road(0, 1.0).values[None], 1.0 / 2000.0)
    with pytest.raises(
        ParameterError,
        match=r"observer sensor rate 400 Hz does not match "
        r"control_rate_hz = 1000 Hz",
    ):
        run_observed_batch(
            CALIBRATED, SkyHook(), roads, [0], 1.0, observer=kf, control_rate_hz=1000.0
        )


def test_bad_gain_mode_is_rejected():
    with pytest.raises(
        ParameterError, match=r"mode = 'fast' is not allowed; allowed: steady, full"
    ):
        quarter_car_kalman(
            CALIBRATED, QuarterCarSensors(), road_gd=CALIBRATED_GD, speed=SPEED, mode="fast"
        )
