"""QP-MPC (design.mpc): the condensed QP against cvxpy with Clarabel on recorded states,
the three QP solvers against each other, the horizon-1 unconstrained law against the
LQR gain of design.lqr, the damper's affine force map against the damper model, the
road handling at a static equilibrium, the fallback on solver failure, and bad input.

References: the Riccati/LQR identity (a horizon-1 MPC with the infinite-horizon cost
as terminal cost is the LQR, Bemporad et al. 2002, Automatica 38(1), sec. 3); Clarabel
(interior point) is an independent QP solver.
"""

from __future__ import annotations

import dataclasses

import cvxpy as cp
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg

from design.lqr import force_model, output_weights
from design.mpc import QPMPC, qp_mpc
from design.semiactive import force_interval
from tests.conftest import assert_allclose
from workbench.controllers import Passive
from workbench.host import simulate_host
from workbench.metrics import rms
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar
from workbench.roads import iso8608_white_noise, kmh_to_ms
from workbench.simulate import ControlContext, FullStateObserver, StateObs, simulate
from workbench.validate import ParameterError

W = {"body_acc": 1.0, "suspension_travel": 1e2, "tyre_load": 1e-6}
DT = 1 / 400


def _road(seed: int, duration: float):
    return iso8608_white_noise(
        jax.random.PRNGKey(seed), CALIBRATED_GD, kmh_to_ms(20.0), duration + 0.1, 1 / 2000
    )


@pytest.fixture(scope="module")
def recorded():
    """States of a short MPC run (the QPs the controller meets on the road)."""
    ctrl = qp_mpc(QuarterCar(), CALIBRATED, weights=W, force_weight=1e-8, preview=True)
    run = simulate_host(
        QuarterCar(), CALIBRATED, ctrl, _road(11, 0.5), 0.5, observer=FullStateObserver()
    )
    xs = np.asarray(run.trajectory.states)
    return xs[20::20], np.asarray(run.trajectory.signals["road"])[20::20], run


def _obs_ctx(x, r, n):
    return StateObs(np.asarray(x), np.asarray(r)), ControlContext(0.0, np.full(n, float(r)))


def test_osqp_daqp_proxqp_and_clarabel_agree_on_recorded_problems(recorded):
    xs, rs, _ = recorded
    ctrls = {
        s: qp_mpc(QuarterCar(), CALIBRATED, weights=W, force_weight=1e-8, preview=True, solver=s)
        for s in ("osqp", "daqp", "proxqp")
    }
    states = {s: c.init(QuarterCar(), CALIBRATED) for s, c in ctrls.items()}
    n_active = 0
    for x, r in zip(xs, rs, strict=True):
        obs, ctx = _obs_ctx(x, r, 20)
        data = ctrls["osqp"].qp_data(states["osqp"], obs, ctx)
        u = cp.Variable(data.q.size)
        prob = cp.Problem(
            cp.Minimize(0.5 * cp.quad_form(u, cp.psd_wrap(data.H)) + data.q @ u),
            [u >= data.lo, u <= data.hi],
        )
        prob.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
        ref = np.asarray(u.value)
        n_active += int(np.sum(np.isclose(ref, data.lo, atol=1e-7) | np.isclose(ref, data.hi)))
        for s, c in ctrls.items():
            sol, _ = c.solve(states[s], data)
            assert sol is not None, s
            assert_allclose(sol, ref, atol=1e-5, err_msg=s)  # kN
    assert n_active > 0  # the constraints were active on some of them


def test_horizon_one_without_constraints_is_the_lqr_of_its_model():
    """N = 1 with the Riccati solution as terminal cost is the infinite-horizon LQR of the
    same prediction model: the mechanics of Plant.linearize(input="force") with the
    damper's force at I_min inside (it responds to the state), the controllable part of
    the force as input, held over the period (no coil lag)."""
    plant = QuarterCar()
    ctrl = qp_mpc(plant, CALIBRATED, weights=W, force_weight=1e-7, horizon=1, coil_lag=False)
    lin = force_model(plant, CALIBRATED)
    A, B, C, D = (np.asarray(v) for v in (lin.A, lin.B, lin.C, lin.D))
    jm = np.asarray(ctrl.model.j_at_min)[:, :4]
    a_m, c_m = A + B @ jm, C + D @ jm
    big = np.zeros((5, 5))
    big[:4, :4], big[:4, 4:] = a_m, B
    e = scipy.linalg.expm(big * DT)
    F, G = e[:4, :4], e[:4, 4:]
    w = output_weights(lin.output_names, W)
    Q, N = c_m.T @ (w[:, None] * c_m), c_m.T @ (w[:, None] * D)
    R = D.T @ (w[:, None] * D) + 1e-7
    P = scipy.linalg.solve_discrete_are(F, G, Q, R, s=N)
    K = np.linalg.solve(R + G.T @ P @ G, G.T @ P @ F + N.T)
    rng = np.random.default_rng(5)
    state = ctrl.init(plant, CALIBRATED)
    for _ in range(5):
        x = np.asarray(plant.initial_state(CALIBRATED)).copy()
        x[:4] = rng.normal(0, [0.01, 0.005, 0.1, 0.3])
        data = ctrl.qp_data(state, *_obs_ctx(x, 0.0, 0))
        u = -np.linalg.solve(data.H, data.q) * 1e3  # controllable force [N]
        assert_allclose(u, -K @ x[:4], rtol=1e-8)


