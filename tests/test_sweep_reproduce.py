"""Sweeps inside `workbench reproduce`: a config with a [sweep] table runs into its own
experiment folder (the sweep's files beside metrics.json and its report section), the
Appendix D summary hook against a direct computation, a failed or killed sweep leaves
the earlier folder as it was, the linspace axis form, and bad input.

Reference values: the direct computation is the hand-written loop the Appendix D
kind had before it became a sweep (one ``run_batch`` of every grid point per seed, the
same batch composition), so the metrics must agree bit for bit; the grid values must
equal ``numpy.linspace`` bit for bit (docs/sweeps.md).
"""

from __future__ import annotations

import json
import math
import os
import shutil
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import jax
import numpy as np
import pytest

import experiments.sweep as sweep_module
from experiments.cli import main, parse_config
from experiments.config import ConfigError, load_toml
from experiments.sweep import load_sweep, plan_chunks
from tests.conftest import ROOT, edited_config
from tests.test_sweep_resume import BASE

APPENDIX_D = ROOT / "experiments" / "appendix_d.toml"
SMALL = (
    ("duration_s = 20.0", "duration_s = 0.5"),
    ("seeds = [0, 1, 2, 3, 4, 5]", "seeds = [0, 1]"),
    ("num = 11", "num = 2"),
)
RHO, MU = "controllers.combined.rho", "controllers.combined.mu"


