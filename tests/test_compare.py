"""experiments.compare: two results folders compared metric by metric."""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest

from experiments.compare import (
    CompareError,
    CompareReport,
    Difference,
    add_compare_command,
    compare_results,
    flatten_metrics,
    format_report,
    load_results,
    run_compare,
)

ROOT = Path(__file__).resolve().parents[1]

BASE = {
    "table3": {
        "passive": {"rms_acc": 1.25, "max_travel": 0.031, "settled": True},
        "skyhook": {"rms_acc": 0.875, "max_travel": 0.027, "settled": True},
    },
    "estimation": {
        "smooth": {"ekf": {"rmse_v": 0.012, "note": "ok"}, "ukf": {"rmse_v": 0.011, "note": None}},
        "rough": {"ekf": {"rmse_v": 0.034, "note": "ok"}, "ukf": {"rmse_v": 0.029, "note": None}},
    },
    "spectra": {"passive": {"psd": [1.0, 0.5, 0.25], "nan_metric": math.nan}},
}
N_BASE = 6 + 8 + 4


def write_results(folder: Path, experiments: dict) -> Path:
    """``folder/<experiment>/metrics.json`` for each entry, plus files the comparison ignores."""
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "report.md").write_text("# report\n")
    for name, metrics in experiments.items():
        (folder / name).mkdir(exist_ok=True)
        (folder / name / "metrics.json").write_text(json.dumps(metrics, indent=2) + "\n")
        (folder / name / "plot.png").write_bytes(b"\x89PNG\r\n\x1a\n")
    return folder


def changed(**edits) -> dict:
    """A deep copy of BASE with ``exp__ctrl__metric=value`` edits applied."""
    data = json.loads(json.dumps(BASE))
    for path, value in edits.items():
        *keys, last = path.split("__")
        node = data
        for k in keys:
            node = node[k]
        node[last] = value
    return data


def cli(argv: list[str]) -> argparse.Namespace:
    ap = argparse.ArgumentParser(prog="workbench")
    sub = ap.add_subparsers(dest="command", required=True)
    add_compare_command(sub)
    return ap.parse_args(argv)


def test_flatten_metrics_paths():
    flat = flatten_metrics({"c": {"m": 1, "l": [1.0, [2.0, 3.0]], "e": [], "n": None}}, "exp")
    assert flat == {
        "exp/c/m": 1,
        "exp/c/l[0]": 1.0,
        "exp/c/l[1][0]": 2.0,
        "exp/c/l[1][1]": 3.0,
        "exp/c/e": [],
        "exp/c/n": None,
    }
    assert flatten_metrics({"a": {"b": 2}}) == {"a/b": 2}
    with pytest.raises(CompareError, match="same path"):
        flatten_metrics({"a/b": 1, "a": {"b": 2}})


def test_load_results_ignores_other_files_and_hidden_folders(tmp_path):
    folder = write_results(tmp_path / "r", {"exp": {"c": {"m": 1.5}}})
    (folder / ".exp.partial-123").mkdir()
    (folder / ".exp.partial-123" / "metrics.json").write_text('{"c": {"m": 9.0}}')
    (folder / "notes").mkdir()
    assert load_results(folder) == {"exp/c/m": 1.5}


def test_load_results_single_experiment_folder(tmp_path):
    folder = write_results(tmp_path / "r", {"exp": {"c": {"m": 1.5}}})
    assert load_results(folder / "exp") == {"exp/c/m": 1.5}
    (folder / "exp" / "inner").mkdir()
    (folder / "exp" / "inner" / "metrics.json").write_text("{}")
    with pytest.raises(CompareError, match=r"holds both metrics\.json"):
        load_results(folder / "exp")


def test_identical_folders(tmp_path, capsys):
    a = write_results(tmp_path / "a", BASE)
    b = write_results(tmp_path / "b", BASE)
    rep = compare_results(a, b)
    assert rep.differences == []
    assert rep.n_compared == N_BASE
    assert rep.max_rel == 0.0
    assert rep.max_rel_path is not None

    args = cli(["compare", str(a), str(b)])
    assert args.func is run_compare
    assert (args.rtol, args.atol) == (1e-9, 0.0)
    assert args.func(args) == 0
    out = capsys.readouterr().out
    assert f"A: {a}" in out and f"B: {b}" in out
    assert f"{N_BASE} metrics compared" in out
    assert "no differences beyond tolerance" in out


