"""Control laws: sky-hook eq. (4), classical references, the fuzzy controller of Table C1."""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import assert_allclose
from workbench import ParameterError
from workbench.controllers import (
    ADD,
    FUZZY_TABLE_C1,
    FuzzyController,
    Groundhook,
    HybridSkyGround,
    Passive,
    SkyHook,
    _tri_memberships,
)
from workbench.quarter_car import QuarterCarObs


def _obs(v_s, v_u, a_s=0.0, x_rel=0.0):
    f = jnp.asarray
    return QuarterCarObs(v_s=f(v_s), v_u=f(v_u), a_s=f(a_s), x_rel=f(x_rel))


def _current(ctrl, obs) -> float:
    _, i = ctrl.step(ctrl.init(None, None), obs, None)
    return float(i)


# Eq. (4): I_max when v_s (v_s - v_u) >= 0, I_min when < 0. Columns: v_s, v_s - v_u, on?
SKYHOOK_TRUTH = [
    (0.3, 0.2, True),  # body up, extending: damping opposes body motion
    (0.3, -0.2, False),
    (-0.3, -0.2, True),
    (-0.3, 0.2, False),
    (0.0, 0.2, True),  # v_s = 0: product = 0, the '>=' branch
    (0.0, -0.2, True),
    (0.3, 0.0, True),  # v_rel = 0
    (-0.3, 0.0, True),
    (0.0, 0.0, True),
]


@pytest.mark.parametrize(("v_s", "v_rel", "on"), SKYHOOK_TRUTH)
@pytest.mark.parametrize(("i_min", "i_max"), [(0.0, 3.0), (0.5, 2.5)])
def test_skyhook_eq4_truth_table(v_s, v_rel, on, i_min, i_max):
    ctrl = SkyHook(i_min=i_min, i_max=i_max)
    assert _current(ctrl, _obs(v_s, v_s - v_rel)) == (i_max if on else i_min)


# Groundhook: I_max when -v_u (v_s - v_u) >= 0. Columns: v_u, v_rel, on?
GROUNDHOOK_TRUTH = [
    (0.3, -0.2, True),
    (0.3, 0.2, False),
    (-0.3, 0.2, True),
    (-0.3, -0.2, False),
    (0.0, 0.2, True),
    (0.3, 0.0, True),
]


@pytest.mark.parametrize(("v_u", "v_rel", "on"), GROUNDHOOK_TRUTH)
def test_groundhook_truth_table(v_u, v_rel, on):
    assert _current(Groundhook(), _obs(v_u + v_rel, v_u)) == (3.0 if on else 0.0)


@pytest.mark.parametrize(
    ("v_s", "v_u"), list(itertools.product([-0.4, 0.0, 0.3], [-0.2, 0.0, 0.5]))
)
def test_hybrid_mixes_skyhook_and_groundhook(v_s, v_u):
    obs = _obs(v_s, v_u)
    sky = _current(SkyHook(), obs) / 3.0
    gnd = _current(Groundhook(), obs) / 3.0
    assert _current(HybridSkyGround(weight=1.0), obs) == 3.0 * sky
    assert _current(HybridSkyGround(weight=0.0), obs) == 3.0 * gnd
    expected = 0.5 + (2.5 - 0.5) * (0.3 * sky + 0.7 * gnd)
    assert_allclose(_current(HybridSkyGround(weight=0.3, i_min=0.5, i_max=2.5), obs), expected)


@pytest.mark.parametrize(
    ("a_s", "v_rel", "on"),
    [
        (1.0, 0.2, True),
        (1.0, -0.2, False),
        (-1.0, -0.2, True),
        (-1.0, 0.2, False),
        (0.0, 0.2, False),
        (1.0, 0.0, False),
    ],
)
def test_add_switches_on_acceleration_times_relative_velocity(a_s, v_rel, on):
    """ADD (Savaresi et al. 2005): I_max iff a_s (v_s - v_u) > 0 (strict)."""
    assert _current(ADD(), _obs(0.1, 0.1 - v_rel, a_s=a_s)) == (3.0 if on else 0.0)


@pytest.mark.parametrize("current", [0.0, 1.5, 3.0])
def test_passive_is_constant(current):
    for v_s, v_u in [(0.3, -0.2), (-1.0, 0.4), (0.0, 0.0)]:
        assert _current(Passive(current), _obs(v_s, v_u)) == current


# Table C1 exactly as printed: rows dz_s/dt = NB, NS, Z, PS, PB; the printed column
# header of dz_s/dt - dz_u/dt reads NB, NS, Z, PB, PS.
TABLE_C1_PRINTED_COLUMNS = ("NB", "NS", "Z", "PB", "PS")
TABLE_C1_PRINTED = {
    "NB": ("H", "H", "M", "S", "S"),
    "NS": ("H", "H", "M", "S", "S"),
    "Z": ("M", "M", "M", "M", "M"),
    "PS": ("S", "S", "M", "H", "H"),
    "PB": ("S", "S", "M", "H", "H"),
}
LABELS = ("NB", "NS", "Z", "PS", "PB")
LEVEL = {"S": 0.0, "M": 0.5, "H": 1.0}


def test_fuzzy_rule_table_equals_table_c1_cell_by_cell():
    for i, row in enumerate(LABELS):
        for j, col in enumerate(LABELS):
            printed = TABLE_C1_PRINTED[row][TABLE_C1_PRINTED_COLUMNS.index(col)]
            assert FUZZY_TABLE_C1[i][j] == printed, (row, col)
            assert FuzzyController.rule_matrix()[i, j] == LEVEL[printed]


@pytest.mark.parametrize(("i", "j"), list(itertools.product(range(5), range(5))))
def test_fuzzy_output_at_rule_centres_is_the_rule_level(i, j):
    ctrl = FuzzyController(v_s_scale=0.1, v_rel_scale=0.2, i_min=0.2, i_max=2.6)
    centres = (-1.0, -0.5, 0.0, 0.5, 1.0)
    v_s = centres[i] * 0.1
    v_rel = centres[j] * 0.2
    expected = 0.2 + (2.6 - 0.2) * LEVEL[FUZZY_TABLE_C1[i][j]]
    assert_allclose(_current(ctrl, _obs(v_s, v_s - v_rel)), expected, rtol=1e-12)


def test_fuzzy_memberships_sum_to_one_and_output_is_bounded():
    u = jnp.linspace(-2.5, 2.5, 1001)
    mu = jax.vmap(_tri_memberships)(u)
    assert_allclose(jnp.sum(mu, axis=1), np.ones(u.shape), rtol=1e-14)
    assert float(jnp.min(mu)) >= 0.0
    ctrl = FuzzyController()
    rng = np.random.default_rng(5)
    for v_s, v_u in rng.normal(0.0, 0.3, size=(200, 2)):
        i = _current(ctrl, _obs(v_s, v_u))
        assert 0.0 <= i <= 3.0


def test_controller_validation_names_the_field():
    with pytest.raises(ParameterError, match=r"SkyHook\.i_min"):
        SkyHook(i_min=2.0, i_max=1.0)
    with pytest.raises(ParameterError, match=r"Passive\.current"):
        Passive(3.5)
    with pytest.raises(ParameterError, match=r"HybridSkyGround\.weight"):
        HybridSkyGround(weight=1.5)
    with pytest.raises(ParameterError, match=r"FuzzyController\.v_s_scale"):
        FuzzyController(v_s_scale=0.0)
