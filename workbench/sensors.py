"""The sensor chain of section 5.1, its channel layouts on both plants, the noise draws.

One chain, :class:`SensorChain`, models ``n`` channels of one sensor kind: sampled at
``rate_hz`` (400 Hz), white noise, a constant bias, an anti-alias Butterworth low-pass
of order ``lowpass_order`` (2) at ``lowpass_hz`` (100 Hz), and, where modelled, the
range and the ADC step. Its two discretisations of the low-pass:

- ``"analog"`` (the quarter car's default, docs/estimation.md): per channel
  ``a_f = lowpass(a(t) + n(t))`` in continuous time with ``n`` white of one-sided
  density ``rho`` [m/s^2/sqrt(Hz)], sampled ``y_k = Q_lsb(clip(a_f(t_k) + b, +/-
  full_scale))``. The filter's states are the filtered signal and its derivative over
  the cut-off angular frequency (all in m/s^2). Between two samples its input is the
  cubic that matches the accelerations at both samples and the velocity and
  displacement increments of the measuring point over the period, and the filter is
  propagated exactly for it, with the noise it integrates drawn from its exact
  covariance (Van Loan). On a rough road the unsprung acceleration is broadband;
  linear interpolation of it errs by 4 % of the filtered signal at 400 Hz, the cubic
  by 0.1 % (tests/test_estimation_linear.py).
- ``"digital"`` (the full vehicle's default, docs/estimation-full-vehicle.md): per
  sample ``y_k = IIR(a(t_k) + b + sigma eps_k)``, white noise of standard deviation
  ``sigma`` per sample and the digital Butterworth (bilinear transform) on the samples;
  range and ADC are not modelled.

Each plant's reference results were made with its default; both layouts take either.

Channel layouts (the only code that knows a plant's state layout):

- :class:`QuarterCarSensors`: sprung and unsprung accelerometers at the damper ends,
  optional wire-type travel sensor (the rig of section 4.3, figure 13).
- :class:`SensorSpec`: the full vehicle's four sprung and four unsprung accelerometers
  at the damper ends and the IMU at the centre of mass (vertical acceleration, pitch,
  roll), giving :class:`Measurements`. Accelerometers read the dynamic acceleration
  (gravity calibrated out) along the body vertical (small angles).

Noise: every layout takes its standard normal draws of sample ``k`` from
:func:`sample_normals`: a row of a per-run table drawn once from the run's key
(:func:`noise_table`, what the full vehicle's observers prepare), or counter-based
draws from a stream seed (:func:`counter_normals`, the quarter car's sensors), or,
for a single call without either, a draw from the step's key.

Accelerometer defaults of the analog chain (the paper gives only range, sensitivity,
bandwidth, cut-off and rate):

* ``noise_density`` 100 ug/sqrt(Hz) = 9.81e-4 m/s^2/sqrt(Hz): datasheets of +/-10 g
  capacitive MEMS accelerometers list a few tens of ug/sqrt(Hz); the margin stands
  for the installation (cables, vehicle supply).
* bias 0.05 m/s^2 (about 5 mg) in magnitude: what remains after zeroing the
  channels at rest, from the temperature drift of the offset (of order
  0.1-0.5 mg/degC over tens of degC).
* ADC: 16 bit (section 5.1) over +/-10 V (assumed input span of the prototype
  controller's analog inputs) at 200 mV/g: one step is 20 V / 2^16 / (0.2 V/g)
  = 1.53 mg = 0.01497 m/s^2.
* full scale +/-10 g.

The estimators that read these sensors are in :mod:`estimation` (the paper's
estimator of section 3.1 and the sensors-then-estimator observer hook
:class:`estimation.baseline.SensorObserver` in :mod:`estimation.baseline`).
"""

from __future__ import annotations

import functools
import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
import scipy.signal

from workbench.full_vehicle import FullVehicleParams
from workbench.linear import small_matvec, van_loan
from workbench.paper import SECTION51_SENSORS
from workbench.validate import ParameterError, check_nonnegative, check_positive

