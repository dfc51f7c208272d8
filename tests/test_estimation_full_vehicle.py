"""Full-vehicle Kalman filter: model against the plant, JAX twin against filterpy,
steady-state gain against scipy's DARE, RTS smoother against the batch solution,
accuracy against the paper's estimator, and bad input."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.signal

from estimation.baseline import PaperEstimator
from estimation.full_vehicle_kf import (
    I_BIAS_ACC,
    I_BIAS_ANGLE,
    I_ROAD,
    MEAS_NAMES,
    N_U,
    N_X,
    N_Z,
    KalmanObserver,
    filter_inputs,
    full_vehicle_kalman,
    measurement_noise_std,
    run_filterpy,
    run_scheduled,
    run_twin,
)
from estimation.kalman import (
    KalmanState,
    ReferenceKalman,
    kf_update,
    riccati_gains,
    rts_smooth,
    steady_state_gain,
)
from estimation.linear import DiscreteGaussianModel, LinearGaussianModel, discretize
from tests.conftest import assert_allclose
from workbench.attitude import MixedController
from workbench.damper import TABLE1_CORRECTED
from workbench.full_vehicle import (
    SECTION22_LINEAR,
    SUV_DEFAULT,
    FullVehicle,
    section22_damper,
)
from workbench.sensors import (
    Measurements,
    SensorSpec,
    digital_butterworth,
)
from workbench.simulate import TrueStateObserver, closed_loop
from workbench.tracks import four_wheel_road, make_track
from workbench.validate import ParameterError

VEH = SUV_DEFAULT.with_damper(SECTION22_LINEAR)
SPEC = SensorSpec()
DURATION = 10.0
# Bias levels of docs/estimation-full-vehicle.md (accelerometers 0.05 m/s^2, IMU
# acceleration 0.02 m/s^2, angles 0.05 deg), one fixed draw.
ACC_BIAS = np.array([0.041, -0.052, 0.018, -0.067])
IMU_BIAS = 0.02
ANGLE_BIAS = np.radians([0.05, -0.04])


def _iso_b(duration, seed=0):
    track = make_track("iso8608", road_class="B")
    return four_wheel_road(track, float(VEH.wheelbase), 20.0, duration, 5e-4, seed=seed)


@pytest.fixture(scope="module")
def kalman():
    return full_vehicle_kalman(VEH, SPEC, speed_kmh=20.0, gain_schedule_s=DURATION)


@pytest.fixture(scope="module")
def run_data():
    """10 s of the combined controller (true states) on ISO 8608 class B at 20 km/h, and
    the 11 sensor channels with noise and bias (fixed seeds)."""
    road = four_wheel_road(
        make_track("iso8608", road_class="B"), float(VEH.wheelbase), 20.0, DURATION, 5e-4, seed=3
    )
    plant = FullVehicle.for_params(VEH)
    traj = closed_loop(plant, VEH, MixedController.for_vehicle(VEH), road, duration_s=DURATION)
    sig = {k: np.asarray(v) for k, v in traj.signals.items()}
    true = np.concatenate(
        [
            sig["sprung_acc"],
            sig["wheel_acc"],
            np.stack([sig["body_acc"], sig["pitch"], sig["roll"]], axis=1),
        ],
        axis=1,
    )
    bias = np.concatenate([ACC_BIAS, ACC_BIAS, [IMU_BIAS], ANGLE_BIAS])
    rng = np.random.default_rng(7)
    ys = true + bias + measurement_noise_std(SPEC) * rng.standard_normal(true.shape)
    return sig, ys, np.asarray(traj.states)[:, 18:22]


def _v_rel(est, xs):
    xs = np.asarray(xs)
    return xs[:, 7:10] @ np.asarray(est.body_levers).T - xs[:, 10:14]


# -- model ---------------------------------------------------------------------------
@pytest.mark.parametrize("backend", ["numpy", "jax"])
def test_discretisation_against_scipy_and_the_ou_variance(kalman, backend):
    rng = np.random.default_rng(0)
    a = rng.standard_normal((5, 5)) - 2 * np.eye(5)
    b = rng.standard_normal((5, 2))
    L = rng.standard_normal((5, 3))
    w = L @ L.T
    dt = 0.01
    cont = LinearGaussianModel.from_matrices(a, b, np.eye(5), w, np.eye(1, 5), np.eye(1))
    disc = discretize(cont, dt, backend=backend)
    f, bd, q = (np.asarray(m) for m in (disc.F, disc.B, disc.Q))
    fz, bz, *_ = scipy.signal.cont2discrete((a, b, np.eye(5), np.zeros((5, 2))), dt, "zoh")
    assert_allclose(f, fz, rtol=1e-12, atol=1e-14)
    assert_allclose(bd, bz, rtol=1e-12, atol=1e-14)
    # Q = int_0^dt e^{As} W e^{A's} ds by composite Simpson on 2001 points
    s = np.linspace(0.0, dt, 2001)
    vals = np.array([scipy.linalg.expm(a * si) @ w @ scipy.linalg.expm(a * si).T for si in s])
    assert_allclose(q, scipy.integrate.simpson(vals, x=s, axis=0), rtol=1e-10, atol=1e-16)
    # The road block of the full-vehicle Q is the exact OU variance of eq. (12),
    # q (1 - e^{-2 a dt}) / (2 a), as workbench.roads.iso8608_white_noise samples it.
    v = 20.0 / 3.6
    pole = 2 * math.pi * 0.011 * v
    q_road = (2 * math.pi * 0.1) ** 2 * 64e-6 * v / 2
    dt = 1 / 400
    expect = q_road * (1 - math.exp(-2 * pole * dt)) / (2 * pole)
    q_diag = np.diag(np.asarray(kalman.model.Q)[I_ROAD, I_ROAD])
    assert_allclose(q_diag[:2], expect, rtol=1e-9)
    # rear: deviation from the previewed front road, same intensity, 1 Hz corner
    pole = 2 * math.pi * 1.0
    assert_allclose(q_diag[2:], q_road * (1 - math.exp(-2 * pole * dt)) / (2 * pole), rtol=1e-9)


def _plant_state(rng, current):
    x = np.zeros(22)
    x[0:7] = rng.normal(0, [0.01, 0.005, 0.005, 0.005, 0.005, 0.005, 0.005])
    x[7:14] = rng.normal(0, 0.1, 7)
    x[18:22] = current
    return x


def test_measurement_model_equals_the_sensor_model_of_the_plant(kalman):
    """H x + D u reproduces SensorSpec.true_channels of the nonlinear plant (accelerations
    from its rhs) for random states, currents and roads."""
    plant = FullVehicle.for_params(VEH)
    rng = np.random.default_rng(1)
    H, D = np.asarray(kalman.model.H), np.asarray(kalman.model.D)
    for _ in range(5):
        current = rng.uniform(0, 3, 4)
        x = _plant_state(rng, current)
        road = rng.normal(0, 0.003, 4)
        xdot = plant.rhs(jnp.asarray(x), jnp.asarray(current), jnp.asarray(road), VEH)
        want = np.asarray(SPEC.true_channels(plant, jnp.asarray(x), xdot, VEH))
        xk = np.zeros(N_X)
        xk[:14] = x[:14]
        xk[I_ROAD] = road
        u = np.asarray(kalman.known_input(jnp.asarray(xk), jnp.asarray(current)))
        assert_allclose(H @ xk + D @ u, want, rtol=1e-10, atol=1e-10 * np.abs(want).max())
    # biases add to their own channel only
    xb = np.zeros(N_X)
    xb[I_BIAS_ACC] = np.arange(1, 10)
    xb[I_BIAS_ANGLE] = [10, 11]
    assert_allclose(H @ xb, np.arange(1, 12), rtol=1e-14)


def test_one_step_prediction_equals_the_plant_flow(kalman):
    """At the nominal current the known input is zero and F is the exact flow of the
    nonlinear plant over one sample (RK4 with 200 substeps as reference)."""
    plant = FullVehicle.for_params(VEH)
    i_nom = 1.5  # middle of 0..3 A, the default nominal current
    rng = np.random.default_rng(2)
    dt = 1 / 400
    h = dt / 200

    @jax.jit
    def flow(x):
        def sub(x, _):
            f = lambda y: plant.rhs(y, jnp.full(4, i_nom), jnp.zeros(4), VEH)  # noqa: E731
            k1 = f(x)
            k2 = f(x + 0.5 * h * k1)
            k3 = f(x + 0.5 * h * k2)
            k4 = f(x + h * k3)
            return x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4), None

        return jax.lax.scan(sub, x, None, length=200)[0]

    F = np.asarray(kalman.model.F)
    for _ in range(3):
        x = _plant_state(rng, i_nom)
        xk = np.zeros(N_X)
        xk[:14] = x[:14]
        u = np.asarray(kalman.known_input(jnp.asarray(xk), jnp.full(4, i_nom)))
        assert_allclose(u, 0.0, atol=1e-12)
        want = np.asarray(flow(jnp.asarray(x)))[:14]
        assert_allclose((F @ xk)[:14], want, rtol=1e-9, atol=1e-11)


# -- done-when 1: the JAX twin equals filterpy ----------------------------------------
def test_jax_twin_equals_filterpy_step_by_step(kalman, run_data):
    _, ys, cur = run_data
    xf, pf = run_filterpy(kalman, ys, cur)
    xt, pt = (np.asarray(v) for v in run_twin(kalman, ys, cur))
    xs = np.asarray(run_scheduled(kalman, ys, cur))  # the in-loop filter (gain table)
    assert len(xf) == 4000  # 10 s at 400 Hz
    scale = np.abs(xf).max(axis=0) + 1e-300
    assert np.max(np.abs(xt - xf) / scale) < 1e-9
    assert np.max(np.abs(xs - xf) / scale) < 1e-9
    assert np.max(np.abs(pt - pf)) < 1e-9 * np.abs(pf).max()


# -- done-when 2: steady-state gain -----------------------------------------------------
def test_filterpy_gain_converges_to_the_dare_gain():
    """With Gauss-Markov biases (1 s) the filter reaches its steady state in a few
    thousand steps (the default random-walk biases make one mode, IMU roll bias vs road
    camber, take ~10^7 steps; docs/estimation-full-vehicle.md)."""
    est = full_vehicle_kalman(
        VEH, SPEC, speed_kmh=20.0, acc_bias_corr_s=1.0, angle_bias_corr_s=1.0, gain_schedule_s=0
    )
    K_dare, P_dare = steady_state_gain(est.model)
    F, H, Q, R = (np.asarray(m) for m in (est.model.F, est.model.H, est.model.Q, est.model.R))
    # P is the fixed point of the filter Riccati equation
    P_next = F @ (P_dare - P_dare @ H.T @ np.linalg.solve(H @ P_dare @ H.T + R, H @ P_dare)) @ F.T
    assert_allclose(P_next + Q, P_dare, rtol=1e-8, atol=1e-10 * np.abs(P_dare).max())
    kf = ReferenceKalman(est.model, est.x0, est.P0).kf
    z, u = np.zeros(N_Z), np.zeros(N_U)
    kf.update(z)
    for _ in range(12000):
        kf.predict(u=u)
        kf.update(z)
    assert np.linalg.norm(kf.K - K_dare) / np.linalg.norm(K_dare) < 1e-6
    # the JAX Riccati recursion gets there too
    ks, _ = jax.jit(riccati_gains, static_argnums=2)(est.model, est.P0, 12001)
    assert np.linalg.norm(np.asarray(ks[-1]) - K_dare) / np.linalg.norm(K_dare) < 1e-6


# -- smoother ---------------------------------------------------------------------------
def test_rts_smoother_with_inputs_equals_the_batch_solution():
    """On a small system with a known input the superposed filterpy RTS smoother equals
    the least-squares (MAP) solution of the whole batch."""
    rng = np.random.default_rng(4)
    F = np.array([[1.0, 0.01], [-0.2, 0.97]])
    B = np.array([[0.0], [0.01]])
    H = np.array([[1.0, 0.0]])
    Q = np.array([[1e-4, 2e-5], [2e-5, 4e-4]])
    R = np.array([[0.05]])
    m = DiscreteGaussianModel.from_matrices(F, B, Q, H, R, 1 / 400, D=np.zeros((1, 1)))
    n = 40
    us = rng.standard_normal((n, 1))
    zs = rng.standard_normal((n, 1)) * 0.3
    kf = ReferenceKalman(m, np.zeros(2), np.eye(2) * 0.1).kf
    xs, ps = np.zeros((n, 2)), np.zeros((n, 2, 2))
    for k in range(n):
        if k > 0:
            kf.predict(u=us[k - 1])
        kf.update(zs[k])
        xs[k], ps[k] = kf.x, kf.P
    x_s, _ = rts_smooth(m, xs, ps, us)
    # batch: minimise |x0|^2_P0^-1 + sum |x_k+1 - F x_k - B u_k|^2_Q^-1 + sum |z - H x|^2_R^-1
    rows, rhs = [], []
    wp0 = np.linalg.cholesky(np.linalg.inv(np.eye(2) * 0.1)).T
    wq = np.linalg.cholesky(np.linalg.inv(Q)).T
    wr = 1 / math.sqrt(0.05)
    for k in range(n):
        if k == 0:
            r = np.zeros((2, 2 * n))
            r[:, 0:2] = wp0
            rows.append(r)
            rhs.append(np.zeros(2))
        else:
            r = np.zeros((2, 2 * n))
            r[:, 2 * k : 2 * k + 2] = wq
            r[:, 2 * k - 2 : 2 * k] = -wq @ F
            rows.append(r)
            rhs.append(wq @ (B @ us[k - 1]))
        r = np.zeros((1, 2 * n))
        r[:, 2 * k : 2 * k + 2] = wr * H
        rows.append(r)
        rhs.append(wr * zs[k])
    sol = np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]
    assert_allclose(x_s, sol.reshape(n, 2), rtol=1e-8, atol=1e-10)


def test_rts_smoother_lowers_the_error_on_the_full_vehicle(kalman, run_data):
    sig, ys, cur = run_data
    xf, pf = run_filterpy(kalman, ys, cur)
    x_s, p_s = rts_smooth(kalman.model, xf, pf, filter_inputs(kalman, xf, cur))
    tail = slice(400, None)
    e_f = np.sqrt(np.mean((_v_rel(kalman, xf) - sig["relative_velocity"])[tail] ** 2))
    e_s = np.sqrt(np.mean((_v_rel(kalman, x_s) - sig["relative_velocity"])[tail] ** 2))
    assert e_s < 0.8 * e_f
    assert np.all(np.trace(p_s, axis1=1, axis2=2) <= np.trace(pf, axis1=1, axis2=2) + 1e-15)


# -- accuracy against the paper's estimator ----------------------------------------------
def test_kalman_halves_the_relative_velocity_error_of_the_paper_estimator(kalman, run_data):
    """Same samples (the baseline after its 100 Hz low-pass), ISO B at 20 km/h, after a
    2-s start: the damper relative-velocity error drops by more than half, and pitch and
    roll stay within the IMU's own error."""
    sig, ys, cur = run_data
    b, a = digital_butterworth(2, 100.0, 400.0)
    ylp = scipy.signal.lfilter(b, a, ys, axis=0)
    est = PaperEstimator()
    state = est.init(FullVehicle(), VEH)

    def step(s, y):
        s, o = est.step(s, Measurements(y[0:4], y[4:8], y[8], y[9], y[10]))
        return s, o.v_s - o.v_u

    v_base = np.asarray(jax.lax.scan(step, state, jnp.asarray(ylp))[1])
    xs = np.asarray(run_scheduled(kalman, ys, cur))
    tail = slice(800, None)
    err = lambda v: np.sqrt(np.mean((v - sig["relative_velocity"])[tail] ** 2))  # noqa: E731
    e_k, e_b = err(_v_rel(kalman, xs)), err(v_base)
    assert e_k < 0.5 * e_b, (e_k, e_b)
    for i, name in ((1, "pitch"), (2, "roll")):
        e_imu = np.sqrt(np.mean((ylp[tail, 8 + i] - sig[name][tail]) ** 2))
        e_kf = np.sqrt(np.mean((xs[tail, i] - sig[name][tail]) ** 2))
        assert e_kf < e_imu, (name, e_kf, e_imu)


