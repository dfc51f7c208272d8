"""Experiment kind ``tuning``: gradient-based tuning of the mixed rule (section 3.4)
through the differentiable closed loop, set beside the Appendix D grid.

The case is Appendix D's (1-10 Hz white noise at the four wheels, true states, index =
peak body acceleration, or any weighted sum of :data:`design.tuning.METRICS`). The
optimiser (Adam with an annealed width, or L-BFGS-B at a fixed width) tunes the smooth
surrogate (:class:`workbench.attitude.SmoothMixedController`) on the tuning seeds;
every reported number is the exact law's on the evaluation seeds, which must differ
from the tuning seeds. The grid (``grid_n_rho`` x ``grid_n_mu`` points of rho and mu)
runs on both seed sets: its argmin on the tuning seeds is the grid search's own answer,
its minimum on the evaluation seeds the best any grid point does there. Both counts of
closed-loop simulations are reported. With ``validation_seeds`` > 0 the optimum, the
start and every grid point are scored once more on that many further roads, which
picked nothing: the evaluation seeds' best grid point is chosen on the seeds it is
scored on, and only new roads show how much of its lead is that selection. The run
writes ``gains.json`` (values, bounds, objective on tuning and evaluation seeds, roads,
config hash, git commit), which any ``[[controllers]]`` table loads with
``from_gains = "path"``.

``case = "iso8608"`` runs the same comparison on ISO 8608 roads instead (eq. 12 in
space, class ``road_class``, left/right correlation ``lr_coherence``, the rear axle on
the front axle's track a wheelbase later, at ``speed_kmh``; one road per seed);
``case = "tracks"`` (:mod:`experiments.tuning_tracks`) tunes the combined controller
jointly over road-test tracks (Tables 7-10) against sky-hook instead.
"""

from __future__ import annotations

import hashlib
import math
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from design.tuning import (
    GRADIENT_MODES,
    METRICS,
    ClosedLoopProblem,
    Objective,
    TuningSpace,
    adam_tune,
    lbfgsb_tune,
)
from experiments.config import ConfigError, Field, duration_field
from experiments.controllers import BuildContext, build_controller
from experiments.full_vehicle import (
    APPENDIX_D_CONTROLLER,
    REMOVED_CONTROLLER,
    appendix_d_road,
    appendix_d_table,
)
from experiments.plants import SIMULATION_SCHEMA, build_full_vehicle, check_step, plant_schema
from experiments.progress import progress_bar
from experiments.registry import register_kind
from experiments.results import ExperimentResult, write_json
from identification.params import BoundsError
from workbench.full_vehicle import FullVehicle
from workbench.paper import SECTION34_MIXED_RULE
from workbench.roads import kmh_to_ms
from workbench.tracks import four_wheel_road, make_track
from workbench.validate import ParameterError

__all__ = [
    "GAINS_VERSION",
    "ISO_KEYS",
    "TUNING_SCHEMA",
    "TuningSetup",
    "build_tuning",
    "check_road_keys",
    "config_hash",
    "gains_head",
    "git_commit",
    "mean_se",
    "refuse_overlap",
    "run_tuning",
    "tuning_space",
    "write_pareto_history",
]

