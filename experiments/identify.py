"""Identification experiment kinds, run by ``workbench identify CONFIG --out DIR``.

- ``identify_rig_synthetic``: section 2.2 protocol on synthetic data from a known
  dissipative parameter set; round trip, identifiability, Table 1/2-like report.
- ``identify_boucwen_benchmark``: Noel & Schoukens (2016) benchmark, estimated on
  the estimation record only, then tested in free run on the two test records.
- ``identify_damper_measured``: Spencer model fitted to a measured damper record
  (Dyke), validated on a second record, beside the published parameters.

Each writes ``params.json`` (name -> SI value), ``metrics.json``, PNG plots and a
markdown block for ``report.md``.
"""

from __future__ import annotations

import functools
import math
import os
import time
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments.config import ConfigError, Field
from experiments.identify_report import (
    mape_table_md,
    param_table_md,
    plot_loops,
    plot_residuals,
    plot_timeseries,
)
from experiments.progress import progress_bar
from experiments.registry import register_kind
from experiments.results import ExperimentResult, write_json
from identification.data import (
    DataError,
    Dataset,
    load_boucwen_estimation,
    load_boucwen_test,
    load_dataset,
    load_dyke,
)
from identification.fit import FitProblem, FitResult, covariance, covariance_from_jacobian, fit
from identification.metrics import MAPE_THRESHOLD, fit_percent, mape, nrmse, rmse
from identification.models import (
    BoucWenOscillator,
    HyperbolicTangent,
    PaperBoucWen,
    SpencerBoucWen,
)
from identification.params import BoundsError, ParameterSpace, check_bounds
from identification.protocol import RigProtocol, generate_rig_data, steady_cycle
from workbench.damper import TABLE1_CORRECTED, dissipation_check
from workbench.paper import BENCHMARK_PUBLISHED, TABLE2_MAPE
from workbench.validate import ParameterError

__all__ = [
    "BENCHMARK_PUBLISHED",
    "IDENTIFY_KINDS",
    "estimate_boucwen_benchmark",
    "evaluate_boucwen_benchmark",
    "run_boucwen_benchmark",
    "run_measured_damper",
    "run_rig_synthetic",
    "shared_data_root",
]


def _in_x64(runner):
    """Run ``runner`` with 64-bit JAX (errors of 1e-7 m on 1e-3 m signals need it),
    restoring the caller's precision setting afterwards."""

    @functools.wraps(runner)
    def wrapped(*args, **kwargs):
        with jax.enable_x64(True):
            return runner(*args, **kwargs)

    return wrapped


def shared_data_root(source: str) -> Path:
    """The third-party data folder: ``$WORKBENCH_SHARED_DATA`` or ``<repo>/../shared/data``."""
    env = os.environ.get("WORKBENCH_SHARED_DATA")
    if env:
        return Path(env)
    cfg = Path(source).resolve()
    candidates = [
        cfg.parent.parent.parent / "shared" / "data",
        Path.cwd().parent / "shared" / "data",
    ]
    for c in candidates:
        if c.is_dir():
            return c
    raise ConfigError(
        f"{source}: third-party data folder not found (tried {', '.join(map(str, candidates))}); "
        "set WORKBENCH_SHARED_DATA"
    )


def _data_path(source: str, rel: str) -> Path:
    p = Path(rel)
    return p if p.is_absolute() else shared_data_root(source) / p


def _fit_schema(free_default: list[str]) -> dict:
    return {
        "free": Field((list,), default=free_default, item_types=(str,), doc="parameters to fit"),
        "method": Field((str,), default="lm", choices=("lm", "adam", "adam+lm")),
        "n_starts": Field((int,), default=1, lo=1, hi=64),
        "start_spread": Field((float,), default=0.5, lo=0.0, hi=10.0),
        "seed": Field((int,), default=0, lo=0),
        "weighting": Field((str,), default="none", choices=("none", "peak", "rms")),
        "max_iter": Field((int,), default=100, lo=1, hi=10000),
        "adam_steps": Field((int,), default=300, lo=1, hi=100000),
        "learning_rate": Field((float,), default=0.02, lo=0.0, lo_open=True),
        "ftol": Field((float,), default=1e-12, lo=0.0, lo_open=True),
        "skip_s": Field((float,), default=0.0, lo=0.0),
        "bounds": Field((dict,), default={}, doc="name -> [lower, upper] (SI)"),
        "start": Field((dict,), default={}, doc="name -> start value (SI)"),
    }


def _bounds_from_cfg(bounds: dict, source: str) -> dict[str, tuple[float, float]]:
    out = {}
    for k, v in bounds.items():
        if not (isinstance(v, list) and len(v) == 2 and all(isinstance(x, int | float) for x in v)):
            raise ConfigError(f"{source}: key 'fit.bounds.{k}' = {v!r} must be [lower, upper]")
        out[k] = (float(v[0]), float(v[1]))
    return out


