"""The ``workbench`` command: run experiment configs and compare results folders.

``workbench run CONFIG``, ``workbench reproduce``, ``workbench sweep CONFIG``,
``workbench report DIR``, ``workbench identify CONFIG ...``,
``workbench compare A B``, ``workbench kinds [KIND]``, ``workbench export CONFIG --out
DIR``. Errors a user can cause (a config, data file or argument) print one line and
exit with code 2; a run that fails at run time (a diverged simulation) exits with code
1; Ctrl-C exits with 130 and keeps the experiments that had finished. ``--debug``
shows the traceback instead.
"""

from __future__ import annotations

import argparse
import contextlib
import re
import shutil
import sys
import time
import warnings
from pathlib import Path

# Only light modules at import time: JAX and the experiment kinds load when a command
# needs them, so that `workbench --help` returns at once.
from experiments.compare import CompareError, add_compare_command
from experiments.config import ConfigError, Field, RunError, Tagged, load_toml, validate
from experiments.export import add_export_command
from experiments.identify_cli import add_identify_command
from experiments.malloc import one_malloc_arena
from experiments.progress import progress_bar, showing
from experiments.registry import load_kinds, runners
from experiments.results import (
    OUT_HELP,
    ExperimentResult,
    clean_leftovers,
    commit_dir,
    merge_report,
    results_lock,
    staging_dir,
    write_json,
)

__all__ = ["NAME_PATTERN", "main", "parse_config", "parse_data", "run_config", "run_configs"]

# An experiment name is a plain folder name in the results folder.
NAME_PATTERN = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]*")

COMMON = {
    "kind": Field((str,), required=True, doc="experiment kind"),
    "name": Field((str,), doc="experiment name (default: file stem)"),
    "title": Field((str,), default="", doc="heading in report.md"),
    "reproduce": Field((bool,), default=True, doc="part of `workbench reproduce`"),
    "order": Field((int,), default=100, doc="position in `workbench reproduce` and report.md"),
}


def parse_config(path: Path) -> tuple[dict, str]:
    """Load and validate one config; returns ``(cfg, source)``."""
    source = str(path)
    data = load_toml(path)
    if "sweep" in data:
        raise ConfigError(
            f"{source}: key 'sweep': a config with a [sweep] table is a sweep; run it with "
            "`workbench sweep`"
        )
    return parse_data(data, source, path.stem), source


def parse_data(data: dict, source: str, stem: str) -> dict:
    """Validate one config's parsed TOML ``data`` (from file ``source``, whose stem names
    the experiment when ``name`` is not set); returns the config with defaults filled in.
    """
    from experiments.plants import integration_substeps, upgrade_legacy_tables

    kinds = runners()
    kind = data.get("kind")
    if not isinstance(kind, str) or kind not in kinds:
        raise ConfigError(
            f"{source}: key 'kind' = {kind!r} is not a known experiment kind; allowed: "
            f"{', '.join(sorted(kinds))}"
        )
    _, schema = kinds[kind]
    plant = schema.get("plant")
    if isinstance(plant, Tagged) or "simulation" in schema:
        data, notes = upgrade_legacy_tables(
            data, plant.default if isinstance(plant, Tagged) else None, source
        )
        for note in notes:
            warnings.warn(note, FutureWarning, stacklevel=2)
    cfg = validate(data, {**COMMON, **schema}, source)
    if isinstance(cfg.get("simulation"), dict) and "integration_rate_hz" in cfg["simulation"]:
        integration_substeps(cfg["simulation"], source)
    if cfg["name"] is None:
        cfg["name"] = stem
    if not NAME_PATTERN.fullmatch(cfg["name"]):
        raise ConfigError(
            f"{source}: key 'name' = {cfg['name']!r} is not allowed: an experiment name is a "
            "folder name of letters, digits, '_', '-', '.' and '+', not starting with '.', "
            "'-' or '+' (for a config without 'name', its file stem)"
        )
    return cfg


