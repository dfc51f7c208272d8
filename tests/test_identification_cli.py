"""``workbench identify``: configs, results folders, bad input; reduced benchmark/Dyke fits."""

from __future__ import annotations

import json
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.cli import main
from experiments.config import validate
from experiments.identify import (
    BENCH_SCHEMA,
    estimate_boucwen_benchmark,
    evaluate_boucwen_benchmark,
)
from identification.data import DataError, load_boucwen_test, load_dyke
from identification.fit import fit
from identification.metrics import fit_percent
from identification.models import SpencerBoucWen

SMALL_RIG = """
kind = "identify_rig_synthetic"
title = "small round trip"
seed = 2
fit_n_free = false
compare_tanh = false
[protocol]
fs_hz = 1000.0
n_cycles = 3
frequencies_hz = [4.0]
currents_a = [0.0, 3.0]
[fit]
weighting = "peak"
{extra}
"""


def _write(tmp_path, text, name="rig.toml"):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_identify_command_writes_params_metrics_report(tmp_path):
    cfg = _write(tmp_path, SMALL_RIG.format(extra=""))
    out = tmp_path / "out"
    # The runner switches to 64-bit JAX for itself only.
    with jax.enable_x64(False):
        assert main(["identify", str(cfg), "--out", str(out)]) == 0
        assert jnp.zeros(1).dtype == jnp.float32
    folder = out / "rig"
    params = json.loads((folder / "params.json").read_text())
    metrics = json.loads((folder / "metrics.json").read_text())
    assert list(params) == ["c0", "c1", "k0", "k1", "alpha", "gamma", "zeta", "A", "n"]
    # 2 loops of 3 cycles, 1 % noise: the free parameters land within 5 % of the truth.
    assert all(abs(e) < 5.0 for e in metrics["rel_error_pct"].values())
    assert metrics["identifiability"]["all_eq1_3"]["rank_deficient"] is True
    assert metrics["identifiability"]["A_fixed_n_fixed"]["rank_deficient"] is False
    assert len(metrics["loops"]) == 2
    for png in ("loops.png", "residuals.png"):
        assert (folder / png).stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "small round trip" in report and "| c0 |" in report


def test_bad_bounds_fail_cleanly_and_leave_nothing(tmp_path, capsys):
    cfg = _write(tmp_path, SMALL_RIG.format(extra="[fit.bounds]\nc0 = [10.0, 5.0]"))
    out = tmp_path / "out"
    assert main(["identify", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "rig.toml" in err and "bounds for 'c0': lower 10 > upper 5" in err
    assert not out.exists()


def test_identify_rejects_other_kinds_and_unknown_keys(tmp_path, capsys):
    cfg = _write(tmp_path, 'kind = "quarter_car"\n', "other.toml")
    assert main(["identify", str(cfg), "--out", str(tmp_path / "o")]) == 2
    assert "not an identification kind" in capsys.readouterr().err
    cfg = _write(tmp_path, SMALL_RIG.format(extra="tolerance = 3"), "typo.toml")
    assert main(["identify", str(cfg), "--out", str(tmp_path / "o2")]) == 2
    assert "unknown key 'fit.tolerance'" in capsys.readouterr().err
    cfg = _write(tmp_path, SMALL_RIG.format(extra='free = ["c0", "cc"]'), "free.toml")
    assert main(["identify", str(cfg), "--out", str(tmp_path / "o3")]) == 2
    assert "'fit.free' names unknown parameter(s) ['cc']" in capsys.readouterr().err


def test_benchmark_estimation_reads_no_test_file(shared_data, tmp_path):
    # Protocol: estimation data only. With only the estimation file present the fit runs;
    # the test files are absent from the folder until evaluation. Reduced: 2 s of data,
    # start 5 % off.
    src = shared_data / "boucwen_benchmark"
    shutil.copy(src / "dynonet_train_multisine.npz", tmp_path)
    cfg = validate(
        {"max_samples": 1500, "start_offset_pct": 5.0, "fit": {"max_iter": 15}},
        BENCH_SCHEMA,
        "test",
    )
    res, _, model, _ = estimate_boucwen_benchmark(tmp_path, cfg)
    with pytest.raises(DataError, match="not found"):
        load_boucwen_test(tmp_path, "multisine")
    truth = model.defaults()
    for k in ("m", "k", "alpha"):
        assert abs(res.params[k] / truth[k] - 1) < 0.01, k
    ev = evaluate_boucwen_benchmark(src, model, res.params, warmup=2)
    # Published best on the multisine test: 7.16e-6 m (data README).
    assert ev["multisine"]["e_rms_m"] < 7.16e-6


def test_reduced_dyke_fit_beats_published_on_held_out_data(shared_data):
    # Reduced: 2 s of the estimation record, a few LM steps from Spencer's published
    # values; the fit must improve fit % on the next 2 s of the same record, never fitted.
    est = load_dyke(shared_data / "mr_damper_dyke" / "dyke_ranran_50_converted.npz")
    n = int(2 * est.fs)
    train, held = est.slice(0, n, name="train"), est.slice(n, 2 * n, name="held")
    model = SpencerBoucWen(substeps=8)
    free = [k for k in model.param_names if k not in ("A", "n")]
    res, _ = fit(
        model, [train], free=free, max_iter=4, bounds={"x0": (-0.3, 0.3)}, with_covariance=False
    )
    pub = fit_percent(held.force, model.predict(model.defaults(), held))
    ours = fit_percent(held.force, model.predict(res.params, held))
    assert np.isfinite(ours)
    assert ours > pub + 3.0
