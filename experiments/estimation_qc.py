"""Quarter-car estimation experiment (config kind ``estimation_quarter_car``).

On the same road realisations (one per seed) and the same sensor noise:

1. estimation errors of the Kalman estimator and of the paper's baseline against
   the simulated truth, on the motion of the controller fed by the true states,
   plus the offline RTS smoother on the first seed and the baseline's errors for
   a sweep of its corner frequency;
2. the closed loop with the controller fed by the truth, by the baseline and by
   the Kalman estimate: RMS body acceleration, its reduction against the passive
   damper (eq. 13) and the fraction of the true-state reduction each estimate keeps.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import jax
import matplotlib
import numpy as np

matplotlib.use("Agg")
import matplotlib.pyplot as plt

from estimation.baseline import BASELINE_CORNER_HZ, QuarterCarBaseline
from estimation.evaluate import (
    estimation_errors,
    replay_batch,
    run_observed_batch,
    true_quarter_car_signals,
)
from estimation.kalman import kalman_smooth
from estimation.kalman_qc import BIAS_DRIFT_DEFAULT, GAIN_MODES, quarter_car_kalman
from experiments.config import ConfigError, Field, validate
from experiments.controllers import BuildContext, build_controller, controller_schema
from experiments.plants import (
    SIMULATION_SCHEMA,
    build_quarter_car,
    check_step,
    integration_substeps,
    plant_schema,
    run_labels,
)
from experiments.quarter_car import ROAD_SCHEMA, make_roads
from experiments.registry import register_kind
from experiments.results import ExperimentResult, write_json
from workbench.metrics import psd, reduction_ratio, rms
from workbench.paper import CURRENT_LIMITS_A, SECTION51_SENSORS
from workbench.quarter_car import QuarterCar, QuarterCarObs
from workbench.roads import iso8608_gd
from workbench.sensors import (
    G0,
    QC_BIAS_DEFAULT,
    QC_TRAVEL_NOISE_DEFAULT,
    AccelerometerSpec,
    QuarterCarSensors,
)

__all__ = ["ESTIMATION_QC_SCHEMA", "build_sensors", "run_estimation_quarter_car"]

SEMI_ACTIVE_TYPES = ("skyhook", "smooth_skyhook", "groundhook", "hybrid", "add", "fuzzy")
_num = (float,)
_I_MIN, _I_MAX = CURRENT_LIMITS_A
_pos = {"lo": 0.0, "lo_open": True}
SENSOR_SCHEMA = {
    "rate_hz": Field(
        _num, default=SECTION51_SENSORS["rate_hz"], **_pos, doc="sampling rate (section 5.1)"
    ),
    "lowpass_hz": Field(
        _num,
        default=SECTION51_SENSORS["lowpass_hz"],
        **_pos,
        doc="anti-alias cut-off (section 5.1)",
    ),
    "lowpass_order": Field((int,), default=2, lo=1, hi=8),
    "noise_density_ug_per_sqrt_hz": Field(_num, default=100.0, lo=0.0),
    "bias_sprung_m_per_s2": Field(_num, default=QC_BIAS_DEFAULT[0]),
    "bias_unsprung_m_per_s2": Field(_num, default=QC_BIAS_DEFAULT[1]),
    "range_g": Field(_num, default=10.0, **_pos),
    "sensitivity_mv_per_g": Field(_num, default=200.0, **_pos),
    "adc_bits": Field((int,), default=16, lo=0, hi=32, doc="0: no quantisation"),
    "adc_span_v": Field(_num, default=20.0, **_pos, doc="full input span (+/-10 V)"),
    "travel_sensor": Field((bool,), default=False),
    "travel_noise_m": Field(_num, default=QC_TRAVEL_NOISE_DEFAULT, lo=0.0),
    "seed_offset": Field((int,), default=1000, lo=0, doc="noise stream = offset + road seed"),
}
KALMAN_SCHEMA = {
    "mode": Field((str,), default="steady", choices=GAIN_MODES),
    "design_gd_m3": Field(_num, default=None, **_pos, doc="default: the road's G_d"),
    "design_speed_kmh": Field(_num, default=None, **_pos, doc="default: the road's speed"),
    "bias_drift_m_per_s2_per_sqrt_s": Field(_num, default=BIAS_DRIFT_DEFAULT, lo=0.0),
    "nominal_current_a": Field(_num, default=0.0, lo=_I_MIN, hi=_I_MAX),
}
BASELINE_SCHEMA = {
    "highpass_hz": Field(_num, default=BASELINE_CORNER_HZ, **_pos),
    "leak_hz": Field(_num, default=BASELINE_CORNER_HZ, **_pos),
    "corner_sweep_hz": Field((list,), default=[0.05, 0.1, 0.2, 0.5, 1.0], item_types=(float,)),
}
EVAL_SCHEMA = {
    "settle_s": Field(_num, default=2.0, lo=0.0, doc="start-up left out of the RMS errors"),
    "smoother": Field((bool,), default=True, doc="RTS smoother on the first seed"),
}
ESTIMATION_QC_SCHEMA = {
    "road": ROAD_SCHEMA,
    "plant": plant_schema("quarter_car"),
    "simulation": SIMULATION_SCHEMA,
    "sensors": SENSOR_SCHEMA,
    "kalman": KALMAN_SCHEMA,
    "baseline": BASELINE_SCHEMA,
    "evaluation": EVAL_SCHEMA,
    "controller": Field((dict,), default=None, doc="removed: use [[controllers]] tables"),
    "controllers": [controller_schema()],
}
# Without [[controllers]] tables: sky-hook (eq. 4).
DEFAULT_CONTROLLERS = ({"name": "skyhook", "type": "skyhook"},)
ERROR_KEYS = ("relative_velocity", "body_velocity", "wheel_velocity", "suspension_travel")


def _wrap(source: str, where: str, fn, *args, **kw):
    try:
        return fn(*args, **kw)
    except ValueError as exc:
        raise ConfigError(f"{source}: key '{where}': {exc}") from exc


def build_sensors(s: dict, source: str = "<config>") -> QuarterCarSensors:
    """Quarter-car sensors from a ``[sensors]`` table (units in the key names)."""
    bits = s["adc_bits"]
    lsb = 0.0
    if bits > 0:
        lsb = s["adc_span_v"] / 2**bits / (s["sensitivity_mv_per_g"] * 1e-3) * G0
    spec = _wrap(
        source,
        "sensors",
        AccelerometerSpec,
        noise_density=s["noise_density_ug_per_sqrt_hz"] * 1e-6 * G0,
        adc_lsb=lsb,
        full_scale=s["range_g"] * G0,
    )
    return _wrap(
        source,
        "sensors",
        QuarterCarSensors,
        (s["bias_sprung_m_per_s2"], s["bias_unsprung_m_per_s2"]),
        spec,
        rate_hz=s["rate_hz"],
        lowpass_hz=s["lowpass_hz"],
        lowpass_order=s["lowpass_order"],
        travel_sensor=s["travel_sensor"],
        travel_noise=s["travel_noise_m"],
    )


def _errors_per_seed(obs, states, skip: int) -> dict[str, float]:
    """Errors of each seed, then the mean over seeds (and std as ``*_std``)."""
    n = np.asarray(states).shape[0]
    per = [
        estimation_errors(jax.tree_util.tree_map(lambda a, i=i: a[i], obs), states[i], skip=skip)
        for i in range(n)
    ]
    out = {}
    for k in per[0]:
        v = np.array([p[k] for p in per])
        out[k] = float(v.mean())
        out[k + "_std"] = float(v.std(ddof=1)) if n > 1 else 0.0
    return out


def _body_acc(traj) -> float:
    acc = np.asarray(traj.signals["body_acc"])
    return float(np.mean([rms(a) for a in acc]))


def _fmt(v: float, scale: float = 1.0) -> str:
    return f"{v * scale:.3g}" if math.isfinite(v) else str(v)


def _controllers(cfg: dict, source: str, params) -> dict[str, tuple[dict, Any]]:
    """``{name: (table, controller)}`` of the ``[[controllers]]`` tables (semi-active
    switching laws: each is also run at 0 A as the passive reference)."""
    if cfg.get("controller") is not None:
        raise ConfigError(
            f"{source}: key 'controller' is no longer read: list the controllers as "
            "[[controllers]] tables with name and type (e.g. name = 'skyhook', type = "
            "'skyhook'); see CHANGELOG.md"
        )
    tables = cfg["controllers"] or [
        validate(t, controller_schema(), source, "controllers.") for t in DEFAULT_CONTROLLERS
    ]
    out: dict[str, tuple[dict, Any]] = {}
    for i, c in enumerate(tables):
        where = f"controllers[{i}]"
        if c["type"] not in SEMI_ACTIVE_TYPES:
            raise ConfigError(
                f"{source}: key '{where}.type' = {c['type']!r} is not allowed here; "
                f"allowed: {', '.join(SEMI_ACTIVE_TYPES)} (switching laws with i_min_a/i_max_a)"
            )
        if c["name"] in out or c["name"] == "passive":
            raise ConfigError(
                f"{source}: key '{where}.name' = {c['name']!r} repeats (or is 'passive', the "
                "0 A reference)"
            )
        out[c["name"]] = (
            c,
            build_controller(c, BuildContext("quarter_car", params, source, where)),
        )
    return out


def run_estimation_quarter_car(cfg: dict, source: str):
    """Run the experiment; returns ``(metrics, extras)`` (extras: data for plots)."""
    road_cfg = cfg["road"]
    if not road_cfg["seeds"]:
        raise ConfigError(f"{source}: key 'road.seeds' must list at least one seed")
    sim = cfg["simulation"]
    rate = sim["control_rate_hz"]
    if abs(cfg["sensors"]["rate_hz"] - rate) > 1e-9 * rate:
        raise ConfigError(
            f"{source}: key 'sensors.rate_hz' = {cfg['sensors']['rate_hz']} Hz does not match "
            f"'simulation.control_rate_hz' = {rate} Hz (the estimators run once per control "
            f"period); allowed: {rate}"
        )
    params = build_quarter_car(cfg, source)
    check_step(QuarterCar(), params, sim, source)
    sensors = build_sensors(cfg["sensors"], source)
    gd = road_cfg["gd_m3"] if road_cfg["gd_m3"] is not None else iso8608_gd(road_cfg["class"])
    k = cfg["kalman"]
    design_gd = k["design_gd_m3"] if k["design_gd_m3"] is not None else gd
    design_v = (k["design_speed_kmh"] or road_cfg["speed_kmh"]) / 3.6
    kalman = _wrap(
        source,
        "kalman",
        quarter_car_kalman,
        params,
        sensors,
        road_gd=design_gd,
        speed=design_v,
        bias_drift=k["bias_drift_m_per_s2_per_sqrt_s"],
        nominal_current=k["nominal_current_a"],
        mode=k["mode"],
    )
    b = cfg["baseline"]
    baseline = _wrap(
        source, "baseline", QuarterCarBaseline.build, sensors, b["highpass_hz"], b["leak_hz"]
    )
    ctx = BuildContext("quarter_car", params, source, "controllers")
    controllers = _controllers(cfg, source, params)
    roads = make_roads(road_cfg)
    seeds = np.asarray(road_cfg["seeds"]) + cfg["sensors"]["seed_offset"]
    duration = road_cfg["duration_s"]
    skip = round(cfg["evaluation"]["settle_s"] * rate)
    n_steps = round(duration * rate)
    if skip >= n_steps:
        raise ConfigError(
            f"{source}: key 'evaluation.settle_s' = {cfg['evaluation']['settle_s']} s leaves "
            f"nothing of road.duration_s = {duration} s; allowed: [0, {duration})"
        )
    run = dict(control_rate_hz=rate, substeps=integration_substeps(sim, source))

    # The passive damper is the first controller with I_min = I_max = 0 A: the same
    # compiled loop as the controlled one.
    first_name, (first_cfg, _) = next(iter(controllers.items()))
    passive = build_controller(dict(first_cfg, i_min_a=0.0, i_max_a=0.0), ctx)
    road_seeds = road_cfg["seeds"]
    tr_passive = run_observed_batch(
        params,
        passive,
        roads,
        seeds,
        duration,
        labels=run_labels("passive", road_seeds, "road seed"),
        **run,
    )
    loops = {}
    for name, (_, controller) in controllers.items():
        loops[name] = tuple(
            run_observed_batch(
                params,
                controller,
                roads,
                seeds,
                duration,
                observer=obs,
                labels=run_labels(f"{name}_{fed}", road_seeds, "road seed"),
                **run,
            )
            for fed, obs in (("true", None), ("baseline", baseline), ("kalman", kalman))
        )
    # estimation errors on the motion of the first controller fed by the true states
    tr_true = loops[first_name][0]

    obs_k, info_k = replay_batch(kalman, params, tr_true, roads, seeds, rate)
    obs_b, _ = replay_batch(baseline, params, tr_true, roads, seeds, rate)
    metrics = {
        "kalman": _errors_per_seed(obs_k, tr_true.states, skip),
        "baseline": _errors_per_seed(obs_b, tr_true.states, skip),
    }
    sweep = {}
    for fc in b["corner_sweep_hz"]:
        ob = _wrap(source, "baseline.corner_sweep_hz", QuarterCarBaseline.build, sensors, fc, fc)
        o, _ = replay_batch(ob, params, tr_true, roads, seeds, rate)
        sweep[fc] = _errors_per_seed(o, tr_true.states, skip)

    smoothed = None
    if cfg["evaluation"]["smoother"]:
        ys = np.asarray(info_k["y"][0])
        us = np.asarray(info_k["u"][0])
        _, _, xs, _ = kalman_smooth(
            kalman.model, ys, us, np.asarray(kalman.x0), np.asarray(kalman.P0)
        )
        smoothed = QuarterCarObs(v_s=xs[:, 2], v_u=xs[:, 3], a_s=xs[:, 2] * 0.0, x_rel=xs[:, 0])
        st0 = np.asarray(tr_true.states[0])
        metrics["rts_smoother"] = estimation_errors(smoothed, st0, skip=skip)
        metrics["kalman_seed0"] = estimation_errors(
            jax.tree_util.tree_map(lambda a: a[0], obs_k), st0, skip=skip
        )

    acc_p = _body_acc(tr_passive)
    metrics["passive"] = {"rms_body_acc": acc_p}
    for name, (t_true, t_base, t_kal) in loops.items():
        acc = {"true": _body_acc(t_true), "baseline": _body_acc(t_base), "kalman": _body_acc(t_kal)}
        red_true = reduction_ratio(acc_p, acc["true"])
        for src_name, a in acc.items():
            red = reduction_ratio(acc_p, a)
            metrics[f"{name}_{src_name}"] = {
                "rms_body_acc": a,
                "body_acc_reduction_pct": red,
                "fraction_of_true_reduction": red / red_true if red_true != 0 else float("nan"),
            }
        for src_name, obs, tr in (("kalman", kalman, t_kal), ("baseline", baseline, t_base)):
            o, _ = replay_batch(obs, params, tr, roads, seeds, rate)
            e = _errors_per_seed(o, tr.states, skip)
            metrics[f"{name}_{src_name}"].update(
                {f"in_loop_{kk}": e[kk] for kk in e if kk.startswith("rms_err") and "std" not in kk}
            )
    e_k = metrics["kalman"]["rms_err_relative_velocity"]
    e_b = metrics["baseline"]["rms_err_relative_velocity"]
    metrics["kalman"]["rel_velocity_error_reduction_vs_baseline_pct"] = reduction_ratio(e_b, e_k)
    extras = {
        "tr_true": tr_true,
        "obs_k": obs_k,
        "obs_b": obs_b,
        "smoothed": smoothed,
        "sweep": sweep,
        "gd": gd,
        "rate": rate,
        "skip": skip,
        "ctrl_name": first_name,
        "controllers": tuple(controllers),
    }
    return metrics, extras


def _plots(extras, out_dir: Path) -> list[str]:
    rate = extras["rate"]
    tr = extras["tr_true"]
    truth = true_quarter_car_signals(np.asarray(tr.states[0]))
    t = np.asarray(tr.t[0])
    ob_k = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), extras["obs_k"])
    ob_b = jax.tree_util.tree_map(lambda a: np.asarray(a[0]), extras["obs_b"])
    est = {"baseline": ob_b, "kalman": ob_k}
    if extras["smoothed"] is not None:
        est["RTS smoother"] = extras["smoothed"]
    t0 = min(10.0, t[-1] / 2)
    win = (t >= t0) & (t <= t0 + 2.0)
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    axes[0].plot(t[win], truth["relative_velocity"][win], "k", lw=1.4, label="truth")
    axes[1].plot(t[win], truth["body_velocity"][win], "k", lw=1.4, label="truth")
    for name, o in est.items():
        axes[0].plot(t[win], (o.v_s - o.v_u)[win], lw=0.9, label=name)
        axes[1].plot(t[win], o.v_s[win], lw=0.9, label=name)
    axes[0].set_ylabel("damper relative velocity [m/s]")
    axes[1].set_ylabel("body velocity [m/s]")
    axes[1].set_xlabel("time [s]")
    axes[0].legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    fig.savefig(out_dir / "estimation_time.png", dpi=110)
    plt.close(fig)
    fig, ax = plt.subplots(figsize=(7, 4))
    skip = extras["skip"]
    for name, o in est.items():
        e = ((o.v_s - o.v_u) - truth["relative_velocity"])[skip:]
        f, p = psd(e, rate)
        ax.loglog(f[1:], p[1:], lw=0.8, label=name)
    f, p = psd(truth["relative_velocity"][skip:], rate)
    ax.loglog(f[1:], p[1:], "k", lw=1.2, label="truth (signal)")
    ax.set_xlabel("frequency [Hz]")
    ax.set_ylabel("PSD of the relative-velocity error [(m/s)²/Hz]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "estimation_error_psd.png", dpi=110)
    plt.close(fig)
    return ["estimation_time.png", "estimation_error_psd.png"]


def _report(cfg: dict, metrics: dict, extras: dict, plots: list[str]) -> str:
    road = cfg["road"]
    s = cfg["sensors"]
    title = cfg["title"] or cfg["name"]
    c = extras["ctrl_name"]
    lines = [
        f"## {title}",
        "",
        f"Quarter car (vehicle `{cfg['plant']['preset']}`, damper `{cfg['plant']['damper']}`), "
        f"ISO 8608 road G_d(0.1) = {extras['gd']:.4g} m³, {road['speed_kmh']} km/h, "
        f"{road['duration_s']} s, {len(road['seeds'])} seeds (mean ± std); first "
        f"{cfg['evaluation']['settle_s']} s left out of the errors. Sensors: "
        f"{s['rate_hz']:g} Hz, {s['lowpass_order']}-pole {s['lowpass_hz']:g} Hz low-pass, "
        f"noise {s['noise_density_ug_per_sqrt_hz']:g} µg/√Hz, biases "
        f"{s['bias_sprung_m_per_s2']:g} / {s['bias_unsprung_m_per_s2']:g} m/s², "
        f"{s['adc_bits']}-bit ADC, travel sensor {'on' if s['travel_sensor'] else 'off'}. "
        f"Kalman mode `{cfg['kalman']['mode']}`; baseline corners "
        f"{cfg['baseline']['highpass_hz']:g} / {cfg['baseline']['leak_hz']:g} Hz.",
        "",
        f"Estimation errors on the motion of {c} fed by the true states (RMS, mm/s and mm):",
        "",
        "| quantity | truth RMS | baseline error | Kalman error | Kalman vs baseline |",
        "|---|---|---|---|---|",
    ]
    for q in ERROR_KEYS:
        unit = 1e3
        kb, kk = metrics["baseline"], metrics["kalman"]
        lines.append(
            f"| {q.replace('_', ' ')} | {_fmt(kk['rms_true_' + q], unit)} | "
            f"{_fmt(kb['rms_err_' + q], unit)} ± {_fmt(kb['rms_err_' + q + '_std'], unit)} | "
            f"{_fmt(kk['rms_err_' + q], unit)} ± {_fmt(kk['rms_err_' + q + '_std'], unit)} | "
            f"{reduction_ratio(kb['rms_err_' + q], kk['rms_err_' + q]):+.1f} % |"
        )
    if "rts_smoother" in metrics:
        r, k0 = metrics["rts_smoother"], metrics["kalman_seed0"]
        lines += [
            "",
            "Offline RTS smoother (filterpy) on the first seed, relative-velocity error: "
            f"{_fmt(r['rms_err_relative_velocity'], 1e3)} mm/s (filter: "
            f"{_fmt(k0['rms_err_relative_velocity'], 1e3)} mm/s); body velocity "
            f"{_fmt(r['rms_err_body_velocity'], 1e3)} mm/s (filter: "
            f"{_fmt(k0['rms_err_body_velocity'], 1e3)} mm/s).",
        ]
    lines += [
        "",
        "Baseline corner sweep (high-pass = leak corner), RMS errors [mm/s]:",
        "",
        "| corner [Hz] | relative velocity | body velocity | wheel velocity |",
        "|---|---|---|---|",
    ]
    for fc, e in extras["sweep"].items():
        lines.append(
            f"| {fc:g} | {_fmt(e['rms_err_relative_velocity'], 1e3)} | "
            f"{_fmt(e['rms_err_body_velocity'], 1e3)} | {_fmt(e['rms_err_wheel_velocity'], 1e3)} |"
        )
    names = extras["controllers"]
    lines += [
        "",
        f"Closed loop, {', '.join(names)} fed by each source (RMS body acceleration; "
        f"reduction eq. 13 vs passive 0 A = {metrics['passive']['rms_body_acc']:.4g} m/s²):",
        "",
        "| controller | fed by | RMS body acc. [m/s²] | reduction [%] | fraction of true-state "
        "reduction | in-loop rel. velocity error [mm/s] |",
        "|---|---|---|---|---|---|",
    ]
    for c, src in ((c, src) for c in names for src in ("true", "baseline", "kalman")):
        m = metrics[f"{c}_{src}"]
        err = m.get("in_loop_rms_err_relative_velocity", 0.0)
        lines.append(
            f"| {c} | {src} | {m['rms_body_acc']:.4g} | {m['body_acc_reduction_pct']:.2f} | "
            f"{m['fraction_of_true_reduction']:.3f} | "
            f"{'—' if src == 'true' else _fmt(err, 1e3)} |"
        )
    lines += ["", "Plots: " + ", ".join(f"`{cfg['name']}/{p}`" for p in plots)]
    return "\n".join(lines)


@register_kind("estimation_quarter_car", ESTIMATION_QC_SCHEMA)
def estimation_quarter_car(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Kind ``estimation_quarter_car``: Kalman vs the paper's baseline on the quarter car."""
    metrics, extras = run_estimation_quarter_car(cfg, source)
    write_json(
        out_dir / "baseline_corner_sweep.json",
        {f"{fc:g}": e for fc, e in extras["sweep"].items()},
    )
    plots = _plots(extras, out_dir)
    return ExperimentResult(cfg["name"], _report(cfg, metrics, extras, plots), metrics)
