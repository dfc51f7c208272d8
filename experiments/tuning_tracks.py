"""Case ``tracks`` of the ``tuning`` kind: the combined controller (the mixed rule of
section 3.4) tuned jointly for the Tables 7-10 tracks, beside sky-hook and the paper's
rho/mu on every track.

The tracks come from road-test configs (kind ``full_vehicle_road_test``, named by the
key ``tracks``): each gives its track, speed, vehicle, the paper's sensors and
estimator, the sky-hook and combined ``[[controllers]]`` tables and the table it is
compared with (``paper_table``), whose RMS angles (pitch and/or roll) are the scores.
Seed ``s`` is road realisation ``s`` and sensor-noise key ``PRNGKey(s)``: the unseen
seeds 0-4 are the road tests' own five repetitions.

Every weighting ``w`` (one weight per track, ``pareto_weights``) minimises ``J_w =
sum_t w_t mean_a (RMS angle a of the combined / that of sky-hook)``, the ratios on
the tuning seeds; all weightings are tuned at once by :func:`design.tuning.adam_pareto`
(batched by ``vmap``). The setting reported as "tuned" is the one of lowest largest
ratio over the tracks' angles on the tuning seeds; every reported number is the exact
law's, from the same batched runner as the road tests, on the unseen seeds.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from design.tuning import ClosedLoopProblem, Objective, adam_pareto
from experiments.config import ConfigError
from experiments.full_vehicle import (
    PAPER_TABLES,
    build_observer,
    build_track,
    road_test_controllers,
    run_batch,
    trajectory_metrics,
)
from experiments.plants import build_full_vehicle, check_step
from experiments.progress import progress_bar
from experiments.results import ExperimentResult, write_json
from experiments.tuning import (
    config_hash,
    gains_head,
    git_commit,
    refuse_overlap,
    tuning_space,
    write_pareto_history,
)
from workbench.attitude import MixedController
from workbench.full_vehicle import FullVehicle
from workbench.paper import SECTION34_MIXED_RULE, TABLE5_SPEEDS_KMH
from workbench.tracks import four_wheel_road
from workbench.validate import ParameterError

__all__ = ["ANGLES", "load_tracks", "run_tracks"]

ANGLES = ("rms_pitch_deg", "rms_roll_deg")
# Road-test keys that must agree over the tracks (one plant, observer and loop).
SHARED = ("duration_s", "road_dt_s", "plant", "sensors", "simulation")


def load_tracks(cfg: dict, source: str) -> list[dict[str, Any]]:
    """The validated road-test configs of ``tracks`` (relative to the tuning config's
    folder), each as ``{"name", "source", "cfg", "track", "speed", "table",
    "angles"}``; ``pareto_weights`` is checked against their number. Errors name the
    file and key."""
    from experiments.cli import parse_config

    paths = cfg["tracks"]
    if not paths:
        raise ConfigError(
            f"{source}: key 'tracks' is empty; case 'tracks' needs at least one road-test "
            "config (e.g. road_opposite_sine.toml)"
        )
    if cfg["controllers"]:
        raise ConfigError(
            f"{source}: key 'controllers' is not read by case 'tracks' (the sky-hook and "
            "combined tables come from the road-test configs); remove it"
        )
    base = Path(source).resolve().parent
    out: list[dict[str, Any]] = []
    for i, p in enumerate(paths):
        path = Path(p) if Path(p).is_absolute() else base / p
        rcfg, rsrc = parse_config(path)
        if rcfg["kind"] != "full_vehicle_road_test":
            raise ConfigError(
                f"{source}: key 'tracks[{i}]' = {p!r} is of kind {rcfg['kind']!r}; allowed: "
                "'full_vehicle_road_test'"
            )
        table = rcfg["paper_table"]
        angles = (
            tuple(m for m in ANGLES if any(row[1] == m for row in PAPER_TABLES[table]["rows"]))
            if table != "none"
            else ()
        )
        if not angles:
            raise ConfigError(
                f"{source}: key 'tracks[{i}]' = {p!r}: its paper_table = {table!r} reports "
                "no RMS pitch or roll angle; allowed: a config of Tables 7-10"
            )
        track = build_track(rcfg["track"], rsrc)
        speed = rcfg["speed_kmh"] or TABLE5_SPEEDS_KMH.get(track.name)
        if speed is None:
            raise ConfigError(f"{rsrc}: key 'speed_kmh' is required for track {track.name!r}")
        if out:
            for k in SHARED:
                if rcfg[k] != out[0]["cfg"][k]:
                    raise ConfigError(
                        f"{source}: key 'tracks[{i}]' = {p!r}: its '{k}' differs from that "
                        f"of {out[0]['source']}; the tracks share one plant, observer and loop"
                    )
        out.append(
            {
                "name": track.name,
                "source": rsrc,
                "cfg": rcfg,
                "track": track,
                "speed": float(speed),
                "table": table,
                "angles": angles,
            }
        )
    _weights(cfg, source, len(out))
    return out


def _weights(cfg: dict, source: str, n_t: int) -> np.ndarray:
    w = cfg["pareto_weights"]
    if w is None:
        w = [[1.0] * n_t] + [[4.0 if j == i else 1.0 for j in range(n_t)] for i in range(n_t)]
    for k, row in enumerate(w):
        ok = (
            isinstance(row, list)
            and len(row) == n_t
            and all(isinstance(x, int | float) and not isinstance(x, bool) for x in row)
            and all(math.isfinite(x) and x >= 0 for x in row)
            and sum(row) > 0
        )
        if not ok:
            raise ConfigError(
                f"{source}: key 'pareto_weights[{k}]' = {row!r}; allowed: {n_t} finite "
                "weights >= 0 (one per track), not all 0"
            )
    arr = np.asarray(w, float)
    return arr / arr.sum(axis=1, keepdims=True)


def _roads(tracks, veh, cfg0, seeds, source):
    roads, keys, where = [], [], []
    for t, tr in enumerate(tracks):
        for s in seeds:
            try:
                roads.append(
                    four_wheel_road(
                        tr["track"],
                        float(veh.wheelbase),
                        tr["speed"],
                        cfg0["duration_s"],
                        cfg0["road_dt_s"],
                        seed=s,
                    )
                )
            except ParameterError as exc:
                raise ConfigError(f"{tr['source']}: [track]/duration_s/speed_kmh: {exc}") from exc
            keys.append(jax.random.PRNGKey(s))
            where.append(t)
    return roads, keys, np.asarray(where)


def _exact(plant, veh, ctrls, roads, keys, observer, cfg0):
    """RMS pitch and roll [deg] of each controller on each road: ``(C, R, 2)``."""
    sim = cfg0["simulation"]
    n = len(roads)
    sig = run_batch(
        plant,
        [veh] * (n * len(ctrls)),
        [c for c in ctrls for _ in range(n)],
        list(roads) * len(ctrls),
        list(keys) * len(ctrls),
        observer,
        cfg0["duration_s"],
        sim["control_rate_hz"],
        sim["integration_rate_hz"],
    )
    out = np.zeros((len(ctrls), n, len(ANGLES)))
    for c in range(len(ctrls)):
        for r in range(n):
            m = trajectory_metrics(sig, c * n + r)
            out[c, r] = [m[a] for a in ANGLES]
    return out


def run_tracks(cfg: dict, source: str, out_dir: Path) -> ExperimentResult:
    """Tune the combined controller jointly over the tracks (case ``tracks``)."""
    t_all = time.perf_counter()
    tracks = load_tracks(cfg, source)
    cfg0, src0 = tracks[0]["cfg"], tracks[0]["source"]
    veh, passive = build_full_vehicle(cfg0, src0)
    observer, sensor_rate = build_observer(cfg0, src0)
    runs = road_test_controllers(cfg0, src0, veh, passive)
    for need, typ in (("skyhook", None), ("combined", MixedController)):
        if need not in runs or (typ is not None and not isinstance(runs[need][1], typ)):
            raise ConfigError(
                f"{src0}: the [[controllers]] tables need one named {need!r}"
                + (" of type 'mixed'" if typ else "")
            )
    sky, paper = runs["skyhook"][1], runs["combined"][1]
    space = tuning_space(cfg, source, "mixed")
    start = space.space.vector(
        cfg["start"]
        if cfg["start"] is not None
        else {"rho": SECTION34_MIXED_RULE["rho"], "mu": SECTION34_MIXED_RULE["mu"]}
    )
    n_t = len(tracks)
    w = _weights(cfg, source, n_t)
    tune_ids = tuple(range(cfg["tuning_seed"], cfg["tuning_seed"] + cfg["tuning_seeds"]))
    eval_ids = tuple(range(cfg["eval_seed"], cfg["eval_seed"] + cfg["eval_seeds"]))
    refuse_overlap(source, "'tuning_seed'/'eval_seed'", tune_ids, eval_ids)
    plant = FullVehicle.for_params(veh, signal_set="full")
    sim = cfg0["simulation"]
    check_step(plant, veh, sim, src0, sensor_rate)
    # mask[t, m]: the angles table t reports
    mask = np.array([[a in tr["angles"] for a in ANGLES] for tr in tracks], float)

    t_roads, t_keys, t_where = _roads(tracks, veh, cfg0, tune_ids, source)
    n_s = len(tune_ids)
    ref_tune = _exact(plant, veh, [sky], t_roads, t_keys, observer, cfg0)[0]
    ref_t = np.stack([ref_tune[t_where == t].mean(axis=0) for t in range(n_t)])  # (T, M)
    # coef[k, r, m] = w_kt mask_tm / (|A_t| n_s ref_tm): J_k = weighted mean ratio.
    per = mask / (mask.sum(axis=1, keepdims=True) * n_s * np.where(mask > 0, ref_t, 1.0))
    coef = w[:, t_where, None] * per[t_where][None]

    prob = ClosedLoopProblem(
        plant,
        veh,
        paper,
        space,
        Objective(dict.fromkeys(ANGLES, 1.0)),
        cfg0["duration_s"],
        sim["control_rate_hz"],
        sim["integration_rate_hz"],
        observer=observer,
        widths=cfg["widths"],
        gradient="forward",
    )
    opt = cfg["optimiser"]
    t0 = time.perf_counter()
    with progress_bar(opt["steps"], desc=f"{cfg['name']}: tuning", unit="step", leave=False) as bar:

        def tick(k, exact):
            bar.set_postfix_str(f"best J {np.min(exact):.4g}")
            bar.update(1)

        res = adam_pareto(
            prob,
            start,
            prob.stack(t_roads),
            jnp.stack(t_keys),
            ANGLES,
            coef,
            steps=opt["steps"],
            learning_rate=opt["learning_rate"],
            scale_start=opt["scale_start"],
            scale_end=opt["scale_end"],
            callback=tick,
        )
    t_tune = time.perf_counter() - t0

    # Ratios per weighting and track on the tuning seeds (exact law): choose there.
    def ratios(vals, where, ref):  # vals (K, R, M) -> (K, T, M)
        return np.stack([vals[:, where == t].mean(axis=1) / ref[t] for t in range(n_t)], 1)

    front_pts = res.values
    ctrl_of = [space.apply(paper, jnp.asarray(v)) for v in front_pts]
    front_tune = _exact(plant, veh, ctrl_of, t_roads, t_keys, observer, cfg0)
    r_tune = ratios(front_tune, t_where, ref_t)
    worst_tune = np.where(mask[None] > 0, r_tune, -np.inf).max(axis=(1, 2))
    pick = int(np.argmin(worst_tune))

    # Unseen seeds: evaluated once, after the choice.
    e_roads, e_keys, e_where = _roads(tracks, veh, cfg0, eval_ids, source)
    ev = _exact(plant, veh, [sky, paper, *ctrl_of], e_roads, e_keys, observer, cfg0)
    sky_e, paper_e, front_e = ev[0], ev[1], ev[2:]
    t_total = time.perf_counter() - t_all

    n_e = len(eval_ids)

    def mse(x):  # mean and standard error over the seeds (paired differences)
        return float(x.mean()), float(x.std(ddof=1) / math.sqrt(n_e)) if n_e > 1 else math.nan

    per_track = []
    for t, tr in enumerate(tracks):
        sel = e_where == t
        for m, a in enumerate(ANGLES):
            if not mask[t, m]:
                continue
            tuned = front_e[pick, sel, m]
            row = {
                "track": tr["name"],
                "table": tr["table"],
                "speed_kmh": tr["speed"],
                "metric": a,
                "skyhook": float(sky_e[sel, m].mean()),
                "paper_combined": float(paper_e[sel, m].mean()),
                "tuned": float(tuned.mean()),
                "tuned_minus_skyhook": mse(tuned - sky_e[sel, m]),
                "paper_minus_skyhook": mse(paper_e[sel, m] - sky_e[sel, m]),
                "front_ratio_to_skyhook": [
                    float(front_e[k, sel, m].mean() / sky_e[sel, m].mean()) for k in range(len(w))
                ],
            }
            per_track.append(row)
    beats = all(r["tuned"] < r["skyhook"] for r in per_track)
    front = [
        {
            "weights": w[k].tolist(),
            "values": space.as_dict(front_pts[k]),
            "objective_tuning_seeds_exact": float(res.exact_objective[k]),
            "worst_ratio_tuning_seeds": float(worst_tune[k]),
            "ratios_tuning_seeds": {
                tr["name"]: {a: float(r_tune[k, t, m]) for m, a in enumerate(ANGLES) if mask[t, m]}
                for t, tr in enumerate(tracks)
            },
            "diverged": bool(res.diverged[k]),
        }
        for k in range(len(w))
    ]
    write_json(out_dir / "front.json", {"front": front, "chosen": pick, "per_track": per_track})
    write_pareto_history(out_dir, res)
    gains = {
        **gains_head("mixed", space, front_pts[pick], start),
        "objective": {
            "what": "weighted mean over tracks of RMS angle / sky-hook's, per table's angles",
            "weights": w[pick].tolist(),
            "choice": "lowest largest ratio over the weightings, tuning seeds",
        },
        "objective_tuning_seeds_exact": float(res.exact_objective[pick]),
        "roads": {
            "type": "tracks",
            "tracks": [{"name": tr["name"], "config": tr["source"]} for tr in tracks],
            "tuning_seeds": list(tune_ids),
            "eval_seeds": list(eval_ids),
        },
        "optimiser": {**opt, "method": "adam", "gradient": "forward"},
        "n_simulations_tuning": res.n_simulations,
        "config": source,
        "config_sha256": config_hash(source),
        "git_commit": git_commit(),
    }
    write_json(out_dir / "gains.json", gains)
    metrics = {
        f"{r['track']}_{r['metric']}": {
            "skyhook": r["skyhook"],
            "paper_combined": r["paper_combined"],
            "tuned": r["tuned"],
        }
        for r in per_track
    }
    report = _report(cfg, tracks, space, w, front, pick, per_track, beats, res, n_e)
    timing = {"tuning_s": t_tune, "total_s": t_total}
    return ExperimentResult(cfg["name"], report, metrics, timing)


def _report(cfg, tracks, space, w, front, pick, per_track, beats, res, n_e) -> str:
    names = [tr["name"] for tr in tracks]
    lines = [
        f"## {cfg['title'] or 'Tuning: the combined controller over the Tables 7-10 tracks'}",
        "",
        f"Adam on {len(w)} weightings at once ({cfg['optimiser']['steps']} steps, width "
        f"scale {cfg['optimiser']['scale_start']:g} -> {cfg['optimiser']['scale_end']:g}), "
        f"{cfg['tuning_seeds']} tuning seed(s) from {cfg['tuning_seed']} per track; "
        f"{res.n_simulations} closed loops. Chosen: weighting {pick} (lowest largest "
        f"ratio to sky-hook on the tuning seeds), "
        + ", ".join(f"{k} {v:.3f}" for k, v in front[pick]["values"].items())
        + f". Unseen seeds: {n_e} from {cfg['eval_seed']} (exact law).",
        "",
        "| track (table) | angle | sky-hook | paper rho/mu | tuned | tuned - sky-hook "
        "| paper - sky-hook |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in per_track:
        d, e = r["tuned_minus_skyhook"], r["paper_minus_skyhook"]
        lines.append(
            f"| {r['track']} ({r['table']}) | {r['metric']} | {r['skyhook']:.4f} | "
            f"{r['paper_combined']:.4f} | {r['tuned']:.4f} | {d[0]:+.4f} ± {d[1]:.4f} | "
            f"{e[0]:+.4f} ± {e[1]:.4f} |"
        )
    lines += [
        "",
        "Differences: mean ± standard error over the unseen seeds (paired, same roads "
        "and noise). "
        + (
            "The tuned controller beats sky-hook on every track's angle."
            if beats
            else "The tuned controller does not beat sky-hook on every track's angle."
        ),
        "",
        "Front (tuning seeds, exact law): ratio to sky-hook per track and angle.",
        "",
        "| weights (" + ", ".join(names) + ") | parameters | ratios | largest |",
        "|---|---|---|---|",
    ]
    for f in front:
        rat = "; ".join(
            f"{t}: " + ", ".join(f"{v:.3f}" for v in d.values())
            for t, d in f["ratios_tuning_seeds"].items()
        )
        lines.append(
            "| "
            + ", ".join(f"{x:.2f}" for x in f["weights"])
            + " | "
            + ", ".join(f"{k} {v:.3f}" for k, v in f["values"].items())
            + f" | {rat} | {f['worst_ratio_tuning_seeds']:.3f} |"
        )
    lines += ["", "Files: `front.json`, `gains.json`, `history.json`.", ""]
    return "\n".join(lines)