def test_kalman_observer_in_the_closed_loop(kalman):
    """The observer runs inside the jitted loop, keeps its type through with_noise and
    feeds the combined controller estimates close to the truth."""
    obs = KalmanObserver(SPEC, kalman)
    assert isinstance(obs.with_noise(jax.random.PRNGKey(0), 10), KalmanObserver)
    road = four_wheel_road(
        make_track("iso8608", road_class="B"), float(VEH.wheelbase), 20.0, 4.0, 5e-4
    )
    plant = FullVehicle.for_params(VEH)
    ctrl = MixedController.for_vehicle(VEH)
    traj = closed_loop(plant, VEH, ctrl, road, duration_s=4.0, observer=obs)
    truth = closed_loop(plant, VEH, ctrl, road, duration_s=4.0, observer=TrueStateObserver())
    a = np.asarray(traj.signals["body_acc"])
    a0 = np.asarray(truth.signals["body_acc"])
    assert np.all(np.isfinite(a))
    assert abs(np.sqrt(np.mean(a**2)) / np.sqrt(np.mean(a0**2)) - 1) < 0.05


# -- done-when 6: bad input -------------------------------------------------------------
def test_wrong_measurement_size_is_rejected(kalman, run_data):
    _, ys, cur = run_data
    with pytest.raises(ParameterError, match=r"measurement vector has shape \(10,\).*\(11,\)"):
        kalman.step(kalman.init(None, None), jnp.zeros(10), jnp.zeros(4))
    with pytest.raises(ParameterError, match=r"measurement z has shape \(12,\)"):
        kf_update(kalman.model, KalmanState(jnp.zeros(N_X), jnp.eye(N_X)), jnp.zeros(12))
    with pytest.raises(ParameterError, match=r"measurements have shape \(4000, 9\)"):
        run_filterpy(kalman, ys[:, :9], cur)
    with pytest.raises(ParameterError, match="currents have shape"):
        run_twin(kalman, ys, cur[:-1])
    assert len(MEAS_NAMES) == N_Z


