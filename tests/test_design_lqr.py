"""Clipped-optimal LQR (design.lqr): the Riccati solution against an independent SDP
(cvxpy, Clarabel), closed-loop stability on both plants, and the clipped law in the
nonlinear loop.

The discrete LQR with cross term minimises sum x'Qx + 2x'Nu + u'Ru; its Riccati
solution P is the largest P with [[F'PF - P + Q, F'PB + N], [B'PF + N', B'PB + R]] >= 0
(Boyd et al., Linear Matrix Inequalities in System and Control Theory, 1994, sec. 10.4
in discrete time), which the SDP maximises trace(P) over.
"""

from __future__ import annotations

import json

import cvxpy as cp
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from design.lqr import clipped_lqr, dare, lqr_design, output_weights, weighted_lqr
from experiments.cli import run_config
from experiments.config import ConfigError
from tests.conftest import ROOT, assert_allclose, edited_config
from workbench.controllers import Passive
from workbench.full_vehicle import SUV_DEFAULT, FullVehicle
from workbench.metrics import rms
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar
from workbench.roads import iso8608_white_noise, kmh_to_ms
from workbench.simulate import FullStateObserver, simulate
from workbench.validate import ParameterError

QC_WEIGHTS = {"body_acc": 1.0, "suspension_travel": 1e2, "tyre_load": 1e-6}


def test_riccati_solution_matches_an_independent_sdp():
    d = lqr_design(QuarterCar(), CALIBRATED, weights=QC_WEIGHTS, force_weight=0.0, dt=1 / 400)
    assert d.riccati_residual() < 1e-10
    # Scaled for the SDP solver: states in cm and dm/s, forces in kN, Q of unit size.
    s = np.diag([0.01, 0.01, 0.1, 0.1])
    inv = np.linalg.inv(s)
    F, B = inv @ d.F @ s, inv @ d.B * 1e3
    Q, N, R = s @ d.Q @ s, s @ d.N * 1e3, d.R * 1e6
    scale = np.max(np.abs(Q))
    Q, N, R = Q / scale, N / scale, R / scale
    P = cp.Variable((4, 4), symmetric=True)
    M = cp.bmat([[F.T @ P @ F - P + Q, F.T @ P @ B + N], [B.T @ P @ F + N.T, B.T @ P @ B + R]])
    prob = cp.Problem(cp.Maximize(cp.trace(P)), [(M + M.T) / 2 >> 0])
    prob.solve(solver="CLARABEL")
    assert prob.status == "optimal"
    p_ref = s @ d.P @ s / scale
    assert np.max(np.abs(P.value - p_ref)) / np.max(np.abs(p_ref)) < 1e-6
    k_sdp = np.linalg.solve(R + B.T @ P.value @ B, B.T @ P.value @ F + N.T)
    k_ref = np.linalg.solve(R + B.T @ p_ref @ B, B.T @ p_ref @ F + N.T)
    assert_allclose(k_sdp, k_ref, rtol=1e-6, atol=1e-6 * np.max(np.abs(k_ref)))


@pytest.mark.parametrize(
    ("plant", "params", "weights"),
    [
        (QuarterCar(), CALIBRATED, QC_WEIGHTS),
        (
            FullVehicle(),
            SUV_DEFAULT,
            {"body_acc": 1.0, "pitch_acc": 1.0, "roll_acc": 1.0, "tyre_load": 1e-6},
        ),
    ],
)
def test_the_unclipped_loop_is_stable_on_both_plants(plant, params, weights):
    d = lqr_design(plant, params, weights=weights, force_weight=1e-8, dt=1 / 400)
    assert d.K.shape == (len(plant.input_names), 2 * plant.n_positions)
    assert d.riccati_residual() < 1e-9
    assert np.max(np.abs(np.linalg.eigvals(d.F - d.B @ d.K))) < 1.0


