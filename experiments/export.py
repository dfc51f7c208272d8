"""``workbench export``: a controller of a config (or of an earlier export) to C99.

``workbench export CONFIG_OR_JSON --out DIR [--float32|--float64] [--prefix NAME]``
reads an experiment config (a TOML with ``[[controllers]]`` tables, the controller
picked by ``--controller`` when it has several exportable ones), a single controller
table (``type = ...`` at the top, with optional ``[plant]``, ``[simulation]`` and
``[sensors]`` tables) or the ``NAME.json`` of an earlier export, and writes
``NAME.h``, ``NAME.c`` and ``NAME.json`` into ``DIR``. Full-vehicle controllers take
the paper's estimator (``--estimator paper``, the default) or the steady-state Kalman
filter (``--estimator kalman``, which needs ``speed_kmh``). A ``qp_mpc`` table (either
plant, no preview) becomes self-contained C with its box-QP solver
(:mod:`design.export.qp_mpc`), on the plant state and the road.

``NAME.json`` holds the configuration the code came from (``config``: kind, plant,
simulation, sensors, speed, estimator and the controller table), the gains, limits and
rate of the generated code, and the provenance: the workbench's git commit, config hash (SHA-256 of
the canonical JSON of ``config``), source file, date, and the metrics at tuning when
the source carries them. An export from a ``NAME.json`` whose ``config`` no longer
matches its hash, or whose gains differ from those the config gives, is refused
unless ``--force``. Files are written into a temporary folder beside ``DIR`` and
renamed into place only when complete.
"""

from __future__ import annotations

import argparse
import datetime
import hashlib
import json
import math
import shutil
import subprocess
import tempfile
from pathlib import Path

from experiments.config import ConfigError, load_toml, validate

__all__ = [
    "EXPORT_FORMAT",
    "ExportRequest",
    "add_export_command",
    "build_export",
    "config_hash",
    "controller_table",
    "export",
    "load_export",
    "resolve_source",
]

EXPORT_FORMAT = "workbench-export/1"
ESTIMATORS = ("paper", "kalman")


def config_hash(config: dict) -> str:
    """SHA-256 of the canonical JSON (sorted keys, no spaces) of an export's ``config``."""
    text = json.dumps(config, sort_keys=True, separators=(",", ":"), allow_nan=True)
    return hashlib.sha256(text.encode()).hexdigest()


def _git_commit(where: Path) -> str:
    """The commit of the repository holding ``where`` (``-dirty`` with uncommitted
    changes to tracked files), or ``"unknown"`` outside one."""
    folder = where if where.is_dir() else where.parent
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=folder, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=folder,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


class ExportRequest(dict):
    """What to export: ``config`` (JSON-able, hashed), ``source`` (the file) and
    ``previous`` (the ``NAME.json`` it came from, if any)."""


def _kind_schema(kind: str | None) -> dict:
    from experiments.controllers import controller_schema
    from experiments.full_vehicle import SENSOR_SCHEMA
    from experiments.plants import SIMULATION_SCHEMA, plant_schema
    from experiments.registry import load_kinds, runners

    if kind is None:
        return {
            "plant": plant_schema("quarter_car", "full_vehicle"),
            "simulation": SIMULATION_SCHEMA,
            "sensors": SENSOR_SCHEMA,
            "controllers": [controller_schema()],
        }
    load_kinds()
    schema = runners()[kind][1]
    if "controllers" not in schema or "plant" not in schema:
        raise ConfigError(
            f"kind {kind!r} has no [[controllers]] tables or no [plant] table to export from"
        )
    return schema


