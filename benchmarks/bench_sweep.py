"""Sweep engine throughput: ``workbench sweep`` against the bare batched runner, Dask
workers, memory per cell (docs/scaling.md, "Sweep overhead" to "Memory per cell").

A quarter-car sweep of ``--cells`` cells (the sky-hook's on-current on a grid times 64
paired road seeds; each cell one 20 s run at 400 Hz control, 2 kHz RK4) is run

(b) through ``experiments.sweep.run_sweep`` in this process, against the bare batched
    runner (``workbench.batch.run_batch`` on the same chunks with every input built
    beforehand, so it times the simulations alone); both after one warm-up that
    compiles the loop, in the same process;
(c) on a Dask LocalCluster of 1 and of 2 worker processes (throughput over the chunks
    after each worker's first, which holds its compilation, and end to end);
(d) memory: the trajectory bytes a run holds while its chunk runs, the bytes a cell
    takes on disk, the peak resident memory of this process.

Prints ratios measured in one process; the machine's load average is printed with
them (other processes on the cores slow every column).

    python benchmarks/bench_sweep.py [--cells 4096] [--duration 20] [--no-dask] [--rounds N]

``--rounds N`` repeats (b) and (c), each time against its own baseline (bare, sweep,
bare, sweep, ..., bare: each sweep against the bare runs on either side; 1 worker then
2 workers), and prints the median: on a shared machine the load drifts between runs by
more than the effect measured.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

from experiments.malloc import one_malloc_arena

# --keep-freed-memory sets the process up as the simulating commands do; glibc's one
# arena must come before JAX's backend starts its threads (experiments.malloc).
ONE_ARENA = "--keep-freed-memory" in sys.argv[1:] and one_malloc_arena()

import workbench  # noqa: E402, F401  (XLA flags and 64-bit JAX first)
import workbench.batch as wbb  # noqa: E402
from experiments import sweep as sweep_mod  # noqa: E402

CONFIG = """
kind = "quarter_car"
reproduce = false
[road]
class = "B"
gd_m3 = 4.372e-5
speed_kmh = 20.0
duration_s = {duration}
seeds = [0]
[plant]
type = "quarter_car"
preset = "calibrated"
damper = "calibrated"
[simulation]
control_rate_hz = 400.0
integration_rate_hz = 2000.0
[[controllers]]
name = "sky"
type = "skyhook"
[sweep]
name = "bench"
seeds = {seeds}
seed_key = "road.seeds"
runs_per_chunk = {rpc}
[sweep.grid]
"controllers.sky.i_max_a" = {currents}
"""


def write_config(folder: Path, cells: int, duration: float, rpc: int) -> Path:
    n_seeds = 64 if cells >= 64 else cells
    n_vals = max(1, cells // n_seeds)
    currents = [round(0.5 + 2.5 * i / max(1, n_vals - 1), 9) for i in range(n_vals)]
    path = folder / "bench.toml"
    path.write_text(
        CONFIG.format(
            duration=float(duration), seeds=list(range(n_seeds)), rpc=rpc, currents=currents
        )
    )
    return path


def _as_arrays(tree):
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(
        lambda v: jnp.asarray(v) if isinstance(v, float | int) else v, tree
    )


def bare_inputs(sw, chunks):
    """Every chunk's run_batch arguments, built before timing (as a script would)."""
    from experiments.controllers import BuildContext, build_controller
    from experiments.plants import build_quarter_car
    from experiments.sweep import batched_roads
    from workbench.roads import SampledRoad

    params = build_quarter_car(sw.cells[0].cfg, sw.source)
    out = []
    for idx in chunks:
        cfgs = [sw.cells[i].cfg for i in idx]
        ctx = BuildContext("quarter_car", params, sw.source, "c", control_rate_hz=400.0)
        ctrls = [build_controller(c["controllers"][0], ctx) for c in cfgs]
        values, dt = batched_roads([c["road"] for c in cfgs], [c["road"]["seeds"][0] for c in cfgs])
        # the arguments the sweep passes: one shared controller when a chunk has one
        shared = all(c["controllers"] == cfgs[0]["controllers"] for c in cfgs)
        ctrls = _as_arrays(ctrls[0]) if shared else ctrls
        out.append((_as_arrays(params), ctrls, [SampledRoad(v, dt) for v in values]))
    return out


def run_bare(inputs, duration: float):
    """The bare runs, back to back: ``(simulation seconds, metrics seconds, last
    trajectory)``. Each chunk's cell metrics (``experiments.sweep``'s batched metrics) are
    computed after it and timed apart from the simulations."""
    from workbench.batch import run_batch
    from workbench.quarter_car import QuarterCar

    t_sim = t_metrics = 0.0
    traj = None
    for params, ctrls, roads in inputs:
        t0 = time.perf_counter()
        traj = run_batch(
            QuarterCar(),
            params,
            ctrls,
            roads,
            duration_s=duration,
            control_rate_hz=400.0,
            integration_rate_hz=2000.0,
            keep_states=False,
        )
        traj.signals["body_acc"].block_until_ready()
        t1 = time.perf_counter()
        t_sim += t1 - t0
        sweep_mod.per_run_metrics(traj.signals, 400.0)
        t_metrics += time.perf_counter() - t1
    return t_sim, t_metrics, traj