def _small_model(**over):
    base = dict(
        F=jnp.eye(2),
        B=jnp.zeros((2, 1)),
        H=jnp.eye(2),
        D=jnp.zeros((2, 1)),
        Q=jnp.eye(2) * 1e-3,
        R=jnp.eye(2) * 1e-2,
    )
    base.update(over)
    return DiscreteGaussianModel.from_matrices(dt=1 / 400, **base)


def test_q_and_r_must_be_symmetric_positive_semidefinite():
    _small_model()  # valid
    with pytest.raises(
        ParameterError, match=r"DiscreteGaussianModel.Q is not symmetric: entry \(0, 1\)"
    ):
        _small_model(Q=jnp.array([[1e-3, 1e-4], [0.0, 1e-3]]))
    with pytest.raises(
        ParameterError, match=r"DiscreteGaussianModel\.Q is not positive semi-definite"
    ):
        _small_model(Q=jnp.array([[1e-3, 0.0], [0.0, -1e-4]]))
    with pytest.raises(ParameterError, match=r"DiscreteGaussianModel\.R is not symmetric"):
        _small_model(R=jnp.array([[1.0, 0.5], [0.4, 1.0]]))
    with pytest.raises(
        ParameterError, match=r"DiscreteGaussianModel\.R is not positive semi-definite"
    ):
        _small_model(R=jnp.array([[1.0, 2.0], [2.0, 1.0]]))
    with pytest.raises(ParameterError, match=r"steady_state_gain: R must be positive definite"):
        steady_state_gain(_small_model(R=jnp.zeros((2, 2))))
    with pytest.raises(ParameterError, match=r"C has shape \(2, 3\); expected \(2, 2\)"):
        _small_model(H=jnp.zeros((2, 3)))


