"""The report of a sweep, rebuilt from its stored cells: ``workbench report DIR``.

Reads ``sweep.json`` and ``cells/*.json`` of a sweep folder (never recomputes) and
writes ``cells.csv``, ``report.md`` and plots: a heat map per metric for a 2-D grid,
lines with error bars for one axis, a tornado chart for cases against ``baseline``.
Over the seeds axis, means carry standard errors; differences between cells are
paired by seed (the same road realisations in every cell), so their standard error
is that of the per-seed differences.
"""

from __future__ import annotations

import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from experiments.config import ConfigError
from experiments.results import atomic_write_bytes, atomic_write_text

__all__ = ["aggregate", "paired_differences", "report_folder", "write_report"]

MAX_PLOTTED_METRICS = 6
CAPPED_POINTS = 24  # the lines plot draws caps on its error bars up to this many points
MAX_TABLE_ROWS = 200


def _load(folder: Path, records: dict[str, dict] | None = None) -> tuple[dict, list[dict]]:
    from experiments.sweep import read_cell

    records = records or {}
    man_path = folder / "sweep.json"
    try:
        manifest = json.loads(man_path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{man_path}: not a readable sweep manifest ({exc})") from exc
    cells = []
    for c in manifest["cells"]:
        rec = records.get(c["key"]) or read_cell(folder / "cells" / f"{c['key']}.json")
        if rec is not None:
            cells.append(rec)
    return manifest, cells


def _group_key(rec: dict, axes: list[str]) -> tuple:
    return tuple(json.dumps(rec["axes"].get(a), sort_keys=True) for a in axes)


def aggregate(cells: list[dict], axes: list[str]) -> list[dict]:
    """Cells grouped by their axis values (over seeds): for each group the axis values,
    ``n`` seeds, and per metric the mean and its standard error (``std/sqrt(n)``,
    ``ddof = 1``; 0 for one seed), in first-seen order."""
    groups: dict[tuple, list[dict]] = {}
    for rec in cells:
        groups.setdefault(_group_key(rec, axes), []).append(rec)
    out = []
    for recs in groups.values():
        metrics = {}
        for m in recs[0]["metrics"]:
            v = np.array([r["metrics"][m] for r in recs], dtype=float)
            se = float(v.std(ddof=1) / math.sqrt(len(v))) if len(v) > 1 else 0.0
            metrics[m] = (float(v.mean()), se)
        out.append({"axes": recs[0]["axes"], "n": len(recs), "metrics": metrics})
    return out


def paired_differences(cells: list[dict], axis: str, base: Any) -> dict[str, dict]:
    """For each value of ``axis`` other than ``base``: per metric the mean over seeds of
    (cell - base cell of the same seed) and its paired standard error."""
    by: dict[Any, dict] = {}
    for rec in cells:
        by.setdefault(rec["axes"].get(axis), {})[rec["seed"]] = rec
    if base not in by:
        return {}
    out = {}
    for val, seeds in by.items():
        if val == base:
            continue
        common = [s for s in seeds if s in by[base]]
        if not common:
            continue
        res = {}
        for m in seeds[common[0]]["metrics"]:
            d = np.array(
                [seeds[s]["metrics"][m] - by[base][s]["metrics"][m] for s in common], dtype=float
            )
            se = float(d.std(ddof=1) / math.sqrt(len(d))) if len(d) > 1 else 0.0
            res[m] = (float(d.mean()), se)
        out[val] = res
    return out


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.4g}"
    return str(v)


def _shown(metrics: list[str]) -> list[str]:
    """The metrics the report's tables and plots show: the first ones (``[sweep]
    report_metrics`` puts its metrics first)."""
    return metrics[:MAX_PLOTTED_METRICS]