def run_configs(
    paths: list[Path],
    out: Path,
    *,
    report_title: str,
    retitle: bool = False,
    quiet: bool | None = True,
    sweeps: bool = False,
) -> list[ExperimentResult]:
    """Run configs into ``out``; each experiment folder appears only once complete.

    ``quiet = False`` shows a progress bar over the experiments on a terminal
    (:func:`experiments.progress.progress_bar`); ``None`` follows
    :func:`experiments.progress.showing`. ``sweeps = True`` (``workbench reproduce``)
    runs a config with a ``[sweep]`` table as a sweep
    (:func:`experiments.sweep.sweep_experiment`): its folder holds the sweep's files
    beside ``metrics.json``; otherwise such a config is refused.

    Every config is validated, and the experiment names checked for repeats, before
    anything runs. Each finished experiment is committed and its section merged into
    ``out/report.md`` (:func:`experiments.results.merge_report`) at once, so a run
    that fails later keeps it; the failing config is named on stderr and in the
    error. Other experiments and sections already in ``out`` are kept. If ``out`` did
    not exist and nothing finished, nothing is left behind.

    Raises
    ------
    ConfigError
        For a bad config, data file or parameter (model and simulation parameter
        errors, the memory limit, raised while running, are named with the config).
    RunError
        For a simulation that diverged; names the config, the experiment, the run
        (controller, seed), the time and the state.
    """
    from identification.data import DataError
    from workbench.simulate import SimulationDiverged
    from workbench.validate import ParameterError

    load_kinds()
    # validate everything (every cell of a sweep) before running anything
    parsed = [_parse_experiment(p, sweeps) for p in paths]
    seen: dict[str, str] = {}
    for cfg, source, _ in parsed:
        if cfg["name"] in seen:
            raise ConfigError(
                f"{source}: key 'name' = {cfg['name']!r} is also the name of {seen[cfg['name']]}; "
                "experiment names must differ (each is a folder of the results)"
            )
        seen[cfg["name"]] = source
    parsed.sort(key=lambda item: (item[0]["order"], item[0]["name"]))
    created = not out.exists()
    removed, reported = clean_leftovers(out)
    for name in removed:
        print(f"[workbench] removed {out / name}, left by a run that was killed", file=sys.stderr)
    for name in reported:
        print(
            f"[workbench] note: {out / name} looks left by an interrupted run; remove it by "
            "hand once no run writes into this folder",
            file=sys.stderr,
        )
    results: list[ExperimentResult] = []
    bar = progress_bar(len(parsed), quiet=quiet, desc="experiments", unit="exp")
    try:
        for cfg, source, sweep in parsed:
            bar.set_postfix_str(cfg["name"])
            runner, _ = runners()[cfg["kind"]]
            stage = staging_dir(out, cfg["name"])
            t0 = time.perf_counter()
            try:
                if sweep is None:
                    res = runner(cfg, source, stage)
                else:
                    from experiments.sweep import sweep_experiment

                    res = sweep_experiment(sweep, stage)
                # The one writer of the metrics contract (README, "Results"); wall-clock
                # times apart, so that metrics.json depends only on config and seeds.
                write_json(stage / "metrics.json", res.metrics)
                timing = {"run_s": time.perf_counter() - t0, **res.timing}
                write_json(stage / "timing.json", timing)
            except BaseException as exc:
                shutil.rmtree(stage, ignore_errors=True)
                kept = f"; kept: {', '.join(r.name for r in results)}" if results else ""
                print(f"[workbench] {cfg['name']}: failed ({source}){kept}", file=sys.stderr)
                if isinstance(exc, SimulationDiverged):
                    raise RunError(f"{source}: experiment {cfg['name']!r}: {exc}") from exc
                if isinstance(exc, ParameterError | DataError) and not isinstance(exc, ConfigError):
                    raise ConfigError(f"{source}: {exc}") from exc
                if not isinstance(exc, ConfigError):  # a config error names its file
                    exc.add_note(f"while running {source}")
                raise
            section = (cfg["name"], cfg["order"], res.report_md)
            with results_lock(out):
                commit_dir(stage, out / cfg["name"])
                merge_report(out / "report.md", report_title, [section], retitle=retitle)
            # above the bar on a terminal; a plain line otherwise
            bar.write(f"[workbench] {cfg['name']}: done in {time.perf_counter() - t0:.1f} s")
            sys.stdout.flush()
            bar.update(1)
            results.append(res)
    except BaseException:
        if created and not results:
            # only if still empty: a concurrent run may have committed into it meanwhile
            with contextlib.suppress(OSError):
                out.rmdir()
        raise
    finally:
        bar.close()
    return results


