"""Control benchmark (kind ``control_benchmark``): rule and model-based controllers beside
the offline optimal bound, on the quarter car or the full vehicle.

Every controller runs on the same roads (one per seed, common random numbers) with the
true plant state or signals (no sensors: the benchmark compares control laws, not
estimators). Traceable controllers run batched in the jitted loop, solver-based ones
(QP-MPC, NMPC) road by road in the host loop (:mod:`workbench.host`). Reported per
controller, as means over the seeds: the quarter-car or road-test metrics, the ISO 2631
Wk-weighted RMS body acceleration, the cost ``J`` of ``[objective]``
(:mod:`design.objective`), the fraction of the bound's improvement it reaches,
``(J_ref - J) / (J_ref - J_bound)`` per seed (``reference``: the passive run), and the
steps that fell back to the safe law. Wall times per control step (median, p99) go to
``timing.json`` and the report: for solver-based controllers the time of each call as
the host loop measures it, for traceable ones the in-loop increment over the passive
run, ``(t_run - t_passive) / steps``, from a second, compiled call.

The bound (quarter car): for every seed, the best current sequence with the whole road
known, by :func:`design.bound.bound_jax` and/or :func:`design.bound.bound_casadi`
(``bound.methods``); with both, their relative cost difference is reported. The bound's
front on the comfort/road-holding plane: the bound for ``J = mean a^2 + w F_t^2`` for
each ``w`` of ``bound.front_tyre_load_weights_per_n2`` (first method, every seed).
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from design.objective import check_weights, objective
from experiments.config import ConfigError, Field, duration_field
from experiments.controllers import BuildContext, build_controller, controller_schema
from experiments.full_vehicle import build_track, trajectory_metrics
from experiments.plants import (
    SIMULATION_SCHEMA,
    build_full_vehicle,
    build_quarter_car,
    check_step,
    integration_substeps,
    plant_schema,
    run_labels,
)
from experiments.quarter_car import (
    METRIC_NAMES as QC_METRICS,
)
from experiments.quarter_car import (
    ROAD_SCHEMA,
    make_roads,
    quarter_car_metrics,
    run_controller,
)
from experiments.registry import register_kind
from experiments.results import ExperimentResult, write_json
from workbench.batch import run_batch
from workbench.full_vehicle import FullVehicle, passive_damper
from workbench.host import is_traceable, simulate_host
from workbench.metrics import psd, wk_weighted_rms
from workbench.quarter_car import QuarterCar
from workbench.roads import SampledRoad
from workbench.simulate import FullStateObserver, SimulationDiverged, TrueStateObserver
from workbench.tracks import TRACK_DIMENSIONS, TRACK_NAMES, four_wheel_road
from workbench.validate import ParameterError

__all__ = ["CONTROL_BENCHMARK_SCHEMA", "run_control_benchmark"]

# config key -> output (design.objective): the weights of J
OBJECTIVE_KEYS = {
    "weight_body_acc_s4_per_m2": "body_acc",
    "weight_suspension_travel_per_m2": "suspension_travel",
    "weight_tyre_load_per_n2": "tyre_load",
    "weight_pitch_acc_s4_per_rad2": "pitch_acc",
    "weight_roll_acc_s4_per_rad2": "roll_acc",
}
_w = {"lo": 0.0}
OBJECTIVE_SCHEMA = {k: Field((float,), default=0.0, **_w) for k in OBJECTIVE_KEYS} | {
    "weight_body_acc_s4_per_m2": Field((float,), default=1.0, **_w, doc="comfort"),
}
BOUND_METHODS = ("jax", "casadi")
BOUND_SCHEMA = {
    "methods": Field(
        (list,), default=["jax", "casadi"], item_types=(str,), doc="jax and/or casadi; [] = off"
    ),
    "front_tyre_load_weights_per_n2": Field(
        (list,), default=[], item_types=(float, int), doc="bound front: weights on tyre load"
    ),
    "max_iter": Field((int,), default=300, lo=1, doc="iterations of each bound solver"),
}


def _track_schema() -> dict:
    s: dict[str, Field] = {
        "name": Field((str,), default="iso8608", choices=TRACK_NAMES, doc="full vehicle only")
    }
    for dims in TRACK_DIMENSIONS.values():
        for key, (default, lo, hi, doc) in dims.items():
            if key in s:
                continue
            t = (str,) if isinstance(default, str) else (int,) if type(default) is int else (float,)
            s[key] = Field(t, default=None, lo=None if t == (str,) else lo, hi=hi, doc=doc)
    return s


CONTROL_BENCHMARK_SCHEMA = {
    "reference": Field((str,), default="", doc="controller the fractions compare with"),
    "plant": plant_schema("quarter_car", "full_vehicle"),
    "road": ROAD_SCHEMA,
    "track": _track_schema(),
    "speed_kmh": Field((float,), default=40.0, lo=0.0, lo_open=True, doc="full vehicle"),
    "duration_s": duration_field(20.0),
    "simulation": SIMULATION_SCHEMA,
    "objective": OBJECTIVE_SCHEMA,
    "bound": BOUND_SCHEMA,
    "passive_c_ns_per_m": Field(
        (float,), default=1800.0, lo=0.0, lo_open=True, doc="quarter car's passive damper"
    ),
    "controllers": [
        controller_schema(
            {
                "damper": Field(
                    (str,),
                    default="mr",
                    choices=("mr", "passive"),
                    doc="the MR damper, or the linear passive damper (passive_c_ns_per_m)",
                )
            }
        )
    ],
}


def _objective(cfg: dict, plant, params, source: str) -> dict[str, float]:
    raw = {OBJECTIVE_KEYS[k]: v for k, v in cfg["objective"].items() if v > 0}
    try:
        return check_weights(raw, plant.output_names(params), where="objective")
    except ParameterError as exc:
        raise ConfigError(f"{source}: [objective]: {exc}") from exc


def _check(cfg: dict, source: str) -> tuple[str, list[int]]:
    kind = cfg["plant"]["type"]
    if not cfg["controllers"]:
        raise ConfigError(f"{source}: key 'controllers' needs at least one [[controllers]] table")
    seeds = cfg["road"]["seeds"]
    if not seeds:
        raise ConfigError(f"{source}: key 'road.seeds' must list at least one seed")
    bad = [m for m in cfg["bound"]["methods"] if m not in BOUND_METHODS]
    if bad:
        raise ConfigError(
            f"{source}: key 'bound.methods' = {cfg['bound']['methods']!r}: {bad[0]!r} is not "
            f"allowed; allowed: {', '.join(BOUND_METHODS)}"
        )
    for w in cfg["bound"]["front_tyre_load_weights_per_n2"]:
        if not (math.isfinite(w) and w > 0):
            raise ConfigError(
                f"{source}: key 'bound.front_tyre_load_weights_per_n2' holds {w!r}; each "
                "must be a number > 0 [1/N^2]"
            )
    if kind == "full_vehicle" and cfg["bound"]["methods"]:
        raise ConfigError(
            f"{source}: key 'bound.methods' = {cfg['bound']['methods']!r}: the offline bound "
            "is built for the quarter car; give methods = [] for the full vehicle"
        )
    if cfg["duration_s"] != cfg["road"]["duration_s"]:
        raise ConfigError(
            f"{source}: key 'duration_s' = {cfg['duration_s']} differs from 'road.duration_s'"
            f" = {cfg['road']['duration_s']}; give one (duration_s)"
        )
    return kind, seeds


def _preview_s(controllers: dict, rate: float) -> float:
    steps = [int(getattr(c, "preview_steps", 0)) for c, _ in controllers.values()]
    return max(steps, default=0) / rate


def _step_times(runs, run_s: float, base_s: float, n_steps: int) -> dict[str, float]:
    """Median and p99 [us] of the host loop's controller calls, or for a traceable
    controller (``runs`` None) its compiled loop's time over the baseline's per step."""
    if runs is None:
        inc = max(run_s - base_s, 0.0) / n_steps * 1e6
        return {"median_us": inc, "p99_us": inc}
    t = np.concatenate([r.step_time_s for r in runs])
    return {"median_us": float(np.median(t) * 1e6), "p99_us": float(np.percentile(t, 99) * 1e6)}


def _fallbacks(ctrl, traj, runs) -> float:
    """Steps that used the safe law, over every run: the host runs' counters, or for a
    traceable controller with ``stats`` its final state in each batched run."""
    if runs is not None:
        return float(sum(r.stats.get("fallbacks", 0.0) for r in runs))
    stats, state = getattr(ctrl, "stats", None), traj.controller_state
    if stats is None or state is None:
        return 0.0
    n = int(np.shape(traj.commands)[0])
    run = lambda i: jax.tree_util.tree_map(lambda v: np.asarray(v)[i], state)  # noqa: E731
    return float(sum(stats(run(i)).get("fallbacks", 0.0) for i in range(n)))


def _qc_runs(cfg, source, controllers, seeds):
    sim = cfg["simulation"]
    rate = sim["control_rate_hz"]
    substeps = integration_substeps(sim, source)
    road_cfg = dict(cfg["road"])
    # the preview reaches past the run: the roads cover it
    road_cfg["duration_s"] = cfg["duration_s"] + _preview_s(controllers, rate)
    roads = make_roads(road_cfg, seeds)
    out = {}
    for name, (ctrl, params) in controllers.items():
        labels = run_labels(name, seeds, "road seed")
        start = time.perf_counter()
        traj, runs = run_controller(
            params, ctrl, roads, cfg["duration_s"], control_rate_hz=rate, substeps=substeps,
            labels=labels,
        )  # fmt: skip
        first = time.perf_counter() - start
        again = None
        if runs is None:  # compiled now: the second call's time is the loop's own
            start = time.perf_counter()
            run_controller(
                params, ctrl, roads, cfg["duration_s"], control_rate_hz=rate,
                substeps=substeps, labels=labels,
            )  # fmt: skip
            again = time.perf_counter() - start
        out[name] = (traj, runs, first if again is None else again)
    return roads, out


def _fv_runs(cfg, source, veh, controllers, seeds):
    """``veh``: the semi-active vehicle (its wheelbase sets the rear axle's road)."""
    sim = cfg["simulation"]
    rate = sim["control_rate_hz"]
    tcfg = dict(cfg["track"])
    track = build_track(tcfg, source)
    span = cfg["duration_s"] + _preview_s(controllers, rate) + 0.01
    try:
        roads = [
            four_wheel_road(track, float(veh.wheelbase), cfg["speed_kmh"], span, 5e-4, seed=s)
            for s in seeds
        ]
    except ParameterError as exc:
        raise ConfigError(f"{source}: [track]/duration_s/speed_kmh: {exc}") from exc
    plant = FullVehicle.for_params(veh, signal_set="full")
    out = {}
    for name, (ctrl, run_veh) in controllers.items():
        labels = run_labels(name, seeds, "road seed")
        obs = FullStateObserver() if ctrl.observation == "state" else TrueStateObserver()
        if is_traceable(ctrl):
            times = []
            for _ in range(2):  # the second call runs compiled
                start = time.perf_counter()
                traj = run_batch(
                    plant, run_veh, ctrl, roads, duration_s=cfg["duration_s"],
                    control_rate_hz=rate, integration_rate_hz=sim["integration_rate_hz"],
                    observers=obs, labels=labels,
                )  # fmt: skip
                times.append(time.perf_counter() - start)
            out[name] = (traj, None, times[-1])
            continue
        runs = []
        for i, road in enumerate(roads):
            try:
                runs.append(
                    simulate_host(
                        plant, run_veh, ctrl, road, cfg["duration_s"], control_rate_hz=rate,
                        integration_rate_hz=sim["integration_rate_hz"], observer=obs,
                    )
                )  # fmt: skip
            except SimulationDiverged as exc:
                raise SimulationDiverged(f"{labels[i]}: {exc}") from exc
        traj = jax.tree_util.tree_map(lambda *v: np.stack(v), *[r.trajectory for r in runs])
        out[name] = (traj, runs, sum(np.sum(r.step_time_s) for r in runs))
    return plant, roads, out


def _bounds(cfg, params, roads, weights, seeds, rate, integ):
    """Per seed: ``{method: BoundResult}``; the front: ``{w: [BoundResult per seed]}``."""
    from design.bound import bound_casadi, bound_jax

    fns = {"jax": bound_jax, "casadi": bound_casadi}
    methods = cfg["bound"]["methods"]
    dur = cfg["duration_s"]
    kw = {
        "control_rate_hz": rate,
        "integration_rate_hz": integ,
        "max_iter": cfg["bound"]["max_iter"],
    }
    per_seed = []
    for values in roads.values:
        road = SampledRoad(values, roads.dt)
        per_seed.append(
            {m: fns[m](QuarterCar(), params, road, dur, weights, **kw) for m in methods}
        )
    front = {}
    for w in cfg["bound"]["front_tyre_load_weights_per_n2"]:
        wts = {**weights, "tyre_load": weights.get("tyre_load", 0.0) + float(w)}
        front[float(w)] = [
            fns[methods[0]](QuarterCar(), params, SampledRoad(v, roads.dt), dur, wts, **kw)
            for v in roads.values
        ]
    return per_seed, front


@register_kind("control_benchmark", CONTROL_BENCHMARK_SCHEMA)
def run_control_benchmark(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Kind ``control_benchmark`` (module docstring)."""
    kind, seeds = _check(cfg, source)
    sim = cfg["simulation"]
    rate = sim["control_rate_hz"]
    if kind == "quarter_car":
        params = build_quarter_car(cfg, source)
        passive = params.replace(damper=passive_damper(cfg["passive_c_ns_per_m"]))
        plant = QuarterCar()
        plant_name = "quarter_car"
    else:
        params, passive = build_full_vehicle(cfg, source)
        plant = FullVehicle.for_params(params)
        plant_name = "full_vehicle"
    weights = _objective(cfg, plant, params, source)
    controllers = {}
    for i, c in enumerate(cfg["controllers"]):
        if c["name"] in controllers:
            raise ConfigError(f"{source}: key 'controllers[{i}].name' = {c['name']!r} repeats")
        ctx = BuildContext(
            plant_name, params, source, f"controllers[{i}]", control_rate_hz=rate,
            state_feedback=True,
        )  # fmt: skip
        run_params = params if c["damper"] == "mr" else passive
        controllers[c["name"]] = (build_controller(c, ctx), run_params)
    ref = cfg["reference"] or next(iter(controllers))
    if ref not in controllers:
        raise ConfigError(
            f"{source}: key 'reference' = {ref!r} names no controller; allowed: "
            f"{', '.join(controllers)}"
        )
    check_step(plant, params, sim, source)
    n_steps = round(cfg["duration_s"] * rate)
    timing: dict[str, float] = {}
    if kind == "quarter_car":
        roads, results = _qc_runs(cfg, source, controllers, seeds)
    else:
        plant, roads, results = _fv_runs(cfg, source, params, controllers, seeds)

    # metrics per controller and seed
    per_seed: dict[str, list[dict]] = {}
    for name, (traj, _, _) in results.items():
        rows = []
        for i in range(len(seeds)):
            sig = {k: np.asarray(v[i]) for k, v in traj.signals.items()}
            m = quarter_car_metrics(sig, rate) if kind == "quarter_car" else _fv_metrics(sig, rate)
            m["cost_j"] = float(objective(sig, weights))
            rows.append(m)
        per_seed[name] = rows
    bound_rows, front = [], {}
    if kind == "quarter_car" and cfg["bound"]["methods"]:
        integ = sim["integration_rate_hz"]
        bound_rows, front = _bounds(cfg, params, roads, weights, seeds, rate, integ)
    j_ref = np.array([r["cost_j"] for r in per_seed[ref]])
    j_bound = None
    if bound_rows:
        j_bound = np.array([min(b.cost for b in row.values()) for row in bound_rows])
    metrics: dict[str, Any] = {}
    for name, rows in per_seed.items():
        keys = list(rows[0])
        m = {k: float(np.mean([r[k] for r in rows])) for k in keys}
        if j_bound is not None:
            j = np.array([r["cost_j"] for r in rows])
            m["fraction_of_bound"] = float(np.mean((j_ref - j) / (j_ref - j_bound)))
            m["beats_bound_on_seeds"] = int(np.sum(j < j_bound * (1 - 1e-9)))
        m["fallbacks"] = _fallbacks(controllers[name][0], *results[name][:2])
        metrics[name] = m
        _, runs, run_s = results[name]
        # baseline of an in-loop time: the reference's run when it too runs in the loop
        base_s = results[ref][2] if results[ref][1] is None else run_s
        st = _step_times(runs, run_s, base_s, n_steps * len(seeds))
        if runs is None:
            timing[f"{name}.in_loop"] = 1.0
        timing[f"{name}.step_median_us"] = st["median_us"]
        timing[f"{name}.step_p99_us"] = st["p99_us"]
    if bound_rows:
        bm: dict[str, Any] = {}
        for meth in cfg["bound"]["methods"]:
            costs = [row[meth].cost for row in bound_rows]
            bm[f"cost_j_{meth}"] = float(np.mean(costs))
            bm[f"success_{meth}"] = int(all(row[meth].success for row in bound_rows))
            timing[f"bound.{meth}_s"] = float(sum(row[meth].wall_time_s for row in bound_rows))
        bm["cost_j"] = float(np.mean(j_bound))
        if len(cfg["bound"]["methods"]) == 2:
            a, b = cfg["bound"]["methods"]
            diff = [abs(r[a].cost - r[b].cost) / min(r[a].cost, r[b].cost) for r in bound_rows]
            bm["methods_rel_diff_max"] = float(np.max(diff))
        bsig = [
            _bound_signals(params, roads, i, row, cfg, rate) for i, row in enumerate(bound_rows)
        ]
        for k in ("rms_body_acc", "rms_tyre_load", "rms_suspension_travel", "wk_rms_body_acc"):
            bm[k] = float(np.mean([s[k] for s in bsig]))
        bm["rms_body_acc_reduction_pct"] = 100.0 * (
            1 - bm["rms_body_acc"] / metrics[ref]["rms_body_acc"]
        )
        metrics["bound"] = bm
        for w, res in front.items():
            fsig = [
                _bound_signals(params, roads, i, {"x": r}, cfg, rate) for i, r in enumerate(res)
            ]
            metrics[f"bound_front_w{w:g}"] = {
                "tyre_load_weight_per_n2": w,
                "rms_body_acc": float(np.mean([s["rms_body_acc"] for s in fsig])),
                "rms_tyre_load": float(np.mean([s["rms_tyre_load"] for s in fsig])),
            }
    write_json(out_dir / "per_seed.json", {"seeds": seeds, **per_seed})
    plots = _plots(out_dir, results, metrics, rate, kind)
    md = _report(cfg, kind, seeds, metrics, timing, ref, plots, weights)
    return ExperimentResult(cfg["name"], md, metrics, timing)


def _fv_metrics(sig: dict, rate: float) -> dict[str, float]:
    m = trajectory_metrics(sig)
    m["wk_rms_body_acc"] = wk_weighted_rms(sig["body_acc"], rate)
    return m


def _bound_signals(params, roads, i, row, cfg, rate) -> dict[str, float]:
    from design.bound import CommandSequence
    from workbench.simulate import simulate

    best = min(row.values(), key=lambda b: b.cost)
    road = SampledRoad(roads.values[i], roads.dt)
    tr = simulate(
        QuarterCar(), params, CommandSequence(best.currents), road, cfg["duration_s"],
        control_rate_hz=rate, integration_rate_hz=cfg["simulation"]["integration_rate_hz"],
    )  # fmt: skip
    return quarter_car_metrics({k: np.asarray(v) for k, v in tr.signals.items()}, rate)


_BAR_QC = ("rms_body_acc", "wk_rms_body_acc", "rms_suspension_travel", "rms_tyre_load")
_BAR_FV = ("rms_body_acc", "rms_pitch_deg", "rms_roll_deg", "rms_tyre_load")


def _plots(out_dir: Path, results, metrics, rate, kind) -> list[str]:
    names = list(results)
    keys = _BAR_QC if kind == "quarter_car" else _BAR_FV
    files = []
    fig, axes = plt.subplots(1, len(keys), figsize=(4 * len(keys), 4))
    for ax, k in zip(axes, keys, strict=True):
        labels = names + (["bound"] if "bound" in metrics and k in metrics["bound"] else [])
        vals = [metrics[n][k] for n in labels]
        ax.bar(range(len(labels)), vals, color=[f"C{i % 10}" for i in range(len(labels))])
        ax.set_xticks(range(len(labels)), labels, rotation=60, ha="right", fontsize=7)
        ax.set_title(k, fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "benchmark_bars.png", dpi=100)
    plt.close(fig)
    files.append("benchmark_bars.png")
    fig, ax = plt.subplots(figsize=(7, 4))
    for n in names:
        f, p = psd(np.asarray(results[n][0].signals["body_acc"][0]), rate)
        ax.semilogy(f, p, lw=0.8, label=n)
    ax.set_xlim(0, 25)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD body acc. [(m/s²)²/Hz]")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_dir / "benchmark_psd.png", dpi=100)
    plt.close(fig)
    files.append("benchmark_psd.png")
    fig, ax = plt.subplots(figsize=(6, 5))
    for i, n in enumerate(names):
        ax.plot(metrics[n]["rms_tyre_load"], metrics[n]["rms_body_acc"], "o", color=f"C{i % 10}")
        ax.annotate(n, (metrics[n]["rms_tyre_load"], metrics[n]["rms_body_acc"]), fontsize=7)
    pts = [(m["rms_tyre_load"], m["rms_body_acc"]) for k, m in metrics.items() if k == "bound"]
    pts += [(m["rms_tyre_load"], m["rms_body_acc"]) for k, m in metrics.items()
            if k.startswith("bound_front")]  # fmt: skip
    if pts:
        pts.sort()
        ax.plot(*zip(*pts, strict=True), "k--s", ms=4, label="offline bound (front)")
        ax.legend(fontsize=8)
    ax.set_xlabel("RMS dynamic tyre load [N]")
    ax.set_ylabel("RMS body acceleration [m/s²]")
    fig.tight_layout()
    fig.savefig(out_dir / "benchmark_plane.png", dpi=100)
    plt.close(fig)
    files.append("benchmark_plane.png")
    return files


def _f(v: float) -> str:
    return f"{v:.4g}" if math.isfinite(v) else str(v)


def _report(cfg, kind, seeds, metrics, timing, ref, plots, weights) -> str:
    title = cfg["title"] or cfg["name"]
    if kind == "quarter_car":
        r = cfg["road"]
        where = f"ISO 8608 class {r['class']} road, {r['speed_kmh']:g} km/h"
        keys = [*QC_METRICS, "cost_j"]
    else:
        where = f"track `{cfg['track']['name']}`, {cfg['speed_kmh']:g} km/h"
        keys = [*_BAR_FV, "rms_suspension_travel", "wk_rms_body_acc", "cost_j"]
    names = [n for n in metrics if not n.startswith("bound")]
    has_bound = "bound" in metrics
    head = ["controller", *keys] + (["fraction of bound"] if has_bound else [])
    head += ["fallbacks", "step median [us]", "step p99 [us]"]
    lines = [
        f"## {title}",
        "",
        f"{where}, {cfg['duration_s']:g} s, seeds {seeds} (means over seeds); true states; "
        f"J = mean of {' + '.join(f'{w:g} {k}^2' for k, w in weights.items())} at the "
        f"control instants; fractions against `{ref}`.",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for n in names:
        m = metrics[n]
        row = [n, *(_f(m[k]) for k in keys)]
        if has_bound:
            row.append(f"{m['fraction_of_bound']:.3f}")
        if timing.get(f"{n}.in_loop", 0.0):  # one number: the loop's increment per step
            row += [f"{m['fallbacks']:g}", f"{timing[f'{n}.step_median_us']:.2f} (in loop)", ""]
        else:
            row += [f"{m['fallbacks']:g}", _f(timing[f"{n}.step_median_us"]),
                    _f(timing[f"{n}.step_p99_us"])]  # fmt: skip
        lines.append("| " + " | ".join(row) + " |")
    if has_bound:
        b = metrics["bound"]
        lines += [
            "",
            f"Offline bound (whole road known): J = {_f(b['cost_j'])}, RMS body acceleration "
            f"{_f(b['rms_body_acc'])} m/s² ({b['rms_body_acc_reduction_pct']:.1f} % below "
            f"`{ref}`), RMS tyre load {_f(b['rms_tyre_load'])} N.",
        ]
        for meth in cfg["bound"]["methods"]:
            lines.append(
                f"- {meth}: mean J {_f(b[f'cost_j_{meth}'])}, all converged: "
                f"{bool(b[f'success_{meth}'])}, {timing[f'bound.{meth}_s']:.0f} s in all"
            )
        if "methods_rel_diff_max" in b:
            lines.append(
                f"- largest relative difference of the two: {b['methods_rel_diff_max']:.2%}"
            )
        for k, f in metrics.items():
            if k.startswith("bound_front"):
                lines.append(
                    f"- bound with tyre-load weight {f['tyre_load_weight_per_n2']:g} 1/N²: RMS "
                    f"body acceleration {_f(f['rms_body_acc'])} m/s², RMS tyre load "
                    f"{_f(f['rms_tyre_load'])} N"
                )
        beaten = [n for n in names if metrics[n].get("beats_bound_on_seeds", 0)]
        lines.append(
            "- no controller beats the bound on any seed"
            if not beaten
            else f"- **beaten on some seed by: {', '.join(beaten)}** (the bound did not converge)"
        )
    lines += ["", "Plots: " + ", ".join(f"`{cfg['name']}/{p}`" for p in plots)]
    return "\n".join(lines)
