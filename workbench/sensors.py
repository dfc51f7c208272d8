"""Sensors of section 5.1 and the paper's velocity estimator of section 3.1.

The sensor model and the estimator are separate modules so that another estimator
(a Kalman filter) can replace :class:`PaperEstimator` behind the same
:class:`SensorObserver`:

- :class:`SensorSpec`: four sprung and four unsprung accelerometers at the damper ends,
  an IMU at the centre of mass (vertical acceleration, pitch and roll angles), sampled
  at ``rate_hz`` (400 Hz) with white noise, constant bias and a digital Butterworth
  low-pass at ``lowpass_hz`` (100 Hz). Accelerometers read the dynamic acceleration
  (gravity calibrated out) along the body vertical (small angles).
- :class:`PaperEstimator`: integrates the accelerations (band-limited integrator
  ``s / (s + w_c)^2``, which rejects bias and drift), forms the body heave, pitch and
  roll rates at the centre of mass, moves them to the four corners with the geometric
  layout, and gives each damper's relative velocity.

The simulator (:func:`workbench.simulate.closed_loop`) calls the observer once per
step of ``1 / rate_hz``; controllers that run slower are wrapped in
:class:`workbench.simulate.HeldController`.
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import scipy.signal

from workbench.full_vehicle import FullVehicleObs, FullVehicleParams
from workbench.paper import SECTION51_SENSORS
from workbench.simulate import Observer
from workbench.validate import ParameterError, check_nonnegative, check_positive

__all__ = [
    "Measurements",
    "PaperEstimator",
    "SensorObserver",
    "SensorSpec",
]

N_CHANNELS = 11  # a_s (4), a_u (4), IMU a_g, theta, phi


class Measurements(NamedTuple):
    """One sample of the sensor set (after the low-pass), SI units."""

    a_s: jax.Array  # (4,) body accelerometers above the dampers [m/s^2]
    a_u: jax.Array  # (4,) wheel-side accelerometers [m/s^2]
    a_g: jax.Array  # IMU vertical acceleration at the centre of mass [m/s^2]
    theta: jax.Array  # IMU pitch angle [rad]
    phi: jax.Array  # IMU roll angle [rad]


@functools.lru_cache(maxsize=64)
def _butter(order: int, cutoff_hz: float, rate_hz: float) -> tuple[tuple, tuple]:
    b, a = scipy.signal.butter(order, cutoff_hz, btype="low", fs=rate_hz)
    return tuple(float(v) for v in b), tuple(float(v) for v in a)


@functools.lru_cache(maxsize=64)
def _band_integrator(cutoff_hz: float, rate_hz: float) -> tuple[tuple, tuple]:
    """Tustin discretisation of ``s / (s + w_c)^2``."""
    wc = 2.0 * math.pi * cutoff_hz
    b, a = scipy.signal.bilinear([1.0, 0.0], [1.0, 2.0 * wc, wc * wc], fs=rate_hz)
    return tuple(float(v) for v in b), tuple(float(v) for v in a)


def _iir_init(order: int, n: int) -> jax.Array:
    return jnp.zeros((order, n))


def _iir_step(b: tuple, a: tuple, z: jax.Array, x: jax.Array):
    """Direct form II transposed, one sample for every channel; ``a[0] = 1``."""
    y = b[0] * x + z[0]
    order = len(a) - 1
    rows = [z[k + 1] + b[k + 1] * x - a[k + 1] * y for k in range(order - 1)]
    rows.append(b[order] * x - a[order] * y)
    return jnp.stack(rows), y


class SensorSpec(eqx.Module):
    """Sensor set of section 5.1 (noise std and bias per sensor type, SI units).

    Attributes
    ----------
    rate_hz : float
        Sampling rate [Hz] (400).
    lowpass_hz : float
        Butterworth low-pass cut-off [Hz] (100); ``lowpass_order`` its order (2).
    acc_noise_std, acc_bias : float or (4,)
        Sprung and unsprung accelerometers: white noise std and bias [m/s^2].
    imu_acc_noise_std, imu_acc_bias : float
        IMU vertical acceleration noise std and bias [m/s^2].
    angle_noise_std, angle_bias : float
        IMU pitch and roll noise std and bias [rad].
    """

    rate_hz: float = eqx.field(static=True, default=SECTION51_SENSORS["rate_hz"])
    lowpass_hz: float = eqx.field(static=True, default=SECTION51_SENSORS["lowpass_hz"])
    lowpass_order: int = eqx.field(static=True, default=2)
    acc_noise_std: Any = 0.05
    acc_bias: Any = 0.0
    imu_acc_noise_std: Any = 0.02
    imu_acc_bias: Any = 0.0
    angle_noise_std: Any = math.radians(0.02)
    angle_bias: Any = 0.0

    def __check_init__(self) -> None:
        o = "SensorSpec"
        check_positive(o, "rate_hz", self.rate_hz)
        check_positive(o, "lowpass_hz", self.lowpass_hz)
        if not self.lowpass_hz < 0.5 * self.rate_hz:
            raise ParameterError(
                f"{o}.lowpass_hz = {self.lowpass_hz} must be below the Nyquist frequency "
                f"{0.5 * self.rate_hz} Hz of rate_hz = {self.rate_hz}"
            )
        if not (isinstance(self.lowpass_order, int) and 1 <= self.lowpass_order <= 8):
            raise ParameterError(f"{o}.lowpass_order = {self.lowpass_order!r} must be 1..8")
        for name in ("acc_noise_std", "imu_acc_noise_std", "angle_noise_std"):
            check_nonnegative(o, name, getattr(self, name))

    def init(self) -> jax.Array:
        """Low-pass filter state."""
        return _iir_init(self.lowpass_order, N_CHANNELS)

    def true_channels(self, plant, x, xdot, params: FullVehicleParams) -> jax.Array:
        """The 11 noise-free channels ``[a_s (4), a_u (4), a_g, theta, phi]``."""
        a_s = plant.sprung_acc(xdot, params)
        return jnp.concatenate([a_s, xdot[10:14], jnp.stack([xdot[7], x[1], x[2]])])

    def sample(self, plant, x, xdot, params, key, normal=None) -> jax.Array:
        """The 11 channels as sampled, with noise and bias, before the low-pass.

        ``normal`` (11,) are the standard normal draws for this sample; when absent
        they are drawn from ``key``.
        """
        ones4 = jnp.ones(4)
        std = jnp.concatenate(
            [
                ones4 * self.acc_noise_std,
                ones4 * self.acc_noise_std,
                jnp.stack(
                    [
                        jnp.asarray(self.imu_acc_noise_std, float),
                        jnp.asarray(self.angle_noise_std, float),
                        jnp.asarray(self.angle_noise_std, float),
                    ]
                ),
            ]
        )
        bias = jnp.concatenate(
            [
                ones4 * self.acc_bias,
                ones4 * self.acc_bias,
                jnp.stack(
                    [
                        jnp.asarray(self.imu_acc_bias, float),
                        jnp.asarray(self.angle_bias, float),
                        jnp.asarray(self.angle_bias, float),
                    ]
                ),
            ]
        )
        raw = self.true_channels(plant, x, xdot, params)
        if normal is None:
            normal = jax.random.normal(key, (N_CHANNELS,), dtype=raw.dtype)
        return raw + bias + std * normal

    def step(
        self, state, plant, x, xdot, params, key, normal=None
    ) -> tuple[jax.Array, Measurements]:
        """Sample, add noise and bias, low-pass; returns ``(state, measurements)``.

        ``normal`` (11,) are the standard normal draws for this sample; when absent
        they are drawn from ``key``.
        """
        raw = self.sample(plant, x, xdot, params, key, normal)
        state, y = self.lowpass(state, raw)
        return state, Measurements(y[0:4], y[4:8], y[8], y[9], y[10])

    def lowpass_coefficients(self) -> tuple[tuple, tuple]:
        """``(b, a)`` of the digital Butterworth anti-alias low-pass."""
        return _butter(self.lowpass_order, float(self.lowpass_hz), float(self.rate_hz))

    def lowpass(self, state, raw: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The anti-alias Butterworth low-pass on one raw sample (11,) of the channels."""
        b, a = self.lowpass_coefficients()
        return _iir_step(b, a, state, raw)