def _validate_config(config: dict, source: str) -> dict:
    """Re-validate an export's ``config`` (from NAME.json) against its kind's schema."""
    kind = config.get("kind")
    schema = _kind_schema(kind)
    # a validated table holds None for keys left at their defaults; absent keys again
    config = {
        k: ({kk: vv for kk, vv in v.items() if vv is not None} if isinstance(v, dict) else v)
        for k, v in config.items()
    }
    out = dict(config)
    item = schema["controllers"][0]
    table = validate(config.get("controller", {}), item, source, "config.controller.")
    out["controller"] = {k: v for k, v in table.items() if v is not None}  # as written
    out["plant"] = validate(config.get("plant", {}), schema["plant"], source, "config.plant.")
    out["simulation"] = validate(
        config.get("simulation", {}), schema["simulation"], source, "config.simulation."
    )
    if "sensors" in schema and config.get("sensors") is not None:
        out["sensors"] = validate(config["sensors"], schema["sensors"], source, "config.sensors.")
    return out


def _pick(tables: list[dict], name: str | None, source: str, plant_type: str) -> tuple[int, dict]:
    from design.export.codegen import EXPORTABLE

    if name is not None:
        for i, c in enumerate(tables):
            if c.get("name") == name:
                return i, c
        raise ConfigError(
            f"{source}: option --controller = {name!r} names no [[controllers]] table; allowed: "
            + ", ".join(repr(c.get("name")) for c in tables)
        )
    ok = [(i, c) for i, c in enumerate(tables) if c["type"] in EXPORTABLE[plant_type]]
    if len(tables) == 1:
        return 0, tables[0]
    if len(ok) == 1:
        return ok[0]
    raise ConfigError(
        f"{source}: {len(tables)} [[controllers]] tables; choose one with --controller; "
        "allowed: " + ", ".join(repr(c.get("name")) for c in tables)
    )


def resolve_source(
    path: Path, controller: str | None = None, estimator: str | None = None
) -> ExportRequest:
    """The export request of a config, a single controller table or a NAME.json.

    Raises
    ------
    ConfigError
        For a file that is none of these, a bad key or value (named), or an ambiguous
        controller.
    """
    source = str(path)
    if path.suffix == ".json":
        doc = load_export(path)
        config = _validate_config(doc["config"], source)
        if estimator is not None and estimator != config.get("estimator"):
            config["estimator"] = _estimator_option(estimator, config["plant"]["type"], source)
        return ExportRequest(config=config, source=source, previous=doc)
    data = load_toml(path)
    if "kind" in data:
        from experiments.cli import parse_config
        from experiments.registry import load_kinds

        load_kinds()
        cfg, _ = parse_config(path)
        tables = cfg.get("controllers") or []
        if not tables:
            raise ConfigError(f"{source}: no [[controllers]] table to export")
        kind = cfg["kind"]
    elif "type" in data:
        tables_data = {k: v for k, v in data.items() if k not in ("plant", "simulation", "sensors")}
        rest = {k: data[k] for k in ("plant", "simulation", "sensors") if k in data}
        schema = _kind_schema(None)
        tables_data.setdefault("name", path.stem)
        cfg = validate({**rest, "controllers": [tables_data]}, schema, source)
        tables = cfg["controllers"]
        kind = None
    else:
        raise ConfigError(
            f"{source}: neither an experiment config (key 'kind' with [[controllers]] tables) "
            "nor a controller table (key 'type'); allowed: one of these, or an exported NAME.json"
        )
    plant_type = cfg["plant"]["type"]
    i, table = _pick(tables, controller, source, plant_type)
    gains_file = table.get("from_gains")
    if gains_file is not None:
        # the export records the values the C holds: the table with its gains.json
        # merged in (NAME.json then needs no other file), and where they came from
        from experiments.controllers import BuildContext, apply_gains

        ctx = BuildContext(plant_type, None, source, f"controllers[{i}]")
        table = {k: v for k, v in apply_gains(table, ctx).items() if k != "from_gains"}
    config = {
        "kind": kind,
        "plant": cfg["plant"],
        "simulation": cfg["simulation"],
        "sensors": cfg.get("sensors") if plant_type == "full_vehicle" else None,
        "speed_kmh": cfg.get("speed_kmh"),
        # a config table holds no nulls (TOML has none): keys whose default is None
        # (such as from_gains) stay out, so the table validates again when loaded back
        "controller": {k: v for k, v in table.items() if v is not None},
        "controller_index": i,
        "estimator": _estimator_option(estimator, plant_type, source),
    }
    if gains_file is not None:
        config["gains_file"] = gains_file
    if config["sensors"] is None and plant_type == "full_vehicle":
        from experiments.full_vehicle import SENSOR_SCHEMA

        config["sensors"] = validate({}, SENSOR_SCHEMA, source, "sensors.")
    return ExportRequest(config=config, source=source, previous=None)