def _check_fit_cfg(model, fcfg: dict, source: str) -> None:
    """Reject unknown parameter names and inconsistent bounds before any computation."""
    unknown = [f for f in fcfg["free"] if f not in model.param_names]
    if unknown:
        raise ConfigError(
            f"{source}: key 'fit.free' names unknown parameter(s) {unknown}; model "
            f"{model.name!r} has: {', '.join(model.param_names)}"
        )
    if not fcfg["free"]:
        raise ConfigError(f"{source}: key 'fit.free' is empty; name at least one parameter")
    for k in fcfg["start"]:
        if k not in model.param_names:
            raise ConfigError(f"{source}: key 'fit.start.{k}' is not a parameter of {model.name!r}")
    try:
        check_bounds(_bounds_from_cfg(fcfg["bounds"], source), model.param_names)
    except BoundsError as exc:
        raise ConfigError(f"{source}: [fit.bounds]: {exc}") from exc


def _run_fit(
    model, datasets, fcfg: dict, source: str, init: dict[str, float]
) -> tuple[FitResult, FitProblem]:
    _check_fit_cfg(model, fcfg, source)
    bar = progress_bar(fcfg["n_starts"], desc=f"fit {model.name}", unit="start", leave=False)

    def tick(start: int, iteration: int, cost: float) -> None:
        if iteration < 0:
            bar.update(1)
        else:
            bar.set_postfix_str(f"start {start + 1}, iteration {iteration}, cost {cost:.4g}")

    try:
        return fit(
            model,
            datasets,
            init=init,
            free=fcfg["free"],
            bounds=_bounds_from_cfg(fcfg["bounds"], source),
            method=fcfg["method"],
            n_starts=fcfg["n_starts"],
            start_spread=fcfg["start_spread"],
            seed=fcfg["seed"],
            weighting=fcfg["weighting"],
            skip_s=fcfg["skip_s"],
            max_iter=fcfg["max_iter"],
            adam_steps=fcfg["adam_steps"],
            learning_rate=fcfg["learning_rate"],
            ftol=fcfg["ftol"],
            callback=tick,
        )
    except (BoundsError, ParameterError, DataError) as exc:
        raise ConfigError(f"{source}: [fit]: {exc}") from exc
    finally:
        bar.close()


def _start_values(model, truth: dict, fcfg: dict, offset_pct: float, source: str) -> dict:
    """Start ``offset_pct`` off the reference: +, -, +, ... over the free parameters."""
    init = dict(truth)
    for i, name in enumerate(fcfg["free"]):
        sign = 1.0 if i % 2 == 0 else -1.0
        init[name] = truth[name] * (1.0 + sign * offset_pct / 100.0)
    for k, v in fcfg["start"].items():
        init[k] = float(v)
    return init


def _identifiability(
    problem: FitProblem, theta: np.ndarray, subsets: dict[str, list[str]] | None = None
) -> dict[str, Any]:
    """Covariance diagnostics at ``theta``; with ``subsets``, one per named column subset
    of the same Jacobian (one simulation for all)."""
    if subsets is None:
        return _ident_entry(covariance(problem, theta), theta)
    r, J = problem.jacobian_theta(theta)
    free = list(problem.space.free)
    out = {}
    for label, names in subsets.items():
        idx = [free.index(n) for n in names]
        cov = covariance_from_jacobian(names, theta[idx], r, J[:, idx], problem.n_obs)
        out[label] = _ident_entry(cov, theta[idx])
    return out


def _ident_entry(cov, theta: np.ndarray) -> dict[str, Any]:
    sv = cov.singular_values / cov.singular_values[0]
    return {
        "free": list(cov.names),
        "singular_values_rel": sv.tolist(),
        "rank_deficient": cov.rank_deficient,
        "null_direction": cov.null_direction,
        "stderr_rel_pct": {
            n: (100.0 * float(s) / abs(float(t)) if t != 0 else math.inf)
            for n, s, t in zip(cov.names, cov.stderr, theta, strict=True)
        },
    }


def _null_text(ident: dict) -> str:
    comps = {k: v for k, v in ident["null_direction"].items() if abs(v) > 0.05}
    return ", ".join(f"{v:+.3f} d{k}/|{k}|" for k, v in comps.items())


# ============================================================== synthetic protocol

PAPER_FREE_DEFAULT = ["c0", "c1", "k0", "k1", "alpha", "gamma", "zeta"]
PAPER_PARAMS = PaperBoucWen.param_names

