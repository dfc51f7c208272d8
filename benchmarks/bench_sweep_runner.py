"""Timing of the batched runner on 1024 quarter-car runs, and float32 against float64.

Case (as ``bench_quarter_car.py``): sky-hook (eq. 4), ISO 8608 class B road at 20 km/h
sampled at 2 kHz, one road seed per run, 20 s, 400 Hz control with zero-order hold,
5 RK4 substeps per period (2 kHz), Table 1 damper with the corrected sign of A,
section 4.1 masses with k_s and k_t swapped.

Measured in one process, after compilation, each case the median of ``--repeats``
interleaved calls (``block_until_ready``):

* ``run_batch`` with a list of 1024 roads (stacked in the call), default chunking: the
  target's case,
* ``run_batch`` as a sweep calls it (``experiments.sweep``): the roads already stacked
  (``Batched``), the parameters and the controller as arrays (traced, so the Bouc-Wen
  power's branch is not folded away), no states kept,
* ``run_batch`` with ``chunk_size=0`` (one ``vmap`` over all 1024 runs),
* the loop as ``run_batch`` ran it before chunking and the split state: one ``jax.vmap``
  of ``closed_loop`` with the state carried as one array, with the same outputs and
  divergence check,
* a plain ``lax.scan`` reference: the quarter car, the damper and sky-hook written out in
  ``jax.numpy`` (no plant, observer or controller objects), one ``vmap`` over the runs,
* one run through ``simulate`` (per-run time of an unbatched loop).

The floating-point operations per run are counted by XLA's cost analysis of one RK4
step and of the rest of one control period (road samples, the observer's derivative,
the controller), without a loop; the CPU limit is the float64 FMA peak of the cores
(``--flop-per-cycle`` per core, 16 for two 256-bit FMA units).

``--float32`` adds the accuracy check: ``--seeds`` runs in float64 and, in a second
process with 64-bit JAX off, in float32; the relative change of each metric against the
seed-to-seed standard error, and the time of both. It also times the ``--batch`` runs
through ``run_batch`` in float32 (a second process with 64-bit JAX off, the same roads,
``--keep-freed-memory`` passed on), the median of ``--repeats`` calls against the same
target, and compares their metrics with this process's float64 runs.

Run: ``python benchmarks/bench_sweep_runner.py [--batch 1024] [--repeats 3] [--float32]``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import workbench._xla_flags  # noqa: F401  (before any JAX computation: sets the XLA flag)
from workbench._xla_flags import small_loop_flag_status
from workbench.batch import Batched, auto_chunk_size, run_batch
from workbench.controllers import SkyHook
from workbench.damper import TABLE1_CORRECTED
from workbench.quarter_car import SECTION41_SWAPPED, QuarterCar
from workbench.roads import SampledRoad, iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.simulate import (
    ControlContext,
    closed_loop,
    first_bad_step,
    numbers_as_arrays,
    rk4_step,
    road_reference,
    simulate,
    stage_times,
    state_limits,
)

DURATION = 20.0  # s
CONTROL_HZ = 400.0
INTEGRATION_HZ = 2000.0
N_SUBSTEPS = round(INTEGRATION_HZ / CONTROL_HZ)
N_STEPS = round(DURATION * CONTROL_HZ)
DT_ROAD = 1.0 / 2000.0  # s
SPEED = kmh_to_ms(20.0)
PARAMS = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
PLANT = QuarterCar()
CONTROLLER = SkyHook()
TARGET_S = 1.5  # 1024 runs through run_batch (issue 14, Done-when 4(a))
LAM, COS_BETA = float(PARAMS.lam), float(jnp.cos(PARAMS.beta))
METRICS = ("rms_body_acc", "rms_tyre_load", "rms_suspension_travel", "max_suspension_travel")


def _road(key):
    return iso8608_white_noise(key, iso8608_gd("B"), SPEED, DURATION, DT_ROAD)


BATCH_SEED = 1  # the road key of the --batch runs (both precisions)


def _roads(n: int, seed: int = BATCH_SEED):
    return [_road(k) for k in jax.random.split(jax.random.PRNGKey(seed), n)]


def _load() -> str:
    return "load average {:.2f} {:.2f} {:.2f}".format(*os.getloadavg())


def metrics(signals) -> dict[str, np.ndarray]:
    """Per-run metrics [SI] from the batched signals ``(runs, steps)``."""
    acc, tyre = np.asarray(signals["body_acc"]), np.asarray(signals["tyre_load"])
    travel = np.asarray(signals["suspension_travel"])

    def rms(v):
        return np.sqrt(np.mean(np.asarray(v, dtype=float) ** 2, axis=1))

    return {
        "rms_body_acc": rms(acc),
        "rms_tyre_load": rms(tyre),
        "rms_suspension_travel": rms(travel),
        "max_suspension_travel": np.max(np.abs(travel), axis=1),
    }


@jax.jit
def _before(values, params):
    """run_batch's loop before chunking and the split state: one vmap, the parameters
    traced (as run_batch passes them), the same outputs and divergence check."""

    def one(v):
        road = SampledRoad(v, DT_ROAD)
        traj = closed_loop(PLANT, params, CONTROLLER, road, duration_s=DURATION)
        ref = road_reference(PLANT, params, road, traj.t)
        return traj, first_bad_step(traj, state_limits(PLANT), ref)

    return jax.vmap(one)(values)


def _plain_rhs(x, u, r):
    """The quarter car of eq. (9) with the Bouc-Wen damper (n = 1) in plain jax.numpy."""
    d, p = PARAMS.damper, PARAMS
    lam, cb = LAM, COS_BETA
    z_s, z_u, v_s, v_u, z, i = x
    v = v_s - v_u
    f = (d.c1 * i + d.c0) * v + (d.k1 * i + d.k0) * (z_s - z_u) + d.alpha * z
    f_d = (p.k_s * (z_u - z_s) - f) / cb
    a_s = lam * f_d / p.m_s
    a_u = (-lam * f_d + p.k_t * (r - z_u)) / p.m_u
    zdot = -d.gamma * jnp.abs(v) * z - d.zeta * v * jnp.abs(z) + d.A * v
    idot = (jnp.clip(u, d.i_min, d.i_max) - i) / d.tau_coil
    return jnp.stack([v_s, v_u, a_s, a_u, zdot, idot])


@jax.jit
def _plain_scan(values):
    """Plain lax.scan reference: sky-hook, RK4, road interpolated in the loop."""
    dt, h = 1.0 / CONTROL_HZ, 1.0 / INTEGRATION_HZ

    def one(v):
        def road(t):
            s = t / DT_ROAD
            i = jnp.clip(jnp.floor(s).astype(jnp.int32), 0, v.shape[0] - 2)
            return v[i] + (v[i + 1] - v[i]) * jnp.clip(s - i, 0.0, 1.0)

        def period(x, k):
            on = x[2] * (x[2] - x[3]) >= 0.0
            u = jnp.where(on, CONTROLLER.i_max, CONTROLLER.i_min)

            def sub(xj, j):
                t = k * dt + j * h
                return rk4_step(
                    lambda x_, u_, r_, _: _plain_rhs(x_, u_, r_), xj, u, road, None, t, h
                ), None

            xn, _ = jax.lax.scan(sub, x, jnp.arange(N_SUBSTEPS))
            return xn, x

        x0 = jnp.zeros(6).at[0].set(v[0]).at[1].set(v[0]).at[5].set(PARAMS.damper.i_min)
        _, xs = jax.lax.scan(period, x0, jnp.arange(N_STEPS))
        return xs

    return jax.vmap(one)(values)


def flops_per_run() -> tuple[float, float, float]:
    """(per RK4 step, rest of a control period, per run) floating-point operations,
    from XLA's cost analysis of loop-free functions."""
    x = PLANT.initial_state(PARAMS) + 1e-3
    road = _road(jax.random.PRNGKey(0))

    def step(x, u, t):
        return rk4_step(PLANT.rhs, x, u, road, PARAMS, t, 1.0 / INTEGRATION_HZ)

    def rest(x, u, t):
        rs = jax.vmap(jax.vmap(road))(stage_times(t, 1.0 / CONTROL_HZ, N_SUBSTEPS))
        xdot = PLANT.rhs(x, u, rs[0, 0], PARAMS)
        obs = PLANT.observe(x, xdot, rs[0, 0], PARAMS)
        _, cmd = CONTROLLER.step(None, obs, ControlContext(t, jnp.zeros((0,))))
        return cmd, rs

    def count(f):
        cost = jax.jit(f).lower(x, jnp.asarray(1.0), jnp.asarray(0.1)).compile().cost_analysis()
        cost = cost[0] if isinstance(cost, list | tuple) else cost
        return float(cost["flops"])

    f_step, f_rest = count(step), count(rest)
    return f_step, f_rest, N_STEPS * (N_SUBSTEPS * f_step + f_rest)


