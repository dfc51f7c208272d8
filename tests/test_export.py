"""Export of the quarter-car laws to C (issue 13, item b), the command and its files.

Reference: the JAX laws of :mod:`workbench.controllers` in the same process, on the same
recorded inputs: 20 s of the quarter car's signals as the paper's estimator gives them
from the simulated sensors (:class:`estimation.baseline.QuarterCarBaseline`, section
3.1 and 5.1, with noise and bias), on an ISO 8608 class B road at 20 km/h and on the
left track of the torture track with square pits at 10 km/h.
"""

from __future__ import annotations

import json
import re
import subprocess
from pathlib import Path

import jax
import numpy as np
import pytest

import workbench  # noqa: F401
from design.export import ExportError, compile_program, find_gcc, quarter_car_program
from design.export import harness as export_harness
from design.export.harness import CController, c_inputs
from design.lqr import ClippedLQR, clipped_lqr, weighted_lqr
from design.semiactive import force_interval
from estimation.baseline import QuarterCarBaseline
from experiments.cli import main, parse_config
from experiments.config import ConfigError, validate
from experiments.controllers import controller_schema
from experiments.export import config_hash, controller_table, export, load_export
from experiments.quarter_car import run_study
from experiments.registry import load_kinds
from tests.conftest import assert_allclose
from workbench.controllers import (
    ADD,
    SHADD,
    FuzzyController,
    Groundhook,
    HybridSkyGround,
    Passive,
    SkyHook,
)
from workbench.host import simulate_host
from workbench.quarter_car import CALIBRATED, QuarterCar
from workbench.roads import SampledRoad, iso8608_gd, iso8608_white_noise
from workbench.sensors import QuarterCarSensors
from workbench.simulate import FullStateObserver, simulate
from workbench.tracks import four_wheel_road, make_track

pytestmark = pytest.mark.skipif(
    find_gcc() is None, reason="gcc not found on PATH: the export tests compile the C with gcc"
)

DURATION_S = 20.0
EPS32 = float(np.finfo(np.float32).eps)
TOL_CURRENT_A = {"float64": 1e-4, "float32": 1e-3}
LAWS = {
    "passive": Passive(0.7),
    "skyhook": SkyHook(0.3, 2.5),
    "groundhook": Groundhook(0.3, 2.5),
    "add": ADD(0.3, 2.5),
    "sh_add": SHADD(2 * np.pi * 2.0, 0.3, 2.5),
    "hybrid": HybridSkyGround(0.6, 0.3, 2.5),
    "fuzzy": FuzzyController(0.1, 0.2, 0.3, 2.5),
}


@pytest.fixture(scope="module")
def records():
    """The estimator's output along two 20 s closed loops of sky-hook (sensors + paper
    estimator), one record per road."""
    plant = QuarterCar()
    observer = QuarterCarBaseline.build(QuarterCarSensors())
    dt = 1.0 / 2000.0
    iso = iso8608_white_noise(jax.random.PRNGKey(3), iso8608_gd("B"), 20 / 3.6, DURATION_S, dt)
    pits = four_wheel_road(make_track("torture_pits"), 2.8, 10.0, DURATION_S, dt)
    n = min(iso.values.shape[0], pits.values.shape[0])
    roads = {
        "iso_b": SampledRoad(iso.values[:n], dt),
        "torture_pits": SampledRoad(pits.values[:n, 0], dt),
    }
    out = {}
    for name, road in roads.items():
        traj = simulate(plant, CALIBRATED, SkyHook(), road, DURATION_S, observer=observer)
        obs = export_harness.record_observations(plant, CALIBRATED, observer, traj, road)
        # the record is what the controller saw: the law on it gives the run's commands
        u = jax.vmap(lambda o: SkyHook().step((), o, None)[1])(obs)
        np.testing.assert_array_equal(np.asarray(u), np.asarray(traj.commands))
        out[name] = jax.tree_util.tree_map(np.asarray, obs)
        # the plant state and the road along the same run, for state feedback
        state = export_harness.record_observations(
            plant, CALIBRATED, FullStateObserver(), traj, road
        )
        out[f"{name}_state"] = jax.tree_util.tree_map(np.asarray, state)
    return out


@pytest.fixture(scope="module")
def modules():
    """Each law compiled once per precision."""
    return {
        (law, p): compile_program(quarter_car_program(ctrl, f"qc_{law}", p))
        for law, ctrl in LAWS.items()
        for p in ("float64", "float32")
    }


