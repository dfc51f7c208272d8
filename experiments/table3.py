"""Calibration of the quarter-car study to Table 3 (kind ``quarter_car_table3``).

The paper leaves the road roughness undetermined (eq. 12 mixes n0 = 0.01 and
an undefined n1), prints a non-dissipative Bouc-Wen set (Table 1) and names
ks/kt in an order that gives a 2.8 Hz body mode. This module fits

* ``gd``: G_d(n0 = 0.1) of the road [m^3],
* ``alpha``: magnitude of the hysteretic force with A's sign corrected [N],
* ``tau_coil``: coil lag [s],

for each ks/kt assignment, by Levenberg-Marquardt on forward-mode JAX
Jacobians through the jitted closed loop (common random numbers over a fixed
set of road seeds). The switching of eq. (4) is replaced by a sigmoid during
the fit and every reported number comes from the exact law.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from experiments.config import ConfigError, Field
from experiments.plants import SIMULATION_SCHEMA, check_step, integration_substeps, run_labels
from experiments.quarter_car import (
    METRIC_NAMES,
    ROAD_SCHEMA,
    batch_metrics,
    comparison_table,
    make_roads,
    plot_quarter_car,
    run_quarter_car_batch,
)
from experiments.registry import register_kind
from experiments.results import ExperimentResult, write_json
from workbench.batch import Batched, run_batch
from workbench.controllers import Passive, SkyHook, SmoothSkyHook
from workbench.damper import TABLE1_CORRECTED, dissipation_check
from workbench.metrics import reduction_ratio
from workbench.paper import TABLE3, TABLE3_REDUCTION
from workbench.quarter_car import (
    CALIBRATED,
    CALIBRATED_GD,
    SECTION41_PRINTED,
    SECTION41_SWAPPED,
    QuarterCar,
    QuarterCarParams,
)
from workbench.roads import SampledRoad, iso8608_gd

__all__ = ["TABLE3_SCHEMA", "Table3Fit", "calibrate_table3", "table3_residuals"]

# The calibration starts from Table 1 with the sign of A corrected (dissipative).
ASSIGNMENTS = {
    "printed": SECTION41_PRINTED.replace(damper=TABLE1_CORRECTED),
    "swapped": SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED),
}
TARGET_KEYS = ("rms_body_acc", "rms_suspension_travel", "rms_tyre_load")

TABLE3_SCHEMA = {
    "road": ROAD_SCHEMA,
    "simulation": SIMULATION_SCHEMA,
    "calibration": {
        "assignments": Field((list,), default=["printed", "swapped"], item_types=(str,)),
        "gd_bounds_m3": Field((list,), default=[4e-6, 256e-6], item_types=(float,)),
        "alpha_bounds_n": Field((list,), default=[0.0, 1327.9], item_types=(float, int)),
        "tau_bounds_s": Field((list,), default=[0.002, 0.05], item_types=(float,)),
        "gd_start_m3": Field((float,), default=64e-6, lo=0.0, lo_open=True),
        "alpha_start_n": Field((float,), default=100.0, lo=0.0),
        "tau_start_s": Field((float,), default=0.01, lo=0.0, lo_open=True),
        "smooth_width_m2_per_s2": Field((float,), default=1e-4, lo=0.0, lo_open=True),
        "max_iter": Field((int,), default=12, lo=1),
        "weight_passive": Field((float,), default=1.0, lo=0.0),
        "weight_skyhook_acc": Field((float,), default=1.0, lo=0.0),
        "weight_skyhook_other": Field((float,), default=0.25, lo=0.0),
        "validation_seeds": Field((list,), default=[100, 101, 102, 103], item_types=(int,)),
    },
}


class Bounds(eqx.Module):
    """Box bounds; ``gd`` and ``tau`` are mapped in log space, ``alpha`` linearly."""

    lo: jax.Array
    hi: jax.Array

    def to_params(self, theta):
        s = jax.nn.sigmoid(theta)
        log_lo, log_hi = jnp.log(self.lo), jnp.log(self.hi)
        gd = jnp.exp(log_lo[0] + (log_hi[0] - log_lo[0]) * s[0])
        alpha = self.lo[1] + (self.hi[1] - self.lo[1]) * s[1]
        tau = jnp.exp(log_lo[2] + (log_hi[2] - log_lo[2]) * s[2])
        return gd, alpha, tau

    def to_theta(self, gd, alpha, tau):
        def logit(u):
            u = min(max(u, 1e-6), 1 - 1e-6)
            return math.log(u / (1 - u))

        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        u0 = (math.log(gd) - math.log(lo[0])) / (math.log(hi[0]) - math.log(lo[0]))
        u1 = (alpha - lo[1]) / (hi[1] - lo[1]) if hi[1] > lo[1] else 0.5
        u2 = (math.log(tau) - math.log(lo[2])) / (math.log(hi[2]) - math.log(lo[2]))
        return jnp.array([logit(u0), logit(u1), logit(u2)])


def _params(base: QuarterCarParams, alpha, tau) -> QuarterCarParams:
    damper = eqx.tree_at(lambda d: (d.alpha, d.tau_coil), base.damper, (alpha, tau))
    return eqx.tree_at(lambda p: p.damper, base, damper)


def _rms_batch(params, controller, unit_roads, gd, duration, control_rate_hz, substeps):
    """Mean RMS (acc, travel, tyre) over the roads; roads scale with sqrt(gd)."""
    roads = SampledRoad(unit_roads.values * jnp.sqrt(gd), unit_roads.dt)
    tr = run_batch(
        QuarterCar(),
        params,
        controller,
        Batched(roads, jax.tree_util.tree_map(lambda _: 0, roads)),
        duration_s=duration,
        control_rate_hz=control_rate_hz,
        integration_rate_hz=control_rate_hz * substeps,
        check=False,  # traced by jacfwd; the calibration checks its runs itself
    )
    s = tr.signals
    r = lambda a: jnp.sqrt(jnp.mean(a**2, axis=-1))  # noqa: E731
    rms = jnp.stack([r(s["body_acc"]), r(s["suspension_travel"]), r(s["tyre_load"])], axis=-1)
    return jnp.mean(rms, axis=0)


def table3_residuals(
    theta, base, bounds, unit_roads, duration, control_rate_hz, substeps, width, weights
):
    """Weighted residuals against Table 3: log-ratios of the passive RMS values and
    the differences of the sky-hook reduction ratios (as fractions)."""
    gd, alpha, tau = bounds.to_params(theta)
    p = _params(base, alpha, tau)
    sim = (duration, control_rate_hz, substeps)
    passive = _rms_batch(p, Passive(0.0), unit_roads, gd, *sim)
    sky = _rms_batch(p, SmoothSkyHook(width, 0.0, 3.0), unit_roads, gd, *sim)
    paper_p = jnp.array([TABLE3["passive"][k] for k in TARGET_KEYS])
    paper_rr = jnp.array([TABLE3_REDUCTION[k] for k in TARGET_KEYS]) / 100.0
    rr = (passive - sky) / passive
    w_p, w_a, w_o = weights
    return jnp.concatenate(
        [
            w_p * jnp.log(passive / paper_p),
            jnp.array([w_a, w_o, w_o]) * (rr - paper_rr),
        ]
    )


class Table3Fit(eqx.Module):
    """Result of one calibration: bounded parameters, cost and iteration history."""

    assignment: str = eqx.field(static=True)
    gd: float
    alpha: float
    tau_coil: float
    cost: float
    history: list
    seconds: float


def calibrate_table3(
    assignment: str,
    unit_roads: SampledRoad,
    duration: float,
    *,
    bounds: Bounds,
    start: tuple[float, float, float],
    control_rate_hz: float = 400.0,
    substeps: int = 5,
    width: float = 1e-4,
    weights: tuple[float, float, float] = (1.0, 1.0, 0.25),
    max_iter: int = 12,
) -> Table3Fit:
    """Levenberg-Marquardt on :func:`table3_residuals` with ``jax.jacfwd`` Jacobians."""
    base = jax.tree_util.tree_map(jnp.asarray, ASSIGNMENTS[assignment])
    sim = (float(duration), float(control_rate_hz), substeps)

    @jax.jit
    def res_and_jac(theta):
        f = lambda th: table3_residuals(  # noqa: E731
            th, base, bounds, unit_roads, *sim, width, weights
        )
        return f(theta), jax.jacfwd(f)(theta)

    t0 = time.perf_counter()
    theta = bounds.to_theta(*start)
    r, j = res_and_jac(theta)
    cost = float(0.5 * r @ r)
    lam = 1e-2
    history = [cost]
    for _ in range(max_iter):
        jtj, g = j.T @ j, j.T @ r
        improved = False
        for _ in range(8):
            step = -jnp.linalg.solve(jtj + lam * jnp.diag(jnp.diag(jtj) + 1e-9), g)
            r_new, j_new = res_and_jac(theta + step)
            c_new = float(0.5 * r_new @ r_new)
            if np.isfinite(c_new) and c_new < cost:
                theta, r, j, lam = theta + step, r_new, j_new, max(lam / 3.0, 1e-7)
                improved = True
                break
            lam *= 4.0
        if not improved:
            break
        rel = (history[-1] - c_new) / max(history[-1], 1e-300)
        cost = c_new
        history.append(cost)
        if rel < 1e-6:
            break
    gd, alpha, tau = (float(v) for v in bounds.to_params(theta))
    return Table3Fit(assignment, gd, alpha, tau, cost, history, time.perf_counter() - t0)


def _unit_roads(road_cfg: dict, seeds) -> SampledRoad:
    """Road realisations for G_d = 1 m^3 (the road scales with sqrt(G_d))."""
    cfg = dict(road_cfg, gd_m3=1.0)
    return make_roads(cfg, seeds)


def _evaluate(params, gd, road_cfg, seeds, sim) -> tuple[dict, dict]:
    """Exact-law metrics (passive 0 A and sky-hook) over the given seeds."""
    roads = make_roads(dict(road_cfg, gd_m3=gd), seeds)
    out, trajs = {}, {}
    for name, ctrl in (("passive", Passive(0.0)), ("sky-hook", SkyHook())):
        tr = run_quarter_car_batch(
            params,
            ctrl,
            roads,
            road_cfg["duration_s"],
            control_rate_hz=sim["control_rate_hz"],
            substeps=sim["substeps"],
            labels=run_labels(name, seeds, "road seed"),
        )
        out[name] = batch_metrics(tr, sim["control_rate_hz"])
        trajs[name] = tr
    return out, trajs


def _row(m: dict) -> list[float]:
    p, s = m["passive"], m["sky-hook"]
    return [p[k] for k in TARGET_KEYS] + [reduction_ratio(p[k], s[k]) for k in TARGET_KEYS]


@register_kind("quarter_car_table3", TABLE3_SCHEMA)
def table3_experiment(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Calibrate to Table 3 and report the residuals (the ablations of the calibrated set
    are sweep configs: experiments/ablation_table3*.toml, docs/sweeps.md)."""
    cal, road = cfg["calibration"], cfg["road"]
    # integration steps per control period, from the two rates
    sim = {**cfg["simulation"], "substeps": integration_substeps(cfg["simulation"], source)}
    for key, b in (
        ("gd_bounds_m3", cal["gd_bounds_m3"]),
        ("alpha_bounds_n", cal["alpha_bounds_n"]),
        ("tau_bounds_s", cal["tau_bounds_s"]),
    ):
        if len(b) != 2 or not b[0] < b[1]:
            raise ConfigError(
                f"{source}: key 'calibration.{key}' = {b!r} must be [lower, upper] "
                "with lower < upper"
            )
    for i, a in enumerate(cal["assignments"]):
        if a not in ASSIGNMENTS:
            raise ConfigError(
                f"{source}: key 'calibration.assignments[{i}]' = {a!r}; allowed: "
                f"{', '.join(ASSIGNMENTS)}"
            )
    bounds = Bounds(
        jnp.array([cal["gd_bounds_m3"][0], cal["alpha_bounds_n"][0], cal["tau_bounds_s"][0]]),
        jnp.array([cal["gd_bounds_m3"][1], cal["alpha_bounds_n"][1], cal["tau_bounds_s"][1]]),
    )
    # the fastest coil lag the calibration may reach
    for a in cal["assignments"]:
        fastest = _params(ASSIGNMENTS[a], cal["alpha_bounds_n"][1], cal["tau_bounds_s"][0])
        check_step(QuarterCar(), fastest, cfg["simulation"], source)
    unit = _unit_roads(road, road["seeds"])
    fits = {}
    for a in cal["assignments"]:
        fits[a] = calibrate_table3(
            a,
            unit,
            road["duration_s"],
            bounds=bounds,
            start=(cal["gd_start_m3"], cal["alpha_start_n"], cal["tau_start_s"]),
            control_rate_hz=sim["control_rate_hz"],
            substeps=sim["substeps"],
            width=cal["smooth_width_m2_per_s2"],
            weights=(cal["weight_passive"], cal["weight_skyhook_acc"], cal["weight_skyhook_other"]),
            max_iter=cal["max_iter"],
        )
    best = min(fits.values(), key=lambda f: f.cost)
    best_params = _params(ASSIGNMENTS[best.assignment], best.alpha, best.tau_coil)
    diss = dissipation_check(best_params.damper)

    # exact-law evaluation on the calibration seeds and on unseen seeds
    results, trajs = _evaluate(best_params, best.gd, road, road["seeds"], sim)
    val, _ = _evaluate(best_params, best.gd, road, cal["validation_seeds"], sim)
    contract = {n: {k: m[k] for k in METRIC_NAMES} for n, m in results.items()}
    write_json(
        out_dir / "params.json",
        {
            "assignment": best.assignment,
            "k_s": float(best_params.k_s),
            "k_t": float(best_params.k_t),
            "gd_m3": best.gd,
            "alpha": best.alpha,
            "A": float(best_params.damper.A),
            "tau_coil": best.tau_coil,
            "fits": {
                a: {
                    "gd_m3": f.gd,
                    "alpha": f.alpha,
                    "tau_coil": f.tau_coil,
                    "cost": f.cost,
                    "iterations": len(f.history) - 1,
                    "seconds": f.seconds,
                }
                for a, f in fits.items()
            },
            "dissipation_min_energy_j": diss.min_energy,
            "dissipative": diss.ok,
        },
    )
    plots = plot_quarter_car(trajs, sim["control_rate_hz"], out_dir, "table3")

    labels = [
        "passive acc [m/s²]",
        "passive travel [m]",
        "passive tyre [N]",
        "Γ acc [%]",
        "Γ travel [%]",
        "Γ tyre [%]",
    ]
    paper_row = [TABLE3["passive"][k] for k in TARGET_KEYS] + [
        TABLE3_REDUCTION[k] for k in TARGET_KEYS
    ]
    ours, ours_val = _row(results), _row(val)
    md = [f"## {cfg['title'] or 'Table 3: quarter car, B-level road, 20 km/h'}", ""]
    md.append(
        "Calibrated by Levenberg-Marquardt through the jitted closed loop (smooth sky-hook "
        f"surrogate, width {cal['smooth_width_m2_per_s2']:g} m²/s²; reported numbers use the "
        f"exact eq. 4). Road seeds {road['seeds']} ({road['duration_s']} s each); unseen "
        f"validation seeds {cal['validation_seeds']}."
    )
    md += [
        "",
        "| ks/kt assignment | k_s [N/m] | k_t [N/m] | G_d(0.1) [m³] | α [N] | τ_coil [s] "
        "| cost | iterations | time [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for a, f in fits.items():
        p = ASSIGNMENTS[a]
        md.append(
            f"| {a}{' (chosen)' if f is best else ''} | {float(p.k_s):.0f} | "
            f"{float(p.k_t):.0f} | {f.gd:.4g} | {f.alpha:.4g} | {f.tau_coil:.4g} | "
            f"{f.cost:.3g} | {len(f.history) - 1} | {f.seconds:.1f} |"
        )
    md += [
        "",
        f"Chosen set: G_d(0.1) = {best.gd:.4g} m³ "
        f"(ISO class B geometric mean 6.4e-05; this is {best.gd / iso8608_gd('B'):.2f}× it), "
        f"α = {best.alpha:.4g} N (Table 1: 1327.9), A = +1187.3 1/m (Table 1: −1187.3), "
        f"τ_coil = {best.tau_coil * 1e3:.3g} ms. Dissipation check: "
        f"{'passes' if diss.ok else 'FAILS'} (min energy per cycle {diss.min_energy:.3g} J). "
        f"Embedded defaults (`workbench.quarter_car.CALIBRATED`): G_d = {CALIBRATED_GD:.4g}, "
        f"α = {float(CALIBRATED.damper.alpha):.4g}, τ = {float(CALIBRATED.damper.tau_coil):.4g}.",
        "",
        "| Table 3 entry | paper | ours (calibration seeds) | residual | ours (unseen "
        "seeds) | residual |",
        "|---|---|---|---|---|---|",
    ]
    for lab, pv, o, ov, i in zip(labels, paper_row, ours, ours_val, range(6), strict=True):
        if i < 3:
            res, resv = f"{(o / pv - 1) * 100:+.1f} %", f"{(ov / pv - 1) * 100:+.1f} %"
        else:
            res, resv = f"{o - pv:+.2f} points", f"{ov - pv:+.2f} points"
        md.append(f"| {lab} | {pv:.4g} | {o:.4g} | {res} | {ov:.4g} | {resv} |")
    md += [
        "",
        comparison_table(results, TABLE3, ["passive", "sky-hook"]),
        "",
        "Sensitivity of these numbers to each interpretation, and the sign of the tyre-load "
        "change over the search box: the next two sections (sweep configs "
        "`experiments/ablation_table3.toml` and `experiments/ablation_table3_sign.toml`, "
        "docs/sweeps.md).",
    ]
    md += ["", "Plots: " + ", ".join(f"`{cfg['name']}/{p}`" for p in plots)]
    return ExperimentResult(cfg["name"], "\n".join(md), contract)
