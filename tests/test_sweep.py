"""Sweeps from config (experiments.sweep): the cells a [sweep] table expands to, every
cell validated before any runs, the batched quarter-car path against the kind's own
runner, stored results, the report, and each kind of bad input.

Reference values: the cell counts and orders follow from the config format
(docs/sweeps.md); the batched path's metrics are checked against the registered
``quarter_car`` runner (experiments.quarter_car.run_study) on the same cells.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from experiments.cli import main
from experiments.config import ConfigError
from experiments.quarter_car import make_roads
from experiments.sweep import (
    batched_roads,
    load_sweep,
    per_run_metrics,
    run_cell,
    run_chunk,
    run_sweep,
)
from experiments.sweep_report import paired_differences
from tests.conftest import ROOT, assert_allclose, backend_compiles
from workbench.metrics import rms, wk_weighted_rms

BASE = """
kind = "quarter_car"
reproduce = false
[road]
class = "B"
speed_kmh = 20.0
duration_s = 1.0
seeds = [0]
[plant]
type = "quarter_car"
[[controllers]]
name = "sky"
type = "skyhook"
"""

SMALL = (
    BASE
    + """
[sweep]
name = "small"
seeds = [3, 4]
seed_key = "road.seeds"
[sweep.grid]
"controllers.sky.i_max_a" = [1.0, 3.0]
"road.speed_kmh" = [10.0, 20.0]
"""
)


def _write(folder: Path, text: str, name: str = "sweep.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def _rows(path: Path) -> list[dict]:
    with path.open() as fh:
        return list(csv.DictReader(fh))


def test_cells_expand_grid_zip_cases_random_seeds(tmp_path):
    text = (
        BASE
        + """
[[controllers]]
name = "ground"
type = "groundhook"
[sweep]
seeds = [0, 1]
seed_key = "road.seeds"
[sweep.grid]
"controllers.sky.i_max_a" = [1.0, 2.0, 3.0]
[sweep.zip]
"road.speed_kmh" = [10.0, 30.0]
"road.duration_s" = [1.0, 0.5]
[[sweep.cases]]
name = "baseline"
[[sweep.cases]]
name = "soft_ground"
set = { "controllers.ground.i_max_a" = 0.5 }
[sweep.random]
n = 2
seed = 7
"plant.alpha_n" = { low = 10.0, high = 1000.0, log = true }
"""
    )
    sw = load_sweep(_write(tmp_path, text))
    # 3 grid x 2 zip x 2 cases x 2 draws x 2 seeds
    assert len(sw.cells) == 48
    assert sw.axis_names == (
        "controllers.sky.i_max_a",
        "road.speed_kmh",
        "road.duration_s",
        "case",
        "plant.alpha_n",
    )
    c = sw.cells[0]
    assert c.axes["controllers.sky.i_max_a"] == 1.0 and c.seed == 0
    # seeds vary fastest and are written as the kind's list of road seeds
    assert [x.seed for x in sw.cells[:4]] == [0, 1, 0, 1]
    assert sw.cells[1].cfg["road"]["seeds"] == [1]
    # zip is lock-step: speed 30 goes with 0.5 s
    for x in sw.cells:
        assert (x.cfg["road"]["speed_kmh"], x.cfg["road"]["duration_s"]) in (
            (10.0, 1.0),
            (30.0, 0.5),
        )
    # an array of tables is indexed by its elements' names; a case overrides its keys
    soft = [x for x in sw.cells if x.axes["case"] == "soft_ground"]
    assert all(x.cfg["controllers"][1]["i_max_a"] == 0.5 for x in soft)
    assert all(x.cfg["controllers"][1]["i_max_a"] == 3.0 for x in sw.cells if x not in soft)
    # the random draws come from their own seed, log-uniform inside the range
    alphas = sorted({x.axes["plant.alpha_n"] for x in sw.cells})
    assert len(alphas) == 2 and all(10.0 <= a <= 1000.0 for a in alphas)
    again = load_sweep(_write(tmp_path, text, "again.toml"))
    assert sorted({x.axes["plant.alpha_n"] for x in again.cells}) == alphas
    # the keys hash the resolved config: distinct cells, same key for the same config
    assert len({x.key for x in sw.cells}) == 48
    assert [x.key for x in again.cells] == [x.key for x in sw.cells]


def _validated_alone(sw, path, data_patch=None):
    """Each cell's config validated on its own: the file's tables with the cell's axis
    values and seed set, through the kind's schema (experiments.cli.parse_data)."""
    import copy
    import tomllib

    from experiments.cli import parse_data

    data = tomllib.loads(Path(path).read_text())
    data.pop("sweep")
    out = []
    for c in sw.cells:
        resolved = copy.deepcopy(data)
        for key, value in [*c.axes.items(), ("road.seeds", [c.seed])]:
            table = resolved
            *parts, last = key.split(".")
            for part in parts:
                table = (
                    next(t for t in table if t["name"] == part)
                    if isinstance(table, list)
                    else table[part]
                )
            table[last] = value
        cfg = parse_data(resolved, str(path), Path(path).stem)
        cfg["name"] = sw.name
        out.append(cfg)
    return out


