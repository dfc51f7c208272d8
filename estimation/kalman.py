"""Linear Kalman filter: filterpy reference, pure JAX twin, steady state, RTS smoother.

One stack for every filter of the workbench, on
:class:`~estimation.linear.DiscreteGaussianModel`::

    x_{k+1} = F x_k + B u_k + w_k,    z_k = H x_k + D u_k + v_k

The JAX twin (:func:`kf_predict`, :func:`kf_update`) performs the operations of
``filterpy.kalman.KalmanFilter.predict`` / ``update`` in the same order (Joseph form
of the covariance update), on the same matrices, so the two agree to rounding;
filterpy stays the reference (:class:`ReferenceKalman`). filterpy has no
feedthrough: both take the known part ``D u`` out of the measurement first.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from filterpy.kalman import KalmanFilter

from estimation.linear import DiscreteGaussianModel, check_covariance
from workbench.validate import ParameterError

__all__ = [
    "KalmanState",
    "ReferenceKalman",
    "check_measurement",
    "kalman_smooth",
    "kf_gain",
    "kf_predict",
    "kf_update",
    "kf_update_steady",
    "riccati_gains",
    "rts_smooth",
    "steady_state_gain",
    "steady_step_matrix",
]


class KalmanState(NamedTuple):
    """Mean ``x`` (n,) and covariance ``P`` (n, n)."""

    x: jax.Array
    P: jax.Array


def check_measurement(owner: str, z, n_outputs: int) -> None:
    """Raise :class:`ParameterError` unless ``z`` is a vector of ``n_outputs`` entries.

    Shapes are static, so the check also runs while tracing.
    """
    shape = tuple(np.shape(z))
    if shape != (n_outputs,):
        raise ParameterError(
            f"{owner}: measurement z has shape {shape}; the filter expects a vector of "
            f"{n_outputs} entries, shape ({n_outputs},)"
        )


def _known_part_removed(model: DiscreteGaussianModel, z: jax.Array, u) -> jax.Array:
    return z if u is None else z - model.D @ jnp.atleast_1d(u)


def kf_predict(model: DiscreteGaussianModel, state: KalmanState, u: jax.Array) -> KalmanState:
    """Prior at the next sample: ``x = F x + B u``, ``P = F P F^T + Q``."""
    x = model.F @ state.x + model.B @ jnp.atleast_1d(u)
    p = model.F @ state.P @ model.F.T + model.Q
    return KalmanState(x, p)


def kf_gain(model: DiscreteGaussianModel, p: jax.Array) -> jax.Array:
    """Kalman gain ``K = P H^T (H P H^T + R)^{-1}`` for the prior covariance ``p``."""
    pht = p @ model.H.T
    return pht @ jnp.linalg.inv(model.H @ pht + model.R)


def _joseph(model: DiscreteGaussianModel, p: jax.Array, k: jax.Array) -> jax.Array:
    i_kh = jnp.eye(model.n_states, dtype=p.dtype) - k @ model.H
    return i_kh @ p @ i_kh.T + k @ model.R @ k.T


def kf_update(
    model: DiscreteGaussianModel, state: KalmanState, z: jax.Array, u: jax.Array | None = None
) -> KalmanState:
    """Posterior after measurement ``z`` (Joseph form, as filterpy).

    ``u`` is the known input of the measurement (its part ``D u`` is taken out of
    ``z``); ``None`` for a model without feedthrough.
    """
    check_measurement("kf_update", z, model.n_outputs)
    k = kf_gain(model, state.P)
    x = state.x + k @ (_known_part_removed(model, z, u) - model.H @ state.x)
    return KalmanState(x, _joseph(model, state.P, k))


def kf_update_steady(
    model: DiscreteGaussianModel, gain: jax.Array, x: jax.Array, z: jax.Array, u=None
) -> jax.Array:
    """Mean update with a given gain: ``x + K (z - D u - H x)``."""
    check_measurement("kf_update_steady", z, model.n_outputs)
    return x + gain @ (_known_part_removed(model, z, u) - model.H @ x)


def riccati_gains(
    model: DiscreteGaussianModel, p0: jax.Array, n_steps: int
) -> tuple[jax.Array, jax.Array]:
    """Gains ``K_0 .. K_{n-1}`` of the time-varying filter and the prior covariance that
    follows the last step.

    Step 0 updates the prior covariance ``p0``; every later step predicts first. The
    gains do not depend on the data. ``n_steps`` must be static under ``jax.jit``.
    """
    if not (isinstance(n_steps, int) and n_steps >= 1):
        raise ParameterError(f"riccati_gains: n_steps = {n_steps!r} must be an integer >= 1")

    def step(p_prior, _):
        k = kf_gain(model, p_prior)
        p_post = _joseph(model, p_prior, k)
        return model.F @ p_post @ model.F.T + model.Q, k

    p_next, ks = jax.lax.scan(step, jnp.asarray(p0), None, length=n_steps)
    return ks, p_next


def steady_step_matrix(model: DiscreteGaussianModel, gain) -> np.ndarray:
    """``W`` with ``W [x_prior; z] = [x_post; F x_post]`` for a fixed gain ``K``.

    ``W = [[I - K H, K], [F (I - K H), F K]]``: the update and the input-free part
    of the prediction in one matrix-vector product (one kernel in the jitted loop;
    on CPU the loop's cost grows with the number of kernels more than with flops).
    ``z`` is the measurement with its known part ``D u`` removed.
    """
    f, h, k = (np.asarray(m, dtype=float) for m in (model.F, model.H, gain))
    m = np.eye(model.n_states) - k @ h
    return np.block([[m, k], [f @ m, f @ k]])


def steady_state_gain(model: DiscreteGaussianModel) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state gain and prior covariance from the filter DARE.

    ``P = F P F^T - F P H^T (H P H^T + R)^{-1} H P F^T + Q`` solved by
    ``scipy.linalg.solve_discrete_are(F^T, H^T, Q, R)``; ``K = P H^T (H P H^T + R)^{-1}``.
    Needs ``R`` positive definite. ``D`` does not enter (it shifts the mean only).
    """
    f, h, q, r = (np.asarray(m, dtype=float) for m in (model.F, model.H, model.Q, model.R))
    lam = np.linalg.eigvalsh(0.5 * (r + r.T))[0]
    if lam <= 0.0:
        raise ParameterError(
            f"steady_state_gain: R must be positive definite; smallest eigenvalue "
            f"{lam:.3g} (allowed > 0)"
        )
    p = scipy.linalg.solve_discrete_are(f.T, h.T, q, r)
    p = 0.5 * (p + p.T)
    s = h @ p @ h.T + r
    k = np.linalg.solve(s, h @ p).T
    return k, p


class ReferenceKalman:
    """filterpy :class:`~filterpy.kalman.KalmanFilter` on a :class:`DiscreteGaussianModel`.

    A thin wrapper that checks the sizes of what it is given, takes ``D u`` out of the
    measurement (filterpy has no feedthrough) and otherwise calls filterpy (``self.kf``)
    unchanged.
    """

    def __init__(self, model: DiscreteGaussianModel, x0, p0) -> None:
        n, m, q = model.n_states, model.n_inputs, model.n_outputs
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (n,):
            raise ParameterError(f"ReferenceKalman.x0 has shape {x0.shape}; expected ({n},)")
        check_covariance("ReferenceKalman", "P0", p0, n)
        self.model = model
        self._d = np.array(model.D, dtype=float)
        kf = KalmanFilter(dim_x=n, dim_z=q, dim_u=m)
        kf.F = np.array(model.F, dtype=float)
        kf.B = np.array(model.B, dtype=float)
        kf.Q = np.array(model.Q, dtype=float)
        kf.H = np.array(model.H, dtype=float)
        kf.R = np.array(model.R, dtype=float)
        kf.x = x0.copy()
        kf.P = np.array(p0, dtype=float)
        self.kf = kf

    def _input(self, where: str, u) -> np.ndarray:
        u = np.atleast_1d(np.asarray(u, dtype=float))
        if u.shape != (self.model.n_inputs,):
            raise ParameterError(
                f"ReferenceKalman.{where}: input u has shape {u.shape}; expected "
                f"({self.model.n_inputs},)"
            )
        return u

    def update(self, z, u=None) -> None:
        """filterpy ``update`` with ``z - D u`` (``u = None``: no feedthrough)."""
        z = np.asarray(z, dtype=float)
        check_measurement("ReferenceKalman.update", z, self.model.n_outputs)
        if u is not None:
            z = z - self._d @ self._input("update", u)
        self.kf.update(z)

    def predict(self, u) -> None:
        self.kf.predict(u=self._input("predict", u))

    @property
    def x(self) -> np.ndarray:
        return self.kf.x.copy()

    @property
    def P(self) -> np.ndarray:
        return self.kf.P.copy()

    @property
    def K(self) -> np.ndarray:
        return self.kf.K.copy()


def _rts_input_free(model: DiscreteGaussianModel, xs: np.ndarray, ps: np.ndarray):
    n = len(xs)
    f, q = (np.asarray(m, dtype=float) for m in (model.F, model.Q))
    kf = KalmanFilter(dim_x=model.n_states, dim_z=model.n_outputs)
    fs = np.broadcast_to(f, (n, *f.shape))
    qs = np.broadcast_to(q, (n, *q.shape))
    x_s, p_s, _, _ = kf.rts_smoother(xs, ps, Fs=fs, Qs=qs)
    return x_s, p_s


def _input_response(model: DiscreteGaussianModel, us: np.ndarray) -> np.ndarray:
    """``d_{k+1} = F d_k + B u_k``, ``d_0 = 0``: the deterministic response to the inputs."""
    f, b = (np.asarray(m, dtype=float) for m in (model.F, model.B))
    d = np.zeros((len(us), model.n_states))
    for k in range(1, len(us)):
        d[k] = f @ d[k - 1] + b @ us[k - 1]
    return d


def rts_smooth(model: DiscreteGaussianModel, xs, ps, us) -> tuple[np.ndarray, np.ndarray]:
    """Rauch-Tung-Striebel smoother on filtered posteriors (filterpy ``rts_smoother``).

    ``xs`` (N, n), ``ps`` (N, n, n): the filter's posteriors; ``us[k]`` (N, m): the
    known input of the prediction from ``k`` to ``k + 1`` (the last row is not used).
    filterpy's smoother has no input term, so the inputs are removed by superposition:
    the deterministic response to them is subtracted, the remainder smoothed and the
    response added back; for a linear model this is exact.

    Returns the smoothed means (N, n) and covariances (N, n, n).
    """
    xs, ps = (np.asarray(v, dtype=float) for v in (xs, ps))
    n, nx, m = len(xs), model.n_states, model.n_inputs
    us = np.asarray(us, dtype=float).reshape(n, -1)
    if xs.shape != (n, nx) or ps.shape != (n, nx, nx) or us.shape != (n, m):
        raise ParameterError(
            f"rts_smooth: xs {xs.shape}, ps {ps.shape}, us {us.shape} do not match "
            f"(N, {nx}), (N, {nx}, {nx}), (N, {m})"
        )
    x_u = _input_response(model, us)
    x_s, p_s = _rts_input_free(model, xs - x_u, ps)
    return x_s + x_u, p_s


def kalman_smooth(model: DiscreteGaussianModel, zs, us, x0, p0):
    """Offline filter and RTS smoother over a record (filterpy ``batch_filter`` and
    ``rts_smoother``).

    Sample ``k`` holds measurement ``zs[k] = H x_k + D us[k] + v_k``; ``us[k]`` is the
    known input held from sample ``k`` to ``k + 1``. The filter updates first and then
    predicts, and ``x0, p0`` is the prior at sample 0. The inputs are handled by
    superposition, as in :func:`rts_smooth`.

    Returns ``(x_filtered, P_filtered, x_smoothed, P_smoothed)``, means ``(N, n)``.
    """
    zs = np.asarray(zs, dtype=float)
    us = np.asarray(us, dtype=float).reshape(len(zs), -1)
    if zs.ndim != 2 or zs.shape[1] != model.n_outputs:
        raise ParameterError(
            f"kalman_smooth: zs has shape {zs.shape}; expected (N, {model.n_outputs})"
        )
    if us.shape[1] != model.n_inputs:
        raise ParameterError(
            f"kalman_smooth: us has shape {us.shape}; expected (N, {model.n_inputs})"
        )
    h, dm = (np.asarray(m, dtype=float) for m in (model.H, model.D))
    d = _input_response(model, us)
    ref = ReferenceKalman(model, x0, p0)
    ref.kf.B = None  # the inputs are carried by d
    xs, ps, _, _ = ref.kf.batch_filter(zs - d @ h.T - us @ dm.T, update_first=True)
    # batch_filter with update_first stores posteriors; rts_smoother's F[k+1] maps k -> k+1.
    xsm, psm = _rts_input_free(model, xs, ps)
    return xs + d, ps, xsm + d, psm
