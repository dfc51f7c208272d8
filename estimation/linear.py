"""Linear-Gaussian models and their exact discretisation.

The deterministic part is the workbench's one linear-model type,
:class:`workbench.linear.LinearModel` (continuous) and
:class:`workbench.linear.DiscreteLinearModel` (discrete); the classes here add the
noise. Continuous model (unit-free here; the builders state units)::

    x' = A x + B u + L w,       E[w(t) w(s)^T] = Qc delta(t - s)   (two-sided intensity)
    z_k = H x_k + D u_k + v_k,  E[v_k v_k^T] = R

with ``H`` the model's output matrix ``C``. ``u`` is held constant over each sample
period (zero-order hold).

:func:`discretize` gives ``F = e^{A dt}``, ``B_d = int_0^dt e^{A s} ds B`` (one
matrix exponential of the block ``[[A, B], [0, 0]]``) and the process-noise
covariance ``Q = int_0^dt e^{A s} L Qc L^T e^{A^T s} ds`` by Van Loan's method
(C. F. Van Loan, "Computing integrals involving the matrix exponential",
IEEE Trans. Autom. Control 23(3), 1978).
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.linalg

from workbench.linear import DiscreteLinearModel, LinearModel, small_matvec, van_loan, zoh
from workbench.validate import ParameterError, is_concrete

__all__ = [
    "BACKENDS",
    "DiscreteGaussianModel",
    "LinearGaussianModel",
    "check_covariance",
    "discretize",
    "small_matvec",
    "van_loan",
    "zoh",
]

BACKENDS = ("jax", "numpy")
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


class _SystemView(eqx.Module):
    """The deterministic part's matrices and sizes, read through ``self.system``."""

    @property
    def B(self) -> jax.Array:
        return self.system.B

    @property
    def H(self) -> jax.Array:
        return self.system.C

    @property
    def D(self) -> jax.Array:
        return self.system.D

    @property
    def n_states(self) -> int:
        return self.system.n_states

    @property
    def n_inputs(self) -> int:
        return self.system.n_inputs

    @property
    def n_outputs(self) -> int:
        return self.system.n_outputs


class LinearGaussianModel(_SystemView):
    """Continuous-time linear model with white process noise and sampled measurements.

    Attributes
    ----------
    system : the deterministic part (:class:`~workbench.linear.LinearModel`); its
        outputs ``C x + D u`` are the measurements.
    L : (n, p) noise input matrix.
    Qc : (p, p) two-sided intensity of the continuous white noise ``w``.
    R : (q, q) covariance of the sampled measurement noise.
    """

    system: LinearModel
    L: jax.Array
    Qc: jax.Array
    R: jax.Array

    def __check_init__(self) -> None:
        o = "LinearGaussianModel"
        n = self.system.n_states
        p = _check_matrix(o, "L", self.L, n, None)[1]
        check_covariance(o, "Qc", self.Qc, p)
        check_covariance(o, "R", self.R, self.system.n_outputs)
        for name in ("A", "B", "C", "D"):
            _check_matrix(o, f"system.{name}", getattr(self.system, name), None, None)

    @classmethod
    def from_matrices(cls, A, B, L, Qc, H, R, D=None, **names) -> LinearGaussianModel:
        """Model from its matrices; ``names`` go to :meth:`LinearModel.from_matrices`."""
        system = LinearModel.from_matrices(A, B, H, D, **names)
        return cls(system, jnp.asarray(L, dtype=float), jnp.asarray(Qc), jnp.asarray(R))

    @property
    def A(self) -> jax.Array:
        return self.system.A