def _estimator_option(estimator: str | None, plant_type: str, source: str) -> str | None:
    if plant_type == "quarter_car":
        if estimator not in (None, "none"):
            raise ConfigError(
                f"{source}: option --estimator = {estimator!r} does not apply to the quarter "
                "car (its laws read the velocities); allowed: none"
            )
        return None
    estimator = "paper" if estimator is None else estimator
    if estimator not in ESTIMATORS:
        raise ConfigError(
            f"{source}: option --estimator = {estimator!r} is not allowed; allowed: "
            + ", ".join(ESTIMATORS)
        )
    return estimator


def _check_table(table: dict, where: str, plant_type: str, source: str) -> None:
    """Refusals the schema cannot express, named by key, before anything is built."""
    from design.export.codegen import EXPORTABLE

    if table["type"] not in EXPORTABLE[plant_type]:
        raise ConfigError(
            f"{source}: key '{where}.type' = {table['type']!r} does not export to C on the "
            f"{plant_type.replace('_', ' ')}; allowed: " + ", ".join(EXPORTABLE[plant_type])
        )
    for key, value in table.items():
        if isinstance(value, float) and not math.isfinite(value):
            raise ConfigError(
                f"{source}: key '{where}.{key}' = {value!r} is not finite; allowed: a finite number"
            )
    if table["type"] == "qp_mpc" and table.get("preview"):
        raise ConfigError(
            f"{source}: key '{where}.preview' = True does not export to C (the exported "
            "QP-MPC holds the road under the tyres over the horizon); allowed: false"
        )
    lo, hi = table.get("i_min_a"), table.get("i_max_a")
    if lo is not None and hi is not None and lo > hi:
        raise ConfigError(
            f"{source}: key '{where}.i_min_a' = {lo!r} exceeds '{where}.i_max_a' = {hi!r}; "
            "allowed: i_min_a <= i_max_a"
        )


def build_export(request: ExportRequest, *, prefix: str, precision: str):
    """``(program, controller, estimator, params)`` of a request: the generated
    :class:`design.export.codegen.CProgram`, the JAX controller and estimator (``None``
    on the quarter car) it was generated from, and the plant parameters.

    Raises
    ------
    ConfigError
        For a type that does not export, a gain that is not finite or out of range,
        ``i_min_a > i_max_a``, a bad prefix or precision, each naming the key.
    """
    from design.export.codegen import ExportError, full_vehicle_program, quarter_car_program
    from experiments.controllers import BuildContext, build_controller
    from experiments.plants import build_full_vehicle, build_quarter_car
    from workbench.validate import ParameterError

    config, source = request["config"], request["source"]
    plant_type = config["plant"]["type"]
    where = "controller" if request["previous"] is not None else "controllers"
    if request["previous"] is None:
        where = f"controllers[{config.get('controller_index', 0)}]"
    table = config["controller"]
    _check_table(table, where, plant_type, source)
    rate = float(config["simulation"]["control_rate_hz"])
    try:
        if plant_type == "quarter_car":
            params = build_quarter_car(config, source)
            ctx = BuildContext("quarter_car", params, source, where, rate, state_feedback=True)
            ctrl = build_controller(table, ctx)
            if table["type"] == "qp_mpc":
                program = _mpc_program(ctrl, table, ctx, prefix, precision, rate)
            else:
                program = quarter_car_program(ctrl, prefix, precision, rate)
            return program, ctrl, None, params
        veh, passive = build_full_vehicle(config, source)
        params = passive if table.get("damper") == "passive" else veh
        # the clipped LQR and the QP-MPC feed back the plant state: no estimator
        lqr = table["type"] in ("clipped_lqr", "qp_mpc")
        ctx = BuildContext("full_vehicle", params, source, where, rate, state_feedback=lqr)
        ctrl = build_controller(table, ctx)
        est = None if lqr else _estimator(config, params, source)
        if table["type"] == "qp_mpc":
            program = _mpc_program(ctrl, table, ctx, prefix, precision, rate)
        else:
            program = full_vehicle_program(ctrl, est, params, prefix, precision, rate)
        return program, ctrl, est, params
    except (ExportError, ParameterError) as exc:
        if isinstance(exc, ConfigError):
            raise
        raise ConfigError(f"{source}: key '{where}': {exc}") from exc