def _decisions(law: str, ctrl, obs) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """Per C output field: the JAX law's decision, its switching quantity (decision:
    quantity >= 0, or > 0) and the float32 rounding bound of that quantity."""
    v_s, v_u, a_s = (np.asarray(x, dtype=float) for x in (obs.v_s, obs.v_u, obs.a_s))
    v_rel = v_s - v_u
    mag = np.abs(v_s) + np.abs(v_u)
    bound = 8 * EPS32
    if law == "skyhook":
        return {"on": (v_s * v_rel >= 0, v_s * v_rel, bound * np.abs(v_s) * mag)}
    if law == "groundhook":
        return {"on": (-v_u * v_rel >= 0, -v_u * v_rel, bound * np.abs(v_u) * mag)}
    if law == "add":
        return {"on": (a_s * v_rel > 0, a_s * v_rel, bound * np.abs(a_s) * mag)}
    if law == "hybrid":
        return {
            "sky_on": (v_s * v_rel >= 0, v_s * v_rel, bound * np.abs(v_s) * mag),
            "ground_on": (-v_u * v_rel >= 0, -v_u * v_rel, bound * np.abs(v_u) * mag),
        }
    if law == "sh_add":
        alpha = float(ctrl.alpha_rad_s)
        q_low = (alpha * v_s) ** 2 - a_s**2
        low = q_low >= 0
        q_on = np.where(low, v_s * v_rel, a_s * v_rel)
        on = q_on > 0
        return {
            "low": (low, q_low, bound * ((alpha * v_s) ** 2 + a_s**2)),
            "on": (on, q_on, bound * np.where(low, np.abs(v_s), np.abs(a_s)) * mag),
        }
    return {}


