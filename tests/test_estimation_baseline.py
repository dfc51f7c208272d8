"""The paper's integrating baseline (section 3.1) and its drift remedy (estimation issue).

References: the bilinear transform of ``s / ((s + w_h)(s + w_l))`` by
``scipy.signal.bilinear`` and ``scipy.signal.freqz``; the analog integrator 1/(j w).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.signal

from estimation.baseline import BandLimitedIntegrator, QuarterCarBaseline
from tests.conftest import assert_allclose
from workbench.sensors import QuarterCarSensors
from workbench.validate import ParameterError

RATE = 400.0


def _run(integ: BandLimitedIntegrator, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    def step(state, inp):
        k, ak = inp
        state, hp, v = integ.step(state, ak[None], k == 0)
        return state, (hp[0], v[0])

    _, (hp, v) = jax.lax.scan(step, integ.init(1), (jnp.arange(len(a)), jnp.asarray(a)))
    return np.asarray(hp), np.asarray(v)


@pytest.mark.parametrize("f", [0.5, 2.0, 8.0])
def test_response_is_the_bilinear_transform_of_the_analog_filter(f):
    fh, fl = 0.3, 0.2
    integ = BandLimitedIntegrator(fh, fl, RATE)
    wh, wl = 2 * np.pi * fh, 2 * np.pi * fl
    num, den = scipy.signal.bilinear([1.0, 0.0], np.polymul([1.0, wh], [1.0, wl]), fs=RATE)
    _, h = scipy.signal.freqz(num, den, worN=[f], fs=RATE)
    n = int(40 * RATE)  # 40 s: the slowest transient (1 / w_l = 0.8 s) has died out
    t = np.arange(n) / RATE
    _, v = _run(integ, np.sin(2 * np.pi * f * t))
    tail = slice(n // 2, n)
    basis = np.stack([np.sin(2 * np.pi * f * t[tail]), np.cos(2 * np.pi * f * t[tail])], axis=1)
    coef, *_ = np.linalg.lstsq(basis, v[tail], rcond=None)
    assert_allclose(coef[0] + 1j * coef[1], h[0], rtol=1e-6)


def test_integrates_within_the_documented_error_above_the_corners():
    """|H(j w)| w = 1 / (1 + (f_c / f)^2) for equal corners: 0.04 % at 5 Hz with 0.1 Hz."""
    integ = BandLimitedIntegrator(0.1, 0.1, RATE)
    num, den = scipy.signal.bilinear(
        [1.0, 0.0], np.polymul([1.0, 0.2 * np.pi], [1.0, 0.2 * np.pi]), fs=RATE
    )
    _, h = scipy.signal.freqz(num, den, worN=[5.0], fs=RATE)
    w = 2 * np.pi * 5.0
    assert_allclose(abs(h[0]) * w, 1 / (1 + (0.1 / 5.0) ** 2), rtol=2e-3)  # Tustin warping
    assert abs(np.angle(h[0] * 1j * w)) < 2 * math.atan(0.1 / 5.0) * 1.01
    assert integ.highpass_hz.shape == ()


def test_constant_offset_never_reaches_the_velocity():
    """A bias present from the first sample is removed exactly; one that appears later decays."""
    integ = BandLimitedIntegrator(0.1, 0.1, RATE)
    n = int(60 * RATE)
    _, v = _run(integ, np.full(n, 0.05))
    assert np.max(np.abs(v)) == 0.0
    a = np.zeros(n)
    a[400:] = 0.05  # offset step after 1 s
    _, v = _run(integ, a)
    w = 2 * np.pi * 0.1
    # analog response of s/(s+w)^2 to a step b: b t e^{-w t}, peak b / (e w) at t = 1/w
    assert_allclose(np.max(v), 0.05 / (math.e * w), rtol=1e-3)
    assert abs(v[-1]) < 1e-3 * np.max(v)


def test_baseline_observer_estimates_velocities_of_a_sine_heave():
    """Sprung mass heaving at 2 Hz, wheel still: v_s follows, v_rel = v_s, bias removed."""
    sensors = QuarterCarSensors(bias=(0.05, -0.05))
    base = QuarterCarBaseline.build(sensors, 0.1, 0.1)
    w = 2 * np.pi * 2.0
    amp = 0.01  # m
    n = int(20 * RATE)

    def step(state, k):
        t = k / RATE
        x = jnp.array([amp * jnp.sin(w * t), 0.0, amp * w * jnp.cos(w * t), 0.0, 0.0, 0.0])
        xdot = jnp.array([0.0, 0.0, -amp * w**2 * jnp.sin(w * t), 0.0, 0.0, 0.0])
        state, obs = base.step(state, None, x, xdot, 0.0, t, None)
        return state, (obs.v_s, obs.v_u, x[2])

    _, (vs, vu, true) = jax.lax.scan(step, base.init(), jnp.arange(n))
    tail = slice(n // 2, n)
    err = np.asarray(vs)[tail] - np.asarray(true)[tail]
    # low-pass delay (~2.2 ms at 2 Hz: 2.8 %) and the corners' phase lead (5.7 deg: 10 %)
    assert np.sqrt(np.mean(err**2)) < 0.12 * amp * w / np.sqrt(2)
    # the wheel channel integrates noise only: s / (s + w_c)^2 on white noise of
    # intensity q gives a variance q / (4 w_c); q = rho^2 / 2 + lsb^2 dt / 12
    spec = sensors.accel.spec
    q = spec.noise_intensity + spec.quantisation_variance / RATE
    sigma = math.sqrt(q / (4 * 2 * np.pi * 0.1))
    rms_u = np.sqrt(np.mean(np.asarray(vu)[tail] ** 2))
    assert 0.5 * sigma < rms_u < 2 * sigma  # 10 s of a process with 1.6 s correlation


def test_bad_corners_and_rates_are_rejected():
    with pytest.raises(
        ParameterError, match=r"BandLimitedIntegrator.highpass_hz = -0.1 is outside"
    ):
        BandLimitedIntegrator(-0.1, 0.1, RATE)
    with pytest.raises(ParameterError, match=r"leak_hz = 250.0 Hz must be below the Nyquist"):
        BandLimitedIntegrator(0.1, 250.0, RATE)
    with pytest.raises(
        ParameterError,
        match=r"sensors.rate_hz = 400 Hz does not match the integrator's rate_hz = 500 Hz",
    ):
        QuarterCarBaseline(QuarterCarSensors(), BandLimitedIntegrator(0.1, 0.1, 500.0))
