"""Resume of a sweep killed outright (SIGKILL): no partial cell file, the rerun with
``--resume`` computes only the chunks with missing cells and keeps every stored cell,
and ``cells.csv`` equals an uninterrupted run's (all columns but the wall time).

Reference: an uninterrupted in-process run of the same config (the same chunks: their
cut does not depend on what is stored, experiments.sweep.plan_chunks).
"""

from __future__ import annotations

import csv
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

from experiments.sweep import run_sweep
from tests.conftest import ROOT

# a 1 s quarter-car config with one sky-hook; each sweep test appends its [sweep] table
BASE = """
kind = "quarter_car"
reproduce = false
[road]
class = "B"
duration_s = 1.0
seeds = [0]
[plant]
type = "quarter_car"
[[controllers]]
name = "sky"
type = "skyhook"
"""
CONFIG = (
    BASE
    + """[sweep]
name = "resume"
seeds = [0, 1, 2, 3, 4, 5, 6, 7]
seed_key = "road.seeds"
runs_per_chunk = 2
[sweep.grid]
"controllers.sky.i_max_a" = [0.5, 1.0, 1.5, 2.0, 2.25, 2.5, 2.75, 3.0]
"""
)


def csv_without_wall_time(path: Path) -> list[list[str]]:
    with path.open() as fh:
        rows = list(csv.reader(fh))
    col = rows[0].index("wall_s")
    return [r[:col] + r[col + 1 :] for r in rows]


def test_sigkill_then_resume_equals_uninterrupted(tmp_path):
    cfg = tmp_path / "resume.toml"
    cfg.write_text(CONFIG)
    out = tmp_path / "out"
    cells = out / "resume" / "cells"
    proc = subprocess.Popen(
        [sys.executable, "-m", "experiments.cli", "sweep", str(cfg), "--out", str(out), "--quiet"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 300
        while time.monotonic() < deadline and proc.poll() is None:
            if cells.is_dir() and len(list(cells.glob("*.json"))) >= 8:
                break
            time.sleep(0.002)
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    stored = sorted(cells.glob("*.json"))
    assert 8 <= len(stored) < 64, len(stored)
    before = {}
    for p in stored:  # no partial cell file: each one parses and is complete
        rec = json.loads(p.read_text())
        assert set(rec) == {"index", "key", "axes", "seed", "metrics", "wall_s"}
        assert len(rec["metrics"]) == 6 and p.stem == rec["key"]
        before[p.name] = (p.stat().st_mtime_ns, p.read_bytes())
    assert not (out / "resume" / "cells.csv").exists()

    s = run_sweep(cfg, out, resume=True, quiet=True)
    assert (s.n_cells, s.n_stored, s.n_computed) == (64, len(stored), 64 - len(stored))
    for name, (mtime, data) in before.items():  # stored cells are kept, not rewritten
        p = cells / name
        assert (p.stat().st_mtime_ns, p.read_bytes()) == (mtime, data)
    assert len(list(cells.glob("*.json"))) == 64
    assert not list(cells.glob(".*"))  # no temporary file left

    ref = tmp_path / "ref"
    run_sweep(cfg, ref, quiet=True)
    got = csv_without_wall_time(out / "resume" / "cells.csv")
    assert got == csv_without_wall_time(ref / "resume" / "cells.csv")
    assert len(got) == 65
