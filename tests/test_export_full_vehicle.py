"""The paper's full controller exported to C (issue 13, item a), against the JAX twin.

Reference: :class:`design.export.EstimatingController` (the workbench's
:class:`estimation.baseline.PaperEstimator` or the steady-state
:class:`estimation.full_vehicle_kf.FullVehicleKalman`, then
:class:`workbench.attitude.MixedController`), run in the same process on the same
recorded sensor data. The records are 20 s of the simulator's sensors (section 5.1,
with noise) on an ISO 8608 class B road at 40 km/h and on the torture track with square
pits at 10 km/h, from one batched closed loop of the paper's controller.
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import workbench  # noqa: F401
from design.export import (
    EstimatingController,
    MeasurementObserver,
    compile_program,
    find_gcc,
    full_vehicle_program,
    record_observations,
)
from design.export.harness import GCC_FLAGS, CController, c_inputs
from design.lqr import clipped_lqr
from design.semiactive import force_interval
from estimation.baseline import PaperEstimator
from estimation.full_vehicle_kf import full_vehicle_kalman
from experiments.cli import parse_config
from experiments.full_vehicle import trajectory_metrics
from experiments.plants import build_full_vehicle
from experiments.registry import load_kinds
from workbench.attitude import MixedController, attitude_active, attitude_demand
from workbench.batch import run_batch
from workbench.controllers import skyhook_on
from workbench.full_vehicle import FullVehicle
from workbench.host import simulate_host
from workbench.sensors import SensorSpec
from workbench.simulate import FullStateObserver
from workbench.tracks import four_wheel_road, make_track

pytestmark = pytest.mark.skipif(
    find_gcc() is None, reason="gcc not found on PATH: the export tests compile the C with gcc"
)

ROOT = Path(__file__).resolve().parents[1]
DURATION_S = 20.0
CLOSED_LOOP_S = 5.0
ROAD_DT_S = 0.0005
SPEEDS_KMH = {"iso_b": 40.0, "torture_pits": 10.0}
EPS32 = float(np.finfo(np.float32).eps)
TOL_CURRENT_A = {"float64": 1e-4, "float32": 1e-3}


@pytest.fixture(scope="module")
def setup():
    """The vehicle of the torture-track config, the paper's mixed rule, and the records."""
    load_kinds()
    cfg, src = parse_config(ROOT / "experiments" / "road_torture_pits.toml")
    veh, _ = build_full_vehicle(cfg, src)
    plant = FullVehicle.for_params(veh, signal_set="full")
    law = MixedController.for_vehicle(
        veh, theta_threshold=np.radians(0.1), phi_threshold=np.radians(0.1)
    )
    # one noise table for all runs (prepared observers keep theirs): a shorter run of
    # the host loop sees the first rows, the same noise as the first seconds here
    n_samples = round(DURATION_S * 400)
    observer = MeasurementObserver(SensorSpec(), PaperEstimator()).with_noise(
        jax.random.PRNGKey(11), n_samples
    )
    ctrl = EstimatingController(PaperEstimator(), law)
    wb = float(veh.wheelbase)
    roads = {
        "iso_b": four_wheel_road(
            make_track("iso8608", road_class="B"), wb, SPEEDS_KMH["iso_b"], DURATION_S, ROAD_DT_S
        ),
        "torture_pits": four_wheel_road(
            make_track("torture_pits"), wb, SPEEDS_KMH["torture_pits"], DURATION_S, ROAD_DT_S
        ),
    }
    keys = {name: jax.random.PRNGKey(7 + i) for i, name in enumerate(roads)}
    traj = run_batch(
        plant,
        veh,
        ctrl,
        list(roads.values()),
        duration_s=DURATION_S,
        observers=observer,
        keys=list(keys.values()),
    )
    runs = {}
    for i, name in enumerate(roads):
        one = jax.tree_util.tree_map(lambda v, i=i: v[i], traj)
        obs = record_observations(plant, veh, observer, one, roads[name], keys[name])
        runs[name] = {"traj": one, "obs": obs, "road": roads[name], "key": keys[name]}
    return {"veh": veh, "plant": plant, "law": law, "observer": observer, "runs": runs}


