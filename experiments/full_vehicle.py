"""Full-vehicle experiment kinds: proving-ground road tests (Tables 5-10) and the
rho/mu grid of Appendix D.

``full_vehicle_road_test``: one track per config (one experiment per track, so
``metrics.json`` keeps the contract controller -> metric -> value). Passive (the
original 1800 N s/m damper), sky-hook and the combined controller run on the same
road realisations and sensor-noise draws, ``repetitions`` times, all batched by
``vmap`` in one compiled loop. Metrics are means over the repetitions; the
per-repetition values go to ``repetitions.json``.

``full_vehicle_appendix_d``: one controller on one 1-10 Hz white-noise road at the four
wheels (peak and RMS body acceleration). ``experiments/appendix_d.toml`` sweeps it over
a ``rho`` x ``mu`` grid of the mixed rule and the seeds (a ``[sweep]`` table): the cells
of one seed run as one ``vmap`` batch (:func:`appendix_d_chunk`), and the summary hook
(:func:`appendix_d_summary`) gives the index = peak body acceleration (mean over seeds),
heat map and argmin beside the paper's 0.70/0.10.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import numpy as np

from estimation.baseline import PaperEstimator, SensorObserver
from estimation.full_vehicle_kf import KalmanObserver, full_vehicle_kalman
from experiments.config import ConfigError, Field, Tagged, duration_field, validate
from experiments.controllers import (
    BuildContext,
    build_controller,
    controller_schema,
    controller_types,
)
from experiments.plants import (
    SIMULATION_SCHEMA,
    build_full_vehicle,
    check_step,
    integration_substeps,
    plant_schema,
)
from experiments.registry import SweepHooks, register_kind
from experiments.results import ExperimentResult, write_json
from workbench.batch import run_batch as run_closed_loops
from workbench.damper import MRDamperParams
from workbench.full_vehicle import (
    APPENDIX_A_FREQUENCIES_HZ,
    FullVehicle,
    FullVehicleParams,
    modal_analysis,
)
from workbench.metrics import peak, psd, reduction_ratio, rms
from workbench.paper import ROAD_TEST_TABLES as PAPER_TABLES
from workbench.paper import SECTION34_MIXED_RULE, SECTION51_SENSORS
from workbench.sensors import SensorSpec
from workbench.simulate import check_rates
from workbench.tracks import (
    TABLE5_SPEEDS_KMH,
    TABLE5_TARGET_MODES,
    TRACK_DIMENSIONS,
    TRACK_NAMES,
    four_wheel_road,
    make_track,
    white_noise_road,
)
from workbench.validate import ParameterError

__all__ = [
    "ACC_BANDS_HZ",
    "BAND_METRIC_NAMES",
    "METRIC_NAMES",
    "PAPER_TABLES",
    "appendix_d_cell_table",
    "appendix_d_chunk",
    "appendix_d_chunk_key",
    "appendix_d_road",
    "appendix_d_summary",
    "band_rms",
    "check_appendix_d_sweep",
    "run_appendix_d_cell",
    "run_road_test",
    "sensor_spec",
    "simulate_road_test",
    "trajectory_metrics",
]

METRIC_NAMES = (
    "rms_body_acc",
    "peak_body_acc",
    "rms_suspension_travel",
    "rms_tyre_load",
    "peak_tyre_load",
    "rms_pitch_deg",
    "peak_pitch_deg",
    "rms_roll_deg",
    "peak_roll_deg",
)
MODE_METRIC = {"vertical": "rms_body_acc", "pitch": "rms_pitch_deg", "roll": "rms_roll_deg"}
# Below these passive levels a motion counts as not excited (a symmetric track leaves
# roll at rounding level) and no reduction ratio is formed: m/s^2, deg, m, N.
NOT_EXCITED = {"acc": 1e-2, "deg": 1e-2, "travel": 1e-5, "load": 1.0}


def _floor(metric: str) -> float:
    if "acc" in metric:
        return NOT_EXCITED["acc"]
    if metric.endswith("_deg"):
        return NOT_EXCITED["deg"]
    return NOT_EXCITED["travel"] if "travel" in metric else NOT_EXCITED["load"]


SENSOR_SCHEMA = {
    "enabled": Field((bool,), default=True, doc="sensors + paper estimator (else true states)"),
    "rate_hz": Field(
        (float,), default=SECTION51_SENSORS["rate_hz"], lo=0.0, lo_open=True, doc="sampling rate"
    ),
    "lowpass_hz": Field(
        (float,),
        default=SECTION51_SENSORS["lowpass_hz"],
        lo=0.0,
        lo_open=True,
        doc="low-pass cut-off",
    ),
    "acc_noise_ms2": Field((float,), default=0.05, lo=0.0, doc="accelerometer noise std"),
    "acc_bias_ms2": Field((float,), default=0.0, doc="accelerometer bias"),
    "imu_acc_noise_ms2": Field((float,), default=0.02, lo=0.0, doc="IMU acceleration noise"),
    "imu_acc_bias_ms2": Field((float,), default=0.0, doc="IMU acceleration bias"),
    "angle_noise_deg": Field((float,), default=0.02, lo=0.0, doc="IMU angle noise std"),
    "angle_bias_deg": Field((float,), default=0.0, doc="IMU angle bias"),
    "integrator_highpass_hz": Field(
        (float,),
        default=0.1,
        lo=0.0,
        lo_open=True,
        doc="cut-off of the estimator's band-limited integrator",
    ),
}


def track_schema() -> dict:
    s: dict[str, Field] = {"name": Field((str,), required=True, choices=TRACK_NAMES)}
    for dims in TRACK_DIMENSIONS.values():
        for key, (default, lo, hi, doc) in dims.items():
            if key in s:
                continue
            if isinstance(default, str):
                s[key] = Field((str,), default=None, doc=doc)
            elif isinstance(default, int) and not isinstance(default, bool):
                s[key] = Field((int,), default=None, lo=lo, hi=hi, doc=doc)
            else:
                s[key] = Field((float,), default=None, lo=lo, hi=hi, doc=doc)
    return s


def build_track(tcfg: dict, source: str):
    name = tcfg["name"]
    allowed = TRACK_DIMENSIONS[name]
    dims = {}
    for key, value in tcfg.items():
        if key == "name" or value is None:
            continue
        if key not in allowed:
            raise ConfigError(
                f"{source}: key 'track.{key}' does not apply to track {name!r}; allowed: "
                f"{', '.join(sorted(allowed))}"
            )
        dims[key] = value
    try:
        return make_track(name, **dims)
    except ParameterError as exc:
        raise ConfigError(f"{source}: [track]: {exc}") from exc


def sensor_spec(s: dict) -> SensorSpec:
    """The :class:`workbench.sensors.SensorSpec` of a validated ``[sensors]`` table (SI
    inside; degrees at the config edge)."""
    return SensorSpec(
        rate_hz=s["rate_hz"],
        lowpass_hz=s["lowpass_hz"],
        acc_noise_std=s["acc_noise_ms2"],
        acc_bias=s["acc_bias_ms2"],
        imu_acc_noise_std=s["imu_acc_noise_ms2"],
        imu_acc_bias=s["imu_acc_bias_ms2"],
        angle_noise_std=math.radians(s["angle_noise_deg"]),
        angle_bias=math.radians(s["angle_bias_deg"]),
    )


def build_observer(cfg: dict, source: str) -> tuple[Any, float]:
    s, sim = cfg["sensors"], cfg["simulation"]
    try:
        if not s["enabled"]:
            check_rates(sim["control_rate_hz"], sim["control_rate_hz"])
            return None, sim["control_rate_hz"]
        check_rates(s["rate_hz"], sim["control_rate_hz"])
        spec = sensor_spec(s)
        est = PaperEstimator(rate_hz=s["rate_hz"], highpass_hz=s["integrator_highpass_hz"])
    except ParameterError as exc:
        raise ConfigError(
            f"{source}: [sensors]/[simulation]: {exc} (keys 'sensors.rate_hz', "
            f"'simulation.control_rate_hz')"
        ) from exc
    rate = s["rate_hz"]
    integration_substeps(sim, source, rate, "the sensor rate 'sensors.rate_hz'")
    return SensorObserver(spec, est), rate


# -- batched simulation ----------------------------------------------------------------
def run_batch(
    plant,
    params_list,
    controllers,
    roads,
    keys,
    observer,
    duration_s,
    control,
    integration,
    labels=None,
):
    """Simulate ``len(params_list)`` closed loops in one ``vmap``; returns numpy signals.

    A thin wrapper of :func:`workbench.batch.run_batch` (the one batched runner) that
    keeps only the signals (states are not stored); every run starts in static
    equilibrium on its road; ``labels`` name the runs in a divergence error.
    """
    traj = run_closed_loops(
        plant,
        list(params_list),
        list(controllers),
        list(roads),
        duration_s=float(duration_s),
        control_rate_hz=float(control),
        integration_rate_hz=float(integration),
        observers=observer,
        keys=list(keys),
        keep_states=False,
        labels=labels,
    )
    return {k: np.asarray(v) for k, v in traj.signals.items()}


def trajectory_metrics(sig: dict[str, np.ndarray], index: int | None = None) -> dict[str, float]:
    """Metrics of the output contract from one run's signals (SI; angles in degrees)."""
    g = (lambda k: sig[k]) if index is None else (lambda k: sig[k][index])
    return {
        "rms_body_acc": rms(g("body_acc")),
        "peak_body_acc": peak(g("body_acc")),
        "rms_suspension_travel": rms(g("suspension_travel")),
        "rms_tyre_load": rms(g("tyre_load")),
        "peak_tyre_load": peak(g("tyre_load")),
        "rms_pitch_deg": rms(np.degrees(g("pitch"))),
        "peak_pitch_deg": peak(np.degrees(g("pitch"))),
        "rms_roll_deg": rms(np.degrees(g("roll"))),
        "peak_roll_deg": peak(np.degrees(g("roll"))),
    }


