"""ISO 8608 road profiles (seed eq. 11-12) against the standard's class bands.

Temporal PSDs are turned into spatial ones by ``G_d(n) = v G_z(f = n v)``. Checks use
spatial frequencies 0.1-1 cycles/m: well above the cut-off n1 = 0.011 cycles/m, below the
spatial Nyquist frequency (4.5 cycles/m at 80 km/h with 200 Hz sampling) and below the
harmonic method's n_max = 4 cycles/m.
"""

from __future__ import annotations

import itertools
import math

import jax
import numpy as np
import pytest
import scipy.signal

from tests.conftest import assert_allclose
from workbench import ParameterError
from workbench.roads import (
    N0,
    iso8608_band,
    iso8608_gd,
    iso8608_harmonics,
    iso8608_white_noise,
    kmh_to_ms,
)

DT = 0.005  # s, 200 Hz road sampling
N1 = 0.011  # cycles/m, eq. (12) cut-off (our default)
SPEEDS_KMH = (20.0, 50.0, 80.0)
HARMONICS = {"n_max": 4.0, "n_harmonics": 400}


def _road(method: str, key, gd: float, v: float, length: float):
    if method == "white_noise":
        return iso8608_white_noise(key, gd, v, length / v, DT, n1=N1)
    return iso8608_harmonics(key, gd, v, length / v, DT, n_min=N1, **HARMONICS)


def _spatial_psd(values, v: float):
    """Welch PSD (Hann, 50 % overlap, ~100 m segments) converted to G_d(n) [m^3]."""
    nper = 2 ** round(math.log2(100.0 / (v * DT)))
    f, g_z = scipy.signal.welch(np.asarray(values), fs=1.0 / DT, nperseg=nper)
    return f / v, v * g_z


def _mean_psd(method, gd, v, length, seeds):
    acc = 0.0
    for s in seeds:
        n, g = _spatial_psd(_road(method, jax.random.PRNGKey(s), gd, v, length).values, v)
        acc = acc + g
    return n, acc / len(seeds)


def _ou_sampled_psd(n, gd, v):
    """Exact spatial PSD of the sampled eq. (12) process (AR(1) with phi = exp(-2 pi n1 v dt));
    it equals G_d(n0) n0^2 / (n^2 + n1^2) up to aliasing (< 5 % below 1 cycle/m here)."""
    a = 2.0 * math.pi * N1 * v
    b2 = (2.0 * math.pi * N0) ** 2 * gd * v / 2.0
    phi = math.exp(-a * DT)
    q = b2 * (1.0 - phi**2) / (2.0 * a)
    g_z = 2.0 * DT * q / np.abs(1.0 - phi * np.exp(-2j * np.pi * n * v * DT)) ** 2
    return v * g_z


@pytest.mark.parametrize("method", ["white_noise", "harmonics"])
@pytest.mark.parametrize("speed_kmh", SPEEDS_KMH)
@pytest.mark.parametrize("road_class", "ABCDE")
def test_psd_lies_in_iso8608_class_band(method, speed_kmh, road_class):
    """Octave-band means of the spatial PSD (2 seeds x 600 m) lie inside the class band
    [lo, hi] (n/n0)^-2 of ISO 8608 (band = a factor 2 about the geometric-mean G_d(n0));
    the estimator's relative standard error here is < 10 %, far inside the factor 2."""
    v = kmh_to_ms(speed_kmh)
    gd = iso8608_gd(road_class)
    lo, hi = iso8608_band(road_class)
    n, g = _mean_psd(method, gd, v, 600.0, seeds=(11, 12))
    for a, b in [(0.1, 0.2), (0.2, 0.4), (0.4, 0.8)]:
        m = (n >= a) & (n < b)
        shape = np.mean((n[m] / N0) ** -2.0)
        g_band = np.mean(g[m])
        assert lo * shape <= g_band <= hi * shape, (method, speed_kmh, road_class, a, g_band)


