"""Ablation and sensitivity sweep configs over the road test (docs/sweeps.md, "Ablations").

Every ``experiments/ablation_*.toml`` and ``experiments/sensitivity_*.toml`` parses and
every cell validates (and builds its track, vehicles, sensors and
integration step); the road test's added keys (``sensors.estimator``,
``linkage_ratio``, ``band_metrics``) leave its metrics unchanged at their defaults;
``linkage_ratio`` is :func:`simulate_road_test`'s ``damper_scale``; the report's paired
standard error of an ablation is the one computed directly from its cells.
Reference values: the road test itself (same config, keys left out); the direct paired
standard error ``std(d, ddof=1) / sqrt(n)`` of the per-seed differences.
"""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import parse_config, run_config
from experiments.full_vehicle import (
    BAND_METRIC_NAMES,
    METRIC_NAMES,
    build_observer,
    build_track,
    simulate_road_test,
)
from experiments.plants import build_full_vehicle, check_step
from experiments.registry import load_kinds
from experiments.sweep import load_sweep, run_sweep
from experiments.sweep_report import paired_differences
from tests.conftest import ROOT, assert_allclose
from workbench.full_vehicle import FullVehicle

# The road-test ablations and studies; the quarter-car ones around Table 3
# (ablation_table3*.toml) are tests/test_ablation_table3.py's.
CONFIGS = sorted(
    p
    for p in [
        *(ROOT / "experiments").glob("ablation_*.toml"),
        *(ROOT / "experiments").glob("sensitivity_*.toml"),
    ]
    if not p.stem.startswith("ablation_table3")
)

ROAD = """
kind = "full_vehicle_road_test"
reproduce = false
duration_s = 2.0
repetitions = 2
{extra}
[track]
name = "torture_pits"
"""


def _write(folder: Path, text: str, name: str = "exp.toml") -> Path:
    p = folder / name
    p.write_text(text)
    return p


def test_there_is_an_ablation_for_each_choice():
    stems = {p.stem for p in CONFIGS}
    for choice in (
        "estimator",
        "attitude_off",
        "mixed_rule",
        "attitude_threshold",
        "lowpass",
        "coil_lag",
        "yield_share",
        "linkage",
        "contact_length",
        "texture",
    ):
        assert f"ablation_{choice}" in stems
    assert len([s for s in stems if s.startswith("sensitivity_")]) == 6


@pytest.mark.parametrize("path", CONFIGS, ids=lambda p: p.stem)
def test_config_parses_and_every_cell_validates(path):
    sweep = load_sweep(path)
    assert sweep.kind == "full_vehicle_road_test"
    assert sweep.cells
    assert all(c.cfg["reproduce"] is False for c in sweep.cells)
    text = path.read_text()
    assert re.search(r"^# Cost: ", text, re.M), "the header states the config's cost"
    if path.stem.startswith("ablation_"):
        # paired over seeds, one realisation per cell, every case against the baseline
        assert sweep.seeds is not None and len(sweep.seeds) >= 2
        assert sweep.axis_names == ("case",)
        assert all(c.cfg["repetitions"] == 1 for c in sweep.cells)
        assert any(c.axes["case"] == "baseline" for c in sweep.cells)
    # what a cell builds before it runs: the track, the vehicles, the sensor chain, and
    # the integration step against the plant's fastest mode (a 1 ms coil lag fails it)
    seen = set()
    for c in sweep.cells:
        cfg = c.cfg
        key = repr((cfg["plant"], cfg["simulation"], cfg["sensors"], cfg["track"]))
        if key in seen:
            continue
        seen.add(key)
        build_track(cfg["track"], str(path))
        veh, passive = build_full_vehicle(cfg, str(path))
        _, rate = build_observer(cfg, str(path))
        plant = FullVehicle.for_params(veh, signal_set="full")
        check_step(plant, [veh, passive], cfg["simulation"], str(path), rate)


def test_ablations_cover_the_tables_6_to_10_tracks():
    tracks = {
        c.cfg["track"]["name"]
        for p in CONFIGS
        if p.stem.startswith("ablation_")
        for c in load_sweep(p).cells
    }
    assert tracks >= {"same_sine", "opposite_sine", "torture_pits", "impact_bump", "random_mix"}


