"""Sweeps over experiment configs: ``workbench sweep CONFIG``.

A ``[sweep]`` table in any experiment config names axes over dotted config keys
(``grid``: cartesian product; ``zip``: lock-step; ``cases``: explicit override sets;
``random``: ``n`` seeded draws) and a ``seeds`` axis shared by every cell (paired
comparisons). Every cell's resolved config is validated through its kind's schema
before any cell runs (docs/sweeps.md).

Each cell is keyed by a hash of its resolved config and of the code version, and its
result is written atomically to ``DIR/<sweep>/cells/<key>.json``; ``--resume`` computes
only the cells without one. ``DIR/<sweep>/cells.csv`` holds one row per cell. Chunks of
cells are the unit of work, in-process or on Dask workers; quarter-car cells run through
one :func:`workbench.batch.run_batch` call per chunk (and controller structure), every
other kind through its registered runner, one cell at a time.
"""

from __future__ import annotations

import contextlib
import copy
import csv
import gc
import hashlib
import io
import itertools
import json
import math
import os
import shutil
import sys
import tempfile
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from experiments.config import ConfigError, RunError, load_toml
from experiments.results import atomic_write_text, write_json

__all__ = [
    "BATCHED_KINDS",
    "Cell",
    "CellFailed",
    "Sweep",
    "SweepSummary",
    "batched_roads",
    "cached_roads",
    "check_experiment",
    "code_version",
    "load_sweep",
    "open_folder",
    "per_run_metrics",
    "plan_chunks",
    "read_cell",
    "run_cell",
    "run_chunk",
    "run_roads",
    "run_sweep",
    "sweep_experiment",
    "write_cells_csv",
]

SWEEP_KEYS = (
    "name",
    "seeds",
    "seed_key",
    "grid",
    "zip",
    "cases",
    "random",
    "runs_per_chunk",
    "report_metrics",
)
# Kinds whose cells (differing in numbers and seeds) share one vmapped batch per chunk.
BATCHED_KINDS = ("quarter_car",)
# Closed-loop runs per task: large enough that a task is a real vmapped batch, small
# enough that its trajectories (about 0.6 MB per 20 s quarter-car run) stay modest.
DEFAULT_RUNS_PER_CHUNK = 256
CONNECT_TIMEOUT_S = 8.0
_LABEL_KEYS = ("name", "title", "order", "reproduce")
# Stands for the seed in a combination's canonical text (a string no config holds).
_SEED_MARK = "\x00seed\x00"
_SEED_MARK_TEXT = json.dumps(_SEED_MARK)


@dataclass(frozen=True)
class Cell:
    """One cell: its position, axis values, seed, resolved config and key."""

    index: int
    axes: dict[str, Any]
    seed: int | None
    cfg: dict
    key: str


@dataclass(frozen=True)
class Sweep:
    """A parsed sweep: every cell validated, in the order of ``cells.csv``.

    ``axis_names`` lists the columns of the axes (grid keys, zip keys, ``case``, random
    keys), ``layout`` which kind of axis each is (``grid``, ``zip``, ``case``,
    ``random``); ``config_id`` hashes the whole config file's content, so that a results
    folder can tell its own sweep from another; ``report_metrics`` names the metrics the
    report shows first (``[sweep] report_metrics``; ``None``: the first ones a cell has).
    """

    name: str
    source: str
    kind: str
    cells: tuple[Cell, ...]
    axis_names: tuple[str, ...]
    layout: dict[str, str]
    seeds: tuple[int, ...] | None
    config_id: str
    runs_per_chunk: int
    report_metrics: tuple[str, ...] | None = None


@dataclass(frozen=True)
class CellFailed:
    """A cell whose simulation diverged: stored with this message instead of metrics
    (``"error"`` in its cell file and in ``cells.csv``), so that the sweep goes on."""

    message: str


def _canonical(obj: Any) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), default=str)


_CODE_VERSION: str | None = None


def code_version() -> str:
    """Hash of the workbench's source (every ``.py`` file of its five packages)."""
    global _CODE_VERSION
    if _CODE_VERSION is None:
        root = Path(__file__).resolve().parent.parent
        h = hashlib.sha256()
        for pkg in ("workbench", "estimation", "identification", "design", "experiments"):
            for f in sorted((root / pkg).rglob("*.py")):
                h.update(str(f.relative_to(root)).encode())
                h.update(f.read_bytes())
        _CODE_VERSION = h.hexdigest()[:16]
    return _CODE_VERSION


def _walk(data: dict, key: str, source: str, create: bool) -> tuple[Any, str]:
    """The container holding the last part of dotted ``key`` and that part's name.

    Parts index nested tables; an array of tables (``[[controllers]]``) is indexed by its
    elements' ``name``.
    """
    parts = key.split(".")
    if any(not p for p in parts):
        raise ConfigError(f"{source}: sweep axis {key!r} is not a dotted config key")
    node: Any = data
    for i, part in enumerate(parts[:-1]):
        here = ".".join(parts[: i + 1])
        if isinstance(node, dict):
            if part not in node:
                if not create:
                    raise ConfigError(f"{source}: sweep axis {key!r}: no key {here!r}")
                node[part] = {}
            node = node[part]
        elif isinstance(node, list):
            named = [t for t in node if isinstance(t, dict) and t.get("name") == part]
            if not named:
                names = [t.get("name") for t in node if isinstance(t, dict)]
                raise ConfigError(
                    f"{source}: sweep axis {key!r}: no table named {part!r} in "
                    f"{'.'.join(parts[:i])!r}; its names: {', '.join(map(repr, names))}"
                )
            node = named[0]
        else:
            raise ConfigError(f"{source}: sweep axis {key!r}: {here!r} = {node!r} is not a table")
    if not isinstance(node, dict):
        raise ConfigError(f"{source}: sweep axis {key!r}: {'.'.join(parts[:-1])!r} is not a table")
    return node, parts[-1]