def test_clipped_lqr_in_the_nonlinear_loop_beats_the_passive_damper():
    """Quarter car, ISO 8608 road as calibrated to Table 3, 20 km/h, 20 s: the clipped
    law lowers RMS body acceleration against the damper at 0 A (measured 0.460 against
    0.502 m/s^2 on seed 3) and keeps its currents within the limits."""
    road = iso8608_white_noise(jax.random.PRNGKey(3), CALIBRATED_GD, kmh_to_ms(20.0), 20.0, 5e-4)
    plant, p = QuarterCar(), CALIBRATED
    passive = simulate(plant, p, Passive(0.0), road, 20.0)
    ctrl = clipped_lqr(plant, p, weights=QC_WEIGHTS)
    tr = simulate(plant, p, ctrl, road, 20.0, observer=FullStateObserver())
    acc, acc0 = rms(tr.signals["body_acc"]), rms(passive.signals["body_acc"])
    assert acc < 0.95 * acc0
    cur = np.asarray(tr.commands)
    assert cur.min() >= p.damper.i_min and cur.max() <= p.damper.i_max
    assert 0.05 < np.mean(cur > 0.5 * p.damper.i_max) < 0.95  # it does switch


def test_full_vehicle_clipped_lqr_runs_and_stays_in_the_limits():
    road = iso8608_white_noise(jax.random.PRNGKey(0), 4.4e-5, kmh_to_ms(20.0), 2.0, 5e-4)
    ctrl = clipped_lqr(
        FullVehicle(), SUV_DEFAULT, weights={"body_acc": 1.0, "pitch_acc": 1.0}, force_weight=1e-8
    )
    tr = simulate(FullVehicle(), SUV_DEFAULT, ctrl, road, 2.0, observer=FullStateObserver())
    cur = np.asarray(tr.commands)
    assert cur.shape[1:] == (4,) and np.isfinite(cur).all()
    assert cur.min() >= SUV_DEFAULT.damper.i_min and cur.max() <= SUV_DEFAULT.damper.i_max


def test_bad_weights_are_named():
    names = QuarterCar().output_names(CALIBRATED)
    with pytest.raises(ParameterError, match=r"weight 'body_acc' = -1.0 must be a finite number"):
        output_weights(names, {"body_acc": -1.0})
    with pytest.raises(ParameterError, match=r"weight 'pitch' names no output; outputs: body_acc"):
        output_weights(names, {"pitch": 1.0})
    with pytest.raises(ParameterError, match="force weighting R = D'WD"):
        lqr_design(
            QuarterCar(),
            CALIBRATED,
            weights={"suspension_travel": 1.0},
            force_weight=0.0,
            dt=1 / 400,
        )
    with pytest.raises(ParameterError, match="force_weight = -1"):
        lqr_design(QuarterCar(), CALIBRATED, weights=QC_WEIGHTS, force_weight=-1.0, dt=1 / 400)


QC_CONFIG = """
kind = "quarter_car"
name = "lqr"
[road]
class = "B"
gd_m3 = 4.372e-5
speed_kmh = 20.0
duration_s = 20.0
seeds = [3]
[plant]
type = "quarter_car"
[[controllers]]
name = "passive"
type = "passive"
current_a = 0.0
[[controllers]]
name = "lqr"
type = "clipped_lqr"
force_weight_per_n2 = 0.0
"""


def test_clipped_lqr_runs_from_a_quarter_car_config(tmp_path):
    """The config type (default weights, the kind's own road for seed 3) lowers RMS body
    acceleration against the damper at 0 A, as the library loop above does."""
    path = tmp_path / "lqr.toml"
    path.write_text(QC_CONFIG)
    run_config(path, tmp_path / "r")
    m = json.loads((tmp_path / "r" / "lqr" / "metrics.json").read_text())
    assert m["lqr"]["rms_body_acc"] < 0.95 * m["passive"]["rms_body_acc"]


def test_state_feedback_is_refused_where_the_kind_feeds_signals(tmp_path):
    path = edited_config(
        ROOT / "experiments" / "road_washboard.toml",
        tmp_path,
        [
            (
                'name = "skyhook"\ntype = "skyhook"\ni_max_a = 3.0',
                'name = "lqr"\ntype = "clipped_lqr"',
            )
        ],
    )
    with pytest.raises(ConfigError) as info:
        run_config(path, tmp_path / "r")
    msg = str(info.value)
    assert "road_washboard.toml: key 'controllers[1].type' = 'clipped_lqr' feeds back" in msg
    assert "it runs in kind 'quarter_car'" in msg
    assert not (tmp_path / "r").exists()


