"""Full-vehicle experiment kinds: config errors, a short road test and a small Appendix D grid."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from experiments.cli import main, parse_config, run_config
from experiments.config import ConfigError
from experiments.full_vehicle import (
    METRIC_NAMES,
    PAPER_TABLES,
    band_rms,
    simulate_road_test,
)
from experiments.plants import damper_set, damper_set_names
from experiments.registry import load_kinds
from workbench.attitude import MixedController
from workbench.validate import ParameterError

ROAD = """
kind = "full_vehicle_road_test"
duration_s = {duration}
repetitions = 2
speed_kmh = {speed}
paper_table = "{table}"
{extra}
[track]
name = "{track}"
{track_extra}
"""


def write(
    tmp_path,
    name="exp",
    duration=1.0,
    speed=10.0,
    table="none",
    track="torture_pits",
    extra="",
    track_extra="",
):
    p = tmp_path / f"{name}.toml"
    p.write_text(
        textwrap.dedent(
            ROAD.format(
                duration=duration,
                speed=speed,
                table=table,
                track=track,
                extra=extra,
                track_extra=track_extra,
            )
        )
    )
    return p


def test_kinds_are_registered():
    load_kinds()
    from experiments.registry import runners

    assert {"full_vehicle_road_test", "full_vehicle_appendix_d"} <= set(runners())


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"track": "moon_surface"}, r"track\.name' = 'moon_surface' is not allowed; allowed: "),
        ({"speed": 0.0}, r"speed_kmh' = 0.0 must be a number > 0"),
        ({"speed": -3.0}, r"speed_kmh' = -3.0 must be a number > 0"),
        (
            {"duration": 60.0, "track": "impact_bump", "speed": 7.0},
            r"track 'impact_bump' is 45 m long \(length_m\) but a 60 s run at 7 km/h needs 116.7 m",
        ),
        (
            {"extra": "[sensors]\nrate_hz = 500.0\n"},
            r"sensor_rate_hz = 500 is not an integer multiple of control_rate_hz = 400",
        ),
        (
            {"extra": "[plant]\ni_xx_kgm2 = -800.0\n"},
            r"key 'plant\.i_xx_kgm2' = -800.0 is out of range",
        ),
        ({"extra": '[plant]\ndamper = "unobtainium"\n'}, r"plant\.damper' = 'unobtainium'"),
        (
            {"extra": "[plant]\nyield_share = 1.5\n"},
            r"key 'plant\.yield_share' = 1.5 is out of range",
        ),
        (
            {"extra": '[plant]\ndamper = "table1_corrected"\nyield_share = 0.5\n'},
            r"key 'plant\.yield_share' = 0.5 applies to damper = 'section22_linear' only",
        ),
        (
            {"extra": '[plant]\ntype = "quarter_car"\n'},
            r"key 'plant\.type' = 'quarter_car' is not allowed; allowed: 'full_vehicle'",
        ),
        (
            {"track_extra": "pit_depth_m = 0.05\n", "track": "same_sine", "speed": 14.0},
            r"'track\.pit_depth_m' does not apply to track 'same_sine'",
        ),
    ],
)
def test_bad_configs_give_clear_errors(tmp_path, kwargs, message):
    path = write(tmp_path, **kwargs)
    with pytest.raises(ConfigError, match=message) as info:
        run_config(path, tmp_path / "out")
    assert str(path) in str(info.value)
    assert not (tmp_path / "out").exists()


def test_cli_reports_config_error_with_exit_code(tmp_path, capsys):
    path = write(tmp_path, track="moon_surface")
    assert main(["run", str(path), "--out", str(tmp_path / "o")]) == 2
    assert "moon_surface" in capsys.readouterr().err


def test_short_road_test_writes_the_output_contract(tmp_path):
    path = write(tmp_path, name="pits", duration=2.0, table="8")
    res = run_config(path, tmp_path / "out")
    folder = tmp_path / "out" / "pits"
    metrics = json.loads((folder / "metrics.json").read_text())
    assert set(metrics) == {"passive", "skyhook", "combined"}
    for ctrl in metrics.values():
        assert set(ctrl) == set(METRIC_NAMES)
        assert all(isinstance(v, float) for v in ctrl.values())
    for png in ("time_history.png", "psd.png", "error_bars.png"):
        assert (folder / png).stat().st_size > 1000
    reps = json.loads((folder / "repetitions.json").read_text())
    assert len(reps["skyhook"]) == 2
    # one report row per row of Table 8
    lines = res.report_md.splitlines()
    for label, *_ in PAPER_TABLES["8"]["rows"]:
        assert sum(ln.startswith(f"| {label} |") for ln in lines) == 1, label
    # the first pit reaches the front axle after 1.8 s: passive body motion is excited
    assert metrics["passive"]["peak_body_acc"] > 1.0
    assert (tmp_path / "out" / "report.md").exists()
    # the band split of the body acceleration is in the report and adds up to the RMS
    bands = json.loads((folder / "acc_bands.json").read_text())
    for name in ("passive", "skyhook", "combined"):
        total = np.mean([r["rms_body_acc"] ** 2 for r in reps[name]])
        assert np.sum(np.square(bands[name])) == pytest.approx(total, rel=1e-9)
    assert sum("RMS body acceleration by band" in ln for ln in lines) == 1
    # the vertical mode is also judged on the body-mode band alone, from the same split
    (mode_line,) = [ln for ln in lines if ln.startswith("- vertical, body-mode band 0-3 Hz")]
    g_sky = 100.0 * (bands["passive"][0] - bands["skyhook"][0]) / bands["passive"][0]
    assert f"skyhook {'yes' if g_sky > 0 else 'NO'} ({g_sky:+.1f} %)" in mode_line


def test_band_rms_is_a_parseval_split():
    # Parseval: the band mean squares partition mean(x^2); a sinusoid of amplitude A
    # on a whole number of periods has RMS A/sqrt(2), all in the band holding its frequency
    rate, n = 400.0, 8000
    t = np.arange(n) / rate
    x = 2.0 * np.sin(2 * np.pi * 1.2 * t) + 0.5 * np.sin(2 * np.pi * 6.5 * t) + 0.1
    b = band_rms(x, rate)
    assert b[0] == pytest.approx(np.sqrt(2.0**2 / 2 + 0.1**2), rel=1e-12)
    assert b[1] == pytest.approx(0.5 / np.sqrt(2), rel=1e-12)
    assert b[2] == pytest.approx(0.0, abs=1e-12)
    rng = np.random.default_rng(0)
    y = rng.normal(size=(3, 1001))  # odd length: no Nyquist bin
    assert np.sum(band_rms(y, rate) ** 2, axis=-1) == pytest.approx(np.mean(y**2, axis=-1))


def test_appendix_d_chunk_equals_the_kinds_runner(tmp_path):
    """One batch of several cells (the sweep's chunk) against `workbench run` of each
    cell alone (a batch of one)."""
    from experiments.full_vehicle import appendix_d_chunk

    paths, cfgs = [], []
    for k, (rho, mu) in enumerate(((0.7, 0.1), (0.0, 1.0), (1.0, 0.0))):
        p = tmp_path / f"c{k}.toml"
        p.write_text(
            textwrap.dedent(f"""
            kind = "full_vehicle_appendix_d"
            duration_s = 0.5
            seed = 2
            [[controllers]]
            name = "combined"
            type = "mixed"
            rho = {rho}
            mu = {mu}
            """)
        )
        paths.append(p)
        cfgs.append(parse_config(p)[0])
    rows = appendix_d_chunk(cfgs, "cells")
    assert rows[0] != rows[1]
    for p, row in zip(paths, rows, strict=True):
        run_config(p, tmp_path / "out")
        m = json.loads((tmp_path / "out" / p.stem / "metrics.json").read_text())["combined"]
        for k in ("peak_body_acc", "rms_body_acc"):
            assert row[f"combined/{k}"] == pytest.approx(m[k], rel=1e-9, abs=0), k


APPENDIX_D = """
kind = "full_vehicle_appendix_d"
duration_s = 0.5
{extra}
"""
GRID_2X2 = """
[sweep]
seeds = [0]
[sweep.grid]
"controllers.off.rho" = [0.0, 1.0]
"controllers.off.mu" = [0.0, 1.0]
"""


def _appendix_d(tmp_path, extra):
    p = tmp_path / "d.toml"
    p.write_text(textwrap.dedent(APPENDIX_D.format(extra=extra)))
    return p


def test_appendix_d_grid_reads_its_controller_table(tmp_path):
    # i_max_a = 0 in the [[controllers]] table: every grid point is the MR damper at 0 A
    exp = tmp_path / "exp"
    exp.mkdir()
    table = '[[controllers]]\nname = "off"\ntype = "mixed"\ni_max_a = 0.0\n'
    (exp / "d.toml").write_text(textwrap.dedent(APPENDIX_D.format(extra=table + GRID_2X2)))
    out = tmp_path / "out"
    assert main(["reproduce", "--quiet", "--experiments", str(exp), "--out", str(out)]) == 0
    grid = json.loads((out / "d" / "grid.json").read_text())
    peak = np.asarray(grid["mean_peak_body_acc"])
    assert peak.shape == (2, 2) and peak[0, 0] > 0
    assert np.all(peak == peak[0, 0])
    assert "grid of rho and mu of `off` (type `mixed`)" in (out / "report.md").read_text()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (
            "n_rho = 11\n",
            r"key 'n_rho' = 11 is no longer read: the rho/mu grid and the seeds are a "
            r"\[sweep\] table .*; see CHANGELOG\.md$",
        ),
        ("seeds = 3\n", r"key 'seeds' = 3 is no longer read"),
        (
            '[[controllers]]\nname = "a"\ntype = "mixed"\n\n[[controllers]]\nname = "b"\n'
            'type = "mixed"\n',
            r"key 'controllers' takes one \[\[controllers\]\] table .*; got 2",
        ),
        (
            '[[controllers]]\nname = "a"\ntype = "mixed"\nrho = 1.5\n',
            r"key 'controllers\[0\]\.rho' = 1\.5 is out of range",
        ),
        (
            '[controller]\neq7 = "principle"\ni_max_a = 3.0\n',
            r"key 'controller' is no longer read: give the mixed rule as one "
            r"\[\[controllers\]\] table with type = 'mixed' .*; see CHANGELOG\.md$",
        ),
    ],
)
def test_appendix_d_controller_errors_name_the_key(tmp_path, extra, message):
    path = _appendix_d(tmp_path, extra)
    with pytest.raises(ConfigError, match=message) as info:
        run_config(path, tmp_path / "out")
    assert str(path) in str(info.value)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "out").exists()


def test_damper_sets_by_name_and_alpha_override():
    names = damper_set_names()
    assert {"table1_printed", "table1_corrected", "section22_linear"} <= set(names)
    d = damper_set("table1_corrected", alpha_n=200.0)
    assert float(d.alpha) == 200.0 and float(d.A) > 0
    assert float(damper_set("section22_linear").c0) == 1200.0


def test_yield_share_builds_the_section22_yield_damper(tmp_path):
    """``[plant] yield_share`` gives the MR vehicle section22_damper(share); the passive
    vehicle keeps the original 1800 N s/m damper."""
    from experiments.plants import build_full_vehicle
    from workbench.full_vehicle import section22_damper

    load_kinds()
    cfg, src = parse_config(write(tmp_path, extra="[plant]\nyield_share = 0.5\n"))
    veh, passive = build_full_vehicle(cfg, src)
    ref = section22_damper(0.5)
    for name in ("c0", "c1", "alpha", "alpha1", "gamma", "zeta", "A"):
        assert float(getattr(veh.damper, name)) == float(getattr(ref, name)), name
    assert float(ref.alpha1) > 0.0
    assert (float(passive.damper.c0), float(passive.damper.alpha1)) == (1800.0, 0.0)


def test_experiment_configs_parse():
    from pathlib import Path

    load_kinds()
    root = Path(__file__).resolve().parents[1] / "experiments"
    for path in sorted(root.glob("road_*.toml")):
        cfg, _ = parse_config(path)
        assert cfg["kind"].startswith("full_vehicle_")
    from experiments.sweep import load_sweep

    assert load_sweep(root / "appendix_d.toml").kind == "full_vehicle_appendix_d"


def test_paper_reduction_ratios_recomputed_from_its_own_values():
    """Eq. (13) on the printed values of Tables 6-10; the rows where the printed ratio
    differs by more than 0.02 points are listed in docs/seed-notes.md."""
    off = set()
    for table, spec in PAPER_TABLES.items():
        for label, _m, p0, ps, pc, gs, gc in spec["rows"]:
            if abs(100 * (p0 - ps) / p0 - gs) > 0.02:
                off.add((table, label, "sky"))
            if abs(100 * (p0 - pc) / p0 - gc) > 0.02:
                off.add((table, label, "comb"))
    assert off == {
        ("6", "RMS vertical acceleration (m/s^2)", "sky"),
        ("6", "Peak vertical acceleration (m/s^2)", "sky"),
        ("6", "Peak vertical acceleration (m/s^2)", "comb"),
        ("7", "RMS roll angle (deg)", "sky"),
        ("7", "RMS roll angle (deg)", "comb"),
        ("8", "Peak roll angle (deg)", "sky"),
    }


def test_constant_current_equal_to_passive_rate_reproduces_passive(tmp_path):
    # section 2.2 damper c = 1200 + 500 I: 1.2 A is the 1800 N s/m passive damper, so
    # the extra-controller run must equal the passive run (same road and noise)
    load_kinds()
    cfg, src = parse_config(write(tmp_path, duration=2.0))
    cfg["repetitions"] = 1

    def extra(veh):
        return {"1.2 A": MixedController.for_vehicle(veh, rho=1.0, mu=1.0, i_min=1.2, i_max=1.2)}

    res = simulate_road_test(cfg, src, extra)
    assert res["names"] == ["passive", "skyhook", "combined", "1.2 A"]
    acc = res["signals"]["body_acc"]
    assert np.max(np.abs(acc[0])) > 0.5  # the first pit is reached
    assert np.max(np.abs(acc[3] - acc[0])) <= 1e-9 * np.max(np.abs(acc[0]))
    # halving every damper force changes the passive run
    half = simulate_road_test(cfg, src, damper_scale=0.5)["signals"]["body_acc"][0]
    assert np.max(np.abs(half - acc[0])) > 0.01 * np.max(np.abs(acc[0]))
    with pytest.raises(ParameterError, match="damper_scale"):
        simulate_road_test(cfg, src, damper_scale=0.0)
