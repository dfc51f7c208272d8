"""Closed-loop simulation time with and without the quarter-car estimators.

Sky-hook on the calibrated quarter car, ISO 8608 road (calibrated G_d) at 20 km/h,
20 s at 400 Hz with 5 RK4 substeps, one jitted run per observer after a warm-up
compile; runs are interleaved and the best CPU time of ``--repeats`` is reported
(on a shared machine the load drifts; interleaving exposes every observer to it).
Target of the estimation issue: the Kalman estimator adds at most 30 % to the
closed-loop time.

Run from the repository root: ``python benchmarks/bench_estimation.py``.
"""

from __future__ import annotations

import argparse
import time

import jax

jax.config.update("jax_enable_x64", True)

import equinox as eqx  # noqa: E402
import jax.numpy as jnp  # noqa: E402

from estimation.baseline import QuarterCarBaseline  # noqa: E402
from estimation.kalman_qc import quarter_car_kalman  # noqa: E402
from workbench.controllers import SkyHook  # noqa: E402
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar  # noqa: E402
from workbench.roads import iso8608_white_noise  # noqa: E402
from workbench.sensors import QuarterCarSensors  # noqa: E402
from workbench.simulate import closed_loop  # noqa: E402


@eqx.filter_jit
def _run(params, controller, road, observer, key, n_steps):
    return closed_loop(
        QuarterCar(),
        params,
        controller,
        road,
        duration_s=n_steps / 400.0,
        observer=observer,
        key=key,
    ).states


def best_times(observers: dict, road, n_steps: int, repeats: int) -> dict[str, float]:
    """Best CPU time [s] of each observer's run; runs interleaved so load drifts hit all."""
    params = jax.tree_util.tree_map(jnp.asarray, CALIBRATED)
    ctrl = jax.tree_util.tree_map(jnp.asarray, SkyHook())
    key = jax.random.PRNGKey(1)
    for ob in observers.values():
        _run(params, ctrl, road, ob, key, n_steps).block_until_ready()  # compile
    times: dict[str, list[float]] = {name: [] for name in observers}
    for _ in range(repeats):
        for name, ob in observers.items():
            t0 = time.process_time()
            _run(params, ctrl, road, ob, key, n_steps).block_until_ready()
            times[name].append(time.process_time() - t0)
    return {name: min(ts) for name, ts in times.items()}


def best_time(observer, road, n_steps: int, repeats: int) -> float:
    """Best CPU time [s] of one observer's run."""
    return best_times({"x": observer}, road, n_steps, repeats)["x"]


def main(argv: list[str] | None = None) -> dict[str, float]:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated time [s]")
    ap.add_argument("--repeats", type=int, default=15)
    args = ap.parse_args(argv)
    speed = 20.0 / 3.6
    road = iso8608_white_noise(
        jax.random.PRNGKey(0), CALIBRATED_GD, speed, args.duration + 0.01, 1.0 / 2000.0
    )
    n_steps = round(args.duration * 400.0)
    sensors = QuarterCarSensors()
    observers = {
        "true states": None,
        "baseline": QuarterCarBaseline.build(sensors),
        "kalman": quarter_car_kalman(CALIBRATED, sensors, road_gd=CALIBRATED_GD, speed=speed),
        "kalman (full covariance)": quarter_car_kalman(
            CALIBRATED, sensors, road_gd=CALIBRATED_GD, speed=speed, mode="full"
        ),
    }
    times = best_times(observers, road, n_steps, args.repeats)
    ref = times["true states"]
    print(
        f"quarter car, sky-hook, {args.duration:g} s at 400 Hz, best CPU time of "
        f"{args.repeats} interleaved runs"
    )
    for name, t in times.items():
        print(f"  {name:28s} {t * 1e3:8.1f} ms   x{t / ref:5.2f}   (+{(t / ref - 1) * 100:5.1f} %)")
    print(
        f"Kalman adds {(times['kalman'] / times['baseline'] - 1) * 100:+.1f} % to the loop with "
        "the paper's baseline estimator it replaces (same sensors; target <= 30 %), "
        f"{(times['kalman'] / ref - 1) * 100:+.1f} % to the true-state loop (no sensors)"
    )
    return times


if __name__ == "__main__":
    main()
