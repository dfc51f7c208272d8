"""Compare two results folders metric by metric: ``compare A B [--rtol RTOL] [--atol ATOL]``.

A results folder holds one sub-folder per experiment, each with a
``metrics.json`` (``DIR/<experiment>/metrics.json``); every other file (PNG
plots, ``report.md``, ``params.json``) is ignored, and so are hidden
sub-folders (names starting with ``.``, such as the staging folders a run
leaves behind when interrupted). Each file is flattened into leaves keyed by
``experiment/key/key/...``, list items as ``[i]``, and the leaves of the two
sides are matched by path.

Only the standard library is imported, so the command starts fast.
"""

from __future__ import annotations

import argparse
import json
import math
import re
from dataclasses import dataclass
from pathlib import Path

__all__ = [
    "CompareError",
    "CompareReport",
    "Difference",
    "add_compare_command",
    "compare_results",
    "flatten_metrics",
    "format_report",
    "load_results",
    "run_compare",
]

METRICS_FILE = "metrics.json"
KINDS = ("changed", "only_in_a", "only_in_b", "type")


class CompareError(ValueError):
    """Bad input to a comparison; the message names the folder, file or option."""


@dataclass(frozen=True)
class Difference:
    """One leaf that differs between the two sides.

    Attributes
    ----------
    path : str
        Leaf path, ``experiment/controller/metric`` (list items as ``[i]``).
    a, b : object
        The value on each side; ``None`` where the leaf is missing on that side
        (``kind`` tells a missing leaf from a JSON ``null``).
    rel : float
        ``|a - b| / max(|a|, |b|)`` for two numbers (dimensionless; 0 when both
        are 0); ``inf`` when one side is missing, the types differ, two
        non-numeric values differ, or one number is NaN or infinite and the
        other is not the same.
    kind : str
        ``"changed"``, ``"only_in_a"``, ``"only_in_b"`` or ``"type"``.
    """

    path: str
    a: object
    b: object
    rel: float
    kind: str


@dataclass(frozen=True)
class CompareReport:
    """Outcome of :func:`compare_results`.

    Attributes
    ----------
    differences : list of Difference
        Leaves beyond tolerance, sorted by path (list indices numerically).
    n_compared : int
        Number of distinct leaf paths on either side.
    max_rel : float
        Largest relative difference over the leaves that are numbers on both
        sides, within tolerance or not (dimensionless); 0 when there are none.
    max_rel_path : str or None
        Path where ``max_rel`` occurs (the first in path order on a tie);
        ``None`` when no leaf is a number on both sides.
    rtol, atol : float
        Tolerances the comparison used (``atol`` in the metrics' own units).
    """

    differences: list[Difference]
    n_compared: int
    max_rel: float
    max_rel_path: str | None
    rtol: float = 1e-9
    atol: float = 0.0


def _is_number(x: object) -> bool:
    return isinstance(x, int | float) and not isinstance(x, bool)


def _type_name(x: object) -> str:
    if x is None:
        return "null"
    if isinstance(x, bool):
        return "bool"
    if _is_number(x):
        return "number"
    return type(x).__name__


def flatten_metrics(obj: object, prefix: str = "") -> dict[str, object]:
    """Flatten nested JSON data into ``{path: leaf}``.

    Parameters
    ----------
    obj : object
        Parsed JSON: dicts, lists, numbers, strings, booleans, ``None``.
    prefix : str
        Path of ``obj`` itself; dict keys are appended as ``prefix/key`` (just
        ``key`` when ``prefix`` is empty), list items as ``prefix[i]``.

    Returns
    -------
    dict of str to object
        One entry per leaf in document order. An empty dict or list is a leaf
        of its own, so its presence is still compared.

    Raises
    ------
    CompareError
        If two leaves end up with the same path (a key that itself contains
        ``/`` or ``[i]`` and clashes with a nested one).
    """
    out: dict[str, object] = {}

    def walk(node: object, path: str) -> None:
        if isinstance(node, dict) and node:
            for k, v in node.items():
                walk(v, f"{path}/{k}" if path else str(k))
        elif isinstance(node, list | tuple) and node:
            for i, v in enumerate(node):
                walk(v, f"{path}[{i}]")
        else:
            if path in out:
                raise CompareError(f"{path}: two leaves flatten to the same path")
            out[path] = node

    walk(obj, prefix)
    return out


def _read_metrics(path: Path) -> dict:
    try:
        raw = path.read_bytes()
    except OSError as exc:
        raise CompareError(f"{path}: cannot read: {exc.strerror or exc}") from exc
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise CompareError(f"{path}: not valid UTF-8 (byte offset {exc.start})") from exc
    try:
        data = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CompareError(
            f"{path}: not valid JSON at line {exc.lineno}, column {exc.colno}: {exc.msg}"
        ) from exc
    if not isinstance(data, dict):
        raise CompareError(
            f"{path}: expected a JSON object at the top level, got {_type_name(data)}"
        )
    return data


