"""Sensitivity of the road-test disagreements with the paper (docs/full-vehicle.md, section 8).

Six studies, each on the shipped configs with one thing changed, printed as markdown:

1. ``random_mix``: constant currents (0, 1.2, 3 A) beside passive, sky-hook and the
   combined controller, with the sensor chain and with true states; RMS body
   acceleration split into body-mode, wheel-mode and switching bands.
2. ``random_mix`` track re-chosen on *passive* runs only: ISO 8608 base class (A, B,
   C), texture heights scaled (1, 0.5, 0) and left/right base coherence (0, 0.5); the
   log-RMS error of the six passive values against Table 10's passive column beside
   the controllers' reductions.
3. Mixed-rule ablation on the deterministic tracks and the random road: rule 3 alone
   (``rho = 0.7, mu = 0``), rule 4 alone (``rho = 1, mu = 0.1``), attitude rule alone,
   swapped ``rho``/``mu``, thresholds 0 and 0.5 deg, true states.
4. Damper-to-wheel force ratio ``lambda / cos(beta)`` = 0.557 of the quarter car
   (eq. 9) applied to the full vehicle's dampers.
5. The whole ``rho``/``mu`` grid (11 x 11, Appendix D's) on every track where the paper
   reports the combined controller ahead of sky-hook in an RMS angle (Tables 7-10):
   per track the best margin over sky-hook, and whether any single pair is ahead on
   all of them.
6. Section 2.2's damping range carried partly by a yield force (``[plant]
   yield_share``, :func:`workbench.section22_damper`): shares 0, 0.25, 0.5, 1 at the same
   equivalent damping on the section 2.2 test (30 mm, 4 Hz).

Usage: ``python benchmarks/sensitivity_full_vehicle.py [--out DIR] [--quick]``
(about 2 minutes on two cores; ``--quick`` uses fewer repetitions).
"""

from __future__ import annotations

import argparse
import copy
import math
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import numpy as np  # noqa: E402

from experiments.cli import parse_config  # noqa: E402
from experiments.full_vehicle import PAPER_TABLES, band_rms, simulate_road_test  # noqa: E402
from experiments.registry import load_kinds  # noqa: E402
from workbench.attitude import MixedController  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
KEYS = ("rms_body_acc", "rms_pitch_deg", "rms_roll_deg")
TEXTURE_KEYS = ("block_height_std_m", "joint_depth_m", "stone_height_min_m", "stone_height_max_m")


def config(track: str, reps: int | None = None) -> tuple[dict, str]:
    cfg, source = parse_config(ROOT / "experiments" / f"road_{track}.toml")
    cfg = copy.deepcopy(cfg)
    if reps is not None:
        cfg["repetitions"] = reps
    return cfg, source


def gamma(met: dict, name: str, key: str) -> float:
    p0 = met["passive"][key]
    return 100.0 * (p0 - met[name][key]) / p0


def mixed(veh, **kw) -> MixedController:
    return MixedController.for_vehicle(veh, **kw)


def study_constant_currents(reps: int) -> tuple[str, dict]:
    lines = [
        "### 1. Random road: constant currents, true states, band split",
        "",
        "| run | states | Γ acc [%] | Γ pitch [%] | Γ roll [%] | 0-3 Hz | 3-10 Hz | > 10 Hz |",
        "|---|---|---|---|---|---|---|---|",
    ]
    bands_out = {}
    for states in ("sensors", "true"):
        cfg, src = config("random_mix", reps)
        cfg["sensors"]["enabled"] = states == "sensors"

        def extra(veh):
            return {f"{i:g} A": mixed(veh, rho=1.0, mu=1.0, i_min=i, i_max=i) for i in (0, 1.2, 3)}

        res = simulate_road_test(cfg, src, extra)
        met, sig, n = res["metrics"], res["signals"], cfg["repetitions"]
        rate = cfg["sensors"]["rate_hz"] if states == "sensors" else 400.0
        for i, name in enumerate(res["names"]):
            b = np.sqrt(np.mean(band_rms(sig["body_acc"][i * n : (i + 1) * n], rate) ** 2, 0))
            bands_out[(states, name)] = b
            g = " | ".join(
                "-" if name == "passive" else f"{gamma(met, name, k):+.1f}" for k in KEYS
            )
            lines.append(f"| {name} | {states} | {g} | " + " | ".join(f"{v:.4f}" for v in b) + " |")
    return "\n".join(lines), bands_out