@pytest.mark.parametrize("road", ["iso_b", "torture_pits"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("law", list(LAWS))
def test_replay_matches_jax(records, modules, law, precision, road):
    ctrl, obs = LAWS[law], records[road]
    assert len(obs.v_s) == round(DURATION_S * 400)
    u_ref = np.asarray(jax.vmap(lambda o: ctrl.step((), o, None)[1])(obs), dtype=float)
    out = modules[(law, precision)].run(c_inputs("quarter_car", obs))
    same = np.ones(len(u_ref), dtype=bool)
    for field, (ref, q, bound) in _decisions(law, ctrl, obs).items():
        got = out[field].astype(bool)
        same &= got == ref
        # a differing decision is explained: its quantity is within float32 rounding of 0
        diff = got != ref
        assert np.all(np.abs(q[diff]) <= bound[diff]), (field, q[diff], bound[diff])
        if precision == "float64":
            assert not diff.any()
    assert same.mean() >= 0.999
    err = np.abs(out["current_a"] - u_ref)
    assert np.max(err[same]) <= TOL_CURRENT_A[precision]
    if law in ("skyhook", "fuzzy", "hybrid"):
        assert np.ptp(u_ref) > 1.0  # the record exercises the law's range


@pytest.fixture(scope="module")
def lqr():
    """The clipped LQR of the calibrated quarter car (the config type's default weights)."""
    weights = {"body_acc": 1.0, "suspension_travel": 100.0, "tyre_load": 1e-6}
    return clipped_lqr(QuarterCar(), CALIBRATED, weights=weights, force_weight=1e-8)


@pytest.mark.parametrize("road", ["iso_b", "torture_pits"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_clipped_lqr_replay_matches_jax(records, lqr, precision, road):
    """Issue 13 item c (quarter car): the clipped LQR on the plant state and the road."""
    obs = records[f"{road}_state"]
    u_ref = np.asarray(jax.vmap(lambda o: lqr.step((), o, None)[1])(obs), dtype=float)
    module = compile_program(quarter_car_program(lqr, "qc_lqr", precision))
    out = module.run(c_inputs("quarter_car", obs))
    # the reference's decision: where the unclipped current falls against the limits
    plant, params = QuarterCar(), CALIBRATED
    x, road_m = np.asarray(obs.x), np.asarray(obs.road).reshape(-1)
    x_rest, sens = np.asarray(lqr.x_rest), np.asarray(lqr.sens).reshape(-1)
    xs = x_rest[None, :] + road_m[:, None] * sens[None, :]
    f_eq = np.asarray(jax.vmap(lambda v: plant.damper_force(v, params))(xs))
    gain = np.asarray(lqr.gain).reshape(-1)
    force = f_eq - (x[:, :4] - xs[:, :4]) @ gain
    fi = jax.vmap(lambda v: force_interval(plant, params, v))(obs.x)
    f0, f1 = np.asarray(fi.at_i_min), np.asarray(fi.at_i_max)
    lo, hi = float(params.damper.i_min), float(params.damper.i_max)
    slope = (f1 - f0) / (hi - lo)
    # where the force does not depend on the current (at rest) the law gives I_min
    flat = np.abs(slope) <= 1e-12 * (1.0 + np.abs(f0))
    raw = lo + (force - f0) / np.where(flat, 1.0, slope)
    clip = np.where(flat, 3, np.where(raw < lo, 1, np.where(raw > hi, 2, 0)))
    np.testing.assert_allclose(np.where(flat, lo, np.clip(raw, lo, hi)), u_ref, atol=1e-9)
    same = out["clip"] == clip
    assert same.mean() >= 0.999
    # a differing decision lies within float32 rounding of a limit: the force's terms
    # rounded, divided by the slope
    terms = np.abs(f_eq) + np.abs(x[:, :4]) @ np.abs(gain) + np.abs(xs[:, :4]) @ np.abs(gain)
    bound = 16 * EPS32 * (terms + np.abs(f0) + np.abs(f1)) / np.abs(np.where(flat, 1.0, slope))
    dist = np.minimum(np.abs(raw - lo), np.abs(raw - hi))
    assert np.all(dist[~same] <= bound[~same])
    if precision == "float64":
        assert same.all()
    assert np.max(np.abs(out["current_a"] - u_ref)[same]) <= TOL_CURRENT_A[precision]
    assert np.bincount(clip, minlength=3)[:3].min() > 100  # inside and at both limits


def test_clipped_lqr_closed_loop_on_c(records, lqr):
    """The float32 C of the clipped LQR in the host loop against the JAX law there (2 s
    of the ISO B road, RMS within 0.5 %)."""
    plant = QuarterCar()
    road = SampledRoad(np.asarray(records["iso_b_state"].road).reshape(-1), 1 / 400, extend=True)
    module = compile_program(quarter_car_program(lqr, "qc_lqr_loop", "float32"))
    runs = {
        name: simulate_host(
            plant, CALIBRATED, ctrl, road, 2.0, observer=FullStateObserver()
        ).trajectory
        for name, ctrl in (("c", CController(module, "quarter_car")), ("jax", lqr))
    }
    for key in ("body_acc", "suspension_travel", "tyre_load"):
        ref = float(np.sqrt(np.mean(np.asarray(runs["jax"].signals[key]) ** 2)))
        got = float(np.sqrt(np.mean(np.asarray(runs["c"].signals[key]) ** 2)))
        assert abs(got - ref) <= 5e-3 * ref, (key, got, ref)


def test_generated_code_is_self_contained(modules, tmp_path):
    """C99 with <math.h> and <stdint.h> only, no dynamic memory, no mutable global
    state (nothing in data or bss), the header usable on its own."""
    for (law, precision), m in modules.items():
        src = (m.folder / f"qc_{law}.c").read_text()
        hdr = (m.folder / f"qc_{law}.h").read_text()
        includes = {line for line in (src + hdr).splitlines() if line.startswith("#include")}
        assert includes <= {"#include <math.h>", "#include <stdint.h>", f'#include "qc_{law}.h"'}
        assert "malloc" not in src + hdr and "free(" not in src
        size = m.size()
        assert size["data"] == 0 and size["bss"] == 0, (law, precision, size)
    # a translation unit that includes the header twice and calls the API (as an ISR)
    m = modules[("skyhook", "float32")]
    (tmp_path / "isr.c").write_text(
        '#include "qc_skyhook.h"\n#include "qc_skyhook.h"\n'
        "static qc_skyhook_state state;\n"
        "void isr_400hz(void);\n"
        "void isr_400hz(void)\n{\n    qc_skyhook_input in = {0.1f, 0.0f, 0.0f};\n"
        "    qc_skyhook_output out;\n    qc_skyhook_step(&state, &in, &out);\n}\n"
    )
    res = subprocess.run(
        [find_gcc(), *export_harness.GCC_FLAGS, f"-I{m.folder}", "-c", "isr.c"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr


def test_missing_gcc_is_named(monkeypatch):
    monkeypatch.setattr(export_harness, "find_gcc", lambda: None)
    with pytest.raises(ExportError, match="gcc not found"):
        compile_program(quarter_car_program(SkyHook()))


# -- the command, the JSON and the round trip -------------------------------------------
QC_CONFIG = """
kind = "quarter_car"
[road]
class = "B"
speed_kmh = 20.0
duration_s = 2.0
seeds = [4]
[plant]
type = "quarter_car"
preset = "calibrated"
damper = "calibrated"
[simulation]
control_rate_hz = 400.0
integration_rate_hz = 2000.0
[[controllers]]
name = "passive"
type = "passive"
[[controllers]]
name = "fuzzy"
type = "fuzzy"
v_s_scale_m_per_s = 0.12
v_rel_scale_m_per_s = 0.15
i_min_a = 0.2
i_max_a = 2.8
"""


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    folder = tmp_path_factory.mktemp("export")
    cfg = folder / "study.toml"
    cfg.write_text(QC_CONFIG)
    out = folder / "out"
    assert main(["export", str(cfg), "--out", str(out), "--controller", "fuzzy"]) == 0
    return cfg, out


def test_export_writes_the_three_files(exported):
    _, out = exported
    assert sorted(p.name for p in out.iterdir()) == ["fuzzy.c", "fuzzy.h", "fuzzy.json"]
    doc = load_export(out / "fuzzy.json")
    assert doc["precision"] == "float32" and doc["rate_hz"] == 400.0
    assert doc["gains"]["v_s_scale_m_per_s"] == 0.12
    assert doc["limits"] == {"i_min_a": 0.2, "i_max_a": 2.8}
    prov = doc["provenance"]
    assert set(prov) >= {"git_commit", "config_hash", "source", "date", "metrics_at_tuning"}
    assert prov["config_hash"] == config_hash(doc["config"])
    header = (out / "fuzzy.h").read_text()
    assert prov["config_hash"] in header and prov["git_commit"] in header
    assert "static const fuzzy_real FUZZY_V_S_SCALE_M_PER_S = 1.200000000e-01f;" in header
    # nothing left beside the output folder
    assert [p.name for p in out.parent.iterdir() if p.name.startswith(".")] == []


def test_json_round_trip_reproduces_metrics(exported):
    """Issue 13 Done-when 4: NAME.json loads back as a controller config and gives the
    same metrics as the config it came from, exactly."""
    cfg_path, out = exported
    load_kinds()
    cfg, src = parse_config(cfg_path)
    doc = load_export(out / "fuzzy.json")
    table = validate(controller_table(doc), controller_schema(), "fuzzy.json", "controllers.")
    original = [c for c in cfg["controllers"] if c["name"] == "fuzzy"]
    m_orig, _ = run_study({**cfg, "controllers": original}, src)
    m_json, _ = run_study({**cfg, "controllers": [table]}, src)
    assert m_json == m_orig
    # exporting the JSON again gives the same code and config hash
    again = out.parent / "again"
    assert main(["export", str(out / "fuzzy.json"), "--out", str(again)]) == 0
    assert (again / "fuzzy.c").read_text() == (out / "fuzzy.c").read_text()
    doc2 = load_export(again / "fuzzy.json")
    assert doc2["provenance"]["config_hash"] == doc["provenance"]["config_hash"]
    assert doc2["gains"] == doc["gains"]


def test_changed_provenance_is_refused_unless_forced(exported, capsys):
    _, out = exported
    doc = json.loads((out / "fuzzy.json").read_text())
    doc["config"]["controller"]["i_max_a"] = 2.0  # edited after the export
    bad = out.parent / "edited.json"
    bad.write_text(json.dumps(doc))
    target = out.parent / "edited_out"
    assert main(["export", str(bad), "--out", str(target)]) == 2
    err = capsys.readouterr().err
    assert "provenance.config_hash" in err and "does not match" in err and "--force" in err
    assert "key 'gains' differs" in err and "(i_max_a)" in err
    assert not target.exists()
    assert main(["export", str(bad), "--out", str(target), "--force"]) == 0
    forced = load_export(target / "fuzzy.json")
    assert "does not match" in forced["provenance"]["forced"]
    assert forced["limits"]["i_max_a"] == 2.0


SINGLE = 'type = "{type}"\nname = "law"\n{keys}\n'


@pytest.mark.parametrize(
    ("table", "args", "needle"),
    [
        ({"type": "skyhook", "keys": "i_max_a = nan"}, [], "'controllers[0].i_max_a' = nan"),
        ({"type": "skyhook", "keys": "i_max_a = 5.0"}, [], "'controllers[0].i_max_a' = 5.0"),
        (
            {"type": "skyhook", "keys": "i_min_a = 2.0\ni_max_a = 1.0"},
            [],
            "'controllers[0].i_min_a' = 2.0 exceeds 'controllers[0].i_max_a' = 1.0",
        ),
        (
            {"type": "qp_mpc", "keys": "preview = true"},
            [],
            "'controllers[0].preview' = True does not export",
        ),
        ({"type": "nmpc", "keys": ""}, [], "does not export to C"),
        ({"type": "skyhook", "keys": ""}, ["--prefix", "9lives"], "prefix = '9lives'"),
        ({"type": "skyhook", "keys": ""}, ["--estimator", "kalman"], "--estimator"),
    ],
)
def test_bad_input_is_named_and_nothing_written(tmp_path, capsys, table, args, needle):
    src = tmp_path / "law.toml"
    src.write_text(SINGLE.format(**table))
    out = tmp_path / "out"
    assert main(["export", str(src), "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert needle in err, err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["law.toml"]


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    src = tmp_path / "law.toml"
    src.write_text(SINGLE.format(type="skyhook", keys=""))
    target = tmp_path / "taken"
    target.write_text("x")
    assert main(["export", str(src), "--out", str(target)]) == 2
    assert "--out" in capsys.readouterr().err
    assert target.read_text() == "x"


def test_nan_in_json_is_named(exported, tmp_path):
    _, out = exported
    doc = json.loads((out / "fuzzy.json").read_text())
    doc["config"]["controller"]["v_s_scale_m_per_s"] = float("nan")
    bad = tmp_path / "nan.json"
    bad.write_text(json.dumps(doc))
    with pytest.raises(ConfigError, match=re.escape("config.controller.v_s_scale_m_per_s' = nan")):
        export(bad, tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_float64_build_and_single_table(tmp_path):
    src = tmp_path / "sky.toml"
    src.write_text(SINGLE.format(type="skyhook", keys="i_min_a = 0.4"))
    doc = export(src, tmp_path / "out", precision="float64", prefix="sky")
    assert doc["precision"] == "float64"
    header = (Path(tmp_path / "out") / "sky.h").read_text()
    assert "typedef double sky_real;" in header
    assert "SKY_I_MIN_A = 4.00000000000000022e-01;" in header


def test_a_tuned_weighted_lqr_exports_as_the_clipped_lqr_of_its_gain(lqr):
    """design.lqr.WeightedLQR (the tuning's form of the clipped LQR) exports as the
    ClippedLQR of its gain: the same C source as that ClippedLQR's, and a gain equal to
    scipy's design of the same weights to 1e-10 of its largest entry."""
    weights = {"body_acc": 1.0, "suspension_travel": 100.0, "tyre_load": 1e-6}
    w = weighted_lqr(QuarterCar(), CALIBRATED, weights=weights, force_weight=1e-8)
    c = w.clipped()
    assert isinstance(c, ClippedLQR)
    assert_allclose(c.gain, lqr.gain, rtol=0, atol=1e-10 * float(np.max(np.abs(lqr.gain))))
    src = quarter_car_program(w, "qc_lqr", "float64").source()
    assert "QC_LQR" in src
    assert src == quarter_car_program(c, "qc_lqr", "float64").source()


def test_a_table_with_from_gains_exports_the_merged_values(tmp_path):
    """A table that loads a gains.json (``from_gains``) exports the values the C holds:
    NAME.json's controller table carries the gains' values (and no ``from_gains``), the
    file it came from is recorded (``config.gains_file``), the C source equals the
    export of a table with those values written in, and re-exporting NAME.json needs
    the gains file no more (the same C after the file is gone)."""
    gains = tmp_path / "gains.json"
    values = {"weight_tyre_load_per_n2": 2.5e-6, "force_weight_per_n2": 3e-8}
    gains.write_text(json.dumps({"controller": "clipped_lqr", "values": values}))
    keys = "weight_suspension_travel_per_m2 = 100.0\n"
    src = tmp_path / "lqr.toml"
    src.write_text(SINGLE.format(type="clipped_lqr", keys=keys + f'from_gains = "{gains}"'))
    doc = export(src, tmp_path / "out", prefix="lqr")
    table = doc["config"]["controller"]
    assert "from_gains" not in table and doc["config"]["gains_file"] == str(gains)
    assert {k: table[k] for k in values} == values
    plain = tmp_path / "plain.toml"
    written = "".join(f"{k} = {v!r}\n" for k, v in values.items())
    plain.write_text(SINGLE.format(type="clipped_lqr", keys=keys + written))
    export(plain, tmp_path / "plain_out", prefix="lqr")
    c_source = (tmp_path / "out" / "lqr.c").read_text()
    assert c_source == (tmp_path / "plain_out" / "lqr.c").read_text()
    gains.unlink()
    again = export(tmp_path / "out" / "lqr.json", tmp_path / "again", prefix="lqr")
    assert (tmp_path / "again" / "lqr.c").read_text() == c_source
    assert again["gains"] == doc["gains"]
