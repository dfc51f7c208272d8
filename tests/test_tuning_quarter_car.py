"""Kind ``tuning_quarter_car``: the comfort / road-holding front of an on/off law on the
quarter car (issue 12, experiment 5c), on a short case (0.5 s, two tuning and two unseen
roads, two weightings, two Adam steps)."""

from __future__ import annotations

import json
import textwrap

import numpy as np
import pytest

from design.lqr import ClippedLQR
from design.mpc import QPMPC
from experiments.cli import parse_config, run_config
from experiments.config import ConfigError
from experiments.controllers import BuildContext, build_controller, controller_types
from experiments.plants import build_quarter_car
from experiments.quarter_car import make_roads
from experiments.registry import load_kinds
from tests.conftest import assert_allclose
from workbench.controllers import HybridSkyGround
from workbench.quarter_car import QuarterCar
from workbench.roads import SampledRoad
from workbench.simulate import FullStateObserver, closed_loop

CONFIG = """
kind = "tuning_quarter_car"
eval_seeds = [11, 12]
pareto_weights = [0.0, 1.0]
start = {{ weight = 0.5, i_max_a = 2.0 }}
{extra}
[road]
class = "B"
speed_kmh = 20.0
duration_s = 0.5
seeds = [1, 2]
[plant]
type = "quarter_car"
[[controllers]]
name = "hybrid"
type = "hybrid"
{table}
[optimiser]
steps = 2
learning_rate = 0.5
"""


def write(tmp_path, extra="", table=""):
    """The short config; a top-level ``key = value`` line of ``extra`` replaces the
    template's line of that key."""
    text = CONFIG
    for line in extra.splitlines():
        key = line.split("=")[0].strip()
        text = "\n".join(t for t in text.split("\n") if not t.startswith(f"{key} ="))
    p = tmp_path / "tqc.toml"
    p.write_text(textwrap.dedent(text.format(extra=extra, table=table)))
    return p


@pytest.fixture(scope="module")
def front(tmp_path_factory):
    load_kinds()
    tmp = tmp_path_factory.mktemp("tqc")
    path = write(tmp)
    res = run_config(path, tmp / "out")
    folder = tmp / "out" / "tqc"
    return path, res, folder, tmp


def _metrics(path, table: dict, seeds) -> np.ndarray:
    """RMS body acceleration and RMS tyre load of ``table``'s law on the roads ``seeds``,
    each run alone through the closed loop (true signals, or the state for a
    state-feedback law): shape (roads, 2)."""
    cfg, source = parse_config(path)
    params = build_quarter_car(cfg, source)
    ctx = BuildContext(
        "quarter_car", params, source, "c", control_rate_hz=400.0, state_feedback=True
    )
    ctrl = build_controller(table, ctx)
    obs = FullStateObserver() if ctrl.observation == "state" else None
    roads = make_roads(cfg["road"], list(seeds))
    out = []
    for i in range(len(seeds)):
        road = SampledRoad(roads.values[i], roads.dt)
        sig = closed_loop(QuarterCar(), params, ctrl, road, duration_s=0.5, observer=obs).signals
        out.append(
            [
                np.sqrt(np.mean(np.asarray(sig["body_acc"]) ** 2)),
                np.sqrt(np.mean(np.asarray(sig["tyre_load"]) ** 2)),
            ]
        )
    return np.array(out)


def test_front_writes_every_point_and_counts_runs(front):
    """Two weightings, two steps, two roads: 2 x 2 x 2 forward-mode gradient runs and as
    many exact runs; values inside the bounds; gains.json holds the weighting nearest
    0.5 (here w = 0, the first of the two equally near) with its type, bounds, roads,
    config hash and commit."""
    _, res, folder, _ = front
    fr = json.loads((folder / "front.json").read_text())
    gains = json.loads((folder / "gains.json").read_text())
    assert [p["weight"] for p in fr["front"]] == [0.0, 1.0]
    assert gains["controller"] == "hybrid" and gains["n_simulations_tuning"] == 16
    assert gains["objective"]["weight"] == 0.0
    for p in fr["front"]:
        assert 0.0 < p["values"]["weight"] < 1.0 and 0.0 < p["values"]["i_max_a"] < 3.0
        assert not p["diverged"]
    assert gains["roads"]["tuning_seeds"] == [1, 2] and gains["roads"]["eval_seeds"] == [11, 12]
    assert len(gains["config_sha256"]) == 64 and gains["git_commit"]
    assert set(res.metrics) == {"start", "w0.000", "w1.000"}
    hist = json.loads((folder / "history.json").read_text())
    assert_allclose(hist["objective_exact"][0], [1.0, 1.0], rtol=1e-12)  # the start
    assert "| start | weight 0.5, i_max_a 2 |" in res.report_md
    assert (folder / "front.png").stat().st_size > 1000


