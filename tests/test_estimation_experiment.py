"""The quarter-car estimation experiment: output contract and config errors."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from experiments.cli import parse_config, run_config
from experiments.registry import load_kinds
from tests.conftest import assert_config_rejected, edited_config

load_kinds()

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "experiments" / "estimation_quarter_car.toml"


def _short(tmp_path: Path, *edits: tuple[str, str]) -> Path:
    return edited_config(
        CONFIG,
        tmp_path,
        (
            ("duration_s = 20.0", "duration_s = 2.0"),
            ("seeds = [0, 1, 2, 3]", "seeds = [0]"),
            ("settle_s = 2.0", "settle_s = 0.5"),
            ("corner_sweep_hz = [0.05, 0.1, 0.2, 0.5, 1.0]", "corner_sweep_hz = [0.2]"),
            *edits,
        ),
    )


def test_shipped_config_is_valid():
    cfg, _ = parse_config(CONFIG)
    assert cfg["kind"] == "estimation_quarter_car"
    assert cfg["road"]["gd_m3"] == 4.372e-5  # workbench.quarter_car.CALIBRATED_GD


def test_run_writes_the_output_contract(tmp_path):
    out = tmp_path / "results"
    second = '\n[[controllers]]\nname = "gh"\ntype = "groundhook"\n'
    run_config(_short(tmp_path, ('type = "skyhook"', 'type = "skyhook"' + second)), out)
    folder = out / "estimation_quarter_car"
    metrics = json.loads((folder / "metrics.json").read_text())
    for name in ("kalman", "baseline", "rts_smoother"):
        for q in ("relative_velocity", "body_velocity", "wheel_velocity", "suspension_travel"):
            v = metrics[name][f"rms_err_{q}"]
            assert math.isfinite(v) and v > 0, (name, q, v)
    for src in ("true", "baseline", "kalman"):
        for name in ("skyhook", "gh"):
            m = metrics[f"{name}_{src}"]
            assert math.isfinite(m["rms_body_acc"]) and m["rms_body_acc"] > 0
    assert metrics["gh_true"]["fraction_of_true_reduction"] == 1.0
    assert metrics["gh_true"]["rms_body_acc"] != metrics["skyhook_true"]["rms_body_acc"]
    assert metrics["skyhook_true"]["fraction_of_true_reduction"] == 1.0
    assert metrics["skyhook_true"]["rms_body_acc"] < metrics["passive"]["rms_body_acc"]
    assert (folder / "estimation_time.png").stat().st_size > 0
    assert (folder / "baseline_corner_sweep.json").exists()
    report = (out / "report.md").read_text()
    assert "Kalman vs baseline" in report and "fraction of true-state reduction" in report


@pytest.mark.parametrize(
    ("edit", "fragments"),
    [
        (
            ("rate_hz = 400.0\nlowpass_hz", "rate_hz = 500.0\nlowpass_hz"),
            ["'sensors.rate_hz' = 500.0 Hz does not match", "'simulation.control_rate_hz'"],
        ),
        (('mode = "steady"', 'mode = "fast"'), ["'kalman.mode'", "'fast'", "'steady', 'full'"]),
        (('type = "skyhook"', 'type = "passive"'), ["'controllers[0].type'", "'passive'"]),
        (
            ('name = "skyhook"', 'name = "passive"'),
            ["'controllers[0].name' = 'passive'", "0 A reference"],
        ),
        (
            (
                '[[controllers]]\nname = "skyhook"\ntype = "skyhook"',
                '[controller]\ntype = "skyhook"',
            ),
            ["key 'controller' is no longer read", "[[controllers]]"],
        ),
        (("settle_s = 0.5", "settle_s = 5.0"), ["'evaluation.settle_s' = 5.0 s", "[0, 2.0)"]),
        (
            ("lowpass_hz = 100.0", "lowpass_hz = 250.0"),
            ["'sensors'", "lowpass_hz = 250.0 Hz must be below the Nyquist"],
        ),
        (
            ("noise_density_ug_per_sqrt_hz = 100.0", "noise_density_ug_per_sqrt_hz = -1.0"),
            ["'sensors.noise_density_ug_per_sqrt_hz' = -1.0", "[0.0, inf)"],
        ),
    ],
)
def test_bad_config_names_the_key(tmp_path, edit, fragments):
    assert_config_rejected(_short(tmp_path, edit), tmp_path / "out", fragments)