def dask_rate(cfg: Path, out: Path, workers: int) -> tuple[float, float, int]:
    """``(cells/s after each worker's first chunk, cells/s end to end, cells)``."""
    from experiments.sweep import run_sweep

    stamps: list[tuple[float, int]] = []
    t0 = time.perf_counter()
    s = run_sweep(
        cfg,
        out,
        workers=workers,
        quiet=True,
        on_chunk=lambda n: stamps.append((time.perf_counter(), n)),
    )
    total = time.perf_counter() - t0
    # drop the first chunk of each worker (start-up and compilation)
    if len(stamps) <= workers:  # too few chunks to leave the first of each worker out
        return float("nan"), s.n_computed / total, s.n_computed
    (ta, na), (tb, nb) = stamps[workers - 1], stamps[-1]
    steady = (nb - na) / (tb - ta) if tb > ta else float("nan")
    return steady, s.n_computed / total, s.n_computed


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--cells", type=int, default=4096)
    ap.add_argument("--duration", type=float, default=20.0, help="simulated seconds per cell")
    ap.add_argument("--runs-per-chunk", type=int, default=256)
    ap.add_argument("--no-dask", action="store_true")
    ap.add_argument(
        "--rounds",
        type=int,
        default=1,
        help="(b) and (c) measured this many times, alternating with their baselines "
        "(bare, sweep, bare, ...; 1 worker, 2 workers, ...); the median is printed too",
    )
    ap.add_argument(
        "--keep-freed-memory",
        action="store_true",
        help="keep freed memory mapped and every thread on glibc's main arena "
        "(workbench.batch.keep_freed_memory, experiments.malloc.one_malloc_arena), as the CLI does",
    )
    args = ap.parse_args()
    if args.keep_freed_memory:
        from workbench.batch import keep_freed_memory

        print(f"# keep_freed_memory(): {keep_freed_memory()}; one_malloc_arena(): {ONE_ARENA}")

    from experiments.sweep import load_sweep, plan_chunks, run_chunk

    tmp = Path(tempfile.mkdtemp(prefix="bench-sweep-"))
    cfg = write_config(tmp, args.cells, args.duration, args.runs_per_chunk)
    print(f"load average before: {os.getloadavg()}; {os.cpu_count()} CPUs")
    t0 = time.perf_counter()
    sw = load_sweep(cfg)
    t_load = time.perf_counter() - t0
    chunks = plan_chunks(sw, list(sw.cells))
    print(
        f"sweep: {len(sw.cells)} cells of {args.duration:g} s, {len(chunks)} chunks of "
        f"{len(chunks[0])} runs; parse + validate every cell: {t_load:.2f} s"
    )
    # warm-up: compile the loop (and the road kernel) for the chunk sizes used
    t0 = time.perf_counter()
    for size in sorted({len(c) for c in chunks}):
        first = next(c for c in chunks if len(c) == size)
        run_chunk(sw.kind, sw.source, [sw.cells[i].cfg for i in first])
    print(f"warm-up (compilation): {time.perf_counter() - t0:.1f} s")

    if args.rounds < 1:
        ap.error(f"--rounds = {args.rounds} must be at least 1")
    inputs = bare_inputs(sw, chunks)
    bare1, m1, traj = run_bare(inputs, args.duration)
    metric_s = [m1]
    bares, sweeps, insides = [bare1], [], []
    for r in range(args.rounds):
        s, inside_s, roads_s = timed_sweep(cfg, tmp / f"out_b{r}")
        bare2, m2, _ = run_bare(inputs, args.duration)
        metric_s.append(m2)
        bares.append(bare2)
        sweeps.append(s)
        insides.append(inside_s)
        report_b(len(sw.cells), bares[-2], bare2, s, inside_s, roads_s)
    m_s = statistics.median(metric_s)
    print(
        f"(b) the cells' metrics alone (experiments.sweep.per_run_metrics on each chunk's "
        f"signals, one thread, after the bare runs): {m_s:.2f} s for {len(sw.cells)} cells "
        f"(median of {len(metric_s)}), {100 * m_s / statistics.median(bares):.1f} % of the "
        "median bare run"
    )
    if args.rounds > 1:
        over = [
            100 * (s.wall_s / statistics.mean(bares[i : i + 2]) - 1) for i, s in enumerate(sweeps)
        ]
        own = [100 * (s.wall_s / t - 1) for s, t in zip(sweeps, insides, strict=True)]
        print(
            f"(b) {args.rounds} rounds: overhead over the mean of the bare runs before and "
            f"after each sweep {', '.join(f'{v:+.1f}' for v in over)} % (median "
            f"{statistics.median(over):+.1f} %, target <= 10 %); over its own run_batch calls "
            f"{', '.join(f'{v:+.1f}' for v in own)} % (median {statistics.median(own):+.1f} %)"
        )

    per_run = sum(v.nbytes for v in traj.signals.values()) / traj.t.shape[0]
    per_run += traj.t.nbytes / traj.t.shape[0]
    road = inputs[0][2][0].values.nbytes
    files = list((tmp / "out_b0" / "bench" / "cells").glob("*.json"))
    disk = statistics.mean(f.stat().st_size for f in files)
    csv_row = (tmp / "out_b0" / "bench" / "cells.csv").stat().st_size / len(files)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"(d) memory per cell: {per_run / 1e6:.2f} MB of trajectory and {road / 1e6:.2f} MB "
        f"of road while its chunk runs ({(per_run + road) * len(chunks[0]) / 1e6:.0f} MB per "
        f"chunk of {len(chunks[0])}); on disk "
        f"{disk / 1e3:.2f} kB cell file + {csv_row:.0f} B cells.csv row; peak resident "
        f"memory of this process {rss:.0f} MB"
    )
    if not args.no_dask:
        ratios = []
        for r in range(args.rounds):
            r1, e1, _ = dask_rate(cfg, tmp / f"out_c1_{r}", 1)
            r2, e2, _ = dask_rate(cfg, tmp / f"out_c2_{r}", 2)
            ratios.append(r2 / r1)
            print(
                f"(c) Dask 1 worker: {r1:.0f} cells/s after compilation ({e1:.0f} end to end); "
                f"2 workers: {r2:.0f} cells/s ({e2:.0f}); ratio {r2 / r1:.2f}x after "
                f"compilation, {e2 / e1:.2f}x end to end (target >= 1.6x)"
            )
        if args.rounds > 1:
            print(
                f"(c) {args.rounds} rounds: {', '.join(f'{v:.2f}' for v in ratios)}x after "
                f"compilation (median {statistics.median(ratios):.2f}x, target >= 1.6x)"
            )
    print(f"load average after: {os.getloadavg()}")


