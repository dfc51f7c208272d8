"""Time per control step of every controller of the control benchmark (a script).

Measured in one process on this machine, on the same closed loop (ISO 8608 class B,
calibrated G_d, 20 km/h; calibrated quarter car; the SUV on the same kind of road):

* rule controllers, the clipped LQR and the JAX twin of the QP-MPC inside the jitted
  loop: the in-loop cost per step, ``(t_controller - t_passive) / steps`` of a compiled
  run (median of repeats; the passive run is the baseline of the same process);
* solver-based controllers (QP-MPC on OSQP, DAQP and ProxQP; NMPC on CasADi) as the
  host loop calls them: median and p99 of the wall time of each ``step`` over a run;
* the QP solvers alone on the same condensed QPs (recorded along the run): the time of
  the solve call, warm-started, only the vectors updated, and the largest difference
  of each solution from OSQP's [kN];
* the JAX twin of the QP-MPC (``design.mpc.qp_mpc_jax``) inside a 256-run vmapped
  sweep (``run_batch``): wall time per run and control step against the passive batch
  of the same process, beside OSQP's time per step; and its largest command difference
  from the DAQP QP-MPC [A] on one run.

Targets (issue "design/", this machine): QP-MPC quarter car N = 20 median <= 80 us,
full vehicle N = 20 median <= 500 us, NMPC quarter car N = 20 median <= 5 ms; the
fastest small dense solver that agrees with OSQP to 1e-5: quarter car <= 25 us, full
vehicle <= 100 us.

Run: ``python benchmarks/bench_control.py [--duration 5] [--repeats 5] [--no-nmpc]``.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import jax
import numpy as np

import workbench
from design.lqr import clipped_lqr
from design.mpc import QP_SOLVERS, qp_mpc, qp_mpc_jax
from workbench.batch import run_batch
from workbench.controllers import SHADD, Passive, SkyHook
from workbench.full_vehicle import SUV_DEFAULT, FullVehicle
from workbench.host import simulate_host
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar
from workbench.roads import iso8608_white_noise, kmh_to_ms
from workbench.simulate import FullStateObserver, StateObs, simulate
from workbench.tracks import four_wheel_road, make_track

QC_W = {"body_acc": 1.0}
FV_W = {"body_acc": 1.0, "pitch_acc": 1.0, "roll_acc": 1.0}
TARGETS_US = {
    "qc_mpc": 80.0,
    "fv_mpc": 500.0,
    "qc_nmpc": 5000.0,
    "qc_dense_qp": 25.0,
    "fv_dense_qp": 100.0,
}


def _qc_road(duration: float):
    return iso8608_white_noise(
        jax.random.PRNGKey(100), CALIBRATED_GD, kmh_to_ms(20.0), duration + 0.2, 1 / 2000
    )


def _fv_road(duration: float):
    track = make_track("iso8608", road_class="B")
    return four_wheel_road(track, float(SUV_DEFAULT.wheelbase), 40.0, duration + 0.2, 5e-4, 100)


def _median_time(fn, repeats: int) -> float:
    fn()  # compile
    ts = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - start)
    return statistics.median(ts)


def in_loop(plant, params, controllers, road, duration, repeats, observer=None):
    """``{name: in-loop cost per step [us]}`` against the passive run."""
    n = round(duration * 400)

    def run(c, obs):
        return lambda: simulate(plant, params, c, road, duration, observer=obs).states

    base = _median_time(run(Passive(), None), repeats)
    out = {}
    for name, (c, obs) in controllers.items():
        out[name] = (_median_time(run(c, obs), repeats) - base) / n * 1e6
    return base / n * 1e6, out


def host(plant, params, ctrl, road, duration):
    run = simulate_host(plant, params, ctrl, road, duration, observer=FullStateObserver())
    t = run.step_time_s * 1e6
    return float(np.median(t)), float(np.percentile(t, 99)), run


def solver_table(plant, params, weights, road, duration, horizon=20):
    """Each solver alone on the QPs met along an OSQP run: median and p99 [us] and the
    largest difference from OSQP's solution [kN]."""
    ref = qp_mpc(plant, params, weights=weights, horizon=horizon)
    run = simulate_host(plant, params, ref, road, duration, observer=FullStateObserver())
    xs = np.asarray(run.trajectory.states)
    rs = np.asarray(jax.vmap(road)(run.trajectory.t))  # the road under the tyres
    out = {}
    sols = {}
    for solver in QP_SOLVERS:
        c = qp_mpc(plant, params, weights=weights, horizon=horizon, solver=solver)
        state = c.init(plant, params)
        ts, xsol = [], []
        for x, r in zip(xs, rs, strict=True):
            obs = StateObs(x, np.asarray(r))
            ctx = workbench.ControlContext(0.0, np.zeros((0,)))
            data = c.qp_data(state, obs, ctx)
            start = time.perf_counter()
            sol, _ = c.solve(state, data)
            ts.append(time.perf_counter() - start)
            state["u"] = sol if sol is not None else state["u"]
            xsol.append(np.full(data.q.size, np.nan) if sol is None else sol)
        sols[solver] = np.array(xsol)
        t = np.array(ts) * 1e6
        out[solver] = [float(np.median(t)), float(np.percentile(t, 99))]
    for solver in QP_SOLVERS:
        out[solver].append(float(np.nanmax(np.abs(sols[solver] - sols["osqp"]))))
    return out