def test_reported_front_is_the_exact_law_on_the_unseen_roads(front):
    """Each point's metrics and the start's equal the exact law's own closed loop on the
    unseen roads 11-12 (1e-12), and gains.json loaded with ``from_gains`` builds the law
    of the chosen point."""
    path, res, folder, _ = front
    fr = json.loads((folder / "front.json").read_text())
    base = {"name": "h", "type": "hybrid", "i_min_a": 0.0}
    start = _metrics(path, {**base, "weight": 0.5, "i_max_a": 2.0}, (11, 12)).mean(axis=0)
    assert_allclose(
        [res.metrics["start"]["rms_body_acc"], res.metrics["start"]["rms_tyre_load"]],
        start,
        rtol=1e-12,
    )
    for p in fr["front"]:
        m = _metrics(path, {**base, **p["values"]}, (11, 12)).mean(axis=0)
        got = res.metrics[f"w{p['weight']:.3f}"]
        assert_allclose([got["rms_body_acc"], got["rms_tyre_load"]], m, rtol=1e-12)
    cfg, source = parse_config(path)
    ctx = BuildContext("quarter_car", build_quarter_car(cfg, source), str(path), "c")
    table = {**base, "from_gains": str(folder / "gains.json"), "weight": 0.1, "i_max_a": 1.0}
    ctrl = build_controller(table, ctx)
    gains = json.loads((folder / "gains.json").read_text())
    assert isinstance(ctrl, HybridSkyGround)
    assert ctrl.weight == gains["values"]["weight"] and ctrl.i_max == gains["values"]["i_max_a"]


@pytest.mark.parametrize(
    ("extra", "table", "message"),
    [
        ("", 'weight = 0.3\n[[controllers]]\nname = "b"\ntype = "skyhook"', "exactly one"),
        ("eval_seeds = [2, 3]", "", r"evaluation seeds \[2, 3\] overlap the tuning seeds \[1, 2\]"),
        ("pareto_weights = [0.5, 1.5]", "", r"'pareto_weights\[1\]' = 1.5 is out of range"),
        ("pareto_weights = []", "", "'pareto_weights' is empty"),
        ('road_holding = "rms_body_acc"', "", "are both 'rms_body_acc'"),
        ("bounds = { weight = [0.8, 0.2] }", "", "lower 0.8 > upper 0.2"),
        ("bounds = { gain = [0.0, 1.0] }", "", "unknown parameter 'gain'"),
    ],
)
def test_bad_input_names_the_file_and_key(tmp_path, extra, table, message):
    load_kinds()
    p = write(tmp_path, extra=extra, table=table)
    with pytest.raises(ConfigError, match=message) as exc:
        run_config(p, tmp_path / "out")
    assert str(p) in str(exc.value)
    assert not (tmp_path / "out" / "tqc" / "gains.json").exists()


def test_optimiser_keys_this_kind_does_not_read_are_refused(tmp_path):
    """The kind runs Adam in forward mode: an L-BFGS-B method key is an unknown key."""
    load_kinds()
    p = write(tmp_path)
    p.write_text(p.read_text().replace("steps = 2\n", 'steps = 2\nmethod = "lbfgsb"\n'))
    with pytest.raises(ConfigError, match=r"optimiser\.method") as exc:
        run_config(p, tmp_path / "out")
    print(exc.value)
    assert str(p) in str(exc.value)


