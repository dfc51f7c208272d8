"""Four-wheel tracks: geometry of every Table 5 track, wheelbase delay, errors."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from tests.conftest import assert_allclose
from workbench.roads import iso8608_gd
from workbench.tracks import (
    TABLE5_SPEEDS_KMH,
    TRACK_NAMES,
    four_wheel_road,
    make_track,
    white_noise_road,
)
from workbench.validate import ParameterError

L = 2.8  # wheelbase [m]


def raw(name, **dims):
    """Profiles without tyre enveloping on a 1 mm grid."""
    tr = make_track(name, contact_length_m=0.0, dx_m=0.001, **dims)
    x = tr.grid(L)
    return tr, x, *tr.profiles(x, L, seed=3)


def test_every_track_builds_at_its_table5_speed():
    for name in TRACK_NAMES:
        speed = TABLE5_SPEEDS_KMH.get(name, 10.0)
        road = four_wheel_road(make_track(name), L, speed, 10.0, 1e-3, seed=1)
        v = np.asarray(road.values)
        assert v.shape == (10001, 4) and np.all(np.isfinite(v))
        assert np.abs(v).max() > 1e-3, name
        assert np.all(v[0] == 0.0), name  # flat where the car starts


def test_rear_wheels_see_the_front_profile_a_wheelbase_later():
    v_kmh, dt = 7.2, 1e-3  # 2 m/s: the wheelbase is 1400 samples
    road = np.asarray(four_wheel_road(make_track("belgian_block"), L, v_kmh, 20.0, dt).values)
    d = round(L / 2.0 / dt)
    assert_allclose(road[d:, 2], road[:-d, 0], rtol=0, atol=1e-12)
    assert_allclose(road[d:, 3], road[:-d, 1], rtol=0, atol=1e-12)
    assert not np.allclose(road[:, 0], road[:, 1])  # left and right tracks differ


def test_same_sine_axles_in_phase_and_opposite_sine_in_antiphase():
    _, x, left, right = raw("same_sine")
    after = x > 3.0 + L
    assert_allclose(left, right, rtol=0)
    i = np.searchsorted(x, 10.0)
    assert_allclose(left[i], left[i + round(L / 0.001)], atol=1e-9)  # wavelength = wheelbase
    assert_allclose(np.max(left[after]), 0.035, rtol=1e-4)
    _, x, left, right = raw("opposite_sine", amplitude_m=0.02, wavelength_m=3.0)
    assert_allclose(right, -left, rtol=0)
    assert_allclose(np.max(left), 0.02, rtol=1e-4)


def test_torture_pits_pairs_then_alternating():
    _, x, left, right = raw("torture_pits", pit_length_m=1.0, pit_depth_m=0.07)
    for x0 in (5.0, 14.0):  # the two side-by-side pairs
        i = np.searchsorted(x, x0 + 0.5)
        assert left[i] == right[i] == -0.07
    for k in range(8):  # alternating pits every 2.5 m, left first
        i = np.searchsorted(x, 24.0 + 2.5 * k + 0.5)
        pit, flat = (left, right) if k % 2 == 0 else (right, left)
        assert pit[i] == -0.07 and flat[i] == 0.0
    assert np.sum(left < 0) * 0.001 == pytest.approx(2 * 1.0 + 4 * 1.0, abs=0.01)


def test_impact_bumps_height_and_stagger():
    _, x, left, right = raw("impact_bump", bump_height_m=0.1, right_offset_m=0.2)
    assert_allclose(left.max(), 0.1, rtol=1e-12)
    first_l = x[np.argmax(left > 0.05)]
    first_r = x[np.argmax(right > 0.05)]
    assert_allclose(first_r - first_l, 0.2, atol=2e-3)


def test_belgian_block_lengths_heights_and_seeds():
    tr, x, left, _ = raw("belgian_block", base_road_class="none")
    joints = np.flatnonzero(np.diff((left == -0.004).astype(int)) == 1)
    lengths = np.diff(x[joints])
    assert lengths.min() >= 0.12 + 0.015 - 2e-3 and lengths.max() <= 0.22 + 0.015 + 2e-3
    tops = left[(left != -0.004) & (x > 5.0)]
    assert 0.0015 < np.std(tops) < 0.0025  # block_height_std_m = 2 mm
    a = tr.profiles(x, L, seed=1)[0]
    assert_allclose(a, tr.profiles(x, L, seed=1)[0], rtol=0)
    assert not np.allclose(a, tr.profiles(x, L, seed=2)[0])


def test_cobblestone_domes_within_height_range():
    _, x, left, _ = raw(
        "cobblestone", base_road_class="none", stone_height_min_m=0.01, stone_height_max_m=0.02
    )
    paved = left[x > 5.0]
    rng_ = paved.max() - paved.min()
    assert 0.009 < rng_ < 0.021


def test_iso8608_track_psd_and_left_right_coherence():
    tr = make_track(
        "iso8608",
        road_class="B",
        lr_coherence=1.0,
        contact_length_m=0.0,
        length_m=2000.0,
        dx_m=0.02,
    )
    x = tr.grid(L)
    left, right = tr.profiles(x, L, seed=5)
    assert_allclose(left, right, rtol=0)
    f, pxx = scipy.signal.welch(left[x > 10], fs=1 / 0.02, nperseg=4096)
    near = (f > 0.08) & (f < 0.12)
    gd = np.mean(pxx[near] * (f[near] / 0.1) ** 2)
    assert iso8608_gd("B") / 2 < gd < iso8608_gd("B") * 2  # within the class band
    tr0 = make_track("iso8608", road_class="B", lr_coherence=0.0, length_m=2000.0, dx_m=0.02)
    l0, r0 = tr0.profiles(x, L, seed=5)
    assert abs(np.corrcoef(l0[x > 10], r0[x > 10])[0, 1]) < 0.3


def test_tyre_enveloping_is_a_moving_average():
    tr = make_track("torture_pits", contact_length_m=0.2, dx_m=0.001)
    x = tr.grid(L)
    left = tr.profiles(x, L)[0]
    edge = np.searchsorted(x, 5.0)
    ramp = left[edge - 100 : edge + 101]  # a 0.2 m ramp across the pit edge
    assert ramp[0] == 0.0 and ramp[-1] == pytest.approx(-0.07)
    assert_allclose(np.diff(ramp)[5:-5], -0.07 / 200, rtol=1e-9)


def test_white_noise_road_band_and_rms():
    road = white_noise_road(2, 20.0, 1e-3, f_lo_hz=1.0, f_hi_hz=10.0, rms_m=0.005)
    v = np.asarray(road.values)
    assert_allclose(np.sqrt(np.mean(v**2, axis=0)), 0.005, rtol=1e-10)
    spec = np.abs(np.fft.rfft(v[:, 0])) ** 2
    f = np.fft.rfftfreq(v.shape[0], 1e-3)
    assert spec[(f < 0.99) | (f > 10.01)].sum() < 1e-20 * spec.sum()
    assert abs(np.corrcoef(v[:, 0], v[:, 1])[0, 1]) < 0.1


def test_track_errors_name_the_problem():
    with pytest.raises(ParameterError, match="unknown track 'moon_surface'; allowed"):
        make_track("moon_surface")
    with pytest.raises(ParameterError, match="no dimension"):
        make_track("same_sine", pit_depth_m=0.1)
    with pytest.raises(ParameterError, match="amplitude_m"):
        make_track("same_sine", amplitude_m=-0.1)
    with pytest.raises(ParameterError, match="speed_kmh"):
        four_wheel_road(make_track("same_sine"), L, 0.0, 10.0, 1e-3)
    with pytest.raises(ParameterError, match="speed_kmh"):
        four_wheel_road(make_track("same_sine"), L, -5.0, 10.0, 1e-3)
    with pytest.raises(ParameterError, match=r"45 m long \(length_m\).*needs 77.8 m"):
        four_wheel_road(make_track("impact_bump"), L, 14.0, 20.0, 1e-3)
    with pytest.raises(ParameterError, match="road_class"):
        make_track("iso8608", road_class="Z")
    with pytest.raises(ParameterError, match="integer"):
        make_track("impact_bump", n_bumps=2.5)
    with pytest.raises(ParameterError, match="block_length_min_m"):
        raw("belgian_block", block_length_min_m=0.3, block_length_max_m=0.2)
    with pytest.raises(ParameterError, match="Nyquist"):
        white_noise_road(0, 1.0, 0.1, f_hi_hz=10.0)
