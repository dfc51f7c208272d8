"""The one batched runner: many closed loops in one compiled, ``vmap``-ed call.

:func:`run_batch` runs ``n`` closed loops of one plant. Each of ``params``,
``controllers``, ``roads``, ``observers``, ``keys`` and ``x0`` is either one object,
shared by every run (not batched, so XLA computes what depends only on it once), or
a list of ``n`` objects, one per run. Runs with controllers of different types share
the compiled loop through :class:`SelectController`. Every experiment kind runs its
simulations through here.
"""

from __future__ import annotations

import contextlib
import contextvars
import inspect
import math
import os
import re
import threading
from collections.abc import Callable, Sequence
from concurrent.futures import ThreadPoolExecutor
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from workbench._xla_flags import SMALL_LOOP_OPTION
from workbench.paper import SECTION51_SENSORS
from workbench.simulate import (
    INTEGRATION_RATE_HZ,
    ControlContext,
    Trajectory,
    check_memory,
    closed_loop,
    diverged_error,
    first_bad_step,
    loop_timing,
    numbers_as_arrays,
    road_reference,
    state_limits,
    warn_if_not_x64,
)
from workbench.validate import ParameterError

__all__ = [
    "MIN_AUTO_CHUNK",
    "Batched",
    "SelectController",
    "auto_chunk_size",
    "batch_threads",
    "default_threads",
    "keep_freed_memory",
    "run_batch",
    "stack_controllers",
    "stack_trees",
    "take_rows",
]


class Batched(NamedTuple):
    """An already stacked pytree and its ``vmap`` axes (a pytree prefix of ``tree``:
    ``0`` for the batched parts, ``None`` for the shared ones)."""

    tree: Any
    axes: Any


def stack_trees(trees: Sequence[Any]) -> Any:
    """Stack pytrees of one structure leaf by leaf along a new leading axis.

    Raises
    ------
    ParameterError
        If the trees differ in structure (other types or static fields).
    """
    flat = [jax.tree_util.tree_flatten(t) for t in trees]
    first = flat[0][1]
    for i, (_, treedef) in enumerate(flat[1:], start=1):
        if treedef != first:
            raise ParameterError(
                f"run_batch: item {i} ({type(trees[i]).__name__}) has another structure than "
                f"item 0 ({type(trees[0]).__name__}); batched items must share type and static "
                "fields"
            )
    columns = zip(*(leaves for leaves, _ in flat), strict=True)
    return jax.tree_util.tree_unflatten(first, [_stack_leaf(list(xs)) for xs in columns])


def _on_host(x: Any) -> bool:
    """A concrete JAX array in CPU memory (not a tracer, not on an accelerator)."""
    return (
        isinstance(x, jax.Array)
        and not isinstance(x, jax.core.Tracer)
        and all(d.platform == "cpu" for d in x.devices())
    )


_ALIGN = 64  # bytes: XLA:CPU takes a host buffer this aligned without copying it


def _host_buffer(shape, dtype) -> np.ndarray:
    dtype = np.dtype(dtype)
    nbytes = int(np.prod(shape)) * dtype.itemsize
    raw = np.empty(nbytes + _ALIGN, dtype=np.uint8)
    off = (-raw.ctypes.data) % _ALIGN
    return raw[off : off + nbytes].view(dtype).reshape(shape)


_MAY_ALIAS = "may_alias" in inspect.signature(jax.device_put).parameters


def _to_jax(buf: np.ndarray) -> jax.Array:
    # The buffer is ours alone from here on, so the array may share its memory.
    return jax.device_put(buf, may_alias=True) if _MAY_ALIAS else jnp.asarray(buf)


def take_rows(values: np.ndarray, rows: Sequence[int] | np.ndarray) -> jax.Array:
    """``values[rows]`` as a JAX array on the CPU, copied once (into a buffer that JAX
    takes without a second copy); the values of ``jnp.asarray(values[rows])``."""
    values = np.asarray(values)
    rows = np.asarray(rows, dtype=np.intp)
    buf = _host_buffer((rows.size, *values.shape[1:]), values.dtype)
    np.take(values, rows, axis=0, out=buf)
    return _to_jax(buf)