__all__ = [
    "ADC_LSB_DEFAULT",
    "DISCRETISATIONS",
    "G0",
    "N_CHANNELS",
    "QC_BIAS_DEFAULT",
    "QC_TRAVEL_NOISE_DEFAULT",
    "AccelerometerSpec",
    "ChainState",
    "Measurements",
    "QuarterCarSensorState",
    "QuarterCarSensors",
    "SensorChain",
    "SensorSpec",
    "butterworth_lowpass",
    "counter_normals",
    "digital_butterworth",
    "iir_init",
    "iir_step",
    "noise_table",
    "sample_normals",
]

G0 = 9.80665  # m/s^2, standard gravity
# m/s^2: 16 bit over +/-10 V (assumed span) at 200 mV/g
ADC_LSB_DEFAULT = (
    20.0
    / 2 ** SECTION51_SENSORS["adc_bits"]
    / SECTION51_SENSORS["accelerometer_sensitivity_v_per_g"]
    * G0
)
DISCRETISATIONS = ("analog", "digital")
N_CHANNELS = 11  # full vehicle: a_s (4), a_u (4), IMU a_g, theta, phi
QC_BIAS_DEFAULT = (0.05, -0.05)  # m/s^2, sprung and unsprung accelerometer offsets
QC_TRAVEL_NOISE_DEFAULT = 2e-4  # m, white noise of the wire-type travel sensor (std per sample)


