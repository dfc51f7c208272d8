"""Identification data: validation of bad input, loaders and unit conversion."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from identification.data import (
    DataError,
    Dataset,
    load_boucwen_estimation,
    load_boucwen_test,
    load_csv,
    load_dataset,
    load_dyke,
    load_mat,
    load_npz,
    save_npz,
)
from identification.fit import fit
from identification.models import PaperBoucWen, SpencerBoucWen
from tests.conftest import assert_allclose


def _record(n=50, fs=1000.0):
    t = np.arange(n) / fs
    return t, np.sin(t), np.cos(t), np.full(n, 1.0), 100.0 * np.cos(t)


def test_valid_dataset_properties():
    t, x, v, cur, f = _record()
    ds = Dataset(t=t, x=x, v=v, current=cur, force=f, fs=1000.0, name="ok")
    assert ds.n == 50
    assert ds.dt == pytest.approx(1e-3, rel=1e-12)
    assert ds.columns == ("x", "v", "current", "force")
    assert ds.units == {"t": "s", "x": "m", "v": "m/s", "current": "A", "force": "N"}
    part = ds.slice(10, 20)
    assert part.n == 10
    assert_allclose(part.x, x[10:20])


def test_different_lengths_rejected():
    t, x, v, cur, f = _record()
    with pytest.raises(DataError, match=r"column 'force' has 49 samples but 't' has 50"):
        Dataset(t=t, x=x, v=v, current=cur, force=f[:-1], name="short")


@pytest.mark.parametrize("bad", [np.nan, np.inf, -np.inf])
def test_nan_inf_rejected(bad):
    t, x, v, cur, f = _record()
    f = f.copy()
    f[7] = bad
    with pytest.raises(DataError, match=r"column 'force' has 1 non-finite value\(s\).*index 7"):
        Dataset(t=t, x=x, v=v, current=cur, force=f, name="nan")


def test_nan_in_time_rejected():
    t, x, *_ = _record()
    t = t.copy()
    t[3] = np.nan
    with pytest.raises(DataError, match=r"column 't'.*non-finite"):
        Dataset(t=t, x=x)


def test_sampling_rate_disagreeing_with_time_vector_rejected():
    t, x, *_ = _record(fs=1000.0)
    with pytest.raises(DataError, match=r"fs = 1100 Hz disagrees with the time vector.*1000 Hz"):
        Dataset(t=t, x=x, fs=1100.0, name="fs")


def test_non_uniform_and_non_increasing_time_rejected():
    t, x, *_ = _record()
    t2 = t.copy()
    t2[20:] += 0.004  # a 4-sample jump halfway
    with pytest.raises(DataError, match=r"not uniformly sampled"):
        Dataset(t=t2, x=x)
    t3 = t.copy()
    t3[5] = t3[4]
    with pytest.raises(DataError, match=r"strictly increasing; t\[4\]"):
        Dataset(t=t3, x=x)


def test_rounded_time_stamps_accepted():
    # Time stamps rounded to 0.1 ms at 3004.8 Hz (as in the Dyke files) stay on the grid.
    fs = 3004.8
    t = np.round(np.arange(1000) / fs, 4)
    ds = Dataset(t=t, x=np.zeros(1000), fs=fs)
    assert ds.fs == fs


def test_missing_current_column_for_current_dependent_model():
    t, x, v, _, f = _record()
    ds = Dataset(t=t, x=x, v=v, force=f, name="nocurrent")
    with pytest.raises(DataError, match=r"needs column\(s\) 'current' \[A\].*'nocurrent'"):
        PaperBoucWen().check_data(ds)
    with pytest.raises(DataError, match=r"'current'"):
        fit(PaperBoucWen(), [ds], free=["c0"])
    with pytest.raises(DataError, match=r"'voltage'"):
        SpencerBoucWen().check_data(ds)


def test_npz_mat_csv_loaders_convert_units(tmp_path):
    n, fs = 40, 500.0
    t = np.arange(n) / fs
    x_cm = np.linspace(-1.0, 1.0, n)
    v_cms = np.linspace(5.0, -5.0, n)
    f_kn = np.linspace(0.1, 2.0, n)
    np.savez(tmp_path / "a.npz", time=t, D=x_cm, V=v_cms, F=f_kn, fs=fs)
    scipy.io.savemat(tmp_path / "a.mat", {"time": t, "D": x_cm, "V": v_cms, "F": f_kn})
    cols = {"t": "time", "x": "D", "v": "V", "force": "F"}
    units = {"x": "cm", "v": "cm/s", "force": "kN"}
    a = load_npz(tmp_path / "a.npz", cols, units)
    b = load_mat(tmp_path / "a.mat", cols, units, fs=fs)
    with (tmp_path / "a.csv").open("w") as fh:
        fh.write("time [s],D [cm],V [cm/s],F [kN]\n")
        for row in zip(t, x_cm, v_cms, f_kn, strict=True):
            fh.write(",".join(repr(float(c)) for c in row) + "\n")
    c = load_csv(tmp_path / "a.csv", cols)
    for ds in (a, b, c):
        assert ds.fs == pytest.approx(fs, rel=1e-9)
        assert_allclose(ds.x, x_cm * 1e-2, rtol=1e-12)
        assert_allclose(ds.v, v_cms * 1e-2, rtol=1e-12)
        assert_allclose(ds.force, f_kn * 1e3, rtol=1e-12)
    save_npz(a, tmp_path / "si.npz")
    d = load_dataset(tmp_path / "si.npz")
    assert_allclose(d.x, a.x, rtol=0, atol=0)
    assert d.columns == ("x", "v", "force")


def test_loader_errors_name_the_problem(tmp_path):
    np.savez(tmp_path / "b.npz", t=np.arange(5) / 10.0, D=np.ones(5))
    with pytest.raises(DataError, match=r"no array 'F' for column 'force'"):
        load_npz(tmp_path / "b.npz", {"t": "t", "force": "F"})
    with pytest.raises(DataError, match=r"unit 'furlong' for column 'x'"):
        load_npz(tmp_path / "b.npz", {"t": "t", "x": "D"}, {"x": "furlong"})
    with pytest.raises(DataError, match=r"not found"):
        load_npz(tmp_path / "missing.npz")
    with pytest.raises(DataError, match=r"unknown data format '.txt'"):
        load_dataset(tmp_path / "b.txt")


def test_dyke_files_load_in_si(shared_data):
    # Data README: 74068 rows at 3004.8 Hz; D in cm, V in cm/s, F in N, Y in V.
    path = shared_data / "mr_damper_dyke" / "dyke_ranran_50_converted.npz"
    ds = load_dyke(path)
    raw = np.load(path)
    assert ds.n == 74068
    assert ds.fs == pytest.approx(3004.8)
    assert_allclose(ds.x, raw["D"] * 1e-2, rtol=1e-15)
    assert_allclose(ds.v, raw["V"] * 1e-2, rtol=1e-15)
    assert_allclose(ds.force, raw["F"], rtol=0)
    assert_allclose(ds.voltage, raw["Y"], rtol=0)
    # README: force within about +/-1.9 kN, command about 0 to 2.25 V.
    assert 1.8e3 < np.max(np.abs(ds.force)) < 2.0e3
    assert 2.2 < np.percentile(ds.voltage, 99) < 2.3


def test_boucwen_benchmark_loaders(shared_data):
    folder = shared_data / "boucwen_benchmark"
    est = load_boucwen_estimation(folder)
    assert est.n == 40960 and est.fs == 750.0
    # Data README: multisine RMS 50 N.
    assert_allclose(np.sqrt(np.mean(est.force**2)), 50.0, rtol=0.02)
    ms = load_boucwen_test(folder, "multisine")
    sw = load_boucwen_test(folder, "sinesweep")
    assert ms.n == 8192 and sw.n == 153000
    with pytest.raises(DataError, match=r"allowed: multisine, sinesweep"):
        load_boucwen_test(folder, "train")
