"""The QP-MPC (:class:`design.mpc.QPMPC`) to C through OSQP's own code generation.

OSQP (1.x) generates its embedded solver for the QP that :meth:`QPMPC.init` sets up
(``OSQP.codegen(..., parameters="vectors")``: the Hessian and the constraint matrix are
fixed data, each step updates only ``q``, ``l`` and ``u``). Around it this module
generates ``NAME.h`` / ``NAME.c``: the QP's vectors from the one affine map
``[q; span] = g_c + g_z z`` of :meth:`QPMPC._qp` (``z``: the state's deviation from the
operating point, the controllable force now with the coil lag, the road held over the
horizon, the previous plan shifted), the warm start from the shifted plan, the solve,
and the force-to-current inversion of the first move.

What differs from the Python step, by OSQP's embedded mode: no solution polishing and
no adaptive rho (both need a refactorisation, absent with vector updates), so the C
solution is OSQP's ADMM iterate at ``eps_abs`` / ``eps_rel``, not the polished one; on a
solver failure the C gives ``I_min`` and ``solved = 0`` (the Python step falls back to
sky-hook). OSQP's workspace is its generated global ``PREFIXsolver``: mutable state
outside the caller's struct, one controller per program.

OSQP's generated sources do not compile with ``-std=c99 -Wall -Wextra -Werror
-pedantic -O2`` (OSQP 1.1.3, gcc 12.2): 15 diagnostics in 5 files, none in our wrapper,
which is compiled with :data:`design.export.harness.GCC_FLAGS`:

- ``-Wmissing-field-initializers``: ``PREFIX_workspace.c`` (3: the generated
  ``OSQPCscMatrix`` initialisers leave out the field ``owned``);
- ``-Wunused-function``: ``csc_utils.c`` (3: ``prea_int_vec_copy``, ``prea_vec_copy``,
  ``int_vec_set_scalar``), ``kkt.c`` (2: ``_kkt_shifts_param1``, ``_kkt_shifts_param2``);
- ``-Wunused-parameter`` (4) and ``-Wempty-body`` (2): ``error.c`` (``_osqp_error``
  and ``_osqp_error_line`` with printing compiled out);
- ``-Wparentheses``: ``auxil.c`` (1: ``from_setup && adaptive_rho < 0 || ...`` in the
  settings check).

They are compiled with :data:`OSQP_FLAGS`. :mod:`design.export.qp_mpc` is the
self-contained export (no OSQP, caller-owned state, the strict flags, float32 too),
the one ``workbench export`` writes.
"""

from __future__ import annotations

import subprocess
import tempfile
from pathlib import Path
from typing import Any

import numpy as np

from design.export.codegen import CField, Constant, CProgram, ExportError
from design.export.harness import GCC_FLAGS, CModule, driver_source, find_gcc
from design.export.qp_mpc import mpc_inputs, mpc_outputs
from design.mpc import QPMPC

__all__ = ["OSQP_FLAGS", "MPCModule", "compile_mpc", "mpc_program"]

# the strictest flags OSQP 1.1's generated sources pass (checked in the tests)
OSQP_FLAGS = ("-std=c99", "-pedantic", "-Werror", "-O2")


def _ints(name: str, values) -> str:
    vals = ", ".join(str(int(v)) for v in np.ravel(values))
    return "static const int {C}_" + f"{name}[{np.size(values)}] = " + "{" + vals + "};\n"