# -- noise -------------------------------------------------------------------------------
def _fmix32(h: jax.Array) -> jax.Array:
    """MurmurHash3's 32-bit finaliser (a bijective avalanche mix)."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x85EBCA6B)
    h = h ^ (h >> 13)
    h = h * jnp.uint32(0xC2B2AE35)
    return h ^ (h >> 16)


def counter_normals(seed: jax.Array, k: jax.Array, n: int, dtype=float) -> jax.Array:
    """``n`` standard normal draws for sample ``k`` of the stream ``seed`` (counter-based).

    Each draw ``j`` hashes the counter ``n k + j`` with the seed by two rounds of
    the MurmurHash3 finaliser, maps the 32-bit result to a uniform on (0, 1) and
    pairs of uniforms to normals by the Box-Muller transform. Draws depend only on
    ``(seed, k, j)``, so a replay reproduces them, and the generator costs a few
    integer operations: in the jitted loop on CPU a threefry call
    (``jax.random``) per control period costs more than the plant's integration.
    """
    seed = jnp.asarray(seed).astype(jnp.uint32)
    s0 = _fmix32(seed ^ jnp.uint32(0x5BD1E995))
    s1 = _fmix32(s0 + jnp.uint32(0x9E3779B9))
    m = 2 * ((n + 1) // 2)
    c = jnp.asarray(k).astype(jnp.uint32) * jnp.uint32(m) + jnp.arange(m, dtype=jnp.uint32)
    h = _fmix32(_fmix32(c ^ s0) + s1)
    u = (h.astype(dtype) + 0.5) * 2.0**-32
    half = m // 2
    r = jnp.sqrt(-2.0 * jnp.log(u[:half]))
    th = 2.0 * jnp.pi * u[half:]
    return jnp.concatenate([r * jnp.cos(th), r * jnp.sin(th)])[:n]


def noise_table(key: jax.Array, n_samples: int, n: int) -> jax.Array:
    """Standard normal draws ``(n_samples, n)`` of a whole run, row ``k`` for sample ``k``.

    Drawn from ``key`` in float32 (a third cheaper than float64, and most of the sensor
    chain's cost in a large batch) and stored in float64; noise needs no more than 7
    digits.
    """
    table = jax.random.normal(key, (n_samples, n), dtype=jnp.float32)
    return table.astype(jnp.result_type(float))


def sample_normals(k, n: int, *, table=None, seed=None, key=None, dtype=float) -> jax.Array:
    """The ``n`` standard normal draws of sample ``k`` of a sensor set.

    Row ``k`` of ``table`` (:func:`noise_table`; clipped to the table) when given; else
    the counter-based draws of stream ``seed`` (:func:`counter_normals`); else a draw
    from ``key``.
    """
    if table is not None:
        return table[jnp.clip(k, 0, table.shape[0] - 1)]
    if seed is not None:
        return counter_normals(seed, k, n, dtype)
    if key is None:
        raise ParameterError("sample_normals: give one of table, seed or key")
    return jax.random.normal(key, (n,), dtype=dtype)


# -- low-pass realisations ---------------------------------------------------------------
def butterworth_lowpass(order: int, cutoff_hz: float):
    """Analog Butterworth low-pass ``(A, B, C)`` with unit DC gain, states in signal units.

    A cascade of second-order sections ``y'' + 2 zeta w y' + w^2 y = w^2 u`` (states
    ``[y, y'/w]``) and, for odd orders, one first-order section ``y' = w (u - y)``;
    ``zeta_k = sin((2k + 1) pi / (2 order))``.
    """
    if not (isinstance(order, int) and 1 <= order <= 8):
        raise ParameterError(f"butterworth_lowpass: order = {order!r} must be an integer in [1, 8]")
    check_positive("butterworth_lowpass", "cutoff_hz", cutoff_hz)
    w = 2.0 * math.pi * float(cutoff_hz)
    blocks = []  # (A_i, B_i, C_i) of each section, u_i = y_{i-1}
    for k in range(order // 2):
        zeta = math.sin((2 * k + 1) * math.pi / (2 * order))
        blocks.append(
            (
                w * np.array([[0.0, 1.0], [-1.0, -2.0 * zeta]]),
                np.array([0.0, w]),
                np.array([1.0, 0.0]),
            )
        )
    if order % 2:
        blocks.append((np.array([[-w]]), np.array([w]), np.array([1.0])))
    a = np.zeros((order, order))
    b = np.zeros(order)
    i = 0
    prev_c = None
    for ai, bi, ci in blocks:
        m = ai.shape[0]
        a[i : i + m, i : i + m] = ai
        if prev_c is None:
            b[i : i + m] = bi
        else:
            j, cprev = prev_c
            a[i : i + m, j : j + cprev.size] += np.outer(bi, cprev)
        prev_c = (i, ci)
        i += m
    c = np.zeros(order)
    j, cl = prev_c
    c[j : j + cl.size] = cl
    return a, b, c


@functools.lru_cache(maxsize=64)
def digital_butterworth(order: int, cutoff_hz: float, rate_hz: float) -> tuple[tuple, tuple]:
    """``(b, a)`` of the digital Butterworth low-pass (bilinear transform) at ``rate_hz``."""
    b, a = scipy.signal.butter(order, cutoff_hz, btype="low", fs=rate_hz)
    return tuple(float(v) for v in b), tuple(float(v) for v in a)


def iir_init(order: int, n: int) -> jax.Array:
    """State ``(order, n)`` at rest of :func:`iir_step` on ``n`` channels."""
    return jnp.zeros((order, n))


def iir_step(b: tuple, a: tuple, z: jax.Array, x: jax.Array):
    """Direct form II transposed, one sample for every channel; ``a[0] = 1``.

    Returns ``(z, y)``.
    """
    y = b[0] * x + z[0]
    order = len(a) - 1
    rows = [z[k + 1] + b[k + 1] * x - a[k + 1] * y for k in range(order - 1)]
    rows.append(b[order] * x - a[order] * y)
    return jnp.stack(rows), y


# -- the chain ---------------------------------------------------------------------------
class AccelerometerSpec(eqx.Module):
    """One accelerometer type and its acquisition (defaults in the module docstring).

    Attributes
    ----------
    noise_density : float
        One-sided amplitude spectral density of the white sensor noise [m/s^2/sqrt(Hz)].
    adc_lsb : float
        ADC step [m/s^2]; 0 disables quantisation.
    full_scale : float
        Measuring range +/- [m/s^2].
    """

    noise_density: float = 100e-6 * G0
    # static: whether to quantise at all is decided when the loop is traced
    adc_lsb: float = eqx.field(static=True, default=ADC_LSB_DEFAULT)
    full_scale: float = SECTION51_SENSORS["accelerometer_range_g"] * G0

    def __check_init__(self) -> None:
        check_nonnegative("AccelerometerSpec", "noise_density", self.noise_density)
        check_nonnegative("AccelerometerSpec", "adc_lsb", self.adc_lsb)
        check_positive("AccelerometerSpec", "full_scale", self.full_scale)

    @property
    def noise_intensity(self) -> float:
        """Two-sided intensity of the continuous noise, ``rho^2 / 2`` [(m/s^2)^2 s]."""
        return 0.5 * float(self.noise_density) ** 2

    @property
    def quantisation_variance(self) -> float:
        """Variance of a rounding error uniform over one step, ``lsb^2 / 12`` [(m/s^2)^2]."""
        return float(self.adc_lsb) ** 2 / 12.0


class ChainState(NamedTuple):
    """Analog chain: low-pass states ``q`` (channels, order); last kinematics (channels,
    3): a, v, z."""

    q: jax.Array
    kin_prev: jax.Array


class SensorChain(eqx.Module):
    """``n_channels`` sensors of one kind with the same spec and anti-alias low-pass.

    Attributes
    ----------
    bias : (n_channels,)
        Constant offset of each channel [channel unit, m/s^2 for accelerometers].
    spec : AccelerometerSpec
        Noise density, ADC step and range (``"analog"``).
    noise_std : (n_channels,) or None
        White noise per sample [channel unit] (``"digital"``).
    rate_hz, lowpass_hz, lowpass_order
        Sample rate [Hz], low-pass cut-off [Hz] and order.
    discretisation : str
        ``"analog"`` or ``"digital"`` (module docstring).

    An analog chain is built with concrete numbers (its discretisation runs once,
    here); a digital one may be built inside a traced function.
    """

    spec: AccelerometerSpec
    bias: jax.Array
    noise_std: jax.Array | None
    rate_hz: float = eqx.field(static=True)
    lowpass_hz: float = eqx.field(static=True)
    lowpass_order: int = eqx.field(static=True)
    discretisation: str = eqx.field(static=True)
    lp_a: jax.Array | None
    lp_b: jax.Array | None
    lp_c: jax.Array | None
    lp_dc: jax.Array | None
    phi: jax.Array | None
    gamma: jax.Array | None
    step_matrix: jax.Array | None
    noise_chol: jax.Array | None
    stationary_chol: jax.Array | None

    def __init__(
        self,
        bias,
        spec: AccelerometerSpec | None = None,
        *,
        rate_hz: float = SECTION51_SENSORS["rate_hz"],
        lowpass_hz: float = SECTION51_SENSORS["lowpass_hz"],
        lowpass_order: int = 2,
        discretisation: str = "analog",
        noise_std=None,
    ) -> None:
        o = "SensorChain"
        if discretisation not in DISCRETISATIONS:
            raise ParameterError(
                f"{o}.discretisation = {discretisation!r}; allowed: {', '.join(DISCRETISATIONS)}"
            )
        check_positive(o, "rate_hz", rate_hz)
        check_positive(o, "lowpass_hz", lowpass_hz)
        if not lowpass_hz < 0.5 * rate_hz:
            raise ParameterError(
                f"{o}.lowpass_hz = {lowpass_hz} Hz must be below the Nyquist frequency "
                f"{0.5 * rate_hz} Hz of rate_hz = {rate_hz} Hz"
            )
        if not (isinstance(lowpass_order, int) and 1 <= lowpass_order <= 8):
            raise ParameterError(f"{o}.lowpass_order = {lowpass_order!r} must be an integer 1..8")
        self.spec = AccelerometerSpec() if spec is None else spec
        self.rate_hz = float(rate_hz)
        self.lowpass_hz = float(lowpass_hz)
        self.lowpass_order = int(lowpass_order)
        self.discretisation = discretisation
        if discretisation == "digital":
            if noise_std is None:
                raise ParameterError(f"{o}: the digital discretisation needs noise_std per sample")
            self.bias = jnp.asarray(bias)
            self.noise_std = jnp.asarray(noise_std)
            if self.bias.ndim != 1 or self.noise_std.shape != self.bias.shape:
                raise ParameterError(
                    f"{o}: bias {self.bias.shape} and noise_std {self.noise_std.shape} must both "
                    "have shape (n_channels,)"
                )
            self.lp_a = self.lp_b = self.lp_c = self.lp_dc = None
            self.phi = self.gamma = self.step_matrix = None
            self.noise_chol = self.stationary_chol = None
            return
        if noise_std is not None:
            raise ParameterError(
                f"{o}: noise_std is for the digital discretisation; the analog chain takes "
                "spec.noise_density"
            )
        bias = np.atleast_1d(np.asarray(bias, dtype=float))
        if bias.ndim != 1:
            raise ParameterError(f"{o}.bias has shape {bias.shape}; expected (n_channels,)")
        self.bias = jnp.asarray(bias)
        self.noise_std = None
        a, b, c = butterworth_lowpass(self.lowpass_order, self.lowpass_hz)
        dt = 1.0 / self.rate_hz
        self.lp_a, self.lp_b, self.lp_c = jnp.asarray(a), jnp.asarray(b), jnp.asarray(c)
        self.lp_dc = jnp.asarray(-np.linalg.solve(a, b))  # state at rest for a unit input
        self.phi, self.gamma = (jnp.asarray(m) for m in _cubic_input_response(a, b, dt))
        w = np.outer(b, b) * self.spec.noise_intensity
        qd = np.asarray(van_loan(jnp.asarray(a), jnp.asarray(w), dt))
        p_inf = scipy.linalg.solve_continuous_lyapunov(a, -w)
        self.noise_chol = jnp.asarray(_chol(qd))
        self.stationary_chol = jnp.asarray(_chol(0.5 * (p_inf + p_inf.T)))
        self.step_matrix = jnp.concatenate([self.phi, self.gamma, self.noise_chol], axis=1)

    @property
    def n_channels(self) -> int:
        return int(self.bias.shape[0])

    @property
    def dt(self) -> float:
        return 1.0 / self.rate_hz

    @property
    def n_noise(self) -> int:
        """Standard normal draws per sample: ``n_channels * lowpass_order`` (analog: the
        noise the filter integrates over the period), ``n_channels`` (digital)."""
        if self.discretisation == "digital":
            return self.n_channels
        return self.n_channels * self.lowpass_order

    def init(self):
        """State at rest: :class:`ChainState` (analog), the IIR state (digital)."""
        k, n = self.n_channels, self.lowpass_order
        if self.discretisation == "digital":
            return iir_init(n, k)
        return ChainState(jnp.zeros((k, n)), jnp.zeros((k, 3)))

    def lowpass_coefficients(self) -> tuple[tuple, tuple]:
        """``(b, a)`` of the digital Butterworth low-pass."""
        return digital_butterworth(self.lowpass_order, self.lowpass_hz, self.rate_hz)

    def add_noise(self, value: jax.Array, eps: jax.Array) -> jax.Array:
        """Digital chain: the sample before the low-pass, ``value + bias + noise_std eps``."""
        return value + self.bias + self.noise_std * eps

    def lowpass(self, state: jax.Array, raw: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Digital chain: the low-pass on one sample ``raw`` (n_channels,)."""
        b, a = self.lowpass_coefficients()
        return iir_step(b, a, state, raw)

    def sample(self, state, kin: jax.Array, eps: jax.Array, first: jax.Array):
        """Advance to the next sample given the true kinematics of each measuring point.

        ``kin`` (n_channels, 3) holds acceleration [m/s^2], velocity [m/s] and
        displacement [m] now (the digital chain reads only the first column; it also
        takes ``kin`` of shape (n_channels,)); ``eps`` (n_channels, n_noise /
        n_channels) are standard normal draws. On the ``first`` sample the analog
        filter starts at rest on the acceleration (DC gain 1) with its noise states from
        their stationary distribution. (The flag comes from the loop's time: a boolean
        carried in the loop state makes XLA's CPU loop several times slower.) Returns
        ``(state, y)``.
        """
        if self.discretisation == "digital":
            value = kin[:, 0] if kin.ndim == 2 else kin
            return self.lowpass(state, self.add_noise(value, eps.reshape(self.n_channels)))
        q_ss = kin[:, 0:1] * self.lp_dc[None, :]
        q_start = q_ss + small_matvec(self.stationary_chol, eps)
        # one fused product: [q, kin_prev, kin, eps] @ [Phi, Gamma, L]^T per channel
        v = jnp.concatenate([state.q, state.kin_prev, kin, eps], axis=1)
        q_run = small_matvec(self.step_matrix, v)
        q = jnp.where(first, q_start, q_run)
        y = jnp.sum(q * self.lp_c[None, :], axis=1) + self.bias
        fs = self.spec.full_scale
        y = jnp.clip(y, -fs, fs)
        lsb = self.spec.adc_lsb
        if float(lsb) > 0.0:
            y = lsb * jnp.round(y / lsb)
        return ChainState(q, kin), y


# -- quarter car --------------------------------------------------------------------------
class QuarterCarSensorState(NamedTuple):
    accel: Any


class QuarterCarSensors(eqx.Module):
    """Quarter-car layout: ``y = [a_s, a_u]`` [m/s^2], plus ``x_rel`` [m] with the travel sensor.

    One accelerometer on the sprung mass at the top of the damper, one at its lower end
    (unsprung), and optionally a wire-type displacement sensor across the suspension
    (the rig of section 4.3, figure 13). The coil current is read from the current
    driver (it is the damper's known input).

    Attributes
    ----------
    accel : SensorChain
        The two accelerometers (channel 0 sprung, 1 unsprung).
    travel_sensor : bool
        Whether the suspension-travel sensor is fitted.
    travel_noise : float
        Its white noise, standard deviation per sample [m].
    seed : int
        Stream of the sensor noise (:func:`counter_normals`); :meth:`with_seed` gives
        the same sensors with another stream.
    """

    accel: SensorChain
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
        discretisation: str = "analog",
        noise_std=None,
    ) -> None:
        check_nonnegative("QuarterCarSensors", "travel_noise", travel_noise)
        self.seed = jnp.asarray(seed, dtype=jnp.uint32)
        if noise_std is not None:
            noise_std = np.broadcast_to(np.asarray(noise_std, dtype=float), np.shape(bias))
        self.accel = SensorChain(
            bias,
            spec,
            rate_hz=rate_hz,
            lowpass_hz=lowpass_hz,
            lowpass_order=lowpass_order,
            discretisation=discretisation,
            noise_std=noise_std,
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
        ``key`` is not used (see :func:`counter_normals`). Returns ``(state, y,
        current)``: the measurement vector and the coil current [A].
        """
        n_acc = self.accel.n_noise
        k = jnp.round(t * self.rate_hz).astype(jnp.int32)
        n = n_acc + (1 if self.travel_sensor else 0)
        eps = sample_normals(k, n, seed=self.seed, dtype=x.dtype)
        # kinematics of the sprung and unsprung measuring points: a, v, z
        kin = jnp.stack([jnp.stack([xdot[2], x[2], x[0]]), jnp.stack([xdot[3], x[3], x[1]])])
        acc_state, y = self.accel.sample(
            state.accel, kin, eps[:n_acc].reshape(self.accel.n_channels, -1), k == 0
        )
        if self.travel_sensor:
            x_rel = x[0] - x[1] + self.travel_noise * eps[n_acc]
            y = jnp.concatenate([y, x_rel[None]])
        return QuarterCarSensorState(acc_state), y, x[5]


# -- full vehicle -------------------------------------------------------------------------
class Measurements(NamedTuple):
    """One sample of the full vehicle's sensor set (after the low-pass), SI units."""

    a_s: jax.Array  # (4,) body accelerometers above the dampers [m/s^2]
    a_u: jax.Array  # (4,) wheel-side accelerometers [m/s^2]
    a_g: jax.Array  # IMU vertical acceleration at the centre of mass [m/s^2]
    theta: jax.Array  # IMU pitch angle [rad]
    phi: jax.Array  # IMU roll angle [rad]


class SensorSpec(eqx.Module):
    """Full-vehicle layout of section 5.1 (noise std and bias per sensor type, SI units).

    The 11 channels ``[a_s (4), a_u (4), a_g, theta, phi]`` run through one digital
    :class:`SensorChain` (:meth:`chain`).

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

    def chain(self) -> SensorChain:
        """The 11 channels as one digital :class:`SensorChain` (noise and bias per channel)."""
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
        return SensorChain(
            bias,
            rate_hz=self.rate_hz,
            lowpass_hz=self.lowpass_hz,
            lowpass_order=self.lowpass_order,
            discretisation="digital",
            noise_std=std,
        )

    def init(self) -> jax.Array:
        """Low-pass filter state."""
        return iir_init(self.lowpass_order, N_CHANNELS)

    def true_channels(self, plant, x, xdot, params: FullVehicleParams) -> jax.Array:
        """The 11 noise-free channels ``[a_s (4), a_u (4), a_g, theta, phi]``."""
        a_s = plant.sprung_acc(xdot, params)
        return jnp.concatenate([a_s, xdot[10:14], jnp.stack([xdot[7], x[1], x[2]])])

    def sample(self, plant, x, xdot, params, key, normal=None) -> jax.Array:
        """The 11 channels as sampled, with noise and bias, before the low-pass.

        ``normal`` (11,) are the standard normal draws for this sample; when absent
        they are drawn from ``key`` (:func:`sample_normals`).
        """
        raw = self.true_channels(plant, x, xdot, params)
        if normal is None:
            normal = sample_normals(None, N_CHANNELS, key=key, dtype=raw.dtype)
        return self.chain().add_noise(raw, normal)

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
        return digital_butterworth(self.lowpass_order, float(self.lowpass_hz), float(self.rate_hz))

    def lowpass(self, state, raw: jax.Array) -> tuple[jax.Array, jax.Array]:
        """The anti-alias Butterworth low-pass on one raw sample (11,) of the channels."""
        b, a = self.lowpass_coefficients()
        return iir_step(b, a, state, raw)


def _cubic_input_response(a: np.ndarray, b: np.ndarray, dt: float):
    """``(Phi, Gamma)``: ``q(dt) = Phi q(0) + Gamma [a0, v0, z0, a1, v1, z1]``.

    The input ``u(t) = a0 + d1 t + d2 t^2 / 2 + d3 t^3 / 6`` takes the values ``a0``,
    ``a1`` at the ends and integrates to ``v1 - v0`` and, once more, to
    ``z1 - z0 - v0 dt``; ``e^{M dt}`` of the filter driven by the polynomial's
    derivative chain gives its response.
    """
    n = a.shape[0]
    m = np.zeros((n + 4, n + 4))
    m[:n, :n] = a
    m[:n, n] = b
    m[n, n + 1] = m[n + 1, n + 2] = m[n + 2, n + 3] = 1.0
    e = scipy.linalg.expm(m * dt)
    phi, g_poly = e[:n, :n], e[:n, n : n + 4]  # responses to a0, d1, d2, d3
    t = dt
    # In scaled coefficients c_j = d_j t^j the conditions are well conditioned:
    # [a1 - a0, ((v1 - v0) - a0 t) / t, ((z1 - z0 - v0 t) - a0 t^2/2) / t^2] = Mc c
    mc = np.array([[1.0, 1 / 2, 1 / 6], [1 / 2, 1 / 6, 1 / 24], [1 / 6, 1 / 24, 1 / 120]])
    # rows of that vector in terms of [a0, v0, z0, a1, v1, z1]
    r = np.array(
        [
            [-1.0, 0.0, 0.0, 1.0, 0.0, 0.0],
            [-1.0, -1.0 / t, 0.0, 0.0, 1.0 / t, 0.0],
            [-0.5, -1.0 / t, -1.0 / t**2, 0.0, 0.0, 1.0 / t**2],
        ]
    )
    c = np.linalg.solve(mc, r)  # (3, 6)
    g_scaled = g_poly[:, 1:] / np.array([t, t**2, t**3])[None, :]
    gamma = np.outer(g_poly[:, 0], [1.0, 0, 0, 0, 0, 0]) + g_scaled @ c
    return phi, gamma


def _chol(m: np.ndarray) -> np.ndarray:
    """A square root ``L`` with ``L L^T = m`` of a PSD matrix (eigen-decomposition)."""
    m = 0.5 * (m + m.T)
    if not np.any(m):
        return np.zeros_like(m)
    w, v = np.linalg.eigh(m)
    return v @ np.diag(np.sqrt(np.clip(w, 0.0, None)))
