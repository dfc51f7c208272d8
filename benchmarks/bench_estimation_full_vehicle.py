"""Cost of the Kalman filter in the full-vehicle closed loop.

The same 20-s closed loop (sensors, estimator, combined controller, 400 Hz; RK4 at
2 kHz; ISO 8608 class B at 20 km/h) is timed with the paper's estimator
(:class:`workbench.sensors.PaperEstimator`) and with the Kalman filter
(:class:`estimation.full_vehicle_kf.KalmanObserver`), after JIT:

1. one run, median wall time of repeated calls;
2. a batch of ``--batch`` runs with ``vmap`` (different noise draws);
3. the one-off build of the filter (discretisation, DARE, gain table), which a batch
   or a sweep shares.

Prints the added time in % (target: at most 30 %). Run
``python benchmarks/bench_estimation_full_vehicle.py [--batch 64] [--repeats 9]`` from
the repository root.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

from estimation.full_vehicle_kf import KalmanObserver, full_vehicle_kalman  # noqa: E402
from workbench.attitude import MixedController  # noqa: E402
from workbench.full_vehicle import SECTION22_LINEAR, SUV_DEFAULT, FullVehicle  # noqa: E402
from workbench.sensors import (  # noqa: E402
    PaperEstimator,
    SensorObserver,
    SensorSpec,
    full_vehicle_loop,
)
from workbench.tracks import four_wheel_road, make_track  # noqa: E402

DURATION = 20.0
SPEED_KMH = 20.0


def _timed(fn, arg_fn, repeats):
    t0 = time.perf_counter()
    jax.block_until_ready(fn(arg_fn(0)))
    compile_s = time.perf_counter() - t0
    walls, cpus = [], []
    for i in range(repeats):
        a = arg_fn(i + 1)
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(fn(a))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return compile_s, statistics.median(walls), statistics.median(cpus)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--repeats", type=int, default=9)
    args = ap.parse_args()
    params = SUV_DEFAULT.with_damper(SECTION22_LINEAR)
    road = four_wheel_road(
        make_track("iso8608", road_class="B"),
        float(params.wheelbase),
        SPEED_KMH,
        DURATION,
        5e-4,
        seed=1,
    )
    ctrl = MixedController.for_vehicle(params)
    plant = FullVehicle.for_params(params, signal_set="metrics")
    spec = SensorSpec(acc_bias=0.03, imu_acc_bias=0.02)
    t0 = time.perf_counter()
    kalman = full_vehicle_kalman(params, spec, speed_kmh=SPEED_KMH, gain_schedule_s=DURATION)
    build_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    full_vehicle_kalman(params, spec, speed_kmh=SPEED_KMH, gain_schedule_s=DURATION)
    rebuild_s = time.perf_counter() - t0
    observers = {
        "paper estimator": SensorObserver(spec, PaperEstimator()),
        "Kalman filter": KalmanObserver(spec, kalman),
    }
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"jax {jax.__version__}, float64; {DURATION:g} s at 400 Hz, RK4 at 2 kHz, "
        f"combined controller, ISO B {SPEED_KMH:g} km/h"
    )
    single, batch = {}, {}
    for name, obs in observers.items():

        @jax.jit
        def run(key, obs=obs):
            traj = full_vehicle_loop(
                plant, params, ctrl, road, duration_s=DURATION, observer=obs, key=key
            )
            return traj.signals["body_acc"]

        @jax.jit
        def run_batch(keys, obs=obs):
            def one(k):
                traj = full_vehicle_loop(
                    plant, params, ctrl, road, duration_s=DURATION, observer=obs, key=k
                )
                return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))

            return jax.vmap(one)(keys)

        single[name] = _timed(run, jax.random.PRNGKey, args.repeats)
        batch[name] = _timed(
            run_batch,
            lambda i: jax.random.split(jax.random.PRNGKey(100 + i), args.batch),
            max(3, args.repeats // 3),
        )
        rms = float(np.sqrt(np.mean(np.asarray(run(jax.random.PRNGKey(0))) ** 2)))
        print(
            f"{name:16s} one run: {1e3 * single[name][1]:7.1f} ms wall, "
            f"{1e3 * single[name][2]:7.1f} ms CPU (compile {single[name][0]:.1f} s); "
            f"{args.batch} runs vmapped: {batch[name][1]:6.2f} s wall, {batch[name][2]:6.2f} s "
            f"CPU (compile {batch[name][0]:.1f} s); RMS body acc. {rms:.5f} m/s^2"
        )
    base, kal = "paper estimator", "Kalman filter"
    for label, d in (("one run", single), (f"{args.batch} runs", batch)):
        wall = 100.0 * (d[kal][1] / d[base][1] - 1.0)
        cpu = 100.0 * (d[kal][2] / d[base][2] - 1.0)
        print(f"added by the Kalman filter, {label}: {wall:+.1f} % wall, {cpu:+.1f} % CPU")
    print(
        f"filter build (discretisation, DARE, {round(DURATION * 400)}-step gain table): "
        f"{build_s:.2f} s first (with compile), {rebuild_s:.2f} s again"
    )


if __name__ == "__main__":
    main()