@pytest.mark.parametrize("method", ["white_noise", "harmonics"])
@pytest.mark.parametrize("speed_kmh", SPEEDS_KMH)
def test_psd_matches_the_target_spectrum(method, speed_kmh):
    """Class B, 4 seeds x 1600 m: half-octave band means within 15 % of the target spectrum
    (standard error <= 5 % for the narrowest band, so this is a 3-sigma bound)."""
    v = kmh_to_ms(speed_kmh)
    gd = iso8608_gd("B")
    n, g = _mean_psd(method, gd, v, 1600.0, seeds=(1, 2, 3, 4))
    if method == "white_noise":
        target = _ou_sampled_psd(n, gd, v)
        continuous = gd * N0**2 / (n**2 + N1**2)
        band = (n >= 0.1) & (n <= 1.0)
        assert_allclose(target[band], continuous[band], rtol=0.05)
    else:
        target = gd * (np.where(n > 0, n, np.inf) / N0) ** -2.0
    edges = np.geomspace(0.1, 1.0, 7)
    for a, b in itertools.pairwise(edges):
        m = (n >= a) & (n < b)
        ratio = np.mean(g[m]) / np.mean(target[m])
        assert abs(ratio - 1.0) < 0.15, (method, speed_kmh, a, ratio)


def test_paper_scaling_doubles_the_psd():
    """Eq. (12) as printed, b = 2 pi n0 sqrt(G_d v), has twice the variance intensity of the
    ISO-consistent b = 2 pi n0 sqrt(G_d v / 2). With the same key the noise samples are the
    same, so the road is exactly sqrt(2) times larger and its PSD exactly 2 times."""
    key = jax.random.PRNGKey(7)
    v = kmh_to_ms(20.0)
    iso = iso8608_white_noise(key, iso8608_gd("B"), v, 60.0, DT)
    paper = iso8608_white_noise(key, iso8608_gd("B"), v, 60.0, DT, paper_eq12_scaling=True)
    assert_allclose(paper.values, math.sqrt(2.0) * np.asarray(iso.values), rtol=1e-12, atol=1e-16)
    _, g_iso = _spatial_psd(iso.values, v)
    _, g_paper = _spatial_psd(paper.values, v)
    assert_allclose(g_paper[1:], 2.0 * g_iso[1:], rtol=1e-10)


@pytest.mark.parametrize("method", ["white_noise", "harmonics"])
def test_same_seed_same_road(method):
    v = kmh_to_ms(50.0)
    a = _road(method, jax.random.PRNGKey(3), iso8608_gd("C"), v, 200.0)
    b = _road(method, jax.random.PRNGKey(3), iso8608_gd("C"), v, 200.0)
    c = _road(method, jax.random.PRNGKey(4), iso8608_gd("C"), v, 200.0)
    assert np.array_equal(np.asarray(a.values), np.asarray(b.values))
    assert not np.allclose(np.asarray(a.values), np.asarray(c.values))


def test_class_values_and_bands():
    """ISO 8608 class geometric means (ours): A = 16e-6 m^3, x4 per class; bands x/2 .. 2x."""
    assert_allclose([iso8608_gd(c) for c in "ABCDEFGH"], 16e-6 * 4.0 ** np.arange(8), rtol=1e-15)
    assert iso8608_band("A") == (0.0, 32e-6)
    assert_allclose(iso8608_band("c"), (128e-6, 512e-6), rtol=1e-15)


def test_bad_inputs_name_the_argument():
    with pytest.raises(ParameterError, match="road_class"):
        iso8608_gd("J")
    with pytest.raises(ParameterError, match="speed_kmh"):
        kmh_to_ms(-20.0)
    with pytest.raises(ParameterError, match="speed"):
        iso8608_white_noise(jax.random.PRNGKey(0), 1e-6, 0.0, 1.0, DT)
    with pytest.raises(ParameterError, match="gd"):
        iso8608_harmonics(jax.random.PRNGKey(0), -1.0, 5.0, 1.0, DT)