def _plots(
    folder: Path, manifest: dict, cells: list[dict], metrics: list[str], agg: list[dict]
) -> list[str]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    layout = manifest["layout"]
    axes = list(layout)
    files: list[str] = []
    shown = _shown(metrics)
    grid = [a for a in axes if layout[a] == "grid"]
    if len(axes) == 2 and len(grid) == 2:
        xa, ya = grid
        xs = list(dict.fromkeys(g["axes"][xa] for g in agg))
        ys = list(dict.fromkeys(g["axes"][ya] for g in agg))
        for m in shown:
            z = np.full((len(ys), len(xs)), np.nan)
            for g in agg:
                z[ys.index(g["axes"][ya]), xs.index(g["axes"][xa])] = g["metrics"][m][0]
            fig, ax = plt.subplots(figsize=(6, 4.5))
            im = ax.imshow(z, origin="lower", aspect="auto", cmap="viridis")
            ax.set_xticks(range(len(xs)), [_fmt(x) for x in xs])
            ax.set_yticks(range(len(ys)), [_fmt(y) for y in ys])
            ax.set_xlabel(xa)
            ax.set_ylabel(ya)
            fig.colorbar(im, ax=ax, label=m)
            ax.set_title(f"{m} (mean over {agg[0]['n']} seeds)", fontsize=9)
            fig.tight_layout()
            name = f"heatmap_{_safe(m)}.png"
            _save(fig, folder, name)
            files.append(name)
    one_axis = [a for a in axes if layout[a] in ("grid", "zip", "random")]
    if len(one_axis) >= 1 and (len(axes) == 1 or all(layout[a] == "zip" for a in axes)):
        xa = one_axis[0]
        order = sorted(range(len(agg)), key=lambda i: _sort_key(agg[i]["axes"][xa]))
        xs = [agg[i]["axes"][xa] for i in order]
        numeric = all(isinstance(x, int | float) and not isinstance(x, bool) for x in xs)
        pos = xs if numeric else list(range(len(xs)))
        fig, plot_axes = plt.subplots(len(shown), 1, figsize=(6, 2.2 * len(shown)), sharex=True)
        for ax, m in zip(np.atleast_1d(plot_axes), shown, strict=True):
            ax.errorbar(
                pos,
                [agg[i]["metrics"][m][0] for i in order],
                yerr=[agg[i]["metrics"][m][1] for i in order],
                marker="o",
                # caps only where they can be told apart (64 points: 0.33 -> 0.21 s a plot)
                capsize=3 if len(order) <= CAPPED_POINTS else 0,
            )
            ax.set_ylabel(m, fontsize=7)
        last = np.atleast_1d(plot_axes)[-1]
        last.set_xlabel(xa)
        if not numeric:
            last.set_xticks(pos, [_fmt(x) for x in xs])
        # Fixed margins [in] instead of tight_layout, which measured every tick label
        # again (a third of this plot's time): the labels here are short numbers.
        height = 2.2 * len(shown)
        fig.subplots_adjust(
            left=0.95 / 6,
            right=1 - 0.15 / 6,
            top=1 - 0.25 / height,
            bottom=0.55 / height,
            hspace=0.12,
        )
        _save(fig, folder, "lines.png")
        files.append("lines.png")
    if "case" in layout:
        diffs = paired_differences(cells, "case", "baseline")
        if diffs:
            fig, plot_axes = plt.subplots(
                len(shown), 1, figsize=(6, (0.35 * len(diffs) + 0.9) * len(shown))
            )
            for ax, m in zip(np.atleast_1d(plot_axes), shown, strict=True):
                items = sorted(diffs.items(), key=lambda kv: abs(kv[1][m][0]))
                ax.barh(
                    range(len(items)),
                    [d[m][0] for _, d in items],
                    xerr=[d[m][1] for _, d in items],
                    capsize=3,
                    color=["tab:red" if d[m][0] > 0 else "tab:blue" for _, d in items],
                )
                ax.set_yticks(range(len(items)), [str(k) for k, _ in items], fontsize=7)
                ax.axvline(0.0, color="k", lw=0.8)
                ax.set_title(f"{m}: case - baseline (paired-seed SE)", fontsize=8)
            fig.tight_layout()
            _save(fig, folder, "tornado.png")
            files.append("tornado.png")
    return files


def _save(fig, folder: Path, name: str) -> None:
    """Save ``fig`` as ``folder/name`` (PNG, 100 dpi) atomically, so that a killed report
    leaves the earlier plot as it was; closes the figure. zlib's fastest level: the lines
    plot of six metrics in 0.33 s instead of 0.40 s, its file 18 % larger."""
    import matplotlib.pyplot as plt

    buf = io.BytesIO()
    try:
        fig.savefig(buf, dpi=100, format="png", pil_kwargs={"compress_level": 1})
    finally:
        plt.close(fig)
    atomic_write_bytes(folder / name, buf.getvalue())


def _sort_key(v: Any) -> tuple:
    return (0, v, "") if isinstance(v, int | float) and not isinstance(v, bool) else (1, 0, str(v))


def _safe(name: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "-_." else "_" for ch in name)