def test_every_cell_is_its_config_validated_alone(tmp_path, monkeypatch):
    """The cells of other seeds are not validated again but derived (docs/sweeps.md);
    they must equal a validation of each cell alone, and a schema under which a seed's
    config depends on another key must fall back to validating every cell."""
    import experiments.cli

    path = _write(tmp_path, SMALL)
    sw = load_sweep(path)
    assert [c.cfg for c in sw.cells] == _validated_alone(sw, path)

    original = experiments.cli.parse_data

    def seed_dependent(data, source, stem):
        cfg = original(data, source, stem)
        # a made-up rule: the duration depends on both the seed and the speed
        cfg["road"]["duration_s"] += cfg["road"]["seeds"][0] * cfg["road"]["speed_kmh"]
        return cfg

    monkeypatch.setattr(experiments.cli, "parse_data", seed_dependent)
    sw = load_sweep(path)
    durations = {
        (c.cfg["road"]["speed_kmh"], c.seed): c.cfg["road"]["duration_s"] for c in sw.cells
    }
    assert durations == {(10.0, 3): 31.0, (10.0, 4): 41.0, (20.0, 3): 61.0, (20.0, 4): 81.0}
    assert [c.cfg for c in sw.cells] == _validated_alone(sw, path)


def test_batched_roads_equal_make_roads():
    road = {
        "profile": "iso8608",
        "class": "B",
        "gd_m3": None,
        "speed_kmh": 15.0,
        "duration_s": 1.0,
        "method": "white_noise",
        "n1_per_m": 0.011,
        "paper_eq12_scaling": False,
        "sample_rate_hz": 2000.0,
        "seeds": [5],
    }
    other = {**road, "speed_kmh": 40.0, "gd_m3": 4.372e-5}
    values, dt = batched_roads([road, other], [5, 9])
    assert_allclose(values[0], make_roads(road, [5]).values[0], rtol=1e-12, atol=1e-15)
    assert_allclose(values[1], make_roads(other, [9]).values[0], rtol=1e-12, atol=1e-15)
    assert dt == 1 / 2000.0


@pytest.mark.parametrize("n", [8001, 8000, 2, 1])
def test_batched_metrics_equal_the_single_run_metrics(n):
    """per_run_metrics takes the Wk RMS by Parseval's theorem from the weighted spectrum;
    workbench.metrics.wk_weighted_rms transforms it back first (odd and even lengths; a
    mean, and a component at the Nyquist frequency, which irfft reads from its real
    part alone)."""
    rng = np.random.default_rng(7)
    acc = 3.0 * rng.standard_normal((4, n)) + 0.7
    acc[1] += np.cos(np.pi * np.arange(n))
    acc[2] += np.sin(2 * np.pi * 4.0 * np.arange(n) / 400.0)  # 4 Hz, near Wk's peak
    m = per_run_metrics({"body_acc": acc, "suspension_travel": -acc, "tyre_load": acc}, 400.0)
    for i, x in enumerate(acc):
        assert_allclose(m["wk_rms_body_acc"][i], wk_weighted_rms(x, 400.0), rtol=1e-13, atol=0)
        assert_allclose(m["rms_body_acc"][i], rms(x), rtol=1e-15, atol=0)
    if n > 2:  # not 0 == 0: the signals have weighted energy
        assert np.all(m["wk_rms_body_acc"] > 0.1)


