"""Results folders written atomically, and the output contract.

Each experiment writes ``DIR/<experiment>/metrics.json`` (controller name ->
metric name -> SI value; identification kinds: ``params.json`` as well), PNG
plots, and a markdown block that ``DIR/report.md`` collects.

``report.md`` holds one marked section per experiment (:func:`merge_report`): a run
adds or replaces its own sections and keeps every other one, and text of the file
that is not in a marked section (a report written by an older version) is kept
after the title. Commits into one folder and the report update hold an exclusive
lock on the folder (:func:`results_lock`), so concurrent runs cannot interleave.
"""

from __future__ import annotations

import contextlib
import fcntl
import itertools
import json
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "OUT_HELP",
    "ExperimentResult",
    "atomic_write_bytes",
    "atomic_write_text",
    "clean_leftovers",
    "commit_dir",
    "merge_report",
    "results_lock",
    "staging_dir",
    "write_json",
]


# The command line's --out option, the same for every command that writes results.
OUT_HELP = (
    "results folder (default: results/ in the current folder); the run adds or replaces "
    "its own experiment folders and report.md sections and keeps everything else"
)


@dataclass
class ExperimentResult:
    """What a runner hands back: its name, a report block, its metrics and timings.

    ``metrics`` (written to ``metrics.json``) depend only on the config and the seeds, so
    two runs give identical files; wall-clock times [s] go to ``timing`` (written to
    ``timing.json`` with the experiment's total ``run_s``).
    """

    name: str
    report_md: str
    metrics: dict[str, Any] = field(default_factory=dict)
    timing: dict[str, float] = field(default_factory=dict)


def _umask() -> int:
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def _apply_umask(path: Path, mode: int) -> None:
    """``tempfile`` creates private files (0600) and folders (0700); results get the
    permissions any other file of the user gets."""
    os.chmod(path, mode & ~_umask())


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


_TMP_NUMBERS = itertools.count()
_NEW_FILE = os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_BINARY", 0)


def atomic_write_text(path: Path, text: str) -> None:
    """:func:`atomic_write_bytes` of ``text`` in UTF-8."""
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_bytes(path: Path, data: bytes) -> None:
    """Write to a temporary name in the same folder, then rename over ``path``.

    The temporary file ``.NAME.PID-N`` is created exclusively with mode 0666, which the
    umask reduces as for any other file of the user (a sweep writes thousands of cell
    files, so this avoids ``tempfile``'s private file and the ``chmod`` after it). The
    folder is made when it is missing.
    """
    folder, name = os.path.split(os.fspath(path))
    pid = os.getpid()
    while True:
        tmp = os.path.join(folder, f".{name}.{pid}-{next(_TMP_NUMBERS)}")
        try:
            fd = os.open(tmp, _NEW_FILE, 0o666)
            break
        except FileExistsError:  # a leftover of an earlier process with this id
            continue
        except FileNotFoundError:
            if not folder or os.path.isdir(folder):
                raise
            os.makedirs(folder, exist_ok=True)
    try:
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(fd, view) :]
        finally:
            os.close(fd)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def write_json(path: Path, obj: Any, *, indent: int | None = 2) -> None:
    """Atomic JSON write with numpy/JAX scalars converted (``indent=None``: one line)."""
    atomic_write_text(path, json.dumps(_jsonable(obj), indent=indent, sort_keys=False) + "\n")


def staging_dir(parent: Path, name: str) -> Path:
    """A fresh hidden folder ``.NAME.partial-PID-XXXX`` in ``parent`` to build ``name`` in
    (the process id lets a later run tell a leftover from a folder still being written)."""
    parent.mkdir(parents=True, exist_ok=True)
    stage = Path(tempfile.mkdtemp(prefix=f".{name}.partial-{os.getpid()}-", dir=parent))
    _apply_umask(stage, 0o777)
    return stage


_LEFTOVER = re.compile(r"^\..+\.(?:partial|old)-(?P<pid>\d+)(?:-.*)?$")
_LEGACY_PARTIAL = re.compile(r"^\..+\.partial-[^-]*$")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # another user's process
        return True
    return True


def clean_leftovers(folder: Path) -> tuple[list[str], list[str]]:
    """Remove the staging folders that killed runs left in ``folder``.

    A ``.NAME.partial-PID-*`` or ``.NAME.old-PID`` folder whose process ``PID`` no longer
    runs is removed; one of a process that still runs is kept (it may be writing). A
    staging folder without a process id (an older version's) is only reported.
    Returns ``(removed, reported)`` folder names.
    """
    removed, reported = [], []
    if not folder.is_dir():
        return removed, reported
    for entry in sorted(folder.iterdir()):
        if not entry.is_dir() or entry.is_symlink():
            continue
        m = _LEFTOVER.match(entry.name)
        if m and int(m["pid"]) != os.getpid() and not _alive(int(m["pid"])):
            shutil.rmtree(entry, ignore_errors=True)
            removed.append(entry.name)
        elif not m and _LEGACY_PARTIAL.match(entry.name):
            reported.append(entry.name)
    return removed, reported


def commit_dir(staging: Path, final: Path) -> None:
    """Move a finished staging folder to ``final``, replacing an older result."""
    if final.exists():
        old = final.with_name(f".{final.name}.old-{os.getpid()}")
        os.replace(final, old)
        os.replace(staging, final)
        shutil.rmtree(old, ignore_errors=True)
    else:
        os.replace(staging, final)


@contextlib.contextmanager
def results_lock(folder: Path) -> Iterator[None]:
    """Hold an exclusive lock on ``folder`` (``flock`` on the folder itself, so no lock
    file is left behind) while the block runs."""
    fd = os.open(folder, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)  # releases the lock


_BEGIN = "<!-- workbench: begin {name} order={order} -->"
_END = "<!-- workbench: end {name} -->"
_SECTION = re.compile(
    r"<!-- workbench: begin (?P<name>[^ ]+) order=(?P<order>-?\d+) -->\n"
    r"(?P<body>.*?)<!-- workbench: end (?P=name) -->\n?",
    re.S,
)


def merge_report(
    path: Path, title: str, sections: list[tuple[str, int, str]], *, retitle: bool = False
) -> None:
    """Add or replace ``sections`` (``(name, order, markdown)``) in the report at
    ``path``, keeping its other sections, in ``(order, name)`` order.

    The title of an existing report is kept unless ``retitle``; unmarked text of an
    existing report (an older version's report) is kept after the title. Call it
    inside :func:`results_lock` of the folder.
    """
    path = Path(path)
    old = path.read_text() if path.exists() else ""
    found = {m["name"]: (int(m["order"]), m["body"]) for m in _SECTION.finditer(old)}
    rest = _SECTION.sub("", old).strip("\n")
    head, _, legacy = rest.partition("\n") if rest.startswith("# ") else ("", "", rest)
    if head and not retitle:
        title = head[2:]
    for name, order, text in sections:
        found[name] = (order, text.rstrip() + "\n")
    blocks = [f"# {title}\n"]
    if legacy.strip():
        blocks.append(legacy.strip("\n") + "\n")
    for name, (order, body) in sorted(found.items(), key=lambda kv: (kv[1][0], kv[0])):
        blocks.append(
            _BEGIN.format(name=name, order=order) + "\n" + body + _END.format(name=name) + "\n"
        )
    atomic_write_text(path, "\n".join(blocks))
