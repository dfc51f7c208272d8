"""Sweeps on Dask: a real LocalCluster of 2 worker processes on loopback gives the
in-process run's ``cells.csv`` (all columns but the wall time), also when one worker
is killed mid-sweep (every cell exactly once), and a scheduler that does not answer
is a clear error within 10 s.

Reference: the in-process run of the same config (the same chunks,
experiments.sweep.plan_chunks).
"""

from __future__ import annotations

import os
import signal
import socket
import time

import pytest

from experiments.cli import main
from experiments.sweep import run_sweep
from tests.test_sweep_resume import BASE, csv_without_wall_time

CONFIG = (
    BASE
    + """[sweep]
name = "dask"
seeds = [0, 1, 2, 3]
seed_key = "road.seeds"
runs_per_chunk = 4
[sweep.grid]
"controllers.sky.i_max_a" = [0.5, 1.0, 1.5, 2.0, 2.5, 3.0]
"road.speed_kmh" = [10.0, 20.0]
"""
)


@pytest.fixture(scope="module")
def cluster():
    from distributed import LocalCluster

    c = LocalCluster(
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        host="127.0.0.1",
        dashboard_address=None,
        silence_logs=50,
    )
    yield c
    c.close()


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    d = tmp_path_factory.mktemp("ref")
    cfg = d / "dask.toml"
    cfg.write_text(CONFIG)
    run_sweep(cfg, d / "out", quiet=True)
    return cfg, csv_without_wall_time(d / "out" / "dask" / "cells.csv")


def test_local_cluster_equals_in_process(cluster, reference, tmp_path):
    cfg, ref = reference
    s = run_sweep(cfg, tmp_path / "out", scheduler=cluster.scheduler_address, quiet=True)
    assert (s.n_cells, s.n_computed) == (48, 48)
    assert csv_without_wall_time(tmp_path / "out" / "dask" / "cells.csv") == ref


def test_killed_worker_every_cell_exactly_once(cluster, reference, tmp_path):
    from distributed import Client

    cfg, ref = reference
    with Client(cluster.scheduler_address, set_as_default=False) as c:
        pids = sorted(c.run(os.getpid).values())
    killed = []

    def kill_one(n_done):
        if not killed:  # after the first chunk, while the other chunks are in flight
            os.kill(pids[0], signal.SIGKILL)
            killed.append(n_done)

    s = run_sweep(
        cfg, tmp_path / "out", scheduler=cluster.scheduler_address, quiet=True, on_chunk=kill_one
    )
    assert killed and killed[0] < 48
    assert (s.n_cells, s.n_computed) == (48, 48)  # each cell written once
    rows = csv_without_wall_time(tmp_path / "out" / "dask" / "cells.csv")
    assert rows == ref
    assert len({r[0] for r in rows[1:]}) == 48


def test_scheduler_that_does_not_answer(tmp_path, capsys):
    cfg = tmp_path / "dask.toml"
    cfg.write_text(CONFIG)
    with socket.socket() as s:  # a loopback port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t0 = time.perf_counter()
    code = main(
        [
            "sweep",
            str(cfg),
            "--out",
            str(tmp_path / "out"),
            "--scheduler",
            f"tcp://127.0.0.1:{port}",
        ]
    )
    assert code == 2 and time.perf_counter() - t0 < 10.0
    err = capsys.readouterr().err
    assert f"--scheduler 'tcp://127.0.0.1:{port}'" in err and "within 8 s" in err
    assert not (tmp_path / "out").exists()