def _load(folder: Path) -> tuple[dict[str, object], bool]:
    folder = Path(folder)
    if not folder.exists():
        raise CompareError(f"{folder}: no such folder")
    if not folder.is_dir():
        raise CompareError(f"{folder}: not a folder")
    own = folder / METRICS_FILE
    subs = sorted(
        p
        for p in folder.glob(f"*/{METRICS_FILE}")
        if not p.parent.name.startswith(".") and p.is_file()
    )
    if own.is_file():
        if subs:
            raise CompareError(
                f"{folder}: holds both {METRICS_FILE} and experiment folders with one "
                f"({subs[0].parent.name}/{METRICS_FILE}); pass either a results folder or "
                "one experiment folder"
            )
        return flatten_metrics(_read_metrics(own), folder.resolve().name), True
    if not subs:
        raise CompareError(
            f"{folder}: no {METRICS_FILE} found (expected {folder}/<experiment>/{METRICS_FILE})"
        )
    leaves: dict[str, object] = {}
    for p in subs:
        leaves.update(flatten_metrics(_read_metrics(p), p.parent.name))
    return leaves, False


def load_results(folder: Path) -> dict[str, object]:
    """Read every experiment's ``metrics.json`` in a results folder, flattened.

    Parameters
    ----------
    folder : Path
        A results folder (``folder/<experiment>/metrics.json``; hidden
        sub-folders are skipped), or one experiment folder holding
        ``metrics.json`` itself, whose experiment name is then the folder's
        name.

    Returns
    -------
    dict of str to object
        Leaves keyed ``experiment/...`` (see :func:`flatten_metrics`).

    Raises
    ------
    CompareError
        If ``folder`` does not exist, is not a folder, holds no ``metrics.json``
        (or holds one itself as well as experiment folders with one), or a file
        is unreadable, not UTF-8, not JSON (the message gives line and column)
        or not a JSON object.
    """
    return _load(folder)[0]


def _check_tolerance(name: str, value: object) -> float:
    if not _is_number(value) or not math.isfinite(value) or value < 0:
        raise CompareError(f"{name} must be a finite number >= 0, got {value!r}")
    return float(value)


def _as_float(x: int | float) -> float:
    try:
        return float(x)
    except OverflowError:
        return math.inf if x > 0 else -math.inf


def _compare_numbers(a: int | float, b: int | float, rtol: float, atol: float):
    """``(rel, differs)`` for two numbers."""
    if isinstance(a, int) and isinstance(b, int) and a == b:
        return 0.0, False
    fa, fb = _as_float(a), _as_float(b)
    if math.isnan(fa) or math.isnan(fb):
        same = math.isnan(fa) and math.isnan(fb)
        return (0.0, False) if same else (math.inf, True)
    if math.isinf(fa) or math.isinf(fb):
        return (0.0, False) if fa == fb else (math.inf, True)
    diff = abs(fa - fb)
    scale = max(abs(fa), abs(fb))
    rel = 0.0 if scale == 0.0 else diff / scale
    return rel, diff > atol + rtol * scale


def _path_key(path: str) -> tuple:
    parts = re.split(r"\[(\d+)\]", path)
    return tuple((1, int(p), "") if i % 2 else (0, 0, p) for i, p in enumerate(parts))


def compare_results(a: Path, b: Path, rtol: float = 1e-9, atol: float = 0.0) -> CompareReport:
    """Compare two results folders leaf by leaf.

    Two numbers differ when ``|a - b| > atol + rtol * max(|a|, |b|)``; NaN
    equals NaN and an infinity equals the same infinity; integers and floats
    compare as numbers. Strings, booleans and ``null`` must be equal exactly,
    and a boolean never equals a number. When ``a`` and ``b`` are both single
    experiment folders they are compared with each other whatever their names,
    and paths carry the name of ``a``.

    Parameters
    ----------
    a, b : Path
        The two folders (see :func:`load_results`).
    rtol : float
        Relative tolerance (dimensionless), finite and >= 0.
    atol : float
        Absolute tolerance, in the metrics' own SI units, finite and >= 0.

    Returns
    -------
    CompareReport
        The differences beyond tolerance sorted by path, the number of leaves
        compared and the largest relative difference seen.

    Raises
    ------
    CompareError
        For a bad folder or file (see :func:`load_results`), or a tolerance
        that is negative, not finite or not a number.
    """
    rtol = _check_tolerance("rtol", rtol)
    atol = _check_tolerance("atol", atol)
    la, single_a = _load(a)
    lb, single_b = _load(b)
    if single_a and single_b:
        name_a, name_b = Path(a).resolve().name, Path(b).resolve().name
        if name_a != name_b:
            lb = {name_a + k[len(name_b) :]: v for k, v in lb.items()}
    diffs: list[Difference] = []
    max_rel, max_rel_path = 0.0, None
    paths = sorted(la.keys() | lb.keys(), key=_path_key)
    for path in paths:
        if path not in lb:
            diffs.append(Difference(path, la[path], None, math.inf, "only_in_a"))
            continue
        if path not in la:
            diffs.append(Difference(path, None, lb[path], math.inf, "only_in_b"))
            continue
        va, vb = la[path], lb[path]
        if _is_number(va) and _is_number(vb):
            rel, differs = _compare_numbers(va, vb, rtol, atol)
            if max_rel_path is None or rel > max_rel:
                max_rel, max_rel_path = rel, path
            if differs:
                diffs.append(Difference(path, va, vb, rel, "changed"))
        elif _type_name(va) != _type_name(vb):
            diffs.append(Difference(path, va, vb, math.inf, "type"))
        elif va != vb:
            diffs.append(Difference(path, va, vb, math.inf, "changed"))
    return CompareReport(diffs, len(paths), max_rel, max_rel_path, rtol, atol)


