"""Export of the QP-MPC to C through OSQP's code generation (issue 13, item d).

Reference: :class:`design.mpc.QPMPC` with the OSQP solver, stepped in Python on the
same recorded inputs (the quarter car's plant state and road along 20 s of sky-hook on
an ISO 8608 class B road at 20 km/h and on the torture track's square pits at 10 km/h).
The C is OSQP's embedded solver (vector updates: no polishing, no adaptive rho) behind
our generated QP vectors and current inversion, so the two agree to OSQP's tolerance,
not to rounding: the first move within ``U_TOL_KN`` and the current within 1e-4 A
wherever that force tolerance maps to less (the current is the force over the span).
"""

from __future__ import annotations

import jax
import numpy as np
import pytest

import workbench  # noqa: F401
from design.export import find_gcc
from design.export import harness as export_harness
from design.export.harness import GCC_FLAGS, CController, c_inputs
from design.export.mpc import OSQP_FLAGS, compile_mpc
from design.mpc import qp_mpc
from workbench.controllers import SkyHook
from workbench.host import simulate_host
from workbench.quarter_car import CALIBRATED, QuarterCar
from workbench.roads import SampledRoad, iso8608_gd, iso8608_white_noise
from workbench.simulate import FullStateObserver, simulate
from workbench.tracks import four_wheel_road, make_track

pytestmark = pytest.mark.skipif(
    find_gcc() is None, reason="gcc not found on PATH: the export tests compile the C with gcc"
)

DURATION_S = 20.0
EPS_ABS = 1e-7  # QPMPC's OSQP setting (eps_abs = eps_rel)


@pytest.fixture(scope="module")
def mpc():
    """The quarter car's QP-MPC (the control benchmark's weights, horizon 20, OSQP),
    compiled once with OSQP's generated solver."""
    plant = QuarterCar()
    ctrl = qp_mpc(
        plant, CALIBRATED, weights={"body_acc": 1.0}, force_weight=1e-7, horizon=20, solver="osqp"
    )
    return ctrl, compile_mpc(ctrl, "qc_mpc")


@pytest.fixture(scope="module")
def records():
    """Plant state and road along 20 s of sky-hook, per road."""
    return sky_hook_records(DURATION_S)


def sky_hook_records(duration_s: float) -> dict:
    """``{road: observations}``: the quarter car's state and road along ``duration_s`` of
    sky-hook on ISO 8608 class B (20 km/h) and on the torture pits (10 km/h)."""
    plant, dt = QuarterCar(), 1.0 / 2000.0
    iso = iso8608_white_noise(jax.random.PRNGKey(3), iso8608_gd("B"), 20 / 3.6, duration_s, dt)
    pits = four_wheel_road(make_track("torture_pits"), 2.8, 10.0, duration_s, dt)
    n = min(iso.values.shape[0], pits.values.shape[0])
    roads = {
        "iso_b": SampledRoad(iso.values[:n], dt),
        "torture_pits": SampledRoad(pits.values[:n, 0], dt),
    }
    out = {}
    for name, road in roads.items():
        traj = simulate(plant, CALIBRATED, SkyHook(), road, duration_s)
        obs = export_harness.record_observations(plant, CALIBRATED, FullStateObserver(), traj, road)
        out[name] = jax.tree_util.tree_map(np.asarray, obs)
    return out


@pytest.mark.parametrize("road", ["iso_b", "torture_pits"])
def test_osqp_generated_mpc_replay_matches_python(mpc, records, road):
    ctrl, module = mpc
    obs = records[road]
    n = obs.x.shape[0]
    assert n == round(DURATION_S * 400)
    state = ctrl.init(ctrl.plant, ctrl.params)
    u_py, f_py = np.zeros(n), np.zeros(n)
    for k in range(n):  # the step reads the state and the road only
        state, u = ctrl.step(state, obs._replace(x=obs.x[k], road=obs.road[k]), None)
        u_py[k], f_py[k] = float(u), state["u"][0]
    assert state["fallbacks"] == 0
    out = module.run(c_inputs("quarter_car", obs))
    assert out["solved"].all()
    # the first move [kN]: OSQP stops at residuals of eps_abs (the QP's Hessian is
    # scaled to a unit diagonal, its smallest eigenvalue bounds the error's growth)
    lam = float(np.linalg.eigvalsh(ctrl.model.H)[0])
    u_tol_kn = 4 * EPS_ABS / lam
    du = np.abs(out["force_kn"][:, 0] - f_py)
    assert np.max(du) <= u_tol_kn, (np.max(du), u_tol_kn)
    # the current is i_gain * force / span: within 1e-4 A wherever the force tolerance
    # maps to less than that, and within the mapped tolerance everywhere
    # a span at or below span_tol (the damper at rest) gives I_min in both
    span = np.abs(out["span_n"][:, 0])
    live = span > float(ctrl.model.span_tol[0])
    sens = float(ctrl.model.i_gain[0]) / np.where(live, span, np.inf)
    err = np.abs(out["current_a"][:, 0] - u_py)
    assert np.all(err[~live] == 0.0)
    assert np.all(err <= u_tol_kn * sens + 1e-12)
    # within 1e-4 A on all but a few steps; each of those explained above (a small span)
    assert np.mean(err <= 1e-4) >= 0.995, np.sum(err > 1e-4)
    print(road, "max |du| kN", np.max(du), "steps over 1e-4 A", np.sum(err > 1e-4))
    assert np.ptp(u_py) > 1.0  # the record exercises the current's range


def test_osqp_generated_mpc_in_the_host_loop(mpc, records):
    """The compiled MPC as a host-loop controller: 0.5 s of the ISO B road, RMS body
    acceleration within 0.5 % of the Python QP-MPC's."""
    ctrl, module = mpc
    road = SampledRoad(np.asarray(records["iso_b"].road).reshape(-1), 1 / 400, extend=True)
    runs = {
        name: simulate_host(
            QuarterCar(), CALIBRATED, c, road, 0.5, observer=FullStateObserver()
        ).trajectory
        for name, c in (("c", CController(module, "quarter_car")), ("py", ctrl))
    }
    ref = float(np.sqrt(np.mean(np.asarray(runs["py"].signals["body_acc"]) ** 2)))
    got = float(np.sqrt(np.mean(np.asarray(runs["c"].signals["body_acc"]) ** 2)))
    assert abs(got - ref) <= 5e-3 * ref, (got, ref)


def test_our_mpc_sources_pass_the_strict_flags(mpc):
    """Our wrapper is compiled with the issue's flags; OSQP's own sources with
    :data:`OSQP_FLAGS` (they fail -Wall -Wextra -Werror)."""
    _, module = mpc
    assert {"-Wall", "-Wextra", "-Werror", "-pedantic"} <= set(GCC_FLAGS)
    assert "-pedantic" in OSQP_FLAGS and "-Werror" in OSQP_FLAGS
    assert (module.folder / "qc_mpc.o").exists()
    assert (module.folder / "osqp" / "qc_mpc_workspace.c").exists()
