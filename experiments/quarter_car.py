"""Quarter-car studies driven by config files (kind ``quarter_car``).

A study simulates each configured controller on the same road realisations
(one per seed, common random numbers), averages the metrics over seeds and
sets them beside the paper's values (:mod:`workbench.paper`).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from estimation.evaluate import run_observed_batch
from experiments.config import ConfigError, Field, duration_field
from experiments.controllers import BuildContext, build_controller, controller_schema
from experiments.plants import (
    SIMULATION_SCHEMA,
    build_quarter_car,
    check_step,
    integration_substeps,
    plant_schema,
    run_labels,
)
from experiments.registry import register_kind
from experiments.results import ExperimentResult, write_json
from workbench.host import is_traceable, simulate_host
from workbench.metrics import peak, psd, reduction_ratio, rms, wk_weighted_rms
from workbench.paper import (
    CURRENT_LIMITS_A,
    REFERENCES,
    SECTION42_ROAD,
    SECTION51_SENSORS,
)
from workbench.quarter_car import (
    QuarterCar,
    QuarterCarParams,
)
from workbench.roads import (
    ISO8608_CLASSES,
    SampledRoad,
    iso8608_gd,
    iso8608_harmonics,
    iso8608_white_noise,
)
from workbench.simulate import FullStateObserver, SimulationDiverged

__all__ = [
    "QUARTER_CAR_SCHEMA",
    "check_reduction_against",
    "make_roads",
    "quarter_car_metrics",
    "reduction_metrics",
    "run_controller",
    "run_quarter_car_batch",
]

METRIC_NAMES = (
    "rms_body_acc",
    "peak_body_acc",
    "rms_suspension_travel",
    "rms_tyre_load",
    "peak_tyre_load",
    "wk_rms_body_acc",
)

_pos = {"lo": 0.0, "lo_open": True}
_I_MIN, _I_MAX = CURRENT_LIMITS_A
_num = (float,)
ROAD_SCHEMA = {
    "profile": Field((str,), default="iso8608", choices=("iso8608",)),
    "class": Field((str,), default=SECTION42_ROAD["road_class"], choices=tuple(ISO8608_CLASSES)),
    "gd_m3": Field(_num, default=None, **_pos, doc="overrides the class value"),
    "speed_kmh": Field(_num, default=SECTION42_ROAD["speed_kmh"], **_pos),
    "duration_s": duration_field(20.0),
    "method": Field((str,), default="white_noise", choices=("white_noise", "harmonics")),
    "n1_per_m": Field(_num, default=0.011, **_pos),
    "paper_eq12_scaling": Field((bool,), default=False),
    "sample_rate_hz": Field(_num, default=2000.0, **_pos),
    "seeds": Field((list,), default=[0, 1, 2, 3, 4, 5, 6, 7], item_types=(int,)),
}
QUARTER_CAR_SCHEMA = {
    "reference": Field((str,), default="none", choices=("none", *REFERENCES)),
    "reduction_against": Field(
        (str,),
        default=None,
        doc="name of a controller: the metrics gain each other controller's eq. (13) "
        "reduction ratios against it, '<metric>_reduction_pct' [%] (unset: none)",
    ),
    "road": ROAD_SCHEMA,
    "plant": plant_schema("quarter_car"),
    "simulation": SIMULATION_SCHEMA,
    "controllers": [controller_schema()],
}


def make_roads(road: dict, seeds: list[int] | None = None) -> SampledRoad:
    """Road realisations for every seed, stacked on a leading batch axis."""
    seeds = road["seeds"] if seeds is None else seeds
    gd = road["gd_m3"] if road["gd_m3"] is not None else iso8608_gd(road["class"])
    speed = road["speed_kmh"] / 3.6
    dt = 1.0 / road["sample_rate_hz"]
    duration = road["duration_s"] + 2 * dt
    values = []
    for s in seeds:
        k = jax.random.PRNGKey(s)
        if road["method"] == "white_noise":
            r = iso8608_white_noise(
                k,
                gd,
                speed,
                duration,
                dt,
                n1=road["n1_per_m"],
                paper_eq12_scaling=road["paper_eq12_scaling"],
            )
        else:
            r = iso8608_harmonics(k, gd, speed, duration, dt, n_min=road["n1_per_m"])
        values.append(r.values)
    return SampledRoad(jnp.stack(values), dt)


def run_quarter_car_batch(
    params: QuarterCarParams,
    controller,
    roads: SampledRoad,
    duration: float,
    *,
    control_rate_hz: float = SECTION51_SENSORS["rate_hz"],
    substeps: int = 5,
    labels=None,
    observer=None,
):
    """Closed loops over the batch of roads (``roads.values`` stacked on the first axis);
    the car starts in static equilibrium on each road's first height (true states:
    :func:`estimation.evaluate.run_observed_batch` without an observer, or with
    ``observer``); ``labels`` name the runs in a divergence error."""
    n = roads.values.shape[0]
    return run_observed_batch(
        params,
        controller,
        roads,
        [0] * n,
        duration,
        control_rate_hz=control_rate_hz,
        substeps=substeps,
        labels=labels,
        observer=observer,
    )


def run_controller(
    params: QuarterCarParams,
    controller,
    roads: SampledRoad,
    duration: float,
    *,
    control_rate_hz: float,
    substeps: int,
    labels,
):
    """Every road of the batch with ``controller``: ``(trajectories, host_runs)``.

    A traceable controller runs batched in the jitted loop (true signals, or the true
    state for state feedback) and ``host_runs`` is ``None``; a solver-based one
    (:class:`workbench.host.HostController`) runs road by road in the host loop, and
    ``host_runs`` lists each run's :class:`workbench.host.HostRun` (step times, counters).
    The trajectories are stacked on a leading run axis either way.
    """
    observer = FullStateObserver() if controller.observation == "state" else None
    if is_traceable(controller):
        traj = run_quarter_car_batch(
            params,
            controller,
            roads,
            duration,
            control_rate_hz=control_rate_hz,
            substeps=substeps,
            labels=labels,
            observer=observer,
        )
        return traj, None
    runs = []
    for i, values in enumerate(roads.values):
        try:
            runs.append(
                simulate_host(
                    QuarterCar(),
                    params,
                    controller,
                    SampledRoad(values, roads.dt),
                    duration,
                    control_rate_hz=control_rate_hz,
                    integration_rate_hz=control_rate_hz * substeps,
                    observer=observer,
                )
            )
        except SimulationDiverged as exc:
            label = labels[i] if labels is not None else f"run {i}"
            raise SimulationDiverged(f"{label}: {exc}") from exc
    traj = jax.tree_util.tree_map(lambda *v: jnp.stack(v), *[r.trajectory for r in runs])
    return traj, runs


def quarter_car_metrics(signals: dict[str, Any], fs: float) -> dict[str, float]:
    """The output-contract metrics of one run (SI units)."""
    return {
        "rms_body_acc": rms(signals["body_acc"]),
        "peak_body_acc": peak(signals["body_acc"]),
        "rms_suspension_travel": rms(signals["suspension_travel"]),
        "rms_tyre_load": rms(signals["tyre_load"]),
        "peak_tyre_load": peak(signals["tyre_load"]),
        "wk_rms_body_acc": wk_weighted_rms(signals["body_acc"], fs),
    }


def batch_metrics(traj, fs: float) -> dict[str, dict[str, float]]:
    """Per-seed metrics averaged: ``{metric: mean}`` and ``{metric + '_std': std}``."""
    n = np.asarray(traj.t).shape[0]
    per = [
        quarter_car_metrics({k: np.asarray(v[i]) for k, v in traj.signals.items()}, fs)
        for i in range(n)
    ]
    out = {}
    for m in METRIC_NAMES:
        vals = np.array([p[m] for p in per])
        out[m] = float(vals.mean())
        out[m + "_std"] = float(vals.std(ddof=1)) if len(vals) > 1 else 0.0
    return out


def check_reduction_against(cfg: dict, source: str) -> None:
    """Raise :class:`ConfigError` unless ``reduction_against`` is unset or names one of
    the config's controllers."""
    against = cfg["reduction_against"]
    names = [c["name"] for c in cfg["controllers"]]
    if against is not None and against not in names:
        raise ConfigError(
            f"{source}: key 'reduction_against' = {against!r} names no controller; "
            f"allowed: {', '.join(map(repr, names))}"
        )