@pytest.mark.slow
def test_new_keys_at_their_defaults_leave_the_metrics_unchanged(tmp_path):
    load_kinds()
    plain = run_config(_write(tmp_path, ROAD.format(extra=""), "plain.toml"), tmp_path / "a")
    assert all(set(row) == set(METRIC_NAMES) for row in plain.metrics.values())
    # estimator and linkage ratio at their defaults; band_metrics only adds keys
    explicit = ROAD.format(extra="linkage_ratio = 1.0\nband_metrics = true\n") + (
        '[sensors]\nestimator = "paper"\n'
    )
    same = run_config(_write(tmp_path, explicit, "explicit.toml"), tmp_path / "b")
    for name, row in plain.metrics.items():
        assert {k: same.metrics[name][k] for k in row} == row
        assert set(same.metrics[name]) == set(METRIC_NAMES) | set(BAND_METRIC_NAMES)
        b = np.array([same.metrics[name][k] for k in BAND_METRIC_NAMES])
        assert np.all(b > 0)


@pytest.mark.slow
def test_linkage_ratio_is_the_damper_scale(tmp_path):
    load_kinds()
    cfg, src = parse_config(_write(tmp_path, ROAD.format(extra="linkage_ratio = 0.5574\n")))
    cfg["repetitions"] = 1
    by_key = simulate_road_test(cfg, src)["metrics"]
    cfg["linkage_ratio"] = 1.0
    by_arg = simulate_road_test(cfg, src, damper_scale=0.5574)["metrics"]
    assert by_key == by_arg
    assert simulate_road_test(cfg, src)["metrics"] != by_key


@pytest.mark.slow
def test_kalman_estimator_feeds_the_controllers(tmp_path):
    load_kinds()
    cfg, src = parse_config(_write(tmp_path, ROAD.format(extra="")))
    cfg["repetitions"] = 1
    paper = simulate_road_test(cfg, src)["metrics"]
    cfg["sensors"]["estimator"] = "kalman"
    kalman = simulate_road_test(cfg, src)["metrics"]
    # passive ignores what it observes (the same run, up to rounding in another program)
    assert_allclose(kalman["passive"]["rms_body_acc"], paper["passive"]["rms_body_acc"], rtol=1e-9)
    assert kalman["skyhook"] != paper["skyhook"]
    assert all(np.isfinite(v) for row in kalman.values() for v in row.values())


@pytest.mark.slow
def test_report_paired_standard_error_equals_direct_computation(tmp_path):
    # the lowpass ablation, shortened to 1 s and two of its cases, two seeds
    text = (ROOT / "experiments" / "ablation_lowpass.toml").read_text()
    text = text.replace("duration_s = 20.0", "duration_s = 1.0")
    text = text.replace("seeds = [0, 1, 2, 3]", "seeds = [0, 1]")
    text = text.split('[[sweep.cases]]\nname = "lowpass_50hz"')[0]
    out = tmp_path / "out"
    run_sweep(_write(tmp_path, text, "abl.toml"), out, quiet=True)
    folder = out / "ablation_lowpass"
    cells = [json.loads(p.read_text()) for p in (folder / "cells").glob("*.json")]
    assert len(cells) == 4
    m = "combined/rms_roll_deg"
    by = {(c["axes"]["case"], c["seed"]): c["metrics"][m] for c in cells}
    d = np.array([by[("lowpass_25hz", s)] - by[("baseline", s)] for s in (0, 1)])
    mean, se = paired_differences(cells, "case", "baseline")["lowpass_25hz"][m]
    assert_allclose(mean, d.mean(), rtol=1e-12)
    assert_allclose(se, d.std(ddof=1) / np.sqrt(2), rtol=1e-12)
    report = (folder / "report.md").read_text()
    assert f"{mean:+.4g} ± {se:.2g}" in report
    # the [sweep] report_metrics key picks the columns the report shows
    head = next(line for line in report.splitlines() if line.startswith("| case |"))
    assert m in head and "passive/peak_body_acc" not in head
    assert (folder / "tornado.png").is_file()
