"""Experiment kind ``full_vehicle_estimation``: the Kalman filter against the paper's
estimator on the full vehicle, open loop (estimation error) and closed loop.

The controllers are ``[[controllers]]`` tables (any registered type, as in the road
tests): one on the original passive damper (``damper = "passive"``) runs once, on the
true states, under its ``name``; one on the MR damper runs three times, fed by the true
states (``<name>_truth``), by the paper's estimator
(:class:`estimation.baseline.PaperEstimator`, ``<name>_baseline``) and by the Kalman
filter (:class:`estimation.full_vehicle_kf.FullVehicleKalman`, ``<name>_kalman``).
Without tables: ``passive`` and the combined controller (section 3.4), that is the
runs ``passive``, ``combined_truth``, ``combined_baseline``, ``combined_kalman``.
Reductions (eq. 13) are taken against ``reference`` (its true-state run when it is on
the MR damper).

For every ``[[cases]]`` entry (a track and a speed) and every seed, one ``vmap``-ed
batch runs all these closed loops on the same road and the same sensor noise and bias
draws. From the Kalman-fed run of the first controller on the MR damper, both
estimators are re-run on the recorded sensor samples and compared with the simulated
truth: RMS error of the damper relative velocity, the body velocity above each damper,
pitch and roll (after ``settle_s``); seed 0 is also smoothed offline (RTS, filterpy).
Sensor biases are drawn per seed with the configured standard deviations.

Writes ``metrics.json`` (estimator or controller run -> ``<case>/<metric>`` -> SI value),
``cases.json`` (per-seed values), ``estimation_time_history.png``,
``estimation_errors.png``, ``closed_loop.png`` and a report block with the tables of
the estimation error and of the closed-loop performance.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from estimation.baseline import PaperEstimator
from estimation.full_vehicle_kf import (
    INPUTS,
    FullVehicleKalman,
    coil_currents,
    filter_inputs,
    full_vehicle_kalman,
    measurement_noise_std,
    run_filterpy,
    run_scheduled,
)
from estimation.kalman import rts_smooth
from experiments.config import ConfigError, Field, duration_field
from experiments.full_vehicle import (
    CONTROLLER_TABLE,
    PAPER_CONTROLLERS,
    REMOVED_CONTROLLER,
    check_reference,
    controller_tables,
    refuse_controller_table,
)
from experiments.full_vehicle import SENSOR_SCHEMA as ROAD_TEST_SENSORS
from experiments.plants import (
    SIMULATION_SCHEMA,
    build_full_vehicle,
    check_step,
    integration_substeps,
    plant_schema,
)
from experiments.registry import register_kind
from experiments.results import ExperimentResult, write_json
from workbench.batch import Batched, run_batch, stack_controllers, stack_trees
from workbench.full_vehicle import FullVehicle, FullVehicleParams
from workbench.metrics import reduction_ratio, rms, wk_weighted_rms
from workbench.paper import SECTION42_ROAD
from workbench.roads import ISO8608_CLASSES
from workbench.sensors import (
    Measurements,
    SensorSpec,
)
from workbench.simulate import Observer, check_rates, numbers_as_arrays
from workbench.tracks import TABLE5_SPEEDS_KMH, TRACK_NAMES, four_wheel_road, make_track
from workbench.validate import ParameterError

__all__ = ["DEFAULT_CONTROLLERS", "ESTIMATORS", "FEEDS", "LoopRun", "loop_runs", "run_estimation"]

# Without [[controllers]] tables: the passive damper and the combined controller, that is
# the runs passive, combined_truth, combined_baseline and combined_kalman.
DEFAULT_CONTROLLERS = tuple(c for c in PAPER_CONTROLLERS if c["name"] in ("passive", "combined"))
# What a controller on the MR damper is fed: the true states, the paper's estimator and the
# Kalman filter (``_EvalObserver.source`` 0, 1, 2).
FEEDS = ("truth", "baseline", "kalman")
ESTIMATORS = ("baseline", "kalman", "kalman_rts", "imu")
ERROR_METRICS = (
    "rms_error_v_rel",
    "rms_error_v_s",
    "rms_error_pitch_rad",
    "rms_error_roll_rad",
)
LOOP_METRICS = (
    "rms_body_acc",
    "rms_body_acc_wk",
    "rms_body_acc_body_band",
    "rms_pitch_rad",
    "rms_roll_rad",
)
BODY_BAND_HZ = (0.5, 2.0)  # heave, pitch and roll modes at 1.15-1.39 Hz (Appendix A)

# The road test's sensor keys; here the biases are the std of a per-seed draw.
SENSOR_SCHEMA = {
    **{k: v for k, v in ROAD_TEST_SENSORS.items() if k != "enabled"},
    "acc_bias_ms2": Field(
        (float,), default=0.05, lo=0.0, doc="std of the per-corner accelerometer bias draw"
    ),
    "imu_acc_bias_ms2": Field((float,), default=0.02, lo=0.0, doc="std of the IMU bias draw"),
    "angle_bias_deg": Field((float,), default=0.05, lo=0.0, doc="std of the IMU angle bias draw"),
}
KALMAN_SCHEMA = {
    "input": Field((str,), default="raw", choices=INPUTS, doc="samples before/after low-pass"),
    "road_class": Field(
        (str,),
        default=SECTION42_ROAD["road_class"],
        choices=tuple(ISO8608_CLASSES),
        doc="ISO 8608 class of the road model",
    ),
    "n1_per_m": Field((float,), default=0.011, lo=0.0, lo_open=True, doc="eq. (12) cut-off"),
    "force_noise_n": Field((float,), default=20.0, lo=0.0, doc="damper-force model error std"),
    "force_corr_s": Field((float,), default=0.005, lo=0.0, lo_open=True, doc="its correlation"),
    "acc_bias_walk_ms2_per_sqrt_s": Field((float,), default=1e-4, lo=0.0, lo_open=True),
    "angle_bias_walk_deg_per_sqrt_s": Field((float,), default=1e-4, lo=0.0, lo_open=True),
    "gain_schedule_s": Field(
        (float,), default=None, lo=0.0, doc="time-varying gains this long; default the run"
    ),
}
CASE_SCHEMA = {
    "track": Field((str,), required=True, choices=TRACK_NAMES, doc="track name"),
    "speed_kmh": Field((float,), default=None, lo=0.0, lo_open=True, doc="default Table 5"),
    "road_class": Field(
        (str,), default=None, choices=tuple(ISO8608_CLASSES), doc="iso8608 track only"
    ),
}
SCHEMA = {
    "duration_s": duration_field(20.0),
    "settle_s": Field((float,), default=2.0, lo=0.0, doc="start excluded from every RMS"),
    "seeds": Field((int,), default=3, lo=1, hi=32, doc="road, noise and bias realisations"),
    "seed": Field((int,), default=0, lo=0, doc="base seed"),
    "smoother": Field((bool,), default=True, doc="RTS smoother on seed 0 of every case"),
    "road_dt_s": Field((float,), default=5e-4, lo=0.0, lo_open=True),
    "cases": [CASE_SCHEMA],
    "reference": Field(
        (str,),
        default="passive",
        doc="controller that eq. (13) compares the others with (on the MR damper: its "
        "true-state run)",
    ),
    "plant": plant_schema("full_vehicle"),
    "controller": REMOVED_CONTROLLER,
    "controllers": [CONTROLLER_TABLE],
    "sensors": SENSOR_SCHEMA,
    "kalman": KALMAN_SCHEMA,
    "simulation": SIMULATION_SCHEMA,
}


class LoopRun(NamedTuple):
    """One closed loop of a case: its metrics name, the controller table it comes from,
    the damper and vehicle, the controller and what it is fed (one of :data:`FEEDS`)."""

    name: str
    controller: str
    damper: str
    feed: str
    params: FullVehicleParams
    ctrl: Any


def loop_runs(cfg: dict, source: str, veh, passive) -> tuple[list[LoopRun], str]:
    """The closed loops of the ``[[controllers]]`` tables, and the name of the run that
    the reductions compare with (``reference``)."""
    refuse_controller_table(
        cfg,
        source,
        "list the controllers as [[controllers]] tables with name and type ('passive' with "
        "damper = 'passive', and 'mixed' with rho, mu, theta_threshold_deg, "
        "phi_threshold_deg, eq7, i_max_a for the combined controller)",
    )
    tables = controller_tables(cfg, source, veh, passive, DEFAULT_CONTROLLERS)
    check_reference(cfg, source, tables)
    runs: list[LoopRun] = []
    for i, (name, (damper, vehicle, ctrl)) in enumerate(tables.items()):
        for feed in FEEDS if damper == "mr" else ("truth",):
            run = f"{name}_{feed}" if damper == "mr" else name
            taken = [*ESTIMATORS, *(r.name for r in runs)]
            if run in taken:
                raise ConfigError(
                    f"{source}: key 'controllers[{i}].name' = {name!r} gives the run name "
                    f"{run!r}, which is taken; taken: " + ", ".join(repr(n) for n in taken)
                )
            runs.append(LoopRun(run, name, damper, feed, vehicle, ctrl))
    if not any(r.damper == "mr" for r in runs):
        raise ConfigError(
            f"{source}: key 'controllers' needs a controller with damper = 'mr': the "
            "estimators are compared on its loop fed by the Kalman filter"
        )
    ref = cfg["reference"]
    return runs, ref if tables[ref][0] == "passive" else f"{ref}_truth"


class _EvalObserver(Observer):
    """Sensors, the paper's estimator and the Kalman filter in one observer; ``source``
    (0 truth, 1 paper, 2 Kalman) picks what the controller sees, so that one compiled
    loop ``vmap``s over the three feeds."""

    sensors: SensorSpec
    baseline: PaperEstimator
    kalman: FullVehicleKalman
    noise: jax.Array
    source: jax.Array
    kalman_input: str = eqx.field(static=True, default="raw")

    @property
    def rate_hz(self) -> float:
        return self.sensors.rate_hz

    def init(self, plant, params):
        return (
            params,
            self.sensors.init(),
            self.baseline.init(plant, params),
            self.kalman.init(plant, params),
        )

    def step(self, state, plant, x, xdot, road_value, t, key):
        params, s_state, b_state, k_state = state
        k = jnp.round(t * self.sensors.rate_hz).astype(jnp.int32)
        normal = self.noise[jnp.clip(k, 0, self.noise.shape[0] - 1)]
        raw = self.sensors.sample(plant, x, xdot, params, key, normal)
        s_state, y = self.sensors.lowpass(s_state, raw)
        meas = Measurements(y[0:4], y[4:8], y[8], y[9], y[10])
        b_state, o_base = self.baseline.step(b_state, meas)
        yk = raw if self.kalman_input == "raw" else y
        k_state, o_kal = self.kalman.step(k_state, yk, coil_currents(plant, x))
        o_true = plant.observe(x, xdot, road_value, params)
        obs = jax.tree_util.tree_map(
            lambda t0, t1, t2: jnp.where(self.source == 0, t0, jnp.where(self.source == 1, t1, t2)),
            o_true,
            o_base,
            o_kal,
        )
        return (params, s_state, b_state, k_state), obs


def _batched(
    plant, params, ctrls, roads, keys, specs, noises, sources, baseline, kalman, setup, labels
):
    """The runs of one case through the one batched runner; the Kalman filter and the
    paper's estimator are shared (not batched), the sensors and their noise per run."""
    duration, control, integration, kalman_input = setup
    observers = _EvalObserver(specs, baseline, kalman, noises, sources, kalman_input)
    axes = _EvalObserver(0, None, None, 0, 0, kalman_input)
    traj = run_batch(
        plant,
        Batched(params, 0),
        Batched(ctrls, 0),
        Batched(roads, 0),
        duration_s=duration,
        control_rate_hz=control,
        integration_rate_hz=integration,
        observers=Batched(observers, axes),
        keys=list(keys),
        labels=labels,
    )
    return traj.signals, traj.states[..., 18:22]