FV_WEIGHTS = {"body_acc": 1.0, "pitch_acc": 1.0, "roll_acc": 1.0, "tyre_load": 1e-6}


@pytest.mark.parametrize(
    ("plant", "params", "weights"),
    [(QuarterCar(), CALIBRATED, QC_WEIGHTS), (FullVehicle(), SUV_DEFAULT, FV_WEIGHTS)],
)
def test_jax_riccati_solution_equals_scipy(plant, params, weights):
    """design.lqr.dare (doubling, in JAX) against scipy.linalg.solve_discrete_are with
    the cross term, and WeightedLQR's gain against lqr_design's: 1e-10 relative on both
    plants."""
    d = lqr_design(plant, params, weights=weights, force_weight=1e-8, dt=1 / 400)
    P = np.asarray(dare(d.F, d.B, d.Q, d.R, d.N))
    print(np.max(np.abs(P - d.P)) / np.max(np.abs(d.P)))
    assert_allclose(P, d.P, rtol=0, atol=1e-10 * np.max(np.abs(d.P)))
    K = np.asarray(weighted_lqr(plant, params, weights=weights, force_weight=1e-8).gain())
    assert_allclose(K, d.K, rtol=0, atol=1e-10 * np.max(np.abs(d.K)))


def test_gain_derivative_in_a_weight_matches_central_differences():
    """d K / d (log tyre-load weight) by forward and reverse mode through the doubling
    iteration, against central differences of scipy's design (h = 1e-4 in the log):
    to 1e-6 of the largest entry (measured: 2e-9); forward equals reverse mode to 1e-10."""
    c = weighted_lqr(QuarterCar(), CALIBRATED, weights=QC_WEIGHTS)

    def k_of(log_w):
        return eqx.tree_at(lambda m: m.w_tyre_load, c, jnp.exp(log_w)).gain()[0]

    x0 = np.log(QC_WEIGHTS["tyre_load"])
    jf = np.asarray(jax.jacfwd(k_of)(x0))
    jr = np.asarray(jax.jacrev(k_of)(x0))

    def k_scipy(log_w):
        w = {**QC_WEIGHTS, "tyre_load": float(np.exp(log_w))}
        return lqr_design(QuarterCar(), CALIBRATED, weights=w, force_weight=0.0, dt=1 / 400).K[0]

    h = 1e-4
    fd = (k_scipy(x0 + h) - k_scipy(x0 - h)) / (2 * h)
    print(jf, fd)
    assert np.max(np.abs(fd)) > 1.0
    assert_allclose(jf, fd, rtol=1e-6, atol=1e-6 * np.max(np.abs(fd)))
    assert_allclose(jr, jf, rtol=1e-10, atol=1e-10 * np.max(np.abs(jf)))


def test_weighted_lqr_runs_the_clipped_lqr_loop():
    """WeightedLQR (gain solved in JAX when the loop starts) and ClippedLQR (scipy) give
    the same closed loop: quarter car, ISO road, 2 s, body acceleration to 1e-9
    relative of its RMS."""
    road = iso8608_white_noise(jax.random.PRNGKey(3), CALIBRATED_GD, kmh_to_ms(20.0), 2.0, 5e-4)
    plant, p = QuarterCar(), CALIBRATED
    obs = FullStateObserver()
    a = simulate(plant, p, clipped_lqr(plant, p, weights=QC_WEIGHTS), road, 2.0, observer=obs)
    b = simulate(plant, p, weighted_lqr(plant, p, weights=QC_WEIGHTS), road, 2.0, observer=obs)
    acc_a, acc_b = np.asarray(a.signals["body_acc"]), np.asarray(b.signals["body_acc"])
    assert_allclose(acc_b, acc_a, rtol=0, atol=1e-9 * rms(acc_a))
    with pytest.raises(ParameterError, match="names no output"):
        weighted_lqr(plant, p, weights={"pitch_acc": 1.0}, force_weight=1e-8)
