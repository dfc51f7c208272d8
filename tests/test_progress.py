"""The progress bar of long commands (``workbench reproduce``, ``workbench sweep``): on a
terminal only, off with ``--quiet``, never in a log file or a pipe."""

from __future__ import annotations

import io

import numpy as np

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


def test_inner_bars_follow_the_command_and_stay_off_in_library_calls(monkeypatch):
    """``quiet = None`` (the inner stages: tuning steps, fits) shows a bar only inside
    :func:`showing` (the CLI without ``--quiet``), and never outside it."""
    from experiments.progress import progress_bar as bar
    from experiments.progress import showing

    def draw(stream):
        monkeypatch.setattr("sys.stderr", stream)
        with bar(2, desc="fit", unit="start", leave=False) as b:
            b.update(2)
        return stream.getvalue()

    assert draw(_Terminal()) == ""
    with showing(True):
        assert "fit" in draw(_Terminal())
        assert draw(io.StringIO()) == ""
        with showing(False):
            assert draw(_Terminal()) == ""
        assert "fit" in draw(_Terminal())
    assert draw(_Terminal()) == ""


def test_levenberg_marquardt_reports_each_accepted_step():
    """Rosenbrock's residuals (10 (y - x^2), 1 - x) from (-1.2, 1): the callback sees
    iterations 1, 2, ... with the costs of the returned history after the start."""
    from identification.fit import levenberg_marquardt

    def fun(u):
        return np.array([10.0 * (u[1] - u[0] ** 2), 1.0 - u[0]])

    def fun_and_jac(u):
        return fun(u), np.array([[-20.0 * u[0], 10.0], [-1.0, 0.0]])

    seen = []
    res = levenberg_marquardt(
        fun, fun_and_jac, np.array([-1.2, 1.0]), callback=lambda i, c: seen.append((i, c))
    )
    assert res.cost < 1e-20  # minimum (1, 1), cost 0
    assert [i for i, _ in seen] == list(range(1, len(seen) + 1))
    assert [c for _, c in seen] == res.history[1:]


def test_run_and_identify_take_quiet():
    for argv in (["run", "x.toml", "--quiet"], ["identify", "x.toml", "--quiet"]):
        assert build_parser().parse_args(argv).quiet is True
    assert build_parser().parse_args(["identify", "x.toml"]).quiet is False