def _sensor_spec(s: dict, bias: dict | None = None) -> SensorSpec:
    bias = bias or {"acc": 0.0, "imu": 0.0, "angle": 0.0}
    return SensorSpec(
        rate_hz=s["rate_hz"],
        lowpass_hz=s["lowpass_hz"],
        acc_noise_std=s["acc_noise_ms2"],
        acc_bias=jnp.asarray(bias["acc"], dtype=float) * jnp.ones(4),
        imu_acc_noise_std=s["imu_acc_noise_ms2"],
        imu_acc_bias=jnp.asarray(bias["imu"], dtype=float),
        angle_noise_std=math.radians(s["angle_noise_deg"]),
        angle_bias=jnp.asarray(bias["angle"], dtype=float),
    )


def _bias_draw(s: dict, seed: int) -> dict:
    """Per-seed constant biases: one per corner (shared by its sprung and unsprung
    accelerometer, as :class:`SensorSpec` models them), the IMU's, one angle bias."""
    rng = np.random.default_rng(0xB1A5 + seed)
    return {
        "acc": s["acc_bias_ms2"] * rng.standard_normal(4),
        "imu": s["imu_acc_bias_ms2"] * rng.standard_normal(),
        "angle": math.radians(s["angle_bias_deg"]) * rng.standard_normal(),
    }


