"""The QP-MPC (:class:`design.mpc.QPMPC`) to self-contained C99, its box QP solved in C.

The generated step is the Python step of :class:`design.mpc.QPMPC`, with the QP
solved by the primal-dual active-set method of :mod:`design.boxqp` (Hintermüller, Ito
& Kunisch 2002, SIAM J. Optim. 13(3), 865-888) written out in C:

- the QP's data are ``const`` arrays in the header: the Hessian ``H`` (scaled to a
  unit diagonal, kN) and the one affine map ``[q; span] = G_C + G_Z z`` of
  :meth:`QPMPC._qp` (``z``: the state's deviation from the operating point, the
  controllable force now with the coil lag, the road held over the horizon, the
  previous plan shifted by one step);
- each PDAS iteration fixes the variables of the active sets at their bounds and
  solves the free ones by a Cholesky factorisation of the free block of ``H`` (a
  principal submatrix of a positive definite matrix: positive definite), then updates
  the sets from the multipliers ``nu = -(H x + q)`` with ``c = 1``, exactly as
  :func:`design.boxqp.box_qp`; it stops when the sets repeat (the exact solution) or
  after ``MAX_ITERATIONS`` updates;
- the warm start is the last plan and the last active sets, shifted by one step, in
  the caller-owned state struct;
- a step whose sets have not settled, or whose factorisation meets a non-positive
  pivot or a non-finite value, gives the on/off sky-hook current (eq. 4) from the
  plant state, keeps the plan, and counts the fallback in the state (``fallbacks``),
  as :class:`QPMPC` does in Python.

The code has no dynamic memory and no mutable global state (the factorisation's
scratch lives in the state struct), includes only ``<math.h>`` and ``<stdint.h>``, and
builds in float32 or float64 with ``gcc -std=c99 -Wall -Wextra -Werror -pedantic
-O2``. The Python ``solver`` of the controller (OSQP, DAQP, ProxQP) does not enter
the C: every one of them solves the same strictly convex QP, whose solution is unique.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from design.export.codegen import (
    CURRENT_RANGE_A,
    CField,
    Constant,
    CProgram,
    ExportError,
    check_precision,
    check_prefix,
)
from design.mpc import QPMPC

__all__ = ["MAX_ITERATIONS", "mpc_inputs", "mpc_outputs", "qp_mpc_program", "skyhook_rows"]

MAX_ITERATIONS = 30  # PDAS set updates per step before the sky-hook fallback


def skyhook_rows(plant, params, x_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(offset, rows)`` with ``[v_s; v_u] = offset + rows @ x`` of every damper: the
    sky-hook fallback's velocities, affine in the plant state (checked at a second
    state and a second road height).

    Raises
    ------
    ExportError
        When the plant's observed velocities are not affine in the state.
    """

    def vel(x, height=0.0):
        o = plant.observe(x, jnp.zeros_like(x), plant.road_array(height), params)
        return jnp.concatenate([jnp.reshape(o.v_s, (-1,)), jnp.reshape(o.v_u, (-1,))])

    x0 = jnp.asarray(x_ref, dtype=float)
    rows = np.asarray(jax.jacfwd(vel)(x0))
    offset = np.asarray(vel(x0)) - rows @ np.asarray(x0)
    probe = np.asarray(x0) + np.linspace(0.1, 0.7, x0.size)
    # the C reads them from the state alone: affine in it and free of the road
    for height in (0.0, 0.05):
        got = np.asarray(vel(jnp.asarray(probe), height))
        if not np.allclose(got, offset + rows @ probe, rtol=1e-12, atol=1e-12):
            raise ExportError(
                f"plant {type(plant).__name__}: the observed velocities v_s, v_u are not "
                "affine in the state alone; the sky-hook fallback of the exported QP-MPC "
                "needs them so"
            )
    return offset, rows


def _one(name: str, values: np.ndarray, lo: float, hi: float) -> float:
    v = np.asarray(values, dtype=float).ravel()
    if not np.all(v == v[0]):
        raise ExportError(f"QPMPC.model.{name} = {v.tolist()} differs per damper; allowed: one")
    if not (math.isfinite(v[0]) and lo <= v[0] <= hi):
        raise ExportError(f"QPMPC.model.{name} = {v[0]!r} is out of range; allowed: [{lo}, {hi}]")
    return float(v[0])


def _ints(name: str, values) -> str:
    vals = ", ".join(str(int(v)) for v in np.ravel(values))
    return "static const int {C}_" + f"{name}[{np.size(values)}] = " + "{" + vals + "};\n"