GAINS_VERSION = 1
_W = {"lo": 0.0, "lo_open": True}
OBJECTIVE_SCHEMA = {
    **{m: Field((float,), default=0.0, doc=f"weight of {m}") for m in METRICS},
    "peak_order": Field((float,), default=16.0, doc="L^p order standing in for a peak (>= 2)"),
}
OPTIMISER_SCHEMA = {
    "method": Field((str,), default="adam", choices=("adam", "lbfgsb"), doc="optimiser"),
    "steps": Field((int,), default=12, lo=1, hi=1000, doc="gradient evaluations (Adam)"),
    "max_iter": Field((int,), default=10, lo=1, hi=1000, doc="iterations (L-BFGS-B)"),
    "max_evaluations": Field(
        (int,), default=12, lo=1, hi=1000, doc="gradient evaluations at most (L-BFGS-B)"
    ),
    "gradient": Field(
        (str,),
        default="reverse",
        choices=GRADIENT_MODES,
        doc="reverse or forward mode through the closed loop",
    ),
    "checkpoint_every": Field(
        (int,),
        default=0,
        lo=0,
        doc="reverse mode: control periods per checkpointed block (0: off; saves memory "
        "on long runs, workbench.simulate.closed_loop)",
    ),
    "learning_rate": Field((float,), default=0.5, **_W, doc="Adam step in the sigmoid space"),
    "scale_start": Field((float,), default=1.0, **_W, doc="width scale at the first step"),
    "scale_end": Field((float,), default=0.1, **_W, doc="width scale at the last step"),
}
WIDTH_SCHEMA = {
    "width_sky_m2_per_s2": Field((float,), default=1e-4, **_W, doc="eq. (4) decision width"),
    "width_m_per_s": Field((float,), default=1e-2, **_W, doc="sign of v_s - v_u, eq. (5)-(8)"),
    "width_m": Field((float,), default=1e-4, **_W, doc="corner displacements, arc-length test"),
    "width_rad": Field((float,), default=1e-4, **_W, doc="trigger thresholds"),
}
TUNING_SCHEMA = {
    "case": Field(
        (str,),
        default="appendix_d",
        choices=("appendix_d", "iso8608", "tracks"),
        doc="tuning case: Appendix D's white noise, ISO 8608 roads, or road-test tracks",
    ),
    "road_class": Field(
        (str,),
        default=None,
        choices=tuple("ABCDEFGH"),
        doc="case 'iso8608': ISO 8608 class (required there)",
    ),
    "speed_kmh": Field(
        (float,), default=None, lo=0.0, lo_open=True, doc="case 'iso8608': speed (required)"
    ),
    "lr_coherence": Field(
        (float,),
        default=None,
        lo=0.0,
        hi=1.0,
        doc="case 'iso8608': left/right correlation (default 0, independent)",
    ),
    "tracks": Field(
        (list,),
        default=None,
        item_types=(str,),
        doc="case 'tracks': road-test configs (full_vehicle_road_test), from this folder",
    ),
    "pareto_weights": Field(
        (list,),
        default=None,
        item_types=(list,),
        doc="case 'tracks': one weight per track per weighting (default: equal, then each "
        "track 4x)",
    ),
    "duration_s": duration_field(20.0),
    "tuning_seeds": Field((int,), default=5, lo=1, hi=32, doc="roads the optimiser sees"),
    "tuning_seed": Field((int,), default=100, lo=0, doc="first tuning road seed"),
    "eval_seeds": Field((int,), default=6, lo=1, hi=32, doc="unseen roads for the report"),
    "eval_seed": Field((int,), default=0, lo=0, doc="first evaluation road seed"),
    "validation_seeds": Field(
        (int,),
        default=0,
        lo=0,
        hi=256,
        doc="case 'appendix_d': more roads, neither tuned on nor used to pick a grid point, "
        "that score the optimum and every grid point once more (0: none)",
    ),
    "validation_seed": Field((int,), default=200, lo=0, doc="first validation road seed"),
    "grid_n_rho": Field((int,), default=11, lo=2, hi=101, doc="grid beside the optimum"),
    "grid_n_mu": Field((int,), default=11, lo=2, hi=101),
    "f_lo_hz": Field((float,), default=1.0, lo=0.0),
    "f_hi_hz": Field((float,), default=10.0, lo=0.0, lo_open=True),
    "rms_mm": Field((float,), default=5.0, lo=0.0, lo_open=True, doc="road RMS per wheel"),
    "independent_wheels": Field((bool,), default=True),
    "road_dt_s": Field((float,), default=1e-3, lo=0.0, lo_open=True),
    "start": Field((dict,), default=None, doc="free parameter -> start value (config units)"),
    "bounds": Field((dict,), default=None, doc="free parameter -> [lower, upper]"),
    "objective": OBJECTIVE_SCHEMA,
    "optimiser": OPTIMISER_SCHEMA,
    "widths": WIDTH_SCHEMA,
    "plant": plant_schema("full_vehicle"),
    "controller": REMOVED_CONTROLLER,
    "controllers": [APPENDIX_D_CONTROLLER],
    "simulation": SIMULATION_SCHEMA,
}
DEFAULT_START = {"rho": SECTION34_MIXED_RULE["rho"], "mu": SECTION34_MIXED_RULE["mu"]}