def test_the_affine_force_limits_match_the_damper_model():
    """Quarter car here; the full vehicle's in tests/test_contract.py::test_host_contract
    (which builds its QP-MPC anyway)."""
    plant, params = QuarterCar(), CALIBRATED
    ctrl = qp_mpc(plant, params, weights={"body_acc": 1.0}, force_weight=1e-8, horizon=2)
    rng = np.random.default_rng(1)
    x0 = np.asarray(plant.initial_state(params))
    for _ in range(5):
        x = x0 + rng.normal(0, 0.02, x0.shape) * np.where(np.abs(x0) > 1, 0, 1)
        fi = force_interval(plant, params, jnp.asarray(x))
        f0, f1 = ctrl._at_limits(x)
        assert_allclose(f0, fi.at_i_min, rtol=1e-10, atol=1e-8)
        assert_allclose(f1, fi.at_i_max, rtol=1e-10, atol=1e-8)


def test_no_action_at_the_static_equilibrium_on_a_raised_road():
    plant = QuarterCar()
    ctrl = qp_mpc(plant, CALIBRATED, weights=W, force_weight=1e-8, preview=True)
    x = np.asarray(plant.initial_state(CALIBRATED, 0.07))
    data = ctrl.qp_data(ctrl.init(plant, CALIBRATED), *_obs_ctx(x, 0.07, 20))
    assert np.max(np.abs(data.q)) < 1e-9 * np.max(np.abs(data.H))


def test_mpc_beats_passive_and_reports_no_fallback(recorded):
    _, _, run = recorded
    passive = simulate(QuarterCar(), CALIBRATED, Passive(), _road(11, 0.5), 0.5)
    assert rms(run.trajectory.signals["body_acc"]) < rms(passive.signals["body_acc"])
    assert run.stats["fallbacks"] == 0
    assert run.stats["solves"] == 200


@dataclasses.dataclass(frozen=True, eq=False)
class _EveryThirdFails(QPMPC):
    def solve(self, state, data):
        if state["solves"] % 3 == 0:
            return None, 0
        return super().solve(state, data)


def test_a_solver_failure_falls_back_to_skyhook_and_is_counted():
    plant = QuarterCar()
    base = qp_mpc(plant, CALIBRATED, weights=W, force_weight=1e-8)
    ctrl = _EveryThirdFails(**{f.name: getattr(base, f.name) for f in dataclasses.fields(base)})
    run = simulate_host(plant, CALIBRATED, ctrl, _road(3, 0.3), 0.3, observer=FullStateObserver())
    assert run.stats["fallbacks"] == 40 and run.stats["solves"] == 120
    x, u = np.asarray(run.trajectory.states), np.asarray(run.trajectory.commands)
    on = x[0::3, 2] * (x[0::3, 2] - x[0::3, 3]) >= 0
    assert_allclose(u[0::3], np.where(on, 3.0, 0.0))
    # a real solver stopped at its iteration limit: fallbacks, never a NaN current
    limited = qp_mpc(plant, CALIBRATED, weights=W, force_weight=1e-8, settings={"max_iter": 1})
    run = simulate_host(
        plant, CALIBRATED, limited, _road(3, 0.3), 0.3, observer=FullStateObserver()
    )
    assert run.stats["fallbacks"] >= 100
    assert np.all(np.isfinite(np.asarray(run.trajectory.commands)))