_HELPERS = """
/* Cholesky factor L (lower triangle packed by rows in work) of the free block of H, then
   the free variables: H_FF x_F = -q_F - H_FA x_A. Returns 0 on a pivot that is not
   positive or not finite (the step then falls back). */
static int solve_on_sets(const {R} q[NU], const {R} lo[NU], const {R} hi[NU],
    const uint8_t a_lo[NU], const uint8_t a_hi[NU], {R} *work, {R} x[NU])
{
    int fi[NU], nf = 0, a, b, k;
    {R} acc, y[NU];
    for (a = 0; a < NU; ++a) {
        if (a_hi[a]) {
            x[a] = hi[a];
        } else if (a_lo[a]) {
            x[a] = lo[a];
        } else {
            x[a] = ZERO;
            fi[nf++] = a;
        }
    }
    for (a = 0; a < nf; ++a) {
        for (b = 0; b <= a; ++b) {
            acc = {C}_HESSIAN[fi[a]][fi[b]];
            for (k = 0; k < b; ++k) {
                acc -= work[TRI(a) + k] * work[TRI(b) + k];
            }
            if (a == b) {
                if (!(acc > ZERO) || !isfinite(acc)) {
                    return 0;
                }
                work[TRI(a) + a] = SQRT(acc);
            } else {
                work[TRI(a) + b] = acc / work[TRI(b) + b];
            }
        }
    }
    /* right-hand side, forward then back substitution */
    for (a = 0; a < nf; ++a) {
        acc = -q[fi[a]];
        for (k = 0; k < NU; ++k) {
            if (a_lo[k] || a_hi[k]) {
                acc -= {C}_HESSIAN[fi[a]][k] * x[k];
            }
        }
        for (k = 0; k < a; ++k) {
            acc -= work[TRI(a) + k] * y[k];
        }
        y[a] = acc / work[TRI(a) + a];
    }
    for (a = nf - 1; a >= 0; --a) {
        acc = y[a];
        for (k = a + 1; k < nf; ++k) {
            acc -= work[TRI(k) + a] * x[fi[k]];
        }
        x[fi[a]] = acc / work[TRI(a) + a];
    }
    return 1;
}

/* The box QP min 1/2 x'Hx + q'x, lo <= x <= hi by primal-dual active-set updates
   (design.boxqp.box_qp, c = 1) from the sets in a_lo, a_hi; on return they hold the
   last update's sets. Returns 1 when the sets repeated (x exact), else 0. */
static int box_qp(const {R} q[NU], const {R} lo[NU], const {R} hi[NU], uint8_t a_lo[NU],
    uint8_t a_hi[NU], {R} *work, {R} x[NU], uint32_t *iterations)
{
    int j, k, changed = 1, ok = 1;
    uint8_t fixed[NU], n_lo, n_hi;
    {R} g, nu;
    *iterations = 0u;
    for (j = 0; j < NU; ++j) {
        fixed[j] = (uint8_t)(lo[j] >= hi[j]); /* zero width: held at lo */
        a_lo[j] = (uint8_t)(a_lo[j] || fixed[j]);
        a_hi[j] = (uint8_t)(a_hi[j] && !a_lo[j]);
    }
    while (changed && *iterations < (uint32_t)MAX_ITERATIONS) {
        ok = solve_on_sets(q, lo, hi, a_lo, a_hi, work, x);
        *iterations += 1u;
        if (!ok) {
            return 0;
        }
        changed = 0;
        for (j = 0; j < NU; ++j) {
            nu = ZERO;
            if (a_lo[j] || a_hi[j]) {
                g = q[j];
                for (k = 0; k < NU; ++k) {
                    g += {C}_HESSIAN[j][k] * x[k];
                }
                nu = -g;
            }
            n_hi = (uint8_t)((nu + (x[j] - hi[j]) > ZERO) && !fixed[j]);
            n_lo = (uint8_t)(((nu + (x[j] - lo[j]) < ZERO) && !n_hi) || fixed[j]);
            changed = changed || (n_lo != a_lo[j]) || (n_hi != a_hi[j]);
            a_lo[j] = n_lo;
            a_hi[j] = n_hi;
        }
    }
    for (j = 0; j < NU; ++j) {
        ok = ok && isfinite(x[j]);
    }
    return ok && !changed;
}
"""