def study_track_refit(reps: int) -> tuple[str, list]:
    paper = {r[1]: r[2] for r in PAPER_TABLES["10"]["rows"]}
    lines = [
        "### 2. Random road re-chosen on passive runs (Table 10 passive column)",
        "",
        "| base | texture | coherence | passive log-RMS error | passive acc / pitch / roll "
        "| Γ acc sky / comb [%] | Γ pitch sky / comb | Γ roll sky / comb |",
        "|---|---|---|---|---|---|---|---|",
    ]
    rows = []
    for base in ("A", "B", "C"):
        for tex in (1.0, 0.5, 0.0):
            for coh in (0.0, 0.5):
                cfg, src = config("random_mix", reps)
                t = cfg["track"]
                t["base_road_class"], t["base_lr_coherence"] = base, coh
                for k in TEXTURE_KEYS:
                    t[k] = t[k] * tex
                met = simulate_road_test(cfg, src)["metrics"]
                p = met["passive"]
                err = math.sqrt(np.mean([math.log(p[k] / v) ** 2 for k, v in paper.items()]))
                g = [(gamma(met, "skyhook", k), gamma(met, "combined", k)) for k in KEYS]
                rows.append((base, tex, coh, err, g))
                lines.append(
                    f"| {base} | {tex:g} | {coh:g} | {err:.2f} | {p['rms_body_acc']:.3f} / "
                    f"{p['rms_pitch_deg']:.3f} / {p['rms_roll_deg']:.3f} | "
                    + " | ".join(f"{a:+.1f} / {b:+.1f}" for a, b in g)
                    + " |"
                )
    return "\n".join(lines), rows


