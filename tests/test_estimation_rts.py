"""Offline RTS smoother with known inputs (estimation issue: filterpy ``rts_smoother``).

References: filterpy's filter run step by step with the inputs, and an independent
textbook Rauch-Tung-Striebel recursion with inputs written out here (Rauch, Tung and
Striebel, AIAA J. 3(8), 1965):
``x_s[k] = x_f[k] + C_k (x_s[k+1] - F x_f[k] - B u_k)``, ``C_k = P_f[k] F^T P_p[k+1]^{-1}``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from estimation.kalman import ReferenceKalman, kalman_smooth
from estimation.linear import LinearGaussianModel, discretize
from tests.conftest import assert_allclose
from workbench.validate import ParameterError


def _model():
    """Unit mass pushed by a known force: p' = v, v' = u + w; position measured."""
    cont = LinearGaussianModel.from_matrices(
        A=jnp.array([[0.0, 1.0], [0.0, -0.5]]),
        B=jnp.array([[0.0], [1.0]]),
        L=jnp.array([[0.0], [1.0]]),
        Qc=jnp.array([[0.2]]),
        H=jnp.array([[1.0, 0.0]]),
        R=jnp.array([[0.01]]),
    )
    return discretize(cont, 0.05)


def _simulate(model, n, seed=0):
    rng = np.random.default_rng(seed)
    f, b, q, h, r = (np.asarray(m) for m in (model.F, model.B, model.Q, model.H, model.R))
    us = np.sin(np.arange(n) * 0.05 * 2.0) * 2.0
    x = np.zeros(2)
    xs, zs = [], []
    lq = np.linalg.cholesky(q)
    for k in range(n):
        xs.append(x)
        zs.append(h @ x + np.sqrt(r[0, 0]) * rng.normal(size=1))
        x = f @ x + b[:, 0] * us[k] + lq @ rng.normal(size=2)
    return np.array(xs), np.array(zs), us


def _textbook_rts(model, zs, us, x0, p0):
    f, b, q, h, r = (np.asarray(m) for m in (model.F, model.B, model.Q, model.H, model.R))
    n = len(zs)
    xf, pf, xp, pp = [], [], [x0], [p0]
    for k in range(n):
        x, p = xp[-1], pp[-1]
        s = h @ p @ h.T + r
        kk = p @ h.T @ np.linalg.inv(s)
        x = x + kk @ (zs[k] - h @ x)
        p = (np.eye(2) - kk @ h) @ p
        xf.append(x)
        pf.append(p)
        xp.append(f @ x + b[:, 0] * us[k])
        pp.append(f @ p @ f.T + q)
    xs, ps = list(xf), list(pf)
    for k in range(n - 2, -1, -1):
        c = pf[k] @ f.T @ np.linalg.inv(pp[k + 1])
        xs[k] = xf[k] + c @ (xs[k + 1] - xp[k + 1])
        ps[k] = pf[k] + c @ (ps[k + 1] - pp[k + 1]) @ c.T
    return np.array(xf), np.array(xs), np.array(ps)


def test_smoother_with_inputs_matches_textbook_and_filterpy():
    model = _model()
    truth, zs, us = _simulate(model, 600)
    x0, p0 = np.zeros(2), np.eye(2)
    xf, pf, xs, ps = kalman_smooth(model, zs, us, x0, p0)
    xf_ref, xs_ref, ps_ref = _textbook_rts(model, zs, us, x0, p0)
    assert_allclose(xf, xf_ref, rtol=1e-9, atol=1e-12)
    assert_allclose(xs, xs_ref, rtol=1e-9, atol=1e-12)
    assert_allclose(ps, ps_ref, rtol=1e-8, atol=1e-14)
    # filterpy stepping with the inputs gives the same filtered means
    ref = ReferenceKalman(model, x0, p0)
    for k in range(len(zs)):
        ref.update(zs[k])
        assert_allclose(ref.x, xf[k], rtol=1e-9, atol=1e-12)
        ref.predict(us[k])
    # smoothing uses the future: its error is lower than the filter's
    e_f = np.sqrt(np.mean((xf[:, 1] - truth[:, 1]) ** 2))
    e_s = np.sqrt(np.mean((xs[:, 1] - truth[:, 1]) ** 2))
    assert e_s < 0.8 * e_f
    # and its covariance says so
    assert np.all(ps[:-1, 1, 1] <= pf[:-1, 1, 1] + 1e-15)


def test_smoother_rejects_wrong_measurement_shape():
    model = _model()
    with pytest.raises(ParameterError, match=r"kalman_smooth: zs has shape \(10, 2\); expected"):
        kalman_smooth(model, np.zeros((10, 2)), np.zeros(10), np.zeros(2), np.eye(2))