def timed_sweep(cfg: Path, out: Path):
    """``run_sweep`` in this process with its own ``run_batch`` calls and road generation
    timed: ``(summary, run_batch seconds, road seconds)``."""
    from experiments.sweep import run_sweep

    # The sweep's own run_batch calls are timed as well: the time during which at least
    # one of them runs (two chunks' calls overlap in the pipeline) is the bare runner's
    # time in the same seconds as the sweep's, which other processes' load cannot skew.
    spans: list[tuple[float, float]] = []
    original = wbb.run_batch

    def timed(*a, **k):
        t = time.perf_counter()
        out = original(*a, **k)
        out.signals["body_acc"].block_until_ready()
        spans.append((t, time.perf_counter()))
        return out

    roads_s = [0.0]
    original_roads = sweep_mod.batched_roads

    def timed_roads(*a, **k):
        t = time.perf_counter()
        values, dt = original_roads(*a, **k)
        values.block_until_ready()
        roads_s[0] += time.perf_counter() - t
        return values, dt

    wbb.run_batch = timed
    sweep_mod.batched_roads = timed_roads
    try:
        s = run_sweep(cfg, out, quiet=True)
    finally:
        wbb.run_batch = original
        sweep_mod.batched_roads = original_roads
    return s, _union(spans), roads_s[0]


def _union(spans: list[tuple[float, float]]) -> float:
    """Length [s] of the union of the intervals ``spans``."""
    total, end = 0.0, float("-inf")
    for a, b in sorted(spans):
        if b > end:
            total += b - max(a, end)
            end = b
    return total


def report_b(n_cells: int, bare1: float, bare2: float, s, inside: float, roads_s: float) -> None:
    """Print one round of (b): the sweep against the bare runs before and after it."""
    bare = statistics.mean([bare1, bare2])
    print(
        f"(b) bare run_batch before and after: {bare1:.2f} s and {bare2:.2f} s (mean "
        f"{bare:.2f} s, {n_cells / bare:.0f} runs/s); workbench sweep: {s.wall_s:.2f} s "
        f"(parse+validate {s.timing['load_s']:.2f}, chunks {s.timing['run_s']:.2f} of which "
        f"run_batch {inside:.2f} and road generation {roads_s:.2f}, csv+report "
        f"{s.timing['report_s']:.2f})"
    )
    print(
        f"(b) overhead of the sweep over the time its own run_batch calls run: "
        f"{100 * (s.wall_s / inside - 1):+.1f} %; over the mean bare run: "
        f"{100 * (s.wall_s / bare - 1):+.1f} % (target <= 10 %); over its run_batch calls "
        f"and roads (the runs' own input): {100 * (s.wall_s / (inside + roads_s) - 1):+.1f} %"
    )


if __name__ == "__main__":
    main()