def _case_id(track: str, speed: float, road_class: str | None) -> str:
    cls = f"_{road_class}" if road_class else ""
    return f"{track}{cls}_{speed:g}kmh"


def _true_channels(sig: dict, i: int) -> np.ndarray:
    return np.concatenate(
        [
            sig["sprung_acc"][i],
            sig["wheel_acc"][i],
            np.stack([sig["body_acc"][i], sig["pitch"][i], sig["roll"][i]], axis=1),
        ],
        axis=1,
    )


def _baseline_offline(est: PaperEstimator, plant, veh: FullVehicleParams, ylp: np.ndarray):
    state = est.init(plant, veh)

    def step(s, y):
        s, o = est.step(s, Measurements(y[0:4], y[4:8], y[8], y[9], y[10]))
        return s, (o.v_s, o.v_u)

    _, (v_s, v_u) = jax.jit(lambda ys: jax.lax.scan(step, state, ys))(jnp.asarray(ylp))
    return np.asarray(v_s), np.asarray(v_u)


def _errors(v_s, v_u, theta, phi, sig, i, tail) -> dict[str, float]:
    return {
        "rms_error_v_rel": rms((v_s - v_u - sig["relative_velocity"][i])[tail]),
        "rms_error_v_s": rms((v_s - sig["sprung_vel"][i])[tail]),
        "rms_error_pitch_rad": rms((theta - sig["pitch"][i])[tail]),
        "rms_error_roll_rad": rms((phi - sig["roll"][i])[tail]),
    }


