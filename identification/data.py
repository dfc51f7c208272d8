"""Identification data: one record of time, displacement, velocity, current/voltage, force.

Every :class:`Dataset` holds SI units (s, m, m/s, A, V, N); loaders convert on
load. The same type carries damper test-rig records (inputs ``x``, ``v``,
``current`` or ``voltage``; output ``force``) and the Bouc-Wen benchmark (input
``force`` ``u`` [N], output displacement ``x`` = ``y`` [m]).
"""

from __future__ import annotations

import csv
import math
import re
import zipfile
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import scipy.io

__all__ = [
    "COLUMNS",
    "SI_UNITS",
    "UNIT_FACTORS",
    "DataError",
    "Dataset",
    "load_boucwen_estimation",
    "load_boucwen_test",
    "load_csv",
    "load_dataset",
    "load_dyke",
    "load_mat",
    "load_npz",
    "save_npz",
]

COLUMNS = ("x", "v", "current", "voltage", "force")
SI_UNITS = {"t": "s", "x": "m", "v": "m/s", "current": "A", "voltage": "V", "force": "N"}

# Factor that turns a value in the named unit into SI, grouped by the SI unit it maps to.
UNIT_FACTORS: dict[str, dict[str, float]] = {
    "s": {"s": 1.0, "ms": 1e-3},
    "m": {"m": 1.0, "cm": 1e-2, "mm": 1e-3, "in": 0.0254},
    "m/s": {"m/s": 1.0, "cm/s": 1e-2, "mm/s": 1e-3, "in/s": 0.0254},
    "A": {"A": 1.0, "mA": 1e-3},
    "V": {"V": 1.0, "mV": 1e-3},
    "N": {"N": 1.0, "kN": 1e3, "lbf": 4.4482216152605},
}

# Relative disagreement allowed between ``fs`` and the mean step of ``t``, and the
# largest deviation of any time stamp from the uniform grid, in samples. Stored
# time vectors are often rounded (the Dyke files to 0.1 ms = 0.3 samples).
FS_RTOL = 1e-3
GRID_ATOL_SAMPLES = 0.5


class DataError(ValueError):
    """Identification data is malformed; the message names the record and the column."""


def unit_factor(column: str, unit: str) -> float:
    """Factor that converts ``column`` given in ``unit`` to SI."""
    si = SI_UNITS[column]
    table = UNIT_FACTORS[si]
    if unit not in table:
        raise DataError(
            f"unit {unit!r} for column {column!r} is not known; allowed: {', '.join(table)}"
        )
    return table[unit]


