"""The QP-MPC exported as self-contained C (issue 13, item d; design.export.qp_mpc).

Reference: :class:`design.mpc.QPMPC` with the DAQP solver (a dual active-set method:
the exact solution of the QP to rounding), stepped in Python on the same recorded
inputs, the quarter car's plant state and road along 20 s of sky-hook on an ISO 8608
class B road at 20 km/h and on the torture track's square pits at 10 km/h (the records
of tests/test_export_mpc.py). The C solves the same strictly convex QP by primal-dual
active sets (design.boxqp's method), so both give its unique solution: the float64
build to rounding. The current is ``I_GAIN * u_0 / span``; where the span (the force
the current can still change, in N) is tiny, the rounding of ``u_0`` [kN] is amplified
by ``I_GAIN / span`` (the test checks every step against that bound). A first move
at its bound gives exactly I_min or I_max: the C divides it by that bound, which is
the same number (the Python law divides by the span computed apart, equal to it in
exact arithmetic; in float32 the two roundings differed by 0.3 % at a span of 2.7 mN,
8.9e-3 A, before the C used the bound).
"""

from __future__ import annotations

import dataclasses
import json
import subprocess
from pathlib import Path

import jax
import numpy as np
import pytest

import workbench  # noqa: F401
from design.export import ExportError, compile_program, find_gcc
from design.export import harness as export_harness
from design.export.harness import CController, c_inputs
from design.export.qp_mpc import MAX_ITERATIONS, qp_mpc_program
from design.mpc import qp_mpc
from experiments.cli import main, parse_config
from experiments.config import validate
from experiments.controllers import controller_schema
from experiments.export import config_hash, controller_table, load_export
from experiments.plants import build_full_vehicle
from experiments.quarter_car import run_study
from experiments.registry import load_kinds
from tests.test_export_mpc import sky_hook_records
from workbench.attitude import CornerSkyHook
from workbench.full_vehicle import FullVehicle
from workbench.host import simulate_host, skyhook_fallback
from workbench.quarter_car import CALIBRATED, QuarterCar
from workbench.roads import SampledRoad
from workbench.simulate import FullStateObserver, simulate
from workbench.tracks import four_wheel_road, make_track

pytestmark = pytest.mark.skipif(
    find_gcc() is None, reason="gcc not found on PATH: the export tests compile the C with gcc"
)

DURATION_S = 20.0
TOL_CURRENT_A = {"float64": 1e-4, "float32": 1e-3}
# the first move [kN] against the exact solution: rounding of the QP's data (28 terms
# per entry of q) and of the solve (unit-diagonal Hessian, eigenvalues 0.81-3.0), on
# moves up to a few kN; measured at most 3.9e-14 kN (float64) and 3.9e-6 kN (float32)
# on these records
TOL_FORCE_KN = {"float64": 1e-12, "float32": 1e-5}


@pytest.fixture(scope="module")
def mpc():
    """The quarter car's QP-MPC (the control benchmark's weights, horizon 20, DAQP)."""
    return qp_mpc(
        QuarterCar(),
        CALIBRATED,
        weights={"body_acc": 1.0},
        force_weight=1e-7,
        horizon=20,
        solver="daqp",
    )


@pytest.fixture(scope="module")
def modules(mpc):
    return {p: compile_program(qp_mpc_program(mpc, f"qc_qp_{p[-2:]}", p)) for p in TOL_FORCE_KN}


@pytest.fixture(scope="module")
def records(mpc):
    """Plant state and road along 20 s of sky-hook per road, and the Python QP-MPC's
    currents and first moves replayed on them."""
    plant = QuarterCar()
    out = {}
    for name, obs in sky_hook_records(DURATION_S).items():
        k_n = obs.x.shape[0]
        state = mpc.init(plant, CALIBRATED)
        u_py, f_py = np.zeros(k_n), np.zeros(k_n)
        for k in range(k_n):  # the step reads the state and the road only
            state, u = mpc.step(state, obs._replace(x=obs.x[k], road=obs.road[k]), None)
            u_py[k], f_py[k] = float(u), state["u"][0]
        assert state["fallbacks"] == 0
        out[name] = {"obs": obs, "current_a": u_py, "force_kn": f_py}
    return out