def test_a_law_without_a_surrogate_and_a_missing_start_are_refused(tmp_path):
    load_kinds()
    text = textwrap.dedent(CONFIG.format(extra="", table="")).replace(
        'type = "hybrid"', 'type = "passive"'
    )
    p = tmp_path / "tqc.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=r"'controllers\[0\].type' = 'passive': no smooth"):
        run_config(p, tmp_path / "out")
    p.write_text(
        textwrap.dedent(CONFIG.format(extra="", table="")).replace(
            "start = { weight = 0.5, i_max_a = 2.0 }\n", ""
        )
    )
    with pytest.raises(ConfigError, match="key 'start' must name the parameters to tune"):
        run_config(p, tmp_path / "out")


# The short config with a clipped_lqr table: its tyre-load and force weights tuned.
LQR_CONFIG = (
    CONFIG.format(
        extra="bounds = { weight_tyre_load_per_n2 = [1e-9, 1e-3], "
        "force_weight_per_n2 = [1e-9, 1e-3] }",
        table="weight_body_acc_s4_per_m2 = 1.0\nweight_suspension_travel_per_m2 = 1e4",
    )
    .replace(
        "start = { weight = 0.5, i_max_a = 2.0 }",
        "start = { weight_tyre_load_per_n2 = 1e-6, force_weight_per_n2 = 1e-6 }",
    )
    .replace('name = "hybrid"\ntype = "hybrid"', 'name = "lqr"\ntype = "clipped_lqr"')
)


MPC_CONFIG = LQR_CONFIG.replace(
    'name = "lqr"\ntype = "clipped_lqr"',
    'name = "mpc"\ntype = "qp_mpc"\nsolver = "jax"\nhorizon = 5',
)


@pytest.mark.parametrize(
    ("config", "table", "gains_table", "kind"),
    [
        (LQR_CONFIG, {"type": "clipped_lqr"}, {}, ClippedLQR),
        (MPC_CONFIG, {"type": "qp_mpc", "solver": "jax", "horizon": 5}, {"solver": "daqp"}, QPMPC),
    ],
    ids=["clipped_lqr", "qp_mpc"],
)
def test_lqr_and_mpc_fronts_are_the_registered_laws_on_the_unseen_roads(
    tmp_path, config, table, gains_table, kind
):
    """A ``clipped_lqr`` table is tuned as WeightedLQR (gain solved in JAX), a
    ``qp_mpc`` table with solver = "jax" as WeightedQPMPC (QP assembled in JAX, its
    solution differentiated on its active sets); weights in log coordinates, exact law
    (both are continuous). Each point's reported metrics equal the registered law
    (gain by scipy; QP built in NumPy) of the table and the point's weights, run alone
    on the unseen roads, to 1e-9 (the two gains agree to about 1e-13); the first
    iterate is the start; the weights stay inside their bounds; gains.json merges into
    a table of the type (a QP-MPC on another solver too)."""
    load_kinds()
    p = tmp_path / "law.toml"
    p.write_text(config)
    res = run_config(p, tmp_path / "out")
    folder = tmp_path / "out" / "law"
    fr = json.loads((folder / "front.json").read_text())
    # the registered type's defaults, then the config's table
    base = {k: f.default for k, f in controller_types()[table["type"]].schema.items()}
    base.update(name="l", from_gains=None, **table)
    base.update(weight_body_acc_s4_per_m2=1.0, weight_suspension_travel_per_m2=1e4)
    for pt in fr["front"]:
        for k, v in pt["values"].items():
            assert 1e-9 < v < 1e-3, (k, v)
        m = _metrics(p, {**base, **pt["values"]}, (11, 12)).mean(axis=0)
        got = res.metrics[f"w{pt['weight']:.3f}"]
        print(pt["values"], m, got)
        assert_allclose([got["rms_body_acc"], got["rms_tyre_load"]], m, rtol=1e-9)
    assert "on the exact law, which is continuous" in res.report_md
    # The first iterate is the start (log coordinates: its geometric mid-point here),
    # where each weighting's normalised objective is 1 by construction.
    hist = json.loads((folder / "history.json").read_text())
    assert_allclose(hist["objective_exact"][0], [1.0, 1.0], rtol=1e-12)
    cfg, source = parse_config(p)
    ctx = BuildContext(
        "quarter_car", build_quarter_car(cfg, source), str(p), "c", state_feedback=True
    )
    gains = {**base, **gains_table, "from_gains": str(folder / "gains.json")}
    assert isinstance(build_controller(gains, ctx), kind)


