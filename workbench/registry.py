"""Experiment kinds and CLI plugins.

A config file names its ``kind``; the runner registered under that name turns
the validated config into a results folder. Packages that build on
``workbench`` (identification, estimation, design) register their kinds and
sub-commands when their plugin module is imported; ``workbench`` itself never
imports them statically.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any

__all__ = ["PLUGIN_MODULES", "load_plugins", "register_command", "register_kind", "runners"]

# Modules imported (if installed) before the CLI dispatches.
PLUGIN_MODULES = (
    "workbench.studies",
    "workbench.full_studies",
    "identification.plugin",
    "estimation.plugin",
    "design.plugin",
)

_KINDS: dict[str, tuple[Callable[..., Any], dict]] = {}
_COMMANDS: dict[str, Callable[[Any], None]] = {}


def register_kind(name: str, schema: dict):
    """Decorator: register ``runner(cfg, source, out_dir) -> ExperimentResult``.

    ``schema`` (see :mod:`workbench.config`) validates every key of a config
    whose ``kind = name`` besides the common ``kind``, ``name``, ``title``.
    """

    def deco(fn):
        _KINDS[name] = (fn, schema)
        return fn

    return deco


def register_command(name: str):
    """Decorator: register ``add(subparsers)`` that adds a CLI sub-command."""

    def deco(fn):
        _COMMANDS[name] = fn
        return fn

    return deco


def load_plugins() -> None:
    """Import every available plugin module (missing top-level packages are skipped)."""
    for mod in PLUGIN_MODULES:
        try:
            importlib.import_module(mod)
        except ModuleNotFoundError as exc:
            if exc.name is None or not mod.startswith(exc.name.split(".")[0]):
                raise
            if exc.name not in (mod, mod.split(".")[0]):
                raise


def runners() -> dict[str, tuple[Callable[..., Any], dict]]:
    """Registered experiment kinds."""
    return dict(_KINDS)


def commands() -> dict[str, Callable[[Any], None]]:
    """Registered extra CLI sub-commands."""
    return dict(_COMMANDS)
