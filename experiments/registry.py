"""Experiment kinds.

A config file names its ``kind``; the runner registered under that name turns
the validated config into a results folder. Each kind module of this package
registers itself with :func:`register_kind` when imported; :func:`load_kinds`
imports them all by static import (no module names as strings). A new kind is
one module in ``experiments/`` plus one line in :func:`load_kinds`.

A kind may also say how sweeps treat its cells (:class:`SweepHooks`): a batched chunk
runner, so that the cells of a chunk run as one vmapped batch, and a summary that turns
a sweep's stored cells into the experiment's report section and ``metrics.json`` when
the sweep runs in ``workbench reproduce`` (docs/sweeps.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

__all__ = ["SweepHooks", "load_kinds", "register_kind", "runners", "sweep_hooks"]

_KINDS: dict[str, tuple[Callable[..., Any], dict]] = {}
_SWEEP_HOOKS: dict[str, SweepHooks] = {}


@dataclass(frozen=True)
class SweepHooks:
    """How ``workbench sweep`` and ``workbench reproduce`` treat a kind's cells.

    Attributes
    ----------
    chunk_key : ``chunk_key(cfg) -> str`` of a cell's resolved config; cells with equal
        keys may share one chunk (of at most ``runs_per_chunk`` cells, in the sweep's
        cell order).
    run_chunk : ``run_chunk(cfgs, source) -> list[dict[str, float]]``: every cell of a
        chunk in one batched call; each cell's metrics, flattened
        (``"<controller>/<metric>"``, SI units).
    check : ``check(sweep) -> None``: raises ``ConfigError`` (naming the file and the
        ``[sweep]`` key) when the axes of a :class:`experiments.sweep.Sweep` do not fit
        ``summary``; called before any cell runs in ``workbench reproduce``.
    summary : ``summary(sweep, records, out_dir) -> ExperimentResult``: the
        experiment's report section and metrics from the stored cell records (in the
        sweep's cell order); it may write files (plots, tables) into ``out_dir``.
    """

    chunk_key: Callable[[dict], str] | None = None
    run_chunk: Callable[[list[dict], str], list[dict[str, float]]] | None = None
    check: Callable[[Any], None] | None = None
    summary: Callable[..., Any] | None = None


def register_kind(name: str, schema: dict, *, sweep: SweepHooks | None = None):
    """Decorator: register ``runner(cfg, source, out_dir) -> ExperimentResult``.

    ``schema`` (see :mod:`experiments.config`) validates every key of a config
    whose ``kind = name`` besides the common ``kind``, ``name``, ``title``; ``sweep``
    says how sweeps batch and summarise the kind's cells (default: one cell per chunk
    through ``runner``, the generic sweep report).
    """
    if sweep is not None and (sweep.chunk_key is None) != (sweep.run_chunk is None):
        raise ValueError(
            f"kind {name!r}: SweepHooks needs both chunk_key and run_chunk, or neither"
        )

    def deco(fn):
        _KINDS[name] = (fn, schema)
        if sweep is not None:
            _SWEEP_HOOKS[name] = sweep
        else:
            _SWEEP_HOOKS.pop(name, None)
        return fn

    return deco


def sweep_hooks(kind: str) -> SweepHooks:
    """The sweep hooks of ``kind`` (all ``None`` when it registered none)."""
    return _SWEEP_HOOKS.get(kind, SweepHooks())


def load_kinds() -> None:
    """Import every experiment-kind module, which registers its kinds."""
    # Imported here, not at the top: each of these modules imports this one.
    from experiments import (  # noqa: F401
        control_benchmark,
        estimation_full_vehicle,
        estimation_qc,
        full_vehicle,
        identify,
        quarter_car,
        table3,
        tuning,
        tuning_quarter_car,
    )


def runners() -> dict[str, tuple[Callable[..., Any], dict]]:
    """Registered experiment kinds."""
    return dict(_KINDS)