def tuning_space(cfg: dict, source: str, controller_type: str) -> TuningSpace:
    """The :class:`TuningSpace` of the config's ``start`` and ``bounds`` (errors name
    the file and key)."""
    start = cfg["start"] if cfg["start"] is not None else DEFAULT_START
    bounds = cfg["bounds"] or {}
    for table, d in (("start", start), ("bounds", bounds)):
        for k, v in d.items():
            ok = (
                isinstance(v, int | float)
                if table == "start"
                else isinstance(v, list) and all(isinstance(x, int | float) for x in v)
            )
            if not ok:
                want = "a number" if table == "start" else "[lower, upper]"
                raise ConfigError(f"{source}: key '{table}.{k}' = {v!r}; allowed: {want}")
    try:
        return TuningSpace.create(controller_type, start, bounds)
    except BoundsError as exc:
        raise ConfigError(f"{source}: keys 'start'/'bounds': {exc}") from exc


def refuse_overlap(source: str, keys: str, tuning, evaluation) -> None:
    """Refuse evaluation seeds that the tuning also used (``keys``: the config keys that
    set them, quoted)."""
    if set(tuning) & set(evaluation):
        raise ConfigError(
            f"{source}: keys {keys}: the evaluation seeds {list(evaluation)} overlap the "
            f"tuning seeds {list(tuning)}; reported numbers must come from roads not used "
            "for tuning"
        )


def gains_head(controller_type: str, space: TuningSpace, values, start) -> dict:
    """The first keys of every ``gains.json``: version, controller type, the values,
    their bounds and the start (config units)."""
    return {
        "version": GAINS_VERSION,
        "controller": controller_type,
        "values": space.as_dict(values),
        "bounds": {
            n: [float(lo), float(hi)]
            for n, lo, hi in zip(space.names, space.lower, space.upper, strict=True)
        },
        "start": space.as_dict(start),
    }


def write_pareto_history(out_dir: Path, res) -> None:
    """``history.json`` of an :func:`design.tuning.adam_pareto` run."""
    write_json(
        out_dir / "history.json",
        {
            "objective_smooth": res.smooth_history,
            "objective_exact": res.exact_history,
            "scale": res.scales,
        },
    )


def _objective(cfg: dict, source: str) -> Objective:
    o = cfg["objective"]
    weights = {m: o[m] for m in METRICS if o[m] != 0.0 or math.isnan(o[m])}
    try:
        return Objective(weights, o["peak_order"])
    except ParameterError as exc:
        raise ConfigError(f"{source}: [objective]: {exc}") from exc


# The white-noise keys of case 'appendix_d' (read there only) and their defaults.
_WHITE_NOISE_KEYS = ("f_lo_hz", "f_hi_hz", "rms_mm", "independent_wheels")
ISO_KEYS = ("road_class", "speed_kmh", "lr_coherence")


def check_road_keys(cfg: dict, source: str) -> None:
    """Each case reads its own road keys: refuse the other case's (errors name the file
    and key)."""
    if cfg["case"] == "iso8608":
        for k in ("road_class", "speed_kmh"):
            if cfg[k] is None:
                raise ConfigError(f"{source}: key {k!r} is required in case 'iso8608'")
        for k in _WHITE_NOISE_KEYS:
            if cfg[k] != TUNING_SCHEMA[k].default:
                raise ConfigError(
                    f"{source}: key {k!r} = {cfg[k]!r} is read only in case 'appendix_d' "
                    "(white noise); remove it"
                )
    else:
        for k in ISO_KEYS:
            if cfg[k] is not None:
                raise ConfigError(
                    f"{source}: key {k!r} = {cfg[k]!r} is read only in case 'iso8608'; remove it"
                )