def mpc_program(ctrl: QPMPC, prefix: str = "qp_mpc", rate_hz: float = 400.0) -> CProgram:
    """Our side of the QP-MPC export (float64): the QP vectors, the OSQP calls and the
    current; :func:`compile_mpc` adds OSQP's generated solver.

    Parameters
    ----------
    ctrl : design.mpc.QPMPC
        Built with ``solver="osqp"`` and without preview.
    prefix : str
        C prefix of our names; OSQP's are ``PREFIX_`` too (``PREFIX_solver``).
    rate_hz : float
        The controller rate [Hz] the QP was built for (``qp_mpc``'s ``control_rate_hz``).

    Raises
    ------
    ExportError
        For another solver, a preview controller or non-finite data.
    """
    if not isinstance(ctrl, QPMPC):
        raise ExportError(f"controller type {type(ctrl).__name__} is not a QPMPC")
    if ctrl.solver != "osqp":
        raise ExportError(
            f"QPMPC.solver = {ctrl.solver!r} does not export; allowed: 'osqp' (OSQP's "
            "code generation)"
        )
    if ctrl.preview:
        raise ExportError("QPMPC.preview = True does not export yet; allowed: False")
    md = ctrl.model
    ns, m, nu = md.x_eq.size, md.m, md.n_u
    nr = np.size(md.r_eq)
    nz = md.g_z.shape[1]
    for name in ("g_c", "g_z", "x_eq", "f_span", "j_span", "i_min", "i_max", "i_gain"):
        if not np.all(np.isfinite(getattr(md, name))):
            raise ExportError(f"QPMPC.model.{name} is not finite")
    n_fc = m if md.lag else 0
    if nz != ns + n_fc + md.hold_idx.size + nu:
        raise ExportError(f"QPMPC.model.g_z has {nz} columns; the layout needs a different z")
    consts = (
        Constant("X_EQ", md.x_eq, "operating state (plant state units)"),
        Constant("R_EQ_M", np.ravel(md.r_eq), "road at the operating point [m]"),
        Constant("G_C", md.g_c, "[q; span] = G_C + G_Z z, kN (scaled)"),
        Constant("G_Z", md.g_z, "see G_C"),
        Constant("F_SPAN_N", md.f_span, "span F(I_max) - F(I_min) at x_eq [N]"),
        Constant("J_SPAN", md.j_span, "its change per unit of state"),
        Constant("I_MIN_A", md.i_min, "current limits [A]"),
        Constant("I_MAX_A", md.i_max),
        Constant("INV_SPAN_PER_A", md.inv_span, "1 / (I_max - I_min), 0 where equal"),
        Constant("I_GAIN_A", md.i_gain, "(I_max - I_min) * 1e3: current per span, from kN"),
        Constant("SPAN_TOL_N", md.span_tol, "spans below this leave the damper at I_min"),
    )
    helpers = (
        '\n#include "osqp.h"\n#include "{P}_workspace.h"\n\n'
        + _ints("COIL_IDX", md.coil_idx)
        + _ints("HOLD_IDX", md.hold_idx)
    )
    fc = (
        "for (j = 0; j < NM; ++j) {\n"
        "    z[NS + j] = span_now[j] * ((x[{C}_COIL_IDX[j]] - {C}_I_MIN_A[j]) "
        "* {C}_INV_SPAN_PER_A[j]);\n}\n"
        if md.lag
        else ""
    )
    step = f"""enum {{ NS = {ns}, NM = {m}, NU = {nu}, NR = {nr}, NZ = {nz}, NF = {n_fc},
    NH = {md.hold_idx.size} }};
const {{R}} *x = in->x_plant;
{{R}} z[NZ], out_v[2 * NU], lo[NU], hi[NU], span_now[NM], warm[NU], r0[NR], acc, d, i;
OSQPInt status;
const OSQPFloat *sol;
int j, k;
for (j = 0; j < NS; ++j) {{
    z[j] = x[j] - {{C}}_X_EQ[j];
}}
for (j = 0; j < NM; ++j) {{
    acc = {{C}}_F_SPAN_N[j];
    for (k = 0; k < NS; ++k) {{
        acc += {{C}}_J_SPAN[j][k] * z[k];
    }}
    span_now[j] = acc;
}}
{fc}for (j = 0; j < NR; ++j) {{
    r0[j] = in->road_m[j] - {{C}}_R_EQ_M[j];
}}
for (j = 0; j < NH; ++j) {{
    z[NS + NF + j] = r0[{{C}}_HOLD_IDX[j]];
}}
/* the previous plan shifted by one step, its last move repeated */
for (j = 0; j < NU - NM; ++j) {{
    warm[j] = s->plan_kn[NM + j];
}}
for (j = 0; j < NM; ++j) {{
    warm[NU - NM + j] = s->plan_kn[NU - NM + j];
}}
for (j = 0; j < NU; ++j) {{
    z[NS + NF + NH + j] = warm[j];
}}
for (j = 0; j < 2 * NU; ++j) {{
    acc = {{C}}_G_C[j];
    for (k = 0; k < NZ; ++k) {{
        acc += {{C}}_G_Z[j][k] * z[k];
    }}
    out_v[j] = acc;
}}
for (j = 0; j < NU; ++j) {{
    lo[j] = out_v[NU + j] < ZERO ? out_v[NU + j] : ZERO;
    hi[j] = out_v[NU + j] > ZERO ? out_v[NU + j] : ZERO;
}}
osqp_update_data_vec(&{{P}}_solver, out_v, lo, hi);
osqp_warm_start(&{{P}}_solver, warm, OSQP_NULL);
osqp_solve(&{{P}}_solver);
status = {{P}}_solver.info->status_val;
sol = {{P}}_solver.solution->x;
out->iterations = (uint32_t){{P}}_solver.info->iter;
out->solved = (uint8_t)(status == OSQP_SOLVED);
for (j = 0; j < NU; ++j) {{
    out->solved = (uint8_t)(out->solved && isfinite(sol[j]));
}}
if (out->solved) {{
    for (j = 0; j < NU; ++j) {{
        s->plan_kn[j] = sol[j];
    }}
}}
for (j = 0; j < NM; ++j) {{
    d = span_now[j];
    out->force_kn[j] = s->plan_kn[j];
    out->span_n[j] = d;
    i = {{C}}_I_MIN_A[j];
    if (out->solved && ABS(d) > {{C}}_SPAN_TOL_N[j]) {{
        i += s->plan_kn[j] * {{C}}_I_GAIN_A[j] / d;
    }}
    i = i < {{C}}_I_MIN_A[j] ? {{C}}_I_MIN_A[j] : (i > {{C}}_I_MAX_A[j] ? {{C}}_I_MAX_A[j] : i);
    out->current_a[j] = i;
}}
s->n_steps++;
"""
    init = (
        "int j;\nOSQPFloat zero[" + str(2 * nu) + "];\n"
        "for (j = 0; j < " + str(nu) + "; ++j) {\n    s->plan_kn[j] = ZERO;\n}\n"
        "for (j = 0; j < " + str(2 * nu) + "; ++j) {\n    zero[j] = ZERO;\n}\n"
        "/* OSQP's iterates at rest, as a freshly set-up solver */\n"
        "osqp_warm_start(&{P}_solver, zero, zero);\n"
        "s->n_steps = 0u;\n"
    )

    def ind(t: str) -> str:
        return "".join(("    " + x if x.strip() else x) for x in t.splitlines(True))

    return CProgram(
        prefix=prefix,
        precision="float64",
        law=f"QP-MPC (horizon {ctrl.horizon}, OSQP embedded)",
        rate_hz=float(rate_hz),
        inputs=mpc_inputs(ns, nr),
        outputs=mpc_outputs(
            m, solved="1: OSQP solved; 0: I_min given", iterations="OSQP's ADMM iterations"
        ),
        state=(
            CField("plan_kn", nu, doc="the last solution (controllable forces) [kN]"),
            CField("n_steps", ctype="uint32_t", doc="steps since init (wraps)"),
        ),
        constants=consts,
        init_body=ind(init),
        step_body=ind(step),
        helpers=helpers,
        gains={"law": "qp_mpc", "horizon": ctrl.horizon, "solver": "osqp"},
    )


