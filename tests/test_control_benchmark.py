"""The control_benchmark kind: a short run of the shipped quarter-car config end to end
(every controller type of it, the bound by L-BFGS-B), the fraction of the bound and its
definition, no controller beating the bound, and bad input named by file and key."""

from __future__ import annotations

import json

import numpy as np
import pytest

from experiments.cli import run_config
from tests.conftest import ROOT, assert_allclose, assert_config_rejected, edited_config

QC = ROOT / "experiments" / "control_benchmark_quarter_car.toml"
FV = ROOT / "experiments" / "control_benchmark_full_vehicle_torture_pits.toml"

SHORT = [
    ("duration_s = 20.0\nreference", "duration_s = 1.0\nreference"),
    ("duration_s = 20.0\nmethod", "duration_s = 1.0\nmethod"),
    ("seeds = [100, 101, 102]", "seeds = [100]"),
    (
        "horizon = 40\ninterval_steps = 3\nsubsteps = 3\n\n",
        "horizon = 8\ninterval_steps = 3\nsubsteps = 3\n\n",
    ),
    (
        "horizon = 40\ninterval_steps = 3\nsubsteps = 3\npreview",
        "horizon = 8\ninterval_steps = 3\nsubsteps = 3\npreview",
    ),
    ('methods = ["jax", "casadi"]', 'methods = ["jax"]'),
    (
        '[[controllers]]\nname = "SH-ADD"\ntype = "sh_add"\nalpha_hz = 2.0\n\n',
        "",
    ),  # in loop, as sky-hook
    ("front_tyre_load_weights_per_n2 = [1e-6, 1e-5]", "front_tyre_load_weights_per_n2 = [1e-5]"),
    ("max_iter = 300", "max_iter = 40"),
    (  # one set update per step: the JAX QP-MPC falls back on some steps, counted
        'solver = "jax"\n\n[[controllers]]\nname = "QP-MPC preview (JAX)"',
        'solver = "jax"\njax_set_updates = 1\n\n[[controllers]]\nname = "QP-MPC preview (JAX)"',
    ),
]