def _parse_experiment(path: Path, sweeps: bool) -> tuple[dict, str, object]:
    """``(cfg, source, sweep)`` of one config: ``sweep`` is the validated
    :class:`experiments.sweep.Sweep` of a config with a ``[sweep]`` table (allowed only
    with ``sweeps``), whose first cell's config stands for the experiment; else ``None``."""
    if not (sweeps and "sweep" in load_toml(path)):
        return (*parse_config(path), None)
    from experiments.sweep import check_experiment, load_sweep

    sweep = load_sweep(path)
    check_experiment(sweep)
    cfg = dict(sweep.cells[0].cfg)
    cfg["name"] = sweep.name
    return cfg, sweep.source, sweep


def run_config(path: Path, out: Path) -> ExperimentResult:
    """Run one config file into ``out``."""
    return run_configs([path], out, report_title=f"Workbench report: {path.name}")[0]


def describe_schema(schema: dict, prefix: str = "") -> list[str]:
    """One line per config key: dotted name, what is allowed, default."""
    lines = []
    for k, spec in schema.items():
        item = spec[0] if isinstance(spec, list) else spec
        sub = f"{prefix}{k}[]." if isinstance(spec, list) else f"{prefix}{k}."
        if isinstance(item, Tagged):
            lines += describe_schema(item.common, sub)
            for value, keys in sorted(item.variants().items()):
                lines.append(f"  {sub}* with {item.tag} = {value!r}:")
                lines += describe_schema(keys, sub)
        elif isinstance(item, dict):
            lines += describe_schema(item, sub)
        else:
            default = "required" if spec.required else f"default {spec.default!r}"
            doc = f"  ({spec.doc})" if spec.doc else ""
            lines.append(f"  {prefix}{k}: {spec.describe()}; {default}{doc}")
    return lines


def _default_experiments() -> Path:
    return Path.cwd() / "experiments"


def build_parser() -> argparse.ArgumentParser:
    """The argument parser (imports nothing heavy, so ``--help`` is fast)."""
    ap = argparse.ArgumentParser(
        prog="workbench",
        description="Run experiment configs of the MR-suspension workbench and compare "
        "results folders.",
        epilog="Exit codes: 0 done, 1 a run failed at run time, 2 bad input (config, data "
        "file, argument). `workbench COMMAND --help` explains each command.",
    )
    ap.add_argument("--debug", action="store_true", help="show the Python traceback of an error")
    sub = ap.add_subparsers(dest="command", required=True, metavar="COMMAND")
    p_run = sub.add_parser(
        "run",
        help="run one experiment config",
        description="Run one experiment config (TOML) into a results folder; "
        "`workbench kinds` lists the kinds and their keys.",
    )
    p_run.add_argument("config", type=Path, help="experiment config file (TOML)")
    p_run.add_argument("--out", type=Path, default=Path("results"), help=OUT_HELP)
    p_run.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bars (they show only on a terminal anyway)",
    )
    p_rep = sub.add_parser(
        "reproduce",
        help="run every reproduction config of the paper",
        description="Run every config of a folder whose 'reproduce' is true (the "
        "paper's studies), in their 'order'; report.md collects one section each. A "
        "config with a [sweep] table runs as a sweep into its experiment folder "
        "(docs/sweeps.md).",
    )
    p_rep.add_argument("--out", type=Path, default=Path("results"), help=OUT_HELP)
    p_rep.add_argument(
        "--quiet",
        action="store_true",
        help="no progress bar over the experiments (it shows only on a terminal anyway)",
    )
    p_rep.add_argument(
        "--experiments",
        type=Path,
        default=None,
        help="folder of *.toml configs (default: experiments/ in the current folder)",
    )
    p_kinds = sub.add_parser(
        "kinds",
        help="list experiment kinds and their config keys",
        description="List every experiment kind with its config keys, allowed values and defaults.",
    )
    p_kinds.add_argument(
        "kind", nargs="?", default=None, help="the one kind to describe (default: all)"
    )
    add_compare_command(sub)
    add_identify_command(sub)
    add_export_command(sub)
    p_sw = sub.add_parser(
        "sweep",
        help="run a sweep config (a config with a [sweep] table)",
        description="Run every cell of a sweep config into DIR/<sweep>/ (cells/, cells.csv, "
        "report.md, plots; docs/sweeps.md). Every cell is validated before any runs.",
    )
    p_sw.add_argument("config", type=Path, help="sweep config file (TOML with a [sweep] table)")
    p_sw.add_argument(
        "--out",
        type=Path,
        default=Path("results"),
        help="results folder (default: results/); the sweep writes only DIR/<sweep>/ and "
        "refuses a folder written by another sweep config",
    )
    where = p_sw.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, default=None, help="run on a local Dask cluster of N processes"
    )
    where.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="run on an existing Dask cluster (tcp://host:port)",
    )
    p_sw.add_argument("--resume", action="store_true", help="compute only the cells not yet stored")
    p_sw.add_argument("--quiet", action="store_true", help="no progress bar")
    p_srep = sub.add_parser(
        "report",
        help="rebuild the report and plots of stored sweep results",
        description="Rebuild cells.csv, report.md and the plots of every sweep in DIR (or "
        "of the sweep folder DIR) from the stored cells, without recomputing.",
    )
    p_srep.add_argument("dir", type=Path, help="results folder of `workbench sweep` (its --out)")
    return ap


