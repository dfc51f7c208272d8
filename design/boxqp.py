"""A box-constrained QP solver in JAX: the QP-MPC's twin of OSQP inside jitted loops.

Solves ``min 1/2 x'Hx + q'x`` subject to ``lo <= x <= hi`` (``H`` positive definite)
by the primal-dual active-set method of Hintermüller, Ito & Kunisch (2002, SIAM J.
Optim. 13(3), 865-888; for box constraints it is a semismooth Newton method). Each
iteration fixes the variables of the current active sets at their bounds, solves the
equality-constrained QP of the free ones (one dense linear solve), and updates the sets
from the multipliers ``nu = -(H x + q)``:

    active at hi:  nu_i + c (x_i - hi_i) > 0,    active at lo:  nu_i + c (x_i - lo_i) < 0.

The method stops at the exact solution once the sets repeat (finite termination); from
the previous control step's sets (a warm start) that takes one to three iterations on
the QP-MPC's problems. The loop stops when the sets repeat or after ``iterations``
updates (a ``lax.while_loop``: it traces, jits and vmaps, where it runs until every
member of the batch has stopped; it has no reverse-mode derivative). A result whose
sets still changed at the last update is reported as not converged, and the caller
falls back to a safe law.

With ``implicit=True`` the loop runs on constants (``stop_gradient``) and the solution
is solved once more on its final sets, in the differentiated arguments: at a solution
whose active sets are locally constant (strict complementarity) this is the derivative
of the QP's minimiser in ``H``, ``q``, ``lo`` and ``hi`` (the free variables solve the
free block, the active ones follow their bounds), so forward and reverse mode reach
the QP's data through the step (tuning the QP-MPC's weights, :mod:`design.tuning`).
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

__all__ = ["BoxQPResult", "box_qp"]


class BoxQPResult(NamedTuple):
    """The solution ``x``, the final active sets (bool masks, the next warm start), and
    whether the sets had settled (``converged``)."""

    x: jax.Array
    at_lo: jax.Array
    at_hi: jax.Array
    converged: jax.Array


def _solve_on_sets(H, q, lo, hi, at_lo, at_hi):
    """The minimiser with the active variables held at their bounds."""
    free = ~(at_lo | at_hi)
    x_act = jnp.where(at_hi, hi, jnp.where(at_lo, lo, 0.0))
    # the free block of H, with the identity on the fixed rows: one solve gives both
    M = jnp.where(free[:, None] & free[None, :], H, 0.0) + jnp.diag(jnp.where(free, 0.0, 1.0))
    rhs = jnp.where(free, -q - H @ x_act, x_act)
    return jnp.linalg.solve(M, rhs)


def box_qp(
    H: jax.Array,
    q: jax.Array,
    lo: jax.Array,
    hi: jax.Array,
    at_lo: jax.Array | None = None,
    at_hi: jax.Array | None = None,
    *,
    iterations: int = 8,
    c: float = 1.0,
    implicit: bool = False,
) -> BoxQPResult:
    """Solve the box QP by at most ``iterations`` primal-dual active-set steps (module
    docstring).

    Parameters
    ----------
    H : (n, n) positive definite; ``q``, ``lo``, ``hi`` : (n,), ``lo <= hi``.
    at_lo, at_hi : the starting active sets (bool, (n,)); empty when not given.
    iterations : the most set updates (linear solves), >= 1.
    c : the weight of the primal infeasibility in the set update (scale of ``H``'s
        diagonal; the QP-MPC scales ``H`` to a unit diagonal).
    implicit : differentiable in ``H``, ``q``, ``lo``, ``hi`` (module docstring); one
        more linear solve.
    """
    if iterations < 1:
        raise ValueError(f"iterations = {iterations} must be >= 1")
    if implicit:
        sg = jax.lax.stop_gradient
        res = box_qp(sg(H), sg(q), sg(lo), sg(hi), at_lo, at_hi, iterations=iterations, c=c)
        x = _solve_on_sets(H, q, lo, hi, res.at_lo, res.at_hi)
        return res._replace(x=x)
    fixed = lo >= hi  # a box of zero width: held at lo, never switched to hi
    at_lo = fixed if at_lo is None else (at_lo | fixed)
    at_hi = jnp.zeros(q.shape, bool) if at_hi is None else (at_hi & ~at_lo)

    def update(sets):
        a_lo, a_hi = sets
        x = _solve_on_sets(H, q, lo, hi, a_lo, a_hi)
        nu = jnp.where(a_lo | a_hi, -(H @ x + q), 0.0)
        new_hi = (nu + c * (x - hi) > 0.0) & ~fixed
        new_lo = ((nu + c * (x - lo) < 0.0) & ~new_hi) | fixed
        return x, new_lo, new_hi

    def cond(carry):
        k, _, _, _, changed = carry
        return changed & (k < iterations)

    def body(carry):
        k, a_lo, a_hi, _, _ = carry
        x, n_lo, n_hi = update((a_lo, a_hi))
        changed = jnp.any(n_lo != a_lo) | jnp.any(n_hi != a_hi)
        return k + 1, n_lo, n_hi, x, changed

    # x belongs to the sets that went into the last update; when that update left them
    # unchanged, x is the exact solution
    x0 = jnp.zeros(q.shape, q.dtype)
    _, a_lo, a_hi, x, changed = jax.lax.while_loop(
        cond, body, (jnp.int32(0), at_lo, at_hi, x0, jnp.bool_(True))
    )
    return BoxQPResult(x, a_lo, a_hi, ~changed & jnp.all(jnp.isfinite(x)))
