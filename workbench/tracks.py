"""Four-wheel road inputs: proving-ground tracks of Table 5 and ISO 8608 roads.

A track is a pair of longitudinal profiles, left and right wheel track, as functions
of the distance ``x`` [m] along the road. The front axle is at ``x = 0`` at ``t = 0``
and moves at the constant speed ``v``; the rear wheels see the same profiles
``wheelbase / v`` seconds later. The road is flat (zero) for ``x < 0``. Corners are
ordered LF, RF, LR, RR as in :mod:`workbench.full_vehicle`.

The paper gives no track dimensions (section 5.2, figure 18); every dimension here
is a keyword with a default (see :data:`TRACK_DIMENSIONS` and docs/full-vehicle.md).
Sharp edges (pits, bumps, block joints) reach the wheel through a tyre enveloping
filter, a moving average over the contact length ``contact_length_m``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from workbench.paper import TABLE5_SPEEDS_KMH, TABLE5_TARGET_MODES
from workbench.roads import SampledRoad, iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.validate import ParameterError

__all__ = [
    "TABLE5_SPEEDS_KMH",
    "TABLE5_TARGET_MODES",
    "TRACK_DIMENSIONS",
    "TRACK_NAMES",
    "Track",
    "four_wheel_road",
    "make_track",
    "white_noise_road",
]

_COMMON = {
    "contact_length_m": (0.15, 0.0, 1.0, "tyre enveloping length (moving average) [m]"),
    "dx_m": (0.002, 1e-4, 0.05, "spatial sampling step of the profile [m]"),
}
_CHOICES = {
    "layout": ("sequential", "side_by_side"),
    "road_class": tuple("ABCDEFGH"),
    "base_road_class": ("none", *"ABCDEFGH"),
}
# Paved tracks lie on ground with long-wave unevenness: an optional ISO 8608 base.
_BASE = {
    "base_road_class": ("A", None, None, "ISO 8608 class of the ground under the paving"),
    "base_lr_coherence": (0.0, 0.0, 1.0, "left/right correlation of the base"),
}
_INTEGERS = ("n_alternating", "n_bumps")

# [track], then one line per dimension: key, default, lo, hi | doc. A default of "-"
# is resolved at build time (a sinusoid's wavelength defaults to the wheelbase); "-"
# bounds belong to a choice, not a number.
_DIMENSIONS_TABLE = """
[same_sine]
  length_m     120   1    100000 | track length [m]
  start_m      3     0    10000  | flat lead-in before the first wave [m]
  amplitude_m  0.035 0    0.3    | wave amplitude (half peak-to-peak) [m]
  wavelength_m -     0.05 100    | wavelength [m]; default the wheelbase
[opposite_sine]
  length_m     90    1    100000 | track length [m]
  start_m      3     0    10000  | flat lead-in before the first wave [m]
  amplitude_m  0.035 0    0.3    | wave amplitude per side [m]
  wavelength_m -     0.05 100    | wavelength [m]; default the wheelbase
[torture_pits]
  length_m              70   1    100000 | track length [m]
  pit_length_m          1    0.01 5      | pit length along the road [m]
  pit_depth_m           0.07 0    0.3    | pit depth [m]
  pair_1_m              5    0    10000  | first pair of side-by-side pits (leading edge) [m]
  pair_2_m              14   0    10000  | second pair of side-by-side pits [m]
  alternating_start_m   24   0    10000  | first alternating pit (left side) [m]
  alternating_spacing_m 2.5  0.1  100    | distance between alternating pits [m]
  n_alternating         8    0    1000   | number of alternating pits (left, right, ...)
[impact_bump]
  length_m       45  1    100000 | track length [m]
  bump_height_m  0.1 0    0.3    | bump height [m]
  bump_length_m  0.5 0.01 5      | flat top length [m]
  ramp_length_m  0.1 0    1      | rise and fall length each [m]
  first_bump_m   5   0    10000  | leading edge of the first bump [m]
  bump_spacing_m 7   0.1  1000   | distance between bumps [m]
  n_bumps        4   1    1000   | number of bumps per side
  right_offset_m 0.2 -5   5      | right bumps this far behind the left ones [m]
[belgian_block]
  length_m           45    1    100000 | track length [m]
  start_m            3     0    10000  | start of the paving [m]
  fade_m             1     0    100    | linear fade-in of the paving [m]
  block_length_min_m 0.12  0.01 2      | shortest block [m]
  block_length_max_m 0.22  0.01 2      | longest block [m]
  block_height_std_m 0.002 0    0.1    | std of block top heights [m]
  joint_width_m      0.015 0    0.2    | joint (gap) width [m]
  joint_depth_m      0.004 0    0.1    | joint depth below the mean top [m]
