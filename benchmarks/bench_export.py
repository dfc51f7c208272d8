"""Time of one step of the exported C controllers (issue 13, Done-when 3).

The paper's full controller (item a: 8 accelerometers + IMU in, 4 currents out; the
mixed rule of section 3.4 behind the paper's estimator or the steady-state Kalman
filter) and the quarter-car sky-hook, compiled with ``gcc -std=c99 -O2`` (the export
tests' flags) in float32 and float64. Each build steps over 20 s of recorded inputs
(8000 samples, sensor noise of section 5.1 on the torture track's profile, from one
simulated closed loop) inside the compiled driver ``NAME_run``; the median over
``--repeats`` runs of the time per step is printed, with the object size (``size``:
text + data). Baseline in the same process: the JAX twin of the same controller,
jitted, one call per step (what the host loop pays), and its scan over the record
(per step). Target: at most 2 us per step of (a); the object of (a) with the Kalman
filter at most 8 kB (the paper's generated file: 13 kB). Item (d), the quarter car's
QP-MPC at horizon 20 on the plant state and road of a 20 s sky-hook run: the
self-contained C of ``design.export.qp_mpc`` (box QP by primal-dual active sets) in
float32 and float64, OSQP's generated solver behind our wrapper (float64), and the
Python ``QPMPC.step`` with OSQP and with DAQP (one call per step, median).

Run from the repository root: ``python benchmarks/bench_export.py``.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402

from design.export import (  # noqa: E402
    EstimatingController,
    MeasurementObserver,
    compile_program,
    full_vehicle_program,
    quarter_car_program,
    record_observations,
)
from design.export.harness import c_inputs  # noqa: E402
from estimation.baseline import PaperEstimator  # noqa: E402
from estimation.full_vehicle_kf import full_vehicle_kalman  # noqa: E402
from experiments.cli import parse_config  # noqa: E402
from experiments.plants import build_full_vehicle  # noqa: E402
from experiments.registry import load_kinds  # noqa: E402
from workbench.attitude import MixedController  # noqa: E402
from workbench.controllers import SkyHook  # noqa: E402
from workbench.full_vehicle import FullVehicle  # noqa: E402
from workbench.quarter_car import QuarterCarObs  # noqa: E402
from workbench.sensors import SensorSpec  # noqa: E402
from workbench.simulate import simulate  # noqa: E402
from workbench.tracks import four_wheel_road, make_track  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SPEED_KMH = 10.0
DURATION_S = 20.0


def _c_per_step(module, inputs: dict, repeats: int) -> float:
    """Median time of one C step [s] over ``repeats`` runs of the whole record."""
    n = len(next(iter(inputs.values())))
    inp = np.zeros(n, dtype=np.dtype(module.Input))
    for k, v in inputs.items():
        inp[k] = np.asarray(v, dtype=float).reshape(inp[k].shape)
    out = np.zeros(n, dtype=np.dtype(module.Output))
    times = []
    for _ in range(repeats):
        state = module.init()
        t0 = time.perf_counter()
        module.run_raw(state, n, inp, out)
        times.append((time.perf_counter() - t0) / n)
    return statistics.median(times)


def _jax_per_call(ctrl, veh, obs, n_calls: int = 2000) -> tuple[float, float]:
    """The JAX twin: median time of one jitted call [s] and of one scan step [s]."""
    step = jax.jit(lambda s, o: ctrl.step(s, o, None))
    state = ctrl.init(None, veh)
    one = jax.tree_util.tree_map(lambda v: v[0], obs)
    jax.block_until_ready(step(state, one))
    times = []
    for k in range(n_calls):
        o = jax.tree_util.tree_map(lambda v, k=k: v[k], obs)
        t0 = time.perf_counter()
        state, u = step(state, o)
        jax.block_until_ready(u)
        times.append(time.perf_counter() - t0)

    scan = jax.jit(
        lambda o: jax.lax.scan(lambda s, x: ctrl.step(s, x, None), ctrl.init(None, veh), o)
    )
    jax.block_until_ready(scan(obs))
    n = obs.lowpass.shape[0]
    t0 = time.perf_counter()
    jax.block_until_ready(scan(obs))
    return statistics.median(times), (time.perf_counter() - t0) / n


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeats", type=int, default=51, help="runs of the record per build")
    args = ap.parse_args()
    load_kinds()
    cfg, src = parse_config(ROOT / "experiments" / "road_torture_pits.toml")
    veh, _ = build_full_vehicle(cfg, src)
    plant = FullVehicle.for_params(veh, signal_set="full")
    law = MixedController.for_vehicle(
        veh, theta_threshold=np.radians(0.1), phi_threshold=np.radians(0.1)
    )
    road = four_wheel_road(
        make_track("torture_pits"), float(veh.wheelbase), SPEED_KMH, DURATION_S, 0.0005
    )
    observer = MeasurementObserver(SensorSpec(), PaperEstimator())
    twin = EstimatingController(PaperEstimator(), law)
    key = jax.random.PRNGKey(0)
    traj = simulate(plant, veh, twin, road, DURATION_S, observer=observer, key=key)
    obs = record_observations(plant, veh, observer, traj, road, key)
    n = obs.lowpass.shape[0]
    print(f"record: {n} steps at 400 Hz (torture track, {SPEED_KMH:g} km/h, sensor noise)")
    print(f"{'controller':44s} {'build':8s} {'us/step':>8s} {'text+data B':>12s}")
    kalman = full_vehicle_kalman(veh, SensorSpec(), speed_kmh=SPEED_KMH, gain_schedule_s=0.0)
    rows = [
        ("(a) mixed rule + paper estimator", PaperEstimator(), "lowpass"),
        ("(a) mixed rule + steady-state Kalman filter", kalman, "raw"),
    ]
    for label, est, measurement in rows:
        for precision in ("float32", "float64"):
            prog = full_vehicle_program(law, est, veh, "bench_fv", precision)
            module = compile_program(prog)
            per_step = _c_per_step(module, c_inputs("full_vehicle", obs, measurement), args.repeats)
            size = module.size()
            print(
                f"{label:44s} {precision:8s} {per_step * 1e6:8.3f} "
                f"{size['text'] + size['data']:12d}"
            )
        jax_call, jax_scan = _jax_per_call(
            EstimatingController(est, law, input=measurement), veh, obs
        )
        print(f"{'  JAX twin, one jitted call per step':44s} {'float64':8s} {jax_call * 1e6:8.3f}")
        print(f"{'  JAX twin, scan over the record':44s} {'float64':8s} {jax_scan * 1e6:8.3f}")
    # the quarter-car law on the left-front corner's true signals of the same run
    qc_obs = QuarterCarObs(
        v_s=np.asarray(traj.signals["sprung_vel"])[:, 0],
        v_u=np.asarray(traj.signals["wheel_vel"])[:, 0],
        a_s=np.asarray(traj.signals["sprung_acc"])[:, 0],
        x_rel=np.zeros(n),
    )
    for precision in ("float32", "float64"):
        module = compile_program(quarter_car_program(SkyHook(), "bench_qc", precision))
        per_step = _c_per_step(module, c_inputs("quarter_car", qc_obs), args.repeats)
        size = module.size()
        print(
            f"{'(b) quarter-car sky-hook':44s} {precision:8s} {per_step * 1e6:8.3f} "
            f"{size['text'] + size['data']:12d}"
        )
    # (d) the QP-MPC through OSQP's generated solver, on the quarter car's plant state
    # and road along a 20 s sky-hook run of the torture track's left track
    from design.export.mpc import compile_mpc
    from design.export.qp_mpc import qp_mpc_program
    from design.mpc import qp_mpc
    from workbench.quarter_car import CALIBRATED, QuarterCar
    from workbench.roads import SampledRoad
    from workbench.simulate import FullStateObserver

    qc = QuarterCar()
    pits = SampledRoad(np.asarray(road.values)[:, 0], 0.0005)
    qc_traj = simulate(qc, CALIBRATED, SkyHook(), pits, DURATION_S)
    qc_state = record_observations(qc, CALIBRATED, FullStateObserver(), qc_traj, pits)
    mpc = qp_mpc(
        qc, CALIBRATED, weights={"body_acc": 1.0}, force_weight=1e-7, horizon=20, solver="osqp"
    )
    inputs = {
        k: v for k, v in c_inputs("quarter_car", qc_state).items() if k in ("x_plant", "road_m")
    }
    for precision in ("float32", "float64"):
        module = compile_program(qp_mpc_program(mpc, "bench_qp", precision))
        per_step = _c_per_step(module, inputs, max(3, args.repeats // 5))
        out = module.run(inputs)
        size = module.size()
        print(
            f"{'(d) quarter-car QP-MPC N=20, C (PDAS)':44s} {precision:8s} "
            f"{per_step * 1e6:8.3f} {size['text'] + size['data']:12d} (mean PDAS iterations "
            f"{np.mean(out['iterations']):.2f}, fallbacks {np.sum(out['solved'] == 0)})"
        )
    module = compile_mpc(mpc, "bench_mpc")
    per_step = _c_per_step(module, inputs, max(3, args.repeats // 10))
    iters = module.run(inputs)["iterations"]
    print(
        f"{'(d) quarter-car QP-MPC N=20, OSQP generated':44s} {'float64':8s} "
        f"{per_step * 1e6:8.3f} {'':>12s} (median OSQP iterations {np.median(iters):.0f})"
    )
    obs = jax.tree_util.tree_map(np.asarray, qc_state)
    for solver, ctrl in (("osqp", mpc), ("daqp", dataclasses.replace(mpc, solver="daqp"))):
        state = ctrl.init(qc, CALIBRATED)
        times = []
        for k in range(obs.x.shape[0]):
            t0 = time.perf_counter()
            state, _ = ctrl.step(state, obs._replace(x=obs.x[k], road=obs.road[k]), None)
            times.append(time.perf_counter() - t0)
        py_step = statistics.median(times)
        label = f"  Python QPMPC step ({solver}), median"
        print(f"{label:44s} {'float64':8s} {py_step * 1e6:8.3f}")
    print("target: (a) at most 2 us per step; (a) with the Kalman filter at most 8192 B")


if __name__ == "__main__":
    main()