def test_tiny_change_within_rtol_reports_max_rel(tmp_path, capsys):
    a = write_results(tmp_path / "a", BASE)
    b = write_results(tmp_path / "b", changed(table3__skyhook__rms_acc=0.875 * (1 + 1e-12)))
    rep = compare_results(a, b, rtol=1e-9)
    assert rep.differences == []
    assert rep.n_compared == N_BASE
    assert rep.max_rel == pytest.approx(1e-12, rel=1e-3)
    assert rep.max_rel_path == "table3/skyhook/rms_acc"

    assert run_compare(cli(["compare", str(a), str(b)])) == 0
    out = capsys.readouterr().out
    assert "largest relative difference: 1.0e-12 at table3/skyhook/rms_acc" in out


def test_change_beyond_rtol_is_one_difference(tmp_path, capsys):
    new = 0.875 * (1 + 1e-6)
    a = write_results(tmp_path / "a", BASE)
    b = write_results(tmp_path / "b", changed(table3__skyhook__rms_acc=new))
    rep = compare_results(a, b)
    assert len(rep.differences) == 1
    d = rep.differences[0]
    assert (d.path, d.a, d.b, d.kind) == ("table3/skyhook/rms_acc", 0.875, new, "changed")
    assert d.rel == pytest.approx(1e-6 / (1 + 1e-6), rel=1e-6)
    assert rep.max_rel == d.rel

    # the same change passes a looser tolerance, relative or absolute
    assert compare_results(a, b, rtol=1e-5).differences == []
    assert compare_results(a, b, rtol=0.0, atol=1e-6).differences == []

    args = cli(["compare", str(a), str(b)])
    assert args.func(args) == 1
    out = capsys.readouterr().out
    assert "1 difference beyond tolerance" in out
    assert f"table3/skyhook/rms_acc: 0.875 -> {new!r} (rel 1.0e-6)" in out

    assert run_compare(cli(["compare", str(a), str(b), "--rtol", "1e-5"])) == 0


def test_metric_only_in_one_side(tmp_path):
    data_b = changed()
    del data_b["table3"]["passive"]["max_travel"]
    data_b["table3"]["skyhook"]["peak_force"] = 812.0
    a = write_results(tmp_path / "a", BASE)
    b = write_results(tmp_path / "b", data_b)
    rep = compare_results(a, b)
    assert rep.n_compared == N_BASE + 1
    assert rep.differences == [
        Difference("table3/passive/max_travel", 0.031, None, math.inf, "only_in_a"),
        Difference("table3/skyhook/peak_force", None, 812.0, math.inf, "only_in_b"),
    ]
    text = format_report(rep, a, b)
    assert "table3/passive/max_travel: 0.031 -> missing (only in A)" in text
    assert "table3/skyhook/peak_force: missing -> 812.0 (only in B)" in text


def test_experiment_folder_only_in_one_side(tmp_path):
    a = write_results(tmp_path / "a", BASE)
    b = write_results(tmp_path / "b", {k: v for k, v in BASE.items() if k != "spectra"})
    rep = compare_results(a, b)
    assert rep.n_compared == N_BASE
    assert [d.path for d in rep.differences] == [
        "spectra/passive/nan_metric",
        "spectra/passive/psd[0]",
        "spectra/passive/psd[1]",
        "spectra/passive/psd[2]",
    ]
    assert {d.kind for d in rep.differences} == {"only_in_a"}
    assert all(d.b is None for d in rep.differences)

    back = compare_results(b, a)
    assert {d.kind for d in back.differences} == {"only_in_b"}


def test_nested_case_levels(tmp_path):
    a = write_results(tmp_path / "a", BASE)
    b = write_results(tmp_path / "b", changed(estimation__rough__ukf__rmse_v=0.030))
    rep = compare_results(a, b)
    assert [(d.path, d.a, d.b) for d in rep.differences] == [
        ("estimation/rough/ukf/rmse_v", 0.029, 0.030)
    ]
    assert rep.differences[0].rel == pytest.approx(0.001 / 0.030, rel=1e-9)