@dataclass(frozen=True, eq=False)
class Dataset:
    """One uniformly sampled record in SI units.

    Attributes
    ----------
    t : ndarray
        Time [s], strictly increasing and uniform within half a sample.
    x, v : ndarray or None
        Displacement [m] and velocity [m/s].
    current, voltage : ndarray or None
        Coil current [A] or command voltage [V].
    force : ndarray or None
        Force [N] (damper output, or the benchmark's input ``u``).
    fs : float or None
        Sampling rate [Hz]; derived from ``t`` when omitted, checked against it otherwise.
    name : str
        Label used in error messages and reports.
    meta : dict
        Free-form description (protocol frequency, current level, noise-free force...).
    """

    t: np.ndarray
    x: np.ndarray | None = None
    v: np.ndarray | None = None
    current: np.ndarray | None = None
    voltage: np.ndarray | None = None
    force: np.ndarray | None = None
    fs: float | None = None
    name: str = "data"
    meta: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        where = f"dataset {self.name!r}"
        t = self._as_column("t", self.t)
        if t.size < 2:
            raise DataError(f"{where}: column 't' needs at least 2 samples, got {t.size}")
        object.__setattr__(self, "t", t)
        n = t.size
        for col in COLUMNS:
            val = getattr(self, col)
            if val is None:
                continue
            arr = self._as_column(col, val)
            if arr.size != n:
                raise DataError(
                    f"{where}: column {col!r} has {arr.size} samples but 't' has {n}; "
                    "all columns must have the same length"
                )
            object.__setattr__(self, col, arr)
        steps = np.diff(t)
        if np.any(steps <= 0.0):
            k = int(np.argmax(steps <= 0.0))
            raise DataError(
                f"{where}: column 't' must be strictly increasing; t[{k}] = {t[k]!r} and "
                f"t[{k + 1}] = {t[k + 1]!r}"
            )
        fs_t = (n - 1) / (t[-1] - t[0])
        if self.fs is None:
            fs = fs_t
        else:
            fs = float(self.fs)
            if not (math.isfinite(fs) and fs > 0.0):
                raise DataError(f"{where}: fs = {self.fs!r} Hz must be a finite number > 0")
            if abs(fs_t - fs) > FS_RTOL * fs:
                raise DataError(
                    f"{where}: fs = {fs:g} Hz disagrees with the time vector, whose mean step "
                    f"gives {fs_t:g} Hz (allowed relative difference {FS_RTOL:g})"
                )
        dev = np.abs(t - (t[0] + np.arange(n) / fs)) * fs
        if np.max(dev) > GRID_ATOL_SAMPLES:
            k = int(np.argmax(dev))
            raise DataError(
                f"{where}: time vector is not uniformly sampled at {fs:g} Hz: t[{k}] = {t[k]!r} "
                f"is {dev[k]:.3g} samples off the grid (allowed {GRID_ATOL_SAMPLES})"
            )
        object.__setattr__(self, "fs", float(fs))
        object.__setattr__(self, "meta", dict(self.meta))

    def _as_column(self, col: str, val: Any) -> np.ndarray:
        where = f"dataset {self.name!r}"
        try:
            arr = np.asarray(val, dtype=float)
        except (TypeError, ValueError) as exc:
            raise DataError(f"{where}: column {col!r} is not numeric: {exc}") from exc
        arr = np.squeeze(arr) if arr.ndim > 1 and max(arr.shape) == arr.size else arr
        if arr.ndim != 1:
            raise DataError(f"{where}: column {col!r} must be 1-D, got shape {arr.shape}")
        bad = ~np.isfinite(arr)
        if np.any(bad):
            k = int(np.argmax(bad))
            raise DataError(
                f"{where}: column {col!r} has {int(bad.sum())} non-finite value(s) (NaN or inf); "
                f"first at index {k}: {arr[k]!r}"
            )
        return np.array(arr, dtype=float)  # a private copy

    @property
    def n(self) -> int:
        """Number of samples."""
        return int(self.t.size)

    @property
    def dt(self) -> float:
        """Sampling period [s]."""
        return 1.0 / float(self.fs)

    @property
    def columns(self) -> tuple[str, ...]:
        """Columns present besides ``t``."""
        return tuple(c for c in COLUMNS if getattr(self, c) is not None)

    @property
    def units(self) -> dict[str, str]:
        """SI unit of every column present."""
        return {c: SI_UNITS[c] for c in ("t", *self.columns)}

    def require(self, columns: tuple[str, ...], who: str) -> None:
        """Raise :class:`DataError` unless every column in ``columns`` is present."""
        missing = [c for c in columns if getattr(self, c) is None]
        if missing:
            need = ", ".join(f"{c!r} [{SI_UNITS[c]}]" for c in missing)
            raise DataError(
                f"{who} needs column(s) {need}, which dataset {self.name!r} lacks; it has: "
                f"{', '.join(('t', *self.columns))}"
            )

    def column(self, name: str) -> np.ndarray:
        """A column by name (raises :class:`DataError` if absent)."""
        if name != "t" and name not in COLUMNS:
            raise DataError(f"unknown column {name!r}; allowed: t, {', '.join(COLUMNS)}")
        self.require((name,) if name != "t" else (), f"column lookup {name!r}")
        return getattr(self, name)

    def slice(self, start: int, stop: int | None = None, *, name: str | None = None) -> Dataset:
        """Samples ``start:stop`` as a new dataset."""
        cols = {c: getattr(self, c)[start:stop] for c in self.columns}
        return Dataset(
            t=self.t[start:stop],
            fs=self.fs,
            name=name or self.name,
            meta=self.meta,
            **cols,
        )

    def with_columns(self, **cols: np.ndarray | None) -> Dataset:
        """A copy with some columns replaced or added (validated)."""
        return replace(self, **cols)


def _resolve_units(units: Mapping[str, str] | None) -> dict[str, str]:
    units = dict(units or {})
    for col in units:
        if col not in SI_UNITS:
            raise DataError(
                f"units given for unknown column {col!r}; allowed: {', '.join(SI_UNITS)}"
            )
    return units


