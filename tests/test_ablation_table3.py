"""The Table 3 ablations as sweep configs (experiments/ablation_table3*.toml): every case
validates, a case's metrics equal a direct quarter-car run, and a cell whose simulation
diverges is stored as failed while the sweep goes on.

Reference values: the calibrated set is the one `quarter_car_table3` finds (swapped
springs, Table 1 with A > 0, alpha = 0 N, tau_coil = 50 ms; docs/sweeps.md); the direct
run is :func:`experiments.quarter_car.run_quarter_car_batch` with eq. (13) of
:func:`workbench.metrics.reduction_ratio`. Short roads and two seeds keep the tests fast.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from experiments.config import ConfigError, RunError
from experiments.quarter_car import batch_metrics, make_roads, run_quarter_car_batch
from experiments.sweep import CellFailed, load_sweep, run_chunk, run_sweep, sweep_experiment
from tests.conftest import ROOT, assert_allclose
from workbench.controllers import Passive, SkyHook
from workbench.damper import TABLE1_CORRECTED
from workbench.metrics import reduction_ratio
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, SECTION41_PRINTED

ABLATION = ROOT / "experiments" / "ablation_table3.toml"
SIGN = ROOT / "experiments" / "ablation_table3_sign.toml"
KEYS = ("rms_body_acc", "rms_suspension_travel", "rms_tyre_load")


def _short(path: Path, tmp_path: Path, duration: float = 0.5, extra: str = "") -> Path:
    text = path.read_text()
    assert "duration_s = 20.0" in text and "seeds = [0, 1, 2, 3]" in text
    text = text.replace("duration_s = 20.0", f"duration_s = {duration}")
    text = text.replace("seeds = [0, 1, 2, 3]", "seeds = [0, 1]")
    out = tmp_path / path.name
    out.write_text(text + extra)
    return out


def test_ablation_configs_parse_and_every_case_validates():
    sw = load_sweep(ABLATION)
    assert len(sw.cells) == 14 and sw.axis_names == ("case",)
    base = sw.cells[0]
    assert base.axes["case"] == "baseline"
    cfg = base.cfg
    assert cfg["plant"]["preset"] == "calibrated" and cfg["plant"]["damper"] == "calibrated"
    assert cfg["road"]["seeds"] == [0, 1, 2, 3] and cfg["reduction_against"] == "passive"
    # the calibration's G_d to all digits; the embedded default is it rounded
    assert cfg["road"]["gd_m3"] != CALIBRATED_GD
    assert abs(cfg["road"]["gd_m3"] / CALIBRATED_GD - 1) < 1e-4
    # the cells of a case differ from the baseline only in the case's overrides
    printed = next(c for c in sw.cells if c.axes["case"] == "ks/kt printed").cfg
    assert printed["plant"] == {**cfg["plant"], "preset": "section41_printed"}
    sign = load_sweep(SIGN)
    assert len(sign.cells) == 2 * 3 * 4 * 3
    assert sign.axis_names == ("plant.preset", "road.gd_m3", "plant.alpha_n", "plant.tau_coil_s")
    # both are experiments of `workbench reproduce`, right after Table 3 (order 10)
    assert {c.cfg["reproduce"] for c in [*sw.cells, *sign.cells]} == {True}
    assert (sw.cells[0].cfg["order"], sign.cells[0].cfg["order"]) == (11, 12)


def test_case_equals_a_direct_quarter_car_run(tmp_path):
    """The 'ks/kt printed' case through the sweep's batched path (beside the baseline)
    against the two controllers run directly on the same roads (the sweep's batched path
    against the kind's runner: tests/test_sweep.py)."""
    sw = load_sweep(_short(ABLATION, tmp_path))
    cells = [c for c in sw.cells if c.axes["case"] in ("baseline", "ks/kt printed")]
    (m_base, _), (m_case, _) = run_chunk("quarter_car", sw.source, [c.cfg for c in cells])
    assert set(m_base) == set(m_case) and m_base != m_case
    road = cells[1].cfg["road"]
    params = SECTION41_PRINTED.replace(damper=CALIBRATED.damper)
    assert params.damper == TABLE1_CORRECTED.replace(alpha=0.0, tau_coil=0.05)
    roads = make_roads(road)
    direct = {
        name: batch_metrics(run_quarter_car_batch(params, ctrl, roads, 0.5), 400.0)
        for name, ctrl in (("passive", Passive(0.0)), ("sky-hook", SkyHook()))
    }
    for k in KEYS:
        assert_allclose(m_case[f"passive/{k}"], direct["passive"][k], rtol=1e-9, err_msg=k)
        assert_allclose(m_case[f"sky-hook/{k}"], direct["sky-hook"][k], rtol=1e-9, err_msg=k)
        rr = reduction_ratio(direct["passive"][k], direct["sky-hook"][k])
        assert_allclose(m_case[f"sky-hook/{k}_reduction_pct"], rr, rtol=1e-8, atol=1e-9)
    assert not any(k.startswith("passive/") and k.endswith("_pct") for k in m_case)


@pytest.mark.parametrize("value", ["[]", '["a", "a"]', '"passive/rms_body_acc"', "[1]"])
def test_bad_report_metrics_is_a_config_error(tmp_path, value):
    path = tmp_path / "bad.toml"
    text = ABLATION.read_text()
    i = text.index("report_metrics = [")
    j = text.index("]\n", i) + 2
    path.write_text(text[:i] + f"report_metrics = {value}\n" + text[j:])
    with pytest.raises(ConfigError, match=r"'sweep\.report_metrics' = .* must be a non-empty"):
        load_sweep(path)


def test_reduction_against_must_name_a_controller(tmp_path):
    text = _short(ABLATION, tmp_path).read_text()
    path = tmp_path / "bad.toml"
    path.write_text(text.replace('reduction_against = "passive"', 'reduction_against = "nope"'))
    sw = load_sweep(path)
    with pytest.raises(ConfigError, match="'reduction_against' = 'nope' names no controller"):
        run_chunk("quarter_car", sw.source, [sw.cells[0].cfg])


def _diverging(tmp_path: Path) -> Path:
    """Two cases on 0.2 s roads: a calm road and one far rougher than any class."""
    text = _short(ABLATION, tmp_path, duration=0.2).read_text()
    head = text[: text.index("[sweep]")]
    path = tmp_path / "div.toml"
    path.write_text(
        head
        + """[sweep]
name = "div"
runs_per_chunk = 4
report_metrics = ["sky-hook/rms_tyre_load_reduction_pct", "nope/rms"]
[[sweep.cases]]
name = "calm"
set = { "road.gd_m3" = 1e-5 }
[[sweep.cases]]
name = "rough"
set = { "road.gd_m3" = 1.0 }
"""
    )
    return path


def test_diverged_cell_is_stored_as_failed_and_the_sweep_goes_on(tmp_path):
    """A road far rougher than any class (G_d = 1 m³) drives Table 1's damper into a
    diverging hysteretic state; that cell is stored with the message, the other is not
    affected, and the report lists it."""
    path = _diverging(tmp_path)
    sw = load_sweep(path)
    res = run_chunk("quarter_car", sw.source, [sw.cells[1].cfg])
    assert isinstance(res[0][0], CellFailed) and "diverged" in res[0][0].message
    out = tmp_path / "out"
    s = run_sweep(path, out, quiet=True)
    assert (s.n_cells, s.n_computed) == (2, 2)
    folder = out / "div"
    with (folder / "cells.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    assert [r["case"] for r in rows] == ["calm", "rough"]
    assert rows[0]["error"] == "" and float(rows[0]["passive/rms_body_acc"]) > 0
    assert "simulation diverged" in rows[1]["error"] and rows[1]["passive/rms_body_acc"] == ""
    rec = json.loads((folder / "cells" / f"{rows[1]['key']}.json").read_text())
    assert rec["metrics"] == {} and "simulation diverged" in rec["error"]
    report = (folder / "report.md").read_text()
    assert "**Failed:** 1 cells diverged" in report and "cell 1 (case = rough)" in report
    assert "| case | n | sky-hook/rms_tyre_load_reduction_pct | passive/rms_body_acc |" in report
    assert "`sweep.report_metrics` names no stored metric: nope/rms." in report
    assert np.isfinite(float(rows[0]["sky-hook/rms_tyre_load_reduction_pct"]))
    # stored as failed: a resume does not recompute it
    assert run_sweep(path, out, resume=True, quiet=True).n_computed == 0


def test_reproduce_refuses_a_sweep_with_failed_cells(tmp_path):
    """As an experiment of `workbench reproduce` a sweep with a failed cell is an error
    (the earlier experiment folder is kept), not a summary over the other cells."""
    with pytest.raises(RunError, match=r"1 cells diverged; cell 1: .*simulation diverged"):
        sweep_experiment(load_sweep(_diverging(tmp_path)), tmp_path / "exp", quiet=True)
