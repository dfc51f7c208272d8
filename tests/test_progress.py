"""The progress bar of long commands (``workbench reproduce``, ``workbench sweep``): on a
terminal only, off with ``--quiet``, never in a log file or a pipe."""

from __future__ import annotations

import io

from experiments.cli import build_parser, progress_bar


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def _draw(monkeypatch, stream, *, quiet: bool) -> str:
    monkeypatch.setattr("sys.stderr", stream)
    with progress_bar(3, quiet=quiet, desc="experiments", unit="exp") as bar:
        for name in ("a", "b", "c"):
            bar.set_postfix_str(name)
            bar.update(1)
    return stream.getvalue()


def test_the_bar_shows_on_a_terminal_only_and_not_when_quiet(monkeypatch):
    shown = _draw(monkeypatch, _Terminal(), quiet=False)
    assert "experiments" in shown and "3/3" in shown and "c" in shown
    assert _draw(monkeypatch, _Terminal(), quiet=True) == ""
    assert _draw(monkeypatch, io.StringIO(), quiet=False) == ""  # a log file: no bar


def test_reproduce_takes_quiet():
    args = build_parser().parse_args(["reproduce", "--quiet"])
    assert args.quiet is True
    assert build_parser().parse_args(["reproduce"]).quiet is False
