"""Road profiles: ISO 8608 random roads (eq. 11-12) and deterministic signals.

ISO 8608 convention used throughout: displacement PSD ``G_d(n)`` one-sided,
reference spatial frequency ``n0 = 0.1`` cycles/m, waviness ``w = 2``, class
values the geometric mean of each class band (A = 16e-6 m^3, B = 64e-6 m^3, ...,
each band a factor 2 either side of its mean).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench.validate import ParameterError

__all__ = [
    "ISO8608_CLASSES",
    "N0",
    "SampledRoad",
    "SineRoad",
    "iso8608_band",
    "iso8608_gd",
    "iso8608_harmonics",
    "iso8608_white_noise",
    "kmh_to_ms",
]

N0 = 0.1  # cycles/m, ISO 8608 reference spatial frequency
ISO8608_CLASSES = "ABCDEFGH"


def kmh_to_ms(speed_kmh: float) -> float:
    """Convert km/h to m/s, rejecting non-positive speeds."""
    if not (isinstance(speed_kmh, int | float) and math.isfinite(speed_kmh) and speed_kmh > 0):
        raise ParameterError(f"speed_kmh = {speed_kmh!r} must be a finite number > 0")
    return float(speed_kmh) / 3.6


def iso8608_gd(road_class: str) -> float:
    """Geometric-mean ``G_d(n0)`` of an ISO 8608 class [m^3], n0 = 0.1 cycles/m."""
    if not isinstance(road_class, str) or road_class.upper() not in ISO8608_CLASSES:
        raise ParameterError(
            f"road_class = {road_class!r} is not an ISO 8608 class; allowed: "
            f"{', '.join(ISO8608_CLASSES)}"
        )
    k = ISO8608_CLASSES.index(road_class.upper())
    return 16e-6 * 4.0**k


def iso8608_band(road_class: str) -> tuple[float, float]:
    """Lower and upper ``G_d(n0)`` bounds of a class [m^3] (A starts at 0)."""
    gd = iso8608_gd(road_class)
    lo = 0.0 if road_class.upper() == "A" else gd / 2.0
    return lo, gd * 2.0


class SampledRoad(eqx.Module):
    """Road displacement sampled every ``dt`` seconds, linearly interpolated.

    ``values`` has shape ``(n,)`` for one track or ``(n, k)`` for ``k`` wheels. The
    simulator refuses a run longer than :attr:`duration` unless ``extend`` is true,
    which holds the last value beyond the last sample.
    """

    values: jax.Array
    dt: float = eqx.field(static=True)
    extend: bool = eqx.field(static=True, default=False)

    def __call__(self, t: jax.Array) -> jax.Array:
        s = t / self.dt
        i = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, self.values.shape[0] - 2)
        w = jnp.clip(s - i, 0.0, 1.0)
        lo, hi = self.values[i], self.values[i + 1]
        return lo + (hi - lo) * w

    @property
    def duration(self) -> float:
        return (self.values.shape[0] - 1) * self.dt

    @property
    def t(self) -> np.ndarray:
        return np.arange(self.values.shape[0]) * self.dt


class SineRoad(eqx.Module):
    """``z_r(t) = amplitude sin(2 pi f t + phase)``; smooth, for convergence tests."""

    amplitude: float
    frequency: float
    phase: float = 0.0

    def __call__(self, t: jax.Array) -> jax.Array:
        return self.amplitude * jnp.sin(2.0 * jnp.pi * self.frequency * t + self.phase)


def _check_duration(duration: float, dt: float) -> int:
    if not (math.isfinite(duration) and duration > 0):
        raise ParameterError(f"duration = {duration!r} s must be > 0")
    if not (math.isfinite(dt) and dt > 0):
        raise ParameterError(f"dt = {dt!r} s must be > 0")
    return math.ceil(duration / dt - 1e-9) + 1


def iso8608_white_noise(
    key: jax.Array,
    gd: float,
    speed: float,
    duration: float,
    dt: float,
    *,
    n1: float = 0.011,
    paper_eq12_scaling: bool = False,
) -> SampledRoad:
    """Filtered-white-noise road of eq. (12), sampled exactly (Ornstein-Uhlenbeck).

    ``z_r' = -2 pi n1 v z_r + b w(t)`` with unit-intensity white noise ``w``.
    The one-sided spatial PSD is ``G_d(n) = G_d(n0) n0^2 / (n^2 + n1^2)`` when
    ``b = 2 pi n0 sqrt(G_d(n0) v / 2)``; eq. (12) as printed has
    ``b = 2 pi n0 sqrt(G_d(n0) v)``, which doubles the PSD (``paper_eq12_scaling=True``).

    Parameters
    ----------
    key : PRNG key.
    gd : ``G_d(n0)`` at n0 = 0.1 cycles/m [m^3].
    speed : vehicle speed [m/s].
    duration, dt : length and sampling step of the signal [s].
    n1 : lower cut-off spatial frequency [cycles/m] (eq. 12's undefined n1).
    """
    if not (gd >= 0 and math.isfinite(gd)):
        raise ParameterError(f"gd = {gd!r} m^3 must be a finite number >= 0")
    if not (speed > 0 and math.isfinite(speed)):
        raise ParameterError(f"speed = {speed!r} m/s must be > 0")
    n = _check_duration(duration, dt)
    a = 2.0 * math.pi * n1 * speed
    b2 = (2.0 * math.pi * N0) ** 2 * gd * speed * (1.0 if paper_eq12_scaling else 0.5)
    phi = math.exp(-a * dt)
    q = b2 * (1.0 - phi**2) / (2.0 * a)  # exact discrete noise variance
    k0, k1 = jax.random.split(key)
    z0 = jax.random.normal(k0) * math.sqrt(b2 / (2.0 * a))  # stationary start
    xi = jax.random.normal(k1, (n - 1,)) * math.sqrt(q)

    def step(z, e):
        zn = phi * z + e
        return zn, zn

    _, zs = jax.lax.scan(step, z0, xi)
    return SampledRoad(jnp.concatenate([z0[None], zs]), dt)


def iso8608_harmonics(
    key: jax.Array,
    gd: float,
    speed: float,
    duration: float,
    dt: float,
    *,
    n_min: float = 0.011,
    n_max: float = 10.0,
    n_harmonics: int = 2000,
) -> SampledRoad:
    """Sum-of-harmonics road (spectral method) with ``G_d(n) = G_d(n0) (n/n0)^-2``.

    Log-spaced spatial frequencies in ``[n_min, n_max]`` cycles/m, amplitudes
    ``sqrt(2 G_d(n_i) dn_i)`` and uniform random phases.
    """
    if not (gd >= 0 and math.isfinite(gd)):
        raise ParameterError(f"gd = {gd!r} m^3 must be a finite number >= 0")
    if not (speed > 0 and math.isfinite(speed)):
        raise ParameterError(f"speed = {speed!r} m/s must be > 0")
    n = _check_duration(duration, dt)
    edges = np.geomspace(n_min, n_max, n_harmonics + 1)
    nc = np.sqrt(edges[1:] * edges[:-1])
    dn = np.diff(edges)
    amp = jnp.asarray(np.sqrt(2.0 * gd * (nc / N0) ** -2.0 * dn))
    phase = jax.random.uniform(key, (n_harmonics,), maxval=2.0 * jnp.pi)
    x = jnp.arange(n) * dt * speed  # distance travelled [m]
    omega = jnp.asarray(2.0 * np.pi * nc)

    def one(carry, args):
        a, w, p = args
        return carry + a * jnp.sin(w * x + p), None

    z, _ = jax.lax.scan(one, jnp.zeros(n), (amp, omega, phase))
    return SampledRoad(z, dt)