@pytest.fixture(scope="module")
def short_run(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("cb")
    path = edited_config(QC, tmp, SHORT)
    out = tmp / "results"
    run_config(path, out)
    folder = out / "control_benchmark_quarter_car"
    return (
        json.loads((folder / "metrics.json").read_text()),
        json.loads((folder / "per_seed.json").read_text()),
        json.loads((folder / "timing.json").read_text()),
        folder,
    )


def test_every_controller_and_the_bound_are_reported(short_run):
    metrics, _per_seed, timing, folder = short_run
    names = [
        "passive 0 A",
        "passive 3 A",
        "passive 1800 N s/m",
        "sky-hook",
        "clipped LQR",
        "QP-MPC",
        "QP-MPC preview",
        "QP-MPC (JAX)",
        "QP-MPC preview (JAX)",
        "NMPC",
        "NMPC preview",
    ]
    for n in names:
        assert np.isfinite(metrics[n]["cost_j"]), n
        assert f"{n}.step_median_us" in timing
    for n in ("QP-MPC", "QP-MPC preview", "QP-MPC preview (JAX)"):
        assert metrics[n]["fallbacks"] == 0, n
    # the JAX twin with 20 set updates solves the DAQP QP-MPC's problems (design/boxqp.py)
    for k in ("cost_j", "rms_body_acc", "rms_tyre_load"):
        assert_allclose(metrics["QP-MPC preview (JAX)"][k], metrics["QP-MPC preview"][k], rtol=1e-9)
    # one set update per step cannot settle every QP: the batched run counts the fallbacks
    # from each run's final controller state
    assert 1 <= metrics["QP-MPC (JAX)"]["fallbacks"] < 400
    assert timing["QP-MPC (JAX).in_loop"] == 1.0
    for n in ("NMPC", "NMPC preview"):  # 400 solves; a rare failed one falls back
        assert metrics[n]["fallbacks"] <= 4, n
    assert metrics["bound"]["success_jax"] == 1
    assert "bound_front_w1e-05" in metrics
    for png in ("benchmark_bars.png", "benchmark_psd.png", "benchmark_plane.png"):
        assert (folder / png).stat().st_size > 1000
    # solver-based controllers are timed per call, in the host loop
    assert timing["QP-MPC.step_median_us"] > 0


def test_fraction_of_the_bound_is_its_definition_and_no_controller_beats_the_bound(short_run):
    metrics, per_seed, _, _ = short_run
    ref = np.array([r["cost_j"] for r in per_seed["passive 0 A"]])
    sky = np.array([r["cost_j"] for r in per_seed["sky-hook"]])
    # the bound per seed from the fraction of sky-hook: J_b = J_ref - (J_ref - J) / f
    assert metrics["passive 0 A"]["fraction_of_bound"] == 0.0
    assert 0.0 < metrics["sky-hook"]["fraction_of_bound"] < 1.0
    for name in per_seed:
        if name == "seeds":
            continue
        assert metrics[name]["beats_bound_on_seeds"] == 0, name
        assert metrics[name]["fraction_of_bound"] < 1.0, name
    # fraction = mean over seeds of (J_ref - J) / (J_ref - J_bound): with the mean bound
    # cost the same average cannot be formed, so check its bounds instead
    assert np.all(sky < ref)
    assert metrics["bound"]["cost_j"] < np.min(sky)
    assert_allclose(metrics["sky-hook"]["cost_j"], np.mean(sky), rtol=1e-12)


@pytest.mark.parametrize(
    "edits,fragments",
    [
        ([("horizon = 20\n", "horizon = 0\n")], ["controllers[6].horizon", "0"]),
        (
            [
                (
                    "weight_body_acc_s4_per_m2 = 1.0\nweight_suspension_travel_per_m2 = 1e4",
                    "weight_body_acc_s4_per_m2 = -1.0\nweight_suspension_travel_per_m2 = 1e4",
                )
            ],
            ["controllers[5].weight_body_acc_s4_per_m2", "-1.0"],
        ),
        (
            [('methods = ["jax", "casadi"]', 'methods = ["jax", "gurobi"]')],
            ["bound.methods", "gurobi"],
        ),
        ([('reference = "passive 0 A"', 'reference = "nobody"')], ["reference", "nobody"]),
        (
            [
                (
                    "weight_body_acc_s4_per_m2 = 1.0\n\n[bound]",
                    "weight_body_acc_s4_per_m2 = 0.0\n\n[bound]",
                )
            ],
            ["[objective]", "every weight is zero"],
        ),
        (
            [
                (
                    "front_tyre_load_weights_per_n2 = [1e-6, 1e-5]",
                    "front_tyre_load_weights_per_n2 = [-1e-6]",
                )
            ],
            ["bound.front_tyre_load_weights_per_n2", "-1e-06"],
        ),
        ([("duration_s = 20.0\nreference", "duration_s = 10.0\nreference")], ["road.duration_s"]),
        (
            [('damper = "calibrated"\n', 'damper = "calibrated"\ni_min_a = 2.0\ni_max_a = 1.0\n')],
            ["i_min = 2.0 exceeds i_max = 1.0"],
        ),
        (
            [('solver = "daqp"\npreview', 'solver = "daqp"\njax_set_updates = 5\npreview')],
            ["controllers[7].jax_set_updates", "5", "solver = 'jax'"],
        ),
        (
            [('solver = "jax"\n\n', 'solver = "jax"\njax_set_updates = 0\n\n')],
            ["jax_set_updates", "0"],
        ),
    ],
)
def test_bad_input_is_named(tmp_path, edits, fragments):
    path = edited_config(QC, tmp_path, edits)
    assert_config_rejected(path, tmp_path / "out", fragments)


def test_the_full_vehicle_refuses_the_quarter_car_bound(tmp_path):
    path = edited_config(FV, tmp_path, [("methods = []", 'methods = ["jax"]')])
    assert_config_rejected(path, tmp_path / "out", ["bound.methods", "quarter car"])