def test_batched_chunk_equals_the_kinds_runner(tmp_path):
    """The batched path (one run_batch per chunk) against the registered runner, which
    simulates each cell on its own (experiments.quarter_car.run_study)."""
    sw = load_sweep(_write(tmp_path, SMALL))
    cfgs = [c.cfg for c in sw.cells[:3]]
    batched = run_chunk("quarter_car", sw.source, cfgs)
    for cfg, (metrics, wall) in zip(cfgs, batched, strict=True):
        ref = run_cell("quarter_car", cfg, sw.source)
        assert set(metrics) == set(ref) and wall > 0
        for k in ref:
            assert_allclose(metrics[k], ref[k], rtol=1e-9, err_msg=k)


def test_sweep_stores_cells_and_report_rebuilds(tmp_path):
    cfg = _write(tmp_path, SMALL)
    out = tmp_path / "out"
    s = run_sweep(cfg, out, quiet=True)
    assert (s.n_cells, s.n_stored, s.n_computed) == (8, 0, 8)
    folder = out / "small"
    rows = _rows(folder / "cells.csv")
    assert [int(r["cell"]) for r in rows] == list(range(8))
    assert [int(r["seed"]) for r in rows] == [3, 4] * 4
    assert len(list((folder / "cells").glob("*.json"))) == 8

    # A faster drive over the same road class excites the body more (the road's velocity
    # PSD grows with speed, ISO 8608); mean over the paired seeds.
    def mean(i_max, speed):
        return np.mean(
            [
                float(r["sky/rms_body_acc"])
                for r in rows
                if float(r["controllers.sky.i_max_a"]) == i_max
                and float(r["road.speed_kmh"]) == speed
            ]
        )

    assert mean(1.0, 20.0) > mean(1.0, 10.0) > 0
    assert mean(3.0, 20.0) > mean(3.0, 10.0) > 0
    # the CSV holds each stored double exactly
    rec = json.loads((folder / "cells" / f"{rows[5]['key']}.json").read_text())
    assert float(rows[5]["sky/wk_rms_body_acc"]) == rec["metrics"]["sky/wk_rms_body_acc"]
    assert (folder / "heatmap_sky_rms_body_acc.png").is_file()
    text = (folder / "report.md").read_text()
    assert "8 of 8 cells stored" in text
    # `workbench report` rebuilds report, plots and cells.csv from the stored cells
    before = (folder / "cells.csv").read_text()
    (folder / "report.md").unlink()
    (folder / "cells.csv").unlink()
    assert main(["report", str(out)]) == 0
    assert (folder / "cells.csv").read_text() == before
    assert (folder / "report.md").read_text() == text
    # a resume of a complete sweep computes nothing
    again = run_sweep(cfg, out, resume=True, quiet=True)
    assert (again.n_stored, again.n_computed) == (8, 0)
    assert (folder / "cells.csv").read_text() == before


def test_cases_report_tornado_with_paired_standard_errors(tmp_path):
    text = (
        BASE
        + """
[sweep]
name = "abl"
seeds = [0, 1, 2]
seed_key = "road.seeds"
[[sweep.cases]]
name = "baseline"
[[sweep.cases]]
name = "one_amp"
set = { "controllers.sky.i_max_a" = 1.0 }
"""
    )
    out = tmp_path / "out"
    run_sweep(_write(tmp_path, text), out, quiet=True)
    folder = out / "abl"
    rows = _rows(folder / "cells.csv")
    base = np.array([float(r["sky/rms_body_acc"]) for r in rows if r["case"] == "baseline"])
    case = np.array([float(r["sky/rms_body_acc"]) for r in rows if r["case"] == "one_amp"])
    d = case - base  # paired by seed: rows are ordered case-major, seeds 0, 1, 2
    cells = [json.loads(p.read_text()) for p in (folder / "cells").glob("*.json")]
    diffs = paired_differences(cells, "case", "baseline")
    mean, se = diffs["one_amp"]["sky/rms_body_acc"]
    assert_allclose(mean, d.mean(), rtol=1e-12)
    assert_allclose(se, d.std(ddof=1) / np.sqrt(3), rtol=1e-12)
    assert (folder / "tornado.png").is_file()
    assert "Cases against `baseline`" in (folder / "report.md").read_text()


