"""Discretisation, low-pass realisation, sensor noise and covariance checks (estimation issue).

References: scipy.signal.cont2discrete (ZOH), numerical quadrature of the Van Loan
integral, the closed-form variance of a sampled Ornstein-Uhlenbeck process,
scipy.signal.butter (analog Butterworth), and the equivalent noise bandwidth of an
n-pole Butterworth filter, ENBW = f_c (pi / 2n) / sin(pi / 2n).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.integrate
import scipy.linalg
import scipy.signal

from estimation.linear import (
    DiscreteGaussianModel,
    LinearGaussianModel,
    discretize,
    van_loan,
    zoh,
)
from tests.conftest import assert_allclose
from workbench.controllers import Passive
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar
from workbench.roads import iso8608_white_noise
from workbench.sensors import (
    G0,
    AccelerometerSpec,
    SensorChain,
    butterworth_lowpass,
    counter_normals,
)
from workbench.simulate import simulate
from workbench.validate import ParameterError


def _random_stable(rng, n, m):
    a = rng.normal(size=(n, n))
    a = a - (np.max(np.linalg.eigvals(a).real) + 1.0) * np.eye(n)
    return a, rng.normal(size=(n, m))


def test_zoh_matches_scipy_cont2discrete():
    rng = np.random.default_rng(1)
    a, b = _random_stable(rng, 5, 2)
    dt = 0.0025
    f, bd = zoh(jnp.asarray(a), jnp.asarray(b), dt)
    fd, bdd, *_ = scipy.signal.cont2discrete((a, b, np.eye(5), np.zeros((5, 2))), dt, "zoh")
    assert_allclose(f, fd, rtol=1e-12, atol=1e-14)
    assert_allclose(bd, bdd, rtol=1e-12, atol=1e-14)


def test_van_loan_matches_quadrature():
    rng = np.random.default_rng(2)
    a, g = _random_stable(rng, 4, 2)
    qc = np.diag([0.3, 2.0])
    w = g @ qc @ g.T
    dt = 0.01
    q = np.asarray(van_loan(jnp.asarray(a), jnp.asarray(w), dt))

    def integrand(s):
        e = scipy.linalg.expm(a * s)
        return e @ w @ e.T

    ref, _ = scipy.integrate.quad_vec(integrand, 0.0, dt, epsabs=1e-15, epsrel=1e-12)
    assert_allclose(q, ref, rtol=1e-10, atol=1e-16)


def test_discretize_ornstein_uhlenbeck_closed_form():
    """x' = -a x + w, intensity q: F = e^{-a dt}, Q = q (1 - e^{-2 a dt}) / (2 a)."""
    a, q, dt = 3.0, 0.7, 0.02
    m = LinearGaussianModel.from_matrices(
        jnp.array([[-a]]),
        jnp.array([[1.0]]),
        jnp.array([[1.0]]),
        jnp.array([[q]]),
        jnp.array([[1.0]]),
        jnp.array([[0.1]]),
    )
    d = discretize(m, dt)
    assert_allclose(d.F[0, 0], math.exp(-a * dt), rtol=1e-14)
    assert_allclose(d.B[0, 0], (1 - math.exp(-a * dt)) / a, rtol=1e-13)
    assert_allclose(d.Q[0, 0], q * (1 - math.exp(-2 * a * dt)) / (2 * a), rtol=1e-13)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_butterworth_realisation_matches_scipy(order):
    fc = 100.0
    a, b, c = butterworth_lowpass(order, fc)
    num, den = scipy.signal.butter(order, 2 * np.pi * fc, analog=True)
    w = 2 * np.pi * np.array([1.0, 10.0, 50.0, 100.0, 200.0, 1000.0])
    _, h_ref = scipy.signal.freqs(num, den, w)
    h = np.array([c @ np.linalg.solve(1j * wi * np.eye(order) - a, b) for wi in w])
    assert_allclose(h, h_ref, rtol=1e-10)
    # unit DC gain and the -3 dB point at the cut-off
    assert_allclose(c @ np.linalg.solve(-a, b), 1.0, rtol=1e-12)
    assert_allclose(abs(h[3]), 1 / math.sqrt(2), rtol=1e-10)


