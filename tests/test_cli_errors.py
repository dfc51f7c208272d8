"""Every error a user can cause on the command line: one message, the right exit code.

Each test runs one ``workbench`` command on one kind of bad input and asserts the exit
code (2: bad input; 1: a run that failed at run time), the message's contents (the
file, key or column and row, the value, what is allowed) and that no traceback and no
results folder are left.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np
import pytest

import experiments.identify
from experiments.cli import main
from experiments.config import ConfigError
from tests.conftest import ROOT, edited_config, run_python

QUARTER_CAR = """
kind = "quarter_car"
name = "case"
[road]
class = "B"
speed_kmh = 20.0
duration_s = 1.0
seeds = [0, 1]
[plant]
type = "quarter_car"
[[controllers]]
name = "passive"
type = "passive"
current_a = 0.0
"""

# A road a thousand times rougher than ISO 8608's class H: the body leaves its 2 m state
# limit (QuarterCar.state_limits) within 5 s.
ROUGH = QUARTER_CAR.replace('class = "B"', 'class = "B"\ngd_m3 = 100.0').replace(
    "duration_s = 1.0", "duration_s = 5.0"
)


def _write(folder: Path, text: str, name: str = "case.toml") -> Path:
    path = folder / name
    path.write_text(text)
    return path


def _edit(text: str, old: str, new: str) -> str:
    assert old in text, old
    return text.replace(old, new)


def _fails(argv: list[str], capsys, code: int, fragments: list[str]) -> str:
    assert main(argv) == code
    err = capsys.readouterr().err
    assert "Traceback" not in err
    for f in fragments:
        assert f in err, (f, err)
    return err


# -- workbench run ----------------------------------------------------------------------


def test_run_a_folder_as_config(tmp_path, capsys):
    (tmp_path / "cfg").mkdir()
    out = tmp_path / "r"
    _fails(["run", str(tmp_path / "cfg"), "--out", str(out)], capsys, 2, ["cfg: is a folder"])
    assert not out.exists()


def test_run_a_non_utf8_config(tmp_path, capsys):
    path = tmp_path / "bad.toml"
    path.write_bytes(b'kind = "quarter_car"\n\xff\xfe\n')
    out = tmp_path / "r"
    _fails(["run", str(path), "--out", str(out)], capsys, 2, ["bad.toml: not UTF-8", "0xff", "21"])
    assert not out.exists()


def test_run_a_missing_config(tmp_path, capsys):
    _fails(["run", str(tmp_path / "nope.toml")], capsys, 2, ["nope.toml: config file not found"])


def test_run_duration_beyond_the_bound(tmp_path, capsys):
    path = _write(tmp_path, _edit(QUARTER_CAR, "duration_s = 1.0", "duration_s = 1e9"))
    out = tmp_path / "r"
    _fails(
        ["run", str(path), "--out", str(out)],
        capsys,
        2,
        ["case.toml", "'road.duration_s'", "1000000000", "3600.0"],
    )
    assert not out.exists()


def test_run_past_the_memory_limit(tmp_path, capsys, monkeypatch):
    # 2 runs x 400 samples of the quarter car need ~0.4 MB; the limit is 0.1 MB.
    monkeypatch.setenv("WORKBENCH_MEMORY_LIMIT_GB", "0.0001")
    out = tmp_path / "r"
    _fails(
        ["run", str(_write(tmp_path, QUARTER_CAR)), "--out", str(out)],
        capsys,
        2,
        ["case.toml", "2 run(s) of 400 samples need about", "the limit is 0.0001 GB"],
    )
    assert not out.exists()


def test_run_memory_limit_variable_must_be_a_number(tmp_path, capsys, monkeypatch):
    monkeypatch.setenv("WORKBENCH_MEMORY_LIMIT_GB", "lots")
    _fails(
        ["run", str(_write(tmp_path, QUARTER_CAR)), "--out", str(tmp_path / "r")],
        capsys,
        2,
        ["WORKBENCH_MEMORY_LIMIT_GB = 'lots' must be a number of GB > 0"],
    )


def test_run_shorter_than_one_control_period(tmp_path, capsys):
    path = _write(tmp_path, _edit(QUARTER_CAR, "duration_s = 1.0", "duration_s = 0.001"))
    out = tmp_path / "r"
    _fails(
        ["run", str(path), "--out", str(out)],
        capsys,
        2,
        ["case.toml", "duration_s = 0.001 s is shorter than one control period", "0.0025 s"],
    )
    assert not out.exists()


def test_run_sensor_rate_not_a_multiple_of_the_control_rate(tmp_path, capsys):
    path = edited_config(
        ROOT / "experiments" / "road_washboard.toml",
        tmp_path,
        [("rate_hz = 400.0\nlowpass_hz", "rate_hz = 333.0\nlowpass_hz")],
    )
    out = tmp_path / "r"
    _fails(
        ["run", str(path), "--out", str(out)],
        capsys,
        2,
        ["road_washboard.toml", "'sensors.rate_hz'", "333", "k x 400 Hz"],
    )
    assert not out.exists()


def test_run_integration_step_too_coarse_for_a_stiff_tyre(tmp_path, capsys):
    # A tyre 400 times stiffer at one RK4 step per control period: before the check,
    # this road test ran to a peak pitch of hundreds of degrees and exited 0.
    path = edited_config(
        ROOT / "experiments" / "road_washboard.toml",
        tmp_path,
        [
            ("tyre_liftoff = true", "tyre_liftoff = true\nk_t_front_n_per_m = 1e8"),
            ("integration_rate_hz = 2000.0", "integration_rate_hz = 400.0"),
        ],
    )
    out = tmp_path / "r"
    err = _fails(
        ["run", str(path), "--out", str(out)],
        capsys,
        2,
        [
            "road_washboard.toml: key 'simulation.integration_rate_hz' = 400 Hz is too low",
            "fastest mode",
            "allowed: 'simulation.integration_rate_hz' >= ",
        ],
    )
    assert not out.exists()
    smallest = float(err.split(">= ")[-1].split()[0])
    assert smallest % 400.0 == 0 and smallest > 400.0


def test_run_diverged_simulation_exits_1_naming_the_run(tmp_path, capsys):
    out = tmp_path / "r"
    _fails(
        ["run", str(_write(tmp_path, ROUGH)), "--out", str(out)],
        capsys,
        1,
        [
            "workbench: run failed: ",
            "case.toml: experiment 'case': controller 'passive', road seed 0: ",
            "simulation diverged at t = ",
            "from static equilibrium on the road; limit 2)",
        ],
    )
    assert not out.exists()


def test_debug_shows_the_traceback(tmp_path):
    with pytest.raises(ConfigError, match="is a folder"):
        main(["--debug", "run", str(tmp_path)])


def test_run_without_a_config_is_a_usage_error(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["run"])
    assert exc.value.code == 2
    assert "the following arguments are required: config" in capsys.readouterr().err


# -- workbench reproduce ----------------------------------------------------------------


def test_reproduce_missing_folder(tmp_path, capsys):
    missing = tmp_path / "none"
    _fails(
        ["reproduce", "--experiments", str(missing), "--out", str(tmp_path / "r")],
        capsys,
        2,
        [f"{missing}: no such folder of configs (option --experiments)"],
    )


def test_reproduce_with_a_non_utf8_config(tmp_path, capsys):
    (tmp_path / "a.toml").write_bytes(b"kind = 1\n\xc3\x28\n")
    _fails(
        ["reproduce", "--experiments", str(tmp_path), "--out", str(tmp_path / "r")],
        capsys,
        2,
        ["a.toml: not UTF-8"],
    )
    assert not (tmp_path / "r").exists()


def test_reproduce_a_diverging_config_exits_1_and_keeps_the_finished(tmp_path, capsys):
    configs = tmp_path / "configs"
    configs.mkdir()
    _write(configs, QUARTER_CAR.replace('name = "case"', 'name = "good"\norder = 1'), "a.toml")
    _write(configs, ROUGH.replace('name = "case"', 'name = "rough"\norder = 2'), "b.toml")
    out = tmp_path / "r"
    _fails(
        ["reproduce", "--experiments", str(configs), "--out", str(out)],
        capsys,
        1,
        ["rough: failed", "b.toml: experiment 'rough': controller 'passive'", "kept: good"],
    )
    assert (out / "good" / "metrics.json").is_file()
    assert not (out / "rough").exists()


# -- workbench identify -----------------------------------------------------------------

MEASURED = """
kind = "identify_damper_measured"
name = "measured"
estimation = "{est}"
validation = "{val}"
format = "si"
command = "voltage"
substeps = 1
[fit]
max_iter = 2
"""

GOOD_CSV = "t,x,v,voltage,force\n" + "".join(
    f"{k / 100:g},{0.01 * np.sin(k / 10):.6f},{0.1 * np.cos(k / 10):.6f},1.0,"
    f"{100 * np.cos(k / 10):.4f}\n"
    for k in range(200)
)


def _identify(
    tmp_path, capsys, val_text: str | bytes, fragments, monkeypatch, suffix: str = ".csv"
) -> None:
    """The validation file is bad: the error comes before any fit (the fit is replaced by
    one that fails the test)."""

    def no_fit(*args, **kwargs):
        raise AssertionError("a fit ran before the data files were checked")

    monkeypatch.setattr(experiments.identify, "_run_fit", no_fit)
    est = tmp_path / "est.csv"
    est.write_text(GOOD_CSV)
    val = tmp_path / f"val{suffix}"
    (val.write_bytes if isinstance(val_text, bytes) else val.write_text)(val_text)
    cfg = _write(tmp_path, MEASURED.format(est=est, val=val), "measured.toml")
    out = tmp_path / "r"
    _fails(
        ["identify", str(cfg), "--out", str(out)],
        capsys,
        2,
        ["measured.toml: key 'validation': ", str(val), *fragments],
    )
    assert not out.exists()


def test_identify_truncated_npz(tmp_path, capsys, monkeypatch):
    good = tmp_path / "good.npz"
    np.savez(good, t=np.arange(100) / 100, x=np.zeros(100), v=np.zeros(100))
    data = good.read_bytes()
    assert zipfile.is_zipfile(good)
    _identify(
        tmp_path, capsys, data[: len(data) // 2], ["not a readable .npz"], monkeypatch, ".npz"
    )


def test_identify_csv_not_utf8(tmp_path, capsys, monkeypatch):
    text = GOOD_CSV.encode().replace(b"1.0,", b"1.0\xb5,", 1)
    _identify(tmp_path, capsys, text, ["not UTF-8", "0xb5"], monkeypatch)


def test_identify_csv_wrong_column_names(tmp_path, capsys, monkeypatch):
    text = GOOD_CSV.replace("t,x,v,voltage,force", "time,disp,vel,volt,f", 1)
    _identify(
        tmp_path,
        capsys,
        text,
        ["the file has: disp, f, time, vel, volt", "allowed names: t, x, v, current"],
        monkeypatch,
    )


def test_identify_csv_short_row(tmp_path, capsys, monkeypatch):
    lines = GOOD_CSV.splitlines(keepends=True)
    lines[3] = "0.02,0.1\n"
    _identify(
        tmp_path,
        capsys,
        "".join(lines),
        ["row 4 has 2 fields; the header has 5 (t, x, v, voltage, force)"],
        monkeypatch,
    )


def test_identify_csv_non_numeric_entry(tmp_path, capsys, monkeypatch):
    lines = GOOD_CSV.splitlines(keepends=True)
    lines[5] = lines[5].rsplit(",", 1)[0] + ",n/a\n"
    _identify(
        tmp_path,
        capsys,
        "".join(lines),
        ["row 6, column 'force': 'n/a' is not a number"],
        monkeypatch,
    )


def test_identify_missing_model_column(tmp_path, capsys, monkeypatch):
    text = "t,x,v,force\n0,0,0,0\n0.01,0,0,0\n0.02,0,0,0\n"
    _identify(tmp_path, capsys, text, ["SpencerBoucWen needs column(s) 'voltage' [V]"], monkeypatch)


@pytest.mark.parametrize("bad", ["folder", "non-utf8", "missing"])
def test_identify_unreadable_config(tmp_path, capsys, bad):
    path = tmp_path / "cfg.toml"
    if bad == "folder":
        path.mkdir()
    elif bad == "non-utf8":
        path.write_bytes(b"kind = '\xe9'\n")
    expected = {
        "folder": "cfg.toml: is a folder",
        "non-utf8": "cfg.toml: not UTF-8",
        "missing": "cfg.toml: config file not found",
    }[bad]
    _fails(["identify", str(path), "--out", str(tmp_path / "r")], capsys, 2, [expected])
    assert not (tmp_path / "r").exists()


def test_identify_refuses_other_kinds(tmp_path, capsys):
    _fails(
        ["identify", str(_write(tmp_path, QUARTER_CAR)), "--out", str(tmp_path / "r")],
        capsys,
        2,
        ["case.toml: key 'kind' = 'quarter_car' is not an identification kind; allowed: "],
    )


# -- workbench compare and kinds ---------------------------------------------------------


def test_compare_missing_folder(tmp_path, capsys):
    (tmp_path / "a" / "x").mkdir(parents=True)
    (tmp_path / "a" / "x" / "metrics.json").write_text('{"c": {"m": 1.0}}')
    _fails(
        ["compare", str(tmp_path / "a"), str(tmp_path / "b")],
        capsys,
        2,
        [str(tmp_path / "b")],
    )


def test_kinds_unknown_lists_the_known(capsys):
    _fails(
        ["kinds", "nosuchkind"],
        capsys,
        2,
        ["kind 'nosuchkind' is not known; known kinds: ", "quarter_car", "full_vehicle_road_test"],
    )


# -- help ------------------------------------------------------------------------------


def test_help_loads_no_jax_and_explains_the_defaults():
    out = run_python(
        "import sys, contextlib, io",
        "from experiments.cli import main",
        "for argv in (['--help'], ['run', '--help'], ['reproduce', '--help']):",
        "    buf = io.StringIO()",
        "    with contextlib.redirect_stdout(buf), contextlib.suppress(SystemExit):",
        "        main(argv)",
        "    print(buf.getvalue())",
        "print('jax loaded:', 'jax' in sys.modules)",
    )
    assert "jax loaded: False" in out
    for fragment in (
        "--debug",
        "Exit codes: 0 done, 1 a run failed at run time, 2 bad input",
        "experiment config file (TOML)",
        "default: results/ in the current folder",
        "default: experiments/ in the current folder",
    ):
        assert fragment in " ".join(out.split()), fragment