def _estimator(config: dict, params, source: str):
    from estimation.baseline import PaperEstimator
    from estimation.full_vehicle_kf import full_vehicle_kalman
    from experiments.full_vehicle import sensor_spec

    s = config["sensors"]
    spec = sensor_spec(s)
    if float(s["rate_hz"]) != float(config["simulation"]["control_rate_hz"]):
        raise ConfigError(
            f"{source}: key 'sensors.rate_hz' = {s['rate_hz']!r} differs from "
            f"'simulation.control_rate_hz' = {config['simulation']['control_rate_hz']!r}; "
            "allowed: the exported step runs the estimator at the controller rate"
        )
    if config["estimator"] == "paper":
        return PaperEstimator(rate_hz=s["rate_hz"], highpass_hz=s["integrator_highpass_hz"])
    speed = config.get("speed_kmh")
    if speed is None:
        raise ConfigError(
            f"{source}: key 'speed_kmh' is required for --estimator kalman (the road model "
            "and the wheelbase preview depend on the speed); allowed: a number > 0"
        )
    return full_vehicle_kalman(params, spec, speed_kmh=float(speed), gain_schedule_s=0.0)


def load_export(path: Path) -> dict:
    """A ``NAME.json`` written by :func:`export`, checked for its format and keys.

    Raises
    ------
    ConfigError
        For a file that is not such an export (named key).
    """
    source = str(path)
    try:
        doc = json.loads(Path(path).read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"{source}: file not found") from exc
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise ConfigError(f"{source}: not a readable JSON export: {exc}") from exc
    if not isinstance(doc, dict) or doc.get("format") != EXPORT_FORMAT:
        raise ConfigError(
            f"{source}: key 'format' = {doc.get('format') if isinstance(doc, dict) else None!r}; "
            f"allowed: {EXPORT_FORMAT!r} (a NAME.json written by `workbench export`)"
        )
    for key in ("config", "gains", "provenance"):
        if not isinstance(doc.get(key), dict):
            raise ConfigError(f"{source}: key '{key}' is missing or not a table")
    return doc


def controller_table(doc: dict) -> dict:
    """The ``[[controllers]]`` table an export came from (a copy), for a config."""
    return dict(doc["config"]["controller"])


def _check_previous(request: ExportRequest, gains: dict, force: bool) -> str | None:
    """The refusal of a NAME.json whose config or gains changed since it was written."""
    doc, source = request["previous"], request["source"]
    stored = doc["provenance"].get("config_hash")
    now = config_hash(_hashed(doc["config"]))
    problems = []
    if stored != now:
        problems.append(
            f"provenance.config_hash = {stored!r} does not match the config it holds (hash {now!r})"
        )
    if json.loads(json.dumps(doc["gains"])) != json.loads(json.dumps(gains)):
        changed = sorted(
            k for k in set(gains) | set(doc["gains"]) if gains.get(k) != doc["gains"].get(k)
        )
        problems.append(
            "key 'gains' differs from the gains its config gives (" + ", ".join(changed) + ")"
        )
    if problems and not force:
        raise ConfigError(
            f"{source}: " + "; ".join(problems) + "; the export refuses gains whose provenance "
            "does not match; pass --force to export the config as it stands"
        )
    return "; ".join(problems) or None