# Body modes (heave, pitch, roll: 1.15-1.39 Hz), wheel modes (6.3-6.8 Hz) and above
# (switching harmonics), Appendix A frequencies [Hz].
ACC_BANDS_HZ = ((0.0, 3.0), (3.0, 10.0), (10.0, math.inf))


def band_rms(x: np.ndarray, rate_hz: float, bands=ACC_BANDS_HZ) -> np.ndarray:
    """RMS of ``x`` in each frequency band [same unit as ``x``] (Parseval split).

    The bands must partition ``[0, inf)``; the squares of the result then add up to
    ``mean(x**2)`` exactly.
    """
    x = np.asarray(x, dtype=float)
    n = x.shape[-1]
    spec = np.abs(np.fft.rfft(x, axis=-1)) ** 2
    w = np.full(spec.shape[-1], 2.0)
    w[0] = 1.0
    if n % 2 == 0:
        w[-1] = 1.0
    f = np.fft.rfftfreq(n, 1.0 / rate_hz)
    power = spec * w / n**2
    return np.stack(
        [np.sqrt(np.sum(power[..., (f >= lo) & (f < hi)], axis=-1)) for lo, hi in bands], axis=-1
    )


# -- road tests ------------------------------------------------------------------------
ROAD_TEST_DAMPER = Field(
    (str,),
    default="mr",
    choices=("mr", "passive"),
    doc="'mr': the [plant] damper; 'passive': the original passive damper (section 2.2)",
)
# One [[controllers]] table of the full-vehicle kinds: name, type, the type's keys, damper.
CONTROLLER_TABLE = controller_schema({"damper": ROAD_TEST_DAMPER})
# The [controller] table of earlier versions: still a known key, so that it is refused
# with a message saying how to migrate (refuse_controller_table).
REMOVED_CONTROLLER = Field((dict,), default=None, doc="removed: use [[controllers]] tables")
# The road test's [sensors] table: the shared sensor chain plus the estimator that feeds
# the controllers (the paper's, or the Kalman filter of docs/estimation-full-vehicle.md).
ROAD_TEST_ESTIMATORS = ("paper", "kalman")
ROAD_TEST_SENSOR_SCHEMA = {
    **SENSOR_SCHEMA,
    "estimator": Field(
        (str,),
        default="paper",
        choices=ROAD_TEST_ESTIMATORS,
        doc="'paper': section 3.1's estimator; 'kalman': estimation.full_vehicle_kf's filter "
        "on the raw samples (sensors.enabled only)",
    ),
}
# Acceleration bands of band_metrics (ACC_BANDS_HZ): metric-name suffixes.
BAND_METRIC_NAMES = ("rms_body_acc_0_3hz", "rms_body_acc_3_10hz", "rms_body_acc_above_10hz")
# Without [[controllers]] tables a road test runs the paper's three (Tables 6-10).
PAPER_CONTROLLERS = (
    {"name": "passive", "type": "passive", "damper": "passive"},
    {"name": "skyhook", "type": "skyhook"},
    {"name": "combined", "type": "mixed"},
)
ROAD_TEST_SCHEMA = {
    "duration_s": duration_field(20.0),
    "speed_kmh": Field((float,), default=None, doc="vehicle speed; default Table 5"),
    "repetitions": Field((int,), default=5, lo=1, hi=64, doc="road/noise realisations"),
    "seed": Field((int,), default=0, lo=0, doc="base seed"),
    "paper_table": Field(
        (str,), default="none", choices=("none", *PAPER_TABLES), doc="Table 6-10 to compare with"
    ),
    "road_dt_s": Field((float,), default=5e-4, lo=0.0, lo_open=True, doc="road sampling step"),
    "linkage_ratio": Field(
        (float,),
        default=1.0,
        lo=0.0,
        lo_open=True,
        hi=10.0,
        doc="damper-to-wheel force ratio (eq. 9's lambda / cos(beta) = 0.557 of the quarter "
        "car): every force term of the MR and the passive damper times this",
    ),
    "band_metrics": Field(
        (bool,),
        default=False,
        doc="also report each controller's RMS body acceleration in the bands 0-3, 3-10 "
        "and > 10 Hz (" + ", ".join(BAND_METRIC_NAMES) + ") in metrics.json",
    ),
    "reference": Field(
        (str,), default="passive", doc="controller that eq. (13) compares the others with"
    ),
    "plant": plant_schema("full_vehicle"),
    "controller": REMOVED_CONTROLLER,
    "controllers": [CONTROLLER_TABLE],
    "sensors": ROAD_TEST_SENSOR_SCHEMA,
    "simulation": SIMULATION_SCHEMA,
    "track": track_schema(),
}