def _estimator(kind: str, veh, speed_kmh: float):
    if kind == "paper":
        return PaperEstimator()
    return full_vehicle_kalman(veh, SensorSpec(), speed_kmh=speed_kmh, gain_schedule_s=0.0)


def _jax_replay(ctrl: EstimatingController, veh, obs):
    """Currents and the estimate of the JAX twin over a record."""

    def body(state, ob):
        e_state, l_state = state
        e_state, est = ctrl.estimate(e_state, ob)
        l_state, u = ctrl.law.step(l_state, est, None)
        return (e_state, l_state), (u, est)

    _, (u, est) = jax.jit(lambda o: jax.lax.scan(body, ctrl.init(None, veh), o))(obs)
    return np.asarray(u), jax.tree_util.tree_map(np.asarray, est)


@pytest.fixture(scope="module")
def replays(setup):
    """Per (estimator, road): the JAX twin's output and the C outputs of both builds."""
    veh, law = setup["veh"], setup["law"]
    out = {}
    for est_kind in ("paper", "kalman"):
        for road, run in setup["runs"].items():
            est = _estimator(est_kind, veh, SPEEDS_KMH[road])
            measurement = "raw" if est_kind == "kalman" else "lowpass"
            twin = EstimatingController(est, law, input=measurement)
            u_ref, est_ref = _jax_replay(twin, veh, run["obs"])
            c_out = {}
            for precision in ("float64", "float32"):
                prog = full_vehicle_program(law, est, veh, f"fv_{est_kind}", precision)
                module = compile_program(prog)
                c_out[precision] = module.run(c_inputs("full_vehicle", run["obs"], measurement))
            out[(est_kind, road)] = {"u": u_ref, "est": est_ref, "c": c_out, "obs": run["obs"]}
    return out


def test_record_reproduces_the_closed_loop(setup):
    # The twin stepped on the recorded sensor data gives the run's own commands, so the
    # record is what the controller saw.
    for run in setup["runs"].values():
        ctrl = EstimatingController(PaperEstimator(), setup["law"])
        u, _ = _jax_replay(ctrl, setup["veh"], run["obs"])
        np.testing.assert_array_equal(u, np.asarray(run["traj"].commands))
        assert run["obs"].lowpass.shape == (round(DURATION_S * 400), 11)


def _decisions(est, law, theta, phi):
    a, b = (np.asarray(v) for v in law.geometry.levers())
    v_rel = est.v_s - est.v_u
    vertical = np.asarray(skyhook_on(est.v_s, v_rel))
    att = np.asarray(
        jax.vmap(lambda t, p, v: attitude_demand(t, p, v, a, b, eq7=law.eq7))(
            jnp.asarray(theta), jnp.asarray(phi), jnp.asarray(v_rel)
        )
    )
    active = np.asarray(
        attitude_active(theta, phi, float(law.theta_threshold), float(law.phi_threshold))
    )
    return vertical, att, active


