"""C99 code generation for the workbench's controllers.

A controller (a :mod:`workbench.controllers` law on the quarter car; on the full vehicle
a :mod:`workbench.attitude` law behind the paper's estimator or the steady-state Kalman
filter) becomes a :class:`CProgram`: typed input, output and state fields with their
units in the names, the gains as ``static const`` data, and the C text of ``init`` and
``step``. :meth:`CProgram.header` and :meth:`CProgram.source` emit ``NAME.h`` and
``NAME.c``: C99, no dynamic memory, no mutable global state (the caller owns the state
struct), only ``<math.h>`` and ``<stdint.h>``, one precision (``float`` or ``double``)
throughout, literals typed to it.

The generated arithmetic is the JAX law's, operation for operation, with two changes of
form that are exact in real arithmetic and keep float32 builds accurate:

- the paper's band-limited integrator ``s / (s + w_c)^2`` (Tustin) runs as its two
  first-order sections ``s / (s + w_c)`` and ``1 / (s + w_c)`` (the bilinear map of a
  product is the product of the maps), each written as ``y + g u - d y`` with the small
  pole distance ``d = 2 w_c / (2 f_s + w_c)``; the direct-form coefficients of the
  double pole at ``1 - 1.6e-3`` lose the corner frequency in float32;
- the Kalman prediction is ``x + (F - I) x + B u``: ``F`` is close to the identity and
  ``F - I`` keeps its digits in float32.
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from design.lqr import ClippedLQR, WeightedLQR
from workbench.attitude import CornerSkyHook, MixedController
from workbench.controllers import (
    ADD,
    SHADD,
    FuzzyController,
    Groundhook,
    HybridSkyGround,
    Passive,
    SkyHook,
)

__all__ = [
    "CURRENT_RANGE_A",
    "EXPORTABLE",
    "PRECISIONS",
    "CField",
    "CProgram",
    "Constant",
    "ExportError",
    "FullVehicleLaw",
    "QuarterCarLaw",
    "check_precision",
    "check_prefix",
    "full_vehicle_program",
    "quarter_car_program",
]

PRECISIONS = {"float32": "float", "float64": "double"}
# Config types that export, by plant (experiments.controllers registry names).
EXPORTABLE = {
    "quarter_car": (
        "passive",
        "skyhook",
        "groundhook",
        "hybrid",
        "add",
        "sh_add",
        "fuzzy",
        "clipped_lqr",
        "qp_mpc",
    ),
    "full_vehicle": ("passive", "skyhook", "mixed", "clipped_lqr", "qp_mpc"),
}
ESTIMATORS = ("paper", "kalman")
PREFIX_PATTERN = re.compile(r"[A-Za-z][A-Za-z0-9_]{0,30}")
CURRENT_RANGE_A = (0.0, 3.0)


class ExportError(ValueError):
    """A controller, gain or option that cannot be exported; the message names the field,
    its value and what is allowed."""


@dataclass(frozen=True)
class CField:
    """One member of a generated struct: name (unit in it), length (0: scalar), C type
    (``"real"``: the build's precision) and a comment."""

    name: str
    n: int = 0
    ctype: str = "real"
    doc: str = ""


@dataclass(frozen=True)
class Constant:
    """A gain as ``static const`` data in the header: name (unit in it), value (number or
    array) and a comment."""

    name: str
    value: Any
    doc: str = ""


@dataclass(frozen=True)
class CProgram:
    """A generated controller: its interface, constant data and step code.

    Bodies use ``{P}`` (the prefix, for types), ``{C}`` (the prefix in capitals, for
    constants), ``{R}`` (the real type) and the literal macros ``ZERO``, ``HALF``,
    ``ONE`` and ``ABS`` (``fabsf`` or ``fabs``) defined in ``NAME.c``.
    """

    prefix: str
    precision: str
    law: str
    rate_hz: float
    inputs: tuple[CField, ...]
    outputs: tuple[CField, ...]
    state: tuple[CField, ...]
    constants: tuple[Constant, ...]
    init_body: str
    step_body: str
    helpers: str = ""
    gains: Mapping[str, Any] = field(default_factory=dict)

    @property
    def real(self) -> str:
        return PRECISIONS[self.precision]

    def _fmt(self, v: float) -> str:
        v = float(v)
        if not math.isfinite(v):
            raise ExportError(f"gain value {v!r} is not finite; allowed: finite numbers")
        return f"{v:.9e}f" if self.precision == "float32" else f"{v:.17e}"

    def _sub(self, text: str) -> str:
        return (
            text.replace("{P}", self.prefix)
            .replace("{C}", self.prefix.upper())
            .replace("{R}", f"{self.prefix}_real")
        )

    def _struct(self, name: str, fields: tuple[CField, ...], doc: str) -> str:
        lines = [f"/* {doc} */", "typedef struct {"]
        for f in fields:
            ctype = f"{self.prefix}_real" if f.ctype == "real" else f.ctype
            dim = f"[{f.n}]" if f.n else ""
            comment = f" /* {_comment(f.doc)} */" if f.doc else ""
            lines.append(f"    {ctype} {f.name}{dim};{comment}")
        lines.append(f"}} {self.prefix}_{name};")
        return "\n".join(lines)

    def _constant(self, c: Constant) -> str:
        name = f"{self.prefix.upper()}_{c.name}"
        arr = np.asarray(c.value, dtype=float)
        doc = f"/* {_comment(c.doc)} */\n" if c.doc else ""
        if arr.ndim == 0:
            return f"{doc}static const {self.prefix}_real {name} = {self._fmt(arr)};"
        dims = "".join(f"[{d}]" for d in arr.shape)
        return f"{doc}static const {self.prefix}_real {name}{dims} = {self._init_list(arr)};"

    def _init_list(self, arr: np.ndarray) -> str:
        if arr.ndim == 1:
            return "{" + ", ".join(self._fmt(v) for v in arr) + "}"
        return "{\n    " + ",\n    ".join(self._init_list(a) for a in arr) + "}"

    def header(self, provenance: Mapping[str, Any]) -> str:
        """``NAME.h``: provenance, the structs, the gains as ``const`` data, the API."""
        guard = f"{self.prefix.upper()}_H"
        prov = "\n".join(f" *   {k}: {_comment(str(v))}" for k, v in provenance.items())
        consts = "\n".join(self._constant(c) for c in self.constants)
        return f"""/* {self.prefix}.h: {_comment(self.law)} controller at {self.rate_hz:g} Hz,
 * generated by `workbench export` ({self.precision}, C99; no dynamic memory, no
 * mutable global state: the caller owns {self.prefix}_state).
 * Provenance:
{prov}
 */
#ifndef {guard}
#define {guard}

#include <stdint.h>

typedef {self.real} {self.prefix}_real;

/* Controller rate [Hz]: call {self.prefix}_step once per period. */
#define {self.prefix.upper()}_RATE_HZ {self.rate_hz:.17g}

{self._struct("input", self.inputs, "inputs of one step, SI units")}

{self._struct("output", self.outputs, "outputs of one step, SI units")}

{self._struct("state", self.state, "controller state, owned by the caller")}

/* Gains, limits and filter coefficients (SI units). */
{consts}

/* Set the state to rest; call once before the first step. */
void {self.prefix}_init({self.prefix}_state *s);

/* One control period: reads in, updates s, writes out. */
void {self.prefix}_step({self.prefix}_state *s, const {self.prefix}_input *in,
    {self.prefix}_output *out);

#endif /* {guard} */
"""

    def source(self) -> str:
        """``NAME.c``: the implementation."""
        suffix = "f" if self.precision == "float32" else ""
        absf = "fabsf" if self.precision == "float32" else "fabs"
        helpers = self._sub(self.helpers)
        return f"""/* {self.prefix}.c: generated by `workbench export`; see {self.prefix}.h. */
#include <math.h>
#include <stdint.h>

#include "{self.prefix}.h"

#define ZERO (0.0{suffix})
#define HALF (0.5{suffix})
#define ONE (1.0{suffix})
#define ABS(x) {absf}(x)
{helpers}
void {self.prefix}_init({self.prefix}_state *s)
{{
{self._sub(self.init_body)}}}

void {self.prefix}_step({self.prefix}_state *s, const {self.prefix}_input *in,
    {self.prefix}_output *out)
{{
{self._sub(self.step_body)}}}
"""


def _comment(text: str) -> str:
    # a '*/' inside a value would end the comment
    return text.replace("*/", "* /").replace("/*", "/ *")


def check_prefix(prefix: str) -> None:
    """Raise :class:`ExportError` unless ``prefix`` is a C identifier of 1-31 characters."""
    if not isinstance(prefix, str) or not PREFIX_PATTERN.fullmatch(prefix):
        raise ExportError(
            f"prefix = {prefix!r} is not allowed; allowed: a C identifier of 1-31 letters, "
            "digits and '_', starting with a letter"
        )


def check_precision(precision: str) -> None:
    """Raise :class:`ExportError` unless ``precision`` is one of :data:`PRECISIONS`."""
    if precision not in PRECISIONS:
        raise ExportError(
            f"precision = {precision!r} is not allowed; allowed: {', '.join(PRECISIONS)}"
        )


def _number(owner: str, name: str, value: Any, lo: float, hi: float) -> float:
    """A scalar gain, checked finite and in ``[lo, hi]``."""
    arr = np.asarray(value, dtype=float)
    if arr.ndim != 0 and not np.all(arr == arr.ravel()[0]):
        raise ExportError(f"{owner}.{name} = {arr.tolist()} differs per corner; allowed: one value")
    v = float(arr.ravel()[0])
    if not (math.isfinite(v) and lo <= v <= hi):
        raise ExportError(f"{owner}.{name} = {v!r} is out of range; allowed: [{lo}, {hi}]")
    return v


def _limits(owner: str, ctrl) -> tuple[float, float]:
    lo = _number(owner, "i_min", ctrl.i_min, *CURRENT_RANGE_A)
    hi = _number(owner, "i_max", ctrl.i_max, *CURRENT_RANGE_A)
    if lo > hi:
        raise ExportError(f"{owner}.i_min = {lo} A exceeds i_max = {hi} A; allowed: i_min <= i_max")
    return lo, hi


# -- quarter car --------------------------------------------------------------------------
@dataclass(frozen=True)
class QuarterCarLaw:
    """A quarter-car law in exportable form: its name and scalar gains (SI units)."""

    law: str
    gains: Mapping[str, float]


def quarter_car_law(ctrl) -> QuarterCarLaw:
    """The exportable form of a quarter-car controller.

    Raises
    ------
    ExportError
        For a type that does not export, or a gain that is not finite or out of range.
    """
    name = type(ctrl).__name__
    if isinstance(ctrl, Passive):
        return QuarterCarLaw("passive", {"current_a": _number(name, "current", ctrl.current, 0, 3)})
    if isinstance(ctrl, SkyHook | Groundhook | ADD | SHADD | HybridSkyGround | FuzzyController):
        lo, hi = _limits(name, ctrl)
        g = {"i_min_a": lo, "i_max_a": hi}
        if isinstance(ctrl, HybridSkyGround):
            g["weight"] = _number(name, "weight", ctrl.weight, 0.0, 1.0)
        if isinstance(ctrl, SHADD):
            g["alpha_rad_per_s"] = _number(name, "alpha_rad_s", ctrl.alpha_rad_s, 1e-9, 1e9)
        if isinstance(ctrl, FuzzyController):
            g["v_s_scale_m_per_s"] = _number(name, "v_s_scale", ctrl.v_s_scale, 1e-9, 1e9)
            g["v_rel_scale_m_per_s"] = _number(name, "v_rel_scale", ctrl.v_rel_scale, 1e-9, 1e9)
        law = {
            SkyHook: "skyhook",
            Groundhook: "groundhook",
            ADD: "add",
            SHADD: "sh_add",
            HybridSkyGround: "hybrid",
            FuzzyController: "fuzzy",
        }[type(ctrl)]
        return QuarterCarLaw(law, g)
    raise ExportError(
        f"controller type {name} does not export to C on the quarter car; allowed: "
        + ", ".join(EXPORTABLE["quarter_car"])
    )


_QC_INPUTS = (
    CField("v_s_m_per_s", doc="sprung-mass (body) velocity, up positive"),
    CField("v_u_m_per_s", doc="unsprung-mass (wheel) velocity, up positive"),
    CField("a_s_m_per_s2", doc="sprung-mass acceleration, up positive"),
)
_QC_DOCS = {
    "current_a": "constant current [A]",
    "i_min_a": "current when off [A]",
    "i_max_a": "current when on [A]",
    "weight": "hybrid weight: 1 sky-hook, 0 groundhook",
    "alpha_rad_per_s": "crossover frequency of sky-hook and ADD [rad/s]",
    "v_s_scale_m_per_s": "input scale of v_s [m/s]",
    "v_rel_scale_m_per_s": "input scale of v_s - v_u [m/s]",
}
_QC_STATE = (CField("n_steps", ctype="uint32_t", doc="steps since init (wraps)"),)

_QC_BODIES = {
    "passive": ("(void)in;\nout->on = 0u;\nout->current_a = {C}_CURRENT_A;\n"),
    "skyhook": (
        "const {R} v_rel = in->v_s_m_per_s - in->v_u_m_per_s;\n"
        "/* eq. (4): on when v_s (v_s - v_u) >= 0 */\n"
        "out->on = (uint8_t)(in->v_s_m_per_s * v_rel >= ZERO);\n"
        "out->current_a = out->on ? {C}_I_MAX_A : {C}_I_MIN_A;\n"
    ),
    "groundhook": (
        "const {R} v_rel = in->v_s_m_per_s - in->v_u_m_per_s;\n"
        "/* on when -v_u (v_s - v_u) >= 0 */\n"
        "out->on = (uint8_t)(-in->v_u_m_per_s * v_rel >= ZERO);\n"
        "out->current_a = out->on ? {C}_I_MAX_A : {C}_I_MIN_A;\n"
    ),
    "add": (
        "const {R} v_rel = in->v_s_m_per_s - in->v_u_m_per_s;\n"
        "/* acceleration-driven damper: on when a_s (v_s - v_u) > 0 */\n"
        "out->on = (uint8_t)(in->a_s_m_per_s2 * v_rel > ZERO);\n"
        "out->current_a = out->on ? {C}_I_MAX_A : {C}_I_MIN_A;\n"
    ),
    "sh_add": (
        "const {R} v_rel = in->v_s_m_per_s - in->v_u_m_per_s;\n"
        "const {R} a = in->a_s_m_per_s2;\n"
        "const {R} av = {C}_ALPHA_RAD_PER_S * in->v_s_m_per_s;\n"
        "/* sky-hook below the crossover frequency, ADD above it */\n"
        "out->low = (uint8_t)(a * a <= av * av);\n"
        "out->on = out->low ? (uint8_t)(in->v_s_m_per_s * v_rel > ZERO)\n"
        "                   : (uint8_t)(a * v_rel > ZERO);\n"
        "out->current_a = out->on ? {C}_I_MAX_A : {C}_I_MIN_A;\n"
    ),
    "hybrid": (
        "const {R} v_rel = in->v_s_m_per_s - in->v_u_m_per_s;\n"
        "const {R} sky = (in->v_s_m_per_s * v_rel >= ZERO) ? ONE : ZERO;\n"
        "const {R} gnd = (-in->v_u_m_per_s * v_rel >= ZERO) ? ONE : ZERO;\n"
        "out->sky_on = (uint8_t)(sky > ZERO);\n"
        "out->ground_on = (uint8_t)(gnd > ZERO);\n"
        "out->current_a = {C}_I_MIN_A + ({C}_I_MAX_A - {C}_I_MIN_A)\n"
        "    * ({C}_WEIGHT * sky + (ONE - {C}_WEIGHT) * gnd);\n"
    ),
    "fuzzy": (
        "{R} mu_s[5], mu_r[5], num = ZERO, den = ZERO;\n"
        "int i, j;\n"
        "memberships(in->v_s_m_per_s / {C}_V_S_SCALE_M_PER_S, mu_s);\n"
        "memberships((in->v_s_m_per_s - in->v_u_m_per_s) / {C}_V_REL_SCALE_M_PER_S, mu_r);\n"
        "/* product inference, weighted average of the singletons of Table C1 */\n"
        "for (i = 0; i < 5; ++i) {\n"
        "    for (j = 0; j < 5; ++j) {\n"
        "        const {R} w = mu_s[i] * mu_r[j];\n"
        "        num += w * {C}_RULES[i][j];\n"
        "        den += w;\n"
        "    }\n"
        "}\n"
        "out->level = num / den;\n"
        "out->current_a = {C}_I_MIN_A + ({C}_I_MAX_A - {C}_I_MIN_A) * out->level;\n"
    ),
}

_FUZZY_HELPERS = """
/* Five triangular sets on [-1, 1], peaks at -1, -0.5, 0, 0.5, 1; input saturated. */
static void memberships({R} u, {R} mu[5])
{
    int j;
    if (u > ONE) {
        u = ONE;
    } else if (u < -ONE) {
        u = -ONE;
    }
    for (j = 0; j < 5; ++j) {
        const {R} c = -ONE + HALF * ({R})j;
        {R} m = ONE - ABS(u - c) / HALF;
        mu[j] = m < ZERO ? ZERO : (m > ONE ? ONE : m);
    }
}
"""


def quarter_car_program(
    ctrl, prefix: str = "qc_controller", precision: str = "float32", rate_hz: float = 400.0
) -> CProgram:
    """The C program of a quarter-car law (inputs: the velocities and the body
    acceleration the JAX law reads; output: the current command [A])."""
    check_prefix(prefix)
    check_precision(precision)
    if isinstance(ctrl, WeightedLQR):  # a tuned LQR: its gain, designed once here
        ctrl = ctrl.clipped()
    if isinstance(ctrl, ClippedLQR):
        return _lqr_program(ctrl, prefix, precision, rate_hz)
    law = quarter_car_law(ctrl)
    g = law.gains
    consts = [Constant(k.upper(), v, _QC_DOCS[k]) for k, v in g.items()]
    outputs = [CField("current_a", doc="current command")]
    if law.law == "hybrid":
        outputs += [
            CField("sky_on", ctype="uint8_t", doc="sky-hook decision"),
            CField("ground_on", ctype="uint8_t", doc="groundhook decision"),
        ]
    elif law.law == "fuzzy":
        outputs.append(CField("level", doc="defuzzified level in [0, 1]"))
        consts.append(
            Constant(
                "RULES",
                FuzzyController.rule_matrix(),
                "Table C1: rows v_s, columns v_s - v_u (NB..PB); S = 0, M = 0.5, H = 1",
            )
        )
    else:
        outputs.append(CField("on", ctype="uint8_t", doc="switching decision (1: I_max)"))
        if law.law == "sh_add":
            outputs.append(CField("low", ctype="uint8_t", doc="1: below the crossover"))
    body = _indent(_QC_BODIES[law.law] + "s->n_steps++;\n")
    return CProgram(
        prefix=prefix,
        precision=precision,
        law=f"quarter-car {law.law}",
        rate_hz=float(rate_hz),
        inputs=_QC_INPUTS,
        outputs=tuple(outputs),
        state=_QC_STATE,
        constants=tuple(consts),
        init_body=_indent("s->n_steps = 0u;\n"),
        step_body=body,
        helpers=_FUZZY_HELPERS if law.law == "fuzzy" else "",
        gains={"law": law.law, **g},
    )


_LQR_INPUTS = (
    CField("z_s_m", doc="sprung-mass displacement (plant state z_s)"),
    CField("z_u_m", doc="unsprung-mass displacement (plant state z_u)"),
    CField("v_s_m_per_s", doc="sprung-mass velocity"),
    CField("v_u_m_per_s", doc="unsprung-mass velocity"),
    CField("z_bw", doc="Bouc-Wen hysteretic state (plant state z_bw)"),
    CField("road_m", doc="road height under the tyre"),
)

_LQR_STEP = """/* static equilibrium on the road, then the LQR force on the deviation from it */
const {R} x[5] = {in->z_s_m, in->z_u_m, in->v_s_m_per_s, in->v_u_m_per_s, in->z_bw};
{R} xs[6], f_eq, force, f0, f1, slope, raw;
int i;
for (i = 0; i < 6; ++i) {
    xs[i] = {C}_X_REST[i] + {C}_SENS_PER_M[i] * in->road_m;
}
f_eq = damper_force(xs[0] - xs[1], xs[2] - xs[3], xs[4], xs[5]);
force = f_eq;
for (i = 0; i < 4; ++i) {
    force -= {C}_GAIN[i] * (x[i] - xs[i]);
}
/* the current whose force comes closest: the affine law in I, clipped */
f0 = damper_force(x[0] - x[1], x[2] - x[3], x[4], {C}_I_MIN_A);
f1 = damper_force(x[0] - x[1], x[2] - x[3], x[4], {C}_I_MAX_A);
slope = ({C}_I_MAX_A > {C}_I_MIN_A) ? (f1 - f0) / ({C}_I_MAX_A - {C}_I_MIN_A) : ZERO;
out->force_n = force;
if (ABS(slope) <= {C}_FLAT * (ONE + ABS(f0))) {
    out->clip = 3u;
    out->current_a = {C}_I_MIN_A;
} else {
    raw = {C}_I_MIN_A + (force - f0) / slope;
    out->clip = raw < {C}_I_MIN_A ? 1u : (raw > {C}_I_MAX_A ? 2u : 0u);
    out->current_a = raw < {C}_I_MIN_A ? {C}_I_MIN_A : (raw > {C}_I_MAX_A ? {C}_I_MAX_A : raw);
}
"""

_LQR_HELPERS = """
/* Damper force [N], eq. (1)-(3), at deflection x, rate v, hysteretic state z, current i. */
static {R} damper_force({R} x, {R} v, {R} z, {R} i)
{
    const {R} c = {C}_C1_NS_PER_M_A * i + {C}_C0_NS_PER_M;
    const {R} k = {C}_K1_N_PER_M_A * i + {C}_K0_N_PER_M;
    return c * v + k * x + ({C}_ALPHA_N + {C}_ALPHA1_N_PER_A * i) * z;
}
"""


def _lqr_program(ctrl: ClippedLQR, prefix: str, precision: str, rate_hz: float) -> CProgram:
    """The clipped LQR of the quarter car (:class:`design.lqr.ClippedLQR`)."""
    from workbench.quarter_car import QuarterCar

    if not isinstance(ctrl.plant, QuarterCar):
        raise ExportError(
            f"ClippedLQR.plant = {type(ctrl.plant).__name__} does not export; allowed: "
            "QuarterCar (the full vehicle's goes through full_vehicle_program)"
        )
    d = ctrl.params.damper
    gain = np.asarray(ctrl.gain, dtype=float).reshape(-1)
    x_rest = np.asarray(ctrl.x_rest, dtype=float)
    sens = np.asarray(ctrl.sens, dtype=float).reshape(-1)
    lo = _number("ClippedLQR", "damper.i_min", d.i_min, *CURRENT_RANGE_A)
    hi = _number("ClippedLQR", "damper.i_max", d.i_max, *CURRENT_RANGE_A)
    if lo > hi:
        raise ExportError(f"ClippedLQR.damper.i_min = {lo} A exceeds i_max = {hi} A")
    for name, arr in (("gain", gain), ("x_rest", x_rest), ("sens", sens)):
        if not np.all(np.isfinite(arr)):
            raise ExportError(f"ClippedLQR.{name} = {arr.tolist()} is not finite")
    scal = {
        "C0_NS_PER_M": d.c0,
        "C1_NS_PER_M_A": d.c1,
        "K0_N_PER_M": d.k0,
        "K1_N_PER_M_A": d.k1,
        "ALPHA_N": d.alpha,
        "ALPHA1_N_PER_A": d.alpha1,
    }
    consts = [
        Constant("GAIN", gain, "LQR gain on [z_s, z_u, v_s, v_u] - static [N/m, N s/m]"),
        Constant("X_REST", x_rest, "static equilibrium on a level road at 0 (plant state)"),
        Constant("SENS_PER_M", sens, "its change per metre of road height"),
        Constant("I_MIN_A", lo, "damper current limits [A]"),
        Constant("I_MAX_A", hi),
        Constant("FLAT", 1e-12, "relative slope below which the force ignores the current"),
        *(Constant(k, _number("ClippedLQR", k.lower(), v, -1e12, 1e12)) for k, v in scal.items()),
    ]
    gains = {
        "law": "clipped_lqr",
        "i_min_a": lo,
        "i_max_a": hi,
        "gain": gain.tolist(),
        **{k.lower(): float(np.asarray(v)) for k, v in scal.items()},
    }
    return CProgram(
        prefix=prefix,
        precision=precision,
        law="quarter-car clipped LQR",
        rate_hz=float(rate_hz),
        inputs=_LQR_INPUTS,
        outputs=(
            CField("current_a", doc="current command"),
            CField("force_n", doc="LQR force before the damper's limits"),
            CField("clip", ctype="uint8_t", doc="0 inside, 1 at I_min, 2 at I_max, 3 flat"),
        ),
        state=_QC_STATE,
        constants=tuple(consts),
        init_body=_indent("s->n_steps = 0u;\n"),
        step_body=_indent(_LQR_STEP + "s->n_steps++;\n"),
        helpers=_LQR_HELPERS,
        gains=gains,
    )


_FV_LQR_INPUTS = (
    CField(
        "x_plant",
        22,
        doc="plant state (FullVehicle.state_names; SI units: m, rad, m/s, rad/s, "
        "Bouc-Wen z, A); only x[0..17] is read",
    ),
    CField("road_m", 4, doc="road height under each tyre (FL, FR, RL, RR)"),
)

_FV_LQR_STEP = """/* static equilibrium on the road, then the LQR force on the deviation from it */
const {R} *x = in->x_plant;
{R} xs[22], dx[14], f_eq, force, f0, f1, slope, raw, acc;
int i, j;
for (i = 0; i < 22; ++i) {
    acc = {C}_X_REST[i];
    for (j = 0; j < 4; ++j) {
        acc += {C}_SENS_PER_M[i][j] * in->road_m[j];
    }
    xs[i] = acc;
}
for (i = 0; i < 14; ++i) {
    dx[i] = x[i] - xs[i];
}
for (j = 0; j < 4; ++j) {
    f_eq = corner_force(xs, j, xs[18 + j]);
    force = f_eq;
    for (i = 0; i < 14; ++i) {
        force -= {C}_GAIN[j][i] * dx[i];
    }
    /* the current whose force comes closest: the affine law in I, clipped */
    f0 = corner_force(x, j, {C}_I_MIN_A);
    f1 = corner_force(x, j, {C}_I_MAX_A);
    slope = ({C}_I_MAX_A > {C}_I_MIN_A) ? (f1 - f0) / ({C}_I_MAX_A - {C}_I_MIN_A) : ZERO;
    out->force_n[j] = force;
    if (ABS(slope) <= {C}_FLAT * (ONE + ABS(f0))) {
        out->clip[j] = 3u;
        out->current_a[j] = {C}_I_MIN_A;
    } else {
        raw = {C}_I_MIN_A + (force - f0) / slope;
        out->clip[j] = raw < {C}_I_MIN_A ? 1u : (raw > {C}_I_MAX_A ? 2u : 0u);
        out->current_a[j] = raw < {C}_I_MIN_A ? {C}_I_MIN_A
            : (raw > {C}_I_MAX_A ? {C}_I_MAX_A : raw);
    }
}
"""

_FV_LQR_HELPERS = """
/* Force [N] of damper j, eq. (1)-(3), at the plant state x with coil current i [A]. */
static {R} corner_force(const {R} *x, int j, {R} i)
{
    const {R} z_s = x[0] + {C}_PITCH_LEVERS_M[j] * x[1] + {C}_ROLL_LEVERS_M[j] * x[2];
    const {R} v_s = x[7] + {C}_PITCH_LEVERS_M[j] * x[8] + {C}_ROLL_LEVERS_M[j] * x[9];
    const {R} c = {C}_C1_NS_PER_M_A * i + {C}_C0_NS_PER_M;
    const {R} k = {C}_K1_N_PER_M_A * i + {C}_K0_N_PER_M;
    return c * (v_s - x[10 + j]) + k * (z_s - x[3 + j])
        + ({C}_ALPHA_N + {C}_ALPHA1_N_PER_A * i) * x[14 + j];
}
"""


def _fv_lqr_program(ctrl: ClippedLQR, prefix: str, precision: str, rate_hz: float) -> CProgram:
    """The clipped LQR of the full vehicle (:class:`design.lqr.ClippedLQR` on
    :class:`workbench.full_vehicle.FullVehicle`): inputs the plant state and the road
    under the four tyres, outputs the four currents [A]."""
    from workbench.full_vehicle import FullVehicle

    if not isinstance(ctrl.plant, FullVehicle):
        raise ExportError(
            f"ClippedLQR.plant = {type(ctrl.plant).__name__} does not export on the full "
            "vehicle; allowed: FullVehicle"
        )
    params = ctrl.params
    d = params.damper
    gain = np.asarray(ctrl.gain, dtype=float)
    x_rest = np.asarray(ctrl.x_rest, dtype=float)
    sens = np.asarray(ctrl.sens, dtype=float)
    shapes = {"gain": (4, 14), "x_rest": (22,), "sens": (22, 4)}
    for name, arr in (("gain", gain), ("x_rest", x_rest), ("sens", sens)):
        if arr.shape != shapes[name]:
            raise ExportError(f"ClippedLQR.{name} has shape {arr.shape}; allowed: {shapes[name]}")
        if not np.all(np.isfinite(arr)):
            raise ExportError(f"ClippedLQR.{name} = {arr.tolist()} is not finite")
    lo = _number("ClippedLQR", "damper.i_min", d.i_min, *CURRENT_RANGE_A)
    hi = _number("ClippedLQR", "damper.i_max", d.i_max, *CURRENT_RANGE_A)
    if lo > hi:
        raise ExportError(f"ClippedLQR.damper.i_min = {lo} A exceeds i_max = {hi} A")
    scal = {
        "C0_NS_PER_M": d.c0,
        "C1_NS_PER_M_A": d.c1,
        "K0_N_PER_M": d.k0,
        "K1_N_PER_M_A": d.k1,
        "ALPHA_N": d.alpha,
        "ALPHA1_N_PER_A": d.alpha1,
    }
    a = np.asarray(params.pitch_levers, dtype=float)
    b = np.asarray(params.roll_levers, dtype=float)
    consts = [
        Constant("GAIN", gain, "LQR gain on x[0..13] - static [N/m, N/rad, N s/m, N s/rad]"),
        Constant("X_REST", x_rest, "static equilibrium on a level road at 0 (plant state)"),
        Constant("SENS_PER_M", sens, "its change per metre of road height at each tyre"),
        Constant("PITCH_LEVERS_M", a, "a_i: body displacement per pitch angle at each corner"),
        Constant("ROLL_LEVERS_M", b, "b_i: body displacement per roll angle at each corner"),
        Constant("I_MIN_A", lo, "damper current limits [A]"),
        Constant("I_MAX_A", hi),
        Constant("FLAT", 1e-12, "relative slope below which the force ignores the current"),
        *(Constant(k, _number("ClippedLQR", k.lower(), v, -1e12, 1e12)) for k, v in scal.items()),
    ]
    gains = {
        "law": "clipped_lqr",
        "i_min_a": lo,
        "i_max_a": hi,
        "gain": gain.tolist(),
        **{k.lower(): _number("ClippedLQR", k.lower(), v, -1e12, 1e12) for k, v in scal.items()},
    }
    return CProgram(
        prefix=prefix,
        precision=precision,
        law="full-vehicle clipped LQR",
        rate_hz=float(rate_hz),
        inputs=_FV_LQR_INPUTS,
        outputs=(
            CField("current_a", 4, doc="current commands (FL, FR, RL, RR)"),
            CField("force_n", 4, doc="LQR forces before the dampers' limits"),
            CField("clip", 4, ctype="uint8_t", doc="0 inside, 1 at I_min, 2 at I_max, 3 flat"),
        ),
        state=_QC_STATE,
        constants=tuple(consts),
        init_body=_indent("s->n_steps = 0u;\n"),
        step_body=_indent(_FV_LQR_STEP + "s->n_steps++;\n"),
        helpers=_FV_LQR_HELPERS,
        gains=gains,
    )


def _indent(text: str) -> str:
    return "".join(("    " + line if line.strip() else line) for line in text.splitlines(True))


# -- full vehicle -------------------------------------------------------------------------
@dataclass(frozen=True)
class FullVehicleLaw:
    """The full vehicle's rule in exportable form: ``"passive"``, ``"skyhook"`` (eq. 4
    per corner) or ``"mixed"`` (section 3.4), with its gains (SI units)."""

    law: str
    gains: Mapping[str, Any]


def full_vehicle_law(ctrl) -> FullVehicleLaw:
    """The exportable form of a full-vehicle controller.

    Raises
    ------
    ExportError
        For a type that does not export, or a gain that is not finite or out of range.
    """
    name = type(ctrl).__name__
    if isinstance(ctrl, Passive):
        return FullVehicleLaw(
            "passive", {"current_a": _number(name, "current", ctrl.current, 0, 3)}
        )
    if isinstance(ctrl, CornerSkyHook):
        lo, hi = _limits(name, ctrl)
        return FullVehicleLaw("skyhook", {"i_min_a": lo, "i_max_a": hi})
    if isinstance(ctrl, MixedController):
        lo, hi = _limits(name, ctrl)
        a, b = (np.asarray(v, dtype=float) for v in ctrl.geometry.levers())
        return FullVehicleLaw(
            "mixed",
            {
                "i_min_a": lo,
                "i_max_a": hi,
                "rho": _number(name, "rho", ctrl.rho, 0.0, 1.0),
                "mu": _number(name, "mu", ctrl.mu, 0.0, 1.0),
                "theta_threshold_rad": _number(name, "theta_threshold", ctrl.theta_threshold, 0, 1),
                "phi_threshold_rad": _number(name, "phi_threshold", ctrl.phi_threshold, 0, 1),
                "pitch_levers_m": a.tolist(),
                "roll_levers_m": b.tolist(),
                "eq7": ctrl.eq7,
            },
        )
    raise ExportError(
        f"controller type {name} does not export to C on the full vehicle; allowed: "
        + ", ".join(EXPORTABLE["full_vehicle"])
    )


_FV_INPUTS = (
    CField("a_s_m_per_s2", 4, doc="body accelerometers above the dampers, LF RF LR RR"),
    CField("a_u_m_per_s2", 4, doc="wheel-side accelerometers, LF RF LR RR"),
    CField("a_g_m_per_s2", doc="IMU vertical acceleration at the centre of mass"),
    CField("theta_rad", doc="IMU pitch angle, front up positive"),
    CField("phi_rad", doc="IMU roll angle, left up positive"),
    CField("i_coil_a", 4, doc="measured coil currents (read by the Kalman filter only)"),
)

_FV_OUTPUTS = (
    CField("current_a", 4, doc="current commands, LF RF LR RR"),
    CField("v_s_m_per_s", 4, doc="estimated body velocity above each damper"),
    CField("v_u_m_per_s", 4, doc="estimated wheel velocity"),
    CField("vertical_on", 4, "uint8_t", doc="sky-hook decision, eq. (4)"),
    CField("attitude_on", 4, "uint8_t", doc="attitude-rule decision, eq. (5)-(8)"),
    CField("attitude_active", 0, "uint8_t", doc="|theta| or |phi| above its threshold"),
)

_PAPER_STATE = (
    CField("a_prev", 7, doc="last integrator inputs [a_g, theta'', phi'', a_u (4)], m/s^2"),
    CField("hp", 7, doc="high-pass section outputs, m/s^2"),
    CField("vel", 7, doc="integrated velocities [v_g, theta', phi', v_u (4)], m/s and rad/s"),
)

_PAPER_INIT = """int j;
for (j = 0; j < 7; ++j) {
    s->a_prev[j] = ZERO;
    s->hp[j] = ZERO;
    s->vel[j] = ZERO;
}
"""

_PAPER_STEP = """/* section 3.1: body heave, pitch and roll accelerations, integrated per channel */
{R} acc[7];
{R} v_body[3];
int i, j;
acc[0] = in->a_g_m_per_s2;
for (i = 1; i < 3; ++i) {
    acc[i] = ZERO;
    for (j = 0; j < 4; ++j) {
        acc[i] += {C}_BODY_FROM_CORNERS[i][j] * in->a_s_m_per_s2[j];
    }
}
for (j = 0; j < 4; ++j) {
    acc[3 + j] = in->a_u_m_per_s2[j];
}
for (j = 0; j < 7; ++j) {
    /* s / (s + w_c), then 1 / (s + w_c), both by Tustin */
    const {R} hp = s->hp[j] + {C}_HP_GAIN * (acc[j] - s->a_prev[j]) - {C}_POLE_DISTANCE * s->hp[j];
    s->vel[j] = s->vel[j] + {C}_INT_GAIN * (hp + s->hp[j]) - {C}_POLE_DISTANCE * s->vel[j];
    s->hp[j] = hp;
    s->a_prev[j] = acc[j];
}
for (i = 0; i < 3; ++i) {
    v_body[i] = s->vel[i];
}
for (j = 0; j < 4; ++j) {
    v_s[j] = v_body[0] + {C}_PITCH_LEVERS_M[j] * v_body[1] + {C}_ROLL_LEVERS_M[j] * v_body[2];
    v_u[j] = s->vel[3 + j];
}
theta = in->theta_rad;
phi = in->phi_rad;
"""


def _paper_estimator(est, params, rate_hz: float) -> tuple[tuple, tuple, str, str, dict]:
    fs = float(est.rate_hz)
    if abs(fs - rate_hz) > 1e-9 * rate_hz:
        raise ExportError(
            f"estimator rate_hz = {fs:g} differs from the controller rate {rate_hz:g} Hz; "
            "allowed: the controller rate"
        )
    wc = 2.0 * math.pi * float(est.highpass_hz)
    two_fs = 2.0 * fs
    a, b = np.asarray(params.pitch_levers, float), np.asarray(params.roll_levers, float)
    g = np.stack([np.ones(4), a, b], axis=1)
    consts = (
        Constant("BODY_FROM_CORNERS", np.linalg.pinv(g), "least squares [a_g, theta'', phi''] "),
        Constant("HP_GAIN", two_fs / (two_fs + wc), "2 f_s / (2 f_s + w_c)"),
        Constant("INT_GAIN", 1.0 / (two_fs + wc), "1 / (2 f_s + w_c) [s]"),
        Constant("POLE_DISTANCE", 2.0 * wc / (two_fs + wc), "1 - pole = 2 w_c / (2 f_s + w_c)"),
    )
    info = {"estimator": "paper", "highpass_hz": float(est.highpass_hz)}
    return consts, _PAPER_STATE, _PAPER_INIT, _PAPER_STEP, info


def _kalman_state(n_buffer: int) -> tuple[CField, ...]:
    fields = [
        CField("x", 29, doc="posterior: q (7), q' (7), roads (4), biases (11), SI"),
        CField("i_prev_a", 4, doc="coil currents of the previous step"),
        CField("started", 0, "uint8_t", doc="0 before the first sample"),
    ]
    if n_buffer:
        fields += [
            CField("front_road_m", 2 * n_buffer, doc="ring of front road estimates (L, R)"),
            CField("pos", 0, "uint32_t", doc="ring position of this step"),
        ]
    return tuple(fields)


_KALMAN_INIT = """int j;
for (j = 0; j < 29; ++j) {
    s->x[j] = ZERO;
}
for (j = 0; j < 4; ++j) {
    s->i_prev_a[j] = ZERO;
}
s->started = 0u;
"""

_KALMAN_INIT_RING = """for (j = 0; j < 2 * {C}_N_BUFFER; ++j) {
    s->front_road_m[j] = ZERO;
}
s->pos = 0u;
"""

_KALMAN_HELPERS = """
/* Damper force beyond the nominal damping at each corner [N], eq. (2)-(3), at the
   deflection and rate of the estimate x, current i; the rear road as given. */
static void known_input(const {R} x[29], const {R} i_a[4], const {R} rear[2], {R} u[6])
{
    int j;
    for (j = 0; j < 4; ++j) {
        const {R} a = {C}_PITCH_LEVERS_M[j];
        const {R} b = {C}_ROLL_LEVERS_M[j];
        const {R} defl = x[0] + a * x[1] + b * x[2] - x[3 + j];
        const {R} v_rel = x[7] + a * x[8] + b * x[9] - x[10 + j];
        const {R} c = {C}_C1_NS_PER_M_A[j] * i_a[j] + {C}_C0_NS_PER_M[j];
        const {R} k = {C}_K1_N_PER_M_A[j] * i_a[j] + {C}_K0_N_PER_M[j];
        u[j] = (c - {C}_C_NOM_NS_PER_M) * v_rel + k * defl;
    }
    u[4] = rear[0];
    u[5] = rear[1];
}
"""

_KALMAN_STEP = """/* steady-state Kalman filter: predict with the known damper forces, update */
{R} xp[29], u[6], im[4], innov[11], mid[2], now[2];
int i, j;
for (j = 0; j < 4; ++j) {
    im[j] = HALF * (s->i_prev_a[j] + in->i_coil_a[j]); /* mean current over the period */
}
{PREVIEW}
if (s->started) {
    known_input(s->x, im, mid, u);
    for (i = 0; i < 18; ++i) {
        {R} acc = s->x[i];
        for (j = 0; j < 18; ++j) {
            acc += {C}_F_MINUS_I[i][j] * s->x[j];
        }
        for (j = 0; j < 6; ++j) {
            acc += {C}_F_MINUS_I[i][18 + j] * u[j];
        }
        xp[i] = acc;
    }
    for (i = 18; i < 29; ++i) {
        xp[i] = s->x[i] + {C}_F_TAIL_MINUS_1[i - 18] * s->x[i];
    }
} else {
    for (i = 0; i < 29; ++i) {
        xp[i] = s->x[i];
    }
}
known_input(xp, in->i_coil_a, now, u);
for (i = 0; i < 11; ++i) {
    {R} y_pred = xp[18 + i];
    for (j = 0; j < 18; ++j) {
        y_pred += {C}_HD[i][j] * xp[j];
    }
    for (j = 0; j < 6; ++j) {
        y_pred += {C}_HD[i][18 + j] * u[j];
    }
    innov[i] = -y_pred;
}
for (j = 0; j < 4; ++j) {
    innov[j] += in->a_s_m_per_s2[j];
    innov[4 + j] += in->a_u_m_per_s2[j];
}
innov[8] += in->a_g_m_per_s2;
innov[9] += in->theta_rad;
innov[10] += in->phi_rad;
for (i = 0; i < 29; ++i) {
    {R} acc = xp[i];
    for (j = 0; j < 11; ++j) {
        acc += {C}_GAIN[i][j] * innov[j];
    }
    s->x[i] = acc;
}
for (j = 0; j < 4; ++j) {
    s->i_prev_a[j] = in->i_coil_a[j];
    v_s[j] = s->x[7] + {C}_PITCH_LEVERS_M[j] * s->x[8] + {C}_ROLL_LEVERS_M[j] * s->x[9];
    v_u[j] = s->x[10 + j];
}
{STORE}s->started = 1u;
theta = s->x[1];
phi = s->x[2];
"""

_PREVIEW_ON = """/* the rear wheels run in the front wheels' tracks, delay_samples later */
{
    const uint32_t n = (uint32_t){C}_N_BUFFER;
    const {R} *r0 = &s->front_road_m[2u * ((s->pos + {C}_TAP_MID) % n)];
    const {R} *r1 = &s->front_road_m[2u * ((s->pos + {C}_TAP_MID + 1u) % n)];
    const {R} *q0 = &s->front_road_m[2u * ((s->pos + {C}_TAP_NOW) % n)];
    const {R} *q1 = &s->front_road_m[2u * ((s->pos + {C}_TAP_NOW + 1u) % n)];
    for (j = 0; j < 2; ++j) {
        mid[j] = r0[j] + {C}_W_MID * (r1[j] - r0[j]);
        now[j] = q0[j] + {C}_W_NOW * (q1[j] - q0[j]);
    }
}"""

_PREVIEW_OFF = """for (j = 0; j < 2; ++j) {
    mid[j] = ZERO;
    now[j] = ZERO;
}"""

_STORE_ON = """s->front_road_m[2u * s->pos] = s->x[14];
s->front_road_m[2u * s->pos + 1u] = s->x[15];
s->pos = (s->pos + 1u) % (uint32_t){C}_N_BUFFER;
"""


def preview_taps(delay: float) -> tuple[tuple[int, ...], tuple[float, float]]:
    """Rows (relative to step ``k``) and weights of the filter's two rear-road reads.

    The prediction into step ``k`` reads the front road estimate at sample
    ``k - 0.5 - delay`` (mid-period), the measurement at ``k - delay``, each linearly
    interpolated between two stored samples (the rule of
    :class:`estimation.full_vehicle_kf.FullVehicleKalman`).
    """
    t_mid, t_now = -0.5 - delay, -delay
    i0, j0 = math.floor(t_mid), math.floor(t_now)
    return (i0, i0 + 1, j0, j0 + 1), (t_mid - i0, t_now - j0)


def _kalman_estimator(est, params, rate_hz: float):
    # imported here: estimation's Kalman stack is only needed for this estimator
    from estimation.full_vehicle_kf import N_DYN, N_X

    if est.n_schedule != 0:
        raise ExportError(
            f"Kalman filter gain_schedule_s gives {est.n_schedule} time-varying gains; "
            "allowed: 0 (the steady-state gain only)"
        )
    fs = float(est.rate_hz)
    if abs(fs - rate_hz) > 1e-9 * rate_hz:
        raise ExportError(
            f"Kalman filter rate_hz = {fs:g} differs from the controller rate {rate_hz:g} Hz; "
            "allowed: the controller rate"
        )
    fb = np.asarray(est.fb, dtype=float).copy()
    fb[:, :N_DYN] -= np.eye(N_DYN)
    d = est.damper
    four = lambda v: np.broadcast_to(np.asarray(v, dtype=float), (4,)).copy()  # noqa: E731
    consts = [
        Constant("F_MINUS_I", fb, "[F - I, B] of the mechanics and roads (18 x 24)"),
        Constant("F_TAIL_MINUS_1", np.asarray(est.f_tail, float) - 1.0, "bias decay - 1"),
        Constant("HD", np.asarray(est.hd, float), "[H, D] of the 11 measurements (11 x 24)"),
        Constant("GAIN", np.asarray(est.gains[-1], float), "steady-state (DARE) gain 29 x 11"),
        Constant("C0_NS_PER_M", four(d.c0), "damper c0, eq. (2)"),
        Constant("C1_NS_PER_M_A", four(d.c1), "damper c1, eq. (2)"),
        Constant("K0_N_PER_M", four(d.k0), "damper k0, eq. (3)"),
        Constant("K1_N_PER_M_A", four(d.k1), "damper k1, eq. (3)"),
        Constant("C_NOM_NS_PER_M", float(est.c_nom), "nominal damping inside F"),
    ]
    n_buffer = int(est.n_buffer)
    step = _KALMAN_STEP
    if n_buffer:
        offsets, (w_mid, w_now) = preview_taps(float(est.delay_samples))
        consts += [
            Constant("W_MID", w_mid, "interpolation weight of the prediction's read"),
            Constant("W_NOW", w_now, "interpolation weight of the measurement's read"),
        ]
        step = step.replace("{PREVIEW}", _PREVIEW_ON).replace("{STORE}", _STORE_ON)
        taps = (
            f"#define {{C}}_N_BUFFER {n_buffer}\n"
            f"#define {{C}}_TAP_MID {offsets[0] % n_buffer}u\n"
            f"#define {{C}}_TAP_NOW {offsets[2] % n_buffer}u\n"
        )
        init = _KALMAN_INIT + _KALMAN_INIT_RING
    else:
        step = step.replace("{PREVIEW}", _PREVIEW_OFF).replace("{STORE}", "")
        taps = ""
        init = _KALMAN_INIT
    if N_X != 29:
        raise AssertionError("the generated Kalman step is written for 29 states")
    info = {
        "estimator": "kalman",
        "n_buffer": n_buffer,
        "delay_samples": float(est.delay_samples),
    }
    return tuple(consts), _kalman_state(n_buffer), init, step, info, taps + _KALMAN_HELPERS


_MIXED_RULE = """/* eq. (4) and the attitude rule eq. (5)-(8) at every corner, mixed (3.4) */
{
    const uint8_t active = (uint8_t)((ABS(theta) > {C}_THETA_THRESHOLD_RAD)
        || (ABS(phi) > {C}_PHI_THRESHOLD_RAD));
    out->attitude_active = active;
    for (j = 0; j < 4; ++j) {
        const {R} v_rel = v_s[j] - v_u[j];
        const {R} p = {C}_PITCH_LEVERS_M[j] * theta;
        const {R} r = {C}_ROLL_LEVERS_M[j] * phi;
        const uint8_t vertical = (uint8_t)(v_s[j] * v_rel >= ZERO);
        const uint8_t compressed = (uint8_t)(((p < ZERO) && (r < ZERO))
            || ((p < ZERO) && (r >= ZERO) && (ABS(p) >= ABS(r)))
            || ((p >= ZERO) && (r < ZERO) && (ABS(p) < ABS(r))));
        uint8_t att = compressed ? (uint8_t)(v_rel < ZERO) : (uint8_t)(v_rel >= ZERO);
        {R} both, split;
{EQ7}        out->vertical_on[j] = vertical;
        out->attitude_on[j] = att;
        both = vertical ? {C}_I_MAX_A : {C}_I_MIN_A;
        split = vertical ? {C}_RHO * {C}_I_MAX_A : {C}_MU * {C}_I_MAX_A;
        out->current_a[j] = (active && (vertical != att)) ? split : both;
    }
}
"""

_EQ7_PRINTED = """        if ((p < ZERO) && (r >= ZERO) && (ABS(p) < ABS(r))) {
            att = (uint8_t)(v_rel <= ZERO); /* eq. (7) second branch as printed */
        }
"""

_SKYHOOK_RULE = """/* eq. (4) at every corner */
out->attitude_active = 0u;
(void)theta;
(void)phi;
for (j = 0; j < 4; ++j) {
    const {R} v_rel = v_s[j] - v_u[j];
    out->vertical_on[j] = (uint8_t)(v_s[j] * v_rel >= ZERO);
    out->attitude_on[j] = 0u;
    out->current_a[j] = out->vertical_on[j] ? {C}_I_MAX_A : {C}_I_MIN_A;
}
"""

_PASSIVE_RULE = """(void)theta;
(void)phi;
out->attitude_active = 0u;
for (j = 0; j < 4; ++j) {
    out->vertical_on[j] = 0u;
    out->attitude_on[j] = 0u;
    out->current_a[j] = {C}_CURRENT_A;
}
"""


def full_vehicle_program(
    ctrl,
    estimator,
    params,
    prefix: str = "fv_controller",
    precision: str = "float32",
    rate_hz: float = 400.0,
) -> CProgram:
    """The C program of the paper's full controller: estimator, then the rule.

    Parameters
    ----------
    ctrl : CornerSkyHook, MixedController, Passive, design.lqr.ClippedLQR or
        design.lqr.WeightedLQR (exported as the ClippedLQR of its gain)
        The rule (gains in SI units).
    estimator : PaperEstimator, FullVehicleKalman or None
        The paper's integrate-and-filter estimator (estimation.baseline), or the Kalman
        filter (estimation.full_vehicle_kf) built with
        ``gain_schedule_s = 0`` (the DARE gain only); ``None`` with the clipped LQR,
        which reads the plant state and the road.
    params : workbench.full_vehicle.FullVehicleParams
        The vehicle (corner levers of the estimator).
    prefix, precision, rate_hz : the C names' prefix, ``"float32"`` or ``"float64"``,
        and the controller rate [Hz] (the estimator's rate).
    """
    # imported here: estimation sits beside this package, needed only for this program
    from estimation.baseline import PaperEstimator
    from estimation.full_vehicle_kf import FullVehicleKalman

    check_prefix(prefix)
    check_precision(precision)
    if isinstance(ctrl, WeightedLQR):  # a tuned LQR: its gain, designed once here
        ctrl = ctrl.clipped()
    if isinstance(ctrl, ClippedLQR):
        if estimator is not None:
            raise ExportError(
                f"estimator = {type(estimator).__name__} with ClippedLQR; allowed: None (the "
                "clipped LQR feeds back the plant state and the road, no estimator)"
            )
        return _fv_lqr_program(ctrl, prefix, precision, rate_hz)
    law = full_vehicle_law(ctrl)
    helpers = ""
    if isinstance(estimator, PaperEstimator):
        e_consts, e_state, e_init, e_step, e_info = _paper_estimator(estimator, params, rate_hz)
    elif isinstance(estimator, FullVehicleKalman):
        e_consts, e_state, e_init, e_step, e_info, helpers = _kalman_estimator(
            estimator, params, rate_hz
        )
    else:
        raise ExportError(
            f"estimator {type(estimator).__name__} does not export; allowed: PaperEstimator, "
            "FullVehicleKalman"
        )
    a, b = np.asarray(params.pitch_levers, float), np.asarray(params.roll_levers, float)
    consts = [
        Constant("PITCH_LEVERS_M", a, "a_i: body displacement per pitch angle at each corner"),
        Constant("ROLL_LEVERS_M", b, "b_i: body displacement per roll angle at each corner"),
        *e_consts,
    ]
    g = dict(law.gains)
    if law.law == "mixed":
        if not (np.allclose(g["pitch_levers_m"], a) and np.allclose(g["roll_levers_m"], b)):
            raise ExportError(
                "MixedController.geometry differs from the vehicle's corner levers; allowed: "
                "the controller built for the same vehicle (MixedController.for_vehicle)"
            )
        for k in ("i_min_a", "i_max_a", "rho", "mu", "theta_threshold_rad", "phi_threshold_rad"):
            consts.append(Constant(k.upper(), g[k], k))
        rule = _MIXED_RULE.replace("{EQ7}", _EQ7_PRINTED if g["eq7"] == "printed" else "")
    elif law.law == "skyhook":
        consts += [Constant("I_MIN_A", g["i_min_a"]), Constant("I_MAX_A", g["i_max_a"])]
        rule = _SKYHOOK_RULE
    else:
        consts.append(Constant("CURRENT_A", g["current_a"], "constant current"))
        rule = _PASSIVE_RULE
    step = (
        "{R} v_s[4], v_u[4], theta, phi;\n"
        + e_step.replace("int i, j;\n", "")
        + rule
        + "for (j = 0; j < 4; ++j) {\n"
        "    out->v_s_m_per_s[j] = v_s[j];\n"
        "    out->v_u_m_per_s[j] = v_u[j];\n"
        "}\n"
    )
    step = "int i, j;\n" + step
    return CProgram(
        prefix=prefix,
        precision=precision,
        law=f"full-vehicle {law.law} with the {e_info['estimator']} estimator",
        rate_hz=float(rate_hz),
        inputs=_FV_INPUTS,
        outputs=_FV_OUTPUTS,
        state=e_state,
        constants=tuple(consts),
        init_body=_indent(e_init),
        step_body=_indent(step),
        helpers=helpers,
        gains={"law": law.law, **g, **e_info},
    )