_STEP = """const {R} *x = in->x_plant;
{R} z[NZ], out_v[2 * NU], lo[NU], hi[NU], span_now[NM], sol[NU], acc, d, i;
uint8_t a_lo[NU], a_hi[NU];
uint32_t iterations;
int j, k, ok;
for (j = 0; j < NS; ++j) {
    z[j] = x[j] - {C}_X_EQ[j];
}
for (j = 0; j < NM; ++j) {
    acc = {C}_F_SPAN_N[j];
    for (k = 0; k < NS; ++k) {
        acc += {C}_J_SPAN[j][k] * z[k];
    }
    span_now[j] = acc;
}
{FC}/* the road under the tyres, held over the horizon (G_Z sums its columns) */
for (j = 0; j < NR; ++j) {
    z[NS + NF + j] = in->road_m[j] - {C}_R_EQ_M[j];
}
/* the previous plan and active sets shifted by one step, the last move repeated */
for (j = 0; j < NU; ++j) {
    k = j < NU - NM ? NM + j : j;
    z[NS + NF + NR + j] = s->plan_kn[k];
    a_lo[j] = s->at_lo[k];
    a_hi[j] = s->at_hi[k];
}
for (j = 0; j < 2 * NU; ++j) {
    acc = {C}_G_C[j];
    for (k = 0; k < NZ; ++k) {
        acc += {C}_G_Z[j][k] * z[k];
    }
    out_v[j] = acc;
}
for (j = 0; j < NU; ++j) {
    lo[j] = out_v[NU + j] < ZERO ? out_v[NU + j] : ZERO;
    hi[j] = out_v[NU + j] > ZERO ? out_v[NU + j] : ZERO;
}
ok = box_qp(out_v, lo, hi, a_lo, a_hi, s->work, sol, &iterations);
for (j = 0; j < NU; ++j) {
    s->at_lo[j] = a_lo[j];
    s->at_hi[j] = a_hi[j];
}
out->iterations = iterations;
out->solved = (uint8_t)ok;
if (ok) {
    for (j = 0; j < NU; ++j) {
        s->plan_kn[j] = sol[j];
    }
} else {
    s->fallbacks++;
}
for (j = 0; j < NM; ++j) {
    /* the span the QP bounded the first move by: span_now's own map, so a move at its
       bound is exactly that span (fraction 1) or 0 in any precision; span_now rounds
       differently (in float32, by 8.9e-3 A of I_max at a span of 2.7 mN) */
    d = out_v[NU + j] * (({R})1000);
    out->force_kn[j] = s->plan_kn[j];
    out->span_n[j] = span_now[j];
    if (ok) {
        /* the affine law solved for the current; no authority (a zero span): I_min */
        i = {C}_I_MIN_A[j];
        if (ABS(d) > {C}_SPAN_TOL_N[j]) {
            i += (s->plan_kn[j] / out_v[NU + j]) * ({C}_I_MAX_A[j] - {C}_I_MIN_A[j]);
        }
        i = i < {C}_I_MIN_A[j] ? {C}_I_MIN_A[j] : (i > {C}_I_MAX_A[j] ? {C}_I_MAX_A[j] : i);
    } else {
        /* eq. (4) on the plant state: I_max where v_s (v_s - v_u) >= 0 */
        {R} v_s = {C}_SKY_OFFSET[j], v_u = {C}_SKY_OFFSET[NM + j];
        for (k = 0; k < NS; ++k) {
            v_s += {C}_SKY_ROWS[j][k] * x[k];
            v_u += {C}_SKY_ROWS[NM + j][k] * x[k];
        }
        i = v_s * (v_s - v_u) >= ZERO ? {C}_I_MAX_A[j] : {C}_I_MIN_A[j];
    }
    out->current_a[j] = i;
}
s->n_steps++;
"""

_INIT = """int j;
for (j = 0; j < NU; ++j) {
    s->plan_kn[j] = ZERO;
    s->at_lo[j] = 0u;
    s->at_hi[j] = 0u;
}
for (j = 0; j < NU * (NU + 1) / 2; ++j) {
    s->work[j] = ZERO;
}
s->fallbacks = 0u;
s->n_steps = 0u;
"""


def _indent(text: str) -> str:
    return "".join(("    " + line if line.strip() else line) for line in text.splitlines(True))


