"""Results folders written atomically, and the output contract.

Each experiment writes ``DIR/<experiment>/metrics.json`` (controller name ->
metric name -> SI value; identification kinds: ``params.json`` as well), PNG
plots, and a markdown block that ``DIR/report.md`` collects.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["ExperimentResult", "atomic_write_text", "commit_dir", "staging_dir", "write_json"]


@dataclass
class ExperimentResult:
    """What a runner hands back: its name, a report block and its metrics."""

    name: str
    report_md: str
    metrics: dict[str, Any] = field(default_factory=dict)


def _jsonable(obj: Any) -> Any:
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return obj.tolist()
    if isinstance(obj, np.generic):
        return obj.item()
    if hasattr(obj, "shape") and getattr(obj, "shape", None) == ():
        return float(obj)
    return obj


def atomic_write_text(path: Path, text: str) -> None:
    """Write to a temporary name in the same folder, then rename over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: Path, obj: Any) -> None:
    """Atomic JSON write with numpy/JAX scalars converted."""
    atomic_write_text(path, json.dumps(_jsonable(obj), indent=2, sort_keys=False) + "\n")


def staging_dir(parent: Path, name: str) -> Path:
    """A fresh hidden folder in ``parent`` to build ``name`` in."""
    parent.mkdir(parents=True, exist_ok=True)
    return Path(tempfile.mkdtemp(prefix=f".{name}.partial-", dir=parent))


def commit_dir(staging: Path, final: Path) -> None:
    """Move a finished staging folder to ``final``, replacing an older result."""
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(staging, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staging, final)