def _sweep(args: argparse.Namespace) -> None:
    from experiments.sweep import run_sweep

    s = run_sweep(
        args.config,
        args.out,
        workers=args.workers,
        scheduler=args.scheduler,
        resume=args.resume,
        quiet=args.quiet,
    )
    if not args.quiet:
        print(
            f"[workbench] sweep {s.folder.name}: {s.n_computed} cells computed, "
            f"{s.n_stored} were stored, in {s.wall_s:.1f} s; report: {s.folder / 'report.md'}",
            flush=True,
        )


def _reproduce(args: argparse.Namespace) -> None:
    folder = args.experiments or _default_experiments()
    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such folder of configs (option --experiments)")
    paths = sorted(folder.glob("*.toml"))
    if not paths:
        raise ConfigError(f"{folder}: no *.toml configs found")
    # A config with a [sweep] table runs as a sweep into its experiment folder.
    keep = [p for p in paths if load_toml(p).get("reproduce", True)]
    run_configs(
        keep,
        args.out,
        report_title="Reproduction of the seed paper",
        retitle=True,
        quiet=args.quiet,
        sweeps=True,
    )
    print(f"[workbench] report written to {args.out / 'report.md'}")


def _kinds(args: argparse.Namespace) -> None:
    load_kinds()
    kinds = runners()
    if args.kind is not None and args.kind not in kinds:
        raise ConfigError(
            f"kind {args.kind!r} is not known; known kinds: {', '.join(sorted(kinds))}"
        )
    for name, (_, schema) in sorted(kinds.items()):
        if args.kind in (None, name):
            print(f"kind = {name!r}")
            print("\n".join(describe_schema({**COMMON, **schema})))


def main(argv: list[str] | None = None) -> int:
    """Entry point of the ``workbench`` console command; returns the exit code."""
    args = build_parser().parse_args(argv)
    try:
        if args.command in ("run", "reproduce", "sweep"):
            # A simulating command owns its process: its threads share glibc's main
            # arena, set before JAX's backend starts its threads (experiments.malloc).
            one_malloc_arena()
        if args.command in ("run", "reproduce", "identify", "kinds", "sweep", "report"):
            import jax

            # The workbench's references and calibrations are float64 throughout.
            jax.config.update("jax_enable_x64", True)
        if args.command in ("run", "reproduce", "sweep"):
            from workbench.batch import keep_freed_memory

            # A simulating command owns its process: batched calls reuse freed memory
            # instead of faulting fresh pages in on every call (docs/scaling.md).
            keep_freed_memory()
        # Bars on a terminal unless --quiet; inner stages (tuning steps, fits) too.
        with showing(not getattr(args, "quiet", False)):
            if args.command == "run":
                run_config(args.config, args.out)
            elif args.command == "reproduce":
                _reproduce(args)
            elif args.command == "kinds":
                _kinds(args)
            elif args.command == "sweep":
                _sweep(args)
            elif args.command == "report":
                from experiments.sweep_report import report_folder

                for path in report_folder(args.dir):
                    print(f"[workbench] report written to {path}")
            else:
                return int(args.func(args) or 0)
    except BrokenPipeError:
        # Output piped into a reader that stopped (``| head``): not an error of ours.
        sys.stderr.close()
        return 0
    except KeyboardInterrupt:
        if args.debug:
            raise
        print("workbench: interrupted; experiments that had finished are kept", file=sys.stderr)
        return 130
    except (ConfigError, CompareError) as exc:
        if args.debug:
            raise
        print(f"workbench: error: {exc}", file=sys.stderr)
        return 2
    except RunError as exc:
        if args.debug:
            raise
        print(f"workbench: run failed: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
