"""The paper's estimator of section 3.1 on both plants: integrate the filtered accelerations.

Section 3.1 integrates the accelerations measured at both ends of each damper to
velocities, after a low-pass filter against high-frequency noise (the 100 Hz
anti-alias filter of section 5.1, part of the sensor chain
:class:`workbench.sensors.SensorChain`). A pure
integrator of a measured acceleration drifts: a bias ``b`` becomes a ramp ``b t``
and white noise a random walk. The paper states no remedy; the baseline here
uses the usual band-limited integrator

    v(s) / a(s) = s / (s + w_h) * 1 / (s + w_l)

a first-order high-pass at ``highpass_hz`` (removes the bias: zero DC gain) and
a leaky integrator with corner ``leak_hz`` (bounds the integrated noise). Either
alone is not enough: a leaky integrator turns a bias into a constant velocity
error ``b / w_l`` and a high-pass before a pure integrator leaves ``b / w_h`` and an
unbounded random walk. Both sections are discretised by the bilinear (Tustin)
rule at the sensor rate. Above a few times the corners the integrator is exact
(``1 / (j w)`` within ``(f_c / f)^2``); below them motion is lost, which is the
baseline's price (phase lead ``atan(f_h / f) + atan(f_l / f)``).

The quarter-car observer (:class:`QuarterCarBaseline`) gives the sprung and
unsprung velocities and their difference, the damper's relative velocity.

On the full vehicle, :class:`PaperEstimator` integrates by ``s / (s + w_c)^2`` (the
two corners at one frequency), forms the body heave, pitch and roll rates at the
centre of mass, moves them to the four corners with the geometric layout, and gives
each damper's relative velocity. :class:`SensorObserver` puts the full vehicle's
sensors (:class:`workbench.sensors.SensorSpec`) and an estimator (by default
:class:`PaperEstimator`; :class:`estimation.full_vehicle_kf.KalmanObserver` swaps
in the Kalman filter) behind the simulator's observer hook.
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
from workbench.quarter_car import QuarterCarObs
from workbench.sensors import (
    N_CHANNELS,
    Measurements,
    QuarterCarSensors,
    SensorSpec,
    iir_init,
    iir_step,
    noise_table,
    sample_normals,
)
from workbench.simulate import Observer
from workbench.validate import ParameterError, check_positive

__all__ = [
    "BASELINE_CORNER_HZ",
    "BandLimitedIntegrator",
    "IntegratorState",
    "PaperEstimator",
    "QuarterCarBaseline",
    "QuarterCarBaselineState",
    "SensorObserver",
    "band_integrator_coefficients",
]

BASELINE_CORNER_HZ = 0.1  # default high-pass and leak corner [Hz] (docs/estimation.md)


class IntegratorState(NamedTuple):
    """Last input and outputs of the two sections, per channel."""

    a_prev: jax.Array
    hp_prev: jax.Array
    v_prev: jax.Array


class BandLimitedIntegrator(eqx.Module):
    """``s / (s + w_h) * 1 / (s + w_l)`` on vectors of channels, Tustin at ``rate_hz``.

    Attributes
    ----------
    highpass_hz, leak_hz : float
        Corners of the high-pass and of the leaky integrator [Hz].
    rate_hz : float
        Sample rate [Hz].
    """

    highpass_hz: jax.Array = eqx.field(converter=jnp.asarray)
    leak_hz: jax.Array = eqx.field(converter=jnp.asarray)
    rate_hz: float = eqx.field(static=True)

    def __check_init__(self) -> None:
        o = "BandLimitedIntegrator"
        check_positive(o, "rate_hz", self.rate_hz)
        for name in ("highpass_hz", "leak_hz"):
            check_positive(o, name, getattr(self, name))
            v = float(getattr(self, name))
            if v >= 0.5 * self.rate_hz:
                raise ParameterError(
                    f"{o}.{name} = {v} Hz must be below the Nyquist frequency "
                    f"{0.5 * self.rate_hz} Hz"
                )

    def init(self, n_channels: int) -> IntegratorState:
        z = jnp.zeros(n_channels)
        return IntegratorState(z, z, z)

    def step(self, state: IntegratorState, a: jax.Array, first: jax.Array):
        """One sample: returns ``(state, a_hp, v)``, bias-free acceleration and velocity.

        On the ``first`` sample the high-pass is set at rest on the input (its output
        starts at 0), so a constant offset present from the start never enters the
        integrator.
        """
        two_t = 2.0 * self.rate_hz
        wh = 2.0 * jnp.pi * self.highpass_hz
        wl = 2.0 * jnp.pi * self.leak_hz
        a_prev = jnp.where(first, a, state.a_prev)
        hp = (two_t * (a - a_prev) + (two_t - wh) * state.hp_prev) / (two_t + wh)
        v = ((hp + state.hp_prev) + (two_t - wl) * state.v_prev) / (two_t + wl)
        return IntegratorState(a, hp, v), hp, v


class QuarterCarBaselineState(NamedTuple):
    sensor: Any
    integ: IntegratorState
    x_rel: IntegratorState


class QuarterCarBaseline(Observer):
    """The paper's baseline on the quarter car (observer hook of ``closed_loop``).

    Velocities by :class:`BandLimitedIntegrator` of each accelerometer; ``a_s`` is
    the high-passed sprung acceleration; ``x_rel`` is the travel sensor's reading if
    fitted, else the relative velocity integrated by a leaky integrator with the
    same corner.
    """

    sensors: QuarterCarSensors
    integrator: BandLimitedIntegrator

    def __check_init__(self) -> None:
        if abs(self.integrator.rate_hz - self.sensors.rate_hz) > 1e-9 * self.sensors.rate_hz:
            raise ParameterError(
                f"QuarterCarBaseline: sensors.rate_hz = {self.sensors.rate_hz:g} Hz does not "
                f"match the integrator's rate_hz = {self.integrator.rate_hz:g} Hz; allowed: "
                f"{self.integrator.rate_hz:g} Hz"
            )

    @classmethod
    def build(
        cls,
        sensors: QuarterCarSensors,
        highpass_hz: float = BASELINE_CORNER_HZ,
        leak_hz: float = BASELINE_CORNER_HZ,
    ) -> QuarterCarBaseline:
        return cls(sensors, BandLimitedIntegrator(highpass_hz, leak_hz, sensors.rate_hz))

    def with_seed(self, seed) -> QuarterCarBaseline:
        """The same estimator on sensors with noise stream ``seed``."""
        return eqx.tree_at(lambda o: o.sensors, self, self.sensors.with_seed(seed))

    @property
    def rate_hz(self) -> float:
        return self.sensors.rate_hz

    def init(self, plant=None, params=None) -> QuarterCarBaselineState:
        """Sensors and integrators at rest (the baseline uses no plant parameters)."""
        return QuarterCarBaselineState(
            self.sensors.init(), self.integrator.init(2), self.integrator.init(1)
        )

    def step_detail(self, state, plant, x, xdot, road_value, t, key):
        """:meth:`step` plus a dict of the measurement and the coil current."""
        sensor, y, current = self.sensors.measure(state.sensor, x, xdot, t, key)
        first = jnp.round(t * self.rate_hz) == 0
        integ, a_hp, v = self.integrator.step(state.integ, y[:2], first)
        v_rel = v[0] - v[1]
        # x_rel from v_rel: the same band-limited integrator (its high-pass acts on v_rel)
        xs, _, x_int = self.integrator.step(state.x_rel, v_rel[None], first)
        x_rel = y[2] if self.sensors.travel_sensor else x_int[0]
        obs = QuarterCarObs(v_s=v[0], v_u=v[1], a_s=a_hp[0], x_rel=x_rel)
        return QuarterCarBaselineState(sensor, integ, xs), obs, {"y": y, "current": current}

    def step(self, state, plant, x, xdot, road_value, t, key):
        """Observer hook: sample the sensors at ``t`` [s], return ``(state, QuarterCarObs)``."""
        state, obs, _ = self.step_detail(state, plant, x, xdot, road_value, t, key)
        return state, obs


# -- full vehicle -----------------------------------------------------------------------
@functools.lru_cache(maxsize=64)
def band_integrator_coefficients(cutoff_hz: float, rate_hz: float) -> tuple[tuple, tuple]:
    """``(b, a)`` of ``s / (s + w_c)^2``, ``w_c = 2 pi cutoff_hz``, by Tustin at ``rate_hz``."""
    wc = 2.0 * math.pi * cutoff_hz
    b, a = scipy.signal.bilinear([1.0, 0.0], [1.0, 2.0 * wc, wc * wc], fs=rate_hz)
    return tuple(float(v) for v in b), tuple(float(v) for v in a)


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
        return layout, iir_init(2, 7)

    def step(self, state, meas: Measurements):
        layout, z = state
        body = layout.body_from_corners @ meas.a_s
        acc = jnp.concatenate([jnp.stack([meas.a_g, body[1], body[2]]), meas.a_u])
        b, a = band_integrator_coefficients(float(self.highpass_hz), float(self.rate_hz))
        z, vel = iir_step(b, a, z, acc)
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

        The draws are :func:`workbench.sensors.noise_table` (float32, stored as float64).
        """
        return SensorObserver(self.sensors, self.estimator, noise_table(key, n_samples, N_CHANNELS))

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
        return sample_normals(k, N_CHANNELS, table=self.noise)

    def step(self, state, plant, x, xdot, road_value, t, key):
        params, s_state, e_state = state
        normal = self.normals(t)
        s_state, meas = self.sensors.step(s_state, plant, x, xdot, params, key, normal)
        e_state, obs = self.estimator.step(e_state, meas)
        return (params, s_state, e_state), obs
