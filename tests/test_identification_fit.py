"""Fitting: gradients vs finite differences, LM vs scipy, covariance vs OLS, determinism."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.optimize

from identification.data import Dataset
from identification.fit import FitProblem, adam, covariance, fit, levenberg_marquardt
from identification.models import (
    BoucWenOscillator,
    HyperbolicTangent,
    PaperBoucWen,
    SpencerBoucWen,
)
from identification.params import BoundsError, ParameterSpace
from identification.protocol import RigProtocol, generate_rig_data
from tests.conftest import assert_allclose


def _stroke_data(n=600, fs=2000.0, seed=0, current=1.5, voltage=None):
    rng = np.random.default_rng(seed)
    t = np.arange(n) / fs
    w1, w2 = 2 * np.pi * 4.0, 2 * np.pi * 9.0
    x = 0.01 * np.sin(w1 * t) + 0.003 * np.sin(w2 * t + 0.4)
    v = 0.01 * w1 * np.cos(w1 * t) + 0.003 * w2 * np.cos(w2 * t + 0.4)
    cur = np.full(n, current)
    cols = {"x": x, "v": v, "current": cur}
    if voltage is not None:
        cols["voltage"] = np.clip(voltage + 0.5 * np.sin(2 * np.pi * 3 * t), 0, None)
    force = 1000 * np.tanh(20 * v) + 50 * rng.standard_normal(n)
    return Dataset(t=t, force=force, fs=fs, name=f"d{seed}", **cols)


def _central_fd(f, theta, rel=1e-6):
    g = np.empty_like(theta)
    for i in range(theta.size):
        h = rel * max(abs(theta[i]), 1e-3)
        tp, tm = theta.copy(), theta.copy()
        tp[i] += h
        tm[i] -= h
        g[i] = (f(tp) - f(tm)) / (2 * h)
    return g


def _problem(model, datasets, values, free):
    space = ParameterSpace.create(values, free, {})
    return FitProblem(model, datasets, space), space


@pytest.mark.parametrize(
    "case",
    ["paper", "paper_n", "spencer", "tanh", "benchmark"],
)
def test_loss_gradient_matches_central_differences(case):
    # Gradients through the simulator (reverse mode) and the Jacobian (forward mode) vs
    # central differences of the loss, every parameter, at a point away from any optimum.
    if case.startswith("paper"):
        model = PaperBoucWen()
        values = model.defaults() | {"n": 1.3 if case == "paper_n" else 1.0}
        data = [_stroke_data(seed=1), _stroke_data(seed=2, current=3.0)]
        free = list(model.param_names) if case == "paper_n" else list(model.param_names[:8])
    elif case == "spencer":
        # 16 RK4 steps per sample: with 4 the stiff z-equation is unstable at 0.4 m/s.
        model = SpencerBoucWen(substeps=16)
        values = model.defaults() | {"n": 1.7}
        data = [_stroke_data(n=200, fs=3000.0, seed=3, voltage=1.0)]
        free = list(model.param_names)
    elif case == "tanh":
        model = HyperbolicTangent()
        values = model.defaults() | {"delta": 0.2, "f0": 5.0}
        data = [_stroke_data(seed=4)]
        free = list(model.param_names)
    else:
        model = BoucWenOscillator(upsample=4)
        values = model.defaults() | {"nu": 1.2, "beta": 800.0}
        rng = np.random.default_rng(5)
        n = 300
        u = 50 * rng.standard_normal(n)
        y = 1e-4 * rng.standard_normal(n)
        data = [Dataset(t=np.arange(n) / 750.0, force=u, x=y, fs=750.0)]
        free = list(model.param_names)
    prob, space = _problem(model, data, values, free)
    theta = space.vector(values)
    g = prob.grad_theta(theta)
    g_fd = _central_fd(prob.cost_theta, theta)
    assert_allclose(g, g_fd, rtol=1e-4, err_msg=case)
    r, J = prob.jacobian_theta(theta)
    assert_allclose(J.T @ r, g, rtol=1e-9, atol=1e-12 * np.max(np.abs(g)), err_msg=case)


def test_gradient_in_unconstrained_space_matches_finite_differences():
    model = PaperBoucWen()
    values = model.defaults()
    free = ["c0", "alpha", "gamma", "zeta", "n"]
    space = ParameterSpace.create(
        values,
        free,
        {"c0": (0.0, np.inf), "alpha": (100.0, 5000.0), "n": (0.5, 10.0), "zeta": (-np.inf, 0.0)},
    )
    prob = FitProblem(model, [_stroke_data(seed=6)], space)
    u = space.to_u(space.vector(values)) + 0.05
    _, g = prob.cost_and_grad(u)
    g_fd = _central_fd(lambda uu: 0.5 * float(np.sum(prob.residual(uu) ** 2)), u, rel=1e-6)
    assert_allclose(g, g_fd, rtol=1e-4)


def test_levenberg_marquardt_matches_scipy_least_squares():
    # Independent reference: scipy's MINPACK LM on a classic nonlinear problem (sum of two
    # exponentials), same start.
    rng = np.random.default_rng(0)
    t = np.linspace(0, 4, 120)
    true = np.array([2.0, 1.3, 0.7, 0.25])
    y = true[0] * np.exp(-true[1] * t) + true[2] * np.exp(-true[3] * t)
    y = y + 0.01 * rng.standard_normal(t.size)

    def fun(p):
        return p[0] * np.exp(-p[1] * t) + p[2] * np.exp(-p[3] * t) - y

    def fun_jac(p):
        J = np.stack(
            [
                np.exp(-p[1] * t),
                -p[0] * t * np.exp(-p[1] * t),
                np.exp(-p[3] * t),
                -p[2] * t * np.exp(-p[3] * t),
            ],
            axis=1,
        )
        return fun(p), J

    p0 = np.array([1.0, 2.0, 1.0, 0.1])
    ours = levenberg_marquardt(fun, fun_jac, p0, max_iter=200)
    ref = scipy.optimize.least_squares(fun, p0, method="lm", xtol=1e-14, ftol=1e-14)
    assert_allclose(ours.u, ref.x, rtol=1e-6)
    assert_allclose(ours.cost, ref.cost, rtol=1e-9)


def test_adam_reaches_least_squares_optimum():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((50, 3))
    b = A @ np.array([0.5, -1.0, 2.0]) + 0.01 * rng.standard_normal(50)
    x_ref = np.linalg.lstsq(A, b, rcond=None)[0]

    def cg(u):
        r = A @ u - b
        return 0.5 * float(r @ r), A.T @ r

    res = adam(cg, np.zeros(3), steps=3000, learning_rate=0.05)
    assert_allclose(res.u, x_ref, atol=1e-4)


def test_covariance_equals_ols_for_a_linear_model():
    # With beta, delta fixed the hyperbolic tangent model is linear in the other seven
    # parameters: the Gauss-Newton covariance must equal sigma^2 (X^T X)^-1 exactly.
    model = HyperbolicTangent()
    ds = _stroke_data(n=800, seed=7)
    ds = ds.with_columns(current=1.5 + 1.5 * np.sign(np.sin(2 * np.pi * 2.5 * ds.t)))
    vals = model.defaults() | {"delta": 0.25}
    free = ["c0", "c1", "k0", "k1", "alpha0", "alpha1", "f0"]
    res, _ = fit(model, [ds], init=vals, free=free, bounds={"c0": (-np.inf, np.inf)})
    cur = ds.current
    z = np.tanh(vals["beta"] * ds.v + vals["delta"] * np.sign(ds.x))
    X = np.stack([ds.v, cur * ds.v, ds.x, cur * ds.x, z, cur * z, np.ones(ds.n)], axis=1)
    beta_ols, *_ = np.linalg.lstsq(X, ds.force, rcond=None)
    resid = ds.force - X @ beta_ols
    s2 = resid @ resid / (ds.n - X.shape[1])
    cov_ols = s2 * np.linalg.inv(X.T @ X)
    assert_allclose([res.params[k] for k in free], beta_ols, rtol=1e-7)
    assert_allclose(res.covariance.cov, cov_ols, rtol=1e-6, atol=1e-10 * np.max(np.abs(cov_ols)))


def test_alpha_and_A_not_identifiable_together():
    # z -> s z with (alpha, A) -> (alpha / s, A s) leaves eq. (1)-(3) unchanged for n = 1.
    model = PaperBoucWen()
    truth = model.defaults()
    data = generate_rig_data(
        model,
        truth,
        RigProtocol(fs_hz=2000.0, n_cycles=2, currents_a=(0.0, 3.0), frequencies_hz=(4.0,)),
        seed=0,
    )
    prob, space = _problem(model, data, truth, ["c0", "alpha", "gamma", "zeta", "A"])
    cov = covariance(prob, space.vector(truth))
    assert cov.rank_deficient
    assert cov.singular_values[-1] / cov.singular_values[0] < 1e-10
    assert abs(abs(cov.null_direction["alpha"]) - 2**-0.5) < 1e-6
    assert abs(cov.null_direction["alpha"] + cov.null_direction["A"]) < 1e-6
    assert np.isinf(cov.stderr[1]) and np.isinf(cov.stderr[4])
    prob2, space2 = _problem(model, data, truth, ["c0", "alpha", "gamma", "zeta"])
    assert not covariance(prob2, space2.vector(truth)).rank_deficient


def test_noise_free_round_trip_from_far_start():
    # Reduced section 2.2 round trip: noise-free loops, start 50 % off -> exact recovery.
    model = PaperBoucWen()
    truth = model.defaults()
    proto = RigProtocol(fs_hz=2000.0, n_cycles=3, force_noise_rel=0.0, currents_a=(0.0, 3.0))
    data = generate_rig_data(model, truth, proto, seed=0)
    free = ["c0", "c1", "k0", "k1", "alpha", "gamma", "zeta"]
    start = {k: truth[k] * (1.5 if i % 2 == 0 else 0.5) for i, k in enumerate(free)}
    res, _ = fit(model, data, init=start, free=free, weighting="peak")
    # The generator integrates 8x finer with the analytic velocity: the residual bias is
    # below 1e-5 of the parameter values.
    assert_allclose([res.params[k] for k in free], [truth[k] for k in free], rtol=1e-4)


def test_fit_deterministic_under_seed_and_bounds_hold():
    model = HyperbolicTangent()
    ds = _stroke_data(n=500, seed=8)
    kw = {
        "free": ["c0", "alpha0", "beta"],
        "n_starts": 3,
        "seed": 11,
        "max_iter": 30,
        "bounds": {"c0": (0.0, 5000.0)},
    }
    a, _ = fit(model, [ds], **kw)
    b, _ = fit(model, [ds], **kw)
    assert a.params == b.params
    assert a.start_costs == b.start_costs
    assert 0.0 < a.params["c0"] <= 5000.0
    c, _ = fit(model, [ds], **(kw | {"seed": 12}))
    assert c.start_costs[1:] != a.start_costs[1:]


def test_bounds_errors():
    model = PaperBoucWen()
    ds = _stroke_data()
    with pytest.raises(BoundsError, match=r"bounds for 'c0': lower 10 > upper 5"):
        fit(model, [ds], free=["c0"], bounds={"c0": (10.0, 5.0)})
    with pytest.raises(BoundsError, match=r"start value of 'c0' = 2019.6 is not strictly inside"):
        fit(model, [ds], free=["c0"], bounds={"c0": (0.0, 1000.0)})
    with pytest.raises(BoundsError, match=r"unknown parameter 'cc'"):
        fit(model, [ds], free=["c0"], bounds={"cc": (0.0, 1.0)})


def test_parameter_space_round_trip():
    vals = {"a": 2.0, "b": -3.0, "c": 0.7, "d": 5.0, "e": 1.0}
    space = ParameterSpace.create(
        vals, ["a", "b", "c", "d"], {"a": (0.0, np.inf), "b": (-np.inf, 0.0), "c": (0.0, 1.0)}
    )
    theta = space.vector(vals)
    assert_allclose(np.asarray(space.from_u(space.to_u(theta))), theta, rtol=1e-13)
    extreme = np.asarray(space.from_u(np.array([-40.0, -40.0, 40.0, 3.0])))
    assert extreme[0] >= 0.0 and extreme[1] <= 0.0 and 0.0 <= extreme[2] <= 1.0
    assert space.fixed == {"e": 1.0}


def test_adam_through_the_simulator_then_lm_polish():
    # First-order path for large data: Adam on the free-run loss of the paper model, then
    # LM from where Adam stopped reaches the noise-free truth.
    model = PaperBoucWen()
    truth = model.defaults()
    proto = RigProtocol(fs_hz=1000.0, n_cycles=2, force_noise_rel=0.0, currents_a=(0.0, 3.0))
    data = generate_rig_data(model, truth, proto, seed=0)
    free = ["c0", "c1", "k0", "k1", "alpha", "gamma", "zeta"]
    start = {k: truth[k] * (1.2 if i % 2 == 0 else 0.8) for i, k in enumerate(free)}
    kw = {"init": start, "free": free, "weighting": "peak", "with_covariance": False}
    res, _ = fit(model, data, method="adam", adam_steps=120, learning_rate=0.03, **kw)
    assert res.cost < 1e-4 * res.history[0]
    for k in ("c0", "alpha"):
        assert abs(res.params[k] / truth[k] - 1.0) < 0.02, k
    res2, _ = fit(model, data, method="lm", **(kw | {"init": res.params}))
    assert_allclose([res2.params[k] for k in free], [truth[k] for k in free], rtol=1e-3)


def test_parameters_on_a_bound_are_reported():
    # Truth c0 = 2019.6 with an upper bound of 1500: the fit ends on the bound.
    model = PaperBoucWen()
    truth = model.defaults()
    proto = RigProtocol(
        fs_hz=1000.0, n_cycles=2, force_noise_rel=0.0, frequencies_hz=(4.0,), currents_a=(0.0, 3.0)
    )
    data = generate_rig_data(model, truth, proto, seed=0)
    res, _ = fit(
        model,
        data,
        init=truth | {"c0": 1000.0},
        free=["c0", "alpha"],
        bounds={"c0": (0.0, 1500.0)},
        max_iter=60,
        with_covariance=False,
    )
    assert res.at_bound == ("c0",)
    assert 1499.0 < res.params["c0"] <= 1500.0