def _snapshot(folder: Path) -> dict[str, bytes]:
    return {str(p.relative_to(folder)): p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def _reproduce(exp: Path, out: Path) -> int:
    return main(["reproduce", "--quiet", "--experiments", str(exp), "--out", str(out)])


@pytest.fixture(scope="module")
def reproduced(tmp_path_factory):
    """A 2 x 2 grid, 2 seeds, 0.5 s Appendix D sweep reproduced into a results folder."""
    root = tmp_path_factory.mktemp("reproduce_sweep")
    exp = root / "exp"
    exp.mkdir()
    cfg = edited_config(APPENDIX_D, exp, SMALL)
    out = root / "out"
    assert _reproduce(exp, out) == 0
    return cfg, exp, out


def test_reproduce_runs_a_sweep_config_into_its_folder(reproduced):
    _, _, out = reproduced
    folder = out / "appendix_d"
    names = {p.name for p in folder.iterdir()}
    assert {"sweep.json", "cells", "cells.csv", "report.md", "metrics.json", "timing.json"} <= names
    assert {"grid.json", "heat_map.png"} <= names
    assert len(list((folder / "cells").glob("*.json"))) == 8  # 2 x 2 x 2 seeds
    assert len((folder / "cells.csv").read_text().splitlines()) == 1 + 8
    metrics = json.loads((folder / "metrics.json").read_text())
    first, *rest = metrics
    assert first.startswith("argmin_rho") and rest == [
        "paper_rho1.00_mu0.00",
        "skyhook_rho1.00_mu0.00",
    ]
    assert all(set(v) == {"peak_body_acc", "rms_body_acc"} for v in metrics.values())
    report = (out / "report.md").read_text()
    assert "<!-- workbench: begin appendix_d order=90 -->" in report
    assert "## Appendix D: rho/mu grid on 1-10 Hz white noise" in report
    assert "2 x 2 grid of rho and mu of `combined` (type `mixed`)" in report
    assert "| paper (Appendix D) | 0.70 | 0.10 |" in report
    assert "| heave | 1.15 |" in report  # the modal table
    assert "run_s" in json.loads((folder / "timing.json").read_text())
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_summary_metrics_equal_a_direct_computation(reproduced):
    """The hand-written loop: per seed one batch of every grid point (rho-major)."""
    from experiments.controllers import BuildContext, build_controller
    from experiments.full_vehicle import appendix_d_road, build_observer, run_batch
    from experiments.plants import build_full_vehicle
    from workbench.full_vehicle import FullVehicle

    cfg_path, _, out = reproduced
    sw = load_sweep(cfg_path)
    cfg = sw.cells[0].cfg
    veh, _ = build_full_vehicle(cfg, str(cfg_path))
    observer, _ = build_observer(cfg, str(cfg_path))
    plant = FullVehicle.for_params(veh, signal_set="body_acc")
    table = cfg["controllers"][0]
    rhos, mus = np.linspace(0.0, 1.0, 2), np.linspace(0.0, 1.0, 2)
    ctx = BuildContext("full_vehicle", veh, str(cfg_path), "controllers[0]")
    ctrls = [build_controller({**table, "rho": r, "mu": u}, ctx) for r in rhos for u in mus]
    peaks = np.zeros((2, 2, 2))
    rmss = np.zeros_like(peaks)
    for s in range(2):
        road = appendix_d_road({**cfg, "seed": s}, str(cfg_path))
        sig = run_batch(
            plant, [veh] * 4, ctrls, [road] * 4, [jax.random.PRNGKey(s)] * 4, observer,
            0.5, 400.0, 2000.0,
        )  # fmt: skip
        acc = sig["body_acc"]
        peaks[s] = np.max(np.abs(acc), axis=1).reshape(2, 2)
        rmss[s] = np.sqrt(np.mean(acc**2, axis=1)).reshape(2, 2)
    mean_peak = peaks.mean(axis=0)
    i, j = np.unravel_index(np.argmin(mean_peak), mean_peak.shape)
    expect = {
        f"argmin_rho{rhos[i]:.2f}_mu{mus[j]:.2f}": (mean_peak[i, j], rmss.mean(0)[i, j]),
        "paper_rho1.00_mu0.00": (mean_peak[1, 0], rmss.mean(0)[1, 0]),
        "skyhook_rho1.00_mu0.00": (mean_peak[1, 0], rmss.mean(0)[1, 0]),
    }
    metrics = json.loads((out / "appendix_d" / "metrics.json").read_text())
    assert metrics == {
        k: {"peak_body_acc": float(p), "rms_body_acc": float(r)} for k, (p, r) in expect.items()
    }
    grid = json.loads((out / "appendix_d" / "grid.json").read_text())
    assert grid["rho"] == rhos.tolist() and grid["mu"] == mus.tolist()
    assert grid["mean_peak_body_acc"] == mean_peak.tolist()
    assert grid["std_peak_body_acc"] == peaks.std(axis=0, ddof=1).tolist()
    assert grid["argmin"] == {"rho": float(rhos[i]), "mu": float(mus[j])}


@pytest.mark.parametrize("error", [KeyboardInterrupt, RuntimeError])
def test_failed_sweep_in_reproduce_keeps_the_earlier_folder(
    reproduced, tmp_path, monkeypatch, error
):
    _, exp, out0 = reproduced
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    before = _snapshot(out)
    real, calls = sweep_module.run_chunk, []

    def failing(kind, source, cfgs):
        calls.append(len(cfgs))
        if len(calls) == 2:  # the first chunk's cells are stored by then
            raise error("stop")
        return real(kind, source, cfgs)

    monkeypatch.setattr(sweep_module, "run_chunk", failing)
    if error is KeyboardInterrupt:
        assert _reproduce(exp, out) == 130
    else:
        with pytest.raises(RuntimeError, match="stop"):
            _reproduce(exp, out)
    assert calls == [4, 4]
    assert _snapshot(out) == before
    assert sorted(p.name for p in out.iterdir()) == ["appendix_d", "report.md"]


@pytest.mark.slow
def test_killed_sweep_in_reproduce_keeps_the_earlier_folder(reproduced, tmp_path):
    """SIGKILL in the second chunk: the earlier folder is untouched, and the next run
    removes the staging folder the killed one left."""
    _, exp, out0 = reproduced
    out = tmp_path / "out"
    shutil.copytree(out0, out)
    before = _snapshot(out)
    script = textwrap.dedent(f"""
        import os, signal, sys
        import experiments.sweep as sm
        from experiments.cli import main
        real, calls = sm.run_chunk, []
        def killed(kind, source, cfgs):
            calls.append(1)
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGKILL)
            return real(kind, source, cfgs)
        sm.run_chunk = killed
        sys.exit(main(["reproduce", "--quiet", "--experiments", {str(exp)!r}, "--out",
                       {str(out)!r}]))
    """)
    proc = subprocess.run([sys.executable, "-c", script], cwd=ROOT, capture_output=True)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-2000:]
    left = [p for p in out.iterdir() if p.name.startswith(".appendix_d.partial-")]
    assert len(left) == 1 and (left[0] / "sweep.json").is_file()
    assert {k: v for k, v in _snapshot(out).items() if not k.startswith(".")} == before
    from experiments.results import clean_leftovers

    assert clean_leftovers(out)[0] == [left[0].name]
    assert _snapshot(out) == before