class DiscreteGaussianModel(_SystemView):
    """``x_{k+1} = F x_k + B u_k + w_k``, ``z_k = H x_k + D u_k + v_k``.

    ``system`` is the deterministic part (:class:`~workbench.linear.DiscreteLinearModel`,
    ``H`` its ``C``); ``Q = cov(w_k)``, ``R = cov(v_k)``; ``dt`` [s] the sample period.
    """

    system: DiscreteLinearModel
    Q: jax.Array
    R: jax.Array

    def __check_init__(self) -> None:
        o = "DiscreteGaussianModel"
        check_covariance(o, "Q", self.Q, self.system.n_states)
        check_covariance(o, "R", self.R, self.system.n_outputs)
        for name in ("F", "B", "C", "D"):
            _check_matrix(o, f"system.{name}", getattr(self.system, name), None, None)

    @classmethod
    def from_matrices(cls, F, B, Q, H, R, dt: float, D=None) -> DiscreteGaussianModel:
        """Model given directly in discrete time (``D`` defaults to zeros)."""
        system = DiscreteLinearModel.from_matrices(F, B, H, dt, D=D)
        return cls(system, jnp.asarray(Q), jnp.asarray(R))

    @property
    def F(self) -> jax.Array:
        return self.system.F

    @property
    def dt(self) -> float:
        return self.system.dt

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.system.dt


def _van_loan_numpy(a: np.ndarray, w: np.ndarray, dt: float) -> np.ndarray:
    n = a.shape[0]
    vl = np.zeros((2 * n, 2 * n))
    vl[:n, :n] = -a
    vl[:n, n:] = w
    vl[n:, n:] = a.T
    ev = scipy.linalg.expm(vl * dt)
    q = ev[n:, n:].T @ ev[:n, n:]
    return 0.5 * (q + q.T)


def _discretize_numpy(system: LinearModel, gqg: np.ndarray, dt: float):
    a = np.asarray(system.A, dtype=float)
    bg = np.concatenate([np.asarray(system.B, float), np.asarray(system.G, float)], axis=1)
    n, k = bg.shape
    aug = np.zeros((n + k, n + k))
    aug[:n, :n] = a
    aug[:n, n:] = bg
    e = scipy.linalg.expm(aug * dt)
    return e[:n, :n], e[:n, n:], _van_loan_numpy(a, gqg, dt)


def discretize(
    model: LinearGaussianModel, dt: float, *, backend: str = "jax"
) -> DiscreteGaussianModel:
    """Exact discretisation at the sample period ``dt`` [s] (ZOH input, Van Loan noise).

    Parameters
    ----------
    model : the continuous model; its road input ``system.G``, if any, is held too.
    dt : sample period [s].
    backend : ``"jax"`` (default): ``jax.scipy.linalg.expm``, traceable;
        ``"numpy"``: ``scipy.linalg.expm`` and numpy products on concrete matrices,
        on the host. The two agree to rounding but not bit for bit, and a closed loop
        with switching laws turns a last-bit difference into visible metric changes:
        a filter keeps the backend its results are stated for.
    """
    if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
        raise ParameterError(f"discretize: dt = {dt!r} s must be a finite number > 0")
    if backend not in BACKENDS:
        raise ParameterError(f"discretize: backend = {backend!r}; allowed: {', '.join(BACKENDS)}")
    system = model.system
    if backend == "jax":
        sys_d = system.discretize(dt)
        a = jnp.asarray(system.A, dtype=float)
        g = jnp.asarray(model.L, dtype=float)
        q = van_loan(a, g @ jnp.asarray(model.Qc, dtype=float) @ g.T, dt)
    else:
        g = np.asarray(model.L, dtype=float)
        gqg = g @ np.asarray(model.Qc, dtype=float) @ g.T
        f, bg, q = _discretize_numpy(system, gqg, float(dt))
        m = system.n_inputs
        sys_d = DiscreteLinearModel(
            F=jnp.asarray(f),
            B=jnp.asarray(bg[:, :m]),
            G=jnp.asarray(bg[:, m:]),
            C=system.C,
            D=system.D,
            D_road=system.D_road,
            dt=float(dt),
            continuous=system,
        )
        q = jnp.asarray(q)
    return DiscreteGaussianModel(sys_d, q, jnp.asarray(model.R, dtype=float))
