"""Section 2.2 protocol generator and the fit metrics (MAPE eq. 2-1, RMSE, fit %)."""

from __future__ import annotations

import numpy as np
import pytest

from identification.metrics import fit_percent, mape, mape_mask, nrmse, rmse
from identification.models import PaperBoucWen, SpencerBoucWen
from identification.protocol import RigProtocol, generate_rig_data, steady_cycle
from tests.conftest import assert_allclose
from workbench.damper import TABLE1_CORRECTED, sinusoid_loop
from workbench.validate import ParameterError


def test_protocol_defaults_are_section_2_2():
    p = RigProtocol()
    assert p.amplitude_m == 0.03
    assert p.frequencies_hz == (4.0, 5.5)
    assert p.currents_a == (0.0, 1.0, 2.0, 3.0)


def test_generated_loop_matches_workbench_sinusoid_loop():
    # Independent integration: workbench.damper.sinusoid_loop (RK4, 2000 steps per cycle).
    model = PaperBoucWen()
    proto = RigProtocol(
        fs_hz=8000.0, n_cycles=3, frequencies_hz=(4.0,), currents_a=(2.0,), force_noise_rel=0.0
    )
    (ds,) = generate_rig_data(model, model.defaults(), proto)
    ref = sinusoid_loop(TABLE1_CORRECTED, 0.03, 4.0, 2.0, n_cycles=3, samples_per_cycle=2000)
    sl = steady_cycle(ds)
    assert ds.n == 6001 and sl.stop - sl.start == 2001
    peak = float(np.max(np.abs(ref.force)))
    assert_allclose(ds.force[sl], np.asarray(ref.force), atol=1e-5 * peak)
    assert_allclose(ds.x[sl], np.asarray(ref.x), atol=1e-12)


def test_generator_layout_noise_and_seed():
    model = PaperBoucWen()
    proto = RigProtocol(fs_hz=5000.0, n_cycles=4, force_noise_rel=0.01)
    data = generate_rig_data(model, model.defaults(), proto, seed=3)
    assert [(d.meta["frequency_hz"], d.meta["current_a"]) for d in data] == [
        (f, c) for f in (4.0, 5.5) for c in (0.0, 1.0, 2.0, 3.0)
    ]
    for d in data:
        assert np.all(d.current == d.meta["current_a"])
        e = d.force - d.meta["force_clean"]
        peak = np.max(np.abs(d.meta["force_clean"]))
        # sample std of N ~ 4000 Gaussian draws: relative standard error 1.1 %
        assert abs(np.std(e) / (0.01 * peak) - 1.0) < 0.05
    again = generate_rig_data(model, model.defaults(), proto, seed=3)
    other = generate_rig_data(model, model.defaults(), proto, seed=4)
    assert np.array_equal(again[0].force, data[0].force)
    assert not np.array_equal(other[0].force, data[0].force)


def test_generator_drives_voltage_models():
    model = SpencerBoucWen(substeps=8)
    proto = RigProtocol(
        fs_hz=4000.0,
        n_cycles=1,
        frequencies_hz=(4.0,),
        currents_a=(1.0,),
        amplitude_m=0.005,
        oversample=2,
    )
    (ds,) = generate_rig_data(model, model.defaults(), proto)
    assert np.all(ds.voltage == 1.0) and np.all(np.isfinite(ds.force))


def test_protocol_rejects_bad_values():
    with pytest.raises(ParameterError, match=r"fewer than 20 samples per cycle"):
        RigProtocol(fs_hz=50.0)
    with pytest.raises(ParameterError, match=r"force_noise_rel"):
        RigProtocol(force_noise_rel=-0.1)
    with pytest.raises(ParameterError, match=r"n_cycles"):
        RigProtocol(n_cycles=0)


def test_mape_counts_only_samples_away_from_zero():
    y = np.array([100.0, -200.0, 1.0, 50.0])
    yhat = np.array([110.0, -190.0, 5.0, 50.0])
    # threshold 5 % of 200 N = 10 N drops the 1 N sample: (10 % + 5 % + 0 %) / 3
    assert mape_mask(y).tolist() == [True, True, False, True]
    assert mape(y, yhat) == pytest.approx(5.0, rel=1e-12)
    # eq. (2-1) over every sample when the threshold is 0
    assert mape(y, yhat, threshold=0.0) == pytest.approx(100.0 / 4 * (0.1 + 0.05 + 4.0), rel=1e-12)
    with pytest.raises(ValueError, match="threshold"):
        mape(y, yhat, threshold=1.5)


def test_rmse_nrmse_fit_percent():
    t = np.linspace(0, 1, 1001)
    y = np.sin(2 * np.pi * t)
    assert fit_percent(y, y) == 100.0
    assert fit_percent(y, np.full_like(y, y.mean())) == pytest.approx(0.0, abs=1e-12)
    assert fit_percent(y, y + 0.5 * (y - y.mean())) == pytest.approx(50.0, rel=1e-12)
    assert rmse(y, y + 0.1) == pytest.approx(0.1, rel=1e-12)
    assert nrmse(y, y + 0.1) == pytest.approx(100 * 0.1 / 2.0, rel=1e-6)
    with pytest.raises(ValueError, match="shape"):
        rmse(y, y[:-1])