def _cpu_ghz() -> float:
    try:
        with open("/proc/cpuinfo") as f:
            mhz = [float(line.split(":")[1]) for line in f if line.startswith("cpu MHz")]
        return max(mhz) / 1e3
    except (OSError, ValueError):
        return float("nan")


def _timed(cases: dict, repeats: int) -> dict[str, float]:
    """Median wall time [s] per case, the cases interleaved."""
    times: dict[str, list[float]] = {k: [] for k in cases}
    for _ in range(repeats):
        for name, fn in cases.items():
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            times[name].append(time.perf_counter() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def _float_child(n_seeds: int, seed: int, repeats: int) -> None:
    """Child process: run the seeds (in the precision set by the environment), print JSON."""
    # The same roads in both precisions: drawn in float64 (the PRNG stream depends on it).
    values = [np.asarray(r.values) for r in _roads(n_seeds, seed=seed)]
    if os.environ.get("BENCH_FLOAT32") == "1":
        jax.config.update("jax_enable_x64", False)
    roads = [SampledRoad(jnp.asarray(v), DT_ROAD) for v in values]
    run = lambda: run_batch(PLANT, PARAMS, CONTROLLER, roads, duration_s=DURATION)  # noqa: E731
    traj = jax.block_until_ready(run())
    out = {k: v.tolist() for k, v in metrics(traj.signals).items()}
    out["dtype"] = str(traj.states.dtype)
    del traj  # as in the parent: the first call's outputs are not held through the timing
    out["time_s"] = _timed({"run": run}, repeats)["run"]
    print(json.dumps(out))


def _rel_sem(a) -> float:
    """Relative standard error of the mean of ``a``."""
    a = np.asarray(a)
    return float(np.std(a, ddof=1) / np.sqrt(a.size) / np.mean(a))


def _child(n_seeds: int, seed: int, float32: bool, repeats: int, keep: bool) -> dict:
    env = dict(os.environ, BENCH_FLOAT32="1" if float32 else "0")
    cmd = [sys.executable, __file__, "--float-child", str(n_seeds), "--float-seed", str(seed)]
    cmd += ["--repeats", str(repeats)] + (["--keep-freed-memory"] if keep else [])
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    return json.loads(out.strip().splitlines()[-1])


def float32_batch(n: int, m_f64: dict, repeats: int, keep: bool) -> None:
    """The ``n`` runs of the target through ``run_batch`` in float32 (a child process,
    the roads of this one), against this process's float64 metrics."""
    f32 = _child(n, BATCH_SEED, True, repeats, keep)
    t = f32["time_s"]
    rel = {k: np.abs(np.asarray(f32[k]) - m_f64[k]) / np.abs(m_f64[k]) for k in METRICS}
    print(f"\n## {n} runs through run_batch in float32 (64-bit JAX off, {_load()})\n")
    print(f"dtype of the states: {f32['dtype']}")
    print(
        f"target: {n} runs through run_batch <= {TARGET_S} s in float32: "
        f"{'PASS' if t <= TARGET_S else 'FAIL'} ({t:.3f} s, median of {repeats})"
    )
    print("relative change of each run's metric against float64:")
    for k, r in rel.items():
        # the same metric's mean over the runs, and its relative standard error
        sem = _rel_sem(m_f64[k])
        mean_rel = abs(float(np.mean(np.asarray(f32[k])) / np.mean(m_f64[k]) - 1.0))
        print(
            f"  {k:24s} median {np.median(r):.1e}, 99th percentile {np.quantile(r, 0.99):.1e}, "
            f"largest {np.max(r):.1e} (run {int(np.argmax(r))}); of the {n}-run mean "
            f"{mean_rel:.1e} against its relative standard error {sem:.1e}"
        )


def float32_check(n_seeds: int) -> None:
    res = {name: _child(n_seeds, 7, name == "float32", 3, False) for name in ("float64", "float32")}
    f64, f32 = res["float64"], res["float32"]
    print(f"\n## float32 against float64 ({n_seeds} road seeds, {_load()})\n")
    print(f"dtypes of the states: {f64['dtype']}, {f32['dtype']}")
    print(
        f"| {'metric':24s} | {'mean (f64)':>11s} | {'max rel. change':>15s} | "
        f"{'rel. std. error':>15s} | {'ratio':>7s} |"
    )
    print(f"|{'-' * 26}|{'-' * 13}|{'-' * 17}|{'-' * 17}|{'-' * 9}|")
    for k in METRICS:
        a, b = np.asarray(f64[k]), np.asarray(f32[k])
        rel = float(np.max(np.abs(b - a) / np.abs(a)))
        sem = _rel_sem(a)
        print(f"| {k:24s} | {np.mean(a):11.5g} | {rel:15.2e} | {sem:15.2e} | {rel / sem:7.1e} |")
    print(
        f"\ntime for {n_seeds} runs: float64 {f64['time_s']:.3f} s, float32 "
        f"{f32['time_s']:.3f} s (float64 / float32 = {f64['time_s'] / f32['time_s']:.2f}x)"
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--flop-per-cycle", type=float, default=16.0, help="float64, per core")
    ap.add_argument("--float32", action="store_true", help="also compare float32 and float64")
    ap.add_argument("--seeds", type=int, default=64, help="road seeds of the float32 check")
    ap.add_argument("--float-child", type=int, default=0, help=argparse.SUPPRESS)
    ap.add_argument("--float-seed", type=int, default=7, help=argparse.SUPPRESS)
    ap.add_argument(
        "--keep-freed-memory",
        action="store_true",
        help="keep freed memory mapped (workbench.batch.keep_freed_memory, as the CLI does)",
    )
    args = ap.parse_args()
    sys.stdout.reconfigure(line_buffering=True)
    if args.keep_freed_memory:
        from workbench.batch import keep_freed_memory

        print(f"# keep_freed_memory(): {keep_freed_memory()}")
    if args.float_child:
        _float_child(args.float_child, args.float_seed, args.repeats)
        return

    n = args.batch
    print(
        f"# batched-runner benchmark: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, {_load()}"
    )
    print(f"# jax {jax.__version__}; XLA small-loop threshold {small_loop_flag_status()}")
    roads = _roads(n)
    values = jax.block_until_ready(jnp.stack([r.values for r in roads]))

    def batch(chunk=None):
        return run_batch(PLANT, PARAMS, CONTROLLER, roads, duration_s=DURATION, chunk_size=chunk)

    stacked = Batched(SampledRoad(values, DT_ROAD), 0)
    p_arr, c_arr = numbers_as_arrays(PARAMS), numbers_as_arrays(CONTROLLER)

    def as_sweep():
        return run_batch(PLANT, p_arr, c_arr, stacked, duration_s=DURATION, keep_states=False)

    cases = {
        "run_batch (default chunks)": batch,
        "run_batch as a sweep calls it": as_sweep,
        "run_batch, chunk_size=0 (one vmap)": lambda: batch(0),
        "before: one vmap, state as one array": lambda: _before(values, PARAMS),
        "plain lax.scan reference (vmap)": lambda: _plain_scan(values),
    }
    first = {}
    for name, fn in cases.items():
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        first[name] = time.perf_counter() - t0
    med = _timed(cases, args.repeats)
    single = lambda: simulate(PLANT, PARAMS, CONTROLLER, roads[0], DURATION)  # noqa: E731
    jax.block_until_ready(single())
    single_s = _timed({"s": single}, 10 * args.repeats)["s"]

    new, old = batch(), _before(values, PARAMS)[0]
    m_new, m_old = metrics(new.signals), metrics(old.signals)
    change = max(float(np.max(np.abs(m_new[k] - m_old[k]) / np.abs(m_old[k]))) for k in METRICS)

    f_step, f_rest, f_run = flops_per_run()
    ghz = _cpu_ghz()
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    peak = cores * args.flop_per_cycle * ghz * 1e9
    t_new = med["run_batch (default chunks)"]

    print(
        f"\n| {'case':40s} | {'median':>8s} | {'per run':>9s} | {'vs before':>9s} | {'first':>7s} |"
    )
    print(f"|{'-' * 42}|{'-' * 10}|{'-' * 11}|{'-' * 11}|{'-' * 9}|")
    base = med["before: one vmap, state as one array"]
    for name, t in med.items():
        print(
            f"| {name:40s} | {t:6.3f} s | {1e3 * t / n:6.3f} ms | {base / t:8.2f}x | "
            f"{first[name]:5.1f} s |"
        )
    print(
        f"| {'one run, simulate()':40s} | {1e3 * single_s:5.2f} ms | {1e3 * single_s:6.3f} ms | "
        f"{'':9s} | {'':7s} |"
    )
    print(
        f"\ntarget: {n} runs through run_batch <= {TARGET_S} s: "
        f"{'PASS' if t_new <= TARGET_S else 'FAIL'} ({t_new:.3f} s, {_load()})"
    )
    print(
        f"batching gain: one run {1e3 * single_s:.3f} ms / batched per run "
        f"{1e3 * t_new / n:.3f} ms = {single_s * n / t_new:.2f}x"
    )
    print(
        f"largest relative change of a metric ({', '.join(METRICS)}) against before: {change:.1e}"
    )
    print(
        f"\nflops: {f_step:.0f} per RK4 step, {f_rest:.0f} for the rest of a period, "
        f"{f_run / 1e6:.2f} M per run, {f_run * n / 1e9:.2f} G for {n} runs"
    )
    print(
        f"CPU limit: {cores} cores x {args.flop_per_cycle:g} flop/cycle x {ghz:.2f} GHz = "
        f"{peak / 1e9:.0f} GFLOP/s float64 -> {f_run * n / peak:.3f} s for {n} runs; "
        f"achieved {f_run * n / t_new / 1e9:.2f} GFLOP/s ({100 * f_run * n / t_new / peak:.1f} % "
        f"of peak)"
    )
    out_bytes = sum(
        int(np.prod(v.shape)) * v.dtype.itemsize for v in jax.tree_util.tree_leaves(new)
    )
    print(
        f"trajectory written: {out_bytes / 1e9:.2f} GB for {n} runs "
        f"({out_bytes / n / 1e6:.2f} MB per run)"
    )
    print(f"chunk size chosen: {_auto(roads)}")
    if args.float32:
        del new, old  # the float32 child needs the memory
        float32_batch(n, m_new, args.repeats, args.keep_freed_memory)
        float32_check(args.seeds)
    print(f"\n{_load()} at the end")


def _auto(roads) -> int | None:
    from workbench.simulate import loop_timing

    vals = (
        PARAMS,
        CONTROLLER,
        jax.tree_util.tree_map(lambda *a: jnp.stack(a), *roads),
        None,
        jax.random.PRNGKey(0),
        None,
    )
    axes = (None, None, 0, None, None, None)
    return auto_chunk_size(
        PLANT, vals, axes, len(roads), loop_timing(DURATION, CONTROL_HZ, INTEGRATION_HZ)
    )


if __name__ == "__main__":
    main()
