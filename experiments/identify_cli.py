"""``workbench identify CONFIG.toml [CONFIG ...] --out DIR``: run identification configs."""

from __future__ import annotations

import argparse
from pathlib import Path

from experiments.config import ConfigError, load_toml
from experiments.results import OUT_HELP

__all__ = ["add_identify_command", "identify"]


def identify(args: argparse.Namespace) -> int:
    """Run the given identification configs into ``args.out`` (atomic per experiment)."""
    from experiments.cli import run_configs
    from experiments.identify import IDENTIFY_KINDS

    for path in args.config:
        kind = load_toml(path).get("kind")
        if kind not in IDENTIFY_KINDS:
            raise ConfigError(
                f"{path}: key 'kind' = {kind!r} is not an identification kind; allowed: "
                f"{', '.join(IDENTIFY_KINDS)} (use `workbench run` for other kinds)"
            )
    # One bar over the configs (more than one), and one over each fit's starts.
    run_configs(
        list(args.config),
        args.out,
        report_title="Identification report",
        quiet=True if len(args.config) == 1 else None,
    )
    print(f"[workbench] report written to {args.out / 'report.md'}")
    return 0


def add_identify_command(subparsers) -> None:
    """Add the ``identify`` sub-command to the workbench CLI."""
    p = subparsers.add_parser(
        "identify",
        help="fit damper / benchmark models to data",
        description="Run identification configs (kinds identify_*); every data file is "
        "read and checked before any fit.",
    )
    p.add_argument("config", type=Path, nargs="+", help="identification config file(s) (TOML)")
    p.add_argument("--out", type=Path, default=Path("results"), help=OUT_HELP)
    p.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bars (they show only on a terminal anyway)",
    )
    p.set_defaults(func=identify)
