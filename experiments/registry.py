"""Experiment kinds.

A config file names its ``kind``; the runner registered under that name turns
the validated config into a results folder. Each kind module of this package
registers itself with :func:`register_kind` when imported; :func:`load_kinds`
imports them all by static import (no module names as strings). A new kind is
one module in ``experiments/`` plus one line in :func:`load_kinds`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

__all__ = ["load_kinds", "register_kind", "runners"]

_KINDS: dict[str, tuple[Callable[..., Any], dict]] = {}


def register_kind(name: str, schema: dict):
    """Decorator: register ``runner(cfg, source, out_dir) -> ExperimentResult``.

    ``schema`` (see :mod:`experiments.config`) validates every key of a config
    whose ``kind = name`` besides the common ``kind``, ``name``, ``title``.
    """

    def deco(fn):
        _KINDS[name] = (fn, schema)
        return fn

    return deco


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
    )


def runners() -> dict[str, tuple[Callable[..., Any], dict]]:
    """Registered experiment kinds."""
    return dict(_KINDS)