class MPCModule(CModule):
    """A compiled QP-MPC export (:class:`~design.export.harness.CModule`; OSQP's
    workspace is global, so one replay at a time per module)."""

    folder: Path


def _run(gcc: str, args: list[str], cwd: Path) -> None:
    res = subprocess.run([gcc, *args], cwd=cwd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise ExportError(f"gcc {' '.join(args)} failed:\n{res.stdout}{res.stderr}")


def compile_mpc(
    ctrl: QPMPC,
    prefix: str = "qp_mpc",
    folder: str | Path | None = None,
    rate_hz: float = 400.0,
) -> MPCModule:
    """Generate OSQP's solver for ``ctrl`` (:meth:`QPMPC.init`'s OSQP problem, vector
    updates), our wrapper, compile both with gcc and load them.

    Raises
    ------
    ExportError
        Without gcc, when OSQP's code generation fails, or when gcc rejects a source.
    """
    gcc = find_gcc()
    if gcc is None:
        raise ExportError("gcc not found on PATH: compiling the generated C needs gcc")
    program = mpc_program(ctrl, prefix, rate_hz)
    folder = Path(tempfile.mkdtemp(prefix="wb_mpc_") if folder is None else folder)
    folder.mkdir(parents=True, exist_ok=True)
    state: dict[str, Any] = ctrl.init(ctrl.plant, ctrl.params)
    osqp_dir = folder / "osqp"
    try:
        state["osqp"].codegen(
            str(osqp_dir), parameters="vectors", prefix=f"{prefix}_", force_rewrite=True
        )
    except Exception as exc:  # OSQP raises plain exceptions
        raise ExportError(f"OSQP's code generation failed: {exc}") from exc
    p = prefix
    (folder / f"{p}.h").write_text(program.header({"source": "compile_mpc"}))
    (folder / f"{p}.c").write_text(program.source())
    (folder / f"{p}_driver.c").write_text(driver_source(program))
    inc = ["-I", "osqp/inc/public", "-I", "osqp/inc/private", "-I", "osqp"]
    objs = []
    for src in sorted([*osqp_dir.glob("src/*.c"), osqp_dir / f"{p}_workspace.c"]):
        obj = f"osqp_{src.stem}.o"
        _run(
            gcc, [*OSQP_FLAGS, "-fPIC", *inc, "-c", str(src.relative_to(folder)), "-o", obj], folder
        )
        objs.append(obj)
    for name in (p, f"{p}_driver"):
        _run(gcc, [*GCC_FLAGS, "-fPIC", *inc, "-c", f"{name}.c", "-o", f"{name}.o"], folder)
    lib = folder / f"lib{p}.so"
    _run(gcc, ["-shared", f"{p}.o", f"{p}_driver.o", *objs, "-o", lib.name, "-lm"], folder)
    return MPCModule(program, folder, lib)