def _speed(cfg: dict, name: str, source: str) -> float:
    speed = cfg["speed_kmh"]
    if speed is None:
        if name not in TABLE5_SPEEDS_KMH:
            raise ConfigError(f"{source}: key 'speed_kmh' is required for track {name!r}")
        speed = TABLE5_SPEEDS_KMH[name]
    if not (math.isfinite(speed) and speed > 0):
        raise ConfigError(f"{source}: key 'speed_kmh' = {speed!r} must be a number > 0")
    return float(speed)


def _scaled_force(d: MRDamperParams, g: float) -> MRDamperParams:
    """The damper with its force (eq. 2: viscous, stiffness and hysteretic terms) times ``g``."""
    return d.replace(
        c0=d.c0 * g, c1=d.c1 * g, k0=d.k0 * g, k1=d.k1 * g, alpha=d.alpha * g, alpha1=d.alpha1 * g
    )


def refuse_controller_table(cfg: dict, source: str, how: str) -> None:
    """Refuse the ``[controller]`` table of earlier versions; ``how`` says what to write."""
    if cfg.get("controller") is not None:
        raise ConfigError(f"{source}: key 'controller' is no longer read: {how}; see CHANGELOG.md")


def controller_tables(
    cfg: dict, source: str, veh, passive, defaults: tuple[dict, ...]
) -> dict[str, tuple[str, FullVehicleParams, Any]]:
    """``{name: (damper, vehicle, controller)}`` from the ``[[controllers]]`` tables.

    ``damper`` is the table's ``'mr'`` (``veh``) or ``'passive'`` (``passive``), the
    vehicle the controller runs on; ``defaults`` are the tables used when the config
    gives none. A repeated name is refused.
    """
    tables = cfg["controllers"] or [
        validate(t, CONTROLLER_TABLE, source, "controllers.") for t in defaults
    ]
    runs: dict[str, tuple[str, FullVehicleParams, Any]] = {}
    for i, c in enumerate(tables):
        where = f"controllers[{i}]"
        if c["name"] in runs:
            raise ConfigError(f"{source}: key '{where}.name' = {c['name']!r} repeats")
        vehicle = passive if c["damper"] == "passive" else veh
        ctx = BuildContext("full_vehicle", vehicle, source, where)
        runs[c["name"]] = (c["damper"], vehicle, build_controller(c, ctx))
    return runs


def check_reference(cfg: dict, source: str, names) -> None:
    """The ``reference`` key must name one of ``names`` (the controllers)."""
    if cfg["reference"] not in names:
        raise ConfigError(
            f"{source}: key 'reference' = {cfg['reference']!r} names no controller; allowed: "
            + ", ".join(repr(n) for n in names)
        )


def road_test_controllers(cfg: dict, source: str, veh, passive) -> dict[str, tuple]:
    """``{name: (vehicle, controller)}`` from the ``[[controllers]]`` tables."""
    refuse_controller_table(
        cfg,
        source,
        "list the controllers as [[controllers]] tables with name and type ('passive' with "
        "damper = 'passive', 'skyhook', and 'mixed' with rho, mu, theta_threshold_deg, "
        "phi_threshold_deg, eq7, i_max_a for the combined controller)",
    )
    tables = controller_tables(cfg, source, veh, passive, PAPER_CONTROLLERS)
    runs = {name: (vehicle, ctrl) for name, (_, vehicle, ctrl) in tables.items()}
    check_reference(cfg, source, runs)
    return runs


def _kalman_observer(cfg: dict, source: str, veh, speed: float, spec) -> KalmanObserver:
    """The sensors of ``spec`` feeding the full-vehicle Kalman filter (default tuning,
    gains scheduled over the whole run) instead of the paper's estimator."""
    try:
        kalman = full_vehicle_kalman(
            veh, spec, speed_kmh=speed, gain_schedule_s=float(cfg["duration_s"])
        )
        return KalmanObserver(spec, kalman)
    except ParameterError as exc:
        raise ConfigError(
            f"{source}: key 'sensors.estimator' = 'kalman': {exc} (the filter models a "
            "damper without a hysteretic force: plant.damper = 'section22_linear' with "
            "plant.yield_share = 0, or 'calibrated')"
        ) from exc