def _roads(cfg: dict, source: str, first: int, n: int, wheelbase: float) -> list:
    """The roads of seeds ``first``, ..., ``first + n - 1``: Appendix D's white noise, or
    ISO 8608 roads in case 'iso8608'."""
    if cfg["case"] != "iso8608":
        return [appendix_d_road({**cfg, "seed": first + s}, source) for s in range(n)]
    length = kmh_to_ms(cfg["speed_kmh"]) * cfg["duration_s"] + wheelbase + 20.0
    try:
        track = make_track(
            "iso8608",
            road_class=cfg["road_class"],
            lr_coherence=cfg["lr_coherence"] or 0.0,
            length_m=length,
        )
        return [
            four_wheel_road(
                track, wheelbase, cfg["speed_kmh"], cfg["duration_s"], cfg["road_dt_s"], first + s
            )
            for s in range(n)
        ]
    except ParameterError as exc:
        raise ConfigError(f"{source}: keys 'road_class'/'speed_kmh'/'duration_s': {exc}") from exc


def git_commit() -> str:
    """The project's git commit (``"unknown"`` outside a checkout)."""
    try:
        out = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=Path(__file__).resolve().parent,
            capture_output=True,
            text=True,
            timeout=10,
        )
    except (OSError, subprocess.SubprocessError):
        return "unknown"
    return out.stdout.strip() if out.returncode == 0 else "unknown"


def config_hash(source: str) -> str:
    """SHA-256 of the config file's bytes (``"unknown"`` if unreadable)."""
    try:
        return hashlib.sha256(Path(source).read_bytes()).hexdigest()
    except OSError:
        return "unknown"


@dataclass(frozen=True)
class TuningSetup:
    """What a validated tuning config builds: the closed-loop problem, the start values
    (config units), the tuning and evaluation roads (stacked) and their seeds."""

    problem: ClosedLoopProblem
    start: np.ndarray
    tuning_roads: Any
    eval_roads: Any
    tuning_seeds: tuple[int, ...]
    eval_seeds: tuple[int, ...]
    controller_type: str
    validation_roads: Any = None
    validation_seeds: tuple[int, ...] = ()


def build_tuning(cfg: dict, source: str) -> TuningSetup:
    """The problem of a validated ``tuning`` config (errors name the file and key)."""
    check_road_keys(cfg, source)
    veh, _ = build_full_vehicle(cfg, source)
    wheelbase = float(veh.wheelbase)
    sim, table = cfg["simulation"], appendix_d_table(cfg, source)
    space = tuning_space(cfg, source, table["type"])
    objective = _objective(cfg, source)
    tune_ids = tuple(range(cfg["tuning_seed"], cfg["tuning_seed"] + cfg["tuning_seeds"]))
    eval_ids = tuple(range(cfg["eval_seed"], cfg["eval_seed"] + cfg["eval_seeds"]))
    refuse_overlap(source, "'tuning_seed'/'eval_seed'", tune_ids, eval_ids)
    val_ids = tuple(range(cfg["validation_seed"], cfg["validation_seed"] + cfg["validation_seeds"]))
    for ids, what in ((tune_ids, "tuning"), (eval_ids, "evaluation")):
        if set(val_ids) & set(ids):
            raise ConfigError(
                f"{source}: keys 'validation_seed'/'validation_seeds': the validation seeds "
                f"{val_ids[0]}-{val_ids[-1]} overlap the {what} seeds {list(ids)}; "
                "validation roads must be new roads"
            )
    tune_roads = _roads(cfg, source, cfg["tuning_seed"], cfg["tuning_seeds"], wheelbase)
    eval_roads = _roads(cfg, source, cfg["eval_seed"], cfg["eval_seeds"], wheelbase)
    # Only body acceleration wanted: the lighter signal set (Appendix D's).
    signal_set = "body_acc" if objective.signals == ("body_acc",) else "full"
    plant = FullVehicle.for_params(veh, signal_set=signal_set)
    check_step(plant, veh, sim, source, sim["control_rate_hz"])
    start = space.space.vector(cfg["start"] if cfg["start"] is not None else DEFAULT_START)
    # rho and mu not freed keep the paper's values (section 3.4).
    c0 = {**table, **{k: v for k, v in DEFAULT_START.items() if table.get(k) is None}}
    c0.update(zip(space.names, map(float, start), strict=True))
    ctx = BuildContext("full_vehicle", veh, source, "controllers[0]")
    controller = build_controller(c0, ctx)
    if cfg["optimiser"]["checkpoint_every"] and cfg["optimiser"]["gradient"] != "reverse":
        raise ConfigError(
            f"{source}: key 'optimiser.checkpoint_every' = "
            f"{cfg['optimiser']['checkpoint_every']} applies to gradient = 'reverse' only "
            f"(gradient = {cfg['optimiser']['gradient']!r} keeps no trajectory for a "
            "backward pass); remove it or set it to 0"
        )
    prob = ClosedLoopProblem(
        plant,
        veh,
        controller,
        space,
        objective,
        cfg["duration_s"],
        sim["control_rate_hz"],
        sim["integration_rate_hz"],
        widths=cfg["widths"],
        gradient=cfg["optimiser"]["gradient"],
        checkpoint_every=cfg["optimiser"]["checkpoint_every"],
    )
    return TuningSetup(
        prob,
        start,
        prob.stack(tune_roads),
        prob.stack(eval_roads),
        tune_ids,
        eval_ids,
        table["type"],
        prob.stack(_roads(cfg, source, cfg["validation_seed"], len(val_ids), wheelbase))
        if val_ids
        else None,
        val_ids,
    )


