"""Metrics: reduction ratio eq. (13) against the seed's own tables, ISO 2631-1 Wk, RMS, PSD."""

from __future__ import annotations

import math

import numpy as np
import pytest

from tests.conftest import assert_allclose
from workbench.metrics import peak, psd, reduction_ratio, rms, wk_response, wk_weighted_rms

# (table, row, passive, semi-active, printed reduction ratio [%]) where the seed's printed
# ratio agrees with eq. (13) applied to its own printed values (to one unit of the last digit).
CONSISTENT_ROWS = [
    ("3", "sprung mass acceleration", 0.4433, 0.3911, 11.78),
    ("3", "suspension displacement", 0.0039, 0.0036, 7.69),
    ("3", "tyre dynamic load", 493.7, 535.1, -8.39),
    ("4", "sprung mass acceleration", 0.4751, 0.4396, 7.47),
    ("4", "tyre dynamic load", 402.2, 421.2, -4.72),
    ("6", "RMS, proposed", 3.3075, 1.5261, 53.86),
    ("7", "peak, sky-hook", 5.7373, 3.9549, 31.07),
    ("7", "peak, proposed", 5.7373, 3.6705, 36.02),
    ("8", "RMS acceleration, sky-hook", 0.8918, 0.5576, 37.47),
    ("8", "peak acceleration, proposed", 4.6760, 2.5070, 46.38),  # 46.386: truncated
    ("9", "RMS acceleration, proposed", 1.7179, 1.1007, 35.93),
    ("9", "peak pitch, sky-hook", 3.1782, 2.7381, 13.85),
    ("10", "RMS acceleration, proposed", 0.1847, 0.1326, 28.21),
    ("10", "peak roll, proposed", 0.4922, 0.2806, 42.99),
]

# Rows whose printed ratio does not follow from the printed values (docs/seed-notes.md):
# (table, row, passive, semi-active, printed ratio, eq. (13) to two decimals).
MISPRINTED_ROWS = [
    ("6", "RMS, sky-hook", 3.3075, 1.6949, 48.96, 48.76),
    ("6", "peak, sky-hook", 8.4968, 4.3689, 49.58, 48.58),
    ("6", "peak, proposed", 8.4968, 3.8288, 53.94, 54.94),
    ("7", "RMS, sky-hook", 3.0713, 2.3008, 25.04, 25.09),
    ("7", "RMS, proposed", 3.0713, 2.0260, 34.09, 34.03),
    ("8", "peak roll, sky-hook", 2.8935, 1.8587, 36.80, 35.76),
]


@pytest.mark.parametrize(("table", "row", "p0", "pn", "printed"), CONSISTENT_ROWS)
def test_reduction_ratio_reproduces_the_paper(table, row, p0, pn, printed):
    """Eq. (13): Gamma = (p0 - pn) / p0 x 100 %, within the last printed digit."""
    assert abs(reduction_ratio(p0, pn) - printed) < 0.01


@pytest.mark.parametrize(("table", "row", "p0", "pn", "printed", "ours"), MISPRINTED_ROWS)
def test_reduction_ratio_flags_the_papers_misprints(table, row, p0, pn, printed, ours):
    value = reduction_ratio(p0, pn)
    assert round(value, 2) == ours
    assert abs(value - printed) > 0.04


def test_reduction_ratio_of_zero_passive_is_an_error():
    with pytest.raises(ValueError, match="passive"):
        reduction_ratio(0.0, 1.0)


# ISO 2631-1:1997 Table 3, frequency weighting Wk (factor x 1000 in the standard).
ISO2631_WK = [
    (0.5, 0.418),
    (1.0, 0.482),
    (2.0, 0.531),
    (4.0, 0.967),
    (5.0, 1.039),
    (6.3, 1.054),
    (8.0, 1.036),
    (10.0, 0.988),
    (16.0, 0.768),
    (31.5, 0.405),
]


@pytest.mark.parametrize(("f", "wk"), ISO2631_WK)
def test_wk_matches_iso2631_table3(f, wk):
    gain_db = 20.0 * math.log10(abs(complex(wk_response(f))))
    assert abs(gain_db - 20.0 * math.log10(wk)) < 0.5


def test_wk_has_no_dc_gain():
    assert abs(complex(wk_response(0.0))) == 0.0


@pytest.mark.parametrize("f", [1.0, 5.0, 8.0, 12.5])
def test_wk_weighted_rms_of_a_sinusoid(f):
    """A sinusoid on an exact FFT bin: weighted RMS = |Wk(f)| amplitude / sqrt(2)."""
    fs, n, amp = 400.0, 4000, 0.7
    t = np.arange(n) / fs
    a = 0.3 + amp * np.sin(2 * np.pi * f * t + 0.4)  # the mean has no Wk gain
    expected = abs(complex(wk_response(f))) * amp / math.sqrt(2.0)
    assert_allclose(wk_weighted_rms(a, fs), expected, rtol=1e-10)


def test_rms_and_peak_of_a_sinusoid():
    t = np.arange(4000) / 400.0
    x = 2.5 * np.sin(2 * np.pi * 3.0 * t)
    assert_allclose(rms(x), 2.5 / math.sqrt(2.0), rtol=1e-12)
    assert_allclose(peak(-3.0 * x), 7.5, rtol=1e-9)


def test_psd_of_white_noise_integrates_to_its_variance():
    """One-sided Welch PSD of unit-variance white noise: level 2 sigma^2 / fs, area sigma^2."""
    fs = 400.0
    x = np.random.default_rng(20240611).standard_normal(2**16)
    f, p = psd(x, fs)
    assert abs(np.mean(p[1:-1]) / (2.0 / fs) - 1.0) < 0.02
    assert abs(np.trapezoid(p, f) / np.var(x) - 1.0) < 0.02