def reduction_metrics(
    metrics: dict[str, dict[str, float]], against: str | None
) -> dict[str, dict[str, float]]:
    """``metrics`` (controller -> contract metrics, means over seeds) with, for every
    controller but ``against`` (one of them), the eq. (13) reduction ratio [%] of each
    metric against that controller's, as ``'<metric>_reduction_pct'`` (ratios of the
    means, as Table 3). ``against = None`` returns ``metrics`` unchanged."""
    if against is None:
        return metrics
    base = metrics[against]
    out = {}
    for name, m in metrics.items():
        out[name] = dict(m)
        if name != against:
            for k in METRIC_NAMES:
                out[name][f"{k}_reduction_pct"] = reduction_ratio(base[k], m[k])
    return out


def _fmt(v: float) -> str:
    if v == 0 or not math.isfinite(v):
        return f"{v}"
    return f"{v:.4g}"


def comparison_table(metrics: dict, reference: dict | None, names: list[str]) -> str:
    """Markdown table: metric rows, each controller's value (and the paper's)."""
    keys = [m for m in METRIC_NAMES if m != "wk_rms_body_acc"] + ["wk_rms_body_acc"]
    head = ["metric"]
    for n in names:
        head.append(f"{n} (ours)")
        if reference and n in reference:
            head.append(f"{n} (paper)")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for k in keys:
        row = [f"`{k}`"]
        for n in names:
            m = metrics[n]
            row.append(f"{_fmt(m[k])} ± {_fmt(m[k + '_std'])}")
            if reference and n in reference:
                row.append(_fmt(reference[n].get(k, float("nan"))) if k in reference[n] else "—")
        lines.append("| " + " | ".join(row) + " |")
    base = names[0]
    if len(names) > 1:
        lines.append("")
        lines.append(f"Reduction ratio eq. (13) against `{base}` [%]:")
        lines.append("")
        rh = ["metric"]
        for n in names[1:]:
            rh.append(f"{n} (ours)")
            if reference and n in reference and base in reference:
                rh.append(f"{n} (paper)")
        lines += ["| " + " | ".join(rh) + " |", "|" + "---|" * len(rh)]
        for k in keys:
            row = [f"`{k}`"]
            for n in names[1:]:
                row.append(f"{reduction_ratio(metrics[base][k], metrics[n][k]):.2f}")
                if reference and n in reference and base in reference:
                    if k in reference[n] and k in reference[base]:
                        row.append(f"{reduction_ratio(reference[base][k], reference[n][k]):.2f}")
                    else:
                        row.append("—")
            lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines)