def test_shipped_grid_is_numpy_linspace_and_one_batch_per_seed():
    sw = load_sweep(APPENDIX_D)
    assert len(sw.cells) == 11 * 11 * 6
    assert sw.layout == {RHO: "grid", MU: "grid"}
    grid = np.linspace(0.0, 1.0, 11).tolist()
    assert list(dict.fromkeys(c.axes[RHO] for c in sw.cells)) == grid  # bit for bit
    assert list(dict.fromkeys(c.axes[MU] for c in sw.cells)) == grid
    assert 0.30000000000000004 in grid
    chunks = plan_chunks(sw, list(sw.cells))
    # the batches of the hand-written loop: per seed all 121 points, rho-major
    assert len(chunks) == 6
    for s, idx in enumerate(chunks):
        cells = [sw.cells[i] for i in idx]
        assert [c.seed for c in cells] == [s] * 121
        assert [(c.axes[RHO], c.axes[MU]) for c in cells] == [(r, u) for r in grid for u in grid]
        assert {c.cfg["seed"] for c in cells} == {s}


def test_every_reproduce_config_parses():
    """The whole reproduction still lists every experiment: each config it runs parses
    (a sweep: every cell, and its summary's check)."""
    from experiments.sweep import check_experiment

    names = []
    for path in sorted((ROOT / "experiments").glob("*.toml")):
        data = load_toml(path)
        if not data.get("reproduce", True):
            continue
        if "sweep" in data:
            sw = load_sweep(path)
            check_experiment(sw)
            names.append(sw.name)
        else:
            names.append(parse_config(path)[0]["name"])
    assert "appendix_d" in names and len(names) == len(set(names))


BAD_SWEEP = """
kind = "full_vehicle_appendix_d"
duration_s = 0.5
{top}
[[controllers]]
name = "c"
type = "mixed"
{extra}
"""


@pytest.mark.parametrize(
    ("extra", "fragments"),
    [
        (
            '[sweep]\n[sweep.grid]\n"controllers.c.rho" = [0.0, 1.0]',
            ["key 'sweep.grid'", "'controllers.c.rho' and 'controllers.c.mu'", "(grid)"],
        ),
        (
            '[sweep]\n[sweep.grid]\n"controllers.c.rho" = [0.0, 0.5]\n'
            '"controllers.c.mu" = [0.0, 1.0]',
            ["key 'sweep.grid.controllers.c.rho' = [0.0, 0.5]", "1.0 among them"],
        ),
        (
            '[sweep]\n[sweep.grid]\n"controllers.c.rho" = [1.0]\n"controllers.c.mu" = [0.0, 1.0]',
            ["key 'sweep.grid.controllers.c.rho' = [1.0]", "at least 2 values"],
        ),
        (
            '[sweep]\n[sweep.grid]\n"controllers.c.rho" = { start = 0.0, stop = 1.0 }',
            ["key 'sweep.grid.controllers.c.rho'", "exactly the keys start, stop, num"],
        ),
        (
            '[sweep]\n[sweep.grid]\n"controllers.c.rho" = { start = 0.0, stop = 1.0, num = 0 }',
            ["key 'sweep.grid.controllers.c.rho'", "num = 0 must be an integer in [1, 100000]"],
        ),
        (
            '[sweep]\n[sweep.zip]\n"controllers.c.rho" = { start = "a", stop = 1.0, num = 2 }',
            ["key 'sweep.zip.controllers.c.rho'", "start = 'a', stop = 1.0 must be finite"],
        ),
        (
            '[sweep]\n[sweep.grid]\n"controllers.c.rho" = { start = 0.0, stop = 2.0, num = 3 }'
            '\n"controllers.c.mu" = [0.0, 1.0]',
            ["key 'controllers[0].rho' = 2.0 is out of range", "sweep cell 4"],
        ),
    ],
)
def test_bad_sweep_in_reproduce_names_file_and_key(tmp_path, capsys, extra, fragments):
    _refused(tmp_path, capsys, "", extra, fragments)