def test_accelerometer_chain_tracks_a_sinusoid_with_the_filter_response():
    """Noise-free chain: steady output = |H(j w)| sin(w t + arg H)."""
    spec = AccelerometerSpec(noise_density=0.0, adc_lsb=0.0)
    ch = SensorChain([0.0], spec, rate_hz=400.0, lowpass_hz=100.0, lowpass_order=2)
    f = 5.0
    t = np.arange(4000) / 400.0
    w = 2 * np.pi * f
    tt = jnp.asarray(t)
    kin = jnp.stack([jnp.sin(w * tt), -jnp.cos(w * tt) / w, -jnp.sin(w * tt) / w**2], axis=1)

    def step(state, k):
        state, y = ch.sample(state, kin[k][None], jnp.zeros((1, 2)), k == 0)
        return state, y[0]

    _, ys = jax.lax.scan(step, ch.init(), jnp.arange(len(t)))
    ys = np.asarray(ys)[2000:]
    num, den = scipy.signal.butter(2, 2 * np.pi * 100.0, analog=True)
    _, h = scipy.signal.freqs(num, den, [2 * np.pi * f])
    ref = abs(h[0]) * np.sin(2 * np.pi * f * t[2000:] + np.angle(h[0]))
    # the cubic between samples interpolates a 5 Hz sine at 400 Hz to ~(w dt)^4 / 400
    assert np.max(np.abs(ys - ref)) < 1e-6


def test_accelerometer_chain_on_the_quarter_car_matches_a_ten_times_finer_chain():
    """On ISO B the 400 Hz chain's output equals a 4 kHz chain's within 0.3 % of its RMS."""
    speed = 20.0 / 3.6
    road = iso8608_white_noise(jax.random.PRNGKey(5), CALIBRATED_GD, speed, 4.01, 1 / 2000)
    x0 = QuarterCar().initial_state(CALIBRATED, road.values[0])
    spec = AccelerometerSpec(noise_density=0.0, adc_lsb=0.0)

    def outputs(rate, substeps):
        tr = simulate(
            QuarterCar(),
            CALIBRATED,
            Passive(),
            road,
            4.0,
            x0=x0,
            control_rate_hz=rate,
            integration_rate_hz=rate * substeps,
        )
        st, sig = tr.states, tr.signals
        kin = jnp.stack(
            [
                jnp.stack([sig["body_acc"], st[:, 2], st[:, 0]], axis=1),
                jnp.stack([sig["wheel_acc"], st[:, 3], st[:, 1]], axis=1),
            ],
            axis=1,
        )
        ch = SensorChain([0.0, 0.0], spec, rate_hz=rate)

        def step(s, k):
            return ch.sample(s, kin[k], jnp.zeros((2, 2)), k == 0)

        return np.asarray(jax.lax.scan(step, ch.init(), jnp.arange(kin.shape[0]))[1])

    coarse = outputs(400.0, 5)[400:]
    fine = outputs(4000.0, 1)[::10][400 : 400 + len(coarse)]
    err = np.sqrt(np.mean((coarse - fine) ** 2, axis=0))
    sig = np.sqrt(np.mean(fine**2, axis=0))
    assert np.all(err < 3e-3 * sig), (err, sig)


def test_accelerometer_chain_noise_variance_equals_density_times_enbw():
    """White noise of one-sided density rho through an n-pole Butterworth: rho^2 ENBW."""
    rho = 1e-3
    spec = AccelerometerSpec(noise_density=rho, adc_lsb=0.0)
    order, fc = 2, 100.0
    ch = SensorChain(np.zeros(64), spec, rate_hz=400.0, lowpass_hz=fc, lowpass_order=order)
    n = 3000

    def step(state, k):
        eps = counter_normals(jnp.uint32(5), k, ch.n_noise).reshape(64, order)
        state, y = ch.sample(state, jnp.zeros((64, 3)), eps, k == 0)
        return state, y

    _, ys = jax.lax.scan(step, ch.init(), jnp.arange(n))
    var = float(np.var(np.asarray(ys)))
    enbw = fc * (np.pi / (2 * order)) / np.sin(np.pi / (2 * order))
    # 64 x 3000 samples with correlation time ~ 1/(2 pi fc) ~ 0.6 samples: std error ~ 1 %
    assert_allclose(var, rho**2 * enbw, rtol=0.05)