def _hashed(config: dict) -> dict:
    # the estimator choice is part of what the code is; the table index is not
    return {k: v for k, v in config.items() if k != "controller_index"}


def export(
    source: Path,
    out: Path,
    *,
    prefix: str | None = None,
    precision: str = "float32",
    controller: str | None = None,
    estimator: str | None = None,
    force: bool = False,
) -> dict:
    """Write ``NAME.h``, ``NAME.c`` and ``NAME.json`` into ``out``; returns the JSON.

    Raises
    ------
    ConfigError
        For any bad input (named key or option); nothing is written then.
    """
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise ConfigError(
            f"option --out = '{out}' is a file; allowed: a folder (created if missing)"
        )
    request = resolve_source(Path(source), controller, estimator)
    if prefix is None:
        prefix = _default_prefix(request)
    from design.export.codegen import ExportError

    try:
        program, _, _, _ = build_export(request, prefix=prefix, precision=precision)
    except ExportError as exc:
        raise ConfigError(f"{request['source']}: {exc}") from exc
    gains = json.loads(json.dumps(program.gains))
    note = _check_previous(request, gains, force) if request["previous"] is not None else None
    config = _hashed(request["config"])
    provenance = {
        # the workbench's own commit: the code that generated the C
        "git_commit": _git_commit(Path(__file__).resolve().parent),
        "config_hash": config_hash(config),
        "source": request["source"],
        "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "metrics_at_tuning": None,
    }
    if request["previous"] is not None:
        prev = request["previous"]["provenance"]
        provenance["metrics_at_tuning"] = prev.get("metrics_at_tuning")
        provenance["exported_from"] = {k: prev.get(k) for k in ("source", "config_hash", "date")}
        if note is not None:
            provenance["forced"] = note
    doc = {
        "format": EXPORT_FORMAT,
        "name": prefix,
        "precision": precision,
        "rate_hz": program.rate_hz,
        "law": program.law,
        "limits": {k: gains[k] for k in ("i_min_a", "i_max_a", "current_a") if k in gains},
        "gains": gains,
        # the data of the header, as generated (the estimator's matrices among it)
        "constants": {c.name: _jsonable(c.value) for c in program.constants},
        "config": config,
        "provenance": provenance,
    }
    header_prov = {
        "git commit": provenance["git_commit"],
        "config hash": provenance["config_hash"],
        "source": provenance["source"],
        "controller": f"{config['controller'].get('name')} (type {config['controller']['type']})",
        "date": provenance["date"],
        "precision": precision,
    }
    _write(out, prefix, program.header(header_prov), program.source(), doc)
    return doc


def _jsonable(value):
    import numpy as np

    arr = np.asarray(value, dtype=float)
    return float(arr) if arr.ndim == 0 else arr.tolist()


def _default_prefix(request: ExportRequest) -> str:
    if request["previous"] is not None and isinstance(request["previous"].get("name"), str):
        return request["previous"]["name"]
    table = request["config"]["controller"]
    name = str(table.get("name") or table["type"])
    clean = "".join(ch if ch.isalnum() else "_" for ch in name).strip("_") or "controller"
    return clean if clean[0].isalpha() else f"c_{clean}"