def simulate_road_test(
    cfg: dict,
    source: str,
    extra_controllers: Callable[[FullVehicleParams], dict[str, Any]] | None = None,
    damper_scale: float | None = None,
) -> dict[str, Any]:
    """Run a validated road-test config; the engine of :func:`run_road_test`.

    ``extra_controllers(vehicle)`` returns named controllers run on the semi-active
    vehicle beside passive, sky-hook and combined, on the same roads and noise
    (sensitivity studies);
    ``damper_scale`` multiplies every force term of both the MR and the passive
    damper (a force ratio between damper and wheel, as ``lambda / cos(beta)`` of
    eq. 9 at the damper's own velocity; default: the config's ``linkage_ratio``).
    ``sensors.estimator = "kalman"`` feeds the controllers from
    :class:`estimation.full_vehicle_kf.KalmanObserver` (the filter built for the MR
    vehicle at the track's speed) instead of the paper's estimator. Returns a dict with
    ``track``, ``speed``, ``vehicle``, ``names``, ``signals`` (numpy, run
    ``i * repetitions + r``), ``per_rep`` and ``metrics`` (means over repetitions).
    """
    track = build_track(cfg["track"], source)
    speed = _speed(cfg, track.name, source)
    veh, passive = build_full_vehicle(cfg, source)
    if damper_scale is None:
        damper_scale = cfg["linkage_ratio"]
    if not (math.isfinite(damper_scale) and damper_scale > 0):
        raise ParameterError(f"damper_scale = {damper_scale!r} must be > 0")
    if damper_scale != 1.0:
        veh = veh.replace(damper=_scaled_force(veh.damper, damper_scale))
        passive = passive.replace(damper=_scaled_force(passive.damper, damper_scale))
    observer, sensor_rate = build_observer(cfg, source)
    if observer is not None and cfg["sensors"]["estimator"] == "kalman":
        observer = _kalman_observer(cfg, source, veh, speed, observer.sensors)
    sim = cfg["simulation"]
    n_rep = cfg["repetitions"]
    try:
        roads = [
            four_wheel_road(
                track,
                float(veh.wheelbase),
                speed,
                cfg["duration_s"],
                cfg["road_dt_s"],
                seed=cfg["seed"] + r,
            )
            for r in range(n_rep)
        ]
    except ParameterError as exc:
        raise ConfigError(f"{source}: [track]/duration_s/speed_kmh: {exc}") from exc
    runs = road_test_controllers(cfg, source, veh, passive)
    if extra_controllers is not None:
        runs.update({k: (veh, c) for k, c in extra_controllers(veh).items()})
    plant = FullVehicle.for_params(veh, signal_set="full")
    if FullVehicle.for_params(passive).bw_n != plant.bw_n:
        plant = FullVehicle(signal_set="full")
    check_step(plant, [veh, passive], sim, source, sensor_rate)
    p_list, c_list, r_list, k_list, labels = [], [], [], [], []
    for name, (vehicle, ctrl) in runs.items():
        for r in range(n_rep):
            p_list.append(vehicle)
            c_list.append(ctrl)
            r_list.append(roads[r])
            k_list.append(jax.random.PRNGKey(cfg["seed"] * 1000 + r))
            labels.append(f"controller {name!r}, repetition {r} (road seed {cfg['seed'] + r})")
    sig = run_batch(
        plant,
        p_list,
        c_list,
        r_list,
        k_list,
        observer,
        cfg["duration_s"],
        sim["control_rate_hz"],
        sim["integration_rate_hz"],
        labels,
    )
    per_rep = {
        name: [trajectory_metrics(sig, i * n_rep + r) for r in range(n_rep)]
        for i, name in enumerate(runs)
    }
    metrics = {
        name: {m: float(np.mean([row[m] for row in rows])) for m in METRIC_NAMES}
        for name, rows in per_rep.items()
    }
    return {
        "track": track,
        "speed": speed,
        "vehicle": veh,
        "names": list(runs),
        "signals": sig,
        "per_rep": per_rep,
        "metrics": metrics,
    }