def study_mixed_rule(reps_random: int) -> str:
    lines = [
        "### 3. Mixed-rule ablation (Γ RMS roll / pitch [%]; sky-hook first)",
        "",
        "| track | states | sky-hook | combined | rule 3 only | rule 4 only | attitude only "
        "| swapped ρ/μ | threshold 0 | threshold 0.5° |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    r = math.radians
    for track in ("opposite_sine", "torture_pits", "impact_bump", "random_mix"):
        for states in ("sensors", "true"):
            cfg, src = config(track, reps_random if track == "random_mix" else 1)
            cfg["sensors"]["enabled"] = states == "sensors"
            thr = dict(theta_threshold=r(0.1), phi_threshold=r(0.1))
            thr5 = dict(theta_threshold=r(0.5), phi_threshold=r(0.5))

            def extra(veh, thr=thr, thr5=thr5):
                return {
                    "rule 3 only": mixed(veh, rho=0.7, mu=0.0, **thr),
                    "rule 4 only": mixed(veh, rho=1.0, mu=0.1, **thr),
                    "attitude only": mixed(veh, rho=0.0, mu=1.0, **thr),
                    "swapped": mixed(veh, rho=0.1, mu=0.7, **thr),
                    "threshold 0": mixed(veh, rho=0.7, mu=0.1),
                    "threshold 0.5": mixed(veh, rho=0.7, mu=0.1, **thr5),
                }

            res = simulate_road_test(cfg, src, extra)
            met = res["metrics"]
            names = res["names"][1:]
            cells = []
            for nm in names:
                roll = gamma(met, nm, "rms_roll_deg")
                pitch = (
                    gamma(met, nm, "rms_pitch_deg")
                    if met["passive"]["rms_pitch_deg"] > 0.01
                    else float("nan")
                )
                cells.append(
                    f"{roll:+.1f} / {pitch:+.1f}" if math.isfinite(pitch) else f"{roll:+.1f}"
                )
            lines.append(f"| {track} | {states} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def study_linkage(reps_random: int) -> str:
    lines = [
        "### 4. Damper force ratio 0.557 (eq. 9's lambda / cos(beta)) at every corner",
        "",
        "| track | passive acc | Γ acc sky / comb | Γ pitch sky / comb | Γ roll sky / comb |",
        "|---|---|---|---|---|",
    ]
    for track in ("random_mix", "opposite_sine", "torture_pits", "impact_bump"):
        cfg, src = config(track, reps_random if track == "random_mix" else 1)
        met = simulate_road_test(cfg, src, damper_scale=0.5574)["metrics"]
        cells = []
        for k in KEYS:
            if met["passive"][k] < 0.01:
                cells.append("-")
            else:
                cells.append(f"{gamma(met, 'skyhook', k):+.1f} / {gamma(met, 'combined', k):+.1f}")
        lines.append(
            f"| {track} | {met['passive']['rms_body_acc']:.3f} | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


# Tables 7-10: the RMS angles in which the paper's combined controller beats sky-hook.
PAPER_ANGLE_WINS = {
    "opposite_sine": ("rms_roll_deg",),
    "torture_pits": ("rms_pitch_deg", "rms_roll_deg"),
    "impact_bump": ("rms_pitch_deg",),
    "random_mix": ("rms_pitch_deg", "rms_roll_deg"),
}


def study_rho_mu_grid(reps_random: int, n: int = 11) -> str:
    """Margin of the mixed rule over sky-hook, ``100 (sky - comb) / sky`` [%], on the grid.

    A track counts as won by a pair when the pair's RMS value is below sky-hook's in at
    least one of the angles the paper reports as won there (``PAPER_ANGLE_WINS``).
    """
    grid = [(float(r), float(m)) for r in np.linspace(0, 1, n) for m in np.linspace(0, 1, n)]
    margins = {}  # track -> (n*n,) best margin over the track's angles
    lines = [
        f"### 5. The whole ρ/μ grid ({n} x {n}) against sky-hook, on the tracks of Tables 7-10",
        "",
        "Margin = `100 (sky-hook - mixed) / sky-hook` in the RMS angle(s) the paper reports "
        "as won (best of them); positive = mixed rule ahead.",
        "",
        "| track | angles | paper's ρ 0.7, μ 0.1 | best pair | its margin | pairs ahead |",
        "|---|---|---|---|---|---|",
    ]
    for track, keys in PAPER_ANGLE_WINS.items():
        cfg, src = config(track, reps_random if track == "random_mix" else 1)
        c = next(t for t in cfg["controllers"] if t["name"] == "combined")
        thr = dict(
            theta_threshold=math.radians(c["theta_threshold_deg"]),
            phi_threshold=math.radians(c["phi_threshold_deg"]),
            eq7=c["eq7"],
        )

        def extra(veh, thr=thr):
            return {f"{r:.1f}/{m:.1f}": mixed(veh, rho=r, mu=m, **thr) for r, m in grid}

        met = simulate_road_test(cfg, src, extra)["metrics"]
        sky = met["skyhook"]

        def margin(name, sky=sky, met=met, keys=keys):
            return max(100.0 * (sky[k] - met[name][k]) / sky[k] for k in keys)

        m = np.array([margin(f"{r:.1f}/{mu:.1f}") for r, mu in grid])
        margins[track] = m
        best = int(np.argmax(m))
        lines.append(
            f"| {track} | {', '.join(k[4:-4] for k in keys)} | {margin('combined'):+.2f} "
            f"| ρ {grid[best][0]:.1f}, μ {grid[best][1]:.1f} | {m[best]:+.2f} "
            f"| {int(np.sum(m > 0))} of {len(grid)} |"
        )
    worst = np.min(np.stack(list(margins.values())), axis=0)
    best = int(np.argmax(worst))
    lines += [
        "",
        f"Pairs ahead of sky-hook on all {len(margins)} tracks: {int(np.sum(worst > 0))} of "
        f"{len(grid)}; the best worst-track margin is {worst[best]:+.2f} % "
        f"(ρ {grid[best][0]:.1f}, μ {grid[best][1]:.1f}).",
    ]
    return "\n".join(lines)


def study_yield_share(reps_random: int) -> str:
    lines = [
        "### 6. Field-dependent yield force at the same section 2.2 damping (Γ sky / comb [%])",
        "",
        "| yield share | track | acc | pitch | roll | combined ahead of sky-hook in |",
        "|---|---|---|---|---|---|",
    ]
    for share in (0.0, 0.25, 0.5, 1.0):
        for track in ("same_sine", *PAPER_ANGLE_WINS):
            cfg, src = config(track, reps_random if track == "random_mix" else 1)
            cfg["plant"]["yield_share"] = share
            met = simulate_road_test(cfg, src)["metrics"]
            cells = [
                f"{gamma(met, 'skyhook', k):+.1f} / {gamma(met, 'combined', k):+.1f}"
                if met["passive"][k] > 0.01
                else "-"
                for k in KEYS
            ]
            wins = [
                k[4:-4]
                for k in PAPER_ANGLE_WINS.get(track, ())
                if met["combined"][k] < met["skyhook"][k]
            ]
            note = ", ".join(wins) if wins else ("-" if track == "same_sine" else "none")
            lines.append(f"| {share:g} | {track} | " + " | ".join(cells) + f" | {note} |")
    return "\n".join(lines)


def figure(out: Path, bands: dict, rows: list) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4))
    names = ["passive", "skyhook", "combined", "0 A", "3 A"]
    labels = ["0-3 Hz", "3-10 Hz", "> 10 Hz"]
    w = 0.16
    for j, nm in enumerate(names):
        b = bands[("sensors", nm)]
        ax1.bar(np.arange(3) + (j - 2) * w, b, w, label=nm)
    ax1.set_xticks(np.arange(3), labels)
    ax1.set_ylabel("RMS body acceleration [m/s²]")
    ax1.set_title("random_mix: body acceleration by band", fontsize=10)
    ax1.legend(fontsize=8)
    for base, marker in (("A", "o"), ("B", "s"), ("C", "^")):
        sel = [r for r in rows if r[0] == base]
        ax2.scatter(
            [r[3] for r in sel],
            [r[4][0][0] for r in sel],
            marker=marker,
            label=f"base class {base}",
        )
    ax2.axhline(19.87, color="tab:red", ls="--", lw=1, label="paper, sky-hook (Table 10)")
    ax2.axhline(0.0, color="0.3", lw=0.8)
    ax2.set_xlabel("log-RMS error of the six passive values vs Table 10")
    ax2.set_ylabel("Γ RMS body acc., sky-hook [%]")
    ax2.set_title("track re-chosen on passive runs", fontsize=10)
    ax2.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "fullvehicle_sensitivity.png", dpi=110)
    plt.close(fig)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--out", type=Path, default=Path("."))
    ap.add_argument("--quick", action="store_true", help="fewer repetitions")
    args = ap.parse_args()
    load_kinds()
    args.out.mkdir(parents=True, exist_ok=True)
    reps = 2 if args.quick else 5
    t0 = time.perf_counter()
    text1, bands = study_constant_currents(reps)
    print(text1, "\n", flush=True)
    text2, rows = study_track_refit(2 if args.quick else 4)
    print(text2, "\n", flush=True)
    print(study_mixed_rule(reps), "\n", flush=True)
    print(study_linkage(reps), "\n", flush=True)
    print(study_rho_mu_grid(reps), "\n", flush=True)
    print(study_yield_share(reps), "\n", flush=True)
    figure(args.out, bands, rows)
    print(f"[sensitivity] done in {time.perf_counter() - t0:.0f} s; figure in {args.out}")


if __name__ == "__main__":
    main()