@pytest.mark.parametrize("est_kind", ["paper", "kalman"])
@pytest.mark.parametrize("road", ["iso_b", "torture_pits"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_replay_matches_jax(replays, setup, est_kind, road, precision):
    r = replays[(est_kind, road)]
    c, est = r["c"][precision], r["est"]
    law = setup["law"]
    theta, phi = est.theta, est.phi
    vertical, att, active = _decisions(est, law, theta, phi)
    n = len(active)
    # the estimates: float64 to rounding; float32 within the error its integrator or
    # filter accumulates from float32 roundings (bounded below, measured here)
    scale = max(np.max(np.abs(est.v_s)), np.max(np.abs(est.v_u)))
    e_s = np.max(np.abs(c["v_s_m_per_s"] - est.v_s))
    e_u = np.max(np.abs(c["v_u_m_per_s"] - est.v_u))
    if precision == "float64":
        assert max(e_s, e_u) <= 1e-9 * scale
    else:
        # pole distance of the band-limited integrator 2 w_c / (2 f_s + w_c) = 1.6e-3: a
        # rounding per step is amplified by at most 1 / d = 640 per section
        assert max(e_s, e_u) <= 2 * 640 * 16 * EPS32 * scale
    # switching decisions: identical on at least 99.9 % of the steps
    same_v = c["vertical_on"].astype(bool) == vertical
    same_a = c["attitude_on"].astype(bool) == att
    same_act = c["attitude_active"].astype(bool) == active
    same_step = same_v.all(axis=1) & same_a.all(axis=1) & same_act
    assert same_step.mean() >= 0.999, (est_kind, road, precision, n - same_step.sum())
    # every differing decision is explained: its switching quantity lies within the
    # float32 deviation of the estimate (or one rounding of the angle) of its threshold
    v_rel = est.v_s - est.v_u
    e_rel = e_s + e_u
    k_v, j_v = np.nonzero(~same_v)
    q_v = np.abs(est.v_s * v_rel)[k_v, j_v]
    bound_v = (np.abs(v_rel) * e_s + np.abs(est.v_s) * e_rel + e_s * e_rel)[k_v, j_v]
    assert np.all(q_v <= bound_v + 4 * EPS32 * np.abs(est.v_s * v_rel)[k_v, j_v])
    k_a, j_a = np.nonzero(~same_a)
    # the attitude rule switches on the sign of v_rel and on the corner's angle terms
    a, b = (np.asarray(x) for x in law.geometry.levers())
    p, rr = np.outer(theta, a)[k_a, j_a], np.outer(phi, b)[k_a, j_a]
    near_v = np.abs(v_rel[k_a, j_a]) <= e_rel
    near_angle = np.minimum.reduce(
        [np.abs(p), np.abs(rr), np.abs(np.abs(p) - np.abs(rr))]
    ) <= 4 * EPS32 * (np.abs(p) + np.abs(rr))
    assert np.all(near_v | near_angle)
    k_act = np.nonzero(~same_act)[0]
    thr_t, thr_p = float(law.theta_threshold), float(law.phi_threshold)
    d_act = np.minimum(np.abs(np.abs(theta[k_act]) - thr_t), np.abs(np.abs(phi[k_act]) - thr_p))
    assert np.all(d_act <= 4 * EPS32 * max(thr_t, thr_p) + 2e-6)
    # currents: every step within the tolerance, except those whose decision differs
    err = np.abs(c["current_a"] - r["u"])
    ok = same_v & same_a & same_act[:, None]
    assert np.max(err[ok]) <= TOL_CURRENT_A[precision]
    if precision == "float64":
        assert same_step.all()


def test_kalman_object_size(setup):
    """Issue 13 Done-when 3: text + data of (a) with the Kalman filter <= 8 kB (float32)."""
    est = _estimator("kalman", setup["veh"], SPEEDS_KMH["torture_pits"])
    module = compile_program(full_vehicle_program(setup["law"], est, setup["veh"], "fv_kf"))
    size = module.size()
    assert size["data"] == 0 and size["bss"] == 0  # no mutable global state
    assert size["text"] + size["data"] <= 8 * 1024, size


@pytest.mark.slow
def test_closed_loop_on_c_reproduces_jax_metrics(setup):
    """Issue 13 Done-when 2: the float32 C in the host loop reproduces the JAX closed
    loop's metrics within 0.5 %: the torture track's first 5 s (the first pit pair and
    the entry into the second) against the same seconds of the JAX run of the record
    (a causal loop: its first 5 s are those of a 5 s run), the same sensor noise."""
    run = setup["runs"]["torture_pits"]
    prog = full_vehicle_program(setup["law"], PaperEstimator(), setup["veh"], "fv_loop")
    host = simulate_host(
        setup["plant"],
        setup["veh"],
        CController(compile_program(prog), "full_vehicle"),
        run["road"],
        CLOSED_LOOP_S,
        observer=setup["observer"],
        key=run["key"],
    )
    n = round(CLOSED_LOOP_S * 400)
    ref_sig = {k: np.asarray(v)[:n] for k, v in run["traj"].signals.items()}
    got_sig = {k: np.asarray(v) for k, v in host.trajectory.signals.items()}
    ref, got = trajectory_metrics(ref_sig), trajectory_metrics(got_sig)
    assert host.stats["steps"] == n
    assert ref["rms_body_acc"] > 0.1  # the pits excite the body
    for name, value in ref.items():
        if abs(value) > 1e-9:
            assert abs(got[name] - value) <= 5e-3 * abs(value), (name, got[name], value)
    print({k: (got[k], v) for k, v in ref.items()})


def test_cli_exports_the_paper_controller_with_the_kalman_filter(tmp_path):
    """`workbench export` of the torture-track config's combined controller: the files,
    the Kalman filter's matrices as const data, the object within 8 kB, and the same
    code again from the JSON."""
    from experiments.cli import main
    from experiments.export import load_export

    cfg = ROOT / "experiments" / "road_torture_pits.toml"
    out = tmp_path / "c"
    args = ["--controller", "combined", "--estimator", "kalman", "--prefix", "mixed_kf"]
    assert main(["export", str(cfg), "--out", str(out), *args]) == 0
    doc = load_export(out / "mixed_kf.json")
    assert doc["gains"]["law"] == "mixed" and doc["gains"]["estimator"] == "kalman"
    assert (doc["gains"]["rho"], doc["gains"]["mu"]) == (0.7, 0.1)
    assert np.shape(doc["constants"]["GAIN"]) == (29, 11)
    header = (out / "mixed_kf.h").read_text()
    assert "static const mixed_kf_real MIXED_KF_GAIN[29][11]" in header
    res = subprocess.run(
        [find_gcc(), *GCC_FLAGS, "-c", "mixed_kf.c"], cwd=out, capture_output=True, check=False
    )
    assert res.returncode == 0, res.stderr
    sizes = (
        subprocess.run(["size", "mixed_kf.o"], cwd=out, capture_output=True, text=True, check=True)
        .stdout.splitlines()[1]
        .split()
    )
    assert int(sizes[0]) + int(sizes[1]) <= 8 * 1024
    again = tmp_path / "again"
    assert main(["export", str(out / "mixed_kf.json"), "--out", str(again)]) == 0
    assert (again / "mixed_kf.c").read_text() == (out / "mixed_kf.c").read_text()


# -- (c) on the full vehicle: the clipped LQR on the plant state and the road -------------
LQR_WEIGHTS = {"body_acc": 1.0, "suspension_travel": 100.0, "tyre_load": 1e-6}


@pytest.fixture(scope="module")
def lqr_setup(setup):
    """The full vehicle's clipped LQR (the config type's default weights), the plant
    state and road along the recorded runs, and both builds compiled once."""
    veh = setup["veh"]
    lqr = clipped_lqr(FullVehicle.for_params(veh), veh, weights=LQR_WEIGHTS, force_weight=1e-8)
    states = {
        name: record_observations(
            setup["plant"], veh, FullStateObserver(), run["traj"], run["road"], run["key"]
        )
        for name, run in setup["runs"].items()
    }
    modules = {
        p: compile_program(full_vehicle_program(lqr, None, veh, f"fv_lqr_{p[-2:]}", p))
        for p in ("float64", "float32")
    }
    return {"lqr": lqr, "states": states, "modules": modules}


@pytest.mark.parametrize("road", ["iso_b", "torture_pits"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_clipped_lqr_replay_matches_jax(setup, lqr_setup, road, precision):
    """Issue 13 item c (full vehicle): decisions (inside, at a limit, flat) identical on
    99.9 % of the steps, each differing one within float32 rounding of a limit, and the
    currents within 1e-4 A (float64) / 1e-3 A (float32)."""
    lqr, obs = lqr_setup["lqr"], lqr_setup["states"][road]
    veh, plant = setup["veh"], lqr.plant
    u_ref = np.asarray(jax.vmap(lambda o: lqr.step((), o, None)[1])(obs), dtype=float)
    out = lqr_setup["modules"][precision].run(c_inputs("full_vehicle", obs))
    # the reference's decision: where the unclipped current falls against the limits
    x, road_m = np.asarray(obs.x), np.asarray(obs.road)
    xs = np.asarray(lqr.x_rest)[None, :] + road_m @ np.asarray(lqr.sens).T
    f_eq = np.asarray(jax.vmap(lambda v: plant.damper_force(v, veh))(xs))
    gain = np.asarray(lqr.gain)
    force = f_eq - (x[:, :14] - xs[:, :14]) @ gain.T
    fi = jax.vmap(lambda v: force_interval(plant, veh, v))(obs.x)
    f0, f1 = np.asarray(fi.at_i_min), np.asarray(fi.at_i_max)
    lo, hi = float(np.ravel(veh.damper.i_min)[0]), float(np.ravel(veh.damper.i_max)[0])
    slope = (f1 - f0) / (hi - lo)
    flat = np.abs(slope) <= 1e-12 * (1.0 + np.abs(f0))
    raw = lo + (force - f0) / np.where(flat, 1.0, slope)
    clip = np.where(flat, 3, np.where(raw < lo, 1, np.where(raw > hi, 2, 0)))
    np.testing.assert_allclose(np.where(flat, lo, np.clip(raw, lo, hi)), u_ref, atol=1e-9)
    same = out["clip"] == clip
    assert same.all(axis=1).mean() >= 0.999
    # a differing decision lies within float32 rounding of a limit: the force's terms
    # rounded, divided by the slope
    ag = np.abs(gain)
    terms = np.abs(f_eq) + np.abs(x[:, :14]) @ ag.T + np.abs(xs[:, :14]) @ ag.T
    bound = 32 * EPS32 * (terms + np.abs(f0) + np.abs(f1)) / np.abs(np.where(flat, 1.0, slope))
    dist = np.minimum(np.abs(raw - lo), np.abs(raw - hi))
    assert np.all(dist[~same] <= bound[~same])
    if precision == "float64":
        assert same.all()
    assert np.max(np.abs(out["current_a"] - u_ref)[same]) <= TOL_CURRENT_A[precision]
    assert np.bincount(clip.ravel(), minlength=3)[:3].min() > 100  # inside, both limits


def test_clipped_lqr_closed_loop_on_c(setup, lqr_setup):
    """Issue 13 Done-when 2 for (c) on the full vehicle: the float32 C in the host loop
    against the JAX law there, 1 s of the ISO B road at 40 km/h, metrics within 0.5 %."""
    run = setup["runs"]["iso_b"]
    module = lqr_setup["modules"]["float32"]
    runs = {
        name: simulate_host(
            setup["plant"], setup["veh"], ctrl, run["road"], 1.0, observer=FullStateObserver()
        ).trajectory
        for name, ctrl in (
            ("c", CController(module, "full_vehicle")),
            ("jax", lqr_setup["lqr"]),
        )
    }
    ref = trajectory_metrics({k: np.asarray(v) for k, v in runs["jax"].signals.items()})
    got = trajectory_metrics({k: np.asarray(v) for k, v in runs["c"].signals.items()})
    assert ref["rms_body_acc"] > 0.1
    for name, value in ref.items():
        if abs(value) > 1e-9:
            assert abs(got[name] - value) <= 5e-3 * abs(value), (name, got[name], value)