@pytest.mark.parametrize(
    ("config", "old", "new", "message"),
    [
        (
            LQR_CONFIG,
            "weight_tyre_load_per_n2 = [1e-9, 1e-3]",
            "weight_tyre_load_per_n2 = [0.0, 1e-3]",
            r"tuned in log coordinates; need 0 < lower < upper",
        ),
        (
            LQR_CONFIG,
            "start = { weight_tyre_load_per_n2 = 1e-6,",
            "start = { weight_pitch_acc_s4_per_rad2 = 1.0,",
            r"key 'start': weight_pitch_acc_s4_per_rad2 weighs 'pitch_acc', which the "
            r"plant's model does not output",
        ),
        (
            MPC_CONFIG,
            "start = { weight_tyre_load_per_n2 = 1e-6,",
            "start = { weight_pitch_acc_s4_per_rad2 = 1.0,",
            r"key 'start': weight_pitch_acc_s4_per_rad2 weighs 'pitch_acc'",
        ),
        (MPC_CONFIG, 'solver = "jax"', 'solver = "osqp"', r"'controllers\[0\].solver' = 'osqp'"),
        (
            MPC_CONFIG,
            'solver = "jax"',
            'solver = "jax"\npreview = true',
            r"'controllers\[0\].preview'",
        ),
    ],
)
def test_bad_lqr_and_mpc_tables_name_the_file_and_key(tmp_path, config, old, new, message):
    load_kinds()
    text = config.replace(old, new)
    if "pitch" in new:
        text = text.replace("bounds = {", "bounds = { weight_pitch_acc_s4_per_rad2 = [0.1, 10.0],")
    p = tmp_path / "lqr.toml"
    p.write_text(text)
    with pytest.raises(ConfigError, match=message) as exc:
        run_config(p, tmp_path / "out")
    assert str(p) in str(exc.value)
    assert not (tmp_path / "out" / "lqr" / "gains.json").exists()


def test_clipped_lqr_table_with_from_gains_starts_from_the_gains(tmp_path):
    """A clipped_lqr table that loads its tyre-load and force weights from a gains.json
    and tunes only the travel weight: the reported start is the registered law of the
    gains' weights (1e-9), not of the table's own."""
    load_kinds()
    g = tmp_path / "gains.json"
    values = {"weight_tyre_load_per_n2": 1e-5, "force_weight_per_n2": 1e-7}
    g.write_text(json.dumps({"version": 1, "controller": "clipped_lqr", "values": values}))
    text = (
        LQR_CONFIG.replace(
            "start = { weight_tyre_load_per_n2 = 1e-6, force_weight_per_n2 = 1e-6 }",
            "start = { weight_suspension_travel_per_m2 = 1e4 }",
        )
        .replace(
            "bounds = { weight_tyre_load_per_n2 = [1e-9, 1e-3], force_weight_per_n2 = [1e-9, "
            "1e-3] }",
            "bounds = { weight_suspension_travel_per_m2 = [1.0, 1e8] }",
        )
        .replace('type = "clipped_lqr"\n', 'type = "clipped_lqr"\nfrom_gains = "gains.json"\n')
        .replace("steps = 2", "steps = 1")
    )
    p = tmp_path / "lqr.toml"
    p.write_text(text)
    res = run_config(p, tmp_path / "out")
    base = {k: f.default for k, f in controller_types()["clipped_lqr"].schema.items()}
    base.update(name="l", type="clipped_lqr", from_gains=None, **values)
    base.update(weight_body_acc_s4_per_m2=1.0, weight_suspension_travel_per_m2=1e4)
    m = _metrics(p, base, (11, 12)).mean(axis=0)
    got = res.metrics["start"]
    assert_allclose([got["rms_body_acc"], got["rms_tyre_load"]], m, rtol=1e-9)