def _stack_leaf(xs: list) -> jax.Array:
    """One leaf of every tree stacked: the values
    :func:`workbench.simulate.numbers_as_arrays` and ``jnp.stack`` give, assembled in
    NumPy (one transfer instead of one dispatch per item, which for a chunk of a few
    hundred controllers took seconds)."""
    if all(isinstance(x, float | int) for x in xs):
        return jnp.asarray(np.asarray(xs, dtype=float))
    if all(isinstance(x, np.ndarray) or _on_host(x) for x in xs):
        dtypes = {x.dtype for x in xs}
        if len(dtypes) == 1 and len({x.shape for x in xs}) == 1:
            x0 = np.asarray(xs[0])
            buf = _host_buffer((len(xs), *x0.shape), x0.dtype)
            np.stack([np.asarray(x) for x in xs], out=buf)
            return _to_jax(buf)
    return jnp.stack([jnp.asarray(numbers_as_arrays(x)) for x in xs])


class SelectController(eqx.Module):
    """Runs every branch and hands out the command of branch ``index``.

    Lets runs with controllers of different types share one compiled, vmapped loop:
    each run carries all branches (the ones it does not use are fillers) and its own
    ``index``. The chosen branch's arithmetic is unchanged, so its commands equal
    those of a run of that controller alone.
    """

    branches: tuple
    index: jax.Array

    @property
    def preview_steps(self) -> int:
        return max(int(getattr(b, "preview_steps", 0)) for b in self.branches)

    def init(self, plant, params):
        return tuple(b.init(plant, params) for b in self.branches)

    def step(self, state, obs, ctx: ControlContext):
        outs = []
        for b, s in zip(self.branches, state, strict=True):
            n = int(getattr(b, "preview_steps", 0))
            outs.append(b.step(s, obs, ctx._replace(preview=ctx.preview[:n])))
        us = [jnp.asarray(u, dtype=jnp.result_type(float)) for _, u in outs]
        shape = jnp.broadcast_shapes(*(jnp.shape(u) for u in us))
        us = [jnp.broadcast_to(u, shape) for u in us]
        u = us[0]
        for k in range(1, len(us)):
            u = jnp.where(self.index == k, us[k], u)
        return tuple(s for s, _ in outs), u


def stack_controllers(controllers: Sequence[Any]) -> Any:
    """One batched controller for a list of controllers (a :class:`SelectController`
    with stacked branches when their types differ)."""
    # Python numbers and arrays are both leaves: the structure is that of the converted tree.
    keys = [jax.tree_util.tree_structure(c) for c in controllers]
    groups: list[Any] = []
    for k in keys:
        if k not in groups:
            groups.append(k)
    if len(groups) == 1:
        return stack_trees(controllers)
    index = [groups.index(k) for k in keys]
    first = [controllers[index.index(g)] for g in range(len(groups))]
    branches = tuple(
        stack_trees([c if index[i] == g else first[g] for i, c in enumerate(controllers)])
        for g in range(len(groups))
    )
    return SelectController(branches, jnp.asarray(index, dtype=jnp.int32))


def _batched(item, n: int, name: str, stack: Callable = stack_trees):
    """``(value, axes)``: a list of ``n`` items is stacked (axes 0), a :class:`Batched`
    taken as it is, anything else shared (axes ``None``)."""
    if isinstance(item, Batched):
        return item.tree, item.axes
    if isinstance(item, list | tuple) and not hasattr(item, "_fields"):
        if len(item) != n:
            raise ParameterError(f"run_batch: {name} has {len(item)} items; expected {n}")
        return stack(list(item)), 0
    return item, None


