"""The plant interface shared by the quarter car and the full vehicle.

A plant is an immutable module with one dynamics signature::

    xdot = plant.rhs(x, u, road, params)

``x`` is laid out as ``[q (n_positions), dq/dt (n_positions), damper states]``
(named by :attr:`Plant.state_names`), ``u`` the commanded coil current(s) [A] and
``road`` the road displacement(s) under the tyre(s) [m]. Positions are measured
from the static equilibrium on a level road at height 0.

Concrete plants implement the abstract methods; :meth:`Plant.initial_state` (static
equilibrium on the road) and :meth:`Plant.linearize` (the one
:class:`workbench.linear.LinearModel`, by ``jax.jacfwd``) are built from them.
"""

from __future__ import annotations

import abc
from typing import Any, ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp

from workbench.linear import LinearModel
from workbench.validate import ParameterError

__all__ = ["STATE_LIMIT", "Plant"]

STATE_LIMIT = 1e3  # default |state| bound (m, m/s, rad, A) of a plant without its own


class Plant(eqx.Module):
    """Abstract plant: dynamics, observation, named signals and their linearisation.

    Class attributes
    ----------------
    state_names : names of the state entries, in order (defines the state order).
    n_positions : number of generalised coordinates ``q`` at the front of ``x``.
    input_names : names of the current commands (one per damper).
    road_names : names of the road inputs (one per tyre).
    linear_outputs_names : outputs of :meth:`linear_outputs`, flattened, in order.
    """

    state_names: ClassVar[tuple[str, ...]]
    n_positions: ClassVar[int]
    input_names: ClassVar[tuple[str, ...]]
    road_names: ClassVar[tuple[str, ...]]

    # -- what every plant implements -------------------------------------------------

    @abc.abstractmethod
    def rest_state(self, params) -> jax.Array:
        """Static equilibrium on a level road at height 0, damper states at rest."""

    @abc.abstractmethod
    def initial_command(self, params) -> jax.Array:
        """Current command(s) before the first control instant [A]."""

    @abc.abstractmethod
    def rhs(self, x: jax.Array, u: jax.Array, road: jax.Array, params) -> jax.Array:
        """State derivative ``dx/dt``."""

    @abc.abstractmethod
    def damper_force(self, x: jax.Array, params) -> jax.Array:
        """Force of each damper [N], positive when it resists extension."""

    @abc.abstractmethod
    def accelerations(self, x: jax.Array, f_damper: jax.Array, road: jax.Array, params):
        """``d^2 q / dt^2`` with the damper forces given (the mechanical equations)."""

    @abc.abstractmethod
    def observe(self, x: jax.Array, xdot: jax.Array, road: jax.Array, params) -> Any:
        """The true-state observation a controller sees (an ``Obs`` named tuple)."""

    @abc.abstractmethod
    def signals(self, x: jax.Array, xdot: jax.Array, road: jax.Array, params) -> dict:
        """Named output signals (SI units, angles in rad) at one instant."""

    @abc.abstractmethod
    def linear_outputs(self, x, acc, f_damper, road, params) -> dict[str, jax.Array]:
        """Outputs of the linear model: named arrays from the state, the accelerations
        ``acc`` of ``q``, the damper forces and the road."""

    # -- built from the above --------------------------------------------------------

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    def state_limits(self) -> tuple[float, ...]:
        """Bound per state entry (SI) on the distance from the static equilibrium on the
        road under the tyres (:func:`workbench.simulate.road_reference`): a state beyond
        it, well outside anything a car on a road can reach, is taken as a diverged
        integration. Concrete plants set their own; the default is ``STATE_LIMIT`` =
        1e3 for every entry."""
        return (STATE_LIMIT,) * len(self.state_names)

    def state_index(self, name: str) -> int:
        """Position of the state called ``name`` in ``x``."""
        try:
            return self.state_names.index(name)
        except ValueError:
            raise ParameterError(
                f"{type(self).__name__} has no state {name!r}; states: "
                f"{', '.join(self.state_names)}"
            ) from None

    def road_array(self, road: Any) -> jax.Array:
        """``road`` broadcast to the plant's road shape (one entry per tyre)."""
        shape = () if len(self.road_names) == 1 else (len(self.road_names),)
        return jnp.broadcast_to(jnp.asarray(road, dtype=float), shape)

    def initial_state(self, params, road0: Any = None) -> jax.Array:
        """Static equilibrium on the road at height(s) ``road0`` [m] (level road at 0 if
        ``None``), zero velocities, damper states at rest.

        The positions solve ``d^2 q/dt^2 = 0`` at zero velocity, which is linear in
        ``q`` there: one Newton step from the rest state is exact.
        """
        if road0 is None:
            return self.rest_state(params)
        # One compiled call: run op by op, the Jacobian of the full vehicle's rhs costs
        # hundreds of small compilations (seconds) on every call from Python.
        return _static_equilibrium(self, params, self.road_array(road0))

    def static_response(self, params) -> tuple[jax.Array, jax.Array]:
        """``(x_rest, S)`` with ``initial_state(params, r) = x_rest + S r`` for road heights
        ``r`` (the equilibrium is affine in the road while the tyres touch it); ``S`` has
        shape ``(n_states, n_roads)``. For quantities needed at every instant (the state
        limits, state feedback) without a Newton step each time."""
        return _static_response(self, params, self.road_array(0.0))

    def _flat_outputs(self, x, acc, f, road, params) -> jax.Array:
        out = self.linear_outputs(x, acc, f, road, params)
        return jnp.concatenate([jnp.atleast_1d(v) for v in out.values()])

    def output_names(self, params) -> tuple[str, ...]:
        """Names of the linear model's outputs (vector outputs as ``name[i]``)."""
        x = self.rest_state(params)
        r = self.road_array(0.0)
        f = self.damper_force(x, params)
        out = self.linear_outputs(x, jnp.zeros(self.n_positions), f, r, params)
        names: list[str] = []
        for k, v in out.items():
            size = int(jnp.size(v))
            names += [k] if jnp.ndim(v) == 0 else [f"{k}[{i}]" for i in range(size)]
        return tuple(names)

    def linearize(
        self,
        params,
        x_eq: jax.Array | None = None,
        u_eq: jax.Array | None = None,
        road_eq: Any = 0.0,
        *,
        input: str = "current",
    ) -> LinearModel:
        """Jacobians of the plant at ``(x_eq, u_eq, road_eq)`` as a :class:`LinearModel`.

        Parameters
        ----------
        params : the plant's parameters.
        x_eq : operating state (default: :meth:`initial_state` on ``road_eq``).
        u_eq : operating current command(s) [A] (default :meth:`initial_command`).
        road_eq : operating road height(s) [m].
        input : ``"current"``: the full state and the current command(s) as input;
            ``"force"``: the mechanical states ``[q, dq/dt]`` with the damper forces
            [N] as input (for force-based design; the damper's states are dropped).
        """
        r_eq = self.road_array(road_eq)
        x_eq = self.initial_state(params, r_eq) if x_eq is None else jnp.asarray(x_eq)
        if x_eq.shape != (self.n_states,):
            raise ParameterError(
                f"{type(self).__name__}.linearize: x_eq has shape {x_eq.shape}; expected "
                f"({self.n_states},)"
            )
        u_eq = self.initial_command(params) if u_eq is None else u_eq
        u_eq = jnp.broadcast_to(jnp.asarray(u_eq, dtype=float), (len(self.input_names),))
        u_eq = u_eq if len(self.input_names) > 1 else u_eq.reshape(())
        n = self.n_positions
        names = self.output_names(params)
        if input == "current":

            def f(x, u, r):
                return self.rhs(x, u, r, params)

            def y(x, u, r):
                acc = self.rhs(x, u, r, params)[n : 2 * n]
                return self._flat_outputs(x, acc, self.damper_force(x, params), r, params)

            x_op, u_op = x_eq, u_eq
            state_names, input_names = self.state_names, self.input_names
        elif input == "force":
            f_eq = self.damper_force(x_eq, params)

            def full(xm):
                return x_eq.at[: 2 * n].set(xm)

            def f(xm, fd, r):
                acc = self.accelerations(full(xm), fd, r, params)
                return jnp.concatenate([xm[n:], acc])

            def y(xm, fd, r):
                acc = self.accelerations(full(xm), fd, r, params)
                return self._flat_outputs(full(xm), acc, fd, r, params)

            x_op, u_op = x_eq[: 2 * n], f_eq
            state_names = self.state_names[: 2 * n]
            input_names = tuple(f"force_{s}" for s in self.input_names)
        else:
            raise ParameterError(
                f"{type(self).__name__}.linearize: input = {input!r}; allowed: current, force"
            )

        def as2d(m, rows):
            return jnp.reshape(m, (rows, -1))

        a, b, g = jax.jacfwd(f, argnums=(0, 1, 2))(x_op, u_op, r_eq)
        c, d, e = jax.jacfwd(y, argnums=(0, 1, 2))(x_op, u_op, r_eq)
        nx, ny = len(state_names), len(names)
        return LinearModel(
            A=as2d(a, nx),
            B=as2d(b, nx),
            G=as2d(g, nx),
            C=as2d(c, ny),
            D=as2d(d, ny),
            D_road=as2d(e, ny),
            x_eq=x_op,
            u_eq=jnp.atleast_1d(u_op),
            r_eq=jnp.atleast_1d(r_eq),
            state_names=tuple(state_names),
            input_names=tuple(input_names),
            road_names=self.road_names,
            output_names=names,
            input=input,
        )


def _equilibrium(plant, params, r0):
    x = plant.rest_state(params)
    n = plant.n_positions
    u0 = plant.initial_command(params)

    def acc(q, r):
        xq = x.at[:n].set(q)
        return plant.rhs(xq, u0, r, params)[n : 2 * n]

    q0 = x[:n]
    jac = jax.jacfwd(acc)(q0, r0)
    # The shift from the level-road rest state that the road alone causes.
    shift = -jnp.linalg.solve(jac, acc(q0, r0) - acc(q0, jnp.zeros_like(r0)))
    return x.at[:n].add(shift)


@eqx.filter_jit
def _static_equilibrium(plant, params, r0):
    return _equilibrium(plant, params, r0)


@eqx.filter_jit
def _static_response(plant, params, r0):
    x_rest = _equilibrium(plant, params, r0)
    sens = jax.jacfwd(lambda r: _equilibrium(plant, params, r))(r0)
    return x_rest, sens.reshape(plant.n_states, -1)