def _band_rms(a: np.ndarray, fs: float, band: tuple[float, float]) -> float:
    sos = scipy.signal.butter(4, band, btype="bandpass", fs=fs, output="sos")
    return rms(scipy.signal.sosfiltfilt(sos, a))


def _loop_metrics(sig: dict, i: int, tail: slice, fs: float) -> dict[str, float]:
    a = sig["body_acc"][i]
    return {
        "rms_body_acc": rms(a[tail]),
        "rms_body_acc_wk": wk_weighted_rms(a[tail], fs),
        "rms_body_acc_body_band": _band_rms(a[tail], fs, BODY_BAND_HZ),
        "rms_pitch_rad": rms(sig["pitch"][i][tail]),
        "rms_roll_rad": rms(sig["roll"][i][tail]),
    }


def _run_case(cfg, source, case, veh, loops, plant, baseline):
    s, k, sim = cfg["sensors"], cfg["kalman"], cfg["simulation"]
    name = case["track"]
    if case["road_class"] is not None and name != "iso8608":
        raise ConfigError(f"{source}: key 'cases[].road_class' applies to track 'iso8608' only")
    speed = case["speed_kmh"]
    if speed is None:
        if name not in TABLE5_SPEEDS_KMH:
            raise ConfigError(f"{source}: key 'cases[].speed_kmh' is required for track {name!r}")
        speed = TABLE5_SPEEDS_KMH[name]
    dims = {"road_class": case["road_class"]} if case["road_class"] else {}
    n_seeds, T = cfg["seeds"], cfg["duration_s"]
    try:
        track = make_track(name, **dims)
        roads = [
            four_wheel_road(
                track, float(veh.wheelbase), speed, T, cfg["road_dt_s"], seed=cfg["seed"] + r
            )
            for r in range(n_seeds)
        ]
        kalman = full_vehicle_kalman(
            veh,
            _sensor_spec(s),
            speed_kmh=speed,
            road_class=k["road_class"],
            n1_per_m=k["n1_per_m"],
            force_noise_n=k["force_noise_n"],
            force_corr_s=k["force_corr_s"],
            acc_bias_walk_ms2_per_sqrt_s=k["acc_bias_walk_ms2_per_sqrt_s"],
            angle_bias_walk_deg_per_sqrt_s=k["angle_bias_walk_deg_per_sqrt_s"],
            gain_schedule_s=T if k["gain_schedule_s"] is None else k["gain_schedule_s"],
        )
    except ParameterError as exc:
        raise ConfigError(f"{source}: case {name!r}: {exc}") from exc
    cid = _case_id(name, speed, case["road_class"])
    rate = s["rate_hz"]
    n_steps = round(T * rate)
    biases = [_bias_draw(s, cfg["seed"] + r) for r in range(n_seeds)]
    noise = [
        np.asarray(jax.random.normal(jax.random.PRNGKey(cfg["seed"] * 7919 + r), (n_steps, 11)))
        for r in range(n_seeds)
    ]
    runs = [(lr, r) for lr in loops for r in range(n_seeds)]
    sig, currents = _batched(
        plant,
        stack_trees([numbers_as_arrays(lr.params) for lr, _ in runs]),
        stack_controllers([lr.ctrl for lr, _ in runs]),
        stack_trees([roads[r] for _, r in runs]),
        jnp.stack([jax.random.PRNGKey(cfg["seed"] * 1000 + r) for _, r in runs]),
        stack_trees([_sensor_spec(s, biases[r]) for _, r in runs]),
        jnp.stack([jnp.asarray(noise[r]) for _, r in runs]),
        jnp.asarray([FEEDS.index(lr.feed) for lr, _ in runs]),
        baseline,
        kalman,
        (float(T), float(sim["control_rate_hz"]), float(sim["integration_rate_hz"]), k["input"]),
        [f"case {cid}, controller {lr.name!r}, road seed {cfg['seed'] + r}" for lr, r in runs],
    )
    sig = {key: np.asarray(val) for key, val in sig.items()}
    currents = np.asarray(currents)
    tail = slice(round(cfg["settle_s"] * rate), None)
    loop: dict[str, list[dict[str, float]]] = {lr.name: [] for lr in loops}
    for i, (lr, _) in enumerate(runs):
        loop[lr.name].append(_loop_metrics(sig, i, tail, rate))
    kal = next(lr.name for lr in loops if lr.feed == "kalman")
    kal_run = {r: i for i, (lr, r) in enumerate(runs) if lr.name == kal}
    # Open-loop comparison on the samples the Kalman-fed loop recorded.
    errs: dict[str, list[dict[str, float]]] = {e: [] for e in ESTIMATORS}
    nominal = _sensor_spec(s)
    std = measurement_noise_std(nominal)
    b, a = nominal.lowpass_coefficients()
    history = None
    for r in range(n_seeds):
        i = kal_run[r]
        bias = biases[r]
        bias_vec = np.concatenate(
            [bias["acc"], bias["acc"], [bias["imu"], bias["angle"], bias["angle"]]]
        )
        raw = _true_channels(sig, i) + bias_vec + std * noise[r]
        ylp = scipy.signal.lfilter(b, a, raw, axis=0)
        v_s_b, v_u_b = _baseline_offline(baseline, plant, veh, ylp)
        errs["baseline"].append(_errors(v_s_b, v_u_b, ylp[:, 9], ylp[:, 10], sig, i, tail))
        yk = raw if k["input"] == "raw" else ylp
        xs = np.asarray(run_scheduled(kalman, yk, currents[i]))
        lev = np.asarray(kalman.body_levers)
        errs["kalman"].append(
            _errors(xs[:, 7:10] @ lev.T, xs[:, 10:14], xs[:, 1], xs[:, 2], sig, i, tail)
        )
        errs["imu"].append(
            {
                "rms_error_pitch_rad": rms((ylp[:, 9] - sig["pitch"][i])[tail]),
                "rms_error_roll_rad": rms((ylp[:, 10] - sig["roll"][i])[tail]),
                "rms_error_pitch_raw_rad": rms((raw[:, 9] - sig["pitch"][i])[tail]),
                "rms_error_roll_raw_rad": rms((raw[:, 10] - sig["roll"][i])[tail]),
            }
        )
        if r == 0 and cfg["smoother"]:
            xf, pf = run_filterpy(kalman, yk, currents[i])
            x_s, _ = rts_smooth(kalman.model, xf, pf, filter_inputs(kalman, xf, currents[i]))
            errs["kalman_rts"].append(
                _errors(x_s[:, 7:10] @ lev.T, x_s[:, 10:14], x_s[:, 1], x_s[:, 2], sig, i, tail)
            )
            history = {
                "t": np.arange(n_steps) / rate,
                "v_rel_true": sig["relative_velocity"][i][:, 0],
                "v_rel_baseline": (v_s_b - v_u_b)[:, 0],
                "v_rel_kalman": (xs[:, 7:10] @ lev.T - xs[:, 10:14])[:, 0],
                "v_rel_rts": (x_s[:, 7:10] @ lev.T - x_s[:, 10:14])[:, 0],
                "pitch_true": sig["pitch"][i],
                "pitch_imu": ylp[:, 9],
                "pitch_kalman": xs[:, 1],
            }
    return cid, speed, loop, errs, history


