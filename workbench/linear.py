"""The one linear-model type: a plant linearised about an operating point.

Continuous time, deviations from the operating point ``(x_eq, u_eq, r_eq)``::

    dx' = A dx + B du + G dr
    dy  = C dx + D du + D_road dr

``u`` is the plant's input (the commanded coil currents, or the damper forces for a
model built with ``input="force"``, or an estimator's known inputs for a model built
from its matrices with ``input="known"``), ``r`` the road displacement(s) under the
tyre(s) and ``y`` the named outputs. :meth:`workbench.plant.Plant.linearize` builds
it by ``jax.jacfwd`` of the plant's own equations, so every estimator and every
model-based controller works on the same matrices as the simulator.

:meth:`LinearModel.discretize` gives the exact zero-order-hold discretisation of
both inputs (one matrix exponential of ``[[A, B, G], [0, 0, 0]] dt``).
"""

from __future__ import annotations

import functools
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import jax.scipy.linalg as jsl
import numpy as np

from workbench.validate import ParameterError

__all__ = ["DiscreteLinearModel", "LinearModel", "small_matvec", "van_loan", "zoh"]

INPUT_KINDS = ("current", "force", "known")


@functools.partial(jax.jit, static_argnums=2)  # one compile, not one per eager operation
def zoh(a: jax.Array, b: jax.Array, dt: float) -> tuple[jax.Array, jax.Array]:
    """Exact zero-order-hold discretisation: ``(e^{A dt}, int_0^dt e^{A s} ds B)``."""
    n, m = a.shape[0], b.shape[1]
    blk = jnp.zeros((n + m, n + m), dtype=jnp.result_type(a, b, float))
    blk = blk.at[:n, :n].set(a).at[:n, n:].set(b)
    e = jsl.expm(blk * dt)
    return e[:n, :n], e[:n, n:]


def small_matvec(m: jax.Array, v: jax.Array) -> jax.Array:
    """``m @ v`` over the last axes as multiply-and-sum, for matrices of a few dozen entries.

    Inside the jitted closed loop on CPU every ``dot`` is a separate kernel with a
    fixed cost of the order of a microsecond, as much as several plant evaluations;
    written elementwise, XLA fuses the product with its neighbours. ``v`` may carry
    leading batch axes: ``(..., k) -> (..., n)`` for ``m`` of shape ``(n, k)``.
    """
    return jnp.sum(m * v[..., None, :], axis=-1)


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


def _check_shapes(owner: str, mats: dict[str, jax.Array], dims: dict[str, tuple[int, int]]):
    for name, want in dims.items():
        got = tuple(np.shape(mats[name]))
        if got != want:
            raise ParameterError(f"{owner}.{name} has shape {got}; expected {want}")


class LinearModel(eqx.Module):
    """Continuous-time linearisation of a plant (see the module docstring).

    Attributes
    ----------
    A : (n, n); B : (n, m) input; G : (n, p) road; C : (q, n); D : (q, m); D_road : (q, p).
    x_eq : (n,) operating state; u_eq : (m,) operating input; r_eq : (p,) operating road [m].
    state_names, input_names, road_names, output_names : names of the entries, in order.
    input : ``"current"`` (u in A) or ``"force"`` (u = damper forces in N, the damper's
        own states dropped from x), or ``"known"`` (an estimator's known inputs, see
        :meth:`from_matrices`).
    """

    A: jax.Array
    B: jax.Array
    G: jax.Array
    C: jax.Array
    D: jax.Array
    D_road: jax.Array
    x_eq: jax.Array
    u_eq: jax.Array
    r_eq: jax.Array
    state_names: tuple[str, ...] = eqx.field(static=True)
    input_names: tuple[str, ...] = eqx.field(static=True)
    road_names: tuple[str, ...] = eqx.field(static=True)
    output_names: tuple[str, ...] = eqx.field(static=True)
    input: str = eqx.field(static=True, default="current")

    def __check_init__(self) -> None:
        if self.input not in INPUT_KINDS:
            raise ParameterError(
                f"LinearModel.input = {self.input!r}; allowed: {', '.join(INPUT_KINDS)}"
            )
        n, m = len(self.state_names), len(self.input_names)
        p, q = len(self.road_names), len(self.output_names)
        mats = {k: getattr(self, k) for k in ("A", "B", "G", "C", "D", "D_road")}
        _check_shapes(
            "LinearModel",
            mats,
            {"A": (n, n), "B": (n, m), "G": (n, p), "C": (q, n), "D": (q, m), "D_road": (q, p)},
        )

    @classmethod
    def from_matrices(
        cls,
        A,
        B,
        C,
        D=None,
        G=None,
        D_road=None,
        *,
        state_names: tuple[str, ...] | None = None,
        input_names: tuple[str, ...] | None = None,
        road_names: tuple[str, ...] | None = None,
        output_names: tuple[str, ...] | None = None,
        input: str = "known",
    ) -> LinearModel:
        """A model given by its matrices, about the zero operating point.

        For models written down rather than linearised (an estimator's process model).
        ``D``, ``G`` and ``D_road`` default to zeros (no road input when ``G`` is not
        given); names default to ``x0, x1, ...``, ``u0, ...``, ``r0, ...``, ``y0, ...``.
        """
        A, B, C = (jnp.asarray(m, dtype=float) for m in (A, B, C))
        n, m, q = A.shape[0], B.shape[1], C.shape[0]
        G = jnp.zeros((n, 0)) if G is None else jnp.asarray(G, dtype=float)
        p = G.shape[1]
        D = jnp.zeros((q, m)) if D is None else jnp.asarray(D, dtype=float)
        D_road = jnp.zeros((q, p)) if D_road is None else jnp.asarray(D_road, dtype=float)

        def names(given, prefix, k):
            return tuple(f"{prefix}{i}" for i in range(k)) if given is None else tuple(given)

        return cls(
            A=A,
            B=B,
            G=G,
            C=C,
            D=D,
            D_road=D_road,
            x_eq=jnp.zeros(n),
            u_eq=jnp.zeros(m),
            r_eq=jnp.zeros(p),
            state_names=names(state_names, "x", n),
            input_names=names(input_names, "u", m),
            road_names=names(road_names, "r", p),
            output_names=names(output_names, "y", q),
            input=input,
        )

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_inputs(self) -> int:
        return len(self.input_names)

    @property
    def n_outputs(self) -> int:
        return len(self.output_names)

    def state_index(self, name: str) -> int:
        """Position of the state called ``name``."""
        return _index("state", self.state_names, name)

    def output_index(self, name: str) -> int:
        """Position of the output called ``name``."""
        return _index("output", self.output_names, name)

    def outputs(self, names: tuple[str, ...] | list[str]) -> LinearModel:
        """The same model with only the outputs ``names``, in that order."""
        idx = jnp.asarray([self.output_index(n) for n in names], dtype=jnp.int32)
        return eqx.tree_at(
            lambda m: (m.C, m.D, m.D_road, m.output_names),
            self,
            (self.C[idx], self.D[idx], self.D_road[idx], tuple(names)),
        )

    def poles(self) -> np.ndarray:
        """Eigenvalues of ``A`` [1/s], sorted by magnitude (concrete models only)."""
        ev = np.linalg.eigvals(np.asarray(self.A, dtype=float))
        return ev[np.argsort(np.abs(ev))]

    def discretize(self, dt: float) -> DiscreteLinearModel:
        """Exact discretisation at the sample period ``dt`` [s], inputs and road held."""
        if not (isinstance(dt, int | float) and math.isfinite(dt) and dt > 0):
            raise ParameterError(f"LinearModel.discretize: dt = {dt!r} s must be a number > 0")
        m = self.n_inputs
        f, bg = zoh(self.A, jnp.concatenate([self.B, self.G], axis=1), float(dt))
        return DiscreteLinearModel(
            F=f,
            B=bg[:, :m],
            G=bg[:, m:],
            C=self.C,
            D=self.D,
            D_road=self.D_road,
            dt=float(dt),
            continuous=self,
        )


