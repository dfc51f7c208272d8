"""Fit reports: Table 1-like parameter tables, Table 2-like MAPE tables, loop and residual plots.

Plots are PNG files written with matplotlib's Agg backend.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from identification.data import Dataset
from workbench.paper import TABLE2_MAPE

__all__ = [
    "TABLE2_MAPE",
    "fmt",
    "mape_table_md",
    "param_table_md",
    "plot_loops",
    "plot_residuals",
    "plot_timeseries",
]


def fmt(x: float, digits: int = 5) -> str:
    """Compact number for tables."""
    if x is None:
        return "-"
    x = float(x)
    if math.isnan(x):
        return "nan"
    if math.isinf(x):
        return "inf"
    if x == 0.0:
        return "0"
    if 1e-3 <= abs(x) < 1e6:
        return f"{x:.{digits}g}"
    return f"{x:.{max(digits - 2, 2)}e}"


def param_table_md(
    names: Sequence[str],
    values: Mapping[str, float],
    units: Mapping[str, str],
    *,
    stderr: Mapping[str, float] | None = None,
    reference: Mapping[str, float] | None = None,
    reference_label: str = "true",
    start: Mapping[str, float] | None = None,
    at_bound: Sequence[str] = (),
) -> str:
    """Markdown table: parameter, unit, estimate, standard error, reference and error.

    Parameters in ``at_bound`` converged onto a bound: their standard error is not a
    Gauss-Newton error and is shown as "at bound"."""
    head = ["parameter", "unit"]
    if start is not None:
        head.append("start")
    head += ["estimate", "std. error", "std. error %"]
    if reference is not None:
        head += [reference_label, "error %"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for nm in names:
        v = float(values[nm])
        row = [nm, units.get(nm, "")]
        if start is not None:
            row.append(fmt(start[nm]))
        row.append(fmt(v))
        if nm in at_bound:
            row += ["at bound", "-"]
        elif stderr is not None and nm in stderr:
            se = float(stderr[nm])
            row += [fmt(se, 3), fmt(100.0 * se / abs(v), 3) if v != 0 else "-"]
        else:
            row += ["fixed", "-"]
        if reference is not None:
            ref = float(reference[nm])
            err = 100.0 * (v - ref) / abs(ref) if ref != 0 else float("nan")
            row += [fmt(ref), f"{err:+.3f}"]
        lines.append("| " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"


def mape_table_md(rows: Sequence[Mapping[str, float]]) -> str:
    """Table 2-like MAPE table.

    Each row: ``current_a``, ``frequency_hz``, ``mape`` (vs noisy data, %),
    ``mape_clean`` (vs noise-free force, %), ``nrmse`` (%), ``fit_percent``.
    """
    head = (
        "| current (A) | frequency (Hz) | MAPE vs data % | MAPE vs noise-free % | "
        "NRMSE % | Table 2 F-x | Table 2 F-v |"
    )
    lines = [head, "|---|---|---|---|---|---|---|"]
    for r in rows:
        t2 = TABLE2_MAPE.get((float(r["current_a"]), float(r["frequency_hz"])), (None, None))
        lines.append(
            f"| {r['current_a']:g} | {r['frequency_hz']:g} | {r['mape']:.4f} | "
            f"{r['mape_clean']:.4f} | {r['nrmse']:.4f} | {fmt(t2[0], 4)} | {fmt(t2[1], 4)} |"
        )
    return "\n".join(lines) + "\n"


def plot_loops(
    datasets: Sequence[Dataset],
    predictions: Mapping[str, np.ndarray],
    path: Path,
    *,
    cycle: Mapping[str, slice] | None = None,
    title: str = "",
) -> None:
    """Figure 6-like loops: force-displacement and force-velocity, model over data.

    One row per stroke frequency (``meta['frequency_hz']``), one colour per current.
    """
    freqs = sorted({float(d.meta["frequency_hz"]) for d in datasets})
    fig, axes = plt.subplots(len(freqs), 2, figsize=(11, 4.2 * len(freqs)), squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    currents = sorted({float(d.meta["current_a"]) for d in datasets})
    for d in datasets:
        i = freqs.index(float(d.meta["frequency_hz"]))
        col = colours[currents.index(float(d.meta["current_a"])) % len(colours)]
        sl = cycle[d.name] if cycle is not None else slice(None)
        yh = predictions[d.name]
        for j, (xs, xl) in enumerate(((d.x * 1e3, "displacement (mm)"), (d.v, "velocity (m/s)"))):
            ax = axes[i, j]
            ax.plot(xs[sl], d.force[sl] / 1e3, ".", ms=1.5, color=col, alpha=0.5)
            ax.plot(
                xs[sl], yh[sl] / 1e3, "-", lw=1.2, color=col, label=f"{d.meta['current_a']:g} A"
            )
            ax.set_xlabel(xl)
            ax.set_ylabel("force (kN)")
            ax.set_title(f"{freqs[i]:g} Hz, 30 mm: dots data, lines model")
            ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="upper left", fontsize=8)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_residuals(
    datasets: Sequence[Dataset],
    predictions: Mapping[str, np.ndarray],
    path: Path,
    *,
    column: str = "force",
    unit: str = "N",
    title: str = "",
) -> None:
    """Residual (data - model) against time for each dataset, plus their histogram."""
    fig, axes = plt.subplots(1, 2, figsize=(12, 4), gridspec_kw={"width_ratios": [3, 1]})
    for d in datasets:
        e = getattr(d, column) - predictions[d.name]
        axes[0].plot(d.t, e, lw=0.5, label=d.name)
        axes[1].hist(e, bins=80, histtype="step", density=True)
    axes[0].set_xlabel("time (s)")
    axes[0].set_ylabel(f"residual ({unit})")
    axes[1].set_xlabel(f"residual ({unit})")
    if len(datasets) <= 8:
        axes[0].legend(fontsize=7, ncol=2)
    for ax in axes:
        ax.grid(True, alpha=0.3)
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_timeseries(
    t: np.ndarray,
    series: Mapping[str, np.ndarray],
    path: Path,
    *,
    ylabel: str,
    window: tuple[float, float] | None = None,
    title: str = "",
) -> None:
    """Overlay of named signals over time (optionally a time window)."""
    fig, ax = plt.subplots(figsize=(12, 4))
    sl = slice(None) if window is None else (t >= window[0]) & (t <= window[1])
    for name, y in series.items():
        ax.plot(t[sl], np.asarray(y)[sl], lw=0.8, label=name)
    ax.set_xlabel("time (s)")
    ax.set_ylabel(ylabel)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
