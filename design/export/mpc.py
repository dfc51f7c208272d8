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
solution is OSQP's ADMM iterate, not the polished one. The generated solver therefore
stops at ``eps_abs = eps_rel =`` :data:`GENERATED_EPS` (1e-9; ``compile_mpc(...,
eps=)``), tighter than the Python controller's 1e-7: the current divides the first
move by the span, so at a span of a few mN the 1e-7 of ADMM's iterate alone moved it
by up to 2.4e-3 A against the polished solution. On a solver failure the C gives
``I_min`` and ``solved = 0`` (the Python step falls back to sky-hook). OSQP's
workspace is its generated global ``PREFIXsolver``: mutable state outside the caller's
struct, one controller per program.

OSQP's generated sources (OSQP 1.1.3, gcc 12.2) give 15 diagnostics in 5 files under
``-std=c99 -Wall -Wextra -Werror -pedantic -O2``; :func:`patch_osqp_sources` fixes them
in the emitted text, behaviour unchanged (:data:`OSQP_PATCHES`, and the workspace's
three matrices), after which every file passes those flags (:data:`OSQP_FLAGS`, the
same as :data:`design.export.harness.GCC_FLAGS`) with no diagnostic switched off:

- ``-Wmissing-field-initializers``: ``PREFIX_workspace.c`` (3: the generated
  ``OSQPCscMatrix`` initialisers leave out the field ``owned``): the initialiser gets
  ``0`` (the value C gives an omitted member; the arrays are static, not OSQP's);
- ``-Wunused-function``: ``csc_utils.c`` (3: ``prea_int_vec_copy``, ``prea_vec_copy``,
  ``int_vec_set_scalar``), ``kkt.c`` (2: ``_kkt_shifts_param1``, ``_kkt_shifts_param2``):
  each inside ``#ifndef OSQP_EMBEDDED_MODE``, the guard around its only callers;
- ``-Wunused-parameter`` (4) and ``-Wempty-body`` (2): ``error.c`` (``_osqp_error``
  and ``_osqp_error_line`` with printing compiled out): the parameters ``(void)``-cast,
  the ``if``'s body in braces;
- ``-Wparentheses``: ``auxil.c`` (1: ``from_setup && adaptive_rho < 0 || ...`` in the
  settings check): parentheses as C groups it, ``(from_setup && ...) || ...``.

Each edit is an exact-match replacement: a text that is not there once, as OSQP 1.1.3
emits it, raises :class:`~design.export.codegen.ExportError` (an OSQP upgrade cannot
skip a fix). ``compile_mpc(..., patch_osqp=False)`` builds OSQP's sources as emitted
with :data:`UNPATCHED_OSQP_FLAGS` (the strictest they pass), the reference the tests
compare the patched build against, bit for bit.

OSQP also emits files for the host, not for the embedded solver: ``emosqp.c`` (a demo
``main`` that prints with ``<stdio.h>``), ``bindings.cpp`` (its Python extension, C++
on pybind11) and their builds ``Makefile``, ``CMakeLists.txt`` and ``setup.py``
(:data:`OSQP_HOST_FILES`). ``compile_mpc`` removes them from the folder it generated,
so that every source left there is one the strict build compiles.

:mod:`design.export.qp_mpc` is the self-contained export (no OSQP, caller-owned state,
float32 too), the one ``workbench export`` writes.
"""

from __future__ import annotations

import os
import re
import subprocess
import tempfile
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from typing import Any

import numpy as np

from design.export.codegen import CField, Constant, CProgram, ExportError
from design.export.harness import GCC_FLAGS, CModule, driver_source, find_gcc
from design.export.qp_mpc import mpc_inputs, mpc_outputs
from design.mpc import QPMPC

__all__ = [
    "GENERATED_EPS",
    "OSQP_FLAGS",
    "OSQP_HOST_FILES",
    "OSQP_PATCHES",
    "OSQP_VERSION",
    "UNPATCHED_OSQP_FLAGS",
    "MPCModule",
    "SourcePatch",
    "compile_mpc",
    "mpc_program",
    "patch_osqp_sources",
]

#: the OSQP whose emitted sources :data:`OSQP_PATCHES` are written for
OSQP_VERSION = "1.1.3"
#: what OSQP's code generation writes for the host, not the target (module docstring)
OSQP_HOST_FILES = ("emosqp.c", "bindings.cpp", "Makefile", "CMakeLists.txt", "setup.py")
#: eps_abs = eps_rel of the generated solver (module docstring)
GENERATED_EPS = 1e-9
#: flags of OSQP's patched sources: the strict ones, as for our wrapper
OSQP_FLAGS = GCC_FLAGS
#: the strictest flags OSQP 1.1.3's sources pass as emitted (15 diagnostics under
#: -Wall -Wextra); only for the unpatched reference build
UNPATCHED_OSQP_FLAGS = ("-std=c99", "-pedantic", "-Werror", "-O2")


@dataclass(frozen=True)
class SourcePatch:
    """One exact-match text replacement in a file OSQP's code generation emits.

    Attributes
    ----------
    path : str
        The file, relative to the generated folder (``src/kkt.c``).
    old : str
        The text as OSQP emits it; it must occur exactly once.
    new : str
        Its replacement (same behaviour, no diagnostic).
    fixes : str
        The gcc diagnostics it removes.
    """

    path: str
    old: str
    new: str
    fixes: str


_EMBEDDED_GUARD = "#ifndef OSQP_EMBEDDED_MODE /* its only callers are outside embedded mode */\n"


def _guarded(path: str, function: str) -> SourcePatch:
    """A static function inside the ``#ifndef OSQP_EMBEDDED_MODE`` of its callers."""
    name = function.split("(", 1)[0].split()[-1]
    return SourcePatch(
        path, function, _EMBEDDED_GUARD + function + "#endif\n", f"-Wunused-function ({name})"
    )


#: the edits of OSQP 1.1.3's fixed sources (the workspace's are made per problem:
#: :func:`patch_osqp_sources`)
OSQP_PATCHES: tuple[SourcePatch, ...] = (
    _guarded(
        "src/csc_utils.c",
        "static void prea_int_vec_copy(const OSQPInt* a, OSQPInt* b, OSQPInt n) {\n"
        "  OSQPInt i;\n"
        "  for (i = 0; i < n; i++) b[i] = a[i];\n"
        "}\n",
    ),
    _guarded(
        "src/csc_utils.c",
        "static void prea_vec_copy(const OSQPFloat* a, OSQPFloat* b, OSQPInt n) {\n"
        "  OSQPInt i;\n"
        "  for (i = 0; i < n; i++)  b[i] = a[i];\n"
        "}\n",
    ),
    _guarded(
        "src/csc_utils.c",
        "static void int_vec_set_scalar(OSQPInt* a, OSQPInt sc, OSQPInt n) {\n"
        "  OSQPInt i;\n"
        "  for (i = 0; i < n; i++) a[i] = sc;\n"
        "}\n",
    ),
    _guarded(
        "src/kkt.c",
        "static void _kkt_shifts_param1(OSQPCscMatrix* KKT,\n"
        "                               OSQPFloat      param1,\n"
        "                               OSQPInt        n,\n"
        "                               OSQPInt        format) {\n"
        "  OSQPInt i;\n"
        "  OSQPInt offset = format == 0 ? 1 : 0;\n"
        "  for(i = 0; i < n; i++){ KKT->x[KKT->p[i+offset]-offset] += param1;}\n"
        "  return;\n"
        "}\n",
    ),
    _guarded(
        "src/kkt.c",
        "static void _kkt_shifts_param2(OSQPCscMatrix* KKT,\n"
        "                               OSQPFloat*     param2,\n"
        "                               OSQPFloat      param2_sc,\n"
        "                               OSQPInt        startcol,\n"
        "                               OSQPInt        blockwidth,\n"
        "                               OSQPInt        format) {\n"
        "\n"
        "  OSQPInt i;\n"
        "  OSQPInt offset = format == 0 ? 1 : 0;\n"
        "\n"
        "  if(param2){\n"
        "    for(i = 0; i < blockwidth; i++){ "
        "KKT->x[KKT->p[i + startcol + offset]-offset] -= param2[i];}\n"
        "  }else{\n"
        "    for(i = 0; i < blockwidth; i++){ "
        "KKT->x[KKT->p[i + startcol + offset]-offset] -= param2_sc;}\n"
        "  }\n"
        "}\n",
    ),
    SourcePatch(
        "src/error.c",
        "\n  /* Don't print anything if there was no error */\n"
        "  if (error_code != OSQP_NO_ERROR)\n"
        '    c_print("ERROR in %s: %s\\n", function_name, OSQP_ERROR_MESSAGE[error_code-1]);\n',
        "  (void)function_name; /* unused when printing is compiled out */\n"
        "\n  /* Don't print anything if there was no error */\n"
        "  if (error_code != OSQP_NO_ERROR) {\n"
        '    c_print("ERROR in %s: %s\\n", function_name, OSQP_ERROR_MESSAGE[error_code-1]);\n'
        "  }\n",
        "-Wunused-parameter (function_name), -Wempty-body (_osqp_error)",
    ),
    SourcePatch(
        "src/error.c",
        "\n  /* Don't print anything if there was no error */\n"
        "  if (error_code != OSQP_NO_ERROR)\n"
        '    c_print("ERROR in %s (%s:%" OSQP_INT_FMT "): %s\\n", function_name, filename, '
        "line_number, OSQP_ERROR_MESSAGE[error_code-1]);\n",
        "  (void)function_name; /* unused when printing is compiled out */\n"
        "  (void)filename;\n"
        "  (void)line_number;\n"
        "\n  /* Don't print anything if there was no error */\n"
        "  if (error_code != OSQP_NO_ERROR) {\n"
        '    c_print("ERROR in %s (%s:%" OSQP_INT_FMT "): %s\\n", function_name, filename, '
        "line_number, OSQP_ERROR_MESSAGE[error_code-1]);\n"
        "  }\n",
        "-Wunused-parameter (function_name, filename, line_number), -Wempty-body "
        "(_osqp_error_line)",
    ),
    SourcePatch(
        "src/auxil.c",
        "  if (from_setup &&\n"
        "      settings->adaptive_rho < 0 ||\n"
        "      settings->adaptive_rho >= _OSQP_ADAPTIVE_RHO_UPDATE_LAST_VALUE) {\n",
        "  if ((from_setup &&\n"
        "       settings->adaptive_rho < 0) ||\n"
        "      settings->adaptive_rho >= _OSQP_ADAPTIVE_RHO_UPDATE_LAST_VALUE) {\n",
        "-Wparentheses (validate_settings; grouped as C parses it)",
    ),
)

# the generated workspace's CSC matrices (qdldl's factor L among them)
_WORKSPACE_MATRICES = ("data_P_csc", "data_A_csc", "linsys_L")


def _osqp_installed() -> str:
    try:
        return metadata.version("osqp")
    except metadata.PackageNotFoundError:
        return "not installed"


def _workspace_patches(text: str, prefix: str) -> tuple[SourcePatch, ...]:
    """The ``owned`` member for each ``OSQPCscMatrix`` initialiser of the workspace."""
    path = f"{prefix}workspace.c"
    n_defs = len(re.findall(r"^OSQPCscMatrix \w+ = \{$", text, flags=re.M))
    if n_defs != len(_WORKSPACE_MATRICES):
        raise ExportError(
            f"OSQP {_osqp_installed()} emitted {path} with {n_defs} OSQPCscMatrix "
            f"initialisers; the patches are written for OSQP {OSQP_VERSION}'s "
            f"{len(_WORKSPACE_MATRICES)}: {', '.join(prefix + m for m in _WORKSPACE_MATRICES)}"
        )
    out = []
    for m in _WORKSPACE_MATRICES:
        name = re.escape(prefix + m)
        pattern = (
            rf"^OSQPCscMatrix {name} = \{{\n  \d+,\n  \d+,\n  {name}_p,\n  {name}_i,\n"
            rf"  {name}_x,\n  \d+,\n  -1,\n\}};\n"
        )
        found = re.findall(pattern, text, flags=re.M)
        if len(found) != 1:
            raise ExportError(
                f"OSQP {_osqp_installed()} emitted {path} without the expected initialiser "
                f"of {prefix + m} (found {len(found)}; the patches are written for OSQP "
                f"{OSQP_VERSION}); expected, m, n and nzmax being numbers:\n"
                f"OSQPCscMatrix {prefix + m} = {{ m, n, {prefix + m}_p, {prefix + m}_i, "
                f"{prefix + m}_x, nzmax, -1, }};"
            )
        old = found[0]
        new = old[: -len("};\n")] + "  0,\n};\n"
        out.append(SourcePatch(path, old, new, f"-Wmissing-field-initializers ({prefix + m})"))
    return tuple(out)


def patch_osqp_sources(osqp_dir: str | Path, prefix: str) -> tuple[SourcePatch, ...]:
    """Apply :data:`OSQP_PATCHES` and the workspace's ``owned`` members to the files
    OSQP's code generation wrote into ``osqp_dir`` (with ``prefix``, e.g. ``"qp_mpc_"``).

    Every edit is checked before any file is written; each file is replaced at once.

    Returns
    -------
    tuple of SourcePatch
        The edits made, in order.

    Raises
    ------
    ExportError
        When an edit's text is not in its file exactly once (another OSQP than
        :data:`OSQP_VERSION`, or a file already patched), naming the file, the text and
        the OSQP versions.
    """
    osqp_dir = Path(osqp_dir)
    ws = osqp_dir / f"{prefix}workspace.c"
    patches = OSQP_PATCHES + _workspace_patches(ws.read_text(encoding="utf-8"), prefix)
    texts: dict[str, str] = {}
    for patch in patches:
        if patch.path not in texts:
            texts[patch.path] = (osqp_dir / patch.path).read_text(encoding="utf-8")
        n = texts[patch.path].count(patch.old)
        if n != 1:
            raise ExportError(
                f"OSQP {_osqp_installed()} emitted {osqp_dir / patch.path} with the text to "
                f"patch ({patch.fixes}) {n} times, not once (the patches are written for "
                f"OSQP {OSQP_VERSION}); expected:\n{patch.old}"
            )
        texts[patch.path] = texts[patch.path].replace(patch.old, patch.new)
    for rel, text in texts.items():
        target = osqp_dir / rel
        tmp = target.with_name(target.name + ".tmp")
        tmp.write_text(text, encoding="utf-8")
        os.replace(tmp, target)
    return patches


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
    *,
    patch_osqp: bool = True,
    eps: float = GENERATED_EPS,
) -> MPCModule:
    """Generate OSQP's solver for ``ctrl`` (:meth:`QPMPC.init`'s OSQP problem, vector
    updates), our wrapper, compile both with gcc and load them.

    Parameters
    ----------
    patch_osqp : bool
        ``True`` (default): OSQP's sources with :func:`patch_osqp_sources`'s edits,
        compiled with :data:`OSQP_FLAGS` (the strict flags). ``False``: as OSQP emits
        them, with :data:`UNPATCHED_OSQP_FLAGS` (the reference build of the tests).
    eps : float
        ``eps_abs`` and ``eps_rel`` of the generated solver, in (0, 1e-3]; its other
        settings are the controller's.

    Raises
    ------
    ExportError
        Without gcc, for an ``eps`` out of range, when OSQP's code generation fails, when
        its sources differ from the ones the patches are written for, or when gcc
        rejects a source.
    """
    if isinstance(eps, bool) or not isinstance(eps, (int, float)) or not 0.0 < eps <= 1e-3:
        raise ExportError(f"compile_mpc: eps = {eps!r} is out of range; allowed: (0, 1e-3]")
    gcc = find_gcc()
    if gcc is None:
        raise ExportError("gcc not found on PATH: compiling the generated C needs gcc")
    program = mpc_program(ctrl, prefix, rate_hz)
    folder = Path(tempfile.mkdtemp(prefix="wb_mpc_") if folder is None else folder)
    folder.mkdir(parents=True, exist_ok=True)
    state: dict[str, Any] = ctrl.init(ctrl.plant, ctrl.params)
    osqp_dir = folder / "osqp"
    try:
        state["osqp"].update_settings(eps_abs=float(eps), eps_rel=float(eps))
        state["osqp"].codegen(
            str(osqp_dir), parameters="vectors", prefix=f"{prefix}_", force_rewrite=True
        )
    except Exception as exc:  # OSQP raises plain exceptions
        raise ExportError(f"OSQP's code generation failed: {exc}") from exc
    for name in OSQP_HOST_FILES:  # the demo program, the Python extension, their builds
        (osqp_dir / name).unlink(missing_ok=True)
    if patch_osqp:
        patch_osqp_sources(osqp_dir, f"{prefix}_")
    osqp_flags = OSQP_FLAGS if patch_osqp else UNPATCHED_OSQP_FLAGS
    p = prefix
    (folder / f"{p}.h").write_text(program.header({"source": "compile_mpc"}))
    (folder / f"{p}.c").write_text(program.source())
    (folder / f"{p}_driver.c").write_text(driver_source(program))
    inc = ["-I", "osqp/inc/public", "-I", "osqp/inc/private", "-I", "osqp"]
    objs = []
    for src in sorted([*osqp_dir.glob("src/*.c"), osqp_dir / f"{p}_workspace.c"]):
        obj = f"osqp_{src.stem}.o"
        _run(
            gcc, [*osqp_flags, "-fPIC", *inc, "-c", str(src.relative_to(folder)), "-o", obj], folder
        )
        objs.append(obj)
    for name in (p, f"{p}_driver"):
        _run(gcc, [*GCC_FLAGS, "-fPIC", *inc, "-c", f"{name}.c", "-o", f"{name}.o"], folder)
    lib = folder / f"lib{p}.so"
    _run(gcc, ["-shared", f"{p}.o", f"{p}_driver.o", *objs, "-o", lib.name, "-lm"], folder)
    return MPCModule(program, folder, lib)
