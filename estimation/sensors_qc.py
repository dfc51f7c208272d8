"""Quarter-car sensors: sprung and unsprung accelerometers, optional travel sensor.

The arrangement of the quarter-car rig (section 4.3, figure 13): one accelerometer
on the sprung mass at the top of the damper, one at the lower end (unsprung), and
a wire-type displacement sensor across the suspension. The accelerometers follow
the full-vehicle specification of section 5.1 (:mod:`estimation.sensors`). The
coil current is read from the current driver (it is the damper's known input).

This module is the only place that knows the plant's state layout
(:class:`workbench.quarter_car.QuarterCar`); an estimator sees measurements only.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from estimation.sensors import AccelerometerChain, AccelerometerSpec, ChainState, counter_normals
from workbench.paper import SECTION51_SENSORS
from workbench.validate import ParameterError, check_nonnegative

__all__ = [
    "QC_BIAS_DEFAULT",
    "QC_TRAVEL_NOISE_DEFAULT",
    "QuarterCarSensorState",
    "QuarterCarSensors",
]

QC_BIAS_DEFAULT = (0.05, -0.05)  # m/s^2, sprung and unsprung accelerometer offsets
QC_TRAVEL_NOISE_DEFAULT = 2e-4  # m, white noise of the wire-type travel sensor (std per sample)


class QuarterCarSensorState(NamedTuple):
    accel: ChainState


class QuarterCarSensors(eqx.Module):
    """Measurement ``y = [a_s, a_u]`` [m/s^2], plus ``x_rel`` [m] with the travel sensor.

    Attributes
    ----------
    accel : AccelerometerChain
        The two accelerometers (channel 0 sprung, 1 unsprung).
    travel_sensor : bool
        Whether the suspension-travel sensor is fitted.
    travel_noise : float
        Its white noise, standard deviation per sample [m].
    seed : int
        Stream of the sensor noise (:func:`estimation.sensors.counter_normals`);
        :meth:`with_seed` gives the same sensors with another stream.
    """

    accel: AccelerometerChain
    travel_noise: float
    seed: jax.Array
    travel_sensor: bool = eqx.field(static=True)

    def __init__(
        self,
        bias=QC_BIAS_DEFAULT,
        spec: AccelerometerSpec | None = None,
        *,
        rate_hz: float = SECTION51_SENSORS["rate_hz"],
        lowpass_hz: float = SECTION51_SENSORS["lowpass_hz"],
        lowpass_order: int = 2,
        travel_sensor: bool = False,
        travel_noise: float = QC_TRAVEL_NOISE_DEFAULT,
        seed: int = 0,
    ) -> None:
        check_nonnegative("QuarterCarSensors", "travel_noise", travel_noise)
        self.seed = jnp.asarray(seed, dtype=jnp.uint32)
        self.accel = AccelerometerChain(
            bias, spec, rate_hz=rate_hz, lowpass_hz=lowpass_hz, lowpass_order=lowpass_order
        )
        if self.accel.n_channels != 2:
            raise ParameterError(
                f"QuarterCarSensors.bias has {self.accel.n_channels} entries; expected 2 "
                "(sprung, unsprung)"
            )
        self.travel_sensor = bool(travel_sensor)
        self.travel_noise = float(travel_noise)

    @property
    def rate_hz(self) -> float:
        return self.accel.rate_hz

    @property
    def dim_z(self) -> int:
        return 3 if self.travel_sensor else 2

    def with_seed(self, seed) -> QuarterCarSensors:
        """The same sensors with noise stream ``seed`` (traceable, for ``vmap`` over seeds)."""
        return eqx.tree_at(lambda s: s.seed, self, jnp.asarray(seed).astype(jnp.uint32))

    def init(self) -> QuarterCarSensorState:
        return QuarterCarSensorState(self.accel.init())

    def measure(self, state: QuarterCarSensorState, x: jax.Array, xdot: jax.Array, t, key):
        """Sample the sensors at time ``t`` [s], plant state ``x`` with derivative ``xdot``.

        The noise of sample ``k = round(t * rate_hz)`` comes from the stream ``seed``;
        ``key`` is not used (see :func:`estimation.sensors.counter_normals`).
        Returns ``(state, y, current)``: the measurement vector and the coil current [A].
        """
        n_acc = self.accel.n_noise
        k = jnp.round(t * self.rate_hz).astype(jnp.int32)
        eps = counter_normals(self.seed, k, n_acc + (1 if self.travel_sensor else 0), x.dtype)
        # kinematics of the sprung and unsprung measuring points: a, v, z
        kin = jnp.stack([jnp.stack([xdot[2], x[2], x[0]]), jnp.stack([xdot[3], x[3], x[1]])])
        acc_state, y = self.accel.sample(
            state.accel, kin, eps[:n_acc].reshape(self.accel.n_channels, -1), k == 0
        )
        if self.travel_sensor:
            x_rel = x[0] - x[1] + self.travel_noise * eps[n_acc]
            y = jnp.concatenate([y, x_rel[None]])
        return QuarterCarSensorState(acc_state), y, x[5]
