"""Config validation and the CLI's results contract (issue: bad input, atomic results)."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from experiments.cli import main, parse_config, run_config
from experiments.config import ConfigError
from experiments.registry import load_kinds
from workbench.simulate import SimulationDiverged

load_kinds()

BASE = """
kind = "quarter_car"
reference = "table3"
[road]
class = "B"
speed_kmh = 20.0
duration_s = 1.0
seeds = [0, 1]
[vehicle]
preset = "calibrated"
[damper]
preset = "calibrated"
[[controllers]]
name = "passive"
type = "passive"
current_a = 0.0
[[controllers]]
name = "sky-hook"
type = "skyhook"
"""


def write(tmp_path: Path, text: str, name: str = "case.toml") -> Path:
    p = tmp_path / name
    p.write_text(textwrap.dedent(text))
    return p


def edit(old: str, new: str) -> str:
    assert old in BASE, old
    return BASE.replace(old, new)


@pytest.mark.parametrize(
    ("text", "fragments"),
    [
        ("colour = 'red'\n" + BASE, ["unknown key 'colour'", "allowed keys"]),
        (edit("speed_kmh = 20.0", "speed_kmh = 20.0\nspeed_mph = 12.0"), ["'road.speed_mph'"]),
        (edit("speed_kmh = 20.0", 'speed_kmh = "fast"'), ["'road.speed_kmh'", "'fast'", "number"]),
        (edit("seeds = [0, 1]", "seeds = 3"), ["'road.seeds'", "list"]),
        (
            edit(
                'preset = "calibrated"\n[damper]',
                'preset = "calibrated"\nm_s_kg = -510.6\n[damper]',
            ),
            ["'vehicle.m_s_kg'", "-510.6", "(0.0, inf)"],
        ),
        (
            edit("current_a = 0.0", "current_a = 3.5"),
            ["'controllers[0].current_a'", "3.5", "[0.0, 3.0]"],
        ),
        (edit("current_a = 0.0", "current_a = -0.1"), ["'controllers[0].current_a'", "-0.1"]),
        (edit('class = "B"', 'class = "Z"'), ["'road.class'", "'Z'", "'A', 'B'", "'H'"]),
        (edit("speed_kmh = 20.0", "speed_kmh = 0.0"), ["'road.speed_kmh'", "0.0", "(0.0, inf)"]),
        (edit("speed_kmh = 20.0", "speed_kmh = -5"), ["'road.speed_kmh'", "-5"]),
        (edit("duration_s = 1.0", "duration_s = 0.0"), ["'road.duration_s'", "0.0"]),
        (edit("duration_s = 1.0", "duration_s = -2.0"), ["'road.duration_s'", "-2.0"]),
        (
            edit('type = "skyhook"', 'type = "magic"'),
            ["'controllers[1].type'", "'magic'", "'skyhook'"],
        ),
        (
            BASE.replace('kind = "quarter_car"', 'kind = "bogus"'),
            ["'kind'", "'bogus'", "quarter_car"],
        ),
    ],
)
def test_bad_config_names_file_key_value_and_range(tmp_path, text, fragments):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        parse_config(path)
    msg = str(info.value)
    assert str(path) in msg
    for frag in fragments:
        assert frag in msg, (frag, msg)


def test_damper_override_checked_by_model(tmp_path):
    """Values the schema lets through are still checked by the model's invariants."""
    path = write(
        tmp_path,
        edit(
            'preset = "calibrated"\n[[controllers]]',
            'preset = "calibrated"\ntau_coil_s = -0.01\n[[controllers]]',
        ),
    )
    with pytest.raises(ConfigError, match=r"damper.tau_coil_s"):
        parse_config(path)
    path = write(
        tmp_path,
        edit(
            'preset = "calibrated"\n[[controllers]]',
            'preset = "calibrated"\nn = 50.0\n[[controllers]]',
        ),
    )
    cfg, source = parse_config(path)
    from experiments.quarter_car import build_quarter_car_params

    with pytest.raises(ConfigError, match=r"key 'damper'.*MRDamperParams.n = 50"):
        build_quarter_car_params(cfg, source)


def test_toml_syntax_error_names_file(tmp_path):
    path = write(tmp_path, "kind = \n")
    with pytest.raises(ConfigError, match="not valid TOML"):
        parse_config(path)


def test_run_writes_output_contract(tmp_path):
    out = tmp_path / "results"
    res = run_config(write(tmp_path, BASE), out)
    metrics = json.loads((out / "case" / "metrics.json").read_text())
    assert set(metrics) == {"passive", "sky-hook"}
    for m in metrics.values():
        for k in (
            "rms_body_acc",
            "peak_body_acc",
            "rms_suspension_travel",
            "rms_tyre_load",
            "peak_tyre_load",
        ):
            assert m[k] > 0.0
        assert m["peak_body_acc"] >= m["rms_body_acc"]
    assert (out / "case" / "quarter_car_time.png").stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "passive (paper)" in report and "0.4433" in report
    assert res.name == "case"
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_failed_run_leaves_no_results_folder(tmp_path):
    # 10 Hz control with one RK4 step per period: h = 0.1 s is outside RK4's stability
    # region for the 7 Hz wheel mode (omega h = 4.4 > 2.8), so the loop blows up.
    text = BASE + "\n[simulation]\ncontrol_rate_hz = 10.0\nsubsteps = 1\n"
    text = text.replace("duration_s = 1.0", "duration_s = 20.0")
    out = tmp_path / "results"
    with pytest.raises(SimulationDiverged, match=r"diverged at t = .* s .*state = "):
        run_config(write(tmp_path, text), out)
    assert not out.exists()


def test_failed_run_keeps_older_results_untouched(tmp_path):
    out = tmp_path / "results"
    run_config(write(tmp_path, BASE), out)
    before = (out / "case" / "metrics.json").read_text()
    bad = BASE + "\n[simulation]\ncontrol_rate_hz = 10.0\nsubsteps = 1\n"
    with pytest.raises(SimulationDiverged):
        run_config(write(tmp_path, bad.replace("duration_s = 1.0", "duration_s = 20.0")), out)
    assert (out / "case" / "metrics.json").read_text() == before
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_cli_reports_config_error_with_exit_code_2(tmp_path, capsys):
    path = write(tmp_path, edit('class = "B"', 'class = "Z"'))
    assert main(["run", str(path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "road.class" in err and "'Z'" in err
    assert not (tmp_path / "r").exists()
