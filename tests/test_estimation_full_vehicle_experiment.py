"""The full-vehicle estimation experiment: output contract and config errors."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import pytest

from experiments.cli import parse_config, run_config
from experiments.registry import load_kinds
from tests.conftest import assert_config_rejected, edited_config

load_kinds()

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "experiments" / "estimation_full_vehicle.toml"


def _short(tmp_path: Path, *edits: tuple[str, str]) -> Path:
    return edited_config(
        CONFIG,
        tmp_path,
        (
            ("duration_s = 20.0", "duration_s = 3.0"),
            ("seeds = 3", "seeds = 1"),
            ("settle_s = 2.0", "settle_s = 0.5"),
            ("smoother = true", "smoother = false"),
            *edits,
        ),
    )


def test_shipped_config_is_valid():
    cfg, _ = parse_config(CONFIG)
    assert cfg["kind"] == "full_vehicle_estimation"
    assert [c["track"] for c in cfg["cases"]] == ["iso8608", "random_mix", "impact_bump"]


def test_run_writes_the_output_contract(tmp_path):
    out = tmp_path / "results"
    path = _short(tmp_path, ("smoother = false", "smoother = true"))
    # ISO B only: drop the random_mix and impact_bump cases
    text = re.sub(
        r'\[\[cases\]\]\ntrack = "(random_mix|impact_bump)"[^\n]*\n', "", path.read_text()
    )
    assert text.count("[[cases]]") == 1
    path.write_text(text)
    run_config(path, out)
    folder = out / "estimation_full_vehicle"
    metrics = json.loads((folder / "metrics.json").read_text())
    case = "iso8608_B_20kmh"
    for name in ("baseline", "kalman", "kalman_rts"):
        for q in ("v_rel", "v_s", "pitch_rad", "roll_rad"):
            v = metrics[name][f"{case}/rms_error_{q}"]
            assert math.isfinite(v) and v > 0, (name, q, v)
    # the Kalman filter beats the paper's estimator on the damper velocity even in 3 s
    assert (
        metrics["kalman"][f"{case}/rms_error_v_rel"]
        < metrics["baseline"][f"{case}/rms_error_v_rel"]
    )
    for variant in ("passive", "combined_truth", "combined_baseline", "combined_kalman"):
        v = metrics[variant][f"{case}/rms_body_acc"]
        assert math.isfinite(v) and v > 0, (variant, v)
    for png in ("estimation_time_history.png", "estimation_errors.png", "closed_loop.png"):
        assert (folder / png).stat().st_size > 0
    report = (out / "report.md").read_text()
    assert "Estimation error (RMS" in report and "kept Kalman" in report


@pytest.mark.parametrize(
    ("edit", "fragments"),
    [
        (('input = "raw"', 'input = "filtered"'), ["'kalman.input'", "'filtered'", "'raw'"]),
        (('track = "impact_bump"', 'track = "moon"'), ["'cases[2].track'", "'moon'"]),
        (("speed_kmh = 20.0", "speed_kmh = -5.0"), ["'cases[0].speed_kmh' = -5.0"]),
        (("force_noise_n = 20.0", "force_noise_n = -1.0"), ["'kalman.force_noise_n' = -1.0"]),
        (
            ("rate_hz = 400.0\nlowpass_hz", "rate_hz = 600.0\nlowpass_hz"),
            ["not an integer multiple"],
        ),
    ],
)
def test_bad_config_names_the_key(tmp_path, edit, fragments):
    assert_config_rejected(_short(tmp_path, edit), tmp_path / "out", fragments)