@register_kind("full_vehicle_road_test", ROAD_TEST_SCHEMA)
def run_road_test(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Passive, sky-hook and combined controller on one track (Tables 5-10)."""
    res = simulate_road_test(cfg, source)
    track, speed, veh, sig = res["track"], res["speed"], res["vehicle"], res["signals"]
    per_rep, metrics = res["per_rep"], res["metrics"]
    sim = cfg["simulation"]
    n_rep = cfg["repetitions"]
    write_json(out_dir / "repetitions.json", per_rep)
    write_json(
        out_dir / "setup.json",
        {
            "track": track.name,
            "speed_kmh": speed,
            "dims": track.dims,
            "wheelbase_m": float(veh.wheelbase),
            "repetitions": n_rep,
            "damper": cfg["plant"]["damper"],
            "yield_share": cfg["plant"]["yield_share"],
            "sensors": cfg["sensors"]["enabled"],
        },
    )
    _road_plots(out_dir, sig, n_rep, cfg, track.name, res["names"])
    rate = cfg["sensors"]["rate_hz"] if cfg["sensors"]["enabled"] else sim["control_rate_hz"]
    bands = {
        name: np.sqrt(np.mean(band_rms(sig["body_acc"][i * n_rep : (i + 1) * n_rep], rate) ** 2, 0))
        for i, name in enumerate(res["names"])
    }
    write_json(
        out_dir / "acc_bands.json",
        {"bands_hz": [list(b) for b in ACC_BANDS_HZ], **{k: v for k, v in bands.items()}},
    )
    report = _road_report(cfg, track, speed, metrics, per_rep, bands)
    if cfg["band_metrics"]:
        metrics = {
            name: {
                **row,
                **{k: float(v) for k, v in zip(BAND_METRIC_NAMES, bands[name], strict=True)},
            }
            for name, row in metrics.items()
        }
    return ExperimentResult(cfg["name"], report, metrics)


def _gamma(metrics, ctrl, m, ref="passive"):
    p0 = metrics[ref][m]
    if p0 < _floor(m):
        return float("nan")
    return reduction_ratio(p0, metrics[ctrl][m])


def _gamma_reps(per_rep, ctrl, m, ref="passive"):
    vals = []
    for a, b in zip(per_rep[ref], per_rep[ctrl], strict=True):
        if a[m] >= _floor(m):
            vals.append(reduction_ratio(a[m], b[m]))
    return np.asarray(vals)


def _fmt_gamma(g, reps):
    if not np.isfinite(g):
        return "n/a (not excited)"
    if len(reps) > 1:
        return f"{g:+.1f} ± {np.std(reps, ddof=1):.1f}"
    return f"{g:+.1f}"


def _band_lines(bands) -> list[str]:
    heads = [
        f"{lo:g}-{hi:g} Hz" if math.isfinite(hi) else f"> {lo:g} Hz" for lo, hi in ACC_BANDS_HZ
    ]
    lines = [
        "",
        "RMS body acceleration by band [m/s²] (body modes, wheel modes, switching "
        "harmonics; pooled over repetitions; the squares add up to the mean square):",
        "",
        "| controller | " + " | ".join(heads) + " |",
        "|---" * (len(heads) + 1) + "|",
    ]
    for name, row in bands.items():
        lines.append(f"| {name} | " + " | ".join(f"{v:.4g}" for v in row) + " |")
    return lines


def _road_report(cfg, track, speed, metrics, per_rep, bands=None) -> str:
    title = cfg["title"] or f"Full vehicle on {track.name}"
    ref = cfg["reference"]
    lines = [f"## {title}", ""]
    lines.append(
        f"Track `{track.name}` at {speed:g} km/h, {cfg['duration_s']:g} s, "
        f"{cfg['repetitions']} repetition(s); damper `{cfg['plant']['damper']}`"
        + (
            f" with yield share {cfg['plant']['yield_share']:g}"
            if cfg["plant"]["yield_share"] > 0
            else ""
        )
        + "; "
        f"sensors + paper estimator: {cfg['sensors']['enabled']}. Reduction ratio eq. (13), "
        f"mean ± std over repetitions (positive = better than `{ref}`)."
    )
    names = list(metrics)
    others = [n for n in names if n != ref]
    lines += [
        "",
        "| metric | " + " | ".join(names) + "".join(f" | Γ {n} [%]" for n in others) + " |",
        "|---" * (1 + len(names) + len(others)) + "|",
    ]
    for m in METRIC_NAMES:
        cells = [f"{metrics[n][m]:.4g}" for n in names]
        cells += [
            _fmt_gamma(_gamma(metrics, n, m, ref), _gamma_reps(per_rep, n, m, ref)) for n in others
        ]
        lines.append(f"| {m} | " + " | ".join(cells) + " |")
    if bands is not None:
        lines += _band_lines(bands)
    modes = TABLE5_TARGET_MODES.get(track.name)
    if modes:
        lines += ["", "Targeted modes of Table 5 (RMS, better than passive?):", ""]
        for mode in modes:
            m = MODE_METRIC[mode]
            verdict = []
            for ctrl in others:
                g = _gamma(metrics, ctrl, m, ref)
                if not np.isfinite(g):
                    verdict.append(f"{ctrl} n/a (not excited)")
                else:
                    verdict.append(f"{ctrl} {'yes' if g > 0 else 'NO'} ({g:+.1f} %)")
            lines.append(f"- {mode} (`{m}`): " + ", ".join(verdict))
            if mode == "vertical" and bands is not None:
                # The body modes alone (heave 1.15, pitch 1.21, roll 1.39 Hz, Appendix A),
                # without the wheel-hop band that dominates the rough tracks.
                p0 = bands[ref][0]
                cells = []
                for ctrl in others:
                    g = 100.0 * (p0 - bands[ctrl][0]) / p0
                    cells.append(f"{ctrl} {'yes' if g > 0 else 'NO'} ({g:+.1f} %)")
                lines.append("- vertical, body-mode band 0-3 Hz only: " + ", ".join(cells))
    table = cfg["paper_table"]
    paper_names = {"skyhook", "combined", "passive"}
    if table != "none" and not paper_names <= set(names):
        lines += [
            "",
            f"Table {table} of the paper compares controllers named 'passive', 'skyhook' "
            "and 'combined'; this run has " + ", ".join(names) + ", so it is not set beside it.",
        ]
    elif table != "none":
        t = PAPER_TABLES[table]
        lines += [
            "",
            f"Table {table} of the paper beside ours (Γ in %):",
            "",
            "| row | paper passive | ours passive | paper Γ sky | ours Γ sky | "
            "paper Γ comb | ours Γ comb | sign agrees | combined vs sky-hook (paper / ours) |",
            "|---|---|---|---|---|---|---|---|---|",
        ]
        for label, m, p0, _ps, _pc, gs_p, gc_p in t["rows"]:
            gs, gc = _gamma(metrics, "skyhook", m), _gamma(metrics, "combined", m)
            agree = all(np.sign(a) == np.sign(b) for a, b in ((gs_p, gs), (gc_p, gc)))
            better_p = "better" if gc_p > gs_p else "worse"
            better_o = "better" if gc > gs else "worse"
            lines.append(
                f"| {label} | {p0:.4g} | {metrics['passive'][m]:.4g} | {gs_p:+.2f} | "
                f"{_fmt_gamma(gs, _gamma_reps(per_rep, 'skyhook', m))} | {gc_p:+.2f} | "
                f"{_fmt_gamma(gc, _gamma_reps(per_rep, 'combined', m))} | "
                f"{'yes' if agree else '**NO**'} | {better_p} / {better_o} |"
            )
        worse = [
            label
            for label, m, *_r, gs_p, gc_p in t["rows"]
            if gc_p > gs_p and not _gamma(metrics, "combined", m) > _gamma(metrics, "skyhook", m)
        ]
        if worse:
            lines += [
                "",
                "The paper's combined controller beats sky-hook on every row; ours does not "
                f"on: {'; '.join(worse)}. docs/full-vehicle.md (section 'Where we disagree "
                "with the paper') gives the ablations (mixed-rule cases, thresholds, eq. (7) "
                "reading, true states), the whole rho/mu grid against sky-hook and the "
                "damper force law (viscous or yield, 'yield_share').",
            ]
        if any(
            np.sign(_gamma(metrics, c, r[1])) != np.sign(r[5 if c == "skyhook" else 6])
            for r in t["rows"]
            for c in ("skyhook", "combined")
        ):
            lines += [
                "",
                "Where a sign disagrees, docs/full-vehicle.md (section 'Where we "
                "disagree with the paper') explains why.",
            ]
    lines += ["", "Plots: `time_history.png`, `psd.png`, `error_bars.png`.", ""]
    return "\n".join(lines)


def _road_plots(out_dir: Path, sig, n_rep, cfg, track_name, names) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fs = (
        cfg["sensors"]["rate_hz"]
        if cfg["sensors"]["enabled"]
        else cfg["simulation"]["control_rate_hz"]
    )
    n = sig["body_acc"].shape[1]
    t = np.arange(n) / fs
    known = {"passive": "0.4", "skyhook": "tab:blue", "combined": "tab:red"}
    spare = iter(["tab:green", "tab:orange", "tab:purple", "tab:brown", "tab:pink", "tab:cyan"])
    colours = {n: known.get(n) or next(spare, "k") for n in names}
    panels = [
        ("body_acc", "body acc. [m/s²]", 1.0),
        ("pitch", "pitch [deg]", 180 / np.pi),
        ("roll", "roll [deg]", 180 / np.pi),
    ]
    fig, axes = plt.subplots(3, 1, figsize=(8, 7), sharex=True)
    for ax, (key, lab, scale) in zip(axes, panels, strict=True):
        for i, name in enumerate(names):
            ax.plot(t, scale * sig[key][i * n_rep], lw=0.8, color=colours[name], label=name)
        ax.set_ylabel(lab)
        ax.grid(alpha=0.3)
    axes[0].legend(loc="upper right", fontsize=8)
    axes[-1].set_xlabel("time [s]")
    fig.suptitle(f"{track_name}: time histories (repetition 1)")
    fig.tight_layout()
    fig.savefig(out_dir / "time_history.png", dpi=110)
    plt.close(fig)

    fig, axes = plt.subplots(1, 3, figsize=(11, 3.6))
    for ax, (key, lab, scale) in zip(axes, panels, strict=True):
        for i, name in enumerate(names):
            pxx = []
            for r in range(n_rep):
                f, p = psd(scale * sig[key][i * n_rep + r], fs, nperseg=min(n, 2048))
                pxx.append(p)
            ax.semilogy(f, np.mean(pxx, axis=0), color=colours[name], lw=0.9, label=name)
        ax.set_xlim(0, 15)
        ax.set_xlabel("frequency [Hz]")
        ax.set_title(f"PSD of {lab}", fontsize=9)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "psd.png", dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(5, 3.6))
    vals = [[rms(sig["body_acc"][i * n_rep + r]) for r in range(n_rep)] for i in range(len(names))]
    ax.bar(
        names,
        [np.mean(v) for v in vals],
        yerr=[np.std(v, ddof=1) if len(v) > 1 else 0.0 for v in vals],
        color=[colours[c] for c in names],
        capsize=6,
    )
    ax.set_ylabel("RMS body acc. [m/s²]")
    ax.set_title(f"{track_name}: mean ± std over {n_rep} repetition(s)", fontsize=9)
    fig.tight_layout()
    fig.savefig(out_dir / "error_bars.png", dpi=110)
    plt.close(fig)


# -- Appendix D ------------------------------------------------------------------------
GRID_KEYS = ("rho", "mu")


def _grid_types() -> dict[str, dict]:
    """The registered types with ``rho`` and ``mu`` keys, those keys left unset (the grid
    sets them: a value given in the table is refused by :func:`appendix_d_table`)."""
    unset = Field((float,), default=None, doc="set by the tuning and its grid; do not give")
    return {
        name: {**t.schema, **dict.fromkeys(GRID_KEYS, unset)}
        for name, t in controller_types().items()
        if all(k in t.schema for k in GRID_KEYS)
    }


# The one [[controllers]] table of the tuning kind on Appendix D's case
# (experiments/tuning.py): a type with rho and mu keys (mixed); its name is optional.
APPENDIX_D_CONTROLLER = Tagged(
    tag="type",
    common={
        **controller_schema(named=False).common,
        "name": Field((str,), default=None, doc="label in the report"),
    },
    variants=_grid_types,
)
APPENDIX_D_DEFAULT = {"type": "mixed"}


def appendix_d_table(cfg: dict, source: str) -> dict:
    """The validated controller table of Appendix D (``rho``/``mu`` still unset)."""
    refuse_controller_table(
        cfg,
        source,
        "give the mixed rule as one [[controllers]] table with type = 'mixed' and "
        "theta_threshold_deg, phi_threshold_deg, eq7, i_max_a (the grid sets rho and mu)",
    )
    tables = cfg["controllers"]
    if len(tables) > 1:
        raise ConfigError(
            f"{source}: key 'controllers' takes one [[controllers]] table (the controller "
            f"whose rho and mu the grid sets); got {len(tables)}"
        )
    c = (
        tables[0]
        if tables
        else validate(APPENDIX_D_DEFAULT, APPENDIX_D_CONTROLLER, source, "controllers[0].")
    )
    if c.get("from_gains") is not None:
        # A gains file would replace the rho and mu the grid sets.
        raise ConfigError(
            f"{source}: key 'controllers[0].from_gains' = {c['from_gains']!r} is not read "
            "here: the grid sets rho and mu; give the other keys in the table"
        )
    for key in GRID_KEYS:
        if c[key] is not None:
            raise ConfigError(
                f"{source}: key 'controllers[0].{key}' = {c[key]!r} is set by the grid "
                f"(n_rho x n_mu points in [0, 1]); remove it from the table"
            )
    return c


REMOVED_GRID_KEY = Field(
    (int,), default=None, doc="removed: the grid is a [sweep] table (experiments/appendix_d.toml)"
)
APPENDIX_D_CELL_DEFAULT = {"name": "combined", "type": "mixed"}
APPENDIX_D_SCHEMA = {
    "duration_s": duration_field(10.0),
    "seed": Field(
        (int,), default=0, lo=0, doc="white-noise realisation (and the sensor-noise key)"
    ),
    "f_lo_hz": Field((float,), default=1.0, lo=0.0),
    "f_hi_hz": Field((float,), default=10.0, lo=0.0, lo_open=True),
    "rms_mm": Field((float,), default=5.0, lo=0.0, lo_open=True, doc="road RMS per wheel"),
    "independent_wheels": Field((bool,), default=True, doc="four independent inputs"),
    "road_dt_s": Field((float,), default=1e-3, lo=0.0, lo_open=True),
    "n_rho": REMOVED_GRID_KEY,
    "n_mu": REMOVED_GRID_KEY,
    "seeds": REMOVED_GRID_KEY,
    "plant": plant_schema("full_vehicle"),
    "controller": REMOVED_CONTROLLER,
    "controllers": [controller_schema()],
    "sensors": {**SENSOR_SCHEMA, "enabled": Field((bool,), default=False)},
    "simulation": SIMULATION_SCHEMA,
}
_CELL_LABELS = ("name", "title", "order", "reproduce", "controllers")


def appendix_d_cell_table(cfg: dict, source: str) -> dict:
    """The one validated controller table of an Appendix D cell (default: the mixed
    rule named ``combined`` with the paper's rho/mu); refuses the grid keys of earlier
    versions (the grid is a ``[sweep]`` table now)."""
    for key in ("n_rho", "n_mu", "seeds"):
        if cfg.get(key) is not None:
            raise ConfigError(
                f"{source}: key {key!r} = {cfg[key]!r} is no longer read: the rho/mu grid "
                "and the seeds are a [sweep] table (grid over 'controllers.<name>.rho' and "
                "'controllers.<name>.mu', seeds = [...]; experiments/appendix_d.toml, "
                "docs/sweeps.md); see CHANGELOG.md"
            )
    refuse_controller_table(
        cfg,
        source,
        "give the mixed rule as one [[controllers]] table with type = 'mixed' and "
        "theta_threshold_deg, phi_threshold_deg, eq7, i_max_a (a [sweep] table sets rho "
        "and mu)",
    )
    tables = cfg["controllers"]
    if len(tables) > 1:
        raise ConfigError(
            f"{source}: key 'controllers' takes one [[controllers]] table (the controller "
            f"of the cell; a [sweep] table varies it); got {len(tables)}"
        )
    if tables:
        return tables[0]
    return validate(APPENDIX_D_CELL_DEFAULT, controller_schema(), source, "controllers[0].")


def appendix_d_road(cfg: dict, source: str):
    """The four-wheel white-noise road of an Appendix D cell (seed ``cfg['seed']``)."""
    try:
        return white_noise_road(
            cfg["seed"],
            cfg["duration_s"],
            cfg["road_dt_s"],
            f_lo_hz=cfg["f_lo_hz"],
            f_hi_hz=cfg["f_hi_hz"],
            rms_m=cfg["rms_mm"] * 1e-3,
            independent=cfg["independent_wheels"],
        )
    except ParameterError as exc:
        raise ConfigError(f"{source}: {exc}") from exc


def appendix_d_chunk_key(cfg: dict) -> str:
    """Cells that may share one batch: equal in everything (vehicle, road, seed, rates)
    but the numbers of their controller table."""

    def strip(v: Any) -> Any:
        if isinstance(v, dict):
            return {k: strip(x) for k, x in v.items()}
        if isinstance(v, list):
            return [strip(x) for x in v]
        return "#" if isinstance(v, float) else v

    rest = {k: v for k, v in cfg.items() if k not in _CELL_LABELS}
    return json.dumps(
        {"cell": rest, "controllers": strip(cfg["controllers"])}, sort_keys=True, default=str
    )


def _cell_label(c: dict, seed: int) -> str:
    grid = ", ".join(f"{k} = {c[k]:g}" for k in GRID_KEYS if isinstance(c.get(k), float))
    return f"controller {c['name']!r}{f' ({grid})' if grid else ''}, road seed {seed}"


def appendix_d_chunk(cfgs: list[dict], source: str) -> list[dict[str, float]]:
    """Every cell of a chunk (cells of one :func:`appendix_d_chunk_key`) in one
    vmapped closed-loop batch on their common road; each cell's
    ``{"<controller>/peak_body_acc": m/s², "<controller>/rms_body_acc": m/s²}``."""
    cfg = cfgs[0]
    veh, _ = build_full_vehicle(cfg, source)
    observer, sensor_rate = build_observer(cfg, source)
    sim = cfg["simulation"]
    tables = [appendix_d_cell_table(c, source) for c in cfgs]
    road = appendix_d_road(cfg, source)
    plant = FullVehicle.for_params(veh, signal_set="body_acc")
    check_step(plant, veh, sim, source, sensor_rate)
    ctx = BuildContext("full_vehicle", veh, source, "controllers[0]")
    ctrls = [build_controller(c, ctx) for c in tables]
    n = len(ctrls)
    sig = run_batch(
        plant,
        [veh] * n,
        ctrls,
        [road] * n,
        [jax.random.PRNGKey(cfg["seed"])] * n,
        observer,
        cfg["duration_s"],
        sim["control_rate_hz"],
        sim["integration_rate_hz"],
        [_cell_label(c, cfg["seed"]) for c in tables],
    )
    acc = sig["body_acc"]
    peaks = np.max(np.abs(acc), axis=1)
    rmss = np.sqrt(np.mean(acc**2, axis=1))
    return [
        {f"{c['name']}/peak_body_acc": float(p), f"{c['name']}/rms_body_acc": float(r)}
        for c, p, r in zip(tables, peaks, rmss, strict=True)
    ]


def _grid_axes(sweep) -> tuple[str, str]:
    """The rho and mu axes of an Appendix D sweep, checked to fit the summary."""
    cfg = sweep.cells[0].cfg
    name = appendix_d_cell_table(cfg, sweep.source)["name"]
    want = (f"controllers.{name}.rho", f"controllers.{name}.mu")
    where = f"{sweep.source}: key 'sweep.grid"
    if set(sweep.layout) != set(want) or any(sweep.layout[k] != "grid" for k in want):
        raise ConfigError(
            f"{where}': the Appendix D summary (`workbench reproduce`) needs a [sweep.grid] "
            f"over exactly {want[0]!r} and {want[1]!r} (no zip, cases or random axes); "
            f"got {', '.join(f'{k!r} ({v})' for k, v in sweep.layout.items()) or 'none'}"
        )
    for key, point in zip(want, (1.0, 0.0), strict=True):
        values = list(dict.fromkeys(c.axes[key] for c in sweep.cells))
        if len(values) < 2 or point not in values:
            raise ConfigError(
                f"{where}.{key}' = {values!r}: the Appendix D summary needs at least 2 "
                f"values, {point!r} among them (the sky-hook point rho = 1, mu = 0)"
            )
    return want


def check_appendix_d_sweep(sweep) -> None:
    """Raise ``ConfigError`` (file and ``[sweep]`` key) unless ``sweep`` is a rho x mu
    grid of the cell's controller that :func:`appendix_d_summary` can summarise."""
    _grid_axes(sweep)


def appendix_d_summary(sweep, records: list[dict], out_dir: Path) -> ExperimentResult:
    """The Appendix D experiment from a sweep's stored cells: argmin, paper point and
    sky-hook (``metrics.json``), ``grid.json``, ``heat_map.png`` and the report section
    with the paired difference argmin - paper and the modal table."""
    rho_key, mu_key = _grid_axes(sweep)
    cfg = sweep.cells[0].cfg
    c = appendix_d_cell_table(cfg, sweep.source)
    rho_list = list(dict.fromkeys(cell.axes[rho_key] for cell in sweep.cells))
    mu_list = list(dict.fromkeys(cell.axes[mu_key] for cell in sweep.cells))
    seed_list = list(dict.fromkeys(cell.seed for cell in sweep.cells))
    peaks = np.full((len(seed_list), len(rho_list), len(mu_list)), np.nan)
    rmss = np.full_like(peaks, np.nan)
    for cell, rec in zip(sweep.cells, records, strict=True):
        at = (
            seed_list.index(cell.seed),
            rho_list.index(cell.axes[rho_key]),
            mu_list.index(cell.axes[mu_key]),
        )
        peaks[at] = rec["metrics"][f"{c['name']}/peak_body_acc"]
        rmss[at] = rec["metrics"][f"{c['name']}/rms_body_acc"]
    veh, _ = build_full_vehicle(cfg, sweep.source)
    return _appendix_d_result(
        cfg, c, veh, np.asarray(rho_list), np.asarray(mu_list), peaks, rmss, out_dir
    )


def _appendix_d_result(cfg, c, veh, rhos, mus, peaks, rmss, out_dir) -> ExperimentResult:
    """Metrics, grid.json, heat map and report of peak/RMS body acceleration
    ``(seeds, rho, mu)`` [m/s²]."""
    n_s = peaks.shape[0]
    mean_peak = peaks.mean(axis=0)
    i, j = np.unravel_index(np.argmin(mean_peak), mean_peak.shape)
    rho_p, mu_p = SECTION34_MIXED_RULE["rho"], SECTION34_MIXED_RULE["mu"]
    ip, jp = int(np.argmin(np.abs(rhos - rho_p))), int(np.argmin(np.abs(mus - mu_p)))
    i_s, j_s = int(np.flatnonzero(rhos == 1.0)[0]), int(np.flatnonzero(mus == 0.0)[0])
    metrics = {
        f"argmin_rho{rhos[i]:.2f}_mu{mus[j]:.2f}": {
            "peak_body_acc": float(mean_peak[i, j]),
            "rms_body_acc": float(rmss.mean(0)[i, j]),
        },
        f"paper_rho{rhos[ip]:.2f}_mu{mus[jp]:.2f}": {
            "peak_body_acc": float(mean_peak[ip, jp]),
            "rms_body_acc": float(rmss.mean(0)[ip, jp]),
        },
        "skyhook_rho1.00_mu0.00": {
            "peak_body_acc": float(mean_peak[i_s, j_s]),
            "rms_body_acc": float(rmss.mean(0)[i_s, j_s]),
        },
    }
    write_json(
        out_dir / "grid.json",
        {
            "rho": rhos,
            "mu": mus,
            "mean_peak_body_acc": mean_peak,
            "std_peak_body_acc": peaks.std(axis=0, ddof=1) if n_s > 1 else 0 * mean_peak,
            "mean_rms_body_acc": rmss.mean(axis=0),
            "argmin": {"rho": rhos[i], "mu": mus[j]},
        },
    )
    _heat_map(out_dir, rhos, mus, mean_peak, (i, j), (ip, jp))
    spread = (mean_peak.max() - mean_peak.min()) / mean_peak.min() * 100
    se = peaks.std(axis=0, ddof=1).mean() / math.sqrt(n_s) if n_s > 1 else 0.0
    # common random numbers: every grid point sees the same roads, so the paired
    # difference to the paper's point is much less noisy than each value
    diff = peaks[:, i, j] - peaks[:, ip, jp]
    diff_se = diff.std(ddof=1) / math.sqrt(n_s) if n_s > 1 else float("nan")
    label = f"`{c['name']}` (type `{c['type']}`)" if c["name"] else f"type `{c['type']}`"
    report = "\n".join(
        [
            f"## {cfg['title'] or 'Appendix D: rho/mu grid'}",
            "",
            f"{len(rhos)} x {len(mus)} grid of rho and mu of {label}, {cfg['f_lo_hz']:g}-"
            f"{cfg['f_hi_hz']:g} Hz white noise ({cfg['rms_mm']:g} mm RMS per wheel, "
            f"{'independent' if cfg['independent_wheels'] else 'identical'} wheels), "
            f"{cfg['duration_s']:g} s, {n_s} seed(s); index = peak body acceleration "
            "at the centre of mass (mean over seeds). Heat map: `heat_map.png`.",
            "",
            "| | rho | mu | peak body acc. [m/s²] | RMS body acc. [m/s²] |",
            "|---|---|---|---|---|",
            f"| our argmin | {rhos[i]:.2f} | {mus[j]:.2f} | {mean_peak[i, j]:.4f} | "
            f"{rmss.mean(0)[i, j]:.4f} |",
            f"| paper (Appendix D) | {rho_p:.2f} | {mu_p:.2f} | {mean_peak[ip, jp]:.4f} | "
            f"{rmss.mean(0)[ip, jp]:.4f} |",
            f"| sky-hook (rho 1, mu 0) | 1.00 | 0.00 | {mean_peak[i_s, j_s]:.4f} | "
            f"{rmss.mean(0)[i_s, j_s]:.4f} |",
            "",
            f"Spread of the index over the grid: {spread:.1f} %; mean standard error of one "
            f"grid value over seeds: {se:.4f} m/s².",
            f"Paired difference argmin - paper over the {n_s} seeds (same roads): "
            f"{diff.mean():+.4f} ± {diff_se:.4f} m/s² (mean ± standard error).",
            "",
            _modal_table(veh),
            "",
        ]
    )
    return ExperimentResult(cfg["name"], report, metrics)


@register_kind(
    "full_vehicle_appendix_d",
    APPENDIX_D_SCHEMA,
    sweep=SweepHooks(
        chunk_key=appendix_d_chunk_key,
        run_chunk=appendix_d_chunk,
        check=check_appendix_d_sweep,
        summary=appendix_d_summary,
    ),
)
def run_appendix_d_cell(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """One controller on one Appendix D white-noise road: peak and RMS body
    acceleration [m/s²]. The rho x mu grid over seeds is a sweep of these cells
    (``experiments/appendix_d.toml``; :func:`appendix_d_summary`)."""
    c = appendix_d_cell_table(cfg, source)
    row = appendix_d_chunk([cfg], source)[0]
    m = {k: row[f"{c['name']}/{k}"] for k in ("peak_body_acc", "rms_body_acc")}
    report = "\n".join(
        [
            f"## {cfg['title'] or 'Appendix D white noise'}",
            "",
            f"`{c['name']}` (type `{c['type']}`) on {cfg['f_lo_hz']:g}-{cfg['f_hi_hz']:g} Hz "
            f"white noise ({cfg['rms_mm']:g} mm RMS per wheel, "
            f"{'independent' if cfg['independent_wheels'] else 'identical'} wheels), "
            f"{cfg['duration_s']:g} s, road seed {cfg['seed']}: peak body acceleration "
            f"{m['peak_body_acc']:.4f} m/s², RMS {m['rms_body_acc']:.4f} m/s².",
            "",
        ]
    )
    return ExperimentResult(cfg["name"], report, {c["name"]: m})


def _modal_table(veh: FullVehicleParams) -> str:
    """The vehicle's undamped modes beside Appendix A."""
    modes = modal_analysis(veh)
    rows = [
        "Vehicle model (calibrated SUV set): undamped modes beside Appendix A.",
        "",
        "| mode | Appendix A [Hz] | model [Hz] | error [%] |",
        "|---|---|---|---|",
    ]
    for lab, t, f in zip(
        modes.labels, APPENDIX_A_FREQUENCIES_HZ, np.asarray(modes.frequencies_hz), strict=True
    ):
        rows.append(f"| {lab} | {t:.2f} | {f:.3f} | {100 * (f / t - 1):+.2f} |")
    return "\n".join(rows)


def _heat_map(out_dir, rhos, mus, z, best, paper) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.6, 4.6))
    dm, dr = (mus[1] - mus[0]) / 2, (rhos[1] - rhos[0]) / 2
    im = ax.imshow(
        z,
        origin="lower",
        aspect="auto",
        cmap="viridis",
        extent=(mus[0] - dm, mus[-1] + dm, rhos[0] - dr, rhos[-1] + dr),
    )
    fig.colorbar(im, ax=ax, label="peak body acceleration [m/s²]")
    ax.plot(mus[best[1]], rhos[best[0]], "w*", ms=14, label="our argmin")
    ax.plot(
        mus[paper[1]],
        rhos[paper[0]],
        "rx",
        ms=10,
        mew=2,
        label="paper {rho:.2f}/{mu:.2f}".format(**SECTION34_MIXED_RULE),
    )
    ax.set_xlabel("μ")
    ax.set_ylabel("ρ")
    ax.legend(loc="upper right", fontsize=8)
    ax.set_title("Appendix D: mixed-rule grid", fontsize=10)
    fig.tight_layout()
    fig.savefig(out_dir / "heat_map.png", dpi=110)
    plt.close(fig)