def _fmt_value(x: object) -> str:
    try:
        return json.dumps(x)
    except (TypeError, ValueError):
        return repr(x)


def _fmt_rel(x: float) -> str:
    if x == 0.0:
        return "0"
    if not math.isfinite(x):
        return str(x)
    return re.sub(r"e([+-])0*(\d)", r"e\1\2", f"{x:.1e}").replace("e+", "e")


def format_report(report: CompareReport, a: Path, b: Path, limit: int = 50) -> str:
    """Human-readable text of a comparison.

    Parameters
    ----------
    report : CompareReport
        From :func:`compare_results`.
    a, b : Path
        The two folders compared, shown in the header.
    limit : int
        Most difference lines shown (>= 0); the rest are counted in a final
        ``... and N more`` line.

    Returns
    -------
    str
        Header (the two folders, tolerances, metrics compared, largest
        relative difference and where), then one line per difference,
        ``path: a -> b (rel 1.2e-3)``; no trailing newline.
    """
    if limit < 0:
        raise ValueError(f"limit must be >= 0, got {limit!r}")
    n = len(report.differences)
    if report.max_rel_path is None:
        largest = "largest relative difference: none (no metric is a number on both sides)"
    else:
        largest = (
            f"largest relative difference: {_fmt_rel(report.max_rel)} at {report.max_rel_path}"
        )
    verdict = (
        "no differences beyond tolerance"
        if n == 0
        else f"{n} difference{'s' if n != 1 else ''} beyond tolerance:"
    )
    lines = [
        f"A: {a}",
        f"B: {b}",
        f"{report.n_compared} metrics compared (rtol {report.rtol:g}, atol {report.atol:g})",
        largest,
        verdict,
    ]
    for d in report.differences[:limit]:
        if d.kind == "only_in_a":
            lines.append(f"  {d.path}: {_fmt_value(d.a)} -> missing (only in A)")
        elif d.kind == "only_in_b":
            lines.append(f"  {d.path}: missing -> {_fmt_value(d.b)} (only in B)")
        elif d.kind == "type":
            lines.append(
                f"  {d.path}: {_fmt_value(d.a)} -> {_fmt_value(d.b)} "
                f"(type {_type_name(d.a)} -> {_type_name(d.b)})"
            )
        elif _is_number(d.a):
            lines.append(
                f"  {d.path}: {_fmt_value(d.a)} -> {_fmt_value(d.b)} (rel {_fmt_rel(d.rel)})"
            )
        else:
            lines.append(f"  {d.path}: {_fmt_value(d.a)} -> {_fmt_value(d.b)}")
    if n > limit:
        lines.append(f"... and {n - limit} more")
    return "\n".join(lines)


def run_compare(args: argparse.Namespace) -> int:
    """Print the comparison of ``args.a`` and ``args.b``.

    Returns
    -------
    int
        0 when no metric differs beyond tolerance, 1 when some do.

    Raises
    ------
    CompareError
        For a bad folder or file, or ``--rtol`` / ``--atol`` not finite or
        negative.
    """
    rtol = _check_tolerance("--rtol", args.rtol)
    atol = _check_tolerance("--atol", args.atol)
    report = compare_results(Path(args.a), Path(args.b), rtol=rtol, atol=atol)
    print(format_report(report, args.a, args.b))
    return 1 if report.differences else 0


def add_compare_command(subparsers: argparse._SubParsersAction) -> None:
    """Add the ``compare A B [--rtol RTOL] [--atol ATOL]`` sub-command (``func=run_compare``)."""
    p = subparsers.add_parser(
        "compare",
        help="compare two results folders metric by metric",
        description=(
            "Compare the metrics.json of every experiment in two results folders (or two "
            "experiment folders). Two numbers differ when |a-b| > atol + rtol*max(|a|,|b|); "
            "strings, booleans and null must match exactly. Exit status 0: no differences "
            "beyond tolerance; 1: differences; 2: bad input."
        ),
    )
    p.add_argument(
        "a", type=Path, metavar="A", help="reference results folder (DIR/<experiment>/metrics.json)"
    )
    p.add_argument("b", type=Path, metavar="B", help="results folder compared with A")
    p.add_argument(
        "--rtol",
        type=float,
        default=1e-9,
        help="relative tolerance, finite and >= 0 (default: %(default)g)",
    )
    p.add_argument(
        "--atol",
        type=float,
        default=0.0,
        help="absolute tolerance in the metrics' SI units, finite and >= 0 (default: %(default)g)",
    )
    p.set_defaults(func=run_compare)