class _Layout(NamedTuple):
    pitch_levers: jax.Array
    roll_levers: jax.Array
    body_from_corners: jax.Array  # (3, 4) least squares [a_g, theta'', phi''] from a_s


class PaperEstimator(eqx.Module):
    """Section 3.1: integrate, low-pass, corner velocities from the centre-of-mass signals.

    Heave acceleration from the IMU; pitch and roll accelerations from the four body
    accelerometers (least squares on ``a_si = a_g + a_i theta'' + b_i phi''``); each
    integrated by ``s / (s + w_c)^2`` with ``w_c = 2 pi highpass_hz``; corner
    velocities ``v_si = v_g + a_i theta' + b_i phi'``; wheel velocities from the wheel
    accelerometers; damper relative velocity ``v_si - v_ui``.

    Attributes
    ----------
    rate_hz : float
        Sample rate of the measurements [Hz].
    highpass_hz : float
        Cut-off of the band-limited integrator [Hz] (integration drift and bias).
    """

    rate_hz: float = eqx.field(static=True, default=SECTION51_SENSORS["rate_hz"])
    highpass_hz: float = eqx.field(static=True, default=0.1)

    def __check_init__(self) -> None:
        check_positive("PaperEstimator", "rate_hz", self.rate_hz)
        check_positive("PaperEstimator", "highpass_hz", self.highpass_hz)
        if not self.highpass_hz < 0.5 * self.rate_hz:
            raise ParameterError(
                f"PaperEstimator.highpass_hz = {self.highpass_hz} must be below Nyquist"
            )

    def init(self, plant, params: FullVehicleParams):
        a, b = params.pitch_levers, params.roll_levers
        g = jnp.stack([jnp.ones(4), a, b], axis=1)
        layout = _Layout(a, b, jnp.linalg.pinv(g))
        return layout, _iir_init(2, 7)

    def step(self, state, meas: Measurements):
        layout, z = state
        body = layout.body_from_corners @ meas.a_s
        acc = jnp.concatenate([jnp.stack([meas.a_g, body[1], body[2]]), meas.a_u])
        b, a = _band_integrator(float(self.highpass_hz), float(self.rate_hz))
        z, vel = _iir_step(b, a, z, acc)
        v_s = vel[0] + layout.pitch_levers * vel[1] + layout.roll_levers * vel[2]
        obs = FullVehicleObs(
            v_s=v_s, v_u=vel[3:7], a_s=meas.a_s, theta=meas.theta, phi=meas.phi, a_g=meas.a_g
        )
        return (layout, z), obs


