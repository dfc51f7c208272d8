"""Linear-Gaussian models and their exact discretisation.

Continuous model (unit-free here; the builders state units)::

    x' = A x + B u + G w,    E[w(t) w(s)^T] = Qc delta(t - s)   (two-sided intensity)
    z_k = H x_k + v_k,       E[v_k v_k^T] = R

``u`` is held constant over each sample period (zero-order hold). Measurements
have no direct feedthrough of ``u``: sampled outputs pass an anti-alias low-pass
first, and modelling it (see :mod:`estimation.sensors`) makes them strictly proper.

:func:`discretize` gives ``F = e^{A dt}``, ``B_d = int_0^dt e^{A s} ds B`` (one
matrix exponential of the block ``[[A, B], [0, 0]]``) and the process-noise
covariance ``Q = int_0^dt e^{A s} G Qc G^T e^{A^T s} ds`` by Van Loan's method
(C. F. Van Loan, "Computing integrals involving the matrix exponential",
IEEE Trans. Autom. Control 23(3), 1978).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from workbench.validate import ParameterError, is_concrete

__all__ = [
    "DiscreteModel",
    "LinearGaussianModel",
    "check_covariance",
    "discretize",
    "small_matvec",
    "van_loan",
    "zoh",
]

SYMMETRY_RTOL = 1e-9  # relative asymmetry tolerated in a covariance
PSD_RTOL = 1e-9  # negative eigenvalues tolerated, relative to the largest one


def check_covariance(owner: str, name: str, value, n: int) -> None:
    """Raise :class:`ParameterError` unless ``value`` is a symmetric PSD ``n x n`` matrix.

    Symmetry is required to ``SYMMETRY_RTOL`` of the largest entry and the smallest
    eigenvalue must be ``>= -PSD_RTOL`` times the largest one. Tracers are not checked.
    """
    if tuple(np.shape(value)) != (n, n):
        raise ParameterError(
            f"{owner}.{name} has shape {tuple(np.shape(value))}; expected ({n}, {n})"
        )
    if not is_concrete(value):
        return
    m = np.asarray(value, dtype=float)
    if not np.all(np.isfinite(m)):
        raise ParameterError(f"{owner}.{name} has non-finite entries: {m}")
    scale = max(float(np.max(np.abs(m))), np.finfo(float).tiny)
    asym = float(np.max(np.abs(m - m.T)))
    if asym > SYMMETRY_RTOL * scale:
        i, j = np.unravel_index(np.argmax(np.abs(m - m.T)), m.shape)
        raise ParameterError(
            f"{owner}.{name} is not symmetric: entry ({i}, {j}) = {m[i, j]:.6g} but "
            f"({j}, {i}) = {m[j, i]:.6g}; max |M - M^T| = {asym:.3g} "
            f"(allowed <= {SYMMETRY_RTOL * scale:.3g}, i.e. {SYMMETRY_RTOL:g} x max |M|)"
        )
    eig = np.linalg.eigvalsh(0.5 * (m + m.T))
    lam_min, lam_max = float(eig[0]), float(max(eig[-1], 0.0))
    if lam_min < -PSD_RTOL * max(lam_max, np.finfo(float).tiny):
        raise ParameterError(
            f"{owner}.{name} is not positive semi-definite: smallest eigenvalue "
            f"{lam_min:.6g} (allowed >= {-PSD_RTOL * lam_max:.3g}, i.e. "
            f"-{PSD_RTOL:g} x largest eigenvalue {lam_max:.6g})"
        )


def _check_matrix(owner: str, name: str, value, rows: int | None, cols: int | None):
    """Check a 2-D finite matrix with the given (or any) number of rows/columns."""
    shape = tuple(np.shape(value))
    if (
        len(shape) != 2
        or (rows is not None and shape[0] != rows)
        or (cols is not None and shape[1] != cols)
    ):
        want = ("n" if rows is None else rows, "m" if cols is None else cols)
        raise ParameterError(f"{owner}.{name} has shape {shape}; expected a matrix {want}")
    if is_concrete(value) and not np.all(np.isfinite(np.asarray(value, dtype=float))):
        raise ParameterError(f"{owner}.{name} has non-finite entries")
    return shape


class LinearGaussianModel(eqx.Module):
    """Continuous-time linear model with white process noise and sampled measurements.

    Attributes
    ----------
    A : (n, n) state matrix; B : (n, m) known-input matrix; G : (n, p) noise input.
    Qc : (p, p) two-sided intensity of the continuous white noise ``w``.
    H : (q, n) measurement matrix; R : (q, q) covariance of the sampled measurement noise.
    """

    A: jax.Array
    B: jax.Array
    G: jax.Array
    Qc: jax.Array
    H: jax.Array
    R: jax.Array

    def __check_init__(self) -> None:
        o = "LinearGaussianModel"
        n = _check_matrix(o, "A", self.A, None, None)[0]
        _check_matrix(o, "A", self.A, n, n)
        _check_matrix(o, "B", self.B, n, None)
        p = _check_matrix(o, "G", self.G, n, None)[1]
        check_covariance(o, "Qc", self.Qc, p)
        q = _check_matrix(o, "H", self.H, None, n)[0]
        check_covariance(o, "R", self.R, q)

    @property
    def dim_x(self) -> int:
        return int(np.shape(self.A)[0])

    @property
    def dim_u(self) -> int:
        return int(np.shape(self.B)[1])

    @property
    def dim_z(self) -> int:
        return int(np.shape(self.H)[0])


class DiscreteModel(eqx.Module):
    """Discrete-time model ``x_{k+1} = F x_k + B u_k + w_k``, ``z_k = H x_k + v_k``.

    ``Q = cov(w_k)``, ``R = cov(v_k)``; ``dt`` [s] is the sample period it was built for.
    """

    F: jax.Array
    B: jax.Array
    Q: jax.Array
    H: jax.Array
    R: jax.Array
    dt: float = eqx.field(static=True)

    def __check_init__(self) -> None:
        o = "DiscreteModel"
        if not (isinstance(self.dt, int | float) and math.isfinite(self.dt) and self.dt > 0):
            raise ParameterError(f"{o}.dt = {self.dt!r} s must be a finite number > 0")
        n = _check_matrix(o, "F", self.F, None, None)[0]
        _check_matrix(o, "F", self.F, n, n)
        _check_matrix(o, "B", self.B, n, None)
        check_covariance(o, "Q", self.Q, n)
        q = _check_matrix(o, "H", self.H, None, n)[0]
        check_covariance(o, "R", self.R, q)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt

    @property
    def dim_x(self) -> int:
        return int(np.shape(self.F)[0])

    @property
    def dim_u(self) -> int:
        return int(np.shape(self.B)[1])

    @property
    def dim_z(self) -> int:
        return int(np.shape(self.H)[0])


def small_matvec(m: jax.Array, v: jax.Array) -> jax.Array:
    """``m @ v`` over the last axes as multiply-and-sum, for matrices of a few dozen entries.

    Inside the jitted closed loop on CPU every ``dot`` is a separate kernel with a
    fixed cost of the order of a microsecond, as much as several plant evaluations;
    written elementwise, XLA fuses the product with its neighbours. ``v`` may carry
    leading batch axes: ``(..., k) -> (..., n)`` for ``m`` of shape ``(n, k)``.
    """
    return jnp.sum(m * v[..., None, :], axis=-1)


def zoh(a: jax.Array, b: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
    """Exact zero-order-hold discretisation: ``(e^{A dt}, int_0^dt e^{A s} ds B)``."""
    n, m = a.shape[0], b.shape[1]
    blk = jnp.zeros((n + m, n + m), dtype=jnp.result_type(a, b, float))
    blk = blk.at[:n, :n].set(a).at[:n, n:].set(b)
    e = jsl.expm(blk * dt)
    return e[:n, :n], e[:n, n:]


def van_loan(a: jax.Array, gqg: jax.Array, dt: float) -> jax.Array:
    """``int_0^dt e^{A s} W e^{A^T s} ds`` for ``W = G Qc G^T`` (Van Loan 1978, theorem 1).

    With ``C = [[-A, W], [0, A^T]] dt`` and ``e^C = [[., E12], [0, E22]]``:
    ``e^{A dt} = E22^T`` and the integral is ``E22^T E12``.
    """
    n = a.shape[0]
    blk = jnp.zeros((2 * n, 2 * n), dtype=jnp.result_type(a, gqg, float))
    blk = blk.at[:n, :n].set(-a).at[:n, n:].set(gqg).at[n:, n:].set(a.T)
    e = jsl.expm(blk * dt)
    q = e[n:, n:].T @ e[:n, n:]
    return 0.5 * (q + q.T)


def discretize(model: LinearGaussianModel, dt: float) -> DiscreteModel:
    """Exact discretisation at the sample period ``dt`` [s] (ZOH input, Van Loan noise)."""
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise ParameterError(f"discretize: dt = {dt!r} s must be a finite number > 0")
    a = jnp.asarray(model.A, dtype=float)
    f, bd = zoh(a, jnp.asarray(model.B, dtype=float), dt)
    g = jnp.asarray(model.G, dtype=float)
    q = van_loan(a, g @ jnp.asarray(model.Qc, dtype=float) @ g.T, dt)
    return DiscreteModel(f, bd, q, jnp.asarray(model.H, float), jnp.asarray(model.R, float), dt)