def mpc_inputs(n_states: int, n_roads: int) -> tuple[CField, ...]:
    """The exported QP-MPCs' input struct: the plant state and the road (both exports,
    so that one harness reads either)."""
    return (
        CField("x_plant", n_states, doc="plant state (the plant's state_names, SI units)"),
        CField("road_m", n_roads, doc="road height under each tyre"),
    )


def mpc_outputs(n_dampers: int, *, solved: str, iterations: str) -> tuple[CField, ...]:
    """The exported QP-MPCs' output struct; ``solved`` and ``iterations`` document what
    those two fields mean for the export's solver."""
    m = n_dampers
    return (
        CField("current_a", m, doc="current commands"),
        CField("force_kn", m, doc="the plan's first move: the controllable force [kN]"),
        CField("span_n", m, doc="the force span F(I_max) - F(I_min) now [N]"),
        CField("solved", ctype="uint8_t", doc=solved),
        CField("iterations", ctype="uint32_t", doc=iterations),
    )


def qp_mpc_program(
    ctrl: QPMPC,
    prefix: str = "qp_mpc",
    precision: str = "float32",
    rate_hz: float = 400.0,
    max_iterations: int = MAX_ITERATIONS,
) -> CProgram:
    """The self-contained C program of a QP-MPC (module docstring).

    Parameters
    ----------
    ctrl : design.mpc.QPMPC
        Without preview (any ``solver``: the C solves the same QP by PDAS).
    prefix : str
        C prefix of the names and files.
    precision : str
        ``"float32"`` or ``"float64"``: the one real type of the code.
    rate_hz : float
        The controller rate [Hz] the QP was built for (``qp_mpc``'s ``control_rate_hz``).
    max_iterations : int
        PDAS set updates per step (>= 1) before the sky-hook fallback.

    Raises
    ------
    ExportError
        For a preview controller, non-finite data, current limits outside [0, 3] A or
        ``i_min > i_max``, or a bad prefix, precision or iteration limit.
    """
    check_prefix(prefix)
    check_precision(precision)
    if not isinstance(ctrl, QPMPC):
        raise ExportError(f"controller type {type(ctrl).__name__} is not a QPMPC")
    if ctrl.preview:
        raise ExportError("QPMPC.preview = True does not export yet; allowed: False")
    if isinstance(max_iterations, bool) or not isinstance(max_iterations, int):
        raise ExportError(f"max_iterations = {max_iterations!r}; allowed: an integer >= 1")
    if max_iterations < 1:
        raise ExportError(f"max_iterations = {max_iterations!r}; allowed: an integer >= 1")
    md = ctrl.model
    ns, m, nu = md.x_eq.size, md.m, md.n_u
    nr = np.size(md.r_eq)
    nz = md.g_z.shape[1]
    for name in ("H", "g_c", "g_z", "x_eq", "f_span", "j_span", "i_gain", "span_tol"):
        if not np.all(np.isfinite(getattr(md, name))):
            raise ExportError(f"QPMPC.model.{name} is not finite")
    lo_a = _one("i_min", md.i_min, *CURRENT_RANGE_A)
    hi_a = _one("i_max", md.i_max, *CURRENT_RANGE_A)
    if lo_a > hi_a:
        raise ExportError(
            f"QPMPC.model.i_min = {lo_a} A exceeds i_max = {hi_a} A; allowed: i_min <= i_max"
        )
    n_fc = m if md.lag else 0
    if nz != ns + n_fc + md.hold_idx.size + nu:
        raise ExportError(f"QPMPC.model.g_z has {nz} columns; the layout needs a different z")
    # the C's current law divides the first move by its bound, the first span row of
    # [q; span] = G_C + G_Z z: that row must be span_now's map in kN, and nothing else
    rows0 = md.g_z[nu : nu + m]
    want = np.zeros_like(rows0)
    want[:, :ns] = md.j_span / 1e3
    if not (
        np.allclose(rows0, want, rtol=1e-12, atol=0.0)
        and np.allclose(md.g_c[nu : nu + m], md.f_span / 1e3, rtol=1e-12, atol=0.0)
    ):
        raise ExportError(
            "QPMPC.model.g_z, g_c: the first move's span row is not f_span + j_span (x - "
            "x_eq) in kN; the exported current law needs it so"
        )
    sky_off, sky_rows = skyhook_rows(ctrl.plant, ctrl.params, md.x_eq)
    # without preview the road of every step is the road now: its N + 1 column blocks
    # of g_z act on the same values and are summed once here
    g_z = np.zeros((md.g_z.shape[0], ns + n_fc + nr + nu))
    g_z[:, : ns + n_fc] = md.g_z[:, : ns + n_fc]
    roads = md.g_z[:, ns + n_fc : ns + n_fc + md.hold_idx.size]
    for j, r in enumerate(np.asarray(md.hold_idx, dtype=int)):
        g_z[:, ns + n_fc + r] += roads[:, j]
    g_z[:, ns + n_fc + nr :] = md.g_z[:, ns + n_fc + md.hold_idx.size :]
    consts = (
        Constant("X_EQ", md.x_eq, "operating state (plant state units)"),
        Constant("R_EQ_M", np.ravel(md.r_eq), "road at the operating point [m]"),
        Constant("HESSIAN", md.H, "the QP's Hessian, kN, scaled to a unit diagonal"),
        Constant("G_C", md.g_c, "[q; span] = G_C + G_Z z: q scaled as H, span in kN"),
        Constant("G_Z", g_z, "see G_C; z = [x - X_EQ, f_c now, road - R_EQ_M, plan shifted]"),
        Constant("F_SPAN_N", md.f_span, "span F(I_max) - F(I_min) at x_eq [N]"),
        Constant("J_SPAN", md.j_span, "its change per unit of state"),
        Constant("I_MIN_A", md.i_min, "current limits [A]"),
        Constant("I_MAX_A", md.i_max),
        Constant("INV_SPAN_PER_A", md.inv_span, "1 / (I_max - I_min), 0 where equal"),
        Constant("SPAN_TOL_N", md.span_tol, "spans below this leave the damper at I_min"),
        Constant("SKY_OFFSET", sky_off, "[v_s; v_u] = SKY_OFFSET + SKY_ROWS x [m/s]"),
        Constant("SKY_ROWS", sky_rows, "see SKY_OFFSET (the sky-hook fallback)"),
    )
    sqrt = "sqrtf" if precision == "float32" else "sqrt"
    helpers = (
        f"\nenum {{ NS = {ns}, NM = {m}, NU = {nu}, NR = {nr}, NZ = {g_z.shape[1]}, "
        f"NF = {n_fc}, MAX_ITERATIONS = {max_iterations} }};\n"
        f"#define SQRT(x) {sqrt}(x)\n"
        "#define TRI(a) ((a) * ((a) + 1) / 2) /* row a of a packed lower triangle */\n\n"
        + _ints("COIL_IDX", md.coil_idx)
        + _HELPERS
    )
    fc = (
        "for (j = 0; j < NM; ++j) {\n"
        "    z[NS + j] = span_now[j] * ((x[{C}_COIL_IDX[j]] - {C}_I_MIN_A[j]) "
        "* {C}_INV_SPAN_PER_A[j]);\n}\n"
        if md.lag
        else ""
    )
    if not md.lag:
        helpers = helpers.replace(_ints("COIL_IDX", md.coil_idx), "")
    gains = {
        "law": "qp_mpc",
        "horizon": int(ctrl.horizon),
        "coil_lag": bool(md.lag),
        "qp_solver": "pdas",
        "max_iterations": int(max_iterations),
        "i_min_a": lo_a,
        "i_max_a": hi_a,
        "n_states": int(ns),
        "n_dampers": int(m),
    }
    plant = type(ctrl.plant).__name__
    return CProgram(
        prefix=prefix,
        precision=precision,
        law=f"{plant} QP-MPC (horizon {ctrl.horizon}, box QP by primal-dual active sets)",
        rate_hz=float(rate_hz),
        inputs=mpc_inputs(ns, nr),
        outputs=mpc_outputs(
            m,
            solved="1: QP solved; 0: sky-hook fallback",
            iterations="active-set updates of this step",
        ),
        state=(
            CField("plan_kn", nu, doc="the last solution (controllable forces) [kN]"),
            CField("at_lo", nu, ctype="uint8_t", doc="its active set at the lower bound"),
            CField("at_hi", nu, ctype="uint8_t", doc="its active set at the upper bound"),
            CField("fallbacks", ctype="uint32_t", doc="steps that used sky-hook (wraps)"),
            CField("n_steps", ctype="uint32_t", doc="steps since init (wraps)"),
            CField(
                "work",
                nu * (nu + 1) // 2,
                doc="scratch: the packed Cholesky factor (no meaning between steps)",
            ),
        ),
        constants=consts,
        init_body=_indent(_INIT),
        step_body=_indent(_STEP.replace("{FC}", fc)),
        helpers=helpers,
        gains=gains,
    )