class SensorObserver(Observer):
    """Observer hook for :func:`workbench.simulate.closed_loop`: sensors then estimator.

    ``noise`` optionally holds the standard normal draws of the whole run, shape
    ``(n_samples, 11)``, sample ``k`` used at ``t = k / rate_hz``; drawing them in one
    batch is much faster than one draw per step. Without it each step draws from its
    key. :meth:`with_noise` fills it.
    """

    sensors: SensorSpec = SensorSpec()
    estimator: Any = PaperEstimator()
    noise: jax.Array | None = None

    def __check_init__(self) -> None:
        est_rate = getattr(self.estimator, "rate_hz", None)
        if est_rate is not None and est_rate != self.sensors.rate_hz:
            raise ParameterError(
                f"estimator rate_hz = {est_rate:g} differs from sensor rate_hz = "
                f"{self.sensors.rate_hz:g}; allowed: the sensor rate"
            )

    def with_noise(self, key: jax.Array, n_samples: int) -> SensorObserver:
        """A copy with the noise draws of ``n_samples`` samples taken from ``key``.

        The draws are made in float32 (a third cheaper than float64, and most of the
        sensor chain's cost in a large batch) and stored in float64; noise needs no
        more than 7 digits.
        """
        table = jax.random.normal(key, (n_samples, N_CHANNELS), dtype=jnp.float32)
        table = table.astype(jnp.result_type(float))
        return SensorObserver(self.sensors, self.estimator, table)

    @property
    def rate_hz(self) -> float:
        """Sample rate of the sensors [Hz]."""
        return self.sensors.rate_hz

    def prepare(self, key: jax.Array, n_samples: int) -> SensorObserver:
        """With no noise table, a copy whose table is drawn from ``key`` (see
        :meth:`with_noise`); else unchanged. The simulator calls it before a run."""
        return self.with_noise(key, n_samples) if self.noise is None else self

    def init(self, plant, params):
        return params, self.sensors.init(), self.estimator.init(plant, params)

    def normals(self, t) -> jax.Array | None:
        """The standard normal draws of the sample at time ``t`` [s] from the noise
        table, or ``None`` without one (the sensors then draw from the step's key)."""
        if self.noise is None:
            return None
        k = jnp.round(t * self.sensors.rate_hz).astype(jnp.int32)
        return self.noise[jnp.clip(k, 0, self.noise.shape[0] - 1)]

    def step(self, state, plant, x, xdot, road_value, t, key):
        params, s_state, e_state = state
        normal = self.normals(t)
        s_state, meas = self.sensors.step(s_state, plant, x, xdot, params, key, normal)
        e_state, obs = self.estimator.step(e_state, meas)
        return (params, s_state, e_state), obs
