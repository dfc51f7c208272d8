"""Accelerometer signal chain of section 5.1: sensor noise, anti-alias low-pass, ADC.

Per channel, in continuous time::

    a_f' = lowpass(a(t) + n(t))          n: white, one-sided density rho [m/s^2/sqrt(Hz)]
    y_k  = Q_lsb(clip(a_f(t_k) + b, +/- full_scale))

with ``b`` a constant bias and ``Q_lsb`` rounding to the ADC step. The low-pass is a
Butterworth filter (100 Hz, section 5.1; order a parameter) realised as a cascade
of sections whose states are the filtered signal and its derivative over the
cut-off angular frequency, so every state is in m/s^2. The chain is sampled at
the sensor rate (400 Hz, section 5.1) and sees the plant only there. Between two
samples the filter's input is the cubic that matches the accelerations at both
samples and the velocity and displacement increments of the measuring point over
the period (the exact first and second integrals of the acceleration), and the
filter is propagated exactly for it, with the noise it integrates drawn from its
exact covariance (Van Loan). On a rough road the unsprung acceleration is
broadband (the tyre passes the road's roughness on); linear interpolation of it
(first-order hold) errs by 4 % of the filtered signal at 400 Hz, the cubic by
0.1 % (tests/test_estimation_linear.py).

Defaults (the paper gives only range, sensitivity, bandwidth, cut-off and rate):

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
"""

from __future__ import annotations

import math
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from estimation.linear import small_matvec, van_loan
from workbench.paper import SECTION51_SENSORS
from workbench.validate import ParameterError, check_nonnegative, check_positive

__all__ = [
    "ADC_LSB_DEFAULT",
    "G0",
    "AccelerometerChain",
    "AccelerometerSpec",
    "ChainState",
    "butterworth_lowpass",
    "counter_normals",
]

G0 = 9.80665  # m/s^2, standard gravity
# m/s^2: 16 bit over +/-10 V (assumed span) at 200 mV/g
ADC_LSB_DEFAULT = (
    20.0
    / 2 ** SECTION51_SENSORS["adc_bits"]
    / SECTION51_SENSORS["accelerometer_sensitivity_v_per_g"]
    * G0
)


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
    """Low-pass states ``q`` (channels, order); last kinematics (channels, 3): a, v, z."""

    q: jax.Array
    kin_prev: jax.Array


class AccelerometerChain(eqx.Module):
    """``n_channels`` accelerometers with the same spec and anti-alias filter.

    ``bias`` (n_channels,) [m/s^2] is each channel's constant offset. Built with
    concrete numbers (the discretisation runs once, here).
    """

    spec: AccelerometerSpec
    bias: jax.Array
    rate_hz: float = eqx.field(static=True)
    lowpass_hz: float = eqx.field(static=True)
    lowpass_order: int = eqx.field(static=True)
    lp_a: jax.Array
    lp_b: jax.Array
    lp_c: jax.Array
    lp_dc: jax.Array
    phi: jax.Array
    gamma: jax.Array
    step_matrix: jax.Array
    noise_chol: jax.Array
    stationary_chol: jax.Array

    def __init__(
        self,
        bias,
        spec: AccelerometerSpec | None = None,
        *,
        rate_hz: float = SECTION51_SENSORS["rate_hz"],
        lowpass_hz: float = SECTION51_SENSORS["lowpass_hz"],
        lowpass_order: int = 2,
    ) -> None:
        o = "AccelerometerChain"
        check_positive(o, "rate_hz", rate_hz)
        check_positive(o, "lowpass_hz", lowpass_hz)
        if not lowpass_hz < 0.5 * rate_hz:
            raise ParameterError(
                f"{o}.lowpass_hz = {lowpass_hz} Hz must be below the Nyquist frequency "
                f"{0.5 * rate_hz} Hz of rate_hz = {rate_hz} Hz"
            )
        bias = np.atleast_1d(np.asarray(bias, dtype=float))
        if bias.ndim != 1:
            raise ParameterError(f"{o}.bias has shape {bias.shape}; expected (n_channels,)")
        self.spec = AccelerometerSpec() if spec is None else spec
        self.bias = jnp.asarray(bias)
        self.rate_hz = float(rate_hz)
        self.lowpass_hz = float(lowpass_hz)
        self.lowpass_order = int(lowpass_order)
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

    def init(self) -> ChainState:
        k, n = self.n_channels, self.lowpass_order
        return ChainState(jnp.zeros((k, n)), jnp.zeros((k, 3)))

    @property
    def n_noise(self) -> int:
        """Standard normal draws per sample, ``(n_channels, lowpass_order)``."""
        return self.n_channels * self.lowpass_order

    def sample(self, state: ChainState, kin: jax.Array, eps: jax.Array, first: jax.Array):
        """Advance to the next sample given the true kinematics of each measuring point.

        ``kin`` (n_channels, 3) holds acceleration [m/s^2], velocity [m/s] and
        displacement [m] now; ``eps`` (n_channels, lowpass_order) are standard normal
        draws for the noise the filter integrates over the period. On the ``first``
        sample the filter starts at rest on the acceleration (DC gain 1) with its noise
        states from their stationary distribution. (The flag comes from the loop's
        time: a boolean carried in the loop state makes XLA's CPU loop several times
        slower.) Returns ``(state, y)`` [m/s^2].
        """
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