def _write(out: Path, prefix: str, header: str, source: str, doc: dict) -> None:
    """All three files into a temporary folder beside ``out``, checked by gcc when it is
    installed, then renamed into place."""
    from design.export.harness import GCC_FLAGS, find_gcc, os_replace_tree

    parent = out.resolve().parent
    if not parent.is_dir():
        raise ConfigError(f"option --out = '{out}': its parent folder {parent} does not exist")
    stage = Path(tempfile.mkdtemp(prefix=f".{out.name}.export-", dir=parent))
    try:
        (stage / f"{prefix}.h").write_text(header)
        (stage / f"{prefix}.c").write_text(source)
        (stage / f"{prefix}.json").write_text(json.dumps(doc, indent=2, allow_nan=False) + "\n")
        gcc = find_gcc()
        if gcc is not None:
            res = subprocess.run(
                [gcc, *GCC_FLAGS, "-fsyntax-only", f"{prefix}.c"],
                cwd=stage,
                capture_output=True,
                text=True,
                check=False,
            )
            if res.returncode != 0:
                raise ConfigError(f"the generated C does not compile:\n{res.stderr}")
        for name in (f"{prefix}.h", f"{prefix}.c", f"{prefix}.json"):
            if (out / name).is_dir():
                raise ConfigError(f"option --out: '{out / name}' is a folder; cannot write it")
        os_replace_tree(stage, out)
    except BaseException:
        shutil.rmtree(stage, ignore_errors=True)
        raise


def add_export_command(subparsers) -> None:
    """Add the ``export`` sub-command to the workbench CLI."""
    p = subparsers.add_parser(
        "export",
        help="export a controller to embedded C99",
        description="Generate NAME.h / NAME.c (C99, no dynamic memory) and NAME.json "
        "(gains, limits, rate, provenance) from a controller config or an earlier "
        "NAME.json; docs/export.md describes the API.",
    )
    p.add_argument("source", type=Path, help="config (TOML) or NAME.json of an earlier export")
    p.add_argument("--out", type=Path, required=True, help="output folder (created if missing)")
    prec = p.add_mutually_exclusive_group()
    prec.add_argument(
        "--float32",
        dest="precision",
        action="store_const",
        const="float32",
        help="single precision (default)",
    )
    prec.add_argument(
        "--float64", dest="precision", action="store_const", const="float64", help="double"
    )
    p.set_defaults(precision="float32", func=_export_command)
    p.add_argument("--prefix", default=None, help="C name prefix (default: the controller name)")
    p.add_argument("--controller", default=None, help="name of the [[controllers]] table")
    p.add_argument(
        "--estimator",
        default=None,
        choices=(*ESTIMATORS, "none"),
        help="full vehicle: the paper's estimator (default) or the steady-state Kalman filter",
    )
    p.add_argument(
        "--force",
        action="store_true",
        help="export a NAME.json whose config hash or gains do not match",
    )


def _export_command(args: argparse.Namespace) -> int:
    import jax

    jax.config.update("jax_enable_x64", True)
    doc = export(
        args.source,
        args.out,
        prefix=args.prefix,
        precision=args.precision,
        controller=args.controller,
        estimator=args.estimator,
        force=args.force,
    )
    print(
        f"[workbench] exported {doc['law']} ({doc['precision']}) to "
        f"{args.out / (doc['name'] + '.h')}, .c and .json"
    )
    return 0


def _mpc_program(ctrl, table: dict, ctx, prefix: str, precision: str, rate: float):
    """The C of a ``qp_mpc`` table's controller ``ctrl``: the QP is the same whichever
    solver the table names (the C solves it by its own active-set method); the JAX twin
    (``solver = "jax"``) keeps its set-update limit, since the C runs the same method as
    design.boxqp, and its QP comes from the host QP-MPC of the same table."""
    from design.export.qp_mpc import MAX_ITERATIONS, qp_mpc_program
    from design.mpc import QPMPCJax
    from experiments.controllers import build_controller

    limit = MAX_ITERATIONS
    if isinstance(ctrl, QPMPCJax):
        limit = ctrl.iterations
        ctrl = build_controller({**table, "solver": "daqp", "jax_set_updates": None}, ctx)
    return qp_mpc_program(ctrl, prefix, precision, rate, limit)