def _build(
    raw: Mapping[str, np.ndarray],
    columns: Mapping[str, str],
    units: Mapping[str, str],
    fs: float | None,
    name: str,
    source: str,
) -> Dataset:
    data: dict[str, np.ndarray] = {}
    for col, key in columns.items():
        if col not in SI_UNITS:
            raise DataError(
                f"{source}: unknown column {col!r} in the column map; allowed: "
                f"{', '.join(SI_UNITS)}"
            )
        if key not in raw:
            raise DataError(
                f"{source}: no array {key!r} for column {col!r}; the file holds: "
                f"{', '.join(sorted(raw))}"
            )
        arr = np.asarray(raw[key], dtype=float).squeeze()
        data[col] = arr * unit_factor(col, units.get(col, SI_UNITS[col]))
    if not data:
        raise DataError(
            f"{source}: no column of the dataset found; the file has: "
            f"{', '.join(sorted(raw)) or 'nothing'}; allowed names: {', '.join(SI_UNITS)} "
            "(units in brackets in a CSV header, such as 'x [mm]')"
        )
    if "t" not in data:
        if fs is None:
            raise DataError(
                f"{source}: no time column 't' and no sampling rate fs given; the file has: "
                f"{', '.join(sorted(raw))}; allowed names: {', '.join(SI_UNITS)}"
            )
        n = max((a.size for a in data.values()), default=0)
        data["t"] = np.arange(n) / float(fs)
    return Dataset(fs=fs, name=name, meta={"source": source}, **data)


def _existing(path: str | Path) -> Path:
    path = Path(path)
    if not path.is_file():
        raise DataError(f"{path}: data file not found")
    return path


def load_npz(
    path: str | Path,
    columns: Mapping[str, str] | None = None,
    units: Mapping[str, str] | None = None,
    *,
    fs: float | None = None,
    name: str | None = None,
) -> Dataset:
    """Load an ``.npz`` file.

    Parameters
    ----------
    columns
        Dataset column -> array key in the file (default: every key named like a column).
    units
        Dataset column -> unit of the stored values (default SI), e.g. ``{"x": "cm"}``.
    fs
        Sampling rate [Hz]; taken from a scalar ``fs`` array in the file when omitted.
    """
    path = _existing(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            raw = {k: np.asarray(npz[k]) for k in npz.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, zlib.error) as exc:
        raise DataError(f"{path}: not a readable .npz file (truncated or corrupt?): {exc}") from exc
    if not isinstance(raw, dict):  # pragma: no cover - np.load of a plain .npy
        raise DataError(f"{path}: not an .npz archive")
    if columns is None:
        columns = {c: c for c in SI_UNITS if c in raw}
    if fs is None and "fs" in raw and np.asarray(raw["fs"]).size == 1:
        fs = float(raw["fs"])
    return _build(raw, columns, _resolve_units(units), fs, name or path.stem, str(path))


def load_mat(
    path: str | Path,
    columns: Mapping[str, str] | None = None,
    units: Mapping[str, str] | None = None,
    *,
    fs: float | None = None,
    name: str | None = None,
) -> Dataset:
    """Load a MATLAB ``.mat`` file (arguments as :func:`load_npz`)."""
    path = _existing(path)
    try:
        mat = scipy.io.loadmat(path)
    except (OSError, ValueError, TypeError, EOFError, zlib.error) as exc:
        raise DataError(f"{path}: not a readable .mat file (truncated or corrupt?): {exc}") from exc
    raw = {k: np.asarray(v) for k, v in mat.items() if not k.startswith("__")}
    if columns is None:
        columns = {c: c for c in SI_UNITS if c in raw}
    if fs is None and "fs" in raw and raw["fs"].size == 1:
        fs = float(raw["fs"].squeeze())
    return _build(raw, columns, _resolve_units(units), fs, name or path.stem, str(path))


_HEADER_UNIT = re.compile(r"^\s*([^\[\]]+?)\s*\[\s*([^\[\]]+?)\s*\]\s*$")


def _is_float(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def load_csv(
    path: str | Path,
    columns: Mapping[str, str] | None = None,
    units: Mapping[str, str] | None = None,
    *,
    fs: float | None = None,
    name: str | None = None,
    delimiter: str = ",",
) -> Dataset:
    """Load a CSV file with one header row.

    Header names may carry their unit in brackets (``x [mm]``); explicit
    ``units`` take precedence. Other arguments as :func:`load_npz`.
    """
    path = _existing(path)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh, delimiter=delimiter))
    except UnicodeDecodeError as exc:
        raise DataError(
            f"{path}: not UTF-8 text (byte {exc.object[exc.start]:#04x} at offset {exc.start})"
        ) from exc
    except (OSError, csv.Error) as exc:
        raise DataError(f"{path}: cannot be read as CSV: {exc}") from exc
    if len(rows) < 2:
        raise DataError(f"{path}: a CSV needs a header row and at least one data row")
    header = rows[0]
    names, header_units = [], {}
    for h in header:
        m = _HEADER_UNIT.match(h)
        key = m.group(1) if m else h.strip()
        names.append(key)
        if m:
            header_units[key] = m.group(2)
    table_rows = []
    for line, r in enumerate(rows[1:], start=2):  # line 1 is the header
        if not r:
            continue
        if len(r) != len(names):
            raise DataError(
                f"{path}: row {line} has {len(r)} fields; the header has {len(names)} "
                f"({', '.join(names)})"
            )
        try:
            table_rows.append([float(c) for c in r])
        except ValueError:
            col = next(i for i, c in enumerate(r) if not _is_float(c))
            raise DataError(
                f"{path}: row {line}, column {names[col]!r}: {r[col]!r} is not a number"
            ) from None
    if not table_rows:
        raise DataError(f"{path}: a CSV needs a header row and at least one data row")
    table = np.array(table_rows, dtype=float)
    raw = {k: table[:, i] for i, k in enumerate(names)}
    if columns is None:
        columns = {c: c for c in SI_UNITS if c in raw}
    merged = {col: header_units[key] for col, key in columns.items() if key in header_units}
    merged.update(units or {})
    return _build(raw, columns, _resolve_units(merged), fs, name or path.stem, str(path))