def test_lists_compared_item_by_item_and_sorted_numerically(tmp_path):
    a = write_results(tmp_path / "a", {"e": {"c": {"psd": [float(i) for i in range(12)]}}})
    psd_b = [float(i) for i in range(12)]
    psd_b[2] = 2.5
    psd_b[10] = 11.0
    b = write_results(tmp_path / "b", {"e": {"c": {"psd": [*psd_b, 12.0]}}})
    rep = compare_results(a, b)
    assert rep.n_compared == 13
    assert [(d.path, d.kind) for d in rep.differences] == [
        ("e/c/psd[2]", "changed"),
        ("e/c/psd[10]", "changed"),
        ("e/c/psd[12]", "only_in_b"),
    ]
    assert rep.max_rel == pytest.approx(0.5 / 2.5, rel=1e-12)
    assert rep.max_rel_path == "e/c/psd[2]"


def test_nan_and_infinities(tmp_path):
    a = write_results(tmp_path / "a", {"e": {"c": {"n": math.nan, "i": math.inf, "j": -math.inf}}})
    b = write_results(tmp_path / "b", {"e": {"c": {"n": math.nan, "i": math.inf, "j": -math.inf}}})
    rep = compare_results(a, b)
    assert rep.differences == []
    assert rep.max_rel == 0.0

    c = write_results(tmp_path / "c", {"e": {"c": {"n": 1.0, "i": -math.inf, "j": -math.inf}}})
    rep = compare_results(a, c)
    assert [(d.path, d.kind, d.rel) for d in rep.differences] == [
        ("e/c/i", "changed", math.inf),
        ("e/c/n", "changed", math.inf),
    ]
    assert math.isnan(rep.differences[1].a)


def test_zero_ints_and_floats(tmp_path):
    a = write_results(tmp_path / "a", {"e": {"c": {"z": 0.0, "n": 3, "k": 0.0}}})
    b = write_results(tmp_path / "b", {"e": {"c": {"z": -0.0, "n": 3.0, "k": 1e-300}}})
    rep = compare_results(a, b, atol=1e-12)
    assert rep.differences == []
    assert rep.max_rel == 1.0
    assert rep.max_rel_path == "e/c/k"
    rep = compare_results(a, b)
    assert [(d.path, d.rel) for d in rep.differences] == [("e/c/k", 1.0)]


def test_strings_booleans_and_types(tmp_path, capsys):
    a = write_results(tmp_path / "a", BASE)
    b = write_results(
        tmp_path / "b",
        changed(
            estimation__smooth__ekf__note="diverged",
            table3__passive__settled=False,
            table3__skyhook__settled=1,
            estimation__smooth__ukf__note=0.0,
        ),
    )
    rep = compare_results(a, b, rtol=0.5)
    assert [(d.path, d.a, d.b, d.kind) for d in rep.differences] == [
        ("estimation/smooth/ekf/note", "ok", "diverged", "changed"),
        ("estimation/smooth/ukf/note", None, 0.0, "type"),
        ("table3/passive/settled", True, False, "changed"),
        ("table3/skyhook/settled", True, 1, "type"),
    ]
    assert all(d.rel == math.inf for d in rep.differences)
    assert rep.max_rel == 0.0

    assert run_compare(cli(["compare", str(a), str(b)])) == 1
    out = capsys.readouterr().out
    assert 'estimation/smooth/ekf/note: "ok" -> "diverged"\n' in out
    assert "estimation/smooth/ukf/note: null -> 0.0 (type null -> number)" in out
    assert "table3/passive/settled: true -> false\n" in out
    assert "table3/skyhook/settled: true -> 1 (type bool -> number)" in out


def test_two_experiment_folders_with_different_names(tmp_path):
    a = write_results(tmp_path / "a", {"table3": BASE["table3"]})
    b = write_results(tmp_path / "b", {"table3_rerun": changed()["table3"]})
    b_exp = b / "table3_rerun"
    (b_exp / "metrics.json").write_text(json.dumps(changed(table3__passive__rms_acc=1.5)["table3"]))
    rep = compare_results(a / "table3", b_exp)
    assert rep.n_compared == 6
    assert [(d.path, d.a, d.b) for d in rep.differences] == [("table3/passive/rms_acc", 1.25, 1.5)]
    # as results folders the experiments do not match
    assert {d.kind for d in compare_results(a, b).differences} == {"only_in_a", "only_in_b"}