class DiscreteLinearModel(eqx.Module):
    """``dx_{k+1} = F dx_k + B du_k + G dr_k``, ``dy_k = C dx_k + D du_k + D_road dr_k``.

    ``dt`` [s] is the sample period; ``continuous`` the model it came from (names,
    operating point), or ``None`` for a model given directly in discrete time.
    """

    F: jax.Array
    B: jax.Array
    G: jax.Array
    C: jax.Array
    D: jax.Array
    D_road: jax.Array
    dt: float = eqx.field(static=True)
    continuous: LinearModel | None = None

    def __check_init__(self) -> None:
        if not (isinstance(self.dt, int | float) and math.isfinite(self.dt) and self.dt > 0):
            raise ParameterError(
                f"DiscreteLinearModel.dt = {self.dt!r} s must be a finite number > 0"
            )
        n = np.shape(self.F)[0] if np.ndim(self.F) else 0
        m, p, q = (
            np.shape(x)[i] if np.ndim(x) == 2 else -1
            for x, i in ((self.B, 1), (self.G, 1), (self.C, 0))
        )
        mats = {k: getattr(self, k) for k in ("F", "B", "G", "C", "D", "D_road")}
        _check_shapes(
            "DiscreteLinearModel",
            mats,
            {"F": (n, n), "B": (n, m), "G": (n, p), "C": (q, n), "D": (q, m), "D_road": (q, p)},
        )

    @classmethod
    def from_matrices(cls, F, B, C, dt: float, D=None, G=None, D_road=None):
        """A model given directly in discrete time (``continuous = None``); ``D``, ``G``,
        ``D_road`` default to zeros (no road input when ``G`` is not given)."""
        F, B, C = (jnp.asarray(m, dtype=float) for m in (F, B, C))
        n, m, q = F.shape[0], B.shape[1], C.shape[0]
        G = jnp.zeros((n, 0)) if G is None else jnp.asarray(G, dtype=float)
        D = jnp.zeros((q, m)) if D is None else jnp.asarray(D, dtype=float)
        D_road = jnp.zeros((q, G.shape[1])) if D_road is None else jnp.asarray(D_road, dtype=float)
        return cls(F=F, B=B, G=G, C=C, D=D, D_road=D_road, dt=dt, continuous=None)

    @property
    def rate_hz(self) -> float:
        return 1.0 / self.dt

    @property
    def n_states(self) -> int:
        return int(np.shape(self.F)[0])

    @property
    def n_inputs(self) -> int:
        return int(np.shape(self.B)[1])

    @property
    def n_outputs(self) -> int:
        return int(np.shape(self.C)[0])


def _index(what: str, names: tuple[str, ...], name: str) -> int:
    try:
        return names.index(name)
    except ValueError:
        raise ParameterError(
            f"no {what} named {name!r}; the model has: {', '.join(names)}"
        ) from None