def write_report(folder: Path, records: dict[str, dict] | None = None) -> Path:
    """Rebuild ``cells.csv`` (only without ``records``: `workbench sweep` has just
    written it), ``report.md`` and the plots of one sweep folder from its stored cells
    (``records``, by key: cells just written, not read back); returns the report's path.
    """
    from experiments.sweep import write_cells_csv

    folder = Path(folder)
    manifest, stored = _load(folder, records)
    if records is None:
        write_cells_csv(folder, manifest)
    # cells whose simulation diverged are listed, and left out of every mean and plot
    failed = [c for c in stored if "error" in c]
    cells = [c for c in stored if "error" not in c]
    axes = list(manifest["layout"])
    metrics = list(dict.fromkeys(m for rec in cells for m in rec["metrics"]))
    chosen = manifest.get("report_metrics")  # [sweep] report_metrics: shown first
    unknown = [m for m in chosen or [] if m not in metrics] if cells else []
    if chosen:
        metrics = [m for m in chosen if m in metrics] + [m for m in metrics if m not in chosen]
    agg = aggregate(cells, axes)
    files = _plots(folder, manifest, cells, metrics, agg) if cells else []
    n_total = len(manifest["cells"])
    seeds = manifest.get("seeds")
    md = [
        f"# Sweep {manifest['sweep']}",
        "",
        f"Config `{manifest['config']}` (kind `{manifest['kind']}`, content id "
        f"`{manifest['config_id']}`, code version `{manifest['code_version']}`): "
        f"{len(stored)} of {n_total} cells stored"
        + (f"; seeds {seeds} (paired: every cell runs each seed)" if seeds else "")
        + (
            ". Values: mean ± standard error over seeds."
            if seeds and len(seeds) > 1
            else ". One value per cell (no seeds axis): no standard errors."
        )
        + " Every cell: `cells.csv`.",
        "",
    ]
    if len(stored) < n_total:
        md += [f"**Incomplete:** {n_total - len(stored)} cells missing (`--resume`).", ""]
    if unknown:
        md += [f"`sweep.report_metrics` names no stored metric: {', '.join(unknown)}.", ""]
    if failed:
        md += [
            f"**Failed:** {len(failed)} cells diverged (left out below; `error` in `cells.csv`):",
            "",
        ]
        for c in failed[:MAX_TABLE_ROWS]:
            where = ", ".join(f"{a} = {_fmt(c['axes'].get(a))}" for a in axes)
            seed = "" if c["seed"] is None else f", seed {c['seed']}"
            md.append(f"- cell {c['index']} ({where}{seed}): {c['error'].split(';')[0]}")
        md.append("")
    shown = _shown(metrics)
    if agg and shown:
        head = [*axes, "n", *shown]
        md += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
        for g in agg[:MAX_TABLE_ROWS]:
            vals = [
                f"{g['metrics'][m][0]:.5g}" + (f" ± {g['metrics'][m][1]:.2g}" if g["n"] > 1 else "")
                for m in shown
            ]
            md.append(
                "| "
                + " | ".join([*[_fmt(g["axes"].get(a)) for a in axes], str(g["n"]), *vals])
                + " |"
            )
        if len(agg) > MAX_TABLE_ROWS:
            md.append(f"\n({len(agg) - MAX_TABLE_ROWS} more rows in `cells.csv`.)")
        if len(metrics) > len(shown):
            md.append(f"\n{len(shown)} of {len(metrics)} metrics; all in `cells.csv`.")
        md.append("")
    if "case" in manifest["layout"]:
        diffs = paired_differences(cells, "case", "baseline")
        paired = bool(seeds) and len(seeds) > 1
        if diffs:
            md += [
                "Cases against `baseline` (mean paired difference ± paired-seed standard error):"
                if paired
                else "Cases against `baseline` (difference; one value per cell):",
                "",
                "| case | " + " | ".join(shown) + " |",
                "|" + "---|" * (len(shown) + 1),
            ]
            for case, d in diffs.items():
                md.append(
                    f"| {case} | "
                    + " | ".join(
                        f"{d[m][0]:+.4g}" + (f" ± {d[m][1]:.2g}" if paired else "") for m in shown
                    )
                    + " |"
                )
            md.append("")
    if files:
        md += ["Plots: " + ", ".join(f"`{f}`" for f in files), ""]
    path = folder / "report.md"
    atomic_write_text(path, "\n".join(md))
    return path


def report_folder(out: Path) -> list[Path]:
    """``workbench report DIR``: rebuild every sweep folder in ``DIR`` (or ``DIR`` itself
    when it is one). Raises :class:`ConfigError` if there is none."""
    out = Path(out)
    if (out / "sweep.json").is_file():
        return [write_report(out)]
    if not out.is_dir():
        raise ConfigError(f"{out}: no such results folder")
    found = sorted(p.parent for p in out.glob("*/sweep.json"))
    if not found:
        raise ConfigError(f"{out}: holds no sweep results (no */sweep.json)")
    return [write_report(f) for f in found]
