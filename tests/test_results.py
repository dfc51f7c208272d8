"""Results folders: no run loses or overwrites results it did not produce (issue 10, item 1)."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from experiments.cli import main, parse_config, run_configs
from experiments.config import ConfigError, RunError
from experiments.registry import load_kinds

load_kinds()
ROOT = Path(__file__).resolve().parents[1]

CONFIG = """
kind = "quarter_car"
title = "{title}"
order = {order}
{name}
[road]
duration_s = 0.5
seeds = [0]
[[controllers]]
name = "sky-hook"
type = "skyhook"
{extra}
"""


def write(folder: Path, stem: str, *, title="t", order=100, name=None, extra="") -> Path:
    p = folder / f"{stem}.toml"
    line = "" if name is None else f"name = {json.dumps(name)}"  # a TOML basic string
    p.write_text(textwrap.dedent(CONFIG.format(title=title, order=order, name=line, extra=extra)))
    return p


def sections(report: str) -> list[str]:
    return [ln.split()[3] for ln in report.splitlines() if ln.startswith("<!-- workbench: begin")]


@pytest.mark.parametrize("name", ["", ".", "..", "../x", ".hidden", "a/b", "a\\b", "-x", "a b"])
def test_names_are_plain_folder_names(tmp_path, name):
    path = write(tmp_path, "case", name=name)
    with pytest.raises(ConfigError) as info:
        parse_config(path)
    msg = str(info.value)
    assert str(path) in msg and f"key 'name' = {name!r} is not allowed" in msg


def test_repeated_names_are_refused_before_anything_runs(tmp_path):
    a = write(tmp_path, "a", name="same")
    b = write(tmp_path, "b", name="same")
    out = tmp_path / "results"
    with pytest.raises(
        ConfigError, match=r"b\.toml: key 'name' = 'same' is also the name of .*a\.toml"
    ):
        run_configs([a, b], out, report_title="r")
    assert not out.exists()


def test_a_run_keeps_the_other_sections_and_replaces_its_own(tmp_path):
    out = tmp_path / "results"
    run_configs([write(tmp_path, "b", title="B first", order=20)], out, report_title="Mine")
    run_configs([write(tmp_path, "a", title="A first", order=10)], out, report_title="Other")
    report = (out / "report.md").read_text()
    assert report.startswith("# Mine\n")  # a run keeps the folder's title
    assert sections(report) == ["a", "b"]  # in (order, name) order
    run_configs([write(tmp_path, "a", title="A again", order=10)], out, report_title="x")
    report = (out / "report.md").read_text()
    assert sections(report) == ["a", "b"]
    assert "## A again" in report and "## A first" not in report and "## B first" in report
    assert sorted(p.name for p in out.iterdir()) == ["a", "b", "report.md"]


def test_text_of_an_older_report_is_kept(tmp_path):
    out = tmp_path / "results"
    out.mkdir()
    (out / "report.md").write_text("# Reproduction of the seed paper\n\n## Table 3\n\nold text\n")
    run_configs([write(tmp_path, "a", title="A")], out, report_title="x")
    report = (out / "report.md").read_text()
    assert report.startswith("# Reproduction of the seed paper\n\n## Table 3\n\nold text\n")
    assert sections(report) == ["a"] and "## A" in report


def test_a_failing_config_keeps_the_finished_experiments_and_is_named(tmp_path, capsys):
    good = write(tmp_path, "good", title="Good", order=1)
    bad = write(tmp_path, "bad", order=2).read_text()
    bad_path = tmp_path / "bad.toml"
    # a road far rougher than ISO class H (tests/test_config.py, ROUGH): the run diverges
    rough = bad.replace("[road]\n", "[road]\ngd_m3 = 100.0\n").replace("= 0.5", "= 5.0")
    bad_path.write_text(rough)
    out = tmp_path / "results"
    with pytest.raises(RunError, match=f"{bad_path}: experiment 'bad': controller 'sky-hook'"):
        run_configs([good, bad_path], out, report_title="r")
    err = capsys.readouterr().err
    assert f"bad: failed ({bad_path}); kept: good" in err
    assert (out / "good" / "metrics.json").exists() and not (out / "bad").exists()
    assert sections((out / "report.md").read_text()) == ["good"]
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_concurrent_runs_into_one_folder(tmp_path):
    """Three processes run into one folder at once: every folder and every section
    arrives, once, and nothing is left half-written."""
    out = tmp_path / "results"
    code = "import sys; from experiments.cli import main; sys.exit(main(sys.argv[1:]))"
    paths = [write(tmp_path, f"run{i}", title=f"Run {i}", order=i) for i in range(3)]
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", code, "run", str(p), "--out", str(out)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        for p in paths
    ]
    for proc in procs:
        _, err = proc.communicate(timeout=600)
        assert proc.returncode == 0, err
    report = (out / "report.md").read_text()
    assert sections(report) == ["run0", "run1", "run2"]
    assert sorted(p.name for p in out.iterdir()) == ["report.md", "run0", "run1", "run2"]
    for i in range(3):
        assert (out / f"run{i}" / "metrics.json").exists()
        assert report.count(f"## Run {i}\n") == 1


def test_cli_run_into_a_reproduction_keeps_its_sections(tmp_path):
    out = tmp_path / "results"
    folder = tmp_path / "configs"
    folder.mkdir()
    write(folder, "x", title="X", order=1)
    write(folder, "y", title="Y", order=2)
    assert main(["reproduce", "--experiments", str(folder), "--out", str(out)]) == 0
    assert main(["run", str(write(tmp_path, "z", title="Z", order=3)), "--out", str(out)]) == 0
    report = (out / "report.md").read_text()
    assert report.startswith("# Reproduction of the seed paper\n")
    assert sections(report) == ["x", "y", "z"]


RACE = """
import sys, time
from pathlib import Path
from experiments.results import merge_report, results_lock
folder, k = Path(sys.argv[1]), int(sys.argv[2])
locked, start = sys.argv[3] == "1", float(sys.argv[4])
while time.time() < start:
    pass