def plot_quarter_car(trajs: dict, fs: float, out_dir: Path, stem: str) -> list[str]:
    """Figure 14 / C1 style time histories (first seed) and the body-acceleration PSD."""
    files = []
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for name, tr in trajs.items():
        t = np.asarray(tr.t[0])
        axes[0].plot(t, np.asarray(tr.signals["body_acc"][0]), lw=0.7, label=name)
        axes[1].plot(t, np.asarray(tr.signals["tyre_load"][0]), lw=0.7, label=name)
    axes[0].set_ylabel("sprung mass acc. [m/s²]")
    axes[1].set_ylabel("tyre dynamic load [N]")
    axes[1].set_xlabel("time [s]")
    axes[0].legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / f"{stem}_time.png", dpi=110)
    plt.close(fig)
    files.append(f"{stem}_time.png")
    fig, ax = plt.subplots(figsize=(7, 4))
    for name, tr in trajs.items():
        f, p = psd(np.asarray(tr.signals["body_acc"][0]), fs)
        ax.semilogy(f, p, lw=0.8, label=name)
    ax.set_xlim(0, 25)
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD body acc. [(m/s²)²/Hz]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / f"{stem}_psd.png", dpi=110)
    plt.close(fig)
    files.append(f"{stem}_psd.png")
    return files