def test_old_grid_keys_in_a_sweep_are_refused_before_anything_runs(tmp_path, capsys):
    grid = (
        '[sweep]\n[sweep.grid]\n"controllers.c.rho" = [0.0, 1.0]\n"controllers.c.mu" = [0.0, 1.0]'
    )
    fragments = ["key 'n_rho' = 11 is no longer read", "[sweep] table"]
    _refused(tmp_path, capsys, "n_rho = 11", grid, fragments)


def _refused(tmp_path, capsys, top, extra, fragments):
    exp = tmp_path / "exp"
    exp.mkdir()
    path = exp / "d.toml"
    path.write_text(BAD_SWEEP.format(top=top, extra=extra))
    out = tmp_path / "out"
    assert _reproduce(exp, out) == 2
    err = capsys.readouterr().err
    assert "Traceback" not in err and str(path) in err, err
    for f in fragments:
        assert f in err, (f, err)
    assert not out.exists()


def test_a_cell_runs_alone_and_old_grid_keys_are_refused(tmp_path):
    from experiments.cli import run_config

    p = tmp_path / "cell.toml"
    p.write_text('kind = "full_vehicle_appendix_d"\nduration_s = 0.5\nseed = 1\n')
    res = run_config(p, tmp_path / "out")
    m = json.loads((tmp_path / "out" / "cell" / "metrics.json").read_text())
    assert list(m) == ["combined"] and m["combined"]["peak_body_acc"] > 0
    assert "road seed 1" in res.report_md
    for key in ("n_rho", "n_mu", "seeds"):
        p.write_text(f'kind = "full_vehicle_appendix_d"\n{key} = 3\n')
        with pytest.raises(ConfigError, match=rf"{p}: key '{key}' = 3 is no longer read"):
            run_config(p, tmp_path / "out2")
    assert not (tmp_path / "out2").exists()


# the 1 s sky-hook config of the resume tests, here part of the reproduction
QUARTER_CAR = (
    BASE.replace("reproduce = false\n", 'title = "Sky-hook current"\n')
    + """[sweep]
name = "qc"
seeds = [3, 4]
seed_key = "road.seeds"
[sweep.grid]
"controllers.sky.i_max_a" = [1.0, 3.0]
"""
)


def test_a_kind_without_summary_gets_the_generic_sweep_report(tmp_path):
    exp = tmp_path / "exp"
    exp.mkdir()
    (exp / "qc.toml").write_text(QUARTER_CAR)
    out = tmp_path / "out"
    assert _reproduce(exp, out) == 0
    folder = out / "qc"
    cells = [json.loads(p.read_text()) for p in (folder / "cells").glob("*.json")]
    metrics = json.loads((folder / "metrics.json").read_text())
    assert sorted(metrics) == ["controllers.sky.i_max_a = 1.0", "controllers.sky.i_max_a = 3.0"]
    for label, row in metrics.items():
        amps = float(label.rsplit("= ", 1)[1])
        recs = [c for c in cells if c["axes"]["controllers.sky.i_max_a"] == amps]
        assert len(recs) == 2
        for m, v in row.items():
            assert math.isclose(v, np.mean([r["metrics"][m] for r in recs]), rel_tol=1e-15)
    report = (out / "report.md").read_text()
    assert "<!-- workbench: begin qc order=100 -->\n## Sky-hook current" in report
    assert (folder / "cells.csv").is_file() and (folder / "sweep.json").is_file()
    assert os.path.getsize(folder / "lines.png") > 1000