RIG_SCHEMA = {
    "seed": Field((int,), default=1, lo=0, doc="noise seed"),
    "truth": {
        k: Field((float,), default=float(getattr(TABLE1_CORRECTED, k))) for k in PAPER_PARAMS
    },
    "protocol": {
        "amplitude_mm": Field((float,), default=30.0, lo=0.0, lo_open=True),
        "frequencies_hz": Field((list,), default=[4.0, 5.5], item_types=(int, float)),
        "currents_a": Field((list,), default=[0.0, 1.0, 2.0, 3.0], item_types=(int, float)),
        "fs_hz": Field((float,), default=10000.0, lo=0.0, lo_open=True),
        "n_cycles": Field((int,), default=10, lo=1, hi=100),
        "force_noise_pct": Field((float,), default=1.0, lo=0.0),
        "displacement_noise_mm": Field((float,), default=0.0, lo=0.0),
        "oversample": Field((int,), default=8, lo=1, hi=64),
    },
    "substeps": Field((int,), default=2, lo=1, hi=64, doc="RK4 steps per sample in the fit"),
    "start_offset_pct": Field((float,), default=50.0, lo=0.0, hi=90.0),
    "tolerance_pct": Field((float,), default=2.0, lo=0.0, lo_open=True),
    "mape_threshold_pct": Field((float,), default=100.0 * MAPE_THRESHOLD, lo=0.0, hi=99.0),
    "fit": _fit_schema(PAPER_FREE_DEFAULT),
    "fit_n_free": Field((bool,), default=True, doc="also fit with n free"),
    "compare_tanh": Field((bool,), default=True, doc="also fit the hyperbolic tangent model"),
}


def _loop_metrics(ds: Dataset, yhat: np.ndarray, thr: float) -> dict[str, float]:
    sl = steady_cycle(ds)
    y, yc, yh = ds.force[sl], ds.meta["force_clean"][sl], yhat[sl]
    return {
        "current_a": float(ds.meta["current_a"]),
        "frequency_hz": float(ds.meta["frequency_hz"]),
        "mape": mape(y, yh, thr),
        "mape_clean": mape(yc, yh, thr),
        "nrmse": nrmse(y, yh),
        "nrmse_clean": nrmse(yc, yh),
        "rmse_n": rmse(y, yh),
        "fit_percent": fit_percent(y, yh),
    }


def _timing(t_start: float, res: FitResult, **others: float) -> dict[str, float]:
    """Wall-clock times [s] of the kind and its fits (``timing.json``, not the metrics)."""
    return {"identify_s": time.perf_counter() - t_start, "fit_s": res.time_s, **others}