def twin_sweep(plant, params, duration, runs, repeats, road):
    """The twin per run and step in a vmapped batch, OSQP per step, and the twin's
    command against the DAQP QP-MPC on ``road``."""
    steps = runs * round(duration * 400)
    roads = [
        iso8608_white_noise(
            jax.random.PRNGKey(1000 + i), CALIBRATED_GD, kmh_to_ms(20.0), duration + 0.2, 5e-4
        )
        for i in range(runs)
    ]
    twin = qp_mpc_jax(plant, params, weights=QC_W)

    def batch(c, obs):
        return lambda: (
            run_batch(
                plant, params, c, roads, duration_s=duration, observers=obs, keep_states=False
            ).commands
        )

    base = _median_time(batch(Passive(), None), repeats) / steps * 1e6
    t_twin = _median_time(batch(twin, FullStateObserver()), max(repeats // 2, 1)) / steps * 1e6
    osqp = host(plant, params, qp_mpc(plant, params, weights=QC_W), road, duration)[0]
    ref = host(plant, params, qp_mpc(plant, params, weights=QC_W, solver="daqp"), road, duration)
    mine = host(plant, params, twin, road, duration)[2]
    diff = np.max(np.abs(np.asarray(ref[2].trajectory.commands) - mine.trajectory.commands))
    print(f"passive batch: {base:.2f} us per run and step (plant + loop)")
    print(f"JAX twin: {t_twin:.1f} us per run and step (with the plant); OSQP host step "
          f"{osqp:.1f} us: OSQP / twin = {osqp / t_twin:.1f}x; fallbacks "
          f"{mine.stats['fallbacks']:g}; max |I_twin - I_daqp| {diff:.1e} A")  # fmt: skip


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=5.0, help="simulated seconds per run")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--no-nmpc", action="store_true")
    ap.add_argument("--runs", type=int, default=256, help="runs in the twin's vmapped sweep")
    args = ap.parse_args()
    dur = args.duration
    print(f"machine: {platform.machine()}, {platform.python_version()}, jax {jax.__version__}")
    qc, fv = QuarterCar(), FullVehicle(signal_set="metrics")
    road, froad = _qc_road(dur), _fv_road(dur)

    print("\n== rule controllers and clipped LQR in the jitted loop (quarter car) ==")
    lqr = clipped_lqr(qc, CALIBRATED, weights={"body_acc": 1.0, "suspension_travel": 1e4},
                      force_weight=1e-6)  # fmt: skip
    per, inc = in_loop(
        qc, CALIBRATED,
        {"sky-hook": (SkyHook(), None), "SH-ADD": (SHADD(), None),
         "clipped LQR": (lqr, FullStateObserver()),
         "QP-MPC twin": (qp_mpc_jax(qc, CALIBRATED, weights=QC_W), FullStateObserver())},
        road, dur, args.repeats,
    )  # fmt: skip
    print(f"passive loop: {per:.3f} us per control step (plant + loop)")
    for k, v in inc.items():
        print(f"{k:>14}: +{v:.3f} us per step in the loop")

    per, inc = in_loop(
        fv, SUV_DEFAULT,
        {"QP-MPC twin": (qp_mpc_jax(fv, SUV_DEFAULT, weights=FV_W), FullStateObserver())},
        froad, min(dur, 2.0), max(args.repeats // 2, 1),
    )  # fmt: skip
    print(f"full vehicle passive loop: {per:.3f} us per control step")
    print(f"full vehicle QP-MPC twin: +{inc['QP-MPC twin']:.1f} us per step in the loop "
          f"(target {TARGETS_US['fv_mpc']:g})")  # fmt: skip

    print("\n== QP-MPC (host loop), N = 20 ==")
    for solver in QP_SOLVERS:
        med, p99, _ = host(qc, CALIBRATED, qp_mpc(qc, CALIBRATED, weights=QC_W, solver=solver),
                           road, dur)  # fmt: skip
        flag = "ok" if med <= TARGETS_US["qc_mpc"] else "over target"
        print(f"quarter car {solver:>7}: median {med:8.1f} us  p99 {p99:8.1f} us  ({flag}, "
              f"target {TARGETS_US['qc_mpc']:g})")  # fmt: skip
    for solver in QP_SOLVERS:
        c = qp_mpc(fv, SUV_DEFAULT, weights=FV_W, solver=solver)
        med, p99, _ = host(fv, SUV_DEFAULT, c, froad, min(dur, 2.0))
        flag = "ok" if med <= TARGETS_US["fv_mpc"] else "over target"
        print(f"full vehicle {solver:>6}: median {med:8.1f} us  p99 {p99:8.1f} us  ({flag}, "
              f"target {TARGETS_US['fv_mpc']:g})")  # fmt: skip

    print("\n== QP solvers alone on the recorded condensed QPs (warm, vectors only) ==")
    for label, plant, params, w, rd, d, key in (
        ("quarter car", qc, CALIBRATED, QC_W, road, dur, "qc_dense_qp"),
        ("full vehicle", fv, SUV_DEFAULT, FV_W, froad, min(dur, 2.0), "fv_dense_qp"),
    ):
        table = solver_table(plant, params, w, rd, d)
        for solver, (med, p99, diff) in table.items():
            print(f"{label} {solver:>7}: median {med:7.1f} us  p99 {p99:7.1f} us  "
                  f"max |x - x_osqp| {diff:.2e} kN")  # fmt: skip
        agree = {s: v for s, v in table.items() if v[2] <= 1e-5}
        best = min(agree, key=lambda s: agree[s][0])
        print(f"  fastest agreeing with OSQP to 1e-5: {best} ({agree[best][0]:.1f} us; "
              f"target {TARGETS_US[key]:g} us; OSQP / {best} = "
              f"{table['osqp'][0] / agree[best][0]:.2f}x)")  # fmt: skip

    print(f"\n== JAX twin of the QP-MPC in a {args.runs}-run vmapped sweep (quarter car) ==")
    twin_sweep(qc, CALIBRATED, dur, args.runs, args.repeats, road)

    if not args.no_nmpc:
        from design.nmpc import nonlinear_mpc

        print("\n== NMPC on CasADi (host loop), quarter car N = 20 ==")
        for solver in ("ipopt", "sqpmethod"):
            c = nonlinear_mpc(qc, CALIBRATED, weights=QC_W, horizon=20, solver=solver)
            med, p99, run = host(qc, CALIBRATED, c, road, min(dur, 2.0))
            flag = "ok" if med <= TARGETS_US["qc_nmpc"] else "over target"
            fb = run.stats.get("fallbacks", 0)
            print(f"{solver:>10}: median {med / 1e3:7.2f} ms  p99 {p99 / 1e3:7.2f} ms  "
                  f"fallbacks {fb:g}  ({flag}, target 5 ms)")  # fmt: skip


if __name__ == "__main__":
    main()
