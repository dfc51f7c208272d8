"""The controller registry: every ``[[controllers]]`` table names a registered ``type``.

A controller type is a builder ``build(c, ctx) -> controller`` with the config keys it
reads (a schema of :class:`experiments.config.Field`) and the plants it runs on. The
same table works in every kind that simulates controllers (quarter-car studies,
full-vehicle road tests, the quarter-car estimation study). Registering a new type is
one call, from any module (a user's own file, a test)::

    @register_controller("my_law", {"gain": Field((float,), default=1.0, lo=0.0)})
    def _build(c, ctx):
        return MyLaw(c["gain"])

``ctx`` (:class:`BuildContext`) gives the plant (``"quarter_car"`` or
``"full_vehicle"``) and its parameters, for laws that need the vehicle's geometry.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from design.lqr import LQR_WEIGHT_KEYS, clipped_lqr
from design.mpc import QP_SOLVERS, qp_mpc, qp_mpc_jax
from design.nmpc import SOLVERS as NMPC_SOLVERS
from design.nmpc import nonlinear_mpc
from experiments.config import ConfigError, Field, Tagged
from workbench.attitude import EQ7_READINGS, AttitudeCompensation, CornerSkyHook, MixedController
from workbench.controllers import (
    ADD,
    SHADD,
    FuzzyController,
    Groundhook,
    HybridSkyGround,
    Passive,
    SkyHook,
    SmoothSkyHook,
)
from workbench.full_vehicle import FullVehicle
from workbench.paper import CURRENT_LIMITS_A, SECTION34_MIXED_RULE, SECTION51_SENSORS
from workbench.quarter_car import QuarterCar

__all__ = [
    "PLANTS",
    "BuildContext",
    "ControllerType",
    "apply_gains",
    "build_controller",
    "controller_schema",
    "controller_types",
    "lqr_weights",
    "register_controller",
]

PLANTS = ("quarter_car", "full_vehicle")


@dataclass(frozen=True)
class BuildContext:
    """What a builder may use: the plant's name and parameters, where the table is, the
    control rate [Hz], and whether the kind can feed a controller the plant state
    (``state_feedback``: only kinds that run true states with
    :class:`workbench.simulate.FullStateObserver`)."""

    plant: str
    params: Any
    source: str = ""
    where: str = "controllers"
    control_rate_hz: float = SECTION51_SENSORS["rate_hz"]
    state_feedback: bool = False

    @property
    def plant_model(self) -> Any:
        """The plant object (``QuarterCar()`` or ``FullVehicle`` for the parameters)."""
        if self.plant == "quarter_car":
            return QuarterCar()
        return FullVehicle.for_params(self.params)


@dataclass(frozen=True)
class ControllerType:
    """A registered controller type: its builder, config keys and plants."""

    name: str
    build: Callable[[dict, BuildContext], Any]
    schema: dict
    plants: tuple[str, ...]
    doc: str = ""
    # what the controller built from the table's defaults is: "jit" (traceable, in the
    # compiled loop) or "host" (workbench.host), and what it reads ("signals" or the
    # plant "state"); the contract test checks both against the built controller
    loop: str = "jit"
    observation: str = "signals"


_TYPES: dict[str, ControllerType] = {}

COMMON = {
    "name": Field((str,), required=True, doc="label in metrics.json and the report"),
    "type": Field((str,), required=True, doc="registered controller type"),
    "from_gains": Field(
        (str,),
        default=None,
        doc="gains.json of a tuning run (relative to the config's folder): its values "
        "replace the table's",
    ),
}


def register_controller(
    name: str,
    schema: dict | None = None,
    *,
    plants: tuple[str, ...] = PLANTS,
    doc: str = "",
    loop: str = "jit",
    observation: str = "signals",
):
    """Decorator: register ``build(c, ctx) -> controller`` as controller type ``name``.

    ``schema`` holds the type's own config keys (besides ``name`` and ``type``);
    ``plants`` the plants it runs on; ``loop`` (``"jit"`` or ``"host"``) and
    ``observation`` (``"signals"`` or ``"state"``) what the controller built from the
    defaults is and reads. Registering a name again replaces the entry.
    """
    bad = [p for p in plants if p not in PLANTS]
    if bad:
        raise ValueError(f"register_controller({name!r}): unknown plants {bad}; allowed: {PLANTS}")
    if loop not in ("jit", "host"):
        raise ValueError(f"register_controller({name!r}): loop = {loop!r}; allowed: jit, host")
    if observation not in ("signals", "state"):
        raise ValueError(
            f"register_controller({name!r}): observation = {observation!r}; allowed: signals, state"
        )

    def deco(build):
        _TYPES[name] = ControllerType(
            name, build, dict(schema or {}), tuple(plants), doc, loop, observation
        )
        return build

    return deco


def controller_types() -> dict[str, ControllerType]:
    """The registered controller types by name."""
    return dict(_TYPES)


def controller_schema(
    extra: dict | None = None, *, named: bool = True, default: str | None = None
) -> Tagged:
    """Schema of one controller table: ``name``, ``type`` and that type's keys.

    ``extra`` adds keys that every table of this kind accepts (for example the road
    test's ``damper``); ``named = False`` drops ``name`` (a kind's single
    ``[controller]`` table); ``default`` is the type when the table omits it.
    """
    common = {**COMMON, **(extra or {})}
    if not named:
        common.pop("name")
    return Tagged(
        tag="type",
        common=common,
        variants=lambda: {k: t.schema for k, t in _TYPES.items()},
        default=default,
    )


def build_controller(c: dict, ctx: BuildContext):
    """The controller of a validated table ``c`` for the plant in ``ctx``.

    Raises
    ------
    ConfigError
        If the type does not run on this plant, or the builder rejects a value (the
        message names the file and the table).
    """
    t = _TYPES[c["type"]]
    if c.get("from_gains") is not None:
        c = apply_gains(c, ctx)
    if ctx.plant not in t.plants:
        allowed = sorted(k for k, v in _TYPES.items() if ctx.plant in v.plants)
        raise ConfigError(
            f"{ctx.source}: key '{ctx.where}.type' = {c['type']!r} does not run on the "
            f"{ctx.plant.replace('_', ' ')}; allowed: {', '.join(allowed)}"
        )
    try:
        ctrl = t.build(c, ctx)
    except ValueError as exc:
        raise ConfigError(f"{ctx.source}: key '{ctx.where}': {exc}") from exc
    if getattr(ctrl, "observation", "signals") == "state" and not ctx.state_feedback:
        raise ConfigError(
            f"{ctx.source}: key '{ctx.where}.type' = {c['type']!r} feeds back the plant state, "
            "which this kind does not give its controllers (they see sensor, estimated or "
            "named signals); it runs in kind 'quarter_car'"
        )
    return ctrl


def apply_gains(c: dict, ctx: BuildContext) -> dict:
    """The table ``c`` with the values of its ``from_gains`` file (a ``gains.json`` of
    the ``tuning`` kind; a relative path is taken from the config's folder).

    Raises
    ------
    ConfigError
        The file is missing or not JSON, was tuned for another controller type, or names
        a key the type does not have (the message names the config, the key and the file).
    """
    where = f"{ctx.source}: key '{ctx.where}.from_gains'"
    path = Path(c["from_gains"]).expanduser()
    if not path.is_absolute() and ctx.source:
        path = Path(ctx.source).resolve().parent / path
    try:
        gains = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{where} = {c['from_gains']!r}: cannot read {path}: {exc}") from exc
    if not isinstance(gains, dict) or not isinstance(gains.get("values"), dict):
        raise ConfigError(f"{where}: {path} has no 'values' table (not a gains.json)")
    if gains.get("controller") != c["type"]:
        raise ConfigError(
            f"{where}: {path} was tuned for controller type {gains.get('controller')!r}, "
            f"the table's type is {c['type']!r}"
        )
    schema = _TYPES[c["type"]].schema
    for key, value in gains["values"].items():
        if key not in schema:
            raise ConfigError(
                f"{where}: {path} sets {key!r}, which type {c['type']!r} does not have; "
                f"allowed: {', '.join(sorted(schema))}"
            )
        if not (isinstance(value, int | float) and math.isfinite(value)):
            raise ConfigError(f"{where}: {path} sets {key!r} = {value!r}; allowed: a number")
    return {**c, **{k: float(v) for k, v in gains["values"].items()}}


# -- the shipped types -------------------------------------------------------------------
_pos = {"lo": 0.0, "lo_open": True}
_I_MIN, _I_MAX = CURRENT_LIMITS_A
_LIMITS = {
    "i_min_a": Field((float,), default=_I_MIN, lo=_I_MIN, hi=_I_MAX, doc="current when off [A]"),
    "i_max_a": Field((float,), default=_I_MAX, lo=_I_MIN, hi=_I_MAX, doc="current when on [A]"),
}
_ATTITUDE = {
    "theta_threshold_deg": Field((float,), default=0.1, lo=0.0, doc="pitch dead band [deg]"),
    "phi_threshold_deg": Field((float,), default=0.1, lo=0.0, doc="roll dead band [deg]"),
    "eq7": Field((str,), default="principle", choices=EQ7_READINGS, doc="reading of eq. (7)"),
}


def _lim(c: dict) -> dict:
    return {"i_min": c["i_min_a"], "i_max": c["i_max_a"]}


def _att(c: dict) -> dict:
    return {
        "theta_threshold": math.radians(c["theta_threshold_deg"]),
        "phi_threshold": math.radians(c["phi_threshold_deg"]),
        "eq7": c["eq7"],
    }


@register_controller(
    "passive",
    {"current_a": Field((float,), default=_I_MIN, lo=_I_MIN, hi=_I_MAX, doc="constant [A]")},
    doc="constant current (0 A: the paper's passive MR damper)",
)
def _passive(c, ctx):
    return Passive(c["current_a"])


@register_controller("skyhook", _LIMITS, doc="on/off sky-hook, eq. (4), at every damper")
def _skyhook(c, ctx):
    if ctx.plant == "full_vehicle":
        return CornerSkyHook(**_lim(c))
    return SkyHook(**_lim(c))


@register_controller(
    "smooth_skyhook",
    {"width_m2_per_s2": Field((float,), default=1e-4, **_pos), **_LIMITS},
    doc="sigmoid surrogate of eq. (4) for gradients",
)
def _smooth_skyhook(c, ctx):
    return SmoothSkyHook(c["width_m2_per_s2"], **_lim(c))


@register_controller("groundhook", _LIMITS, doc="on/off groundhook")
def _groundhook(c, ctx):
    return Groundhook(**_lim(c))


@register_controller(
    "hybrid",
    {"weight": Field((float,), default=0.5, lo=0.0, hi=1.0, doc="1 sky-hook, 0 ground"), **_LIMITS},
    doc="hybrid sky-hook/groundhook",
)
def _hybrid(c, ctx):
    return HybridSkyGround(c["weight"], **_lim(c))


@register_controller(
    "add", _LIMITS, plants=("quarter_car",), doc="acceleration-driven damper (ADD)"
)
def _add(c, ctx):
    return ADD(**_lim(c))


@register_controller(
    "sh_add",
    {"alpha_hz": Field((float,), default=2.0, **_pos, doc="crossover frequency [Hz]"), **_LIMITS},
    plants=("quarter_car",),
    doc="mixed sky-hook / ADD (Savaresi & Spelta 2007)",
)
def _sh_add(c, ctx):
    return SHADD(2.0 * math.pi * c["alpha_hz"], **_lim(c))


@register_controller(
    "fuzzy",
    {
        "v_s_scale_m_per_s": Field((float,), default=0.1, **_pos),
        "v_rel_scale_m_per_s": Field((float,), default=0.2, **_pos),
        **_LIMITS,
    },
    plants=("quarter_car",),
    doc="fuzzy controller of Table C1",
)
def _fuzzy(c, ctx):
    return FuzzyController(c["v_s_scale_m_per_s"], c["v_rel_scale_m_per_s"], **_lim(c))


@register_controller(
    "mixed",
    {
        "rho": Field((float,), default=SECTION34_MIXED_RULE["rho"], lo=0.0, hi=1.0),
        "mu": Field((float,), default=SECTION34_MIXED_RULE["mu"], lo=0.0, hi=1.0),
        **_ATTITUDE,
        **_LIMITS,
    },
    plants=("full_vehicle",),
    doc="the paper's combined controller: sky-hook + attitude, mixed by rho/mu (3.4)",
)
def _mixed(c, ctx):
    return MixedController.for_vehicle(ctx.params, rho=c["rho"], mu=c["mu"], **_att(c), **_lim(c))


@register_controller(
    "attitude",
    {**_ATTITUDE, **_LIMITS},
    plants=("full_vehicle",),
    doc="attitude compensation alone, eq. (5)-(8)",
)
def _attitude(c, ctx):
    return AttitudeCompensation.for_vehicle(ctx.params, **_att(c), **_lim(c))


_LQR_DEFAULTS = {
    "weight_body_vel_s2_per_m2": 0.0,
    "weight_pitch_rate_s2_per_rad2": 0.0,
    "weight_roll_rate_s2_per_rad2": 0.0,
    "weight_body_acc_s4_per_m2": 1.0,
    "weight_suspension_travel_per_m2": 100.0,
    "weight_tyre_load_per_n2": 1e-6,
    "weight_pitch_acc_s4_per_rad2": 0.0,
    "weight_roll_acc_s4_per_rad2": 0.0,
}


@register_controller(
    "clipped_lqr",
    {
        **{
            k: Field((float,), default=_LQR_DEFAULTS[k], lo=0.0, doc=f"LQR weight on {v}")
            for k, v in LQR_WEIGHT_KEYS.items()
        },
        "force_weight_per_n2": Field(
            (float,), default=1e-8, lo=0.0, doc="LQR weight on each damper force"
        ),
    },
    doc="clipped-optimal LQR on the force model (design.lqr), fed the plant state; "
    "currents within the damper's limits",
    observation="state",
)
def _clipped_lqr(c, ctx):
    return clipped_lqr(
        ctx.plant_model,
        ctx.params,
        weights=lqr_weights(c),
        force_weight=c["force_weight_per_n2"],
        control_rate_hz=ctx.control_rate_hz,
    )


def lqr_weights(c: dict) -> dict:
    """Output -> weight of a ``clipped_lqr`` or ``qp_mpc`` table (the positive ones;
    keys of :func:`design.lqr.output_weights`)."""
    return {v: c[k] for k, v in LQR_WEIGHT_KEYS.items() if c[k] > 0.0}


_WEIGHT_FIELDS = {
    k: Field((float,), default=_LQR_DEFAULTS[k], lo=0.0, doc=f"weight on {v}")
    for k, v in LQR_WEIGHT_KEYS.items()
}


@register_controller(
    "qp_mpc",
    {
        **_WEIGHT_FIELDS,
        "force_weight_per_n2": Field(
            (float,), default=1e-8, lo=0.0, lo_open=True, doc="weight on each commanded force"
        ),
        "horizon": Field((int,), default=20, lo=1, doc="prediction steps N"),
        "preview": Field((bool,), default=False, doc="the road ahead as a known disturbance"),
        "solver": Field(
            (str,),
            default="osqp",
            choices=(*QP_SOLVERS, "jax"),
            doc="QP solver: OSQP, DAQP or ProxQP in the host loop, or 'jax' (design.boxqp, "
            "inside the jitted loop)",
        ),
        "jax_set_updates": Field(
            (int,),
            default=None,
            lo=1,
            doc="solver = 'jax' only: active-set updates per step before the sky-hook "
            "fallback (default 20)",
        ),
        "coil_lag": Field((bool,), default=True, doc="model the coil lag on the force"),
    },
    doc="QP-MPC on the force model (design.mpc), fed the plant state; host loop, or the "
    "jitted loop with solver = 'jax'",
    loop="host",  # with the default solver, OSQP
    observation="state",
)
def _qp_mpc(c, ctx):
    opts = {
        "weights": lqr_weights(c),
        "force_weight": c["force_weight_per_n2"],
        "horizon": c["horizon"],
        "control_rate_hz": ctx.control_rate_hz,
        "preview": c["preview"],
        "coil_lag": c["coil_lag"],
    }
    updates = c.get("jax_set_updates")  # no default: None (absent) is allowed
    if c["solver"] == "jax":
        limit = {} if updates is None else {"iterations": updates}  # else the twin's default
        return qp_mpc_jax(ctx.plant_model, ctx.params, **limit, **opts)
    if updates is not None:
        raise ConfigError(
            f"{ctx.source}: key '{ctx.where}.jax_set_updates' = {updates!r} "
            f"applies only to solver = 'jax' (this table has solver = {c['solver']!r})"
        )
    return qp_mpc(ctx.plant_model, ctx.params, solver=c["solver"], **opts)


_NMPC_WEIGHTS = {
    "weight_body_acc_s4_per_m2": "body_acc",
    "weight_suspension_travel_per_m2": "suspension_travel",
    "weight_tyre_load_per_n2": "tyre_load",
}


@register_controller(
    "nmpc",
    {
        **{
            k: Field((float,), default=1.0 if v == "body_acc" else 0.0, lo=0.0, doc=f"on {v}")
            for k, v in _NMPC_WEIGHTS.items()
        },
        "current_weight_per_a2": Field((float,), default=1e-6, lo=0.0, doc="on each command"),
        "horizon": Field((int,), default=20, lo=1, doc="prediction steps N"),
        "interval_steps": Field(
            (int,), default=1, lo=1, doc="control periods per prediction interval"
        ),
        "substeps": Field((int,), default=1, lo=1, doc="RK4 steps per prediction interval"),
        "preview": Field((bool,), default=False, doc="the road ahead as a known disturbance"),
        "solver": Field((str,), default="sqpmethod", choices=NMPC_SOLVERS, doc="NLP solver"),
        "max_iter": Field((int,), default=50, lo=0, doc="iterations per solve"),
    },
    plants=("quarter_car",),
    doc="nonlinear MPC on CasADi with the Bouc-Wen damper and coil lag (design.nmpc); host loop",
    loop="host",
    observation="state",
)
def _nmpc(c, ctx):
    return nonlinear_mpc(
        ctx.plant_model,
        ctx.params,
        weights={v: c[k] for k, v in _NMPC_WEIGHTS.items() if c[k] > 0.0},
        horizon=c["horizon"],
        control_rate_hz=ctx.control_rate_hz,
        interval_steps=c["interval_steps"],
        substeps=c["substeps"],
        current_weight=c["current_weight_per_a2"],
        preview=c["preview"],
        solver=c["solver"],
        max_iter=c["max_iter"],
    )
