"""The full-vehicle estimation experiment: output contract and config errors."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments.cli import parse_config, run_config
from experiments.config import ConfigError
from experiments.estimation_full_vehicle import loop_runs
from experiments.plants import build_full_vehicle
from experiments.registry import load_kinds
from tests.conftest import assert_config_rejected, edited_config

load_kinds()

ROOT = Path(__file__).resolve().parents[1]
CONFIG = ROOT / "experiments" / "estimation_full_vehicle.toml"
SHIPPED_CONTROLLERS = """[[controllers]]
name = "passive"
type = "passive"
damper = "passive"

[[controllers]]
name = "combined"
type = "mixed"
rho = 0.70
mu = 0.10
"""
VARIANTS = ("passive", "combined_truth", "combined_baseline", "combined_kalman")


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
    assert [(c["name"], c["type"], c["damper"]) for c in cfg["controllers"]] == [
        ("passive", "passive", "passive"),
        ("combined", "mixed", "mr"),
    ]
    assert cfg["reference"] == "passive"


def _runs(path: Path):
    cfg, src = parse_config(path)
    veh, passive = build_full_vehicle(cfg, src)
    return loop_runs(cfg, src, veh, passive)


def test_default_controllers_are_the_shipped_runs(tmp_path):
    """Without [[controllers]] tables: the passive damper and the combined controller,
    the same four runs (names, vehicles, controllers, feeds) as the shipped tables."""
    shipped, ref = _runs(CONFIG)
    assert [r.name for r in shipped] == list(VARIANTS)
    assert [r.feed for r in shipped] == ["truth", "truth", "baseline", "kalman"]
    assert ref == "passive"
    default, ref_d = _runs(edited_config(CONFIG, tmp_path, ((SHIPPED_CONTROLLERS, ""),)))
    assert ref_d == ref
    for a, b in zip(shipped, default, strict=True):
        assert (a.name, a.controller, a.damper, a.feed) == (b.name, b.controller, b.damper, b.feed)
        la, lb = jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)
        assert all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))
        assert type(a.ctrl) is type(b.ctrl)
        la, lb = jax.tree_util.tree_leaves(a.ctrl), jax.tree_util.tree_leaves(b.ctrl)
        assert all(np.array_equal(x, y) for x, y in zip(la, lb, strict=True))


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
    assert set(metrics) == {"baseline", "kalman", "kalman_rts", "imu", *VARIANTS}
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
    for variant in VARIANTS:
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


def _iso_b_only(path: Path) -> Path:
    text = re.sub(
        r'\[\[cases\]\]\ntrack = "(random_mix|impact_bump)"[^\n]*\n', "", path.read_text()
    )
    assert text.count("[[cases]]") == 1
    path.write_text(text)
    return path


def test_any_controllers_and_reference(tmp_path):
    """A controller on the passive damper runs once (on true states), one on the MR
    damper three times; the reductions are taken against ``reference``."""
    tables = """[[controllers]]
name = "passive"
type = "passive"
damper = "passive"

[[controllers]]
name = "sky_on_passive"
type = "skyhook"
damper = "passive"

[[controllers]]
name = "skyhook"
type = "skyhook"
"""
    path = _iso_b_only(
        _short(
            tmp_path,
            (SHIPPED_CONTROLLERS, tables),
            ("smoother = false", 'smoother = false\nreference = "skyhook"'),
        )
    )
    out = tmp_path / "results"
    run_config(path, out)
    folder = out / "estimation_full_vehicle"
    metrics = json.loads((folder / "metrics.json").read_text())
    runs = {"passive", "sky_on_passive", "skyhook_truth", "skyhook_baseline", "skyhook_kalman"}
    assert set(metrics) == {"baseline", "kalman", "kalman_rts", "imu"} | runs
    case = "iso8608_B_20kmh"
    for name in runs:
        v = metrics[name][f"{case}/rms_body_acc"]
        assert math.isfinite(v) and v > 0, (name, v)
    # the passive damper's force does not depend on the current: sky-hook on it is passive
    for m, v in metrics["passive"].items():
        assert metrics["sky_on_passive"][m] == pytest.approx(v, rel=1e-12), m
    assert (
        metrics["skyhook_truth"][f"{case}/rms_body_acc"]
        != metrics["passive"][f"{case}/rms_body_acc"]
    )
    report = (out / "report.md").read_text()
    assert "reduction vs `skyhook_truth`" in report
    assert f"| {case} | sky_on_passive | rms_body_acc [m/s²] |" in report
    assert f"| {case} | passive | rms_body_acc [m/s²] |" in report
    assert f"- {case}, `skyhook`: " in report
    assert "loop fed by the Kalman filter (`skyhook_kalman`)" in report
    assert (folder / "closed_loop.png").stat().st_size > 0


def test_old_controller_table_is_refused(tmp_path):
    path = _short(tmp_path, (SHIPPED_CONTROLLERS, "[controller]\nrho = 0.70\nmu = 0.10\n"))
    with pytest.raises(ConfigError) as exc:
        run_config(path, tmp_path / "out")
    msg = str(exc.value)
    assert "\n" not in msg
    assert msg.startswith(f"{path}: key 'controller' is no longer read: ")
    for frag in ("[[controllers]]", "damper = 'passive'", "'mixed' with rho, mu", "CHANGELOG.md"):
        assert frag in msg, (frag, msg)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(
    ("edits", "fragments"),
    [
        (
            [('name = "combined"', 'name = "passive"')],
            ["'controllers[1].name' = 'passive' repeats"],
        ),
        (
            [("smoother = false", 'smoother = false\nreference = "skyhook"')],
            ["'reference' = 'skyhook'", "allowed: 'passive', 'combined'"],
        ),
        (
            [
                ('name = "passive"', 'name = "kalman"'),
                ("smoother = false", 'smoother = false\nreference = "kalman"'),
            ],
            ["'controllers[0].name' = 'kalman'", "run name 'kalman'", "taken"],
        ),
        (
            [('type = "mixed"\nrho = 0.70\nmu = 0.10', 'type = "passive"\ndamper = "passive"')],
            ["key 'controllers' needs a controller with damper = 'mr'"],
        ),
        (
            [('type = "mixed"\nrho = 0.70\nmu = 0.10', 'type = "fuzzy"')],
            ["'controllers[1].type' = 'fuzzy' does not run on the full vehicle"],
        ),
    ],
)
def test_bad_controllers_name_the_key(tmp_path, edits, fragments):
    assert_config_rejected(_short(tmp_path, *edits), tmp_path / "out", fragments)
