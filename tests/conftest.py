"""Test configuration: 64-bit JAX, fixed keys, one shared tolerance helper."""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

# One persistent compilation cache for the whole run, set before JAX starts so that
# the xdist workers and the CLI subprocesses the tests start inherit it: many tests
# compile the same closed loops (in other processes, under other jit wrappers), and a
# program found in the cache is the same executable, so no number changes. A fresh
# folder per run unless the user gives JAX_COMPILATION_CACHE_DIR; the process that made
# it removes it at the end (xdist's controller, or the single pytest process).
_OWN_CACHE = None
if not os.environ.get("JAX_COMPILATION_CACHE_DIR"):
    _OWN_CACHE = tempfile.mkdtemp(prefix="workbench-tests-jax-cache-")
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _OWN_CACHE
    # every program, however quick to compile (the default keeps only those over 1 s)
    os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = Path(os.environ.get("WORKBENCH_SHARED_DATA", ROOT.parent / "shared" / "data"))


def run_python(*lines: str) -> str:
    """Stdout of a fresh Python process running ``lines`` from the repository root (for
    what must not leak between tests: imported modules, JAX's global config)."""
    import subprocess
    import sys

    return subprocess.run(
        [sys.executable, "-c", "\n".join(lines)],
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    ).stdout


def assert_allclose(actual, desired, *, rtol: float = 1e-7, atol: float = 0.0, err_msg: str = ""):
    """The one tolerance check used across the suite (numpy semantics, arrays or scalars)."""
    np.testing.assert_allclose(
        np.asarray(actual), np.asarray(desired), rtol=rtol, atol=atol, err_msg=err_msg
    )


def tuning_central_differences(problem, u, scale: float, roads, h: float = 1e-5) -> np.ndarray:
    """Central differences of a ``design.tuning.ClosedLoopProblem``'s smooth objective
    (mean over ``roads``) in the optimiser's coordinates ``u``, step ``h``."""
    fd = []
    for i in range(len(u)):
        e = np.zeros(len(u))
        e[i] = h
        up = problem.smooth_values(u + e, scale, roads).mean()
        dn = problem.smooth_values(u - e, scale, roads).mean()
        fd.append((up - dn) / (2 * h))
    return np.array(fd)


BACKEND_COMPILE_EVENT = "/jax/core/compile/backend_compile_duration"  # jax.monitoring event


@contextlib.contextmanager
def backend_compiles():
    """The names of the functions XLA compiles (or finds in the persistent cache) inside
    the block, in order: a list filled while the block runs."""
    names: list[str] = []

    def listener(event, duration, **kw):
        if event == BACKEND_COMPILE_EVENT:
            names.append(kw.get("fun_name", ""))

    jax.monitoring.register_event_duration_secs_listener(listener)
    try:
        yield names
    finally:
        jax.monitoring.unregister_event_duration_listener(listener)


def pytest_unconfigure(config):
    if _OWN_CACHE is not None:
        shutil.rmtree(_OWN_CACHE, ignore_errors=True)


@pytest.fixture
def key():
    """Fixed PRNG key; tests that need several split it."""
    return jax.random.PRNGKey(20240611)


@pytest.fixture
def shared_data() -> Path:
    """The read-only third-party data folder (skips when it is absent)."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"third-party data folder {SHARED_DATA} not found")
    return SHARED_DATA


def edited_config(source: Path, dest_dir: Path, edits) -> Path:
    """A copy of the config ``source`` in ``dest_dir`` with each ``(old, new)`` text
    replacement applied; every ``old`` must occur (a test must not silently miss)."""
    text = source.read_text()
    for old, new in edits:
        assert old in text, old
        text = text.replace(old, new)
    path = dest_dir / source.name
    path.write_text(text)
    return path


def assert_config_rejected(path: Path, out_dir: Path, fragments) -> None:
    """Running the config at ``path`` raises a ``ConfigError`` whose message names the
    file and holds every fragment, and leaves no results folder behind."""
    from experiments.cli import run_config
    from experiments.config import ConfigError

    with pytest.raises(ConfigError) as exc:
        run_config(path, out_dir)
    msg = str(exc.value)
    assert str(path) in msg
    for frag in fragments:
        assert frag in msg, (frag, msg)
    assert not out_dir.exists()
