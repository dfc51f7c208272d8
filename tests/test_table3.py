"""Table 3 calibration: gradients of the residuals, bounds, and the embedded calibrated set."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from conftest import assert_allclose

from experiments.quarter_car import ROAD_SCHEMA, batch_metrics, make_roads, run_quarter_car_batch
from experiments.table3 import ASSIGNMENTS, Bounds, _unit_roads, table3_residuals
from workbench.controllers import Passive, SkyHook
from workbench.damper import dissipation_check
from workbench.metrics import reduction_ratio
from workbench.paper import TABLE3, TABLE3_REDUCTION
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD

ROAD = {k: f.default for k, f in ROAD_SCHEMA.items()}
BOUNDS = Bounds(jnp.array([4e-6, 0.0, 0.002]), jnp.array([256e-6, 1327.9, 0.05]))


def test_bounds_round_trip():
    theta = BOUNDS.to_theta(4.372e-5, 123.0, 0.013)
    gd, alpha, tau = BOUNDS.to_params(theta)
    assert_allclose([gd, alpha, tau], [4.372e-5, 123.0, 0.013], rtol=1e-9)


def test_residual_jacobian_matches_central_differences():
    road = dict(ROAD, duration_s=0.5, seeds=[0, 1])
    unit = _unit_roads(road, road["seeds"])
    base = jax.tree_util.tree_map(jnp.asarray, ASSIGNMENTS["swapped"])

    @jax.jit
    def f(th):
        # wide sigmoid so the surrogate is smooth on the scale of the FD step
        return table3_residuals(th, base, BOUNDS, unit, 0.5, 400.0, 5, 1e-2, (1.0, 1.0, 0.25))

    theta = BOUNDS.to_theta(4e-5, 200.0, 0.01)
    jac = np.asarray(jax.jit(jax.jacfwd(f))(theta))
    fd = np.empty_like(jac)
    h = 1e-5
    for i in range(3):
        e = jnp.zeros(3).at[i].set(h)
        fd[:, i] = (np.asarray(f(theta + e)) - np.asarray(f(theta - e))) / (2 * h)
    assert_allclose(jac, fd, rtol=1e-4, atol=1e-8 * np.abs(jac).max())


@pytest.mark.slow
def test_embedded_calibrated_set_meets_table3_tolerances():
    """Issue acceptance on the embedded defaults: passive RMS within 20 % of Table 3, sky-hook
    reduction of RMS body acceleration within 5 points of 11.78 % (Table 3 of the seed)."""
    assert dissipation_check(CALIBRATED.damper).ok
    roads = make_roads(dict(ROAD, gd_m3=CALIBRATED_GD))
    m = {}
    for name, ctrl in (("passive", Passive(0.0)), ("sky-hook", SkyHook())):
        m[name] = batch_metrics(run_quarter_car_batch(CALIBRATED, ctrl, roads, 20.0), 400.0)
    for k in ("rms_body_acc", "rms_suspension_travel", "rms_tyre_load"):
        assert abs(m["passive"][k] / TABLE3["passive"][k] - 1.0) < 0.20, (k, m["passive"][k])
    rr = reduction_ratio(m["passive"]["rms_body_acc"], m["sky-hook"]["rms_body_acc"])
    assert abs(rr - TABLE3_REDUCTION["rms_body_acc"]) < 5.0, rr