@pytest.mark.parametrize(
    ("sweep", "fragments"),
    [
        (
            '[sweep.grid]\n"road.speed_kph" = [10.0]',
            ["unknown key 'road.speed_kph'", "sweep cell 0"],
        ),
        ('[sweep.grid]\n"controllers.nope.i_max_a" = [1.0]', ["no table named 'nope'", "'sky'"]),
        (
            '[sweep.grid]\n"road.speed_kmh" = [10.0, "fast"]',
            ["key 'road.speed_kmh' = 'fast' has type str", "sweep cell 1"],
        ),
        (
            '[sweep.grid]\n"road.speed_kmh" = [10.0, 20.0]\n"controllers.sky.i_max_a" = [1.0, 4.0]',
            ["key 'controllers[0].i_max_a' = 4.0 is out of range", "sweep cell 1", "[0.0, 3.0]"],
        ),
        ('[sweep.grid]\n"road.speed_kmh" = []', ["'sweep.grid.road.speed_kmh' is an empty axis"]),
        (
            '[sweep.zip]\n"road.speed_kmh" = [10.0, 20.0]\n"road.duration_s" = [1.0]',
            [
                "equal lengths",
                "'sweep.zip.road.speed_kmh' has 2",
                "'sweep.zip.road.duration_s' has 1",
            ],
        ),
        ('[sweep.random]\nn = 2\n"road.speed_kmh" = { low = 5.0, high = 1.0 }', ["low < high"]),
        ("[sweep]\ngrids = 1", ["unknown key 'sweep.grids'"]),
        ('[sweep.grid]\n"road.speed_kmh" = [10.0, 10.0]', ["sweep cells 0 and 1 have the same"]),
    ],
)
def test_bad_input_names_file_and_key_and_writes_nothing(tmp_path, capsys, sweep, fragments):
    cfg = _write(tmp_path, BASE + sweep)
    out = tmp_path / "out"
    assert main(["sweep", str(cfg), "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(cfg) in err
    for f in fragments:
        assert f in err, (f, err)
    assert not out.exists()


def test_folder_of_another_sweep_config_is_refused(tmp_path, capsys):
    out = tmp_path / "out"
    run_sweep(_write(tmp_path, SMALL.replace("[10.0, 20.0]", "[10.0]")), out, quiet=True)
    folder = out / "small"
    before = {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}
    other = _write(tmp_path, SMALL, "other.toml")  # same sweep name, other content
    for extra in ([], ["--resume"]):
        assert main(["sweep", str(other), "--out", str(out), *extra]) == 2
        assert "holds the results of another sweep config" in capsys.readouterr().err
    # its own config without --resume is refused too; nothing was touched
    assert main(["sweep", str(tmp_path / "sweep.toml"), "--out", str(out)]) == 2
    assert "--resume" in capsys.readouterr().err
    assert {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()} == before
    # a folder not written by a sweep is never written into
    (out / "small2").mkdir()
    (out / "small2" / "notes.txt").write_text("mine")
    assert (
        main(
            [
                "sweep",
                str(_write(tmp_path, SMALL.replace('"small"', '"small2"'), "c.toml")),
                "--out",
                str(out),
            ]
        )
        == 2
    )
    assert "not written by `workbench sweep`" in capsys.readouterr().err
    assert sorted(p.name for p in (out / "small2").iterdir()) == ["notes.txt"]


def test_example_sweep_is_not_reproduced_and_run_refuses_sweeps(tmp_path, capsys):
    example = ROOT / "experiments" / "sweep_quarter_car_skyhook.toml"
    sw = load_sweep(example)
    assert len(sw.cells) >= 4
    with pytest.raises(ConfigError, match="run it with `workbench sweep`"):
        from experiments.cli import parse_config

        parse_config(example)
    from experiments.config import load_toml

    assert load_toml(example)["reproduce"] is False


@pytest.mark.slow
def test_generic_path_of_another_kind_equals_workbench_run(tmp_path):
    """A kind without a batched path (estimation_quarter_car) runs each cell through its
    registered runner; the cell with the base config's value equals `workbench run` of
    that config (metrics.json, flattened)."""
    from experiments.cli import run_config

    base = (ROOT / "experiments" / "estimation_quarter_car.toml").read_text()
    for old, new in (
        ("duration_s = 20.0", "duration_s = 1.0"),
        ("seeds = [0, 1, 2, 3]", "seeds = [0]"),
        ("settle_s = 2.0", "settle_s = 0.2"),
        ('kind = "estimation_quarter_car"', 'kind = "estimation_quarter_car"\nreproduce = false'),
    ):
        assert old in base, old
        base = base.replace(old, new)
    ref_cfg = _write(tmp_path, base, "est.toml")
    run_config(ref_cfg, tmp_path / "ref")
    ref = json.loads((tmp_path / "ref" / "est" / "metrics.json").read_text())
    text = (
        base + '\n[sweep]\nname = "est_sweep"\n[sweep.grid]\n"sensors.lowpass_hz" = [50.0, 100.0]\n'
    )
    run_sweep(_write(tmp_path, text, "est_sweep.toml"), tmp_path / "out", quiet=True)
    rows = _rows(tmp_path / "out" / "est_sweep" / "cells.csv")
    assert [float(r["sensors.lowpass_hz"]) for r in rows] == [50.0, 100.0]
    flat = {f"{k}/{m}": v for k, d in ref.items() for m, v in d.items()}
    assert set(flat) <= set(rows[1])
    for k, v in flat.items():
        assert float(rows[1][k]) == v, k
    assert any(float(rows[0][k]) != v for k, v in flat.items())


def test_cached_roads_draw_each_road_once_and_equal_a_batched_draw():
    """A road's samples do not depend on the other roads drawn with it (bit for bit),
    so the per-process cache gives every cell the road a single batched draw gives."""
    from experiments import sweep as sweep_mod

    road = {
        "profile": "iso8608",
        "class": "B",
        "gd_m3": None,
        "speed_kmh": 15.25,  # a road no other test draws: not yet in the cache
        "duration_s": 0.5,
        "method": "white_noise",
        "n1_per_m": 0.011,
        "paper_eq12_scaling": False,
        "sample_rate_hz": 2000.0,
        "seeds": [0],
    }
    other = {**road, "speed_kmh": 40.25}
    tables = [road, other, road, road, other]
    seeds = [3, 3, 4, 3, 4]
    direct, dt = batched_roads(tables, seeds)
    alone, _ = batched_roads([road], [4])
    np.testing.assert_array_equal(np.asarray(direct)[2], np.asarray(alone)[0])
    calls = []
    original = sweep_mod.batched_roads

    def counting(t, s):
        calls.append(len(t))
        return original(t, s)

    try:
        sweep_mod.batched_roads = counting
        values, dt2 = sweep_mod.cached_roads(tables, seeds)
        again, _ = sweep_mod.cached_roads(tables[:2], seeds[:2])
        # the runs' roads as one JAX array: the same sequence gives the same array back
        runs, dt3 = sweep_mod.run_roads(tables, seeds)
        runs_again, _ = sweep_mod.run_roads(list(tables), list(seeds))
        fewer, _ = sweep_mod.run_roads(tables[1:], seeds[1:])
    finally:
        sweep_mod.batched_roads = original
    assert calls == [4] and dt2 == dt == dt3  # four distinct (table, seed) pairs, each drawn once
    np.testing.assert_array_equal(values, np.asarray(direct))
    np.testing.assert_array_equal(again, np.asarray(direct)[:2])
    np.testing.assert_array_equal(np.asarray(runs), np.asarray(direct))
    np.testing.assert_array_equal(np.asarray(fewer), np.asarray(direct)[1:])
    assert runs_again is runs and fewer is not runs


def test_pipeline_compiles_the_loop_once_and_equals_chunks_alone(tmp_path):
    """The in-process pipeline runs two chunks' batches beside each other: one
    compilation of the batched loop for three chunks, and each chunk's cells as that
    chunk run alone."""
    text = SMALL.replace("duration_s = 1.0", "duration_s = 0.37")  # a loop shape of its own
    text = text.replace('seed_key = "road.seeds"', 'seed_key = "road.seeds"\nruns_per_chunk = 2')
    text = text.replace('"road.speed_kmh" = [10.0, 20.0]', "")
    text = text.replace(
        '"controllers.sky.i_max_a" = [1.0, 3.0]', '"controllers.sky.i_max_a" = [1.0, 2.0, 3.0]'
    )
    sw = load_sweep(_write(tmp_path, text))
    assert len(sw.cells) == 6
    with backend_compiles() as compiles:
        run_sweep(sw, tmp_path / "out", quiet=True)
    loops = [c for c in compiles if c.endswith("_run)") or c.endswith("_one_chunk)")]
    assert len(loops) == 1, compiles
    rows = _rows(tmp_path / "out" / "small" / "cells.csv")
    for i in (0, 2, 4):  # chunk by chunk, alone
        alone = run_chunk("quarter_car", sw.source, [c.cfg for c in sw.cells[i : i + 2]])
        for row, (metrics, _) in zip(rows[i : i + 2], alone, strict=True):
            assert {k: float(row[k]) for k in metrics} == metrics
