"""A new controller is one class and one registration, defined here: no other file changes.

The law below is a proportional sky-hook: eq. (4)'s switching condition with a current
proportional to the body speed, saturated at ``I_max``. With a very large gain it is
on/off sky-hook, which gives the test a reference it cannot fake: the same config
runs both, and their metrics must agree.
"""

from __future__ import annotations

import json

import jax.numpy as jnp
import pytest

from experiments.cli import run_config
from experiments.config import Field
from experiments.controllers import controller_types, register_controller
from tests.conftest import ROOT, assert_allclose
from workbench.controllers import Controller


class ProportionalSkyHook(Controller):
    """``I = min(gain |v_s|, I_max)`` when ``v_s (v_s - v_u) >= 0``, else 0 A; at
    ``v_s = 0`` exactly, ``I_max`` (eq. 4's convention for its boundary)."""

    gain: float = 20.0  # A s/m
    i_max: float = 3.0  # A

    def step(self, state, obs, ctx):
        on = obs.v_s * (obs.v_s - obs.v_u) >= 0.0
        i_on = jnp.where(obs.v_s == 0.0, self.i_max, self.gain * jnp.abs(obs.v_s))
        return state, jnp.where(on, jnp.minimum(i_on, self.i_max), 0.0)


SCHEMA = {
    "gain_a_s_per_m": Field((float,), default=20.0, lo=0.0),
    "i_max_a": Field((float,), default=3.0, lo=0.0, hi=3.0),
}


@pytest.fixture
def registered():
    register_controller("proportional_skyhook", SCHEMA)(
        lambda c, ctx: ProportionalSkyHook(c["gain_a_s_per_m"], c["i_max_a"])
    )
    yield
    from experiments import controllers

    controllers._TYPES.pop("proportional_skyhook")


CONTROLLERS = """
[[controllers]]
name = "skyhook"
type = "skyhook"

[[controllers]]
name = "proportional"
type = "proportional_skyhook"
gain_a_s_per_m = 5.0

[[controllers]]
name = "proportional_stiff"
type = "proportional_skyhook"
gain_a_s_per_m = 1e12
"""


def _config(tmp_path, shipped: str, cut: str, edits: dict[str, str]) -> str:
    """A shipped config with its controller tables replaced and a shorter run."""
    text = (ROOT / "experiments" / shipped).read_text()
    head, sep, tail = text.partition(cut)
    assert sep, cut
    rest = tail[tail.index("\n[sensors]") + 1 :] if "\n[sensors]" in tail else ""
    text = head + CONTROLLERS + "\n" + rest
    for a, b in edits.items():
        assert a in text, a
        text = text.replace(a, b)
    path = tmp_path / shipped
    path.write_text(text)
    return path


def _metrics(tmp_path, path):
    res = run_config(path, tmp_path / "out")
    stored = json.loads((tmp_path / "out" / res.name / "metrics.json").read_text())
    return stored


def test_new_controller_runs_from_a_config_on_the_quarter_car(tmp_path, registered):
    assert "proportional_skyhook" in controller_types()
    path = _config(
        tmp_path,
        "quarter_car_appendix_c.toml",
        "[[controllers]]",
        {
            "duration_s = 20.0": "duration_s = 4.0",
            "seeds = [0, 1, 2, 3, 4, 5, 6, 7]": "seeds = [0, 1]",
        },
    )
    m = _metrics(tmp_path, path)
    assert set(m) == {"skyhook", "proportional", "proportional_stiff"}
    for k, v in m["skyhook"].items():
        assert_allclose(m["proportional_stiff"][k], v, rtol=1e-12, err_msg=k)
    # A finite gain is another law: softer, so less body-acceleration-reducing force.
    assert m["proportional"]["rms_body_acc"] != m["skyhook"]["rms_body_acc"]


def test_new_controller_runs_in_a_full_vehicle_road_test(tmp_path, registered):
    path = _config(
        tmp_path,
        "road_torture_pits.toml",
        "# The controllers of Tables 6-10",
        {"duration_s = 20.0": "duration_s = 6.0", "repetitions = 5": "repetitions = 1"},
    )
    text = path.read_text().replace(
        '[[controllers]]\nname = "skyhook"',
        '[[controllers]]\nname = "passive"\ntype = "passive"\ndamper = "passive"\n\n'
        '[[controllers]]\nname = "skyhook"',
        1,
    )
    path.write_text(text)
    m = _metrics(tmp_path, path)
    assert set(m) == {"passive", "skyhook", "proportional", "proportional_stiff"}
    for k, v in m["skyhook"].items():
        assert_allclose(m["proportional_stiff"][k], v, rtol=1e-12, err_msg=k)
    report = (tmp_path / "out" / "report.md").read_text()
    assert "Γ proportional [%]" in report


def test_unknown_type_names_the_registered_ones(tmp_path):
    from experiments.config import ConfigError

    path = _config(
        tmp_path,
        "quarter_car_appendix_c.toml",
        "[[controllers]]",
        {},
    )
    with pytest.raises(ConfigError, match=r"controllers\[1\]\.type' = 'proportional_skyhook'"):
        run_config(path, tmp_path / "out")