@pytest.mark.parametrize(
    "kwargs,fragment",
    [
        ({"horizon": 0}, "horizon = 0 must be an integer >= 1"),
        ({"horizon": 2.5}, "horizon = 2.5"),
        ({"solver": "cplex"}, "solver = 'cplex'; allowed: osqp, daqp, proxqp"),
        ({"weights": {"body_acc": -1.0}}, "'body_acc' = -1.0 must be a finite number >= 0"),
        ({"weights": {"comfort": 1.0}}, "'comfort' names no output"),
        ({"force_weight": -1e-6}, "force_weight = -1e-06"),
        ({"control_rate_hz": 0.0}, "control_rate_hz = 0.0"),
    ],
)
def test_bad_input_is_refused(kwargs, fragment):
    args = {"weights": W, "force_weight": 1e-8, **kwargs}
    with pytest.raises(ParameterError, match=fragment.replace("(", r"\(").replace(")", r"\)")):
        qp_mpc(QuarterCar(), CALIBRATED, **args)


# -- the JAX twin (design.boxqp, QPMPCJax) ---------------------------------------------


def test_box_qp_matches_daqp_on_random_problems():
    """The primal-dual active-set solver against DAQP (an independent dual active-set
    solver) on random positive definite QPs with unit Hessian diagonal, zero-width boxes
    included, from empty active sets."""
    import daqp

    from design.boxqp import box_qp

    rng = np.random.default_rng(7)
    solve = jax.jit(lambda H, q, lo, hi: box_qp(H, q, lo, hi, iterations=40))
    n_active = 0
    for n in (20, 80):
        for _ in range(10):
            a = rng.normal(size=(n, n))
            H = a @ a.T / n + 0.01 * np.eye(n)
            d = np.sqrt(np.diag(H))
            H = H / d[:, None] / d[None, :]
            q, lo, hi = rng.normal(size=n), -rng.uniform(0, 1, n), rng.uniform(0, 1, n)
            lo[:2] = hi[:2] = 0.0
            res = solve(H, q, lo, hi)
            ref, _, flag, _ = daqp.solve(H, q, np.zeros((0, n)), hi, lo, np.zeros(n, np.int32))
            assert flag == 1 and bool(res.converged)
            assert_allclose(res.x, ref, atol=1e-10)
            n_active += int(np.sum(res.at_lo | res.at_hi))
    assert n_active > 100


def test_jax_twin_solves_the_recorded_problems_as_osqp(recorded):
    """Issue "design/" item 3: the twin matches OSQP to 1e-5 on recorded problems."""
    from design.boxqp import box_qp

    xs, rs, _ = recorded
    ctrl = qp_mpc(QuarterCar(), CALIBRATED, weights=W, force_weight=1e-8, preview=True)
    state = ctrl.init(QuarterCar(), CALIBRATED)
    solve = jax.jit(lambda d: box_qp(d.H, d.q, d.lo, d.hi))
    for x, r in zip(xs, rs, strict=True):
        data = ctrl.qp_data(state, *_obs_ctx(x, r, 20))
        ref, _ = ctrl.solve(state, data)
        res = solve(data)
        assert bool(res.converged)
        assert_allclose(res.x, ref, atol=1e-5)  # kN


def test_jax_twin_runs_in_the_jitted_loop_as_the_host_qp_mpc():
    """The twin in the scan gives the DAQP QP-MPC's currents (host loop) to 1e-8 A, with
    and without preview, and the host loop runs the twin (jitted) to the same commands."""
    from design.mpc import qp_mpc_jax

    plant, road = QuarterCar(), _road(5, 0.3)
    for preview in (False, True):
        opts = {"weights": W, "force_weight": 1e-8, "preview": preview}
        ref = simulate_host(
            plant, CALIBRATED, qp_mpc(plant, CALIBRATED, solver="daqp", **opts), road, 0.3,
            observer=FullStateObserver(),
        )  # fmt: skip
        twin = qp_mpc_jax(plant, CALIBRATED, **opts)
        scan = simulate(plant, CALIBRATED, twin, road, 0.3, observer=FullStateObserver())
        assert_allclose(scan.commands, ref.trajectory.commands, atol=1e-8)
        assert float(np.ptp(np.asarray(scan.commands))) > 1.0  # the law switches
    host = simulate_host(plant, CALIBRATED, twin, road, 0.3, observer=FullStateObserver())
    assert host.stats["fallbacks"] == 0
    assert_allclose(host.trajectory.commands, scan.commands, atol=1e-12)