@register_kind("identify_rig_synthetic", RIG_SCHEMA)
@_in_x64
def run_rig_synthetic(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Round trip on the section 2.2 protocol with a known dissipative parameter set."""
    t_start = time.perf_counter()
    model = PaperBoucWen(substeps=cfg["substeps"])
    _check_fit_cfg(model, cfg["fit"], source)
    truth = {k: float(cfg["truth"][k]) for k in PAPER_PARAMS}
    try:
        truth_obj = model.make_params(truth)
    except ParameterError as exc:
        raise ConfigError(f"{source}: [truth]: {exc}") from exc
    diss = dissipation_check(
        truth_obj, currents=tuple(float(c) for c in cfg["protocol"]["currents_a"])
    )
    if not diss.ok:
        raise ConfigError(
            f"{source}: [truth] is not dissipative (energy per cycle {diss.min_energy:.3g} J at "
            f"amplitude, frequency, current = {diss.worst_case}); a passive damper needs > 0"
        )
    pc = cfg["protocol"]
    try:
        protocol = RigProtocol(
            amplitude_m=pc["amplitude_mm"] * 1e-3,
            frequencies_hz=tuple(float(f) for f in pc["frequencies_hz"]),
            currents_a=tuple(float(c) for c in pc["currents_a"]),
            fs_hz=pc["fs_hz"],
            n_cycles=pc["n_cycles"],
            force_noise_rel=pc["force_noise_pct"] / 100.0,
            displacement_noise_m=pc["displacement_noise_mm"] * 1e-3,
            oversample=pc["oversample"],
        )
    except ParameterError as exc:
        raise ConfigError(f"{source}: [protocol]: {exc}") from exc
    data = generate_rig_data(model, truth, protocol, seed=cfg["seed"])
    thr = cfg["mape_threshold_pct"] / 100.0
    fcfg = cfg["fit"]
    units = model.units()

    # Identifiability at the truth: every eq. (1)-(3) parameter free (n fixed), then n too.
    eq13 = ["c0", "c1", "k0", "k1", "alpha", "gamma", "zeta", "A"]
    space = ParameterSpace.create(truth, [*eq13, "n"], {})
    ident = _identifiability(
        FitProblem(model, data, space, weighting=fcfg["weighting"]),
        space.vector(truth),
        {
            "all_eq1_3": eq13,
            "all_eq1_3_and_n": [*eq13, "n"],
            "A_fixed_n_free": [n for n in eq13 if n != "A"] + ["n"],
            "A_fixed_n_fixed": [n for n in eq13 if n != "A"],
        },
    )

    init = _start_values(model, truth, fcfg, cfg["start_offset_pct"], source)
    res, prob = _run_fit(model, data, fcfg, source, init)
    preds = prob.predictions(prob.space.vector(res.params))
    loops = [_loop_metrics(d, preds[d.name], thr) for d in data]
    tol = cfg["tolerance_pct"]
    rel_err = {k: 100.0 * (res.params[k] - truth[k]) / abs(truth[k]) for k in res.free}
    recovered = all(abs(e) <= tol for e in rel_err.values())

    fits: dict[str, Any] = {}
    fit_times: dict[str, float] = {}
    if cfg["fit_n_free"] and "n" not in fcfg["free"]:
        fcfg_n = dict(fcfg, free=[*fcfg["free"], "n"], start={})
        init_n = _start_values(model, truth, fcfg_n, cfg["start_offset_pct"], source)
        init_n["n"] = truth["n"] * (1.0 + cfg["start_offset_pct"] / 100.0)
        res_n, _ = _run_fit(model, data, fcfg_n, source, init_n)
        err_n = {k: 100.0 * (res_n.params[k] - truth[k]) / abs(truth[k]) for k in res_n.free}
        fit_times["fit_n_free_s"] = res_n.time_s
        fits["n_free"] = {
            "params": res_n.params,
            "stderr": res_n.stderr,
            "rel_error_pct": err_n,
            "recovered": all(abs(e) <= tol for e in err_n.values()),
            "start": {k: init_n[k] for k in res_n.free},
        }
    if cfg["compare_tanh"]:
        tanh = HyperbolicTangent()
        res_t, prob_t = fit(tanh, data, weighting=fcfg["weighting"], max_iter=200)
        fit_times["fit_hyperbolic_tangent_s"] = res_t.time_s
        preds_t = prob_t.predictions(prob_t.space.vector(res_t.params))
        loops_t = [_loop_metrics(d, preds_t[d.name], thr) for d in data]
        fits["hyperbolic_tangent"] = {
            "params": res_t.params,
            "stderr": res_t.stderr,
            "loops": loops_t,
        }

    # Table 2 has no unit; compare with both readings: fraction (x100 %) and percent.
    for lp in loops:
        t2 = TABLE2_MAPE.get((lp["current_a"], lp["frequency_hz"]))
        if t2 is not None:
            lp["table2_min"] = min(t2)
            lp["below_table2_as_fraction"] = lp["mape"] < 100.0 * min(t2)
            lp["below_table2_as_percent"] = lp["mape"] < min(t2)
            lp["clean_below_table2_as_percent"] = lp["mape_clean"] < min(t2)

    cycle = {d.name: steady_cycle(d) for d in data}
    plot_loops(
        data,
        preds,
        out_dir / "loops.png",
        cycle=cycle,
        title="Paper Bouc-Wen fitted to synthetic section 2.2 data (figure 6 layout)",
    )
    plot_residuals(
        data,
        preds,
        out_dir / "residuals.png",
        title="Force residual (data - model), paper Bouc-Wen",
    )
    if "hyperbolic_tangent" in fits:
        plot_loops(
            data,
            preds_t,
            out_dir / "loops_tanh.png",
            cycle=cycle,
            title="Hyperbolic tangent model fitted to the same data",
        )

    params_json = dict(res.params)
    write_json(out_dir / "params.json", params_json)
    metrics = {
        "truth": truth,
        "start": {k: init[k] for k in res.free},
        "fit": res.summary(),
        "rel_error_pct": rel_err,
        "tolerance_pct": tol,
        "recovered_within_tolerance": recovered,
        "loops": loops,
        "mape_definition": (
            f"eq. (2-1) over the last stroke cycle, samples with |F| >= {100 * thr:g} % of the "
            "loop's peak |F|"
        ),
        "nrmse_definition": "RMSE / (max F - min F) over the last stroke cycle, %",
        "identifiability": ident,
        "other_fits": fits,
        "dissipation_min_energy_j": diss.min_energy,
        "protocol": {
            "amplitude_m": protocol.amplitude_m,
            "frequencies_hz": list(protocol.frequencies_hz),
            "currents_a": list(protocol.currents_a),
            "fs_hz": protocol.fs_hz,
            "n_cycles": protocol.n_cycles,
            "force_noise_rel_peak": protocol.force_noise_rel,
            "n_samples": int(sum(d.n for d in data)),
        },
    }

    md = [f"## {cfg['title'] or cfg['name']}\n"]
    md.append(
        f"Section 2.2 protocol, synthetic: {protocol.amplitude_m * 1e3:g} mm at "
        f"{', '.join(f'{f:g}' for f in protocol.frequencies_hz)} Hz, "
        f"{', '.join(f'{c:g}' for c in protocol.currents_a)} A, {protocol.n_cycles} cycles from "
        f"rest at {protocol.fs_hz:g} Hz, force noise {100 * protocol.force_noise_rel:g} % of each "
        f"loop's peak force (seed {cfg['seed']}). Truth: TABLE1_CORRECTED-type set (A > 0, "
        f"dissipative: min energy per cycle {diss.min_energy:.3g} J). Start "
        f"{cfg['start_offset_pct']:g} % off (alternating sign); {res.method.upper()}, "
        f"{res.n_iter} iterations, {res.time_s:.1f} s.\n"
    )
    md.append("Identified parameters (Table 1 layout; A fixed as the scale of z):\n")
    md.append(
        param_table_md(
            PAPER_PARAMS,
            res.params,
            units,
            stderr=res.stderr,
            reference=truth,
            start=init,
            at_bound=res.at_bound,
        )
    )
    md.append(
        f"\nEvery free parameter within {tol:g} %: **{'yes' if recovered else 'NO'}** "
        f"(largest error {max(abs(e) for e in rel_err.values()):.3f} %).\n"
    )
    a = ident["all_eq1_3"]
    md.append(
        "\nIdentifiability (Gauss-Newton covariance at the truth, Jacobian scaled by |theta|): "
        f"with all eight eq. (1)-(3) parameters free the smallest relative singular value is "
        f"{a['singular_values_rel'][-1]:.2e} (rank deficient: {a['rank_deficient']}), null "
        f"direction {_null_text(a)}: alpha and A enter only as the product alpha*A (z scales "
        "as 1/A, for n = 1), so one of them must be fixed. With n free as well: smallest "
        f"{ident['all_eq1_3_and_n']['singular_values_rel'][-1]:.2e}, null direction "
        f"{_null_text(ident['all_eq1_3_and_n'])} (z -> s z maps (alpha, A, gamma, zeta) to "
        "(alpha/s, A s, gamma/s^(n-1), zeta/s^(n-1))). With A fixed and n free the smallest is "
        f"{ident['A_fixed_n_free']['singular_values_rel'][-1]:.2e}: the rest is identifiable.\n"
    )
    if "n_free" in fits:
        nf = fits["n_free"]
        md.append(
            f"\nWith n free too (start n = {nf['start']['n']:g}): n = {nf['params']['n']:.5f} "
            f"(+/- {nf['stderr']['n']:.2g}), largest parameter error "
            f"{max(abs(e) for e in nf['rel_error_pct'].values()):.3f} %, within {tol:g} %: "
            f"{'yes' if nf['recovered'] else 'NO'}.\n"
        )
    md.append(
        f"\nMAPE, eq. (2-1), over the last cycle of each loop, counting only samples with "
        f"|F| >= {100 * thr:g} % of the loop's peak force (eq. 2-1 is undefined at the force "
        "zero crossings); NRMSE = RMSE / peak-to-peak force. Table 2 prints no unit: read as a "
        "fraction (0.1376 = 13.76 %) every loop's MAPE against the noisy data is below it; read "
        "as percent only the MAPE against the noise-free force is (1 % force noise alone gives "
        "about 1 % MAPE).\n"
    )
    md.append(mape_table_md(loops))
    if "hyperbolic_tangent" in fits:
        lt = fits["hyperbolic_tangent"]["loops"]
        md.append(
            "\nHyperbolic tangent model (c, k, alpha linear in current) fitted to the same "
            f"loops: MAPE vs data {min(r['mape'] for r in lt):.2f}-"
            f"{max(r['mape'] for r in lt):.2f} %, "
            f"NRMSE {min(r['nrmse'] for r in lt):.2f}-{max(r['nrmse'] for r in lt):.2f} % "
            "(it has no hysteretic state, so it cannot follow the Bouc-Wen loops as closely).\n"
        )
    md.append("\n![loops](loops.png)\n\n![residuals](residuals.png)\n")
    return ExperimentResult(cfg["name"], "\n".join(md), metrics, _timing(t_start, res, **fit_times))


# ============================================================== Bouc-Wen benchmark

BENCH_FREE_DEFAULT = ["m", "c", "k", "alpha", "gamma", "delta", "nu"]

BENCH_SCHEMA = {
    "data_dir": Field((str,), default="boucwen_benchmark", doc="folder, relative to shared data"),
    "upsample": Field((int,), default=20, lo=1, hi=100),
    "interpolation": Field((str,), default="fft", choices=("fft", "linear", "zoh")),
    "start_offset_pct": Field((float,), default=30.0, lo=0.0, hi=90.0),
    "warmup_periods": Field((int,), default=3, lo=1, hi=20, doc="multisine test periods run first"),
    "max_samples": Field((int,), default=0, lo=0, doc="use only the first N estimation samples"),
    "target_multisine_m": Field((float,), default=3e-6, lo=0.0, lo_open=True),
    "target_sinesweep_m": Field((float,), default=1e-5, lo=0.0, lo_open=True),
    "fit": _fit_schema(BENCH_FREE_DEFAULT),
}


@_in_x64
def estimate_boucwen_benchmark(
    folder: Path, cfg: dict, source: str = "config"
) -> tuple[FitResult, FitProblem, BoucWenOscillator, dict]:
    """Fit the oscillator on the benchmark's estimation record only (no test file is read)."""
    model = BoucWenOscillator(upsample=cfg["upsample"], interpolation=cfg["interpolation"])
    _check_fit_cfg(model, cfg["fit"], source)
    est = load_boucwen_estimation(folder)
    if cfg["max_samples"]:
        est = est.slice(0, cfg["max_samples"])
    truth = model.defaults()
    init = _start_values(model, truth, cfg["fit"], cfg["start_offset_pct"], source)
    res, prob = _run_fit(model, [est], cfg["fit"], source, init)
    return res, prob, model, init


def _multisine_steady(
    model: BoucWenOscillator, values: dict, test: Dataset, warmup: int
) -> np.ndarray:
    n = test.n
    u = np.tile(test.force, warmup + 1)
    long = Dataset(t=np.arange(u.size) / test.fs, force=u, fs=test.fs, name="multisine_tiled")
    return model.predict(values, long)[-n:]


@_in_x64
def evaluate_boucwen_benchmark(
    folder: Path,
    model: BoucWenOscillator,
    values: dict,
    warmup: int,
    tests: dict[str, Dataset] | None = None,
) -> dict[str, Any]:
    """Free-run e_RMS on the two test records (benchmark spec, section 5); ``tests`` are
    the records already loaded (``{"multisine": ..., "sinesweep": ...}``), else they are
    read from ``folder``."""
    if tests is None:
        tests = {w: load_boucwen_test(folder, w) for w in ("multisine", "sinesweep")}
    ms, sw = tests["multisine"], tests["sinesweep"]
    y_ms = _multisine_steady(model, values, ms, warmup)
    y_sw = model.predict(values, sw)
    return {
        "multisine": {"e_rms_m": rmse(ms.x, y_ms), "t": ms.t, "y": ms.x, "yhat": y_ms},
        "sinesweep": {"e_rms_m": rmse(sw.x, y_sw), "t": sw.t, "y": sw.x, "yhat": y_sw},
    }


@register_kind("identify_boucwen_benchmark", BENCH_SCHEMA)
@_in_x64
def run_boucwen_benchmark(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Grey-box Bouc-Wen fit on the benchmark's estimation data, free-run test errors."""
    t_start = time.perf_counter()
    folder = _data_path(source, cfg["data_dir"])
    if not (folder / "dynonet_train_multisine.npz").is_file():
        raise ConfigError(f"{source}: key 'data_dir': {folder} has no dynonet_train_multisine.npz")
    # The test records are read and checked before the fit and used only after it.
    try:
        tests = {w: load_boucwen_test(folder, w) for w in ("multisine", "sinesweep")}
    except DataError as exc:
        raise ConfigError(f"{source}: key 'data_dir': {exc}") from exc
    res, prob, model, init = estimate_boucwen_benchmark(folder, cfg, source)
    truth = model.defaults()
    # beta scales gamma and delta: only beta*gamma and beta*delta are identifiable.
    space = ParameterSpace.create(
        res.params, [*res.free, "beta"] if "beta" not in res.free else res.free, {}
    )
    ident = (
        _identifiability(FitProblem(model, prob.datasets, space), space.vector(res.params))
        if "beta" not in res.free
        else None
    )
    # Only now, with the estimate fixed, are the test records used.
    warmup = cfg["warmup_periods"]
    ev = evaluate_boucwen_benchmark(folder, model, res.params, warmup, tests=tests)
    ev_true = evaluate_boucwen_benchmark(folder, model, truth, warmup, tests=tests)
    est = prob.datasets[0]
    y_est = prob.predictions(prob.space.vector(res.params))[est.name]
    e_ms, e_sw = ev["multisine"]["e_rms_m"], ev["sinesweep"]["e_rms_m"]
    best_pub = min(BENCHMARK_PUBLISHED.values())
    ok_ms, ok_sw = e_ms <= cfg["target_multisine_m"], e_sw <= cfg["target_sinesweep_m"]

    plot_timeseries(
        ev["multisine"]["t"],
        {
            "test y": ev["multisine"]["y"],
            "model (free run)": ev["multisine"]["yhat"],
            "error x 10": 10 * (ev["multisine"]["yhat"] - ev["multisine"]["y"]),
        },
        out_dir / "test_multisine.png",
        ylabel="y (m)",
        window=(0.0, 2.0),
        title=f"Multisine test, e_RMS = {e_ms:.3g} m",
    )
    plot_timeseries(
        ev["sinesweep"]["t"],
        {
            "test y": ev["sinesweep"]["y"],
            "model (free run)": ev["sinesweep"]["yhat"],
            "error x 10": 10 * (ev["sinesweep"]["yhat"] - ev["sinesweep"]["y"]),
        },
        out_dir / "test_sinesweep.png",
        ylabel="y (m)",
        title=f"Sine-sweep test, e_RMS = {e_sw:.3g} m",
    )
    plot_residuals(
        [est],
        {est.name: y_est},
        out_dir / "residuals_estimation.png",
        column="x",
        unit="m",
        title="Estimation residual (data - model)",
    )

    write_json(out_dir / "params.json", res.params)
    metrics = {
        "e_rms_multisine_m": e_ms,
        "e_rms_sinesweep_m": e_sw,
        "e_rms_estimation_m": rmse(est.x, y_est),
        "true_params_e_rms_multisine_m": ev_true["multisine"]["e_rms_m"],
        "true_params_e_rms_sinesweep_m": ev_true["sinesweep"]["e_rms_m"],
        "published_multisine_m": BENCHMARK_PUBLISHED,
        "target_multisine_m": cfg["target_multisine_m"],
        "target_sinesweep_m": cfg["target_sinesweep_m"],
        "meets_multisine_target": ok_ms,
        "meets_sinesweep_target": ok_sw,
        "true_params": truth,
        "start": {k: init[k] for k in res.free},
        "rel_error_pct": {k: 100.0 * (res.params[k] - truth[k]) / abs(truth[k]) for k in res.free},
        "fit": res.summary(),
        "identifiability_beta_free": ident,
        "n_estimation_samples": est.n,
    }
    md = [f"## {cfg['title'] or cfg['name']}\n"]
    md.append(
        f"Estimated on `dynonet_train_multisine.npz` only ({est.n} samples at 750 Hz), free-run "
        f"simulation error, RK4 at {750 * cfg['upsample']:g} Hz with the input upsampled "
        f"x{cfg['upsample']} ({cfg['interpolation']}); start {cfg['start_offset_pct']:g} % off "
        f"the true values; {res.method.upper()} {res.n_iter} iterations in {res.time_s:.1f} s. The "
        "test records were read only after the estimate was fixed.\n"
    )
    md.append(
        "| test (free run) | e_RMS ours (m) | true parameters, our integrator (m) | best "
        "published (m) | target (m) | met |\n|---|---|---|---|---|---|"
    )
    md.append(
        f"| multisine | {e_ms:.3e} | {ev_true['multisine']['e_rms_m']:.3e} | {best_pub:.3e} "
        f"(state-space ANN) | {cfg['target_multisine_m']:.1e} | {'yes' if ok_ms else 'NO'} |"
    )
    md.append(
        f"| sine sweep | {e_sw:.3e} | {ev_true['sinesweep']['e_rms_m']:.3e} | - | "
        f"{cfg['target_sinesweep_m']:.1e} | {'yes' if ok_sw else 'NO'} |\n"
    )
    md.append(
        "Identified parameters beside the true ones (beta fixed: only beta*gamma and "
        "beta*delta are identifiable):\n"
    )
    md.append(
        param_table_md(
            model.param_names,
            res.params,
            model.units(),
            stderr=res.stderr,
            reference=truth,
            start=init,
            at_bound=res.at_bound,
        )
    )
    if ident is not None:
        md.append(
            f"\nWith beta free as well the Jacobian's smallest relative singular value is "
            f"{ident['singular_values_rel'][-1]:.2e}, null direction {_null_text(ident)}.\n"
        )
    md.append("\n![multisine](test_multisine.png)\n\n![sweep](test_sinesweep.png)\n")
    return ExperimentResult(cfg["name"], "\n".join(md), metrics, _timing(t_start, res))


# ============================================================== measured damper

SPENCER_FREE_DEFAULT = [k for k in SpencerBoucWen.param_names if k not in ("A", "n")]

MEASURED_SCHEMA = {
    "estimation": Field((str,), required=True, doc="estimation file (relative to shared data)"),
    "validation": Field((str,), required=True, doc="validation file, never fitted"),
    "format": Field((str,), default="dyke", choices=("dyke", "si")),
    "command": Field((str,), default="voltage", choices=("voltage", "current")),
    "substeps": Field((int,), default=8, lo=1, hi=64),
    "validation_clean_until_s": Field(
        (float,), default=0.0, lo=0.0, doc="also report validation fit % before this time"
    ),
    "target_margin_points": Field((float,), default=15.0),
    "fit": _fit_schema(SPENCER_FREE_DEFAULT),
}


def _load_measured(path: Path, fmt_name: str) -> Dataset:
    return load_dyke(path) if fmt_name == "dyke" else load_dataset(path)


@register_kind("identify_damper_measured", MEASURED_SCHEMA)
@_in_x64
def run_measured_damper(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Spencer model on a measured damper record, validated on a second record."""
    t_start = time.perf_counter()
    p_est = _data_path(source, cfg["estimation"])
    p_val = _data_path(source, cfg["validation"])
    for key, p in (("estimation", p_est), ("validation", p_val)):
        if not p.is_file():
            raise ConfigError(f"{source}: key '{key}': file {p} not found")
    model = SpencerBoucWen(substeps=cfg["substeps"], command=cfg["command"])
    _check_fit_cfg(model, cfg["fit"], source)
    # Both records are read and checked before the fit; the validation one is used only
    # after it.
    loaded = {}
    for key, p in (("estimation", p_est), ("validation", p_val)):
        try:
            loaded[key] = _load_measured(p, cfg["format"])
            loaded[key].require((*model.inputs(), model.output), f"{p}: {type(model).__name__}")
        except DataError as exc:
            raise ConfigError(f"{source}: key '{key}': {exc}") from exc
    est, val = loaded["estimation"], loaded["validation"]
    published = model.defaults()
    init = dict(published)
    init.update({k: float(v) for k, v in cfg["fit"]["start"].items()})
    res, _ = _run_fit(model, [est], dict(cfg["fit"], start={}), source, init)
    rows = {}
    preds = {}
    for label, values in (("identified", res.params), ("published", published)):
        for ds_label, ds in (("estimation", est), ("validation", val)):
            yh = model.predict(values, ds)
            preds[(label, ds_label)] = yh
            rows.setdefault(label, {})[ds_label] = fit_percent(ds.force, yh)
            rows[label][f"{ds_label}_nrmse_pct"] = nrmse(ds.force, yh)
        if cfg["validation_clean_until_s"] > 0:
            m = val.t < cfg["validation_clean_until_s"]
            rows[label]["validation_clean"] = fit_percent(
                val.force[m], preds[(label, "validation")][m]
            )
    margin = rows["identified"]["validation"] - rows["published"]["validation"]
    ok = margin >= cfg["target_margin_points"]
    # Share of the published model's validation error energy after the clean window.
    tail_share = ceiling = None
    if cfg["validation_clean_until_s"] > 0:
        e = val.force - preds[("published", "validation")]
        m = val.t >= cfg["validation_clean_until_s"]
        tail_share = float(np.sum(e[m] ** 2) / np.sum(e**2))
        exact_before = np.where(m, preds[("identified", "validation")], val.force)
        ceiling = fit_percent(val.force, exact_before)
        t_end = cfg["validation_clean_until_s"]
        plot_timeseries(
            val.t,
            {
                "measured": val.force,
                "identified": preds[("identified", "validation")],
                "published (Spencer 1997)": preds[("published", "validation")],
                "displacement x 2e5 (m)": 2e5 * val.x,
            },
            out_dir / "force_validation_end.png",
            ylabel="force (N)",
            window=(t_end - 0.3, float(val.t[-1])),
            title=f"{val.name}: end of the record (t > {t_end:g} s excluded from the clean fit %)",
        )

    for ds_label, ds in (("estimation", est), ("validation", val)):
        t0 = 2.0
        plot_timeseries(
            ds.t,
            {
                "measured": ds.force,
                "identified": preds[("identified", ds_label)],
                "published (Spencer 1997)": preds[("published", ds_label)],
            },
            out_dir / f"force_{ds_label}.png",
            ylabel="force (N)",
            window=(t0, t0 + 1.0),
            title=f"{ds.name}: fit % identified {rows['identified'][ds_label]:.1f}, "
            f"published {rows['published'][ds_label]:.1f}",
        )
    plot_residuals(
        [val],
        {val.name: preds[("identified", "validation")]},
        out_dir / "residuals_validation.png",
        title="Validation residual (data - identified model)",
    )

    write_json(out_dir / "params.json", res.params)
    metrics = {
        "fit_percent": rows,
        "margin_validation_points": margin,
        "target_margin_points": cfg["target_margin_points"],
        "meets_target": ok,
        "published_error_share_after_clean_window": tail_share,
        "validation_fit_ceiling_exact_before_clean_window": ceiling,
        "published_params": published,
        "fit": res.summary(),
    }
    md = [f"## {cfg['title'] or cfg['name']}\n"]
    md.append(
        f"Spencer et al. (1997) modified Bouc-Wen model fitted by free-run simulation error to "
        f"`{p_est.name}` ({est.n} samples, {est.fs:g} Hz; RK4, {cfg['substeps']} steps per "
        f"sample); `{p_val.name}` is used only for validation. {res.method.upper()} "
        f"{res.n_iter} iterations, {res.time_s:.0f} s.\n"
    )
    head = "| parameters | fit % estimation | fit % validation |"
    sep = "|---|---|---|"
    if cfg["validation_clean_until_s"] > 0:
        head += f" fit % validation, t < {cfg['validation_clean_until_s']:g} s |"
        sep += "---|"
    md.append(head + "\n" + sep)
    for label in ("identified", "published"):
        r = rows[label]
        line = f"| {label} | {r['estimation']:.2f} | {r['validation']:.2f} |"
        if "validation_clean" in r:
            line += f" {r['validation_clean']:.2f} |"
        md.append(line)
    md.append(
        f"\nMargin on the validation file: {margin:+.2f} points (target "
        f"{cfg['target_margin_points']:+g}): **{'met' if ok else 'NOT met'}**.\n"
    )
    if tail_share is not None:
        md.append(
            f"{100 * tail_share:.0f} % of the published model's squared validation error lies "
            f"after t = {cfg['validation_clean_until_s']:g} s, where the displacement runs to a "
            "+11 mm plateau with near-zero measured velocity while the measured force swings "
            "between -2.7 kN and the load cell's 4545 N limit; both parameter sets predict "
            "little force there. Even an exact prediction before that time, with the identified "
            f"model after it, gives only {ceiling:.1f} % on the whole file "
            "(docs/seed-notes.md).\n"
        )
    md.append(
        param_table_md(
            model.param_names,
            res.params,
            model.units(),
            stderr=res.stderr,
            reference=published,
            reference_label="published",
            at_bound=res.at_bound,
        )
    )
    md.append("\n![estimation](force_estimation.png)\n\n![validation](force_validation.png)\n")
    if tail_share is not None:
        md.append("\n![validation end](force_validation_end.png)\n")
    return ExperimentResult(cfg["name"], "\n".join(md), metrics, _timing(t_start, res))


IDENTIFY_KINDS = (
    "identify_rig_synthetic",
    "identify_boucwen_benchmark",
    "identify_damper_measured",
)
