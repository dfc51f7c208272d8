"""The paper's baseline estimator: integrate the filtered accelerations (section 3.1).

Section 3.1 integrates the accelerations measured at both ends of each damper to
velocities, after a low-pass filter against high-frequency noise (the 100 Hz
anti-alias filter of section 5.1, part of :mod:`estimation.sensors`). A pure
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
"""

from __future__ import annotations

from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from estimation.sensors_qc import QuarterCarSensors
from workbench.quarter_car import QuarterCarObs
from workbench.validate import ParameterError, check_positive

__all__ = [
    "BASELINE_CORNER_HZ",
    "BandLimitedIntegrator",
    "IntegratorState",
    "QuarterCarBaseline",
    "QuarterCarBaselineState",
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


class QuarterCarBaseline(eqx.Module):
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