def _vmapped(plant, values, axes, setup, split: bool = False):
    """One ``vmap`` over the runs; ``split``: the state as separate scalars (vectorised
    across the runs of a chunk; off for the plain ``vmap``, whose numbers stay those of
    :func:`workbench.simulate.closed_loop` to the last bit)."""
    duration, control, integration, preview, keep_states = setup

    def one(params, controller, road, observer, key, x0):
        x0 = plant.initial_state(params, road(0.0)) if x0 is None else x0
        traj = closed_loop(
            plant,
            params,
            controller,
            road,
            duration_s=duration,
            control_rate_hz=control,
            integration_rate_hz=integration,
            observer=observer,
            key=key,
            x0=x0,
            preview=preview,
            split_state=split,
        )
        ref = road_reference(plant, params, road, traj.t)
        bad = first_bad_step(traj, state_limits(plant), ref)
        i = jnp.maximum(bad, 0)
        at = (traj.states[i], traj.states[jnp.maximum(bad - 1, 0)], ref[i])
        if not keep_states:
            traj = traj._replace(states=None)
        return traj, bad, at

    return eqx.filter_vmap(one, in_axes=axes)(*values)


def _split_batched(values, axes):
    """``(treedef, axes leaves, batched array parts, the rest)`` of ``values``: per item of
    the axes prefix, the arrays of a batched subtree (``None`` for a shared one) and what
    is left (the static parts of a batched subtree, or a shared subtree whole)."""
    flat_axes, treedef = jax.tree_util.tree_flatten(axes, is_leaf=lambda a: a is None)
    mapped, rest = [], []
    for ax, sub in zip(flat_axes, treedef.flatten_up_to(values), strict=True):
        if ax is None:
            mapped.append(None)
            rest.append(sub)
        else:
            dyn, static = eqx.partition(sub, eqx.is_array)
            mapped.append(dyn)
            rest.append(static)
    return treedef, flat_axes, mapped, rest


def _padded(rows, v, size: int):
    """``rows`` (of ``v``) padded to ``size`` with copies of run 0 of ``v``."""
    if rows.shape[0] == size:
        return rows
    return jnp.concatenate([rows, jnp.broadcast_to(v[:1], (size - rows.shape[0], *v.shape[1:]))])