def _plain_copy(obj: Any) -> Any:
    """A deep copy of parsed TOML or a validated config (tables, arrays and scalars);
    ``copy.deepcopy`` for anything else."""
    if isinstance(obj, dict):
        return {k: _plain_copy(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_plain_copy(v) for v in obj]
    if obj is None or isinstance(obj, str | int | float):
        return obj
    return copy.deepcopy(obj)


def _set(data: dict, key: str, value: Any, source: str) -> None:
    node, last = _walk(data, key, source, create=True)
    node[last] = value


def _swapped(cfg: dict, key: str, value: Any, source: str) -> dict:
    """``cfg`` with the existing dotted ``key`` set to ``value``: new tables (and arrays
    of tables) along the key's path, every other part shared with ``cfg``. A sweep's
    cell configs are read-only (a kind's own code gets copies: run_cell, run_chunk), so the cells
    that differ only in their seed share the rest of one config."""
    top = dict(cfg)
    node: Any = top
    parts = key.split(".")
    for part in parts[:-1]:
        if isinstance(node, list):  # an array of tables, indexed by name as in _walk
            j = next(i for i, t in enumerate(node) if isinstance(t, dict) and t.get("name") == part)
            node[j] = dict(node[j])
            node = node[j]
            continue
        child = node[part]
        node[part] = child = dict(child) if isinstance(child, dict) else list(child)
        node = child
    _set(node, parts[-1], value, source)
    return top


def _get(data: dict, key: str, source: str) -> Any:
    node, last = _walk(data, key, source, create=False)
    if last not in node:
        raise ConfigError(f"{source}: sweep axis {key!r}: no key {key!r}")
    return node[last]


LINSPACE_KEYS = ("start", "stop", "num")


def _linspace(spec: dict, where: str) -> list[float]:
    """The values of a ``{ start, stop, num }`` axis: ``numpy.linspace(start, stop, num)``
    as Python floats (bit for bit, so ``0.30000000000000004``, not ``0.3``)."""
    if set(spec) != set(LINSPACE_KEYS):
        raise ConfigError(
            f"{where} = {spec!r}: a table axis takes exactly the keys start, stop, num "
            "(numpy.linspace); otherwise give a list of values"
        )
    lo, hi, num = spec["start"], spec["stop"], spec["num"]
    if not all(isinstance(x, int | float) and not isinstance(x, bool) for x in (lo, hi)) or not (
        math.isfinite(lo) and math.isfinite(hi)
    ):
        raise ConfigError(f"{where}: start = {lo!r}, stop = {hi!r} must be finite numbers")
    if not isinstance(num, int) or isinstance(num, bool) or not 1 <= num <= 100_000:
        raise ConfigError(f"{where}: num = {num!r} must be an integer in [1, 100000]")
    return [float(v) for v in np.linspace(float(lo), float(hi), num)]


def _values(table: Any, where: str, source: str) -> list[tuple[str, list]]:
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: key '{where}' must be a table of axes")
    out = []
    for k, v in table.items():
        if isinstance(v, dict):
            v = _linspace(v, f"{source}: key '{where}.{k}'")
        if not isinstance(v, list):
            raise ConfigError(
                f"{source}: key '{where}.{k}' = {v!r} must be a list of values or "
                "{ start, stop, num }"
            )
        if not v:
            raise ConfigError(f"{source}: key '{where}.{k}' is an empty axis; give it values")
        out.append((k, v))
    return out


def _random_draws(table: Any, source: str) -> tuple[list[str], list[dict]]:
    if not isinstance(table, dict):
        raise ConfigError(f"{source}: key 'sweep.random' must be a table")
    n = table.get("n")
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ConfigError(f"{source}: key 'sweep.random.n' = {n!r} must be an integer >= 1")
    seed = table.get("seed", 0)
    if not isinstance(seed, int) or isinstance(seed, bool) or seed < 0:
        raise ConfigError(f"{source}: key 'sweep.random.seed' = {seed!r} must be an integer >= 0")
    rng = np.random.default_rng(seed)
    keys = [k for k in table if k not in ("n", "seed")]
    if not keys:
        raise ConfigError(f"{source}: key 'sweep.random' names no axis")
    columns = {}
    for k in keys:
        spec = table[k]
        where = f"{source}: key 'sweep.random.{k}'"
        if not isinstance(spec, dict):
            raise ConfigError(f"{where} = {spec!r} must be {{ low, high }} or {{ choices }}")
        if "choices" in spec:
            ch = spec["choices"]
            if set(spec) != {"choices"} or not isinstance(ch, list) or not ch:
                raise ConfigError(f"{where}: 'choices' must be a non-empty list, alone")
            columns[k] = [ch[int(i)] for i in rng.integers(0, len(ch), size=n)]
            continue
        if not set(spec) <= {"low", "high", "log"} or not {"low", "high"} <= set(spec):
            raise ConfigError(f"{where} = {spec!r}: allowed keys low, high, log (or choices)")
        lo, hi, log = spec["low"], spec["high"], spec.get("log", False)
        num = all(isinstance(x, int | float) and not isinstance(x, bool) for x in (lo, hi))
        if not num or not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
            raise ConfigError(f"{where}: low = {lo!r}, high = {hi!r} must be numbers, low < high")
        if not isinstance(log, bool):
            raise ConfigError(f"{where}: log = {log!r} must be true or false")
        if log and lo <= 0:
            raise ConfigError(f"{where}: log = true needs low > 0 (low = {lo!r})")
        u = rng.uniform(0.0, 1.0, size=n)
        if log:
            vals = np.exp(np.log(lo) + u * (np.log(hi) - np.log(lo)))
        else:
            vals = lo + u * (hi - lo)
        columns[k] = [float(v) for v in vals]
    return keys, [{k: columns[k][i] for k in keys} for i in range(n)]


def _cases(items: Any, source: str) -> list[tuple[str, dict]]:
    if not isinstance(items, list) or not items:
        raise ConfigError(f"{source}: key 'sweep.cases' must be a non-empty [[sweep.cases]] array")
    out, seen = [], set()
    for i, c in enumerate(items):
        where = f"{source}: key 'sweep.cases[{i}]"
        if not isinstance(c, dict) or not set(c) <= {"name", "set"}:
            raise ConfigError(f"{where}' must be a table with 'name' and 'set'")
        name = c.get("name")
        if not isinstance(name, str) or not name or name in seen:
            raise ConfigError(f"{where}.name' = {name!r} must be a string, unique among cases")
        seen.add(name)
        sets = c.get("set", {})
        if not isinstance(sets, dict) or (not sets and name != "baseline"):
            raise ConfigError(
                f"{where}.set' = {sets!r} must be a non-empty table of overrides "
                "(only the case named 'baseline' may have none)"
            )
        if name == "baseline" and sets:
            raise ConfigError(f"{where}.set': the case named 'baseline' takes no overrides")
        out.append((name, dict(sets)))
    return out


def _describe(overrides: dict[str, Any]) -> str:
    return ", ".join(f"{k!r} = {v!r}" for k, v in overrides.items())


def load_sweep(path: str | Path) -> Sweep:
    """Parse a sweep config and validate every cell's resolved config.

    Raises
    ------
    ConfigError
        For a bad ``[sweep]`` table (unknown key, empty axis, ``zip`` axes of different
        lengths, bad random spec) or a cell whose config fails its kind's schema; the
        message names the file, the key and the cell's overrides.
    """
    from experiments.cli import NAME_PATTERN, parse_data
    from experiments.registry import load_kinds

    load_kinds()
    path = Path(path)
    source = str(path)
    data = load_toml(path)
    config_id = hashlib.sha256(_canonical(data).encode()).hexdigest()[:16]
    sw = data.pop("sweep", None)
    if not isinstance(sw, dict):
        raise ConfigError(
            f"{source}: no [sweep] table; `workbench sweep` needs one (docs/sweeps.md)"
        )
    for k in sw:
        if k not in SWEEP_KEYS:
            raise ConfigError(
                f"{source}: unknown key 'sweep.{k}'; allowed keys here: {', '.join(SWEEP_KEYS)}"
            )
    name = sw.get("name", path.stem)
    if not isinstance(name, str) or not NAME_PATTERN.fullmatch(name):
        raise ConfigError(
            f"{source}: key 'sweep.name' = {name!r} must be a plain folder name (letters, "
            "digits, '_', '-', '.', '+')"
        )
    seed_key = sw.get("seed_key", "seed")
    if not isinstance(seed_key, str):
        raise ConfigError(f"{source}: key 'sweep.seed_key' = {seed_key!r} must be a dotted key")
    seeds = sw.get("seeds")
    if seeds is not None and (
        not isinstance(seeds, list)
        or not seeds
        or any(not isinstance(s, int) or isinstance(s, bool) or s < 0 for s in seeds)
        or len(set(seeds)) != len(seeds)
    ):
        raise ConfigError(
            f"{source}: key 'sweep.seeds' = {seeds!r} must be a non-empty list of distinct "
            "integers >= 0"
        )
    rpc = sw.get("runs_per_chunk", DEFAULT_RUNS_PER_CHUNK)
    if not isinstance(rpc, int) or isinstance(rpc, bool) or rpc < 1:
        raise ConfigError(f"{source}: key 'sweep.runs_per_chunk' = {rpc!r} must be an integer >= 1")
    shown = sw.get("report_metrics")
    if shown is not None and (
        not isinstance(shown, list)
        or not shown
        or any(not isinstance(m, str) or not m for m in shown)
        or len(set(shown)) != len(shown)
    ):
        raise ConfigError(
            f"{source}: key 'sweep.report_metrics' = {shown!r} must be a non-empty list of "
            "distinct metric columns of cells.csv ('<controller>/<metric>')"
        )

    layout: dict[str, str] = {}
    grid = _values(sw["grid"], "sweep.grid", source) if "grid" in sw else []
    zipped = _values(sw["zip"], "sweep.zip", source) if "zip" in sw else []
    if zipped and len({len(v) for _, v in zipped}) > 1:
        lengths = ", ".join(f"'sweep.zip.{k}' has {len(v)}" for k, v in zipped)
        raise ConfigError(
            f"{source}: key 'sweep.zip': the axes must have equal lengths ({lengths})"
        )
    cases = _cases(sw["cases"], source) if "cases" in sw else []
    rkeys, draws = _random_draws(sw["random"], source) if "random" in sw else ([], [])
    for k, _ in grid:
        layout[k] = "grid"
    for k, _ in zipped:
        if k in layout:
            raise ConfigError(f"{source}: key 'sweep.zip.{k}' is also an axis of sweep.grid")
        layout[k] = "zip"
    if cases:
        layout["case"] = "case"
    for k in rkeys:
        if k in layout:
            raise ConfigError(f"{source}: key 'sweep.random.{k}' is also another axis")
        layout[k] = "random"
    if not layout and seeds is None:
        raise ConfigError(f"{source}: key 'sweep' names no axis (grid, zip, cases, random, seeds)")

    base = parse_data(_plain_copy(data), source, path.stem)
    wrap_seed = False
    if seeds is not None:
        try:
            wrap_seed = isinstance(_get(base, seed_key, source), list)
        except ConfigError:
            wrap_seed = False  # a key the schema fills in or rejects: validation names it

    grid_combos = list(itertools.product(*[v for _, v in grid])) or [()]
    zip_len = len(zipped[0][1]) if zipped else 0
    zip_combos = [tuple(v[i] for _, v in zipped) for i in range(zip_len)] or [()]
    case_list = cases or [(None, {})]
    draw_list = draws or [{}]
    seed_list = seeds or [None]
    cells = []
    seen_keys: dict[str, int] = {}
    # A cell that differs from a validated one only in its seed is that config with the
    # seed key's validated value (a seed is checked on its own: a non-negative integer).
    # Every seed is validated in full with the first combination of the other axes, and
    # every combination with the first seed; when a seed's config is not the first
    # seed's with the seed key swapped there, every cell is validated in full.
    first_seed: dict[tuple, dict] = {}  # combination -> its validated first-seed config
    seed_value: dict[Any, Any] = {}  # seed -> validated value at the seed key
    derive = seeds is not None and len(seeds) > 1
    templates: dict[tuple, str | None] = {}  # combination -> its text, seed marked
    version = code_version()
    for g, z, (case, sets), draw, seed in itertools.product(
        grid_combos, zip_combos, case_list, draw_list, seed_list
    ):
        axes: dict[str, Any] = {}
        overrides: dict[str, Any] = {}
        for (k, _), v in zip(grid, g, strict=True):
            axes[k] = overrides[k] = v
        for (k, _), v in zip(zipped, z, strict=True):
            axes[k] = overrides[k] = v
        if case is not None:
            axes["case"] = case
            overrides.update(sets)
        for k, v in draw.items():
            axes[k] = overrides[k] = v
        if seed is not None:
            overrides[seed_key] = [seed] if wrap_seed else seed
        index = len(cells)
        combo = (g, z, case, tuple(sorted(draw.items())))
        derived = derive and combo in first_seed and seed in seed_value
        if derived:
            cfg = _swapped(first_seed[combo], seed_key, _plain_copy(seed_value[seed]), source)
        else:
            resolved = _plain_copy(data)
            try:
                for k, v in overrides.items():
                    _set(resolved, k, v, source)
                cfg = parse_data(resolved, source, path.stem)
            except ConfigError as exc:
                raise ConfigError(f"{exc} (sweep cell {index}: {_describe(overrides)})") from exc
            cfg["name"] = name
            if derive:
                if combo not in first_seed:
                    first_seed[combo] = cfg
                if seed not in seed_value:
                    seed_value[seed] = _get(cfg, seed_key, source)
                    swapped = _swapped(
                        first_seed[combo], seed_key, _plain_copy(seed_value[seed]), source
                    )
                    derive = swapped == cfg
        # Labels that do not change what a cell computes stay out of its key.
        text = None
        if derived:
            # the combination's canonical text with the seed's spliced in: the same
            # text as the cell's own (one seed key, sorted keys), made without walking
            # the whole config again
            if combo not in templates:
                marked = _swapped(first_seed[combo], seed_key, _SEED_MARK, source)
                t = _canonical({k: v for k, v in marked.items() if k not in _LABEL_KEYS})
                templates[combo] = t if t.count(_SEED_MARK_TEXT) == 1 else None
            if templates[combo] is not None:
                text = templates[combo].replace(_SEED_MARK_TEXT, _canonical(seed_value[seed]))
        if text is None:
            text = _canonical({k: v for k, v in cfg.items() if k not in _LABEL_KEYS})
        key = hashlib.sha256((text + version).encode()).hexdigest()[:20]
        if key in seen_keys:
            raise ConfigError(
                f"{source}: sweep cells {seen_keys[key]} and {index} have the same resolved "
                f"config (cell {index}: {_describe(overrides)}); remove the repeated axis "
                "value or case"
            )
        seen_keys[key] = index
        cells.append(Cell(index, axes, seed, cfg, key))
    return Sweep(
        name=name,
        source=source,
        kind=base["kind"],
        cells=tuple(cells),
        axis_names=tuple(layout),
        layout=layout,
        seeds=tuple(seeds) if seeds is not None else None,
        config_id=config_id,
        runs_per_chunk=rpc,
        report_metrics=tuple(shown) if shown is not None else None,
    )


# ---------------------------------------------------------------------------- execution


def _runs_per_cell(cfg: dict) -> int:
    return len(cfg["controllers"]) * len(cfg["road"]["seeds"]) if "road" in cfg else 1


def _shape_signature(cfg: dict, cache: dict) -> str:
    """What must agree for quarter-car cells to share one compiled batch: everything but
    the numbers, except the numbers that fix array shapes (rates, durations, seeds); the
    canonical JSON of the config so stripped.

    ``cache`` (one per sweep: its cells' tables, alive while it is used) keeps each
    top-level table's part by identity: cells that differ only in their seed share all
    their tables but the one holding the seed (load_sweep)."""

    def strip(v: Any, path: str) -> Any:
        if isinstance(v, dict):
            return {k: strip(x, f"{path}.{k}") for k, x in v.items()}
        if isinstance(v, list):
            return [strip(x, f"{path}[]") for x in v] if path != ".road.seeds" else len(v)
        if isinstance(v, float) and not (
            path.startswith(".simulation") or path in (".road.duration_s", ".road.sample_rate_hz")
        ):
            return "#"
        return v

    parts = []
    for k in sorted(cfg):
        v = cfg[k]
        part = cache.get((k, id(v)))
        if part is None:
            part = cache[(k, id(v))] = f"{json.dumps(k)}:{_canonical(strip(v, f'.{k}'))}"
        parts.append(part)
    return "{" + ",".join(parts) + "}"


def plan_chunks(sweep: Sweep, todo: list[Cell]) -> list[list[int]]:
    """The chunks (lists of cell indices), the unit of work, that hold a cell of ``todo``.

    Quarter-car cells are grouped by :func:`_shape_signature`, and the cells of a kind
    with a batched chunk runner (:class:`experiments.registry.SweepHooks`) by its
    ``chunk_key``, and cut into chunks of about ``sweep.runs_per_chunk`` closed-loop
    runs; other kinds get one cell per chunk.
    The cut is made over every cell of the sweep, whatever is stored and however many
    workers there are: a cell is always computed in the same batch, so its numbers do
    not depend on how the sweep was run (XLA's batched loop is not bit for bit the same
    for other batch sizes). A resumed chunk whose other cells are stored recomputes them
    and keeps their stored results.
    """
    from experiments.registry import sweep_hooks

    want = {c.index for c in todo}
    chunk_key = sweep_hooks(sweep.kind).chunk_key
    if sweep.kind in BATCHED_KINDS:
        cache: dict = {}

        def chunk_key(cfg: dict) -> str:
            return _shape_signature(cfg, cache)

    if chunk_key is None:
        return [[c.index] for c in todo]
    groups: dict[str, list[Cell]] = {}
    for c in sweep.cells:
        groups.setdefault(chunk_key(c.cfg), []).append(c)
    size = max(1, sweep.runs_per_chunk // max(1, _runs_per_cell(sweep.cells[0].cfg)))
    chunks = []
    for cells in groups.values():
        for i in range(0, len(cells), size):
            idx = [c.index for c in cells[i : i + size]]
            if want.intersection(idx):
                chunks.append(idx)
    return chunks


def _flat_metrics(metrics: dict) -> dict[str, float]:
    out = {}
    for top, v in metrics.items():
        if isinstance(v, dict):
            for k, x in v.items():
                out[f"{top}/{k}"] = float(x)
        else:
            out[str(top)] = float(v)
    return out


def run_cell(kind: str, cfg: dict, source: str) -> dict[str, float]:
    """One cell through its kind's registered runner (any kind): its metrics flattened
    to ``{"<controller>/<metric>": value}``. The runner's own files (plots) go to a
    temporary folder that is removed."""
    from experiments.registry import runners

    runner, _ = runners()[kind]
    stage = Path(tempfile.mkdtemp(prefix="workbench-sweep-cell-"))
    try:
        # a copy: the cells of a sweep share tables (load_sweep) and a runner may edit its own
        res = runner(_plain_copy(cfg), source, stage)
    finally:
        shutil.rmtree(stage, ignore_errors=True)
    return _flat_metrics(res.metrics)


def _seed_mean(values: list[float]) -> float:
    """The mean over a cell's road seeds, as ``np.mean``. One seed gives its value plus
    0.0, which is what ``np.mean`` returns for one element (its sum starts from +0.0, so
    -0.0 becomes +0.0), without building an array."""
    return values[0] + 0.0 if len(values) == 1 else float(np.array(values).mean())


def per_run_metrics(signals: dict, fs: float) -> dict[str, np.ndarray]:
    """The quarter-car contract metrics (:func:`experiments.quarter_car.quarter_car_metrics`)
    of every run of a batch at once (signals ``(runs, samples)``).

    The Wk-weighted RMS is that of :func:`workbench.metrics.wk_weighted_rms` (the
    weighted one-sided spectrum of the mean-free signal, as ``irfft`` reads it) taken in
    the frequency domain by Parseval's theorem, ``sum(w**2) = sum(|W_k|**2) / n`` over the
    two-sided spectrum, instead of transforming back: the same value up to rounding (a
    test compares them), without the inverse transform (a third of the metrics' time).
    """
    from workbench.metrics import wk_response

    acc = np.asarray(signals["body_acc"], dtype=float)
    travel = np.asarray(signals["suspension_travel"], dtype=float)
    load = np.asarray(signals["tyre_load"], dtype=float)
    n = acc.shape[1]
    a = acc - acc.mean(axis=1, keepdims=True)
    spec = np.fft.rfft(a, axis=1) * wk_response(np.fft.rfftfreq(n, 1.0 / fs))
    power = spec.real**2 + spec.imag**2
    # irfft takes the real part of the 0 Hz bin and (n even) of the Nyquist bin, once
    # each; every other bin stands for itself and its conjugate
    edges = [0, n // 2] if n % 2 == 0 else [0]
    power[:, edges] = spec[:, edges].real ** 2
    inner = power[:, 1 : n // 2] if n % 2 == 0 else power[:, 1:]
    total = power[:, edges].sum(axis=1) + 2.0 * inner.sum(axis=1)

    def rms(x):
        return np.sqrt(np.mean(x**2, axis=1))

    return {
        "rms_body_acc": rms(acc),
        "peak_body_acc": np.max(np.abs(acc), axis=1),
        "rms_suspension_travel": rms(travel),
        "rms_tyre_load": rms(load),
        "peak_tyre_load": np.max(np.abs(load), axis=1),
        "wk_rms_body_acc": np.sqrt(total) / n,
    }


_ROAD_KERNEL: Any = None


def _road_kernel():
    """Jitted, vmapped :func:`workbench.roads.iso8608_white_noise` (the same draws and
    recursion, with the per-road constants as arguments so that one compiled call makes
    every road of a chunk; eager calls of the original trace a new scan each time)."""
    global _ROAD_KERNEL
    if _ROAD_KERNEL is None:
        import functools

        import jax
        import jax.numpy as jnp

        @functools.partial(jax.jit, static_argnames=("n",))
        def kernel(seeds, z0_scale, phi, sqrt_q, *, n):
            def one(seed, s0, ph, sq):
                k0, k1 = jax.random.split(jax.random.PRNGKey(seed))
                z0 = jax.random.normal(k0) * s0
                xi = jax.random.normal(k1, (n - 1,)) * sq

                def step(z, e):
                    zn = ph * z + e
                    return zn, zn

                _, zs = jax.lax.scan(step, z0, xi)
                return jnp.concatenate([z0[None], zs])

            return jax.vmap(one)(seeds, z0_scale, phi, sqrt_q)

        _ROAD_KERNEL = kernel
    return _ROAD_KERNEL


def batched_roads(road_tables: list[dict], seeds: list[int]):
    """Road ``i`` of :func:`experiments.quarter_car.make_roads` (``road_tables[i]`` with
    seed ``seeds[i]``) for every ``i`` in one compiled call: ``(values (runs, samples),
    dt)``. The tables share ``duration_s`` and ``sample_rate_hz`` and use the
    ``white_noise`` method."""
    import jax.numpy as jnp

    from workbench.roads import N0, iso8608_gd

    first = road_tables[0]
    dt = 1.0 / first["sample_rate_hz"]
    duration = first["duration_s"] + 2 * dt
    n = math.ceil(duration / dt - 1e-9) + 1
    s0, phi, sq = [], [], []
    for r in road_tables:
        gd = r["gd_m3"] if r["gd_m3"] is not None else iso8608_gd(r["class"])
        speed = r["speed_kmh"] / 3.6
        # the constants exactly as iso8608_white_noise computes them (Python floats)
        a = 2.0 * math.pi * r["n1_per_m"] * speed
        b2 = (2.0 * math.pi * N0) ** 2 * gd * speed * (1.0 if r["paper_eq12_scaling"] else 0.5)
        ph = math.exp(-a * dt)
        s0.append(math.sqrt(b2 / (2.0 * a)))
        phi.append(ph)
        sq.append(math.sqrt(b2 * (1.0 - ph**2) / (2.0 * a)))
    f = jnp.asarray
    return _road_kernel()(np.asarray(seeds, dtype=np.int64), f(s0), f(phi), f(sq), n=n), dt


# Road samples by (road table, seed): a paired sweep drives every cell over the same few
# roads, so each is drawn once per process (the draws cost about as much as a third
# of the closed loops they feed). Bounded in bytes; oldest out first.
_ROAD_CACHE: OrderedDict[str, np.ndarray] = OrderedDict()
ROAD_CACHE_BYTES = 512 << 20


_ROAD_LOCK = threading.Lock()


def cached_roads(road_tables: list[dict], seeds: list[int]) -> tuple[np.ndarray, float]:
    """:func:`batched_roads` with each distinct (road table, seed) drawn once per process:
    ``(values (runs, samples) as NumPy, dt)``. A road's samples do not depend on the
    other roads of the call (each is its own draw and recursion; a test checks this
    bit for bit), so they do not depend on the chunk that drew them first."""
    with _ROAD_LOCK:  # the pipeline's two chunk threads share the cache
        return _cached_roads(road_tables, seeds)


def _road_keys(road_tables: list[dict], seeds: list[int]) -> list[str]:
    return [
        _canonical({k: v for k, v in r.items() if k != "seeds"}) + f"|seed={int(s)}"
        for r, s in zip(road_tables, seeds, strict=True)
    ]


# The JAX arrays of the last few runs' road sequences: the chunks of a paired sweep
# repeat one sequence (every chunk runs the same seeds), so its roads go to JAX once.
_RUN_ROADS: OrderedDict[tuple[str, ...], Any] = OrderedDict()
RUN_ROAD_SETS = 2


def run_roads(road_tables: list[dict], seeds: list[int]):
    """The roads of :func:`cached_roads` as one JAX array ``(runs, samples)`` (and
    ``dt``), the same sequence of roads given back as the same array (immutable)."""
    from workbench.batch import take_rows

    keys = tuple(_road_keys(road_tables, seeds))
    with _ROAD_LOCK:
        hit = _RUN_ROADS.get(keys)
        if hit is not None:
            _RUN_ROADS.move_to_end(keys)
            return hit
        first: dict[str, int] = {}
        for j, k in enumerate(keys):
            first.setdefault(k, j)
        distinct = list(first.values())
        table, dt = _cached_roads([road_tables[j] for j in distinct], [seeds[j] for j in distinct])
        row = {k: i for i, k in enumerate(first)}
        out = (take_rows(table, [row[k] for k in keys]), dt)
        _RUN_ROADS[keys] = out
        while len(_RUN_ROADS) > RUN_ROAD_SETS:
            _RUN_ROADS.popitem(last=False)
        return out


def _cached_roads(road_tables: list[dict], seeds: list[int]) -> tuple[np.ndarray, float]:
    keys = _road_keys(road_tables, seeds)
    dt = 1.0 / road_tables[0]["sample_rate_hz"]  # as batched_roads: the tables share it
    missing: dict[str, int] = {}
    for j, k in enumerate(keys):
        if k not in _ROAD_CACHE and k not in missing:
            missing[k] = j
    if missing:
        drawn, _ = batched_roads(
            [road_tables[j] for j in missing.values()], [seeds[j] for j in missing.values()]
        )
        for k, row in zip(missing, np.asarray(drawn), strict=True):
            _ROAD_CACHE[k] = row
    for k in dict.fromkeys(keys):
        _ROAD_CACHE.move_to_end(k)
    values = np.stack([_ROAD_CACHE[k] for k in keys])
    used = sum(v.nbytes for v in _ROAD_CACHE.values())
    while used > ROAD_CACHE_BYTES and len(_ROAD_CACHE) > len(set(keys)):
        used -= _ROAD_CACHE.popitem(last=False)[1].nbytes
    return values, dt


_CHECKED_STEPS: set[str] = set()


def _as_arrays(tree):
    """Python numbers of a shared (unbatched) pytree as arrays, as the kind's runner passes
    them (estimation.evaluate.run_observed_batch): traced, so that cells with other
    values reuse the compiled loop instead of compiling one per value."""
    import jax
    import jax.numpy as jnp

    return jax.tree_util.tree_map(
        lambda v: jnp.asarray(v) if isinstance(v, float | int) else v, tree
    )


def _batched_quarter_car(cfgs: list[dict], source: str) -> list[dict[str, float]] | None:
    """Every cell of a chunk in one batched call per controller structure; ``None`` when a
    controller cannot be traced (the generic path runs those).

    The same runs as the kind's runner (:func:`experiments.quarter_car.run_study`): each
    controller of a cell on each of its road seeds, true states or signals as there;
    parameter sets and controllers that several cells share are built (and the
    integration step checked) once, and passed unbatched when a whole group shares one.
    """
    import jax

    from experiments.controllers import BuildContext, build_controller
    from experiments.plants import build_quarter_car, check_step, integration_substeps
    from experiments.quarter_car import (
        METRIC_NAMES,
        check_reduction_against,
        make_roads,
        reduction_metrics,
    )
    from workbench.batch import Batched, run_batch, take_rows
    from workbench.host import is_traceable
    from workbench.quarter_car import QuarterCar
    from workbench.roads import SampledRoad
    from workbench.simulate import FullStateObserver

    sim = cfgs[0]["simulation"]
    rate = sim["control_rate_hz"]
    substeps = integration_substeps(sim, source)
    duration = cfgs[0]["road"]["duration_s"]
    plant = QuarterCar()
    params_cache: dict[str, Any] = {}
    ctrl_cache: dict[str, Any] = {}
    # Cells that differ only in their seed share their tables (load_sweep), so each
    # table's canonical text is made once per chunk, by identity (the cfgs outlive this
    # call, so no id is reused).
    texts: dict[int, str] = {}

    def text(table: Any) -> str:
        t = texts.get(id(table))
        if t is None:
            t = texts[id(table)] = _canonical(table)
        return t

    runs = []  # (cell, controller name, params, controller, road table, seed, label)
    for ci, cfg in enumerate(cfgs):
        if not cfg["controllers"]:
            raise ConfigError(f"{source}: key 'controllers' needs at least one [[controllers]]")
        if not cfg["road"]["seeds"]:
            raise ConfigError(f"{source}: key 'road.seeds' must list at least one seed")
        check_reduction_against(cfg, source)
        pkey = text(cfg["plant"])
        if pkey not in params_cache:
            params = build_quarter_car(cfg, source)
            # The step check linearises the plant (about 0.3 s): once per parameter set
            # and rates in this process, not once per chunk.
            skey = pkey + _canonical(sim)
            if skey not in _CHECKED_STEPS:
                check_step(plant, params, sim, source)
                if len(_CHECKED_STEPS) > 4096:
                    _CHECKED_STEPS.clear()
                _CHECKED_STEPS.add(skey)
            params_cache[pkey] = params
        params = params_cache[pkey]
        for i, c in enumerate(cfg["controllers"]):
            ckey = pkey + text(c)
            if ckey not in ctrl_cache:
                ctx = BuildContext(
                    "quarter_car",
                    params,
                    source,
                    f"controllers[{i}]",
                    control_rate_hz=rate,
                    state_feedback=True,
                )
                ctrl_cache[ckey] = build_controller(c, ctx)
            ctrl = ctrl_cache[ckey]
            if not is_traceable(ctrl):
                return None
            for seed in cfg["road"]["seeds"]:
                label = f"cell {ci}, controller {c['name']!r}, road seed {seed}"
                runs.append((ci, c["name"], params, ctrl, cfg["road"], seed, label))
    if all(r[4]["method"] == "white_noise" for r in runs):

        def group_roads(members):
            return run_roads([runs[j][4] for j in members], [runs[j][5] for j in members])

    else:
        rows = [make_roads(r[4], [r[5]]) for r in runs]
        values, dt = jax.numpy.concatenate([r.values for r in rows]), rows[0].dt

        def group_roads(members):
            return take_rows(values, members), dt

    groups: dict[Any, list[int]] = {}
    # Runs share the cached parameter and controller objects: one signature per pair.
    sig_of: dict[tuple[int, int], tuple] = {}
    for j, (_, _, params, ctrl, *_rest) in enumerate(runs):
        sig = sig_of.get((id(params), id(ctrl)))
        if sig is None:
            state = getattr(ctrl, "observation", "signals") == "state"
            sig = (jax.tree_util.tree_structure(params), jax.tree_util.tree_structure(ctrl), state)
            sig_of[(id(params), id(ctrl))] = sig
        groups.setdefault(sig, []).append(j)
    per: list[dict[str, dict[str, list[float]]]] = [{} for _ in cfgs]
    for (_, _, state), members in groups.items():
        ps = [runs[j][2] for j in members]
        cs = [runs[j][3] for j in members]
        traj = run_batch(
            plant,
            _as_arrays(ps[0]) if all(p is ps[0] for p in ps) else ps,
            _as_arrays(cs[0]) if all(c is cs[0] for c in cs) else cs,
            Batched(SampledRoad(*group_roads(members)), 0),
            duration_s=float(duration),
            control_rate_hz=float(rate),
            integration_rate_hz=float(rate) * substeps,
            observers=FullStateObserver() if state else None,
            keep_states=False,
            labels=[runs[j][6] for j in members],
        )
        jax.block_until_ready(traj.signals)
        m = per_run_metrics(traj.signals, rate)
        cols = {k: m[k].tolist() for k in METRIC_NAMES}  # the float64 values as floats
        for pos, j in enumerate(members):
            ci, cname = runs[j][0], runs[j][1]
            slot = per[ci].setdefault(cname, {k: [] for k in METRIC_NAMES})
            for k in METRIC_NAMES:
                slot[k].append(cols[k][pos])
    out = []
    for ci, cfg in enumerate(cfgs):
        means = {
            c["name"]: {k: _seed_mean(per[ci][c["name"]][k]) for k in METRIC_NAMES}
            for c in cfg["controllers"]
        }
        means = reduction_metrics(means, cfg["reduction_against"])
        out.append({f"{n}/{k}": v for n, m in means.items() for k, v in m.items()})
    return out


def run_chunk(
    kind: str, source: str, cfgs: list[dict], threads: int | None = None
) -> list[tuple[dict[str, float] | CellFailed, float]]:
    """Run one chunk of cells; returns each cell's ``(metrics, wall_s)``, or
    ``(CellFailed(message), wall_s)`` for a cell whose simulation diverged.

    The task of a Dask worker as well as of the in-process loop (a module-level function,
    so that it pickles by reference). Batched kinds share one wall time, split evenly
    over the chunk's cells. When a batched chunk diverges, its cells run one by one
    through the kind's runner (so only the cells that diverge fail); that is the same
    for every run of the sweep, since a chunk always holds the same cells.

    ``threads``: the threads of each batched call (:func:`workbench.batch.batch_threads`;
    ``None``: the CPUs of the process). A Dask worker gets 1: its own threads already
    run one task per core.
    """
    import jax

    import workbench  # noqa: F401  (sets XLA's flags before JAX starts)
    from experiments.registry import load_kinds, sweep_hooks
    from workbench.batch import batch_threads
    from workbench.simulate import SimulationDiverged

    jax.config.update("jax_enable_x64", True)
    load_kinds()  # a Dask worker process has not imported the kinds yet
    with contextlib.nullcontext() if threads is None else batch_threads(threads):
        t0 = time.perf_counter()
        batched = sweep_hooks(kind).run_chunk
        own = cfgs
        if kind in BATCHED_KINDS:
            batched = _batched_quarter_car  # reads its cfgs only
        elif batched is not None:
            own = [_plain_copy(c) for c in cfgs]  # as run_cell: a kind's code may edit them
        if batched is not None:
            try:
                rows = batched(own, source)
            except SimulationDiverged:
                rows = None  # each cell on its own below, to tell which diverged
            if rows is not None:
                wall = (time.perf_counter() - t0) / len(cfgs)
                return [(r, wall) for r in rows]
        out: list[tuple[dict[str, float] | CellFailed, float]] = []
        for cfg in cfgs:
            t1 = time.perf_counter()
            try:
                res: dict[str, float] | CellFailed = run_cell(kind, cfg, source)
            except SimulationDiverged as exc:
                res = CellFailed(str(exc))
            out.append((res, time.perf_counter() - t1))
        return out


# ------------------------------------------------------------------------------ storage


def _manifest(sweep: Sweep) -> dict:
    man = {
        "sweep": sweep.name,
        "config": sweep.source,
        "config_id": sweep.config_id,
        "kind": sweep.kind,
        "code_version": code_version(),
        "layout": sweep.layout,
        "seeds": list(sweep.seeds) if sweep.seeds is not None else None,
        "cells": [
            {"index": c.index, "key": c.key, "axes": c.axes, "seed": c.seed} for c in sweep.cells
        ],
    }
    if sweep.report_metrics is not None:
        man["report_metrics"] = list(sweep.report_metrics)
    return man


def _manifest_text(man: dict) -> str:
    """The manifest as JSON: indented, with one line per cell (a cell's line made by the
    C encoder, which ``indent`` would turn off: 4096 cells 85 -> 10 ms)."""
    head = {k: v for k, v in man.items() if k != "cells"}
    text = json.dumps(head, indent=2)
    lines = ",\n".join(f"    {json.dumps(c)}" for c in man["cells"])
    cells = f'"cells": [\n{lines}\n  ]' if lines else '"cells": []'
    return f"{text[:-2]},\n  {cells}\n}}\n"


def open_folder(sweep: Sweep, out: Path, resume: bool, folder: Path | None = None) -> Path:
    """The sweep's folder ``out/<sweep>`` (or ``folder``), checked to be this sweep's own
    (or new).

    Raises
    ------
    ConfigError
        If the folder holds anything not written by this sweep config (another sweep's
        results, other files), or this sweep's results without ``resume``.
    """
    folder = out / sweep.name if folder is None else folder
    man = folder / "sweep.json"
    if folder.exists() and not folder.is_dir():
        raise ConfigError(f"{folder}: exists and is not a folder; choose another --out")
    if man.is_file():
        try:
            old = json.loads(man.read_text())
        except (OSError, ValueError) as exc:
            raise ConfigError(f"{man}: unreadable sweep manifest ({exc}); not touched") from exc
        if old.get("config_id") != sweep.config_id:
            raise ConfigError(
                f"{folder}: holds the results of another sweep config ({old.get('config')!r}, "
                f"content id {old.get('config_id')}; this config {sweep.source!r} has id "
                f"{sweep.config_id}); nothing written: choose another --out or 'sweep.name'"
            )
        if not resume:
            raise ConfigError(
                f"{folder}: already holds this sweep's results; `--resume` computes only the "
                "missing cells (or choose another --out)"
            )
    elif folder.is_dir() and any(folder.iterdir()):
        raise ConfigError(
            f"{folder}: is not empty and was not written by `workbench sweep` (no sweep.json); "
            "nothing written: choose another --out or 'sweep.name'"
        )
    (folder / "cells").mkdir(parents=True, exist_ok=True)
    atomic_write_text(man, _manifest_text(_manifest(sweep)))
    # Temporary files of cell writes that a killed run left (ours: only this folder's).
    for tmp in (folder / "cells").glob(".*.json.*"):
        tmp.unlink(missing_ok=True)
    return folder


def _write_cells(cdir: Path, recs: list[dict]) -> None:
    """Write each record to ``cdir/<key>.json``, each file atomically (one chunk's cells:
    one task of the writer thread)."""
    for rec in recs:
        write_json(cdir / f"{rec['key']}.json", rec, indent=None)


def read_cell(path: Path) -> dict | None:
    """A stored cell result, or ``None`` if absent or unreadable."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def write_cells_csv(folder: Path, manifest: dict, records: dict[str, dict] | None = None) -> int:
    """Rebuild ``cells.csv`` from the stored cells in the manifest's order; returns the
    number of rows (cells without a stored result are left out). ``records`` (by key)
    are cells just written, which need not be read back."""
    rows, metric_cols, failed = [], {}, False
    records = records or {}
    for c in manifest["cells"]:
        rec = records.get(c["key"]) or read_cell(folder / "cells" / f"{c['key']}.json")
        if rec is None:
            continue
        rows.append(rec)
        failed = failed or "error" in rec
        for k in rec["metrics"]:
            metric_cols.setdefault(k, None)
    axes = list(manifest["layout"])
    errors = ["error"] if failed else []  # the column only when a cell failed
    head = ["cell", *axes, "seed", *metric_cols, *errors, "wall_s", "key"]
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(head)
    for r in rows:
        w.writerow(
            [
                r["index"],
                *[_fmt(r["axes"].get(a)) for a in axes],
                "" if r["seed"] is None else r["seed"],
                *[_fmt(r["metrics"].get(m)) for m in metric_cols],
                *([r.get("error", "")] if failed else []),
                f"{r['wall_s']:.6g}",
                r["key"],
            ]
        )
    atomic_write_text(folder / "cells.csv", buf.getvalue())
    return len(rows)


def _fmt(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, float):
        return repr(v)  # shortest round-trip form: the CSV holds the exact double
    if isinstance(v, list | dict):
        return _canonical(v)
    return str(v)


@contextlib.contextmanager
def _long_lived_heap() -> Iterator[Callable[[], None]]:
    """Keep the cyclic garbage collector's full passes off what a sweep holds for its
    whole run; yields ``freeze()``, to call once the cells are built.

    A sweep builds its cells (hundreds of thousands of small dicts and lists) and then
    a record per cell; each time the objects made since the last full pass reach a
    quarter of those that survived it, the collector walks every object of the process
    (JAX's included): two such passes took 0.4 s of a 4096-cell sweep. What exists at
    entry, and the cells, go to the collector's permanent generation (:func:`gc.freeze`)
    and back on exit (:func:`gc.unfreeze`). Garbage without cycles is freed at once as
    always; cycles made during the sweep are still collected, by passes that skip the
    frozen objects. When something else has frozen objects already, nothing is frozen
    (``gc.unfreeze`` cannot tell theirs from ours).
    """
    outer = gc.get_freeze_count() == 0

    def freeze() -> None:
        if outer:
            gc.freeze()

    freeze()
    try:
        yield freeze
    finally:
        if outer:
            gc.unfreeze()


# ---------------------------------------------------------------------------- the driver


@dataclass(frozen=True)
class SweepSummary:
    """What a sweep did: cells in all, stored before, computed now; its folder; the wall
    time [s] and its parts (``load_s``: parse and validate every cell, open the folder;
    ``run_s``: the chunks and cell files; ``report_s``: cells.csv, report and plots)."""

    folder: Path
    n_cells: int
    n_stored: int
    n_computed: int
    wall_s: float
    timing: dict[str, float]


def _progress(total: int, quiet: bool | None, desc: str):
    from experiments.progress import progress_bar  # the one bar of the long commands

    # quiet None: a stage of a longer command (reproduce): a transient bar if bars are on
    return progress_bar(total, quiet=quiet, desc=desc, unit="cell", leave=quiet is not None)


def _connect(scheduler: str, timeout_s: float):
    from distributed import Client

    try:
        return Client(scheduler, timeout=f"{timeout_s}s", set_as_default=False)
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(
            f"--scheduler {scheduler!r}: no Dask scheduler answered within {timeout_s:g} s "
            f"({type(exc).__name__}: {exc}); start one (`dask scheduler`) or check the address"
        ) from exc


def _local_cluster(workers: int):
    from distributed import Client, LocalCluster

    cluster = LocalCluster(
        n_workers=workers,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=50,
    )
    client = Client(cluster, set_as_default=False)
    from workbench.batch import keep_freed_memory

    # The workers are this sweep's own processes: they keep freed memory mapped, as the
    # workbench commands do (a cluster given by --scheduler is left as it is).
    client.run(keep_freed_memory)
    return cluster, client


def _results(sweep, chunks, client) -> Iterator[tuple[list[int], list]]:
    """``(cell indices, results)`` of each chunk as it finishes."""
    cells = sweep.cells
    if client is None and sweep.kind in BATCHED_KINDS and len(chunks) > 1:
        # A pipeline of two chunks: one chunk's compiled loops run on the process's
        # cores while the next one's cells, controllers and roads are built and the
        # last one's metrics computed (JAX releases the GIL in the loop); the next
        # chunk's loops queue behind them on run_batch's threads (no lock: JAX compiles
        # a loop once when two threads call it first), so no core waits between chunks.
        # Each chunk computes exactly what it computes alone.
        pool = ThreadPoolExecutor(max_workers=2, thread_name_prefix="sweep-chunk")

        def submit(idx):
            return idx, pool.submit(
                run_chunk, sweep.kind, sweep.source, [cells[i].cfg for i in idx]
            )

        try:
            pending = [submit(idx) for idx in chunks[:2]]
            for nxt in range(2, len(chunks) + 2):
                idx, fut = pending.pop(0)
                res = fut.result()
                if nxt < len(chunks):
                    pending.append(submit(chunks[nxt]))
                yield idx, res
        finally:
            pool.shutdown(wait=False, cancel_futures=True)
        return
    if client is None:
        for idx in chunks:
            yield idx, run_chunk(sweep.kind, sweep.source, [cells[i].cfg for i in idx])
        return
    from distributed import as_completed

    futures = {}
    for idx in chunks:
        f = client.submit(
            run_chunk, sweep.kind, sweep.source, [cells[i].cfg for i in idx], 1, pure=False
        )
        futures[f] = idx
    for f in as_completed(list(futures), loop=client.loop):
        yield futures[f], f.result()


def run_sweep(
    sweep: Sweep | str | Path,
    out: str | Path,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    resume: bool = False,
    quiet: bool | None = False,
    connect_timeout_s: float = CONNECT_TIMEOUT_S,
    on_chunk: Callable[[int], None] | None = None,
    folder: Path | None = None,
) -> SweepSummary:
    """Run every cell of ``sweep`` not yet stored into ``out/<sweep>/``.

    Parameters
    ----------
    sweep : a :class:`Sweep` or the path of a sweep config.
    out : results folder; the sweep writes only ``out/<sweep name>/``.
    workers : run chunks on a Dask ``LocalCluster`` of that many worker processes on
        127.0.0.1 (``None``: in this process).
    scheduler : address of a running Dask scheduler (``tcp://host:port``) instead.
    resume : continue a sweep whose folder exists (only missing cells are computed).
    quiet : no progress bar (it shows only on a terminal anyway); ``None``: a stage of a
        longer command: no summary line, and a transient bar if
        :func:`experiments.progress.showing` turned bars on.
    on_chunk : called with the number of cells stored so far after each chunk.
    folder : write into this folder (new or empty) instead of ``out/<sweep name>/``
        (``workbench reproduce`` runs a sweep in its staging folder).

    Raises
    ------
    ConfigError
        Bad config, a folder that is not this sweep's, a scheduler that does not answer.
    RunError
        A simulation that diverged outside any cell's own run (a cell whose simulation
        diverges is stored as failed, with the message, and the sweep goes on).
    """
    with _long_lived_heap() as freeze:
        return _run_sweep(
            sweep,
            out,
            workers=workers,
            scheduler=scheduler,
            resume=resume,
            quiet=quiet,
            connect_timeout_s=connect_timeout_s,
            on_chunk=on_chunk,
            folder=folder,
            freeze=freeze,
        )


def _run_sweep(
    sweep: Sweep | str | Path,
    out: str | Path,
    *,
    workers: int | None,
    scheduler: str | None,
    resume: bool,
    quiet: bool | None,
    connect_timeout_s: float,
    on_chunk: Callable[[int], None] | None,
    folder: Path | None,
    freeze: Callable[[], None],
) -> SweepSummary:
    from workbench.simulate import SimulationDiverged

    if workers is not None and scheduler is not None:
        raise ConfigError("--workers and --scheduler exclude each other")
    if workers is not None and workers < 1:
        raise ConfigError(f"--workers = {workers} must be at least 1")
    t0 = time.perf_counter()
    if not isinstance(sweep, Sweep):
        sweep = load_sweep(sweep)
    freeze()  # the cells live as long as the sweep
    out = Path(out)
    client = cluster = None
    if scheduler is not None:
        client = _connect(scheduler, connect_timeout_s)  # before anything is written
    try:
        folder = open_folder(sweep, out, resume, folder)
    except BaseException:
        if client is not None:
            client.close()
        raise
    manifest = _manifest(sweep)
    cdir = folder / "cells"
    with os.scandir(cdir) as entries:  # one listing, not a stat per cell
        stored_files = {e.name for e in entries if e.is_file()}
    todo = [c for c in sweep.cells if f"{c.key}.json" not in stored_files]
    n_stored = len(sweep.cells) - len(todo)
    if quiet is False:
        print(
            f"[workbench] sweep {sweep.name}: {len(sweep.cells)} cells, {n_stored} stored, "
            f"{len(todo)} to run",
            file=sys.stderr,
            flush=True,
        )
    done = 0
    records: dict[str, dict] = {}
    t_load = time.perf_counter() - t0
    # Cell files are written by one thread beside the computation (XLA releases the
    # GIL), each atomically; the pool is drained before cells.csv is built.
    writer = ThreadPoolExecutor(max_workers=1, thread_name_prefix="sweep-writer")
    pending = []
    try:
        if workers is not None and todo:
            cluster, client = _local_cluster(workers)
        chunks = plan_chunks(sweep, todo)
        stored = {c.key for c in sweep.cells} - {c.key for c in todo}
        with _progress(len(todo), quiet, sweep.name) as bar:
            for idx, res in _results(sweep, chunks, client):
                new = 0
                batch = []
                for i, (metrics, wall) in zip(idx, res, strict=True):
                    c = sweep.cells[i]
                    if c.key in stored:
                        continue  # a resumed chunk's stored cell: kept as it is
                    new += 1
                    rec = {
                        "index": c.index,
                        "key": c.key,
                        "axes": c.axes,
                        "seed": c.seed,
                        "metrics": {} if isinstance(metrics, CellFailed) else metrics,
                        "wall_s": wall,
                    }
                    if isinstance(metrics, CellFailed):
                        rec["error"] = metrics.message
                    records[c.key] = rec
                    batch.append(rec)
                pending.append(writer.submit(_write_cells, cdir, batch))
                done += new
                bar.update(new)
                if on_chunk is not None:
                    on_chunk(n_stored + done)
    except SimulationDiverged as exc:
        raise RunError(f"{sweep.source}: sweep {sweep.name!r}: {exc}") from exc
    finally:
        writer.shutdown(wait=True)
        if client is not None:
            client.close()
        if cluster is not None:
            cluster.close()
        for f in pending:
            f.result()  # a failed write (disk full) is an error, not a missing cell
        t_run = time.perf_counter() - t0 - t_load
        write_cells_csv(folder, manifest, records)
    from experiments.sweep_report import write_report

    write_report(folder, records)
    t_all = time.perf_counter() - t0
    timing = {"load_s": t_load, "run_s": t_run, "report_s": t_all - t_load - t_run}
    return SweepSummary(folder, len(sweep.cells), n_stored, done, t_all, timing)


# ------------------------------------------------------------- sweeps in `workbench reproduce`


def check_experiment(sweep: Sweep) -> None:
    """Check, before any cell runs, that ``sweep`` fits its kind's summary hook
    (:class:`experiments.registry.SweepHooks`); a kind without one needs nothing.

    Raises
    ------
    ConfigError
        Naming the file and the ``[sweep]`` key that does not fit.
    """
    from experiments.registry import sweep_hooks

    check = sweep_hooks(sweep.kind).check
    if check is not None:
        check(sweep)


def _generic_summary(sweep: Sweep, records: list[dict], folder: Path):
    """The sweep's own report (docs/sweeps.md) as the experiment's section, and the
    means over seeds of every cell's metrics as its ``metrics.json`` (cell label ->
    ``"<controller>/<metric>"`` -> mean)."""
    from experiments.results import ExperimentResult
    from experiments.sweep_report import aggregate

    metrics: dict[str, dict[str, float]] = {}
    for g in aggregate(records, list(sweep.axis_names)):
        label = ", ".join(f"{a} = {_fmt(g['axes'].get(a))}" for a in sweep.axis_names)
        metrics[label or "all"] = {m: mean for m, (mean, _se) in g["metrics"].items()}
    lines = (folder / "report.md").read_text().splitlines()
    # one heading level down: the section sits under the reproduction's title
    body = [f"#{ln}" if ln.startswith("#") else ln for ln in lines]
    title = sweep.cells[0].cfg.get("title")
    if title and body and body[0].startswith("## "):
        body[0] = f"## {title}"
    return ExperimentResult(sweep.name, "\n".join(body) + "\n", metrics)


def sweep_experiment(sweep: Sweep, folder: Path, *, quiet: bool | None = None):
    """Run every cell of ``sweep`` into the new or empty ``folder`` (sweep.json, cells/,
    cells.csv, report.md, plots) and summarise it as an experiment:
    an :class:`experiments.results.ExperimentResult` from the kind's summary hook
    (which may write more files into ``folder``), or from the generic sweep report.

    ``workbench reproduce`` calls it with its staging folder, so that a failed or
    killed sweep leaves the earlier experiment folder as it was.
    """
    from experiments.registry import sweep_hooks

    folder = Path(folder)
    s = run_sweep(sweep, folder.parent, quiet=quiet, folder=folder)
    records = [read_cell(folder / "cells" / f"{c.key}.json") for c in sweep.cells]
    missing = [c.index for c, r in zip(sweep.cells, records, strict=True) if r is None]
    if missing:
        raise RunError(f"{sweep.source}: sweep {sweep.name!r}: cells {missing[:5]} not stored")
    failed = [r for r in records if "error" in r]
    if failed:  # an experiment of the reproduction has no failed cells
        raise RunError(
            f"{sweep.source}: sweep {sweep.name!r}: {len(failed)} cells diverged; cell "
            f"{failed[0]['index']}: {failed[0]['error']}"
        )
    summary = sweep_hooks(sweep.kind).summary
    if summary is None:
        res = _generic_summary(sweep, records, folder)
    else:
        res = summary(sweep, records, folder)
    res.timing = {**{f"sweep_{k}": v for k, v in s.timing.items()}, **res.timing}
    return res