def test_sensor_rate_must_match_the_filter(kalman):
    fast = SensorSpec(rate_hz=800.0)
    with pytest.raises(ParameterError, match="discretised at rate_hz = 400 Hz but the sensors"):
        KalmanObserver(fast, kalman)
    # the loop refuses it too, before tracing
    obs = eqx.tree_at(lambda o: o.sensors, KalmanObserver(SPEC, kalman), fast)
    road = four_wheel_road(
        make_track("iso8608", road_class="B"), float(VEH.wheelbase), 20.0, 1.0, 5e-4
    )
    with pytest.raises(ParameterError, match="estimator rate_hz = 400 differs from sensor"):
        closed_loop(
            FullVehicle(), VEH, MixedController.for_vehicle(VEH), road, duration_s=1.0, observer=obs
        )


def test_builder_rejects_bad_settings():
    with pytest.raises(ParameterError, match="damper alpha = "):
        full_vehicle_kalman(SUV_DEFAULT.with_damper(TABLE1_CORRECTED), SPEC, speed_kmh=20.0)
    with pytest.raises(ParameterError, match="damper alpha1 = "):
        full_vehicle_kalman(SUV_DEFAULT.with_damper(section22_damper(0.5)), SPEC, speed_kmh=20.0)
    with pytest.raises(ParameterError, match="force_noise_n"):
        full_vehicle_kalman(VEH, SPEC, speed_kmh=20.0, force_noise_n=-1.0)
    with pytest.raises(ParameterError, match="road_class"):
        full_vehicle_kalman(VEH, SPEC, speed_kmh=20.0, road_class="Z")
    with pytest.raises(ParameterError, match="i_nominal_a"):
        full_vehicle_kalman(VEH, SPEC, speed_kmh=20.0, i_nominal_a=4.0)
