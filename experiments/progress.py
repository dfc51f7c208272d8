"""Progress bars of the long commands (``reproduce``, ``run``, ``identify``, ``sweep``).

One tqdm bar style for all of them, on stderr. A bar shows only when a command has
turned bars on (:func:`showing`, done by the ``workbench`` CLI unless ``--quiet``)
*and* stderr is a terminal: library calls, tests and logs get no bar.

Inner bars (the steps of a tuning run, the starts and iterations of a fit) are
transient (``leave = False``): they disappear when their stage ends, so a terminal
keeps only the outer bar and the one-line summaries.
"""

from __future__ import annotations

import contextlib
import sys
from collections.abc import Iterator

__all__ = ["bars_enabled", "progress_bar", "showing"]

# Off unless a command turns it on: library users and tests see no bars.
_ENABLED = [False]


@contextlib.contextmanager
def showing(enabled: bool) -> Iterator[None]:
    """Turn progress bars on (``enabled``) or off for the duration of the block."""
    before = _ENABLED[0]
    _ENABLED[0] = bool(enabled)
    try:
        yield
    finally:
        _ENABLED[0] = before


def bars_enabled() -> bool:
    """Whether a bar opened now would show: turned on and stderr is a terminal."""
    return _ENABLED[0] and sys.stderr.isatty()


def progress_bar(
    total: int | None,
    *,
    desc: str,
    unit: str,
    quiet: bool | None = None,
    leave: bool = True,
):
    """A tqdm progress bar on stderr (items done, rate, ETA).

    Parameters
    ----------
    total
        Number of items, or ``None`` when it is not known in advance (count and rate).
    quiet
        ``True`` hides the bar, ``False`` shows it (on a terminal); ``None`` follows
        :func:`showing`. A bar never shows when stderr is not a terminal.
    leave
        Keep the finished bar on screen (outer bars) or clear it (inner stages).
    """
    from tqdm import tqdm

    show = _ENABLED[0] if quiet is None else not quiet
    return tqdm(
        total=total,
        unit=unit,
        desc=desc,
        disable=not show or not sys.stderr.isatty(),
        file=sys.stderr,
        dynamic_ncols=True,
        leave=leave,
    )
