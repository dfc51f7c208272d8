"""Case ``tracks`` of the ``tuning`` kind (issue 12, Done-when 2): the shipped config
is valid and names the Tables 7-10 tracks with the angles each table reports; bad
input names the file and key; the batched Pareto optimiser (:func:`adam_pareto`)
descends every weighting and keeps its best iterate. No closed loop is compiled here
(the whole run is minutes: docs/tuning.md)."""

from __future__ import annotations

import textwrap
from pathlib import Path

import numpy as np
import pytest

from design.tuning import TuningSpace, adam_pareto
from experiments.cli import parse_config
from experiments.config import ConfigError
from experiments.registry import load_kinds
from experiments.tuning_tracks import load_tracks
from tests.conftest import assert_allclose

ROOT = Path(__file__).resolve().parents[1]
SHIPPED = ROOT / "experiments" / "tuning_tracks.toml"


def test_shipped_config_names_the_tables_7_10_tracks_and_their_angles():
    """Not in `workbench reproduce`; tracks at their Table 5 speeds, seeds disjoint."""
    load_kinds()
    cfg, src = parse_config(SHIPPED)
    assert cfg["reproduce"] is False and cfg["case"] == "tracks"
    tracks = load_tracks(cfg, src)
    got = [(t["name"], t["table"], t["speed"], t["angles"]) for t in tracks]
    assert got == [
        ("opposite_sine", "7", 10.0, ("rms_roll_deg",)),
        ("torture_pits", "8", 10.0, ("rms_pitch_deg", "rms_roll_deg")),
        ("impact_bump", "9", 7.0, ("rms_pitch_deg",)),
        ("random_mix", "10", 7.0, ("rms_pitch_deg", "rms_roll_deg")),
    ]
    assert all(t["cfg"]["sensors"]["enabled"] for t in tracks)
    tune = set(range(cfg["tuning_seed"], cfg["tuning_seed"] + cfg["tuning_seeds"]))
    assert not tune & set(range(cfg["eval_seed"], cfg["eval_seed"] + cfg["eval_seeds"]))
    assert all(len(w) == len(tracks) for w in cfg["pareto_weights"])


BAD = """
kind = "tuning"
case = "tracks"
tracks = {tracks}
{extra}
"""


@pytest.mark.parametrize(
    ("tracks", "extra", "message"),
    [
        ("[]", "", "key 'tracks' is empty"),
        ('["tuning_appendix_d.toml"]', "", "key 'tracks[0]'"),
        ('["road_same_sine.toml"]', "", "reports no RMS pitch or roll"),
        (
            '["road_opposite_sine.toml"]',
            "pareto_weights = [[1.0, 2.0]]",
            "key 'pareto_weights[0]'",
        ),
        (
            '["road_opposite_sine.toml"]',
            '[[controllers]]\nname = "c"\ntype = "mixed"',
            "key 'controllers' is not read",
        ),
    ],
)
def test_bad_tracks_input_names_the_file_and_key(tmp_path, tracks, extra, message):
    load_kinds()
    p = tmp_path / "bad.toml"
    base = (ROOT / "experiments").as_posix()
    tracks = tracks.replace('"road', f'"{base}/road').replace('"tuning', f'"{base}/tuning')
    p.write_text(textwrap.dedent(BAD.format(tracks=tracks, extra=extra)))
    cfg, src = parse_config(p)
    with pytest.raises(ConfigError, match=r"bad\.toml") as exc:
        load_tracks(cfg, src)
    assert message in str(exc.value)


class _Quadratic:
    """A stand-in for :class:`ClosedLoopProblem` with two 'roads' and two metrics:
    metric m on road r is ``(x_m - target_r)^2 + 1``, exact = smooth; counts runs."""

    def __init__(self, space):
        self.space, self.n_simulations = space, 0
        self.target = np.array([[0.2, 0.3], [0.8, 0.6]])  # (R, M)

    def _val(self, x):
        return (x[:, None, :] - self.target[None]) ** 2 + 1.0  # (K, R, M)

    def metrics_and_jacobian(self, x, scale, roads, keys, names):
        self.n_simulations += x.shape[0] * 2
        jac = np.zeros((*self._val(x).shape, 2))
        for m in range(2):
            jac[:, :, m, m] = 2 * (x[:, None, m] - self.target[None, :, m])
        return self._val(x), jac

    def exact_metrics(self, x, roads, keys, names):
        self.n_simulations += x.shape[0] * 2
        return self._val(x)


def test_adam_pareto_descends_every_weighting_and_keeps_the_best_iterate():
    """Weighting k puts weight w_k on road 0 and 1 - w_k on road 1: its optimum is
    the weighted mean of the targets; every weighting ends within 0.05 of it."""
    space = TuningSpace.create("mixed", {"theta_threshold_deg": 0.5, "phi_threshold_deg": 0.5}, {})
    wk = np.array([1.0, 0.5, 0.0])
    coef = np.stack([np.stack([np.full(2, w), np.full(2, 1 - w)]) for w in wk])
    prob = _Quadratic(space)
    seen = []  # the progress callback: step index and exact J of every weighting
    res = adam_pareto(
        prob,
        [0.5, 0.5],
        None,
        None,
        ("a", "b"),
        coef,
        steps=60,
        learning_rate=0.1,
        callback=lambda k, exact: seen.append((k, np.array(exact))),
    )
    assert [k for k, _ in seen] == list(range(60))
    assert_allclose(np.stack([j for _, j in seen]), res.exact_history, rtol=0)
    want = wk[:, None] * prob.target[0] + (1 - wk[:, None]) * prob.target[1]
    assert_allclose(res.values, want, atol=0.05)
    assert np.all(res.exact_objective <= res.exact_history[0] + 1e-12)
    assert res.n_simulations == 60 * 3 * 2 * 2 and not res.diverged.any()