def test_jax_twin_falls_back_to_skyhook_when_its_sets_do_not_settle():
    """One set update cannot settle a cold start: those steps give eq. (4)'s currents,
    never a NaN, and are counted."""
    from design.mpc import qp_mpc_jax

    plant = QuarterCar()
    twin = qp_mpc_jax(plant, CALIBRATED, weights=W, force_weight=1e-8, iterations=1)
    run = simulate_host(plant, CALIBRATED, twin, _road(3, 0.2), 0.2, observer=FullStateObserver())
    assert run.stats["fallbacks"] >= 1
    assert np.all(np.isfinite(np.asarray(run.trajectory.commands)))
    # the jitted loop returns the twin's final state: the same count as the host loop's
    scan = simulate(plant, CALIBRATED, twin, _road(3, 0.2), 0.2, observer=FullStateObserver())
    assert twin.stats(scan.controller_state) == run.stats
    with pytest.raises(ParameterError, match="iterations = 0 must be an integer >= 1"):
        qp_mpc_jax(plant, CALIBRATED, weights=W, iterations=0)
    with pytest.raises(ParameterError, match="solver does not apply"):
        qp_mpc_jax(plant, CALIBRATED, weights=W, solver="osqp")


# -- the weighted twin (WeightedQPMPC: QP assembled in JAX, differentiable) -------------


def test_box_qp_implicit_derivative_matches_central_differences():
    """``implicit=True``: the same minimiser, and its Jacobian in q and in the upper
    bounds equals central differences (h = 1e-6) to 1e-7 on random QPs with active
    bounds (away from a change of the active sets); reverse mode equals forward mode."""
    from design.boxqp import box_qp

    rng = np.random.default_rng(3)
    n = 12
    a = rng.normal(size=(n, n))
    H = a @ a.T / n + 0.1 * np.eye(n)
    q, lo, hi = rng.normal(size=n), -rng.uniform(0.1, 0.5, n), rng.uniform(0.1, 0.5, n)

    @jax.jit
    def x_of(q, hi):
        return box_qp(H, q, lo, hi, iterations=40, implicit=True).x

    ref = box_qp(H, q, lo, hi, iterations=40)
    assert bool(ref.converged) and int(np.sum(ref.at_lo | ref.at_hi)) >= 3
    assert_allclose(x_of(q, hi), ref.x, rtol=0, atol=1e-14)
    h = 1e-6
    for arg, f in ((0, lambda v: x_of(v, hi)), (1, lambda v: x_of(q, v))):
        v0 = (q, hi)[arg]
        jac = np.asarray(jax.jacfwd(f)(v0))
        steps = h * np.eye(n)
        fd = (jax.vmap(f)(v0 + steps) - jax.vmap(f)(v0 - steps)).T / (2 * h)
        assert_allclose(jac, fd, rtol=0, atol=1e-7 * np.max(np.abs(jac)))
        assert_allclose(jax.jacrev(f)(v0), jac, rtol=0, atol=1e-12)
        assert np.max(np.abs(jac)) > 0.1


@pytest.mark.parametrize(
    "opts",
    [
        {"force_weight": 1e-8},
        {"force_weight": 1e-7, "preview": True, "coil_lag": False, "horizon": 7},
    ],
)
def test_weighted_qp_mpc_is_the_jax_twin(opts):
    """WeightedQPMPC assembles the QP of qp_mpc (NumPy, the Riccati terminal cost by
    scipy) in JAX from its weight fields (terminal cost by design.lqr.dare): the Hessian
    and the linear maps agree to 1e-11 of their largest entry, and the closed loop
    (0.5 s) gives the twin's body acceleration to 1e-10 of its RMS and its fallback
    count; ``fixed()`` is that twin."""
    from design.mpc import QPMPCJax, qp_mpc_jax, weighted_qp_mpc

    plant = QuarterCar()
    twin = qp_mpc_jax(plant, CALIBRATED, weights=W, **opts)
    wq = weighted_qp_mpc(plant, CALIBRATED, weights=W, **opts)
    for got, ref in zip(wq.qp(), (twin.H, twin.g_z, twin.g_c), strict=True):
        assert_allclose(got, ref, rtol=0, atol=1e-11 * max(1.0, float(np.max(np.abs(ref)))))
    fixed = wq.fixed()
    assert isinstance(fixed, QPMPCJax)
    assert_allclose(fixed.H, wq.qp()[0], rtol=0, atol=0)
    road = _road(3, 0.5)
    a = simulate(plant, CALIBRATED, twin, road, 0.5, observer=FullStateObserver())
    b = simulate(plant, CALIBRATED, wq, road, 0.5, observer=FullStateObserver())
    acc = np.asarray(a.signals["body_acc"])
    assert_allclose(b.signals["body_acc"], acc, rtol=0, atol=1e-10 * np.sqrt(np.mean(acc**2)))
    assert wq.stats(b.controller_state) == twin.stats(a.controller_state)
    with pytest.raises(ParameterError, match="settings does not apply"):
        weighted_qp_mpc(plant, CALIBRATED, weights=W, settings={})