def test_format_report_limit():
    diffs = [Difference(f"e/c/m{i:02d}", 1.0, 2.0, 0.5, "changed") for i in range(7)]
    rep = CompareReport(diffs, 10, 0.5, "e/c/m00")
    text = format_report(rep, Path("A"), Path("B"), limit=3)
    lines = text.splitlines()
    assert lines[:5] == [
        "A: A",
        "B: B",
        "10 metrics compared (rtol 1e-09, atol 0)",
        "largest relative difference: 5.0e-1 at e/c/m00",
        "7 differences beyond tolerance:",
    ]
    assert lines[5:] == [
        "  e/c/m00: 1.0 -> 2.0 (rel 5.0e-1)",
        "  e/c/m01: 1.0 -> 2.0 (rel 5.0e-1)",
        "  e/c/m02: 1.0 -> 2.0 (rel 5.0e-1)",
        "... and 4 more",
    ]
    assert (
        format_report(rep, Path("A"), Path("B"), limit=7).splitlines()[-1].startswith("  e/c/m06")
    )
    empty = CompareReport([], 0, 0.0, None)
    assert "none (no metric is a number on both sides)" in format_report(empty, "A", "B")
    with pytest.raises(ValueError, match="limit must be >= 0"):
        format_report(rep, Path("A"), Path("B"), limit=-1)


def test_missing_and_non_folder_inputs(tmp_path):
    a = write_results(tmp_path / "a", BASE)
    missing = tmp_path / "nope"
    with pytest.raises(CompareError, match=rf"{missing}: no such folder"):
        compare_results(a, missing)
    with pytest.raises(CompareError, match=r"report\.md: not a folder"):
        load_results(a / "report.md")
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "report.md").write_text("")
    with pytest.raises(CompareError, match=rf"{empty}: no metrics\.json found"):
        compare_results(empty, a)
    args = cli(["compare", str(a), str(missing)])
    with pytest.raises(CompareError, match="no such folder"):
        args.func(args)


def test_bad_files(tmp_path):
    a = write_results(tmp_path / "a", BASE)
    bad = a / "table3" / "metrics.json"
    bad.write_text('{\n  "passive": {"rms_acc": 1.25,}\n}\n')
    with pytest.raises(CompareError) as err:
        load_results(a)
    msg = str(err.value)
    assert msg.startswith(f"{bad}: not valid JSON at line 2, column 31: ")
    assert "Expecting property name" in msg

    bad.write_bytes(b'{"passive": {"note": "\xff"}}')
    with pytest.raises(CompareError, match=r"table3/metrics\.json: not valid UTF-8"):
        load_results(a)

    bad.write_text("[1.0, 2.0]")
    with pytest.raises(CompareError, match="expected a JSON object at the top level, got list"):
        load_results(a)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--rtol=-1e-3"], "--rtol must be a finite number >= 0, got -0.001"),
        (["--atol", "nan"], "--atol must be a finite number >= 0, got nan"),
        (["--rtol", "inf"], "--rtol must be a finite number >= 0, got inf"),
    ],
)
def test_bad_tolerances_cli(tmp_path, argv, message):
    a = write_results(tmp_path / "a", BASE)
    args = cli(["compare", str(a), str(a), *argv])
    with pytest.raises(CompareError) as err:
        args.func(args)
    assert str(err.value) == message


def test_bad_tolerances_api(tmp_path):
    a = write_results(tmp_path / "a", BASE)
    with pytest.raises(CompareError, match=r"^rtol must be a finite number >= 0, got -1\.0$"):
        compare_results(a, a, rtol=-1.0)
    with pytest.raises(CompareError, match=r"^atol must be"):
        compare_results(a, a, atol=math.inf)
    with pytest.raises(CompareError, match=r"^atol must be"):
        compare_results(a, a, atol=True)


def test_help_texts_name_defaults(capsys):
    with pytest.raises(SystemExit):
        cli(["compare", "--help"])
    out = " ".join(capsys.readouterr().out.split())
    assert "relative tolerance, finite and >= 0 (default: 1e-09)" in out
    assert "absolute tolerance" in out and "(default: 0)" in out


def test_import_is_standard_library_only():
    code = (
        "import sys, experiments.compare; "
        "bad = sorted(m for m in ('jax', 'numpy', 'workbench') if m in sys.modules); "
        "print(bad); sys.exit(1 if bad else 0)"
    )
    res = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=False
    )
    assert res.returncode == 0, res.stdout + res.stderr
