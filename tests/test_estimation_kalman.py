"""The shared Kalman stack on a model with direct feedthrough ``z = H x + D u + v``.

References: filterpy's ``KalmanFilter`` fed ``z - D u`` (it has no feedthrough),
``scipy.linalg.solve_discrete_are``, and a textbook Rauch-Tung-Striebel recursion with
inputs written out here (Rauch, Tung and Striebel, AIAA J. 3(8), 1965).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import scipy.linalg
from filterpy.kalman import KalmanFilter

from estimation.kalman import (
    KalmanState,
    kalman_smooth,
    kf_predict,
    kf_update,
    riccati_gains,
    rts_smooth,
    steady_state_gain,
)
from estimation.linear import DiscreteGaussianModel
from tests.conftest import assert_allclose

CASES = [(2, 1, 1, 0), (4, 2, 3, 1)]  # states, inputs, measurements, seed
N_STEPS = 60


def _model(n, m, q, seed):
    rng = np.random.default_rng(seed)
    f = rng.normal(size=(n, n))
    f *= 0.9 / np.max(np.abs(np.linalg.eigvals(f)))
    lq, lr = rng.normal(size=(n, n)), rng.normal(size=(q, q))
    model = DiscreteGaussianModel.from_matrices(
        F=f,
        B=rng.normal(size=(n, m)),
        Q=0.1 * lq @ lq.T + 0.01 * np.eye(n),
        H=rng.normal(size=(q, n)),
        R=0.2 * lr @ lr.T + 0.05 * np.eye(q),
        dt=0.01,
        D=rng.normal(size=(q, m)),
    )
    assert np.abs(np.asarray(model.D)).min() > 0.0
    zs = rng.normal(size=(N_STEPS, q))
    us = rng.normal(size=(N_STEPS, m))
    return model, zs, us, np.zeros(n), np.eye(n)


def _filterpy(model, x0, p0):
    n, m, q = model.n_states, model.n_inputs, model.n_outputs
    kf = KalmanFilter(dim_x=n, dim_z=q, dim_u=m)
    kf.F, kf.B, kf.Q, kf.H, kf.R = (
        np.array(a, dtype=float) for a in (model.F, model.B, model.Q, model.H, model.R)
    )
    kf.x, kf.P = x0.copy(), p0.copy()
    return kf


def _textbook_rts(model, zs, us, x0, p0):
    f, b, q, h, d, r = (
        np.asarray(a) for a in (model.F, model.B, model.Q, model.H, model.D, model.R)
    )
    xf, pf, xp, pp = [], [], [x0], [p0]
    for z, u in zip(zs, us, strict=True):
        x, p = xp[-1], pp[-1]
        k = p @ h.T @ np.linalg.inv(h @ p @ h.T + r)
        x = x + k @ (z - d @ u - h @ x)
        p = (np.eye(len(x)) - k @ h) @ p
        xf.append(x)
        pf.append(p)
        xp.append(f @ x + b @ u)
        pp.append(f @ p @ f.T + q)
    xs, ps = list(xf), list(pf)
    for k in range(len(zs) - 2, -1, -1):
        c = pf[k] @ f.T @ np.linalg.inv(pp[k + 1])
        xs[k] = xf[k] + c @ (xs[k + 1] - xp[k + 1])
        ps[k] = pf[k] + c @ (ps[k + 1] - pp[k + 1]) @ c.T
    return np.array(xs), np.array(ps)


@pytest.mark.parametrize(("n", "m", "q", "seed"), CASES)
def test_shared_stack_with_feedthrough_matches_filterpy_and_scipy(n, m, q, seed):
    model, zs, us, x0, p0 = _model(n, m, q, seed)
    # predict / update: the JAX twin against filterpy on z - D u, step by step
    kf = _filterpy(model, x0, p0)
    state = KalmanState(jnp.asarray(x0), jnp.asarray(p0))
    update = jax.jit(kf_update)
    predict = jax.jit(kf_predict)
    d = np.asarray(model.D)
    gains = []
    for z, u in zip(zs, us, strict=True):
        kf.update(z - d @ u)
        state = update(model, state, jnp.asarray(z), jnp.asarray(u))
        gains.append(kf.K.copy())
        assert_allclose(state.x, kf.x, rtol=1e-10, atol=1e-10 * np.abs(kf.x).max())
        assert_allclose(state.P, kf.P, rtol=1e-10, atol=1e-12)
        kf.predict(u=u)
        state = predict(model, state, jnp.asarray(u))
        assert_allclose(state.x, kf.x, rtol=1e-10, atol=1e-10 * np.abs(kf.x).max())
    # the gain schedule is filterpy's sequence of gains
    ks, _ = jax.jit(riccati_gains, static_argnums=2)(model, jnp.asarray(p0), N_STEPS)
    assert_allclose(ks, np.array(gains), rtol=1e-10, atol=1e-12)
    # DARE: the scipy solution, and the point filterpy's recursion converges to
    k_ss, p_ss = steady_state_gain(model)
    f, h, qq, r = (np.asarray(a) for a in (model.F, model.H, model.Q, model.R))
    assert_allclose(p_ss, scipy.linalg.solve_discrete_are(f.T, h.T, qq, r), rtol=1e-10)
    for _ in range(2000):
        kf.predict(u=np.zeros(m))
        kf.update(np.zeros(q))
    assert_allclose(k_ss, kf.K, rtol=1e-10, atol=1e-12)
    # RTS: the batch smoother and the smoother on filtered posteriors against the textbook
    xs_ref, ps_ref = _textbook_rts(model, zs, us, x0, p0)
    xf, pf, xs, ps = kalman_smooth(model, zs, us, x0, p0)
    assert_allclose(xs, xs_ref, rtol=1e-10, atol=1e-10 * np.abs(xs_ref).max())
    assert_allclose(ps, ps_ref, rtol=1e-10, atol=1e-12)
    xs2, ps2 = rts_smooth(model, xf, pf, us)
    assert_allclose(xs2, xs_ref, rtol=1e-10, atol=1e-10 * np.abs(xs_ref).max())
    assert_allclose(ps2, ps_ref, rtol=1e-10, atol=1e-12)