def _mean(rows: list[dict[str, float]]) -> dict[str, float]:
    if not rows:
        return {}
    return {m: float(np.mean([row[m] for row in rows])) for m in rows[0]}


def _kept(loop_mean: dict, metric: str, ref: str, name: str) -> tuple[float, float, float]:
    """Reductions (eq. 13) vs the run ``ref`` of the controller ``name`` (on the MR
    damper) on the truth, baseline and Kalman feeds [%]."""
    p0 = loop_mean[ref][metric]
    return tuple(reduction_ratio(p0, loop_mean[f"{name}_{f}"][metric]) for f in FEEDS)


@register_kind("full_vehicle_estimation", SCHEMA)
def run_estimation(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Kalman filter vs the paper's estimator: estimation error and closed loop."""
    if not cfg["cases"]:
        raise ConfigError(f"{source}: key 'cases' needs at least one [[cases]] table")
    if cfg["settle_s"] >= cfg["duration_s"]:
        raise ConfigError(
            f"{source}: key 'settle_s' = {cfg['settle_s']} must be shorter than duration_s"
        )
    veh, passive = build_full_vehicle(cfg, source)
    s, sim = cfg["sensors"], cfg["simulation"]
    try:
        check_rates(s["rate_hz"], sim["control_rate_hz"])
        baseline = PaperEstimator(rate_hz=s["rate_hz"], highpass_hz=s["integrator_highpass_hz"])
    except ParameterError as exc:
        raise ConfigError(f"{source}: [sensors]/[simulation]: {exc}") from exc
    integration_substeps(sim, source, s["rate_hz"], "the sensor rate 'sensors.rate_hz'")
    loops, ref = loop_runs(cfg, source, veh, passive)
    plant = FullVehicle.for_params(veh, signal_set="full")
    if FullVehicle.for_params(passive).bw_n != plant.bw_n:
        plant = FullVehicle(signal_set="full")
    check_step(plant, [veh, passive], sim, source, s["rate_hz"])
    metrics: dict[str, dict[str, float]] = {n: {} for n in (*ESTIMATORS, *(r.name for r in loops))}
    per_case: dict[str, Any] = {}
    histories = {}
    for case in cfg["cases"]:
        cid, speed, loop, errs, hist = _run_case(cfg, source, case, veh, loops, plant, baseline)
        per_case[cid] = {"speed_kmh": speed, "closed_loop": loop, "estimation": errs}
        for est, rows in errs.items():
            for m, val in _mean(rows).items():
                metrics[est][f"{cid}/{m}"] = val
        for v, rows in loop.items():
            for m, val in _mean(rows).items():
                metrics[v][f"{cid}/{m}"] = val
        if hist is not None:
            histories[cid] = hist
    write_json(out_dir / "cases.json", per_case)
    _plots(out_dir, per_case, histories, loops)
    return ExperimentResult(cfg["name"], _report(cfg, per_case, loops, ref), metrics)


def _pct(new: float, old: float) -> str:
    """Change of an error against the paper's estimator, in words (no sign to misread)."""
    red = 100.0 * (1.0 - new / old)
    return f"{abs(red):.0f} % {'lower' if red >= 0 else 'higher'}"


def _controllers(loops: list[LoopRun]) -> dict[str, str]:
    """``{controller name: damper}`` in the order of the tables."""
    return {lr.controller: lr.damper for lr in loops}


def _report(cfg: dict, per_case: dict, loops: list[LoopRun], ref: str) -> str:
    s = cfg["sensors"]
    kal = next(lr.name for lr in loops if lr.feed == "kalman")
    lines = [f"## {cfg['title'] or 'Full vehicle: Kalman filter vs the paper estimator'}", ""]
    lines.append(
        f"{cfg['seeds']} seed(s) per case (road, sensor noise and bias), {cfg['duration_s']:g} s "
        f"runs, RMS after the first {cfg['settle_s']:g} s. Sensors: accelerometer noise "
        f"{s['acc_noise_ms2']:g} m/s², bias std {s['acc_bias_ms2']:g} m/s² per corner; IMU "
        f"{s['imu_acc_noise_ms2']:g} / {s['imu_acc_bias_ms2']:g} m/s², angles "
        f"{s['angle_noise_deg']:g} / {s['angle_bias_deg']:g} deg (noise std / bias std). "
        f"Kalman input: `{cfg['kalman']['input']}` samples; road model class "
        f"{cfg['kalman']['road_class']}. Estimation errors are computed on the samples of the "
        f"loop fed by the Kalman filter (`{kal}`)."
    )
    lines += [
        "",
        "### Estimation error (RMS, mean over seeds)",
        "",
        "| case | estimator | v_rel [m/s] | body vel. v_s [m/s] | pitch [deg] | roll [deg] |",
        "|---|---|---|---|---|---|",
    ]
    verdicts = []
    for cid, c in per_case.items():
        e = {k: _mean(v) for k, v in c["estimation"].items()}
        for est in ("baseline", "kalman", "kalman_rts"):
            if not e.get(est):
                continue
            row = e[est]
            label = {
                "baseline": "paper (sec. 3.1)",
                "kalman": "Kalman",
                "kalman_rts": "RTS (offline)",
            }
            extra = ""
            if est != "baseline":
                extra = f" ({_pct(row['rms_error_v_rel'], e['baseline']['rms_error_v_rel'])})"
            lines.append(
                f"| {cid} | {label[est]} | {row['rms_error_v_rel']:.5f}{extra} | "
                f"{row['rms_error_v_s']:.5f} | {math.degrees(row['rms_error_pitch_rad']):.4f} | "
                f"{math.degrees(row['rms_error_roll_rad']):.4f} |"
            )
        imu = e["imu"]
        lines.append(
            f"| {cid} | IMU reading (low-passed / raw) | - | - | "
            f"{math.degrees(imu['rms_error_pitch_rad']):.4f} / "
            f"{math.degrees(imu['rms_error_pitch_raw_rad']):.4f} | "
            f"{math.degrees(imu['rms_error_roll_rad']):.4f} / "
            f"{math.degrees(imu['rms_error_roll_raw_rad']):.4f} |"
        )
        red = 100.0 * (1 - e["kalman"]["rms_error_v_rel"] / e["baseline"]["rms_error_v_rel"])
        ang_ok = all(
            e["kalman"][f"rms_error_{a}_rad"]
            <= min(imu[f"rms_error_{a}_rad"], imu[f"rms_error_{a}_raw_rad"])
            for a in ("pitch", "roll")
        )
        seeds_red = [
            100.0 * (1 - k["rms_error_v_rel"] / b["rms_error_v_rel"])
            for k, b in zip(c["estimation"]["kalman"], c["estimation"]["baseline"], strict=True)
        ]
        verdicts.append(
            f"- {cid}: v_rel error {abs(red):.0f} % {'lower' if red >= 0 else 'higher'} than "
            "the paper's estimator (reduction per seed "
            f"{', '.join(f'{x:.0f}' for x in seeds_red)} %; target >= 50 %: "
            f"{'yes' if min(seeds_red) >= 50 else ('mean only' if red >= 50 else 'NO')}); "
            f"pitch and roll within the IMU's own error: {'yes' if ang_ok else 'NO'}"
        )
    lines += ["", *verdicts, ""]
    lines += [
        "### Closed loop: the controllers on the MR damper fed by truth, the paper's "
        "estimator and the Kalman filter",
        "",
        f"Γ: reduction vs `{ref}` (eq. 13); kept: Γ(estimate) / Γ(truth) where "
        "Γ(truth) > 2 %. `body band`: body acceleration band-passed "
        f"{BODY_BAND_HZ[0]:g}-{BODY_BAND_HZ[1]:g} Hz (the body modes); `Wk`: ISO 2631-1. "
        "Controllers on the passive damper run on true states only.",
        "",
        f"| case | controller | metric | {ref} | truth | paper est. | Kalman | Γ truth | "
        "Γ paper | Γ Kalman | kept paper | kept Kalman |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    ctrls = _controllers(loops)
    for cid, c in per_case.items():
        lm = {v: _mean(rows) for v, rows in c["closed_loop"].items()}
        for name, damper in ctrls.items():
            if name == ref and damper == "passive":
                continue
            for m in LOOP_METRICS:
                scale = 180.0 / math.pi if m.endswith("_rad") else 1.0
                unit = m.replace("_rad", " [deg]") if m.endswith("_rad") else f"{m} [m/s²]"
                head = f"| {cid} | {name} | {unit} | {scale * lm[ref][m]:.4g} | "
                if damper == "passive":
                    g = reduction_ratio(lm[ref][m], lm[name][m])
                    lines.append(
                        head + f"{scale * lm[name][m]:.4g} | - | - | {g:+.1f} % | - | - | - | - |"
                    )
                    continue
                g_t, g_b, g_k = _kept(lm, m, ref, name)
                kept_b = f"{100 * g_b / g_t:.0f} %" if g_t > 2.0 else "n/a"
                kept_k = f"{100 * g_k / g_t:.0f} %" if g_t > 2.0 else "n/a"
                lines.append(
                    head + " | ".join(f"{scale * lm[f'{name}_{f}'][m]:.4g}" for f in FEEDS) + " | "
                    f"{g_t:+.1f} % | {g_b:+.1f} % | {g_k:+.1f} % | {kept_b} | {kept_k} |"
                )
    lines.append("")
    for cid, c in per_case.items():
        lm = {v: _mean(rows) for v, rows in c["closed_loop"].items()}
        for name in (n for n, d in ctrls.items() if d == "mr"):
            g_t, g_b, g_k = _kept(lm, "rms_body_acc", ref, name)
            truth = lm[f"{name}_truth"]["rms_body_acc"]
            d_b = 100.0 * (lm[f"{name}_baseline"]["rms_body_acc"] / truth - 1.0)
            d_k = 100.0 * (lm[f"{name}_kalman"]["rms_body_acc"] / truth - 1.0)
            if g_t > 2.0:
                verdict = (
                    f"the Kalman-fed loop keeps {100 * g_k / g_t:.0f} % of the true-state "
                    f"reduction of RMS body acceleration (target >= 95 %: "
                    f"{'yes' if g_k >= 0.95 * g_t else 'NO'}), the paper's estimator "
                    f"{100 * g_b / g_t:.0f} %"
                )
            else:
                verdict = (
                    f"on true states `{name}` does not reduce the RMS body acceleration "
                    f"against `{ref}` (Γ = {g_t:+.1f} %), so a kept fraction is not defined; "
                    "the loops' RMS body acceleration differs from the true-state loop's by "
                    f"{d_k:+.2f} % (Kalman) and {d_b:+.2f} % (paper's estimator)"
                )
            lines.append(f"- {cid}, `{name}`: {verdict}")
    lines += [
        "",
        "Plots: `estimation_time_history.png`, `estimation_errors.png`, `closed_loop.png`.",
        "",
    ]
    return "\n".join(lines)


def _plots(out_dir: Path, per_case: dict, histories: dict, loops: list[LoopRun]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if histories:
        cid, h = next(iter(histories.items()))
        t = h["t"]
        win = (t >= 4.0) & (t < 8.0)
        fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
        ax = axes[0]
        ax.plot(t[win], h["v_rel_true"][win], "k", lw=1.2, label="truth")
        ax.plot(t[win], h["v_rel_baseline"][win], color="tab:orange", lw=0.8, label="paper est.")
        ax.plot(t[win], h["v_rel_kalman"][win], color="tab:blue", lw=0.8, label="Kalman")
        ax.plot(t[win], h["v_rel_rts"][win], "--", color="tab:green", lw=0.8, label="RTS")
        ax.set_ylabel("LF damper rel. vel. [m/s]")
        ax.legend(fontsize=8, ncol=4)
        ax.grid(alpha=0.3)
        ax = axes[1]
        deg = 180.0 / np.pi
        ax.plot(t[win], deg * h["pitch_true"][win], "k", lw=1.2, label="truth")
        ax.plot(t[win], deg * h["pitch_imu"][win], color="0.6", lw=0.6, label="IMU")
        ax.plot(t[win], deg * h["pitch_kalman"][win], color="tab:blue", lw=0.8, label="Kalman")
        ax.set_ylabel("pitch [deg]")
        ax.set_xlabel("time [s]")
        ax.legend(fontsize=8, ncol=3)
        ax.grid(alpha=0.3)
        fig.suptitle(f"{cid}, seed 0")
        fig.tight_layout()
        fig.savefig(out_dir / "estimation_time_history.png", dpi=110)
        plt.close(fig)

    cids = list(per_case)
    x = np.arange(len(cids))
    fig, ax = plt.subplots(figsize=(max(5, 2 + 1.6 * len(cids)), 3.8))
    for j, (est, col) in enumerate(
        (("baseline", "tab:orange"), ("kalman", "tab:blue"), ("kalman_rts", "tab:green"))
    ):
        vals = [_mean(per_case[c]["estimation"][est]).get("rms_error_v_rel", np.nan) for c in cids]
        ax.bar(x + (j - 1) * 0.27, vals, 0.27, color=col, label=est)
    ax.set_xticks(x, cids, fontsize=8)
    ax.set_ylabel("RMS error of v_rel [m/s]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "estimation_errors.png", dpi=110)
    plt.close(fig)

    # the colour says the feed (grey: passive damper), the hatch which controller among
    # those on the same damper
    n = len(loops)
    width = 0.8 / n
    fig, ax = plt.subplots(figsize=(max(5, 2 + 0.4 * n * len(cids)), 3.8))
    feed_colour = {"truth": "k", "baseline": "tab:orange", "kalman": "tab:blue"}
    hatches = ("", "//", "..", "xx", "\\\\", "oo", "--", "++")
    ctrls = _controllers(loops)
    rank = {n: [m for m, d in ctrls.items() if d == ctrls[n]].index(n) for n in ctrls}
    for j, lr in enumerate(loops):
        vals = [_mean(per_case[c]["closed_loop"][lr.name])["rms_body_acc"] for c in cids]
        ax.bar(
            x + (j - (n - 1) / 2) * width,
            vals,
            width,
            color="0.5" if lr.damper == "passive" else feed_colour[lr.feed],
            hatch=hatches[rank[lr.controller] % len(hatches)],
            edgecolor="w",
            label=lr.name,
        )
    ax.set_xticks(x, cids, fontsize=8)
    ax.set_ylabel("RMS body acc. [m/s²]")
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out_dir / "closed_loop.png", dpi=110)
    plt.close(fig)