for j in range(5):
    if locked:
        with results_lock(folder):
            merge_report(folder / "report.md", "r", [(f"s{k}", k, f"## {k} {j}")])
    else:
        merge_report(folder / "report.md", "r", [(f"s{k}", k, f"## {k} {j}")])
"""


def _race(folder: Path, locked: bool, n: int = 6) -> str:
    """``n`` processes that start together, each merging its own section five times."""
    start = time.time() + 2.0  # all interpreters are up by then
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", RACE, str(folder), str(k), "1" if locked else "0", str(start)],
            cwd=ROOT,
        )
        for k in range(n)
    ]
    assert all(p.wait(60) == 0 for p in procs)
    return (folder / "report.md").read_text()


def test_report_updates_under_the_lock_lose_nothing(tmp_path):
    """Six processes merge their sections at the same moment: under
    :func:`results_lock` every last update survives. (Without the lock the
    read-merge-write updates overwrite each other: ``_race(..., locked=False)``
    loses sections on most tries.)"""
    text = _race(tmp_path, locked=True)
    assert sections(text) == [f"s{k}" for k in range(6)]
    assert all(f"## {k} 4\n" in text for k in range(6))


# -- clean-up, determinism and permissions (issue 10, item 5) ---------------------------


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_leftovers_of_killed_runs_are_removed_and_live_ones_kept(tmp_path, capsys):
    out = tmp_path / "results"
    out.mkdir()
    dead = out / f".old.partial-{_dead_pid()}-abc123"
    live = out / f".other.partial-{os.getppid()}-def456"  # pytest's parent: still running
    legacy = out / ".older.partial-k2j4h5g6"  # an older version's name: no process id
    for d in (dead, live, legacy):
        d.mkdir()
        (d / "metrics.json").write_text("{}")
    run_configs([write(tmp_path, "case")], out, report_title="r")
    err = capsys.readouterr().err
    assert not dead.exists() and f"removed {dead}, left by a run that was killed" in err
    assert live.exists() and legacy.exists()
    assert f"note: {legacy} looks left by an interrupted run" in err
    assert (out / "case" / "metrics.json").is_file()


# A `workbench run` whose quarter-car runner first sleeps for two minutes: the test can
# signal it while it is surely inside the run (its staging folder exists), with no race
# against a run that finishes first. Ctrl-C's handler is set as a shell would leave it:
# test runners (pytest-xdist's workers) may start their children with SIGINT ignored.
SLOW_RUN = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)
import experiments.quarter_car as qc
real = qc.run_study
def slow(*args, **kwargs):
    time.sleep(120)
    return real(*args, **kwargs)
qc.run_study = slow
from experiments.cli import main
sys.exit(main(sys.argv[1:]))
"""


def _start_slow_run(tmp_path: Path, out: Path) -> subprocess.Popen:
    cfg = write(tmp_path, "slow")
    proc = subprocess.Popen(
        [sys.executable, "-c", SLOW_RUN, "run", str(cfg), "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    deadline = time.monotonic() + 120
    while not (out.is_dir() and any(p.name.startswith(".slow.partial-") for p in out.iterdir())):
        assert proc.poll() is None and time.monotonic() < deadline
        time.sleep(0.05)
    return proc


def test_a_run_killed_with_sigkill_is_cleaned_up_by_the_next(tmp_path):
    out = tmp_path / "results"
    proc = _start_slow_run(tmp_path, out)
    proc.send_signal(signal.SIGKILL)
    proc.communicate(timeout=60)
    left = [p for p in out.iterdir() if p.name.startswith(".slow.partial-")]
    assert left and f"partial-{proc.pid}-" in left[0].name
    run_configs([write(tmp_path, "case")], out, report_title="r")
    assert not [p for p in out.iterdir() if p.name.startswith(".")]


def test_ctrl_c_exits_130_without_a_traceback_and_leaves_nothing_half_written(tmp_path):
    out = tmp_path / "results"
    run_configs([write(tmp_path, "done")], out, report_title="r")
    before = (out / "done" / "metrics.json").read_bytes()
    proc = _start_slow_run(tmp_path, out)
    proc.send_signal(signal.SIGINT)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "Traceback" not in err and "workbench: interrupted" in err
    assert not [p for p in out.iterdir() if p.name.startswith(".")]
    assert not (out / "slow").exists()
    assert (out / "done" / "metrics.json").read_bytes() == before


def test_metrics_are_byte_identical_across_runs_and_times_apart(tmp_path):
    a, b = tmp_path / "a", tmp_path / "b"
    cfg = write(tmp_path, "case")
    run_configs([cfg], a, report_title="r")
    run_configs([cfg], b, report_title="r")
    assert (a / "case" / "metrics.json").read_bytes() == (b / "case" / "metrics.json").read_bytes()
    timing = json.loads((a / "case" / "timing.json").read_text())
    assert set(timing) == {"run_s"} and timing["run_s"] > 0


def test_results_follow_the_umask(tmp_path):
    old = os.umask(0o027)
    try:
        run_configs([write(tmp_path, "case")], tmp_path / "results", report_title="r")
    finally:
        os.umask(old)
    out = tmp_path / "results"
    assert stat.S_IMODE((out / "report.md").stat().st_mode) == 0o640
    assert stat.S_IMODE((out / "case").stat().st_mode) == 0o750
    for f in (out / "case").iterdir():
        assert stat.S_IMODE(f.stat().st_mode) == 0o640, f.name
