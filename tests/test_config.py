"""Config validation and the CLI's results contract (issue: bad input, atomic results)."""

from __future__ import annotations

import json
import textwrap
from pathlib import Path

import pytest

from experiments.cli import main, parse_config, run_config
from experiments.config import ConfigError, RunError
from experiments.registry import load_kinds

load_kinds()

BASE = """
kind = "quarter_car"
reference = "table3"
[road]
class = "B"
speed_kmh = 20.0
duration_s = 1.0
seeds = [0, 1]
[plant]
type = "quarter_car"
preset = "calibrated"
damper = "calibrated"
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
            edit('preset = "calibrated"', 'preset = "calibrated"\nm_s_kg = -510.6'),
            ["'plant.m_s_kg'", "-510.6", "(0.0, inf)"],
        ),
        (
            edit('damper = "calibrated"', 'damper = "unobtainium"'),
            ["'plant.damper'", "'unobtainium'", "'section22_linear'"],
        ),
        (
            edit('type = "quarter_car"', 'type = "full_vehicle"'),
            ["'plant.type'", "'full_vehicle'", "allowed: 'quarter_car'"],
        ),
        (
            BASE + "[simulation]\ncontrol_rate_hz = 400.0\nintegration_rate_hz = 1000.0\n",
            ["'simulation.integration_rate_hz'", "1000", "integer multiple", "400"],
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
            'damper = "calibrated"\n[[controllers]]',
            'damper = "calibrated"\ntau_coil_s = -0.01\n[[controllers]]',
        ),
    )
    with pytest.raises(ConfigError, match=r"plant.tau_coil_s"):
        parse_config(path)
    path = write(
        tmp_path,
        edit(
            'damper = "calibrated"\n[[controllers]]',
            'damper = "calibrated"\nn = 50.0\n[[controllers]]',
        ),
    )
    cfg, source = parse_config(path)
    from experiments.plants import build_quarter_car

    with pytest.raises(ConfigError, match=r"key 'plant'.*MRDamperParams.n = 50"):
        build_quarter_car(cfg, source)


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


# A road a thousand times rougher than class H (G_d = 100 m^3 against 4.2e-2 m^3 at the
# top of ISO 8608's class H): its stationary height has a standard deviation of about
# 12 m, so the body leaves its 2 m state limit (QuarterCar.state_limits) within the run.
ROUGH = edit('class = "B"', 'class = "B"\ngd_m3 = 100.0').replace(
    "duration_s = 1.0", "duration_s = 5.0"
)


def test_failed_run_leaves_no_results_folder(tmp_path):
    out = tmp_path / "results"
    with pytest.raises(
        RunError,
        match=r"experiment 'case'.*controller 'passive', road seed 0.*"
        r"diverged at t = .* s .*z_[su] = .* from static equilibrium on the road; "
        r"limit 2\).*state = ",
    ):
        run_config(write(tmp_path, ROUGH), out)
    assert not out.exists()


def test_step_too_coarse_for_the_wheel_mode_is_a_config_error(tmp_path):
    # 10 Hz control with one RK4 step per period: h = 0.1 s is outside RK4's stability
    # region for the 7 Hz wheel mode (omega h = 4.4 > 2.8). With the margin of 8
    # (RK4_STEP_MARGIN) the rate must reach 8 |lambda| / 2.94 = 121 Hz (2.94: RK4's bound
    # on this damped mode's ray): 130 Hz is the smallest whole multiple of the 10 Hz
    # control rate.
    text = BASE + "\n[simulation]\ncontrol_rate_hz = 10.0\nintegration_rate_hz = 10.0\n"
    out = tmp_path / "results"
    with pytest.raises(ConfigError) as info:
        run_config(write(tmp_path, text), out)
    msg = str(info.value)
    assert "case.toml: key 'simulation.integration_rate_hz' = 10 Hz is too low" in msg
    assert "7.078 Hz" in msg and "allowed: 'simulation.integration_rate_hz' >= 130" in msg
    assert not out.exists()
    run_config(
        write(tmp_path, text.replace("integration_rate_hz = 10.0", "integration_rate_hz = 130.0")),
        out,
    )
    assert (out / "case" / "metrics.json").is_file()


def test_failed_run_keeps_older_results_untouched(tmp_path):
    out = tmp_path / "results"
    run_config(write(tmp_path, BASE), out)
    before = (out / "case" / "metrics.json").read_text()
    with pytest.raises(RunError):
        run_config(write(tmp_path, ROUGH), out)
    assert (out / "case" / "metrics.json").read_text() == before
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_cli_reports_config_error_with_exit_code_2(tmp_path, capsys):
    path = write(tmp_path, edit('class = "B"', 'class = "Z"'))
    assert main(["run", str(path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert "road.class" in err and "'Z'" in err
    assert not (tmp_path / "r").exists()


LEGACY = BASE.replace(
    '[plant]\ntype = "quarter_car"\npreset = "calibrated"\ndamper = "calibrated"\n',
    '[vehicle]\npreset = "calibrated"\nm_s_kg = 500.0\n[damper]\npreset = "table1_corrected"\n'
    "alpha_n = 80.0\n[simulation]\ncontrol_rate_hz = 200.0\nsubsteps = 4\n",
)


def test_legacy_tables_are_translated_with_one_line_each(tmp_path):
    """``[vehicle]``, ``[damper]`` and ``simulation.substeps`` still work (CHANGELOG):
    the same validated config as the ``[plant]`` tables, one FutureWarning line each."""
    new = BASE.replace(
        'damper = "calibrated"\n',
        'damper = "table1_corrected"\nm_s_kg = 500.0\nalpha_n = 80.0\n'
        "[simulation]\ncontrol_rate_hz = 200.0\nintegration_rate_hz = 800.0\n",
    )
    with pytest.warns(FutureWarning) as record:
        old_cfg, _ = parse_config(write(tmp_path, LEGACY, "case.toml"))
    lines = [str(w.message) for w in record]
    assert len(lines) == 2 and all("\n" not in m for m in lines)
    assert "[vehicle] and [damper] are deprecated" in lines[0] and "[plant]" in lines[0]
    assert "integration_rate_hz = 800" in lines[1]
    new_cfg, _ = parse_config(write(tmp_path, new, "case.toml"))
    assert old_cfg == new_cfg
    from experiments.plants import build_quarter_car

    p = build_quarter_car(new_cfg, "x")
    assert (float(p.m_s), float(p.damper.alpha)) == (500.0, 80.0)


def test_legacy_and_new_tables_together_are_refused(tmp_path):
    text = LEGACY.replace("[vehicle]", '[plant]\ntype = "quarter_car"\n[vehicle]')
    with pytest.raises(ConfigError, match=r"\[vehicle\], \[damper\] and \[plant\] are both"):
        parse_config(write(tmp_path, text))
    text = BASE + "[simulation]\nsubsteps = 4\nintegration_rate_hz = 1600.0\n"
    with pytest.raises(ConfigError, match=r"'simulation.substeps' and .* both given"):
        parse_config(write(tmp_path, text))