def test_counter_normals_are_standard_and_white():
    n = 200_000
    draw = jax.jit(jax.vmap(lambda k: counter_normals(jnp.uint32(3), k, 5)))
    x = np.asarray(draw(jnp.arange(n)))
    se = 1 / math.sqrt(n)
    assert np.all(np.abs(x.mean(axis=0)) < 5 * se)
    assert np.all(np.abs(x.var(axis=0) - 1) < 5 * math.sqrt(2) * se)
    c = np.corrcoef(x.T)
    assert np.max(np.abs(c - np.eye(5))) < 5 * se
    for j in range(5):
        assert abs(np.corrcoef(x[1:, j], x[:-1, j])[0, 1]) < 5 * se
    # different seeds give different streams
    y = np.asarray(jax.vmap(lambda k: counter_normals(jnp.uint32(4), k, 5))(jnp.arange(1000)))
    assert abs(np.corrcoef(x[:1000, 0], y[:, 0])[0, 1]) < 0.15
    # fourth moment of a normal is 3
    assert abs(np.mean(x**4) - 3) < 0.05


def test_adc_quantises_to_the_documented_step():
    """16 bit over +/-10 V at 200 mV/g: 20 V / 2^16 / 0.2 V/g = 1.526e-3 g."""
    spec = AccelerometerSpec(noise_density=0.0)
    assert_allclose(spec.adc_lsb, 20.0 / 65536 / 0.2 * G0, rtol=1e-15)
    ch = SensorChain([0.0], spec)
    state = ch.init()
    _, y = ch.sample(state, jnp.asarray([[0.123456, 0.0, 0.0]]), jnp.zeros((1, 2)), True)
    q = float(y[0]) / spec.adc_lsb
    assert abs(q - round(q)) < 1e-9
    assert abs(float(y[0]) - 0.123456) <= 0.5 * spec.adc_lsb
    _, y = ch.sample(state, jnp.asarray([[150.0, 0.0, 0.0]]), jnp.zeros((1, 2)), True)
    assert abs(float(y[0]) - 10 * G0) <= 0.5 * spec.adc_lsb  # clipped at +/-10 g


def _model(q=None, r=None):
    return DiscreteGaussianModel.from_matrices(
        jnp.eye(2),
        jnp.zeros((2, 1)),
        jnp.eye(2) * 1e-3 if q is None else jnp.asarray(q),
        jnp.array([[1.0, 0.0]]),
        jnp.array([[0.1]]) if r is None else jnp.asarray(r),
        0.0025,
    )


@pytest.mark.parametrize(
    ("kw", "fragments"),
    [
        (
            {"q": [[1.0, 0.5], [0.0, 1.0]]},
            ["DiscreteGaussianModel.Q", "not symmetric", "0.5", "allowed"],
        ),
        (
            {"q": [[1.0, 0.0], [0.0, -0.2]]},
            ["DiscreteGaussianModel.Q", "not positive semi-definite", "-0.2", "allowed >="],
        ),
        ({"r": [[-1.0]]}, ["DiscreteGaussianModel.R", "not positive semi-definite", "-1"]),
        ({"r": [[1.0, 0.0], [0.0, 1.0]]}, ["DiscreteGaussianModel.R", "shape (2, 2)", "(1, 1)"]),
        ({"q": [[np.nan, 0.0], [0.0, 1.0]]}, ["DiscreteGaussianModel.Q", "non-finite"]),
    ],
)
def test_covariances_must_be_symmetric_psd(kw, fragments):
    with pytest.raises(ParameterError) as exc:
        _model(**kw)
    for frag in fragments:
        assert frag in str(exc.value), (frag, str(exc.value))


def test_continuous_model_checks_its_intensity():
    with pytest.raises(ParameterError, match=r"LinearGaussianModel\.Qc is not symmetric"):
        LinearGaussianModel.from_matrices(
            jnp.eye(2),
            jnp.zeros((2, 1)),
            jnp.eye(2),
            jnp.array([[1.0, 2.0], [0.0, 1.0]]),
            jnp.eye(2),
            jnp.eye(2),
        )


def test_sample_period_must_be_positive():
    with pytest.raises(ParameterError, match=r"dt = -0.1 s must be a finite number > 0"):
        discretize(
            LinearGaussianModel.from_matrices(
                jnp.eye(1), jnp.eye(1), jnp.eye(1), jnp.eye(1), jnp.eye(1), jnp.eye(1)
            ),
            -0.1,
        )