def run_study(cfg: dict, source: str, params: QuarterCarParams | None = None):
    """Simulate every configured controller; returns ``(metrics, trajectories)``."""
    if not cfg["controllers"]:
        raise ConfigError(f"{source}: key 'controllers' needs at least one [[controllers]] table")
    if not cfg["road"]["seeds"]:
        raise ConfigError(f"{source}: key 'road.seeds' must list at least one seed")
    params = build_quarter_car(cfg, source) if params is None else params
    controllers = {}
    for i, c in enumerate(cfg["controllers"]):
        if c["name"] in controllers:
            raise ConfigError(f"{source}: key 'controllers[{i}].name' = {c['name']!r} repeats")
        ctx = BuildContext(
            "quarter_car",
            params,
            source,
            f"controllers[{i}]",
            control_rate_hz=cfg["simulation"]["control_rate_hz"],
            state_feedback=True,
        )
        controllers[c["name"]] = build_controller(c, ctx)
    sim = cfg["simulation"]
    check_step(QuarterCar(), params, sim, source)
    roads = make_roads(cfg["road"])
    fs = sim["control_rate_hz"]
    metrics, trajs = {}, {}
    for name, ctrl in controllers.items():
        tr, _ = run_controller(
            params,
            ctrl,
            roads,
            cfg["road"]["duration_s"],
            control_rate_hz=fs,
            substeps=integration_substeps(sim, source),
            labels=run_labels(name, cfg["road"]["seeds"], "road seed"),
        )
        trajs[name] = tr
        metrics[name] = batch_metrics(tr, fs)
    return metrics, trajs


@register_kind("quarter_car", QUARTER_CAR_SCHEMA)
def quarter_car_study(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Kind ``quarter_car``: controllers on ISO 8608 roads, metrics beside the paper's."""
    check_reduction_against(cfg, source)
    metrics, trajs = run_study(cfg, source)
    names = list(metrics)
    ref = REFERENCES.get(cfg["reference"])
    contract = {n: {k: m[k] for k in METRIC_NAMES} for n, m in metrics.items()}
    contract = reduction_metrics(contract, cfg["reduction_against"])
    write_json(
        out_dir / "metrics_std.json",
        {n: {k: m[k + "_std"] for k in METRIC_NAMES} for n, m in metrics.items()},
    )
    plots = plot_quarter_car(trajs, cfg["simulation"]["control_rate_hz"], out_dir, "quarter_car")
    road = cfg["road"]
    gd = road["gd_m3"] if road["gd_m3"] is not None else iso8608_gd(road["class"])
    title = cfg["title"] or cfg["name"]
    md = [
        f"## {title}",
        "",
        f"Road: ISO 8608 G_d(0.1) = {gd:.3g} m³ ({road['method']}), {road['speed_kmh']} km/h, "
        f"{road['duration_s']} s, {len(road['seeds'])} seeds (mean ± std over seeds). "
        f"Vehicle preset `{cfg['plant']['preset']}`, damper preset `{cfg['plant']['damper']}`.",
        "",
        comparison_table(metrics, ref, names),
        "",
        "Plots: " + ", ".join(f"`{cfg['name']}/{p}`" for p in plots),
    ]
    return ExperimentResult(cfg["name"], "\n".join(md), contract)