def _chunked(plant, values, axes, setup, n: int, chunk: int):
    """:func:`_vmapped` over chunks of ``chunk`` runs, one after the other (``lax.map``).

    A chunk's loop touches few enough bytes for XLA:CPU to compile it as one kernel
    (``workbench._xla_flags``), with the runs as the vectorised axis, instead of ~10
    runtime dispatches per control period; the last chunk is padded with copies of run 0
    and the padding is cut off again. The arithmetic of each run is that of the plain
    ``vmap``; only the rounding of fused multiply-adds may differ (up to about 1e-13 in
    the states).
    """
    n_chunks = -(-n // chunk)

    def to_chunks(v):
        return _padded(v, v, n_chunks * chunk).reshape(n_chunks, chunk, *v.shape[1:])

    treedef, flat_axes, mapped, rest = _split_batched(values, axes)
    mapped = jax.tree_util.tree_map(to_chunks, mapped)

    def one_chunk(mapped_c):
        subs = [
            r if ax is None else eqx.combine(m, r)
            for ax, m, r in zip(flat_axes, mapped_c, rest, strict=True)
        ]
        return _vmapped(plant, treedef.unflatten(subs), axes, setup, split=True)

    out = jax.lax.map(one_chunk, mapped)
    return jax.tree_util.tree_map(lambda a: a.reshape(n_chunks * chunk, *a.shape[2:])[:n], out)


@eqx.filter_jit
def _run(plant, values, axes, setup, n: int, chunk: int | None):
    if chunk is None or chunk >= n:
        return _vmapped(plant, values, axes, setup)
    return _chunked(plant, values, axes, setup, n, chunk)


@eqx.filter_jit
def _one_chunk(plant, values, axes, setup, chunk: int):
    # The program of one chunk is that of the lax.map body (a map of one trip), so a
    # chunk run alone gives the numbers of the same chunk inside _run to the last bit.
    return _chunked(plant, values, axes, setup, chunk, chunk)


_THREADS: contextvars.ContextVar[int | None] = contextvars.ContextVar(
    "workbench_batch_threads", default=None
)


@contextlib.contextmanager
def batch_threads(n: int):
    """Within the block (in this thread), :func:`run_batch` runs its chunks on ``n``
    threads by default; for a Dask worker, whose own threads already run one task per
    core."""
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ParameterError(f"batch_threads: n = {n!r} must be a whole number >= 1")
    token = _THREADS.set(n)
    try:
        yield
    finally:
        _THREADS.reset(token)


def default_threads() -> int:
    """Threads of :func:`run_batch`: those set by :func:`batch_threads`, else the CPUs
    this process may run on."""
    set_n = _THREADS.get()
    if set_n is not None:
        return set_n
    try:
        return max(len(os.sched_getaffinity(0)), 1)
    except (AttributeError, OSError):
        return max(os.cpu_count() or 1, 1)


_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3  # glibc's mallopt parameters
_KEEP_BYTES = 1 << 30
_KEEPING = False  # keep_freed_memory() took effect in this process


class _ChunkThreads:
    """The threads that run the chunks of :func:`_threaded`: one pool per thread count,
    kept up between calls (so that their heaps and last outputs stay, see
    :func:`keep_freed_memory`) and made afresh after a fork (a forked child has none of
    its parent's threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._pools: dict[int, ThreadPoolExecutor] = {}
        self._pid = os.getpid()

    def get(self, workers: int) -> ThreadPoolExecutor:
        with self._lock:
            if self._pid != os.getpid():
                self._pools, self._pid = {}, os.getpid()
            pool = self._pools.get(workers)
            if pool is None:
                pool = ThreadPoolExecutor(max_workers=workers, thread_name_prefix="run-batch")
                self._pools[workers] = pool
            return pool


_CHUNK_THREADS = _ChunkThreads()
# With freed memory kept, each thread's last chunk outputs: its glibc heap then never
# falls empty, so the next chunk's outputs reuse mapped pages instead of faulting in
# fresh ones (keep_freed_memory).
_LAST_CHUNK = threading.local()


def keep_freed_memory() -> bool:
    """Keep freed host memory mapped in this process for reuse (glibc only).

    A batched call writes its trajectory and XLA's temporaries into fresh memory, and
    glibc gives blocks above its mmap threshold (at most 32 MB unless set) back to the
    system when they are freed, so every call pays the page faults of mapping them
    again (about 0.8 s of system time for 1024 quarter-car runs of 20 s,
    docs/scaling.md). This raises glibc's mmap and trim thresholds (``mallopt``) to
    1 GiB: freed blocks stay mapped and the process keeps its peak memory. A thread
    other than the main one allocates from its own glibc arena, whose newest heap is
    unmapped when it falls empty whatever the thresholds; so from then on each
    thread that runs chunks of :func:`run_batch` also keeps its last chunk's outputs
    (at most one chunk per thread, e.g. 74 MB for 64 quarter-car runs of 20 s) until
    its next chunk, and those threads stay up between calls. The ``workbench``
    commands that simulate call it; a script may. The numbers of a run do not depend
    on it.

    Returns
    -------
    bool
        Whether glibc took both settings (``False`` off glibc: nothing changed).
    """
    import ctypes
    import ctypes.util

    name = ctypes.util.find_library("c")
    if name is None:
        return False
    try:
        mallopt = ctypes.CDLL(name).mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes, mallopt.restype = (ctypes.c_int, ctypes.c_int), ctypes.c_int
    kept = bool(mallopt(_M_MMAP_THRESHOLD, _KEEP_BYTES)) and bool(
        mallopt(_M_TRIM_THRESHOLD, 2 * _KEEP_BYTES - 1)
    )
    global _KEEPING
    _KEEPING = _KEEPING or kept
    return kept


def _is_traced(tree) -> bool:
    return any(isinstance(v, jax.core.Tracer) for v in jax.tree_util.tree_leaves(tree))


def _threaded(plant, values, axes, setup, n: int, chunk: int, threads: int):
    """The chunks of :func:`_chunked` as separate calls of one compiled chunk, run on
    ``threads`` threads (JAX releases the GIL while a chunk runs), each chunk's outputs
    copied into one host buffer per output as it finishes.

    A compiled chunk loop is one kernel on one core (``_chunked``), so the chunks of a
    single program run one after the other; separate calls run side by side. The
    numbers are those of :func:`_run` to the last bit (a test).
    """
    treedef, flat_axes, mapped, rest = _split_batched(values, axes)
    n_chunks = -(-n // chunk)

    def chunk_values(i):
        lo, hi = i * chunk, min((i + 1) * chunk, n)

        m = jax.tree_util.tree_map(lambda v: _padded(v[lo:hi], v, chunk), mapped)
        subs = [
            r if ax is None else eqx.combine(mi, r)
            for ax, mi, r in zip(flat_axes, m, rest, strict=True)
        ]
        return treedef.unflatten(subs)

    shapes = eqx.filter_eval_shape(_one_chunk, plant, chunk_values(0), axes, setup, chunk)
    out_leaves, out_def = jax.tree_util.tree_flatten(shapes)
    bufs = [_host_buffer((n, *s.shape[1:]), s.dtype) for s in out_leaves]

    def work(i):
        lo, hi = i * chunk, min((i + 1) * chunk, n)
        out = _one_chunk(plant, chunk_values(i), axes, setup, chunk)
        for buf, leaf in zip(bufs, jax.tree_util.tree_leaves(out), strict=True):
            np.copyto(buf[lo:hi], np.asarray(leaf)[: hi - lo])
        # Released when this thread's next chunk has its own outputs (see _LAST_CHUNK).
        _LAST_CHUNK.out = out if _KEEPING else None

    workers = max(1, min(threads, n_chunks))
    if workers == 1:
        for i in range(n_chunks):
            work(i)
    else:
        for _ in _CHUNK_THREADS.get(workers).map(work, range(n_chunks)):
            pass
    return jax.tree_util.tree_unflatten(out_def, [_to_jax(b) for b in bufs])


# Chunks smaller than this keep the plain vmap: their one-kernel loops would run too
# few runs side by side to fill the vector units and amortise the loop overhead.
MIN_AUTO_CHUNK = 32


def _small_loop_bytes() -> int:
    """The XLA:CPU one-kernel loop threshold in force [bytes] (0 when none was set)."""
    m = re.search(rf"{SMALL_LOOP_OPTION}=(\d+)", os.environ.get("XLA_FLAGS", ""))
    return int(m.group(1)) if m else 0


def _nbytes(tree) -> int:
    return sum(
        int(np.prod(jnp.shape(v))) * jnp.dtype(v.dtype).itemsize
        for v in jax.tree_util.tree_leaves(tree)
        if eqx.is_array(v) or isinstance(v, jax.ShapeDtypeStruct)
    )


def auto_chunk_size(plant, values, axes, n_runs: int, timing) -> int | None:
    """Runs per chunk for :func:`run_batch` (``None``: one ``vmap`` over all runs).

    The largest power of two whose loop fits three quarters of XLA:CPU's one-kernel
    threshold (:mod:`workbench._xla_flags`): the shared inputs once, and per run its
    batched inputs (roads, parameters, keys), the observer's tables of the run
    (``prepare``) and the stored states and commands. ``None`` off the CPU, without
    the threshold, or when that gives fewer than :data:`MIN_AUTO_CHUNK` runs or all of
    them.
    """
    limit = _small_loop_bytes()
    if limit <= 0 or jax.default_backend() != "cpu":
        return None
    _, _, mapped, rest = _split_batched(values, axes)
    per_run = _nbytes(mapped) / max(n_runs, 1)
    observer = _first(values[3], axes[3])
    prepare = getattr(observer, "prepare", None)
    if prepare is not None:
        key = jax.random.PRNGKey(0)
        try:
            tables = jax.eval_shape(lambda k: prepare(k, timing.n_steps), key)
        except Exception:  # an observer that cannot be traced alone: no estimate
            return None
        per_run += _nbytes(tables) - _nbytes(observer)
    room = 0.75 * limit - _nbytes(rest)
    if per_run <= 0 or room < MIN_AUTO_CHUNK * per_run:
        return None
    chunk = 1 << math.floor(math.log2(room / per_run))
    return None if chunk >= n_runs else chunk


def _prepare(params, controllers, roads, observers, keys, x0, n):
    items = (params, controllers, roads, observers, keys, x0)
    if n is None:
        sizes = [len(v) for v in items if isinstance(v, list)]
        sizes += [s for v in items if isinstance(v, Batched) for s in _batch_sizes(v)]
        if not sizes:
            raise ParameterError("run_batch: give n, or at least one argument as a list or Batched")
        n = sizes[0]
    keys = jax.random.PRNGKey(0) if keys is None else keys
    if isinstance(keys, list):
        keys = jnp.stack(keys)
        if keys.shape[0] != n:
            raise ParameterError(f"run_batch: keys has {keys.shape[0]} items; expected {n}")
        k_ax = 0
    else:
        k_ax = None
    vals, axes = [], []
    for name, item, stack in (
        ("params", params, stack_trees),
        ("controllers", controllers, stack_controllers),
        ("roads", roads, stack_trees),
        ("observers", observers, stack_trees),
    ):
        v, ax = _batched(item, n, name, stack)
        vals.append(v)
        axes.append(ax)
    vals.append(keys)
    axes.append(k_ax)
    v, ax = _batched(x0, n, "x0", lambda xs: jnp.stack([jnp.asarray(x) for x in xs]))
    vals.append(v)
    axes.append(ax)
    if all(a is None for a in axes):
        raise ParameterError(f"run_batch: n = {n} runs but no argument is a list or Batched")
    return tuple(vals), tuple(axes), int(n)


def _first(tree, axes):
    """Run 0's part of a (partly) batched pytree (``axes`` a tree prefix of ``tree``)."""
    return jax.tree_util.tree_map(
        lambda ax, sub: sub if ax is None else jax.tree_util.tree_map(lambda v: v[0], sub),
        axes,
        tree,
        is_leaf=lambda a: a is None,
    )


def _batch_sizes(item: Batched) -> list[int]:
    """Leading sizes of the batched parts of ``item`` (its axes are a tree prefix)."""
    axes, treedef = jax.tree_util.tree_flatten(item.axes, is_leaf=lambda a: a is None)
    sizes = []
    for ax, sub in zip(axes, treedef.flatten_up_to(item.tree), strict=True):
        if ax is not None:
            sizes += [jnp.shape(leaf)[ax] for leaf in jax.tree_util.tree_leaves(sub)]
    return sizes


def _setup(duration_s, control_rate_hz, integration_rate_hz, preview, keep_states):
    return (
        float(duration_s),
        float(control_rate_hz),
        float(integration_rate_hz),
        bool(preview),
        bool(keep_states),
    )


def run_batch(
    plant,
    params,
    controllers,
    roads,
    *,
    duration_s: float,
    control_rate_hz: float = SECTION51_SENSORS["rate_hz"],
    integration_rate_hz: float = INTEGRATION_RATE_HZ,
    observers=None,
    keys=None,
    x0=None,
    n: int | None = None,
    preview: bool = True,
    keep_states: bool = True,
    check: bool = True,
    labels: Sequence[str] | None = None,
    chunk_size: int | None = None,
    threads: int | None = None,
) -> Trajectory:
    """Closed loops over a batch; the trajectory has a leading run axis.

    Parameters
    ----------
    plant : the :class:`workbench.plant.Plant` (one for all runs).
    params, controllers, roads, observers, keys, x0 : one object (shared), a list of
        ``n`` (one per run), or a :class:`Batched` (stacked, with its own axes).
        ``x0`` ``None``: each run starts in static equilibrium on its road
        (:meth:`Plant.initial_state`). ``keys`` ``None``: ``PRNGKey(0)``.
    duration_s, control_rate_hz, integration_rate_hz, preview : as in
        :func:`workbench.simulate.simulate`.
    n : number of runs, needed only when nothing is given as a list.
    keep_states : return the states (``False``: ``states`` is ``None``, which saves
        memory in large batches).
    check : raise :class:`workbench.simulate.SimulationDiverged` naming the run, time
        and state when a run blows up. ``check=False`` makes the call pure (traceable),
        for use inside ``jax.grad``, ``jax.jacfwd`` or a user's ``jit``.
    labels : one name per run for that error (such as ``"controller 'skyhook', seed
        3"``); default ``"run i"``.
    chunk_size : runs per compiled chunk, each chunk one ``vmap``. ``None`` (default)
        picks it with :func:`auto_chunk_size` (64 for 20 s quarter-car runs on the CPU);
        ``0`` runs all runs in one ``vmap``. Results agree with one ``vmap`` to the
        rounding of fused multiply-adds (relative 1e-13 in the quarter-car metrics).
    threads : threads that run the chunks side by side (each chunk loop is one kernel on
        one core); ``None`` (default): :func:`default_threads`, the CPUs of the process.
        The numbers do not depend on it. Under a trace (``jax.jit``, ``jax.grad`` of a
        call with ``check=False``) and off the CPU the chunks run one after the other in
        one program.

    Raises
    ------
    ParameterError
        For rates, durations or batch sizes that do not fit;
        :class:`workbench.simulate.MemoryLimitError` for a batch past
        :func:`workbench.simulate.memory_limit_bytes` (checked before anything runs).
    """
    vals, axes, n_runs = _prepare(params, controllers, roads, observers, keys, x0, n)
    if labels is not None and len(labels) != n_runs:
        raise ParameterError(f"run_batch: labels has {len(labels)} items; expected {n_runs}")
    observer0 = _first(vals[3], axes[3])
    timing = loop_timing(duration_s, control_rate_hz, integration_rate_hz, observer0)
    warn_if_not_x64()
    check_memory(plant, _first(vals[0], axes[0]), timing.n_steps, n_runs)
    setup = _setup(duration_s, control_rate_hz, integration_rate_hz, preview, keep_states)
    if chunk_size is None:
        chunk = auto_chunk_size(plant, vals, axes, n_runs, timing)
    elif isinstance(chunk_size, int) and not isinstance(chunk_size, bool) and chunk_size >= 0:
        chunk = chunk_size or None
    else:
        raise ParameterError(
            f"run_batch: chunk_size = {chunk_size!r} must be None, 0 or a whole number >= 1"
        )
    if threads is None:
        n_threads = default_threads()
    elif isinstance(threads, int) and not isinstance(threads, bool) and threads >= 1:
        n_threads = threads
    else:
        raise ParameterError(
            f"run_batch: threads = {threads!r} must be None or a whole number >= 1"
        )
    threaded = jax.default_backend() == "cpu" and not _is_traced(vals)
    if chunk is not None and chunk < n_runs and threaded:
        out = _threaded(plant, vals, axes, setup, n_runs, chunk, n_threads)
    else:
        out = _run(plant, vals, axes, setup, n_runs, chunk)
    traj, bad, (x_bad, x_prev, ref_bad) = out
    if not check:
        return traj
    bad = np.asarray(bad)
    runs = np.flatnonzero(bad >= 0)
    if runs.size:
        i = int(runs[0])
        k = int(bad[i])
        t = float(np.asarray(traj.t)[i, k])
        name = f"run {i}" if labels is None else labels[i]
        raise diverged_error(
            t, k, x_bad[i], x_prev[i], plant, prefix=f"{name}: ", reference=ref_bad[i]
        )
    return traj
