"""Cost of the Kalman filter in the full-vehicle closed loop.

The same 20-s closed loop (combined controller, 400 Hz; RK4 at 2 kHz; ISO 8608 class
B at 20 km/h) is timed with three observers after JIT: the true states (no sensors),
the sensors with the paper's estimator (:class:`estimation.baseline.PaperEstimator`)
and the sensors with the Kalman filter
(:class:`estimation.full_vehicle_kf.KalmanObserver`):

1. one run: the observers take turns (``--rounds`` rounds of 3 calls each), so load
   on the machine hits all alike; median wall and CPU time;
2. a batch of ``--batch`` runs with ``vmap`` (different noise draws), also in turns;
3. the one-off build of the filter (discretisation, DARE, gain table), which a batch
   or a sweep shares.

Prints the time the Kalman filter adds in %, against the loop with the estimator it
replaces (the paper's, same sensors; target: at most 30 %) and against the true-state
loop (which simulates no sensors at all). Run
``python benchmarks/bench_estimation_full_vehicle.py [--batch 64] [--rounds 7]`` from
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

from estimation.baseline import PaperEstimator, SensorObserver  # noqa: E402
from estimation.full_vehicle_kf import KalmanObserver, full_vehicle_kalman  # noqa: E402
from workbench._xla_flags import small_loop_flag_status  # noqa: E402
from workbench.attitude import MixedController  # noqa: E402
from workbench.full_vehicle import (  # noqa: E402
    SECTION22_LINEAR,
    SUV_DEFAULT,
    FullVehicle,
)
from workbench.sensors import (  # noqa: E402
    SensorSpec,
)
from workbench.simulate import TrueStateObserver, closed_loop  # noqa: E402
from workbench.tracks import four_wheel_road, make_track  # noqa: E402

DURATION = 20.0
SPEED_KMH = 20.0


def _interleaved(fns: dict, arg_fn, rounds: int, per_round: int):
    """Compile time, then median wall and CPU time of each function, taking turns."""
    compile_s = {}
    for name, fn in fns.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn(arg_fn(0)))
        compile_s[name] = time.perf_counter() - t0
    walls = {name: [] for name in fns}
    cpus = {name: [] for name in fns}
    for r in range(rounds):
        for name, fn in fns.items():
            for i in range(per_round):
                a = arg_fn(1 + r * per_round + i)
                t0, c0 = time.perf_counter(), time.process_time()
                jax.block_until_ready(fn(a))
                walls[name].append(time.perf_counter() - t0)
                cpus[name].append(time.process_time() - c0)
    return {
        name: (compile_s[name], statistics.median(walls[name]), statistics.median(cpus[name]))
        for name in fns
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--batch", type=int, default=64)
    ap.add_argument("--rounds", type=int, default=7)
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
        "true states": TrueStateObserver(),
        "paper estimator": SensorObserver(spec, PaperEstimator()),
        "Kalman filter": KalmanObserver(spec, kalman),
    }
    print(
        f"# {platform.processor() or platform.machine()}, {os.cpu_count()} CPUs, "
        f"jax {jax.__version__}, float64, XLA small-loop threshold: "
        f"{small_loop_flag_status()}; {DURATION:g} s at 400 Hz, RK4 at 2 kHz, "
        f"combined controller, ISO B {SPEED_KMH:g} km/h"
    )

    def single(obs):
        @jax.jit
        def run(key):
            traj = closed_loop(
                plant, params, ctrl, road, duration_s=DURATION, observer=obs, key=key
            )
            return traj.signals["body_acc"]

        return run

    def batched(obs):
        @jax.jit
        def run(keys):
            def one(k):
                traj = closed_loop(
                    plant, params, ctrl, road, duration_s=DURATION, observer=obs, key=k
                )
                return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))

            return jax.vmap(one)(keys)

        return run

    singles = {name: single(obs) for name, obs in observers.items()}
    one = _interleaved(singles, jax.random.PRNGKey, args.rounds, 3)
    # the true-state loop does not depend on the key: a batch of it would be one run
    with_sensors = {name: obs for name, obs in observers.items() if name != "true states"}
    batch = _interleaved(
        {name: batched(obs) for name, obs in with_sensors.items()},
        lambda i: jax.random.split(jax.random.PRNGKey(100 + i), args.batch),
        max(3, args.rounds // 2),
        1,
    )
    for name in observers:
        rms = float(np.sqrt(np.mean(np.asarray(singles[name](jax.random.PRNGKey(0))) ** 2)))
        line = (
            f"{name:16s} one run: {1e3 * one[name][1]:7.1f} ms wall, "
            f"{1e3 * one[name][2]:7.1f} ms CPU (compile {one[name][0]:.1f} s); "
        )
        if name in batch:
            line += (
                f"{args.batch} runs vmapped: {batch[name][1]:6.2f} s wall, "
                f"{batch[name][2]:6.2f} s CPU (compile {batch[name][0]:.1f} s); "
            )
        print(line + f"RMS body acc. {rms:.5f} m/s^2")
    kal = "Kalman filter"
    for ref in ("paper estimator", "true states"):
        for label, d in (("one run", one), (f"{args.batch} runs", batch)):
            if ref not in d:
                continue
            wall = 100.0 * (d[kal][1] / d[ref][1] - 1.0)
            cpu = 100.0 * (d[kal][2] / d[ref][2] - 1.0)
            target = " (target <= 30 %)" if ref == "paper estimator" else ""
            print(
                f"added by the Kalman filter vs {ref}, {label}: {wall:+.1f} % wall, "
                f"{cpu:+.1f} % CPU{target}"
            )
    print(
        f"filter build (discretisation, DARE, {round(DURATION * 400)}-step gain table): "
        f"{build_s:.2f} s first (with compile), {rebuild_s:.2f} s again"
    )


if __name__ == "__main__":
    main()