@register_kind("tuning", TUNING_SCHEMA)
def run_tuning(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Tune rho/mu (and any other free parameter) of the mixed rule by gradients."""
    check_road_keys(cfg, source)
    if cfg["case"] == "tracks":
        from experiments.tuning_tracks import run_tracks

        if cfg["validation_seeds"]:
            raise ConfigError(
                f"{source}: key 'validation_seeds' = {cfg['validation_seeds']} is read only "
                "in case 'appendix_d'; remove it or set it to 0"
            )
        if cfg["optimiser"]["checkpoint_every"]:
            raise ConfigError(
                f"{source}: key 'optimiser.checkpoint_every' is read only in case "
                "'appendix_d' with gradient = 'reverse' (case 'tracks' runs forward mode)"
            )

        return run_tracks(cfg, source, out_dir)
    t_all = time.perf_counter()
    setup = build_tuning(cfg, source)
    prob, start, T, E = setup.problem, setup.start, setup.tuning_roads, setup.eval_roads
    space, objective = prob.space, prob.objective
    tune_ids, eval_ids = setup.tuning_seeds, setup.eval_seeds
    table = {"type": setup.controller_type}
    opt = cfg["optimiser"]
    t0 = time.perf_counter()
    # Adam takes exactly `steps` evaluations; L-BFGS-B's count is known only as a cap.
    total = opt["steps"] if opt["method"] == "adam" else opt["max_evaluations"]
    with progress_bar(total, desc=f"{cfg['name']}: tuning", unit="grad", leave=False) as bar:

        def tick(k, values, loss):
            bar.set_postfix_str(f"loss {loss:.4g}")
            bar.update(1)

        if opt["method"] == "adam":
            res = adam_tune(
                prob,
                start,
                T,
                steps=opt["steps"],
                learning_rate=opt["learning_rate"],
                scale_start=opt["scale_start"],
                scale_end=opt["scale_end"],
                callback=tick,
            )
        else:
            res = lbfgsb_tune(
                prob,
                start,
                T,
                scale=opt["scale_end"],
                max_iter=opt["max_iter"],
                max_evaluations=opt["max_evaluations"],
                callback=tick,
            )
    t_tune = time.perf_counter() - t0
    n_tune = res.n_simulations
    tuned = res.values
    exact_tune = prob.exact_values(tuned, T)
    exact_eval = prob.exact_values(tuned, E)
    start_eval = prob.exact_values(start, E)

    # The grid beside it (rho x mu, the other free parameters at their start values).
    rhos = np.linspace(0.0, 1.0, cfg["grid_n_rho"])
    mus = np.linspace(0.0, 1.0, cfg["grid_n_mu"])
    has_grid = {"rho", "mu"} <= set(space.names)
    grid: dict[str, Any] = {}
    if has_grid:
        ir, im = space.names.index("rho"), space.names.index("mu")
        pts = np.repeat(start[None, :], len(rhos) * len(mus), axis=0)
        pts[:, ir] = np.repeat(rhos, len(mus))
        pts[:, im] = np.tile(mus, len(rhos))
        t0 = time.perf_counter()
        n_before = prob.n_simulations
        g_tune = prob.exact_grid(pts, T).mean(axis=1)
        n_grid = prob.n_simulations - n_before
        t_grid = time.perf_counter() - t0
        g_eval_all = prob.exact_grid(pts, E)
        g_eval = g_eval_all.mean(axis=1)
        k_t, k_e = int(np.argmin(g_tune)), int(np.argmin(g_eval))
        shape = (len(rhos), len(mus))
        grid_file = {
            "rho": rhos,
            "mu": mus,
            "objective_tuning_seeds": g_tune.reshape(shape),
            "objective_eval_seeds": g_eval.reshape(shape),
        }
        grid = {
            "n_simulations_tuning_seeds": n_grid,
            "n_simulations_eval_seeds": int(g_eval_all.size),
            "wall_s": t_grid,
            "argmin_tuning": pts[k_t],
            "argmin_tuning_eval": float(g_eval[k_t]),
            "argmin_eval": pts[k_e],
            "min_eval": float(g_eval[k_e]),
            "argmin_eval_per_seed": g_eval_all[k_e],
            "k_tuning": k_t,
            "k_eval": k_e,
        }
    # Validation: every grid point and the optimum once more, on roads that picked
    # nothing (the evaluation seeds' best grid point is chosen on the seeds it is scored
    # on, so only new roads tell how much of its lead is selection).
    validation: dict[str, Any] = {}
    V = setup.validation_roads
    if V is not None:
        t0 = time.perf_counter()
        tuned_val = prob.exact_values(tuned, V)
        start_val = prob.exact_values(start, V)
        validation = {"seeds": setup.validation_seeds, "tuned": tuned_val, "start": start_val}
        if has_grid:
            g_val_all = prob.exact_grid(pts, V)
            g_val = g_val_all.mean(axis=1)
            k_v = int(np.argmin(g_val))
            validation.update(
                grid=g_val_all,
                argmin_tuning=g_val_all[grid["k_tuning"]],
                argmin_eval=g_val_all[grid["k_eval"]],
                argmin_validation=pts[k_v],
                min_validation=g_val_all[k_v],
            )
            grid_file["objective_validation_seeds"] = g_val.reshape(shape)
        validation["wall_s"] = time.perf_counter() - t0
    if has_grid:
        write_json(out_dir / "grid.json", grid_file)
    gains = {
        **gains_head(table["type"], space, tuned, start),
        "objective": {"weights": dict(objective.weights), "peak_order": objective.peak_order},
        "objective_tuning_seeds_exact": float(exact_tune.mean()),
        "objective_tuning_seeds_smooth_last": float(res.history[-1]) if res.history else None,
        "objective_eval_seeds_exact": float(exact_eval.mean()),
        "objective_eval_seeds_per_seed": exact_eval,
        "roads": _roads_entry(cfg, tune_ids, eval_ids),
        "optimiser": {
            **opt,
            "n_simulations": n_tune,
            "diverged": res.diverged,
            "message": res.message,
        },
        "config": source,
        "config_sha256": config_hash(source),
        "git_commit": git_commit(),
    }
    if validation:
        gains["objective_validation_seeds_exact"] = float(validation["tuned"].mean())
        gains["roads"]["validation_seeds"] = list(validation["seeds"])
    write_json(out_dir / "gains.json", gains)
    write_json(
        out_dir / "history.json",
        {
            "objective_smooth": res.history,
            "scale": res.scales,
            "gradient_standard_error": res.gradient_se,
        },
    )
    metrics = {
        "tuned": {"objective": float(exact_eval.mean())},
        "start": {"objective": float(start_eval.mean())},
    }
    if has_grid:
        metrics["grid_argmin_tuning_seeds"] = {"objective": grid["argmin_tuning_eval"]}
        metrics["grid_best_eval_seeds"] = {"objective": grid["min_eval"]}
    if validation:
        metrics["validation_tuned"] = {"objective": float(validation["tuned"].mean())}
        metrics["validation_start"] = {"objective": float(validation["start"].mean())}
        if has_grid:
            for name, key in (
                ("validation_grid_argmin_tuning_seeds", "argmin_tuning"),
                ("validation_grid_best_eval_seeds", "argmin_eval"),
                ("validation_grid_best_validation_seeds", "min_validation"),
            ):
                metrics[name] = {"objective": float(validation[key].mean())}
    report = _report(
        cfg, space, res, tuned, start, exact_eval, start_eval, exact_tune, n_tune, grid, objective
    )
    if validation:
        report += "\n" + _validation_report(space, validation, tuned, start, grid)
    report += "\n\nFiles: `gains.json` (load with `from_gains`), `history.json`.\n"
    timing = {"tuning_s": t_tune, "total_s": time.perf_counter() - t_all}
    if has_grid:
        timing["grid_tuning_seeds_s"] = grid["wall_s"]
    if validation:
        timing["validation_s"] = validation["wall_s"]
    return ExperimentResult(cfg["name"], report, metrics, timing)


def _road_text(cfg: dict) -> str:
    if cfg["case"] != "iso8608":
        return ""
    return (
        f", ISO 8608 class {cfg['road_class']} at {cfg['speed_kmh']:g} km/h (left/right "
        f"correlation {cfg['lr_coherence'] or 0.0:g})"
    )


def _roads_entry(cfg: dict, tune_ids, eval_ids) -> dict:
    """``gains.json``'s ``roads``: the road type, the seeds and the road's keys."""
    if cfg["case"] == "iso8608":
        keys = {
            "type": "iso8608",
            "tuning_seeds": list(tune_ids),
            "eval_seeds": list(eval_ids),
            "road_class": cfg["road_class"],
            "speed_kmh": cfg["speed_kmh"],
            "lr_coherence": cfg["lr_coherence"] or 0.0,
        }
        return {**keys, "duration_s": cfg["duration_s"], "road_dt_s": cfg["road_dt_s"]}
    return {
        "type": "white_noise",
        "tuning_seeds": list(tune_ids),
        "eval_seeds": list(eval_ids),
        **{k: cfg[k] for k in ("duration_s", "f_lo_hz", "f_hi_hz", "rms_mm", "road_dt_s")},
        "independent_wheels": cfg["independent_wheels"],
    }


def _fmt(names, values) -> str:
    return ", ".join(f"{n} {v:.3f}" for n, v in zip(names, values, strict=True))


def _report(
    cfg, space, res, tuned, start, exact_eval, start_eval, exact_tune, n_tune, grid, objective
):
    n_e = cfg["eval_seeds"]
    se = mean_se(exact_eval)[1]
    obj = " + ".join(f"{w:g} {m}" for m, w in objective.weights.items())
    peak_note = (
        f"; the smooth tuning objective replaces a peak by an L^{objective.peak_order:g} norm"
        if any(METRICS[m][1] == "peak" for m in objective.weights)
        else ""
    )
    lines = [
        f"## {cfg['title'] or 'Tuning: mixed rule by gradients'}",
        "",
        f"Objective J = {obj} (exact law{peak_note}). {cfg['optimiser']['method']} on the smooth "
        f"surrogate, {cfg['tuning_seeds']} tuning seed(s) from {cfg['tuning_seed']}; "
        f"J on {n_e} unseen seed(s) from {cfg['eval_seed']}, {cfg['duration_s']:g} s each"
        f"{_road_text(cfg)}. "
        f"{res.message}{' (**stopped: non-finite loss**)' if res.diverged else ''}.",
        "",
        "| | parameters | J, unseen seeds (exact) | closed-loop runs |",
        "|---|---|---|---|",
        f"| start | {_fmt(space.names, start)} | {start_eval.mean():.5f} | - |",
        f"| gradient optimum | {_fmt(space.names, tuned)} | {exact_eval.mean():.5f} ± {se:.5f} | "
        f"{n_tune} (gradient runs, {cfg['optimiser']['gradient']} mode) |",
    ]
    if grid:
        lines += [
            f"| grid argmin on the tuning seeds | {_fmt(space.names, grid['argmin_tuning'])} | "
            f"{grid['argmin_tuning_eval']:.5f} | {grid['n_simulations_tuning_seeds']} |",
            f"| best grid point on the unseen seeds (in-sample) | "
            f"{_fmt(space.names, grid['argmin_eval'])} | {grid['min_eval']:.5f} | "
            f"{grid['n_simulations_eval_seeds']} |",
        ]
        ratio = n_tune / grid["n_simulations_eval_seeds"]
        diff = exact_eval - grid["argmin_eval_per_seed"]
        d_se = mean_se(diff)[1]
        verdict = "at least as good as" if exact_eval.mean() <= grid["min_eval"] else "worse than"
        lines += [
            "",
            f"Gradient runs / grid runs ({cfg['grid_n_rho']} x {cfg['grid_n_mu']} x "
            f"{n_e} seeds): {ratio:.3f}. Exact J of the optimum on its tuning seeds: "
            f"{exact_tune.mean():.5f}. The last row picks its point on the very seeds it "
            "is scored on, so it is biased low by the selection among the grid's points.",
            "",
            f"The gradient optimum is {verdict} the best grid point on the unseen seeds: "
            f"paired difference {diff.mean():+.5f} ± {d_se:.5f} (mean ± standard error "
            "over the seeds, same roads).",
        ]
    return "\n".join(lines)


def mean_se(x) -> tuple[float, float]:
    """Mean and standard error of the mean over the first axis of ``x`` (one value per
    road; NaN standard error for one road)."""
    x = np.asarray(x, float)
    n = x.shape[0]
    se = x.std(axis=0, ddof=1) / math.sqrt(n) if n > 1 else float("nan")
    return float(x.mean()), float(se)


def _mean_se(x: np.ndarray) -> str:
    return "{:.5f} ± {:.5f}".format(*mean_se(x))


def _diff_se(a: np.ndarray, b: np.ndarray) -> str:
    return "{:+.5f} ± {:.5f}".format(*mean_se(np.asarray(a) - np.asarray(b)))


def _validation_report(space, val, tuned, start, grid) -> str:
    """The optimum and the grid's picks scored once more on the validation roads."""
    seeds = val["seeds"]
    n = len(seeds)
    lines = [
        "",
        f"On {n} validation seed(s) ({seeds[0]}-{seeds[-1]}: roads that neither tuned nor "
        "picked anything; exact law; mean ± standard error over the seeds):",
        "",
        "| | parameters | J, validation seeds | optimum - this (paired) |",
        "|---|---|---|---|",
        f"| gradient optimum | {_fmt(space.names, tuned)} | {_mean_se(val['tuned'])} | - |",
        f"| start | {_fmt(space.names, start)} | {_mean_se(val['start'])} | "
        f"{_diff_se(val['tuned'], val['start'])} |",
    ]
    if grid:
        for label, point, key in (
            ("grid argmin on the tuning seeds", grid["argmin_tuning"], "argmin_tuning"),
            ("best grid point on the unseen seeds", grid["argmin_eval"], "argmin_eval"),
            (
                "best grid point on the validation seeds (in-sample)",
                val["argmin_validation"],
                "min_validation",
            ),
        ):
            lines.append(
                f"| {label} | {_fmt(space.names, point)} | {_mean_se(val[key])} | "
                f"{_diff_se(val['tuned'], val[key])} |"
            )
        lines += [
            "",
            f"The validation grid ({val['grid'].size} closed-loop runs) is in `grid.json` "
            "(`objective_validation_seeds`).",
        ]
    return "\n".join(lines)