[cobblestone]
  length_m           45    1    100000 | track length [m]
  start_m            3     0    10000  | start of the paving [m]
  fade_m             1     0    100    | linear fade-in of the paving [m]
  stone_length_min_m 0.25  0.01 3      | shortest stone [m]
  stone_length_max_m 0.45  0.01 3      | longest stone [m]
  stone_height_min_m 0.003 0    0.2    | lowest dome height [m]
  stone_height_max_m 0.01  0    0.2    | highest dome height [m]
[washboard]
  length_m     70   1    100000 | track length [m]
  start_m      3    0    10000  | flat lead-in [m]
  amplitude_m  0.01 0    0.2    | corrugation amplitude [m]
  wavelength_m 0.7  0.05 20     | corrugation wavelength [m]
[iso8608]
  length_m     300   1      1e+06 | track length [m]
  road_class   C     -      -     | ISO 8608 class A-H
  lr_coherence 0     0      1     | left/right correlation (0 independent, 1 identical)
  n1_per_m     0.011 0.0001 1     | low cut-off spatial frequency of eq. (12) [1/m]
  start_m      3     0      10000 | flat lead-in [m]
  fade_m       5     0      1000  | linear fade-in after start_m [m]
"""


def _dimension(key: str, text: str) -> Any:
    if text == "-":
        return None
    if key in _INTEGERS:
        return int(text)
    if key in _CHOICES:
        return text
    return float(text)


def _dimensions(text: str) -> dict[str, dict[str, tuple[Any, float, float, str]]]:
    dims: dict[str, dict[str, tuple[Any, float, float, str]]] = {}
    track = ""
    for line in text.strip().splitlines():
        if line.startswith("["):
            track = line.strip("[] ")
            continue
        values, doc = line.split("|", 1)
        key, *nums = values.split()
        dims.setdefault(track, {})[key] = (*(_dimension(key, v) for v in nums), doc.strip())
    return dims


# name -> key -> (default, lo, hi, doc).
TRACK_DIMENSIONS: dict[str, dict[str, tuple[Any, float, float, str]]] = _dimensions(
    _DIMENSIONS_TABLE
)
for _name in ("belgian_block", "cobblestone"):
    TRACK_DIMENSIONS[_name].update(_BASE)
TRACK_DIMENSIONS["random_mix"] = {
    **{k: v for k, v in TRACK_DIMENSIONS["belgian_block"].items()},
    **{k: v for k, v in TRACK_DIMENSIONS["cobblestone"].items() if k.startswith("stone_")},
    "length_m": (45.0, 1.0, 1e5, "track length [m]"),
    "switch_m": (20.0, 0.0, 1e4, "Belgian block before, cobblestone after (sequential) [m]"),
    "layout": ("sequential", None, None, "'sequential' or 'side_by_side' (left BB, right CS)"),
}
for _dims in TRACK_DIMENSIONS.values():
    _dims.update(_COMMON)
TRACK_NAMES = tuple(TRACK_DIMENSIONS)


@dataclass(frozen=True)
class Track:
    """A named track with its dimensions (SI, see :data:`TRACK_DIMENSIONS`)."""

    name: str
    dims: dict[str, Any] = field(default_factory=dict)

    @property
    def length_m(self) -> float:
        return float(self.dims["length_m"])

    def grid(self, wheelbase: float) -> np.ndarray:
        """Distances where the profiles are sampled, from behind the rear axle to the end."""
        dx = float(self.dims["dx_m"])
        return np.arange(-wheelbase - 1.0, self.length_m + dx, dx)

    def profiles(self, x: np.ndarray, wheelbase: float, seed: int = 0):
        """Left and right profiles [m] at distances ``x`` [m], after tyre enveloping."""
        left, right = _RAW[self.name](self, np.asarray(x, dtype=float), wheelbase, seed)
        left = np.where(x < 0.0, 0.0, left)
        right = np.where(x < 0.0, 0.0, right)
        dx = float(x[1] - x[0]) if len(x) > 1 else 1.0
        n = round(float(self.dims["contact_length_m"]) / dx)
        return _moving_average(left, n), _moving_average(right, n)


def _moving_average(z: np.ndarray, n: int) -> np.ndarray:
    if n <= 1:
        return z
    c = np.concatenate([[0.0], np.cumsum(z)])
    half = n // 2
    idx = np.arange(len(z))
    lo = np.clip(idx - half, 0, len(z))
    hi = np.clip(idx - half + n, 0, len(z))
    return (c[hi] - c[lo]) / np.maximum(hi - lo, 1)


def _wavelength(track: Track, wheelbase: float) -> float:
    lam = track.dims.get("wavelength_m")
    return float(wheelbase) if lam is None else float(lam)


def _sine(track, x, wheelbase, seed, antiphase: bool):
    lam = _wavelength(track, wheelbase)
    s = x - float(track.dims["start_m"])
    z = float(track.dims["amplitude_m"]) * np.sin(2.0 * np.pi * s / lam)
    left = np.where(s >= 0.0, z, 0.0)
    return left, (-left if antiphase else left)


def _box(x, start, length, ramp=0.0):
    """Unit trapezoid: rises over ``ramp`` from ``start``, flat ``length``, falls over ``ramp``."""
    if ramp <= 0.0:
        return ((x >= start) & (x < start + length)).astype(float)
    up = np.clip((x - start) / ramp, 0.0, 1.0)
    down = np.clip((start + 2 * ramp + length - x) / ramp, 0.0, 1.0)
    return np.minimum(up, down)


def _torture(track, x, wheelbase, seed):
    d = track.dims
    depth, plen = float(d["pit_depth_m"]), float(d["pit_length_m"])
    left = np.zeros_like(x)
    right = np.zeros_like(x)
    for key in ("pair_1_m", "pair_2_m"):
        pit = _box(x, float(d[key]), plen)
        left -= depth * pit
        right -= depth * pit
    for k in range(int(d["n_alternating"])):
        pit = depth * _box(
            x, float(d["alternating_start_m"]) + k * float(d["alternating_spacing_m"]), plen
        )
        if k % 2 == 0:
            left -= pit
        else:
            right -= pit
    return left, right


def _bumps(track, x, wheelbase, seed):
    d = track.dims
    h, top, ramp = float(d["bump_height_m"]), float(d["bump_length_m"]), float(d["ramp_length_m"])
    left = np.zeros_like(x)
    right = np.zeros_like(x)
    for k in range(int(d["n_bumps"])):
        x0 = float(d["first_bump_m"]) + k * float(d["bump_spacing_m"])
        left += h * _box(x, x0, top, ramp)
        right += h * _box(x, x0 + float(d["right_offset_m"]), top, ramp)
    return left, right


def _fade(x, start, fade):
    if fade <= 0.0:
        return (x >= start).astype(float)
    return np.clip((x - start) / fade, 0.0, 1.0)


def _belgian_side(d, x, rng):
    """Blocks of random length and top height separated by joints."""
    start, end = float(d["start_m"]), float(x[-1])
    lmin, lmax = float(d["block_length_min_m"]), float(d["block_length_max_m"])
    if lmin > lmax:
        raise ParameterError(f"block_length_min_m = {lmin} exceeds block_length_max_m = {lmax}")
    jw, jd, sd = (
        float(d["joint_width_m"]),
        float(d["joint_depth_m"]),
        float(d["block_height_std_m"]),
    )
    edges, heights = [start], []
    while edges[-1] < end:
        edges.append(edges[-1] + jw + rng.uniform(lmin, lmax))
        heights.append(rng.normal(0.0, sd))
    edges = np.asarray(edges)
    k = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(heights) - 1)
    z = np.asarray(heights)[k]
    in_joint = (x - edges[k]) < jw
    z = np.where(in_joint, -jd, z)
    return np.where(x >= start, z, 0.0) * _fade(x, start, float(d["fade_m"]))


def _cobble_side(d, x, rng):
    """Dome-shaped stones ``h sin(pi s / l)`` of random length and height, mean removed."""
    start, end = float(d["start_m"]), float(x[-1])
    lmin, lmax = float(d["stone_length_min_m"]), float(d["stone_length_max_m"])
    hmin, hmax = float(d["stone_height_min_m"]), float(d["stone_height_max_m"])
    if lmin > lmax:
        raise ParameterError(f"stone_length_min_m = {lmin} exceeds stone_length_max_m = {lmax}")
    if hmin > hmax:
        raise ParameterError(f"stone_height_min_m = {hmin} exceeds stone_height_max_m = {hmax}")
    edges, heights = [start], []
    while edges[-1] < end:
        edges.append(edges[-1] + rng.uniform(lmin, lmax))
        heights.append(rng.uniform(hmin, hmax))
    edges, heights = np.asarray(edges), np.asarray(heights)
    k = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, len(heights) - 1)
    s = (x - edges[k]) / (edges[k + 1] - edges[k])
    z = heights[k] * np.sin(np.pi * np.clip(s, 0.0, 1.0)) - 2.0 / np.pi * heights.mean()
    return np.where(x >= start, z, 0.0) * _fade(x, start, float(d["fade_m"]))


def _iso_pair(x, road_class, coherence, n1, seed):
    """Two ISO 8608 profiles on the grid ``x`` with correlation ``coherence``."""
    gd = iso8608_gd(road_class)
    dx = float(x[1] - x[0])
    length = float(x[-1] - x[0])
    k1, k2 = jax.random.split(jax.random.PRNGKey(seed))
    a = np.asarray(iso8608_white_noise(k1, gd, 1.0, length, dx, n1=n1).values)[: len(x)]
    b = np.asarray(iso8608_white_noise(k2, gd, 1.0, length, dx, n1=n1).values)[: len(x)]
    return a, coherence * a + math.sqrt(max(1.0 - coherence**2, 0.0)) * b


def _with_base(d, x, seed, left, right):
    if d.get("base_road_class", "none") == "none":
        return left, right
    a, b = _iso_pair(x, d["base_road_class"], float(d["base_lr_coherence"]), 0.011, seed + 7919)
    w = _fade(x, float(d["start_m"]), float(d["fade_m"]))
    return left + w * a, right + w * b


def _belgian(track, x, wheelbase, seed):
    rng = np.random.default_rng(seed)
    left, right = _belgian_side(track.dims, x, rng), _belgian_side(track.dims, x, rng)
    return _with_base(track.dims, x, seed, left, right)


def _cobble(track, x, wheelbase, seed):
    rng = np.random.default_rng(seed)
    left, right = _cobble_side(track.dims, x, rng), _cobble_side(track.dims, x, rng)
    return _with_base(track.dims, x, seed, left, right)


def _random_mix(track, x, wheelbase, seed):
    d = track.dims
    rng = np.random.default_rng(seed)
    bb = [_belgian_side(d, x, rng) for _ in range(2)]
    cs = [_cobble_side(d, x, rng) for _ in range(2)]
    if d["layout"] == "side_by_side":
        return _with_base(d, x, seed, bb[0], cs[1])
    w = (x >= float(d["switch_m"])).astype(float)
    left, right = (1 - w) * bb[0] + w * cs[0], (1 - w) * bb[1] + w * cs[1]
    return _with_base(d, x, seed, left, right)


def _washboard(track, x, wheelbase, seed):
    s = x - float(track.dims["start_m"])
    z = float(track.dims["amplitude_m"]) * np.sin(
        2.0 * np.pi * s / float(track.dims["wavelength_m"])
    )
    z = np.where(s >= 0.0, z, 0.0)
    return z, z


def _iso(track, x, wheelbase, seed):
    """ISO 8608 road in space: eq. (12) with unit speed gives the spatial process.

    Right = c left + sqrt(1 - c^2) independent, with ``c = lr_coherence``: the same
    class on both sides and a coherence ``c^2`` at every wavelength.
    """
    d = track.dims
    a, b = _iso_pair(x, str(d["road_class"]), float(d["lr_coherence"]), float(d["n1_per_m"]), seed)
    w = _fade(x, float(d["start_m"]), float(d["fade_m"]))
    return w * a, w * b


_RAW = {
    "same_sine": lambda t, x, wb, s: _sine(t, x, wb, s, antiphase=False),
    "opposite_sine": lambda t, x, wb, s: _sine(t, x, wb, s, antiphase=True),
    "torture_pits": _torture,
    "impact_bump": _bumps,
    "belgian_block": _belgian,
    "cobblestone": _cobble,
    "random_mix": _random_mix,
    "washboard": _washboard,
    "iso8608": _iso,
}


def make_track(name: str, **dims: Any) -> Track:
    """A track by name with its dimensions (defaults from :data:`TRACK_DIMENSIONS`).

    Raises
    ------
    ParameterError
        For an unknown track name or dimension, or a dimension out of range.
    """
    if name not in TRACK_DIMENSIONS:
        raise ParameterError(f"unknown track {name!r}; allowed: {', '.join(TRACK_NAMES)}")
    spec = TRACK_DIMENSIONS[name]
    unknown = sorted(set(dims) - set(spec))
    if unknown:
        raise ParameterError(
            f"track {name!r} has no dimension(s) {unknown}; allowed: {', '.join(sorted(spec))}"
        )
    out = {}
    for key, (default, lo, hi, _) in spec.items():
        value = dims.get(key, default)
        if key in _CHOICES:
            if not isinstance(value, str) or value.upper() not in {
                c.upper() for c in _CHOICES[key]
            }:
                raise ParameterError(
                    f"track {name!r}: {key} = {value!r} is not allowed; allowed: "
                    f"{', '.join(_CHOICES[key])}"
                )
            value = value.upper() if key.endswith("road_class") and value != "none" else value
        elif (
            key in _INTEGERS
            and value is not None
            and (isinstance(value, bool) or int(value) != value)
        ):
            raise ParameterError(f"track {name!r}: {key} = {value!r} must be an integer")
        if value is not None and lo is not None:
            v = float(value)
            if not (math.isfinite(v) and lo <= v <= hi):
                raise ParameterError(
                    f"track {name!r}: {key} = {value!r} is outside the allowed range [{lo}, {hi}]"
                )
        out[key] = value
    return Track(name, out)


def four_wheel_road(
    track: Track,
    wheelbase: float,
    speed_kmh: float,
    duration_s: float,
    dt_s: float,
    seed: int = 0,
) -> SampledRoad:
    """Road displacement under the four wheels (LF, RF, LR, RR) every ``dt_s`` seconds.

    The front wheels are at ``x = v t``, the rear ones at ``x = v t - wheelbase``.

    Raises
    ------
    ParameterError
        For a speed <= 0, a non-positive duration or step, or a track shorter than
        the distance the front axle covers in ``duration_s``.
    """
    v = kmh_to_ms(speed_kmh)
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ParameterError(f"duration_s = {duration_s!r} must be > 0")
    if not (math.isfinite(dt_s) and dt_s > 0):
        raise ParameterError(f"dt_s = {dt_s!r} must be > 0")
    wheelbase = float(wheelbase)
    needed = v * duration_s
    if needed > track.length_m:
        raise ParameterError(
            f"track {track.name!r} is {track.length_m:g} m long (length_m) but a "
            f"{duration_s:g} s run at {speed_kmh:g} km/h needs {needed:.1f} m; "
            f"shorten duration_s or lengthen the track"
        )
    x = track.grid(wheelbase)
    left, right = track.profiles(x, wheelbase, seed)
    n = math.ceil(duration_s / dt_s - 1e-9) + 1
    s_front = np.arange(n) * dt_s * v
    s_rear = s_front - wheelbase
    vals = np.stack(
        [
            np.interp(s_front, x, left),
            np.interp(s_front, x, right),
            np.interp(s_rear, x, left),
            np.interp(s_rear, x, right),
        ],
        axis=1,
    )
    return SampledRoad(jnp.asarray(vals), float(dt_s))


def white_noise_road(
    seed: int,
    duration_s: float,
    dt_s: float,
    *,
    f_lo_hz: float = 1.0,
    f_hi_hz: float = 10.0,
    rms_m: float = 0.005,
    independent: bool = True,
) -> SampledRoad:
    """Band-limited white-noise displacement at the four wheels (Appendix D).

    Flat amplitude spectrum between ``f_lo_hz`` and ``f_hi_hz`` (FFT mask of Gaussian
    noise), scaled to ``rms_m`` per wheel; four independent signals (a four-poster
    rig) or one shared signal when ``independent`` is false.
    """
    if not (0 <= f_lo_hz < f_hi_hz < 0.5 / dt_s):
        raise ParameterError(
            f"need 0 <= f_lo_hz < f_hi_hz < Nyquist = {0.5 / dt_s:g} Hz; got "
            f"f_lo_hz = {f_lo_hz}, f_hi_hz = {f_hi_hz}"
        )
    if not (rms_m >= 0 and math.isfinite(rms_m)):
        raise ParameterError(f"rms_m = {rms_m!r} must be >= 0")
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise ParameterError(f"duration_s = {duration_s!r} must be > 0")
    n = math.ceil(duration_s / dt_s - 1e-9) + 1
    rng = np.random.default_rng(seed)
    k = 4 if independent else 1
    spec = np.fft.rfft(rng.standard_normal((n, k)), axis=0)
    f = np.fft.rfftfreq(n, dt_s)
    spec[(f < f_lo_hz) | (f > f_hi_hz)] = 0.0
    z = np.fft.irfft(spec, n=n, axis=0)
    z *= rms_m / np.sqrt(np.mean(z**2, axis=0, keepdims=True))
    if not independent:
        z = np.repeat(z, 4, axis=1)
    return SampledRoad(jnp.asarray(z), float(dt_s))