def load_dataset(
    path: str | Path,
    columns: Mapping[str, str] | None = None,
    units: Mapping[str, str] | None = None,
    *,
    fs: float | None = None,
    name: str | None = None,
) -> Dataset:
    """Load ``.npz``, ``.mat`` or ``.csv`` by extension."""
    path = Path(path)
    loaders = {".npz": load_npz, ".mat": load_mat, ".csv": load_csv}
    loader = loaders.get(path.suffix.lower())
    if loader is None:
        raise DataError(f"{path}: unknown data format {path.suffix!r}; allowed: .npz, .mat, .csv")
    return loader(path, columns, units, fs=fs, name=name)


def save_npz(ds: Dataset, path: str | Path) -> None:
    """Write a dataset (SI units, with ``fs``) to ``.npz``."""
    cols = {c: getattr(ds, c) for c in ds.columns}
    np.savez(Path(path), t=ds.t, fs=np.float64(ds.fs), **cols)


# Dyke (NEES-2012-1158): D [cm], V [cm/s], Y [V] command voltage, F [N].
DYKE_COLUMNS = {"t": "t", "x": "D", "v": "V", "voltage": "Y", "force": "F"}
DYKE_UNITS = {"t": "s", "x": "cm", "v": "cm/s", "voltage": "V", "force": "N"}


def load_dyke(path: str | Path, *, name: str | None = None) -> Dataset:
    """Load one of the Dyke MR-damper records (cm, cm/s converted to m, m/s)."""
    return load_npz(path, DYKE_COLUMNS, DYKE_UNITS, name=name)


def load_boucwen_estimation(folder: str | Path) -> Dataset:
    """The Bouc-Wen benchmark's estimation record: ``force`` = input u [N], ``x`` = y [m]."""
    path = Path(folder) / "dynonet_train_multisine.npz"
    return load_npz(path, {"force": "u", "x": "y"}, name="boucwen_estimation")


def load_boucwen_test(folder: str | Path, which: str) -> Dataset:
    """A Bouc-Wen benchmark test record, ``which`` in ``("multisine", "sinesweep")``.

    Only for evaluation: the benchmark protocol forbids using them in estimation.
    """
    if which not in ("multisine", "sinesweep"):
        raise DataError(f"benchmark test set {which!r} is not known; allowed: multisine, sinesweep")
    folder = Path(folder)
    fs = 750.0
    u = load_mat(folder / f"uval_{which}.mat", {"force": f"uval_{which}"}, fs=fs)
    y = load_mat(folder / f"yval_{which}.mat", {"x": f"yval_{which}"}, fs=fs)
    if u.n != y.n:
        raise DataError(f"benchmark test {which}: u has {u.n} samples but y has {y.n}")
    return Dataset(
        t=u.t, force=u.force, x=y.x, fs=fs, name=f"boucwen_test_{which}", meta={"source": which}
    )
