"""Linear Kalman filter: filterpy reference, pure JAX twin, steady state, RTS smoother.

The JAX twin (:func:`kf_predict`, :func:`kf_update`) performs the operations of
``filterpy.kalman.KalmanFilter.predict`` / ``update`` in the same order (Joseph
form of the covariance update), on the same :class:`~estimation.linear.DiscreteModel`
matrices, so the two agree to rounding; filterpy stays the reference.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg
from filterpy.kalman import KalmanFilter

from estimation.linear import DiscreteModel, check_covariance
from workbench.validate import ParameterError

__all__ = [
    "KalmanState",
    "ReferenceKalman",
    "check_measurement",
    "kf_gain",
    "kf_predict",
    "kf_update",
    "kf_update_steady",
    "rts_smooth",
    "steady_state_gain",
    "steady_step_matrix",
]


class KalmanState(NamedTuple):
    """Mean ``x`` (n,) and covariance ``P`` (n, n)."""

    x: jax.Array
    P: jax.Array


def check_measurement(owner: str, z, dim_z: int) -> None:
    """Raise :class:`ParameterError` unless ``z`` is a vector of ``dim_z`` entries.

    Shapes are static, so the check also runs while tracing.
    """
    shape = tuple(np.shape(z))
    if shape != (dim_z,):
        raise ParameterError(
            f"{owner}: measurement z has shape {shape}; the filter expects a vector of "
            f"{dim_z} entries, shape ({dim_z},)"
        )


def kf_predict(model: DiscreteModel, state: KalmanState, u: jax.Array) -> KalmanState:
    """Prior at the next sample: ``x = F x + B u``, ``P = F P F^T + Q``."""
    x = model.F @ state.x + model.B @ jnp.atleast_1d(u)
    p = model.F @ state.P @ model.F.T + model.Q
    return KalmanState(x, p)


def kf_gain(model: DiscreteModel, p: jax.Array) -> jax.Array:
    """Kalman gain ``K = P H^T (H P H^T + R)^{-1}`` for the prior covariance ``p``."""
    pht = p @ model.H.T
    return pht @ jnp.linalg.inv(model.H @ pht + model.R)


def kf_update(model: DiscreteModel, state: KalmanState, z: jax.Array) -> KalmanState:
    """Posterior after measurement ``z`` (Joseph form, as filterpy)."""
    check_measurement("kf_update", z, model.dim_z)
    h = model.H
    k = kf_gain(model, state.P)
    x = state.x + k @ (z - h @ state.x)
    i_kh = jnp.eye(model.dim_x, dtype=x.dtype) - k @ h
    p = i_kh @ state.P @ i_kh.T + k @ model.R @ k.T
    return KalmanState(x, p)


def kf_update_steady(model: DiscreteModel, gain: jax.Array, x: jax.Array, z: jax.Array):
    """Mean update with a given gain: ``x + K (z - H x)``."""
    check_measurement("kf_update_steady", z, model.dim_z)
    return x + gain @ (z - model.H @ x)


def steady_step_matrix(model: DiscreteModel, gain) -> np.ndarray:
    """``W`` with ``W [x_prior; z] = [x_post; F x_post]`` for a fixed gain ``K``.

    ``W = [[I - K H, K], [F (I - K H), F K]]``: the update and the input-free part
    of the prediction in one matrix-vector product (one kernel in the jitted loop;
    on CPU the loop's cost grows with the number of kernels more than with flops).
    """
    f, h, k = (np.asarray(m, dtype=float) for m in (model.F, model.H, gain))
    m = np.eye(model.dim_x) - k @ h
    return np.block([[m, k], [f @ m, f @ k]])


def steady_state_gain(model: DiscreteModel) -> tuple[np.ndarray, np.ndarray]:
    """Steady-state gain and prior covariance from the filter DARE.

    ``P = F P F^T - F P H^T (H P H^T + R)^{-1} H P F^T + Q`` solved by
    ``scipy.linalg.solve_discrete_are(F^T, H^T, Q, R)``; ``K = P H^T (H P H^T + R)^{-1}``.
    Needs ``R`` positive definite.
    """
    f, h, q, r = (np.asarray(m, dtype=float) for m in (model.F, model.H, model.Q, model.R))
    lam = np.linalg.eigvalsh(r)[0]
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
    """filterpy :class:`~filterpy.kalman.KalmanFilter` on a :class:`DiscreteModel`.

    A thin wrapper that checks the sizes of what it is given and otherwise calls
    filterpy (``self.kf``) unchanged.
    """

    def __init__(self, model: DiscreteModel, x0, p0) -> None:
        n, m, q = model.dim_x, model.dim_u, model.dim_z
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (n,):
            raise ParameterError(f"ReferenceKalman.x0 has shape {x0.shape}; expected ({n},)")
        check_covariance("ReferenceKalman", "P0", p0, n)
        self.model = model
        kf = KalmanFilter(dim_x=n, dim_z=q, dim_u=m)
        kf.F = np.array(model.F, dtype=float)
        kf.B = np.array(model.B, dtype=float)
        kf.Q = np.array(model.Q, dtype=float)
        kf.H = np.array(model.H, dtype=float)
        kf.R = np.array(model.R, dtype=float)
        kf.x = x0.copy()
        kf.P = np.array(p0, dtype=float)
        self.kf = kf

    def update(self, z) -> None:
        z = np.asarray(z, dtype=float)
        check_measurement("ReferenceKalman.update", z, self.model.dim_z)
        self.kf.update(z)

    def predict(self, u) -> None:
        u = np.atleast_1d(np.asarray(u, dtype=float))
        if u.shape != (self.model.dim_u,):
            raise ParameterError(
                f"ReferenceKalman.predict: input u has shape {u.shape}; expected "
                f"({self.model.dim_u},)"
            )
        self.kf.predict(u=u)

    @property
    def x(self) -> np.ndarray:
        return self.kf.x.copy()

    @property
    def P(self) -> np.ndarray:
        return self.kf.P.copy()

    @property
    def K(self) -> np.ndarray:
        return self.kf.K.copy()


def rts_smooth(model: DiscreteModel, zs, us, x0, p0):
    """Offline RTS smoothing with filterpy (``batch_filter`` then ``rts_smoother``).

    Sample ``k`` holds measurement ``zs[k]``; ``us[k]`` is the known input held from
    sample ``k`` to ``k + 1``. The filter updates first and then predicts, and
    ``x0, p0`` is the prior at sample 0.

    filterpy's ``rts_smoother`` has no input term, so the deterministic response to
    the inputs, ``d_{k+1} = F d_k + B u_k`` (``d_0 = 0``), is taken out of the
    measurements and added back to the smoothed means; for a linear model this is
    exact.

    Returns ``(x_filtered, P_filtered, x_smoothed, P_smoothed)``, means ``(N, n)``.
    """
    zs = np.asarray(zs, dtype=float)
    us = np.asarray(us, dtype=float).reshape(len(zs), -1)
    n_steps = zs.shape[0]
    if zs.ndim != 2 or zs.shape[1] != model.dim_z:
        raise ParameterError(f"rts_smooth: zs has shape {zs.shape}; expected (N, {model.dim_z})")
    if us.shape[1] != model.dim_u:
        raise ParameterError(f"rts_smooth: us has shape {us.shape}; expected (N, {model.dim_u})")
    f, b, h = (np.asarray(m, dtype=float) for m in (model.F, model.B, model.H))
    d = np.zeros((n_steps, model.dim_x))
    for k in range(n_steps - 1):
        d[k + 1] = f @ d[k] + b @ us[k]
    ref = ReferenceKalman(model, x0, p0)
    ref.kf.B = None  # the inputs are carried by d
    xs, ps, _, _ = ref.kf.batch_filter(zs - d @ h.T, update_first=True)
    # batch_filter with update_first stores posteriors; rts_smoother's F[k+1] maps k -> k+1.
    xsm, psm, _, _ = ref.kf.rts_smoother(xs, ps)
    return xs + d, ps, xsm + d, psm