@pytest.mark.parametrize("road", ["iso_b", "torture_pits"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_replay_matches_python(mpc, modules, records, precision, road):
    """Done-when 1 for (d): every step solved, the first move within rounding of the
    Python QP-MPC's, the current within 1e-4 A (float64) and 1e-3 A (float32) on every
    step, and each step's error within the force's rounding times ``I_GAIN / span``."""
    rec = records[road]
    n = rec["obs"].x.shape[0]
    assert n == round(DURATION_S * 400)
    out = modules[precision].run(c_inputs("quarter_car", rec["obs"]))
    assert out["solved"].all()
    assert out["iterations"].max() < MAX_ITERATIONS
    du = np.abs(out["force_kn"][:, 0] - rec["force_kn"])
    assert np.max(du) <= TOL_FORCE_KN[precision], np.max(du)
    err = np.abs(out["current_a"][:, 0] - rec["current_a"])
    span = np.abs(out["span_n"][:, 0])
    sens = float(mpc.model.i_gain[0]) / np.maximum(span, float(mpc.model.span_tol[0]))
    assert np.all(err <= TOL_FORCE_KN[precision] * sens + 1e-12)
    assert np.max(err) <= TOL_CURRENT_A[precision], (np.argmax(err), np.max(err))
    # a first move at its bound is that bound over itself: I_min or I_max to rounding
    ends = np.isin(rec["current_a"], (mpc.model.i_min[0], mpc.model.i_max[0]))
    # (measured: 65-71 % of the steps, error 0.0 in both builds; 1e-6 A is four float32
    # ulps of 3 A, where a separately rounded span gave 8.9e-3 A at 2.7 mN)
    assert np.mean(ends) > 0.5 and np.max(err[ends]) <= 1e-6, np.max(err[ends])
    print(road, precision, "max |du| kN", np.max(du), "max err A", np.max(err))
    assert np.ptp(rec["current_a"]) > 1.0  # the record exercises the current's range


def test_closed_loop_on_float32_c(mpc, modules, records):
    """Done-when 2 for (d): the float32 C in the host loop against the Python QP-MPC
    there, 2 s of the ISO B road: RMS and peak of body acceleration, suspension travel,
    tyre load and current within 0.5 %, no fallback."""
    road = SampledRoad(np.asarray(records["iso_b"]["obs"].road).reshape(-1), 1 / 400, extend=True)
    c_ctrl = CController(modules["float32"], "quarter_car")
    runs = {
        name: simulate_host(QuarterCar(), CALIBRATED, c, road, 2.0, observer=FullStateObserver())
        for name, c in (("c", c_ctrl), ("py", mpc))
    }
    assert runs["c"].stats["fallbacks"] == 0.0 and runs["py"].stats["fallbacks"] == 0.0
    sig = {n: r.trajectory.signals for n, r in runs.items()}
    assert np.sqrt(np.mean(np.asarray(sig["py"]["body_acc"]) ** 2)) > 0.1
    for key in ("body_acc", "suspension_travel", "tyre_load", "current"):
        for metric in (lambda v: np.sqrt(np.mean(v**2)), lambda v: np.max(np.abs(v))):
            ref = float(metric(np.asarray(sig["py"][key])))
            got = float(metric(np.asarray(sig["c"][key])))
            assert abs(got - ref) <= 5e-3 * ref, (key, got, ref)


def test_fallback_is_skyhook_and_counted(mpc, records):
    """With one set update per step, the steps whose sets still change fall back: the
    current is eq. (4) on the plant state (the Python QP-MPC's fallback law), the plan
    is kept and the state counts them."""
    module = compile_program(qp_mpc_program(mpc, "qc_qp_fb", "float64", max_iterations=1))
    obs = records["torture_pits"]["obs"]
    state = module.init()
    out = module.run(c_inputs("quarter_car", obs), state)
    failed = out["solved"] == 0
    assert 10 < failed.sum() < len(failed)
    assert state.fallbacks == failed.sum() and state.n_steps == len(failed)
    plant = QuarterCar()
    lim = (float(mpc.model.i_min[0]), float(mpc.model.i_max[0]))
    idx = np.flatnonzero(failed)
    sky = [
        np.ravel(skyhook_fallback(plant, CALIBRATED, obs.x[k], obs.road[k], *lim))[0] for k in idx
    ]
    np.testing.assert_array_equal(out["current_a"][idx, 0], np.asarray(sky))
    # a failed step keeps the previous step's plan (its first move reported again)
    k = idx[idx > 0]
    np.testing.assert_array_equal(out["force_kn"][k, 0], out["force_kn"][k - 1, 0])


def test_code_is_self_contained(modules, tmp_path):
    """C99 with <math.h> and <stdint.h> only, no dynamic memory, nothing in data or bss
    (the matrices are const, the warm start in the caller's state), the header usable
    from an interrupt."""
    for precision, m in modules.items():
        p = m.program.prefix
        src, hdr = ((m.folder / f"{p}{ext}").read_text() for ext in (".c", ".h"))
        includes = {line for line in (src + hdr).splitlines() if line.startswith("#include")}
        assert includes <= {"#include <math.h>", "#include <stdint.h>", f'#include "{p}.h"'}
        assert "malloc" not in src + hdr and "osqp" not in (src + hdr).lower()
        size = m.size()
        assert size["data"] == 0 and size["bss"] == 0, (precision, size)
        real = "float" if precision == "float32" else "double"
        assert f"typedef {real} {p}_real;" in hdr
    m = modules["float32"]
    (tmp_path / "isr.c").write_text(
        '#include "qc_qp_32.h"\n#include "qc_qp_32.h"\n'
        "static qc_qp_32_state state;\n"
        "void isr_400hz(const qc_qp_32_input *in, qc_qp_32_output *out);\n"
        "void isr_400hz(const qc_qp_32_input *in, qc_qp_32_output *out)\n{\n"
        "    qc_qp_32_step(&state, in, out);\n}\n"
    )
    res = subprocess.run(
        [find_gcc(), *export_harness.GCC_FLAGS, f"-I{m.folder}", "-c", "isr.c"],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        check=False,
    )
    assert res.returncode == 0, res.stderr


# -- the command, the JSON and the round trip -------------------------------------------
QC_CONFIG = """
kind = "quarter_car"
[road]
class = "B"
speed_kmh = 20.0
duration_s = 0.5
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
name = "mpc"
type = "qp_mpc"
weight_suspension_travel_per_m2 = 0.0
weight_tyre_load_per_n2 = 0.0
force_weight_per_n2 = 1e-7
horizon = 10
solver = "daqp"
"""


def test_command_exports_qp_mpc_and_round_trips(tmp_path):
    """``workbench export`` on a qp_mpc table: the three files with the provenance;
    NAME.json loads back as a controller config with the same metrics, exactly
    (Done-when 4); exporting the JSON again gives the same code."""
    cfg_path = tmp_path / "study.toml"
    cfg_path.write_text(QC_CONFIG)
    out = tmp_path / "out"
    assert main(["export", str(cfg_path), "--out", str(out), "--controller", "mpc"]) == 0
    assert sorted(p.name for p in out.iterdir()) == ["mpc.c", "mpc.h", "mpc.json"]
    doc = load_export(out / "mpc.json")
    assert doc["precision"] == "float32" and doc["rate_hz"] == 400.0
    assert doc["gains"]["law"] == "qp_mpc" and doc["gains"]["horizon"] == 10
    assert doc["limits"] == {"i_min_a": 0.0, "i_max_a": 3.0}
    prov = doc["provenance"]
    assert set(prov) >= {"git_commit", "config_hash", "source", "date", "metrics_at_tuning"}
    assert prov["config_hash"] == config_hash(doc["config"])
    header = (out / "mpc.h").read_text()
    assert prov["config_hash"] in header and prov["git_commit"] in header
    assert "static const mpc_real MPC_HESSIAN[10][10]" in header
    np.testing.assert_array_equal(
        np.asarray(doc["constants"]["HESSIAN"]).shape, (10, 10)
    )  # the header's data, as generated
    load_kinds()
    cfg, src = parse_config(cfg_path)
    table = validate(controller_table(doc), controller_schema(), "mpc.json", "controllers.")
    original = [c for c in cfg["controllers"] if c["name"] == "mpc"]
    m_orig, _ = run_study({**cfg, "controllers": original}, src)
    m_json, _ = run_study({**cfg, "controllers": [table]}, src)
    assert m_json == m_orig
    again = tmp_path / "again"
    assert main(["export", str(out / "mpc.json"), "--out", str(again)]) == 0
    assert (again / "mpc.c").read_text() == (out / "mpc.c").read_text()
    assert load_export(again / "mpc.json")["gains"] == doc["gains"]
    # an edited table is refused unless forced
    edited = json.loads((out / "mpc.json").read_text())
    edited["config"]["controller"]["horizon"] = 12
    bad = tmp_path / "edited.json"
    bad.write_text(json.dumps(edited))
    assert main(["export", str(bad), "--out", str(tmp_path / "edited_out")]) == 2
    assert not (tmp_path / "edited_out").exists()


def test_preview_is_refused_by_key(tmp_path, capsys):
    src = tmp_path / "law.toml"
    src.write_text('type = "qp_mpc"\nname = "law"\npreview = true\n')
    assert main(["export", str(src), "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "'controllers[0].preview' = True" in err, err
    assert sorted(p.name for p in Path(tmp_path).iterdir()) == ["law.toml"]


def _full_vehicle_mpc(track: str):
    """The road tests' SUV, 2 s of ``track`` at 10 km/h under its four wheels, and its
    QP-MPC (4 dampers, horizon 5, body, pitch and roll acceleration weighted, DAQP)."""
    load_kinds()
    cfg, src = parse_config(
        Path(__file__).resolve().parents[1] / "experiments/road_torture_pits.toml"
    )
    veh, _ = build_full_vehicle(cfg, src)
    plant = FullVehicle.for_params(veh)
    road = four_wheel_road(make_track(track), float(veh.wheelbase), 10.0, 2.0, 5e-4)
    weights = {"body_acc": 1.0, "pitch_acc": 1.0, "roll_acc": 1.0}
    ctrl = qp_mpc(plant, veh, weights=weights, force_weight=1e-7, horizon=5, solver="daqp")
    return plant, veh, road, ctrl


@pytest.mark.slow
def test_full_vehicle_replay_matches_python():
    """The full vehicle's QP-MPC (4 dampers, horizon 5, body, pitch and roll
    acceleration weighted) on 2 s of the plant state and road of corner sky-hook on the
    torture track at 10 km/h: every step solved, currents within 1e-4 A (float64) and
    1e-3 A (float32) of the Python QP-MPC (DAQP) on every step."""
    plant, veh, road, ctrl = _full_vehicle_mpc("torture_pits")
    traj = simulate(plant, veh, CornerSkyHook(), road, 2.0)
    obs = export_harness.record_observations(plant, veh, FullStateObserver(), traj, road)
    obs = jax.tree_util.tree_map(np.asarray, obs)
    state, u_py = ctrl.init(plant, veh), np.zeros((obs.x.shape[0], 4))
    for k in range(obs.x.shape[0]):
        state, u_py[k] = ctrl.step(state, obs._replace(x=obs.x[k], road=obs.road[k]), None)
    assert state["fallbacks"] == 0 and np.ptp(u_py) > 1.0
    for precision, tol in TOL_CURRENT_A.items():
        module = compile_program(qp_mpc_program(ctrl, f"fv_qp_{precision[-2:]}", precision))
        out = module.run(c_inputs("full_vehicle", obs))
        assert out["solved"].all()
        err = np.max(np.abs(out["current_a"] - u_py))
        assert err <= tol, (precision, err)


@pytest.mark.parametrize(
    ("track", "angles"),
    [("torture_pits", ("body_acc", "pitch_acc", "pitch")), ("opposite_sine", ("roll_acc", "roll"))],
)
def test_full_vehicle_closed_loop_on_float32_c(track, angles):
    """Done-when 2 for (d) on the full vehicle: the float32 C QP-MPC (4 dampers, horizon
    5) in the host loop against the Python QP-MPC (DAQP) there, 2 s of the track at its
    Table 5 speed (10 km/h): RMS and peak of the motions the track excites (the pits are
    symmetric, so they excite no roll; the opposite sine excites no heave or pitch),
    suspension travel, tyre load and current within 0.5 %, no fallback."""
    plant, veh, road, ctrl = _full_vehicle_mpc(track)
    module = compile_program(qp_mpc_program(ctrl, "fv_qp_32", "float32"))
    runs = {
        name: simulate_host(plant, veh, c, road, 2.0, observer=FullStateObserver())
        for name, c in (("c", CController(module, "full_vehicle")), ("py", ctrl))
    }
    assert runs["c"].stats["fallbacks"] == 0.0 and runs["py"].stats["fallbacks"] == 0.0
    sig = {n: r.trajectory.signals for n, r in runs.items()}
    assert np.ptp(np.asarray(sig["py"]["current"])) > 1.0  # the currents switch
    for key in (*angles, "suspension_travel", "tyre_load", "current"):
        for metric in (lambda v: np.sqrt(np.mean(v**2)), lambda v: np.max(np.abs(v))):
            ref = float(metric(np.asarray(sig["py"][key])))
            got = float(metric(np.asarray(sig["c"][key])))
            assert ref > 1e-3, (key, ref)  # excited (SI: m/s^2, rad, m, N, A), not rounding
            assert abs(got - ref) <= 5e-3 * ref, (key, got, ref)


def test_a_jax_solver_table_exports_the_same_qp_with_its_set_update_limit(tmp_path):
    """``solver = "jax"`` (the twin, design.boxqp) runs the method the C runs: the export
    is the DAQP table's code with the twin's limit of set updates in place of the C's
    default."""
    out = {}
    for solver, extra in (("daqp", ""), ("jax", "jax_set_updates = 7\n")):
        path = tmp_path / f"{solver}.toml"
        path.write_text(QC_CONFIG.replace('solver = "daqp"\n', f'solver = "{solver}"\n{extra}'))
        folder = tmp_path / f"out_{solver}"
        assert main(["export", str(path), "--out", str(folder), "--controller", "mpc"]) == 0
        out[solver] = (folder / "mpc.c").read_text()
    assert "MAX_ITERATIONS = 30 }" in out["daqp"] and "MAX_ITERATIONS = 7 }" in out["jax"]
    assert out["jax"].replace("MAX_ITERATIONS = 7 }", "MAX_ITERATIONS = 30 }") == out["daqp"]


def test_a_span_row_other_than_span_now_is_refused(mpc):
    """The C divides the first move by its bound, the first span row of ``[q; span] =
    G_C + G_Z z``; a model whose row is not ``f_span + j_span (x - x_eq)`` in kN (here
    its state columns scaled by 1 + 1e-9) is refused, naming the fields."""
    md = mpc.model
    g_z = md.g_z.copy()
    g_z[md.n_u, : md.x_eq.size] *= 1.0 + 1e-9
    bad = dataclasses.replace(mpc, model=dataclasses.replace(md, g_z=g_z))
    with pytest.raises(ExportError, match=r"QPMPC\.model\.g_z, g_c: the first move's span row"):
        qp_mpc_program(bad, "qc_bad", "float32")
    g_c = md.g_c.copy()
    g_c[md.n_u] += 1e-6
    bad = dataclasses.replace(mpc, model=dataclasses.replace(md, g_c=g_c))
    with pytest.raises(ExportError, match=r"QPMPC\.model\.g_z, g_c"):
        qp_mpc_program(bad, "qc_bad", "float32")
    assert qp_mpc_program(mpc, "qc_ok", "float32").prefix == "qc_ok"
