"""Experiment kind ``tuning_quarter_car``: the comfort / road-holding front of a law on
the quarter car, tuned by gradients (issue 12, experiment 5c).

One ``[[controllers]]`` table (:data:`TUNABLE_TYPES`: sky-hook, groundhook, hybrid, ADD
or SH-ADD on their smooth surrogates; the fuzzy law and the clipped LQR, which are
continuous, on the exact law; a ``clipped_lqr`` table runs as
:class:`design.lqr.WeightedLQR`, whose gain is solved in JAX, a ``qp_mpc`` table with
``solver = "jax"`` as :class:`design.mpc.WeightedQPMPC`, whose QP is assembled in JAX,
and their weights are tuned in log coordinates) and the parameters ``start`` frees
(``design.tuning.TUNABLE``).
Each of the ``pareto_weights`` ``w`` gives one weighting

    J_w = w * comfort / comfort(start) + (1 - w) * road_holding / road_holding(start),

both metrics the exact law's means over the tuning roads at the start point, so the
two terms are dimensionless and equal at the start. :func:`design.tuning.adam_pareto`
tunes every weighting at once (batched by ``vmap``; smooth surrogate
:func:`workbench.controllers.smooth_surrogate`, forward mode, the width annealed), and
keeps per weighting the iterate of lowest exact ``J_w`` on the tuning roads
(``road.seeds``). Every reported number is the exact law's on ``eval_seeds``, roads the
optimiser did not see, with the standard error over those roads. ``gains.json`` holds
the weighting nearest ``w = 0.5`` (any ``[[controllers]]`` table loads it with
``from_gains``); ``front.json`` holds every point.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from design.lqr import weighted_lqr
from design.mpc import weighted_qp_mpc
from design.tuning import (
    CONTINUOUS_LAWS,
    ON_OFF_LAWS,
    ClosedLoopProblem,
    Objective,
    adam_pareto,
)
from experiments.config import ConfigError, Field
from experiments.controllers import (
    BuildContext,
    apply_gains,
    build_controller,
    controller_schema,
    lqr_weights,
)
from experiments.plants import (
    SIMULATION_SCHEMA,
    build_quarter_car,
    check_step,
    integration_substeps,
    plant_schema,
)
from experiments.progress import progress_bar
from experiments.quarter_car import ROAD_SCHEMA, make_roads
from experiments.registry import register_kind
from experiments.results import ExperimentResult, write_json
from experiments.tuning import (
    OPTIMISER_SCHEMA,
    config_hash,
    gains_head,
    git_commit,
    mean_se,
    refuse_overlap,
    tuning_space,
    write_pareto_history,
)
from workbench.controllers import SMOOTH_LAWS
from workbench.quarter_car import QuarterCar
from workbench.simulate import FullStateObserver
from workbench.validate import ParameterError

__all__ = ["QC_METRICS", "TUNABLE_TYPES", "TUNING_QUARTER_CAR_SCHEMA", "run_tuning_quarter_car"]

# The [[controllers]] types this kind tunes: the on/off laws (on their smooth
# surrogates) and the continuous laws (on the exact law).
TUNABLE_TYPES = (*SMOOTH_LAWS, "fuzzy", "clipped_lqr", "qp_mpc")

# The design.tuning.METRICS a quarter car has.
QC_METRICS = ("rms_body_acc", "peak_body_acc", "rms_suspension_travel", "rms_tyre_load")

TUNING_QUARTER_CAR_SCHEMA = {
    "road": ROAD_SCHEMA,
    "eval_seeds": Field(
        (list,), default=[100, 101, 102, 103, 104], item_types=(int,), doc="unseen roads"
    ),
    "comfort": Field((str,), default="rms_body_acc", choices=QC_METRICS, doc="first metric"),
    "road_holding": Field((str,), default="rms_tyre_load", choices=QC_METRICS, doc="second metric"),
    "pareto_weights": Field(
        (list,),
        default=[0.0, 0.25, 0.5, 0.75, 1.0],
        item_types=(float, int),
        doc="weights w in [0, 1] of the comfort term, one front point each",
    ),
    "start": Field((dict,), default=None, doc="free parameter -> start value (config units)"),
    "bounds": Field((dict,), default=None, doc="free parameter -> [lower, upper]"),
    # Adam on every weighting at once, forward mode: the tuning kind's optimiser keys
    # that apply (no method, gradient or L-BFGS-B keys, which this kind does not read).
    "optimiser": {
        k: OPTIMISER_SCHEMA[k] for k in ("steps", "learning_rate", "scale_start", "scale_end")
    },
    "plant": plant_schema("quarter_car"),
    "simulation": SIMULATION_SCHEMA,
    "controllers": [controller_schema()],
}


def _check(cfg: dict, source: str) -> tuple[list[float], list[int], list[int]]:
    """The weights and both seed lists, checked (errors name the file and the key)."""
    if len(cfg["controllers"]) != 1:
        raise ConfigError(
            f"{source}: key 'controllers' needs exactly one [[controllers]] table (the law "
            f"tuned), got {len(cfg['controllers'])}"
        )
    if cfg["start"] is None or not cfg["start"]:
        raise ConfigError(f"{source}: key 'start' must name the parameters to tune")
    if cfg["comfort"] == cfg["road_holding"]:
        raise ConfigError(
            f"{source}: keys 'comfort'/'road_holding' are both {cfg['comfort']!r}; a front "
            "needs two metrics"
        )
    w = [float(v) for v in cfg["pareto_weights"]]
    if not w:
        raise ConfigError(f"{source}: key 'pareto_weights' is empty; give at least one weight")
    for i, v in enumerate(w):
        if not (math.isfinite(v) and 0.0 <= v <= 1.0):
            raise ConfigError(
                f"{source}: key 'pareto_weights[{i}]' = {v!r} is out of range; allowed: [0, 1]"
            )
    tune, ev = list(cfg["road"]["seeds"]), list(cfg["eval_seeds"])
    for key, seeds in (("road.seeds", tune), ("eval_seeds", ev)):
        if not seeds:
            raise ConfigError(f"{source}: key {key!r} must list at least one seed")
    refuse_overlap(source, "'road.seeds'/'eval_seeds'", tune, ev)
    return w, tune, ev


@register_kind("tuning_quarter_car", TUNING_QUARTER_CAR_SCHEMA)
def run_tuning_quarter_car(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """The comfort / road-holding front of one on/off law on the quarter car."""
    t_all = time.perf_counter()
    w, tune_ids, eval_ids = _check(cfg, source)
    table = cfg["controllers"][0]
    params = build_quarter_car(cfg, source)
    sim = cfg["simulation"]
    rate = sim["control_rate_hz"]
    ctx = BuildContext(
        "quarter_car", params, source, "controllers[0]", control_rate_hz=rate, state_feedback=True
    )
    exact = build_controller(table, ctx)
    if table["type"] in ("clipped_lqr", "qp_mpc"):
        exact = _weighted(table, ctx, source)
    if not isinstance(exact, ON_OFF_LAWS + CONTINUOUS_LAWS):
        raise ConfigError(
            f"{source}: key 'controllers[0].type' = {table['type']!r}: no smooth surrogate; "
            f"allowed: {', '.join(TUNABLE_TYPES)}"
        )
    space = tuning_space(cfg, source, table["type"])
    plant = QuarterCar()
    check_step(plant, params, sim, source)
    names = (cfg["comfort"], cfg["road_holding"])
    try:
        prob = ClosedLoopProblem(
            plant,
            params,
            exact,
            space,
            Objective({n: 1.0 for n in names}),
            cfg["road"]["duration_s"],
            rate,
            rate * integration_substeps(sim, source),
            observer=FullStateObserver() if exact.observation == "state" else None,
            gradient="forward",
        )
    except ParameterError as exc:  # a tuned LQR weight of an output the plant lacks
        raise ConfigError(f"{source}: key 'start': {exc}") from exc

    def roads_of(seeds):
        r = make_roads(cfg["road"], seeds)
        keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
        return r, keys

    (T, kt), (E, ke) = roads_of(tune_ids), roads_of(eval_ids)
    start = space.space.vector(cfg["start"])
    start_t = prob.exact_metrics(start, T, kt, names)[0]  # (roads, 2)
    norm = start_t.mean(axis=0)
    if not np.all(np.isfinite(norm) & (norm > 0)):
        raise ConfigError(
            f"{source}: the start point's {names} on the tuning roads are {norm.tolist()}; "
            "both must be positive to normalise the front"
        )
    wk = np.asarray(w)[:, None]
    coef = np.stack([wk / norm[0], (1.0 - wk) / norm[1]], axis=-1)  # (K, 1, 2)
    coef = np.repeat(coef, len(tune_ids), axis=1) / len(tune_ids)  # (K, R, 2)
    opt = cfg["optimiser"]
    t0 = time.perf_counter()
    with progress_bar(opt["steps"], desc=f"{cfg['name']}: tuning", unit="step", leave=False) as bar:
        res = adam_pareto(
            prob,
            start,
            T,
            kt,
            names,
            coef,
            steps=opt["steps"],
            learning_rate=opt["learning_rate"],
            scale_start=opt["scale_start"],
            scale_end=opt["scale_end"],
            callback=lambda k, j: bar.update(1),
        )
    t_tune = time.perf_counter() - t0
    ev = prob.exact_metrics(res.values, E, ke, names)  # (K, roads, 2)
    ev_start = prob.exact_metrics(start, E, ke, names)[0]
    pick = int(np.argmin(np.abs(np.asarray(w) - 0.5)))
    front = []
    for k in range(len(w)):
        m = {n: mean_se(ev[k, :, i]) for i, n in enumerate(names)}
        front.append(
            {
                "weight": w[k],
                "values": space.as_dict(res.values[k]),
                "objective_tuning_seeds_exact": float(res.exact_objective[k]),
                "eval_seeds": {n: {"mean": v[0], "se": v[1]} for n, v in m.items()},
                "diverged": bool(res.diverged[k]),
            }
        )
    write_json(out_dir / "front.json", {"front": front, "chosen": pick})
    write_pareto_history(out_dir, res)
    gains = {
        **gains_head(table["type"], space, res.values[pick], start),
        "objective": {
            "what": f"w {names[0]} / start's + (1 - w) {names[1]} / start's, tuning seeds",
            "weight": w[pick],
            "normalisers": norm.tolist(),
        },
        "objective_tuning_seeds_exact": float(res.exact_objective[pick]),
        "objective_eval_seeds_exact": float(
            w[pick] * ev[pick, :, 0].mean() / norm[0]
            + (1 - w[pick]) * ev[pick, :, 1].mean() / norm[1]
        ),
        "roads": {
            "type": "iso8608",
            "class": cfg["road"]["class"],
            "speed_kmh": cfg["road"]["speed_kmh"],
            "duration_s": cfg["road"]["duration_s"],
            "tuning_seeds": tune_ids,
            "eval_seeds": eval_ids,
        },
        "optimiser": {**opt, "method": "adam", "gradient": "forward"},
        "n_simulations_tuning": res.n_simulations,
        "diverged": bool(res.diverged[pick]),
        "config": source,
        "config_sha256": config_hash(source),
        "git_commit": git_commit(),
    }
    write_json(out_dir / "gains.json", gains)
    plot = _plot(out_dir, names, ev, ev_start, w)
    metrics = {"start": {n: float(ev_start[:, i].mean()) for i, n in enumerate(names)}}
    for k in range(len(w)):
        metrics[f"w{w[k]:.3f}"] = {n: float(ev[k, :, i].mean()) for i, n in enumerate(names)}
    lines = [
        f"## {cfg['title'] or 'Tuning: quarter-car front'}",
        "",
        f"`{table['type']}` law, parameters {', '.join(space.names)} tuned by Adam "
        + (
            f"on its smooth surrogate ({opt['steps']} steps, width scale "
            f"{opt['scale_start']:g} -> {opt['scale_end']:g})"
            if isinstance(exact, ON_OFF_LAWS)
            else f"on the exact law, which is continuous ({opt['steps']} steps)"
        )
        + f", {len(w)} weightings at once, tuning seeds {tune_ids}; "
        f"exact law on unseen seeds {eval_ids} (mean ± standard error over the roads; the "
        f"differences to the start are paired, same roads). Each weighting "
        f"minimises w {names[0]} / start's + (1 - w) {names[1]} / start's.",
        "",
        f"| w | parameters | {names[0]} | {names[1]} | {names[0]} - start's | "
        f"{names[1]} - start's |",
        "|---|---|---|---|---|---|",
        f"| start | {_fmt(space.as_dict(start))} | "
        + " | ".join("{:.5g} ± {:.2g}".format(*mean_se(ev_start[:, i])) for i in range(2))
        + " | - | - |",
    ]
    for k in range(len(w)):
        flag = " (stopped: non-finite loss)" if res.diverged[k] else ""
        lines.append(
            f"| {w[k]:g}{flag} | {_fmt(space.as_dict(res.values[k]))} | "
            + " | ".join("{:.5g} ± {:.2g}".format(*mean_se(ev[k, :, i])) for i in range(2))
            + " | "
            + " | ".join(
                "{:+.4g} ± {:.2g}".format(*mean_se(ev[k, :, i] - ev_start[:, i])) for i in range(2)
            )
            + " |"
        )
    lines += [
        "",
        f"Closed-loop runs: {res.n_simulations} in tuning (forward-mode gradient and exact "
        f"runs), {ev.shape[0] * ev.shape[1]} on the unseen seeds. `gains.json`: w = "
        f"{w[pick]:g}. Files: `front.json`, `gains.json`, `history.json`, `{plot}`.",
        "",
    ]
    timing = {"tuning_s": t_tune, "total_s": time.perf_counter() - t_all}
    return ExperimentResult(cfg["name"], "\n".join(lines), metrics, timing)


def _weighted(table: dict, ctx: BuildContext, source: str):
    """The clipped LQR or QP-MPC of ``table`` with its weights as fields (its gain or
    QP assembled in JAX per run), from the table as build_controller read it
    (from_gains included)."""
    merged = apply_gains(table, ctx) if table["from_gains"] is not None else table
    opts = {
        "weights": lqr_weights(merged),
        "force_weight": merged["force_weight_per_n2"],
        "control_rate_hz": ctx.control_rate_hz,
    }
    if table["type"] == "clipped_lqr":
        return weighted_lqr(QuarterCar(), ctx.params, **opts)
    if merged["solver"] != "jax":
        raise ConfigError(
            f"{source}: key 'controllers[0].solver' = {merged['solver']!r}: a tuned QP-MPC "
            "solves its QP inside the differentiable loop; allowed: 'jax'"
        )
    if merged["preview"]:
        raise ConfigError(
            f"{source}: key 'controllers[0].preview' = true: this kind's roads carry no "
            "preview; allowed: false"
        )
    updates = merged.get("jax_set_updates")
    return weighted_qp_mpc(
        QuarterCar(),
        ctx.params,
        horizon=merged["horizon"],
        coil_lag=merged["coil_lag"],
        **({} if updates is None else {"iterations": updates}),
        **opts,
    )


def _fmt(values: dict[str, float]) -> str:
    return ", ".join(f"{k} {v:.4g}" for k, v in values.items())


def _plot(out_dir: Path, names, ev: np.ndarray, ev_start: np.ndarray, w: list[float]) -> str:
    """The front's points and the start, means over the unseen roads (the spread over
    roads is common to every point, so the report gives paired differences instead of
    error bars)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    m = ev.mean(axis=1)
    ax.plot(m[:, 0], m[:, 1], "o", label="tuned (one per weighting w)")
    # One label per cluster of points that would overlap (within 2 % of the spans).
    span = np.ptp(np.vstack([m, ev_start.mean(axis=0)]), axis=0)
    span = np.where(span > 0, span, 1.0)
    labels: dict[tuple[int, int], list[int]] = {}
    for k in range(len(w)):
        cell = tuple(int(v) for v in np.round(m[k] / (0.02 * span)))
        labels.setdefault(cell, []).append(k)
    for ks in labels.values():
        ax.annotate(
            "w = " + ", ".join(f"{w[k]:g}" for k in ks),
            (m[ks[0], 0], m[ks[0], 1]),
            fontsize=7,
            xytext=(4, 4),
            textcoords="offset points",
        )
    s = ev_start.mean(axis=0)
    ax.plot(s[0], s[1], "k^", label="start")
    ax.set_xlabel(f"{names[0]} (mean over the unseen roads)")
    ax.set_ylabel(f"{names[1]} (mean over the unseen roads)")
    ax.margins(0.15)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(out_dir / "front.png", dpi=100)
    plt.close(fig)
    return "front.png"
