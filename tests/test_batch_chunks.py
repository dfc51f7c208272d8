"""The batched runner's chunked path (``run_batch(chunk_size=...)``) and the split state.

Reference values: the single-run simulator (:func:`workbench.simulate.simulate`) on the
same roads, and ``run_batch`` as one ``vmap`` (``chunk_size=0``). The chunked loops
compile to other kernels, so fused multiply-adds may round differently: the metrics must
agree to a relative 1e-12 (the benchmark measures about 1e-14 over 1024 runs of 20 s,
``benchmarks/bench_sweep_runner.py``), the sky-hook commands exactly.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import assert_allclose
from workbench import ParameterError
from workbench.batch import MIN_AUTO_CHUNK, auto_chunk_size, run_batch, stack_trees
from workbench.controllers import SkyHook
from workbench.quarter_car import CALIBRATED, QuarterCar
from workbench.roads import SampledRoad, iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.simulate import SimulationDiverged, closed_loop, loop_timing, simulate

PLANT = QuarterCar()
DURATION = 0.5  # s
SEEDS = (0, 1, 2, 3, 4, 5)  # 6 runs in chunks of 4: the second chunk is padded


CLASS_B = iso8608_gd("B")


def _road(seed, gd=CLASS_B, duration=DURATION):
    return iso8608_white_noise(jax.random.PRNGKey(seed), gd, kmh_to_ms(20.0), duration, 5e-4)


def _metrics(signals, i=None):
    def pick(name):
        v = np.asarray(signals[name])
        return v if i is None else v[i]

    return np.array(
        [
            np.sqrt(np.mean(pick("body_acc") ** 2)),
            np.sqrt(np.mean(pick("tyre_load") ** 2)),
            np.sqrt(np.mean(pick("suspension_travel") ** 2)),
            np.max(np.abs(pick("suspension_travel"))),
        ]
    )


def test_chunked_batch_equals_single_runs_and_one_vmap():
    roads = [_road(s) for s in SEEDS]
    chunked = run_batch(PLANT, CALIBRATED, SkyHook(), roads, duration_s=DURATION, chunk_size=4)
    whole = run_batch(PLANT, CALIBRATED, SkyHook(), roads, duration_s=DURATION, chunk_size=0)
    assert chunked.states.shape == (len(SEEDS), round(400 * DURATION), 6)
    for i, road in enumerate(roads):
        single = simulate(PLANT, CALIBRATED, SkyHook(), road, DURATION)
        assert np.array_equal(np.asarray(chunked.commands[i]), np.asarray(single.commands))
        assert_allclose(_metrics(chunked.signals, i), _metrics(single.signals), rtol=1e-12)
        assert_allclose(_metrics(chunked.signals, i), _metrics(whole.signals, i), rtol=1e-12)
        assert_allclose(chunked.states[i], whole.states[i], rtol=1e-12, atol=1e-15)


def test_split_state_gives_the_same_loop():
    road = _road(7)
    traj = [
        jax.jit(
            lambda split: closed_loop(
                PLANT, CALIBRATED, SkyHook(), road, duration_s=DURATION, split_state=split
            ),
            static_argnums=0,
        )(split)
        for split in (False, True)
    ]
    assert np.array_equal(np.asarray(traj[0].commands), np.asarray(traj[1].commands))
    # The same arithmetic; only the fused multiply-adds may round differently.
    assert_allclose(traj[1].states, traj[0].states, rtol=1e-12, atol=1e-15)


def test_auto_chunk_size_fits_the_one_kernel_threshold():
    # 20 s of a 2 kHz road is 320 kB per run; 3/4 of the 32 MiB threshold holds 78 runs.
    timing = loop_timing(20.0, 400.0, 2000.0)
    # A stacked road of 1024 runs without the memory (a broadcast view).
    roads = SampledRoad(np.broadcast_to(np.zeros(40001), (1024, 40001)), 5e-4)
    values = (CALIBRATED, SkyHook(), roads, None, jax.random.PRNGKey(0), None)
    axes = (None, None, 0, None, None, None)
    assert auto_chunk_size(PLANT, values, axes, 1024, timing) == 64
    assert auto_chunk_size(PLANT, values, axes, 64, timing) is None  # one chunk: plain vmap
    assert MIN_AUTO_CHUNK == 32


def test_divergence_in_a_later_chunk_names_its_run():
    # The loop of the first test (6 runs in chunks of 4): run 5 in the padded chunk.
    ok, bad = _road(1), _road(1, gd=1e4)
    labels = [f"seed {i}" for i in range(6)]
    with pytest.raises(SimulationDiverged, match=r"^seed 5: .*limit 2\)"):
        run_batch(
            PLANT,
            CALIBRATED,
            SkyHook(),
            [ok] * 5 + [bad],
            duration_s=DURATION,
            labels=labels,
            chunk_size=4,
        )
    with pytest.raises(ParameterError, match=r"chunk_size = -1 must be None, 0 or a whole"):
        run_batch(PLANT, CALIBRATED, SkyHook(), [ok, ok], duration_s=DURATION, chunk_size=-1)


def test_stack_trees_gives_the_arrays_of_one_stack_per_leaf():
    """Leaf by leaf: Python numbers become float arrays (ints included), arrays keep
    their dtype, mixed leaves are promoted as ``jnp.stack`` does; a structure that
    differs names the item."""
    a = {"g": 1.5, "n": 2, "v": np.array([1.0, 2.0]), "w": jnp.array([3, 4]), "m": 0.25}
    b = {"g": -0.5, "n": 7, "v": np.array([5.0, 6.0]), "w": jnp.array([1, 2]), "m": jnp.array(2.0)}
    out = stack_trees([a, b])
    expect = {
        "g": jnp.asarray([1.5, -0.5]),
        "n": jnp.asarray([2.0, 7.0]),
        "v": jnp.asarray([[1.0, 2.0], [5.0, 6.0]]),
        "w": jnp.asarray([[3, 4], [1, 2]]),
        "m": jnp.stack([jnp.asarray(0.25, dtype=float), jnp.asarray(2.0)]),
    }
    for k, want in expect.items():
        assert out[k].dtype == want.dtype, k
        np.testing.assert_array_equal(np.asarray(out[k]), np.asarray(want), err_msg=k)
    with pytest.raises(ParameterError, match="item 1"):
        stack_trees([a, {**b, "extra": 1.0}])


def test_threaded_chunks_equal_the_one_program_bit_for_bit():
    """The chunks run as separate calls on several threads (outside a trace) give the
    numbers of the chunks of one compiled program (``lax.map``, the path under
    ``jax.jit``) to the last bit, whatever the thread count; 7 runs in chunks of 2 (the
    last chunk padded)."""
    from workbench.batch import batch_threads, default_threads

    roads = [_road(s) for s in range(7)]

    def run(rs, **kw):
        return run_batch(PLANT, CALIBRATED, SkyHook(), rs, duration_s=DURATION, chunk_size=2, **kw)

    traced = jax.jit(lambda rs: run(rs, check=False))(roads)
    for threads in (1, 2, 3):
        out = run(roads, threads=threads)
        for a, b in zip(
            jax.tree_util.tree_leaves(out), jax.tree_util.tree_leaves(traced), strict=True
        ):
            assert isinstance(a, jax.Array)
            assert a.shape == b.shape and a.dtype == b.dtype
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert default_threads() >= 1
    with batch_threads(1):
        assert default_threads() == 1
    with pytest.raises(ParameterError, match=r"threads = 0 must be None or a whole number"):
        run(roads, threads=0)
    with pytest.raises(ParameterError, match=r"n = 0 must be a whole number >= 1"):
        with batch_threads(0):
            pass


def test_take_rows_gives_the_rows_numpy_takes():
    from workbench.batch import take_rows

    values = np.arange(5 * 7, dtype=float).reshape(5, 7) / 3.0
    out = take_rows(values, [4, 0, 0, 2])
    assert isinstance(out, jax.Array) and out.dtype == values.dtype
    np.testing.assert_array_equal(np.asarray(out), values[[4, 0, 0, 2]])
    values[0] = -1.0  # the result is a copy, not a view of the input
    assert float(out[1, 0]) == 0.0


def _needs_glibc() -> None:
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("keep_freed_memory sets glibc's mallopt; this C library is not glibc")


def test_keep_freed_memory_takes_glibcs_settings():
    """In a child process (the setting is the process's): glibc accepts both thresholds."""
    import subprocess
    import sys

    _needs_glibc()
    code = "from workbench.batch import keep_freed_memory; print(keep_freed_memory())"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip().splitlines()[-1] == "True"


_ARENA_CHILD = """
import ctypes, os, sys
from experiments.cli import main

code = main(["sweep", "no-such-sweep.toml", "--quiet"])  # fails on the config, after the setup
import jax.numpy as jnp
import workbench  # starts JAX's backend and its threads
(jnp.arange(1 << 16) * 2.0).block_until_ready()
r, w = os.pipe()
saved = os.dup(2)
os.dup2(w, 2)
libc = ctypes.CDLL("libc.so.6")
libc.malloc_stats()  # one "Arena N:" block per arena, to stderr
libc.fflush(None)
os.dup2(saved, 2)
os.close(w)
print(code, os.read(r, 1 << 20).decode().count("Arena "))
"""


def test_simulating_commands_put_every_thread_on_one_arena():
    """`workbench sweep` (as run and reproduce) sets glibc's arena limit before JAX's
    backend starts its threads (experiments.malloc): once the backend runs, the process
    has one arena. Without it the backend's threads take their own (16 on two cores)."""
    import subprocess
    import sys

    _needs_glibc()
    out = subprocess.run(
        [sys.executable, "-c", _ARENA_CHILD], capture_output=True, text=True, check=True
    )
    assert out.stdout.split() == ["2", "1"], out.stdout + out.stderr
    call = 'code = main(["sweep", "no-such-sweep.toml", "--quiet"])'
    plain = _ARENA_CHILD.replace(call, "code = 2")
    assert plain != _ARENA_CHILD
    out = subprocess.run([sys.executable, "-c", plain], capture_output=True, text=True, check=True)
    code, n = out.stdout.split()
    assert code == "2" and int(n) > 1, out.stdout + out.stderr


_REUSE_CHILD = """
import resource
import jax
import numpy as np
jax.config.update("jax_enable_x64", True)
from workbench.batch import Batched, keep_freed_memory, run_batch
from workbench.controllers import SkyHook
from workbench.quarter_car import CALIBRATED, QuarterCar
from workbench.roads import SampledRoad, iso8608_gd, iso8608_white_noise, kmh_to_ms

road = iso8608_white_noise(jax.random.PRNGKey(0), iso8608_gd("B"), kmh_to_ms(20.0), 2.0, 5e-4)
# 256 runs (one road each, the same road: a memory test needs no other)
roads = Batched(SampledRoad(np.tile(np.asarray(road.values), (256, 1)), road.dt), 0)

def call():
    out = run_batch(QuarterCar(), CALIBRATED, SkyHook(), roads, duration_s=2.0,
                    chunk_size=32, threads=2)
    return [np.asarray(v) for v in jax.tree_util.tree_leaves(jax.block_until_ready(out))]

before = call()
assert keep_freed_memory()
for _ in range(2):
    call()
f0 = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
after = call()
faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - f0
same = all(np.array_equal(a, b) for a, b in zip(before, after, strict=True))
print(same, faults, sum(v.nbytes for v in after) // 4096)
"""


def test_kept_memory_is_reused_by_the_threaded_chunks():
    """In a child process: with freed memory kept, a threaded call maps (almost) no fresh
    pages once warm, and gives the numbers of the call before the setting bit for bit.

    Reference: the 7200 pages of the call's outputs (256 runs of 2 s); measured with
    glibc 2.36: 50-850 faults a warm call with the setting, 5000-8000 without it (the
    chunk threads' heaps unmapped and mapped again)."""
    import subprocess
    import sys

    _needs_glibc()
    out = subprocess.run(
        [sys.executable, "-c", _REUSE_CHILD], capture_output=True, text=True, check=True
    )
    same, faults, pages = out.stdout.split()
    assert same == "True"
    assert int(faults) < 0.25 * int(pages), (faults, pages)
