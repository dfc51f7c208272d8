"""Sensor chain (section 5.1) on both plants and the paper's velocity estimator (section 3.1)."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from estimation.baseline import PaperEstimator, SensorObserver, band_integrator_coefficients
from tests.conftest import assert_allclose
from workbench.attitude import CornerSkyHook, MixedController
from workbench.full_vehicle import PASSIVE_DAMPER_1800, SUV_DEFAULT, FullVehicle
from workbench.sensors import (
    Measurements,
    QuarterCarSensors,
    SensorSpec,
    digital_butterworth,
    iir_step,
    noise_table,
)
from workbench.simulate import HeldController, check_rates, closed_loop
from workbench.validate import ParameterError


def _filter(b, a, x):
    def step(z, xi):
        z, y = iir_step(b, a, z, xi)
        return z, y

    _, y = jax.lax.scan(step, jnp.zeros((len(a) - 1, x.shape[1])), jnp.asarray(x))
    return np.asarray(y)


def test_lowpass_matches_scipy_lfilter(key):
    x = np.asarray(jax.random.normal(key, (2000, 11)))
    b, a = digital_butterworth(2, 100.0, 400.0)
    assert_allclose(_filter(b, a, x), scipy.signal.lfilter(b, a, x, axis=0), rtol=1e-10, atol=1e-12)
    # -3 dB at the 100 Hz cut-off (Butterworth), unit gain at DC
    _, h = scipy.signal.freqz(b, a, worN=[0.0, 100.0], fs=400.0)
    assert_allclose(np.abs(h), [1.0, 1 / math.sqrt(2)], rtol=1e-9)


def test_band_integrator_integrates_and_rejects_bias():
    fs, f0 = 400.0, 1.2
    t = np.arange(int(40 * fs)) / fs
    acc = 2 * np.pi * f0 * np.cos(2 * np.pi * f0 * t) + 0.3  # v = sin(2 pi f0 t), plus a bias
    b, a = band_integrator_coefficients(0.1, fs)
    v = _filter(b, a, acc[:, None])[:, 0]
    tail = t > 30
    # s/(s + w_c)^2 at 1.2 Hz: |H| = 1/(1 + (f_c/f)^2) -> amplitude 0.993, phase +9.5 deg
    h = 1j * 2 * np.pi * f0 / (1j * 2 * np.pi * f0 + 2 * np.pi * 0.1) ** 2 * (2j * np.pi * f0)
    expect = np.abs(h) * np.sin(2 * np.pi * f0 * t + np.angle(h))
    assert_allclose(v[tail], expect[tail], atol=5e-3)
    assert abs(np.mean(v[tail])) < 5e-3  # the 0.3 m/s^2 bias does not accumulate


class EchoRelativeVelocity:
    """Puts the estimated damper velocities into the command record (current ignored)."""

    def init(self, plant, params):
        return ()

    def step(self, state, obs, ctx):
        return state, obs.v_s - obs.v_u


def test_observer_estimates_track_the_true_relative_velocities(key):
    p = SUV_DEFAULT.with_damper(PASSIVE_DAMPER_1800)  # current has no effect
    plant = FullVehicle.for_params(p)
    road = lambda t: 0.02 * jnp.sin(2 * jnp.pi * jnp.array([1.2, 1.3, 1.4, 1.0]) * t)  # noqa: E731
    obs = SensorObserver(SensorSpec(acc_noise_std=0.05, imu_acc_noise_std=0.02))
    traj = closed_loop(
        plant, p, EchoRelativeVelocity(), road, duration_s=12.0, observer=obs, key=key
    )
    sig = {k: np.asarray(v) for k, v in traj.signals.items()}
    est = np.asarray(traj.commands)
    # implementation: the chain equals low-pass then s/(s + w_c)^2 applied to the true
    # corner relative acceleration (rigid body: the four accelerometers fix the corners)
    b1, a1 = digital_butterworth(2, 100.0, 400.0)
    b2, a2 = band_integrator_coefficients(0.1, 400.0)
    ref = scipy.signal.lfilter(
        b2, a2, scipy.signal.lfilter(b1, a1, sig["sprung_acc"] - sig["wheel_acc"], axis=0), axis=0
    )
    tail = slice(1600, None)
    scale = np.sqrt(np.mean(ref[tail] ** 2))
    assert np.sqrt(np.mean((est[tail] - ref[tail]) ** 2)) < 0.05 * scale
    # method: the band-limited integrator's error at the lowest input frequency (1.0 Hz)
    # is |1 - (j w / (j w + w_c))^2| = 0.198 for f_c = 0.1 Hz; the estimate is within it
    true = sig["relative_velocity"]
    err = np.sqrt(np.mean((est[tail] - true[tail]) ** 2, axis=0)) / np.sqrt(
        np.mean(true[tail] ** 2, axis=0)
    )
    r = 0.1 / 1.0
    bound = abs(1 - 1 / (1 - 1j * r) ** 2)
    assert np.all(err < bound + 0.02), (err, bound)
    assert np.mean(np.sign(est[tail]) == np.sign(true[tail])) > 0.9


def test_closed_loop_with_sensors_close_to_true_state_loop(key):
    p = SUV_DEFAULT
    plant = FullVehicle.for_params(p, signal_set="metrics")
    road = lambda t: 0.02 * jnp.sin(2 * jnp.pi * jnp.array([1.2, 1.0, 1.2, 1.0]) * t)  # noqa: E731
    ctrl = MixedController.for_vehicle(p)
    a = closed_loop(plant, p, ctrl, road, duration_s=6.0, key=key).signals["body_acc"]
    b = closed_loop(
        plant, p, ctrl, road, duration_s=6.0, observer=SensorObserver(), key=key
    ).signals["body_acc"]
    rms = lambda v: float(jnp.sqrt(jnp.mean(v[800:] ** 2)))  # noqa: E731
    assert rms(a) > 0.3
    assert abs(rms(b) / rms(a) - 1.0) < 0.05


def test_noise_and_bias_reach_the_measurements(key):
    spec = SensorSpec(
        acc_noise_std=0.1,
        acc_bias=0.5,
        angle_noise_std=0.0,
        angle_bias=math.radians(1.0),
        lowpass_hz=190.0,
    )
    plant = FullVehicle()
    x, xd = jnp.zeros(22), jnp.zeros(22)
    keys = jax.random.split(key, 3000)

    def one(k):
        _, m = spec.step(spec.init(), plant, x, xd, SUV_DEFAULT, k)
        return m

    m = jax.vmap(one)(keys)
    b0, _ = digital_butterworth(2, 190.0, 400.0)
    a_s = np.asarray(m.a_s)
    assert_allclose(a_s.mean(), 0.5 * b0[0], rtol=0.02)  # first filter output = b0 x
    assert_allclose(a_s.std(), 0.1 * b0[0], rtol=0.05)
    assert_allclose(np.asarray(m.theta), math.radians(1.0) * b0[0], rtol=1e-12)


def test_held_controller_runs_every_k_steps():
    class Count:
        def init(self, plant, params):
            return jnp.zeros(())

        def step(self, state, obs, ctx):
            return state + 1, jnp.full(4, state + 1)

    held = HeldController(Count(), hold=3)
    s = held.init(None, None)
    obs = Measurements(jnp.zeros(4), jnp.zeros(4), 0.0, 0.0, 0.0)
    out = []
    for _ in range(7):
        s, u = held.step(s, type("O", (), {"v_s": jnp.zeros(4)})(), None)
        out.append(float(u[0]))
    assert out == [1.0, 1.0, 1.0, 2.0, 2.0, 2.0, 3.0]
    assert obs.a_g == 0.0


def test_rates_must_be_multiples():
    assert check_rates(800.0, 400.0) == 2
    assert check_rates(400.0, 400.0) == 1
    with pytest.raises(ParameterError, match="not an integer multiple of control_rate_hz"):
        check_rates(500.0, 400.0)
    with pytest.raises(ParameterError, match="not an integer multiple"):
        check_rates(200.0, 400.0)
    with pytest.raises(ParameterError, match="sensor_rate_hz"):
        check_rates(-1.0, 400.0)
    obs = SensorObserver(SensorSpec(rate_hz=1000.0), PaperEstimator(rate_hz=1000.0))
    with pytest.raises(ParameterError, match="sensor_rate_hz = 1000"):
        closed_loop(
            FullVehicle(),
            SUV_DEFAULT,
            CornerSkyHook(),
            lambda t: jnp.zeros(4),
            duration_s=0.1,
            observer=obs,
        )
    with pytest.raises(ParameterError, match="differs from sensor"):
        closed_loop(
            FullVehicle(),
            SUV_DEFAULT,
            CornerSkyHook(),
            lambda t: jnp.zeros(4),
            duration_s=0.1,
            observer=SensorObserver(SensorSpec(rate_hz=800.0)),
        )
    with pytest.raises(ParameterError, match="Nyquist"):
        SensorSpec(rate_hz=150.0, lowpass_hz=100.0)


def test_sensor_rate_above_control_rate_holds_the_command(key):
    p = SUV_DEFAULT
    obs = SensorObserver(SensorSpec(rate_hz=800.0), PaperEstimator(rate_hz=800.0))
    road = lambda t: 0.02 * jnp.sin(2 * jnp.pi * 1.3 * t) * jnp.array([1.0, -1.0, 1.0, -1.0])  # noqa: E731
    traj = closed_loop(
        FullVehicle.for_params(p),
        p,
        CornerSkyHook(),
        road,
        duration_s=1.0,
        observer=obs,
        integration_rate_hz=2400.0,
        key=key,
    )
    u = np.asarray(traj.commands)
    assert u.shape == (800, 4)
    assert_allclose(u[1::2], u[0::2], rtol=0)  # command changes only every second sample
    assert np.ptp(u) == 3.0


def _qc_channel(sensors, acc):
    """Sprung channel of the quarter-car layout for the body accelerations ``acc``."""
    rate = sensors.rate_hz

    def step(s, ka):
        k, a = ka
        x = jnp.zeros(6)
        xdot = jnp.zeros(6).at[2].set(a).at[3].set(a)
        s, y, _ = sensors.measure(s, x, xdot, k / rate, None)
        return s, y[0]

    _, y = jax.lax.scan(step, sensors.init(), (jnp.arange(len(acc)), jnp.asarray(acc)))
    return np.asarray(y)


def _fv_channel(spec, acc, noise):
    """First sprung channel of the full-vehicle layout for the heave accelerations ``acc``."""
    plant = FullVehicle()

    def step(s, an):
        a, normal = an
        xdot = jnp.zeros(22).at[7].set(a).at[10:14].set(a)
        s, m = spec.step(s, plant, jnp.zeros(22), xdot, SUV_DEFAULT, None, normal)
        return s, m.a_s[0]

    _, y = jax.lax.scan(step, spec.init(), (jnp.asarray(acc), jnp.asarray(noise)))
    return np.asarray(y)


def test_one_chain_same_response_and_noise_on_both_plants():
    """A quarter-car and a full-vehicle accelerometer of one specification (digital chain,
    400 Hz, 100 Hz 2-pole Butterworth, 0.05 m/s^2 per sample, 0.03 m/s^2 bias) give the
    same low-pass response and the same noise statistics."""
    rate, fc, sigma, bias = 400.0, 100.0, 0.05, 0.03
    n = 20000
    t = np.arange(n) / rate
    acc = np.sin(2 * np.pi * 60.0 * t) + 0.5 * np.sin(2 * np.pi * 100.0 * t)
    b, a = digital_butterworth(2, fc, rate)
    # response: noise-free channels equal each other and the Butterworth filter
    qc = QuarterCarSensors(
        bias=(bias, bias), discretisation="digital", noise_std=0.0, rate_hz=rate, lowpass_hz=fc
    )
    fv = SensorSpec(rate_hz=rate, lowpass_hz=fc, acc_noise_std=0.0, acc_bias=bias)
    y_qc = _qc_channel(qc, acc)
    y_fv = _fv_channel(fv, acc, np.zeros((n, 11)))
    assert_allclose(y_qc, y_fv, rtol=1e-14, atol=1e-14)
    assert_allclose(y_qc, scipy.signal.lfilter(b, a, acc + bias), rtol=1e-10, atol=1e-12)
    # noise: each plant's own stream (counter-based, table), the same statistics
    still = np.zeros(n)
    qc = QuarterCarSensors(
        bias=(bias, bias), discretisation="digital", noise_std=sigma, seed=7, rate_hz=rate
    )
    fv = SensorSpec(rate_hz=rate, lowpass_hz=fc, acc_noise_std=sigma, acc_bias=bias)
    e_qc = _qc_channel(qc, still)[200:]
    e_fv = _fv_channel(fv, still, noise_table(jax.random.PRNGKey(7), n, 11))[200:]
    h = scipy.signal.lfilter(b, a, np.r_[1.0, np.zeros(199)])
    std = sigma * np.sqrt(np.sum(h**2))  # white noise through the low-pass
    for e in (e_qc, e_fv):
        assert abs(e.mean() - bias) < 4 * std / np.sqrt(len(e) / 4)
        assert_allclose(e.std(), std, rtol=0.03)
    assert_allclose(e_qc.std(), e_fv.std(), rtol=0.04)
