"""The ``[plant]`` and ``[simulation]`` tables: one schema for both plants and their builders.

Every kind that simulates a car reads

.. code-block:: toml

    [plant]
    type = "quarter_car"        # or "full_vehicle"
    damper = "calibrated"       # a damper set (damper_set_names()), then overrides
    alpha_n = 100.0             # ... of any damper parameter, unit in the key

    [simulation]
    control_rate_hz = 400.0
    integration_rate_hz = 2000.0   # an integer multiple of the control rate

The damper keys (``damper``, ``yield_share`` and the parameter overrides of
:data:`DAMPER_KEYS`) are the same on both plants; the vehicle keys are the plant's
own (:data:`QUARTER_CAR_KEYS`, :data:`FULL_VEHICLE_KEYS`). A kind accepts the plant
types it can run (:func:`plant_schema`). Configs written for the tables this one
replaces (``[vehicle]``, ``[damper]``, ``simulation.substeps``) are translated by
:func:`upgrade_legacy_tables`, with one deprecation line per translated table.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from experiments.config import ConfigError, Field, Tagged
from workbench.damper import TABLE1_CORRECTED, TABLE1_PRINTED, MRDamperParams
from workbench.full_vehicle import (
    SECTION22_LINEAR,
    SUV_DEFAULT,
    FullVehicleParams,
    passive_damper,
    section22_damper,
)
from workbench.paper import CURRENT_LIMITS_A, SECTION22_DAMPING, SECTION51_SENSORS
from workbench.quarter_car import (
    CALIBRATED,
    CALIBRATED_DAMPER,
    SECTION41_PRINTED,
    SECTION41_SWAPPED,
    QuarterCarParams,
)
from workbench.simulate import INTEGRATION_RATE_HZ, StepTooCoarse, check_integration_step

__all__ = [
    "DAMPER_KEYS",
    "FULL_VEHICLE_KEYS",
    "PLANT_TYPES",
    "QUARTER_CAR_KEYS",
    "SIMULATION_SCHEMA",
    "build_damper",
    "build_full_vehicle",
    "build_quarter_car",
    "check_step",
    "damper_set",
    "damper_set_names",
    "integration_substeps",
    "plant_schema",
    "run_labels",
    "upgrade_legacy_tables",
]

PLANT_TYPES = ("quarter_car", "full_vehicle")

_DAMPER_SETS = {
    "calibrated": CALIBRATED_DAMPER,  # quarter car calibrated to Table 3
    "table1_printed": TABLE1_PRINTED,
    "table1_corrected": TABLE1_CORRECTED,
    "section22_linear": SECTION22_LINEAR,
}
# config key -> MRDamperParams field
DAMPER_KEYS = {
    "c0_n_s_per_m": "c0",
    "c1_n_s_per_m_a": "c1",
    "k0_n_per_m": "k0",
    "k1_n_per_m_a": "k1",
    "alpha_n": "alpha",
    "gamma_per_m": "gamma",
    "zeta_per_m": "zeta",
    "a_per_m": "A",
    "n": "n",
    "tau_coil_s": "tau_coil",
    "i_min_a": "i_min",
    "i_max_a": "i_max",
}
QUARTER_CAR_PRESETS = {
    "calibrated": CALIBRATED,
    "section41_printed": SECTION41_PRINTED,
    "section41_swapped": SECTION41_SWAPPED,
}
# config key -> QuarterCarParams field
QUARTER_CAR_KEYS = {"m_s_kg": "m_s", "m_u_kg": "m_u", "k_s_n_per_m": "k_s", "k_t_n_per_m": "k_t"}
# config key -> (FullVehicleParams field, axle or None)
FULL_VEHICLE_KEYS = {
    "m_s_kg": ("m_s", None),
    "i_yy_kgm2": ("i_yy", None),
    "i_xx_kgm2": ("i_xx", None),
    "l_f_m": ("l_f", None),
    "l_r_m": ("l_r", None),
    "b_f_m": ("b_f", None),
    "b_r_m": ("b_r", None),
    "k_s_front_n_per_m": ("k_s", "front"),
    "k_s_rear_n_per_m": ("k_s", "rear"),
    "k_t_front_n_per_m": ("k_t", "front"),
    "k_t_rear_n_per_m": ("k_t", "rear"),
    "m_u_front_kg": ("m_u", "front"),
    "m_u_rear_kg": ("m_u", "rear"),
}
_DEFAULT_DAMPER = {"quarter_car": "calibrated", "full_vehicle": "section22_linear"}


def damper_set_names() -> tuple[str, ...]:
    """Damper parameter sets a config may name (``[plant] damper``)."""
    return tuple(sorted(_DAMPER_SETS))


def damper_set(name: str, alpha_n: float | None = None) -> MRDamperParams:
    """The damper set ``name``, with ``alpha`` replaced by ``alpha_n`` [N] if given."""
    if name not in _DAMPER_SETS:
        raise ConfigError(
            f"damper = {name!r} is not a known damper set; allowed: {', '.join(damper_set_names())}"
        )
    d = _DAMPER_SETS[name]
    return d if alpha_n is None else d.replace(alpha=float(alpha_n))


_I_MIN, _I_MAX = CURRENT_LIMITS_A
_pos = {"lo": 0.0, "lo_open": True}


def _damper_schema(plant_type: str) -> dict:
    s = {
        "damper": Field(
            (str,),
            default=_DEFAULT_DAMPER[plant_type],
            choices=damper_set_names(),
            doc="MR damper parameter set",
        ),
        "yield_share": Field(
            (float,),
            default=0.0,
            lo=0.0,
            hi=1.0,
            doc="share of section 2.2's field-dependent damping carried by a yield force "
            "(section22_linear only; workbench.section22_damper)",
        ),
    }
    s.update(
        {
            k: Field((float,), default=None, doc=f"override of MRDamperParams.{v}")
            for k, v in DAMPER_KEYS.items()
        }
    )
    s["tau_coil_s"] = Field(
        (float,), default=None, **_pos, doc="override of the coil time constant tau_coil"
    )
    s["i_min_a"] = Field((float,), default=None, lo=_I_MIN, hi=_I_MAX, doc="override of i_min")
    s["i_max_a"] = Field((float,), default=None, lo=_I_MIN, hi=_I_MAX, doc="override of i_max")
    return s


def _quarter_car_schema() -> dict:
    s = {
        "preset": Field(
            (str,), default="calibrated", choices=tuple(QUARTER_CAR_PRESETS), doc="vehicle set"
        )
    }
    s.update(
        {k: Field((float,), default=None, **_pos, doc="override (SI)") for k in QUARTER_CAR_KEYS}
    )
    return {**s, **_damper_schema("quarter_car")}


def _full_vehicle_schema() -> dict:
    s = {
        "passive_c_ns_per_m": Field(
            (float,),
            default=SECTION22_DAMPING["passive"],
            lo=0.0,
            doc="original passive damper (section 2.2) [N s/m]",
        ),
        "tyre_liftoff": Field((bool,), default=True, doc="tyres cannot pull"),
    }
    s.update(
        {
            k: Field(
                (float,), default=None, **_pos, doc="override of the calibrated SUV value (SI)"
            )
            for k in FULL_VEHICLE_KEYS
        }
    )
    return {**s, **_damper_schema("full_vehicle")}


_VARIANTS = {"quarter_car": _quarter_car_schema, "full_vehicle": _full_vehicle_schema}


def plant_schema(*types: str) -> Tagged:
    """The ``[plant]`` table of a kind that runs the plant ``types`` (the first is the
    default when the table omits ``type``)."""
    bad = [t for t in types if t not in PLANT_TYPES]
    if not types or bad:
        raise ValueError(f"plant_schema: types {types!r}; allowed: {', '.join(PLANT_TYPES)}")
    common = {"type": Field((str,), default=types[0], choices=types, doc="plant model")}
    return Tagged("type", common, lambda: {t: _VARIANTS[t]() for t in types}, default=types[0])


SIMULATION_SCHEMA = {
    "control_rate_hz": Field(
        (float,), default=SECTION51_SENSORS["rate_hz"], **_pos, doc="controller rate"
    ),
    "integration_rate_hz": Field(
        (float,),
        default=INTEGRATION_RATE_HZ,
        **_pos,
        doc="RK4 rate, an integer multiple of the control rate",
    ),
}


def integration_substeps(
    sim: dict, source: str, rate_hz: float | None = None, key: str = ""
) -> int:
    """Integration steps per control (or sensor, ``rate_hz``) period; the rates must be
    integer multiples (``key`` names the table of ``rate_hz`` in the message)."""
    rate = sim["control_rate_hz"] if rate_hz is None else rate_hz
    ratio = sim["integration_rate_hz"] / rate
    n = round(ratio)
    if abs(ratio - n) > 1e-9 * ratio or n < 1:
        what = key or "'simulation.control_rate_hz'"
        raise ConfigError(
            f"{source}: key 'simulation.integration_rate_hz' = {sim['integration_rate_hz']:g} "
            f"is not an integer multiple of {what} = {rate:g} Hz"
        )
    return n


def check_step(plant, params: Any, sim: dict, source: str, sensor_rate_hz: float | None = None):
    """The integration rate of ``[simulation]`` against the plant's fastest mode at each
    of ``params`` (one set or a list): RK4 stable at
    :data:`workbench.simulate.RK4_STEP_MARGIN` times the step, else a config error naming
    the key and the smallest rate that works (:func:`workbench.simulate.check_integration_step`)."""
    rate = sim["control_rate_hz"] if sensor_rate_hz is None else sensor_rate_hz
    for par in params if isinstance(params, list | tuple) else [params]:
        try:
            check_integration_step(
                plant,
                par,
                sim["integration_rate_hz"],
                sensor_rate_hz=rate,
                rate_name="'simulation.integration_rate_hz'",
            )
        except StepTooCoarse as exc:
            raise ConfigError(f"{source}: key {exc}") from exc


def run_labels(controller: str, seeds, what: str = "seed") -> list[str]:
    """One name per run of ``controller`` over ``seeds``, for the error of a run that
    blows up (``run_batch(labels=...)``)."""
    return [f"controller {controller!r}, {what} {s}" for s in seeds]


def _wrap(source: str, fn, *args, **kw):
    """Re-raise parameter errors of the models as config errors naming the table."""
    try:
        return fn(*args, **kw)
    except ValueError as exc:
        raise ConfigError(f"{source}: key 'plant': {exc}") from exc


def build_damper(p: dict, source: str) -> MRDamperParams:
    """The MR damper of a validated ``[plant]`` table."""
    share = p["yield_share"]
    if share > 0.0 and p["damper"] != "section22_linear":
        raise ConfigError(
            f"{source}: key 'plant.yield_share' = {share!r} applies to damper = "
            f"'section22_linear' only, not {p['damper']!r}"
        )
    d = _wrap(source, section22_damper, share) if share > 0.0 else damper_set(p["damper"])
    changes = {DAMPER_KEYS[k]: p[k] for k in DAMPER_KEYS if p[k] is not None}
    return _wrap(source, d.replace, **changes) if changes else d


def build_quarter_car(cfg: dict, source: str) -> QuarterCarParams:
    """Quarter-car parameters from a validated ``[plant] type = "quarter_car"`` table."""
    p = _table(cfg, "quarter_car", source)
    base = QUARTER_CAR_PRESETS[p["preset"]]
    changes = {f: p[k] for k, f in QUARTER_CAR_KEYS.items() if p[k] is not None}
    return _wrap(source, base.replace, damper=build_damper(p, source), **changes)


def build_full_vehicle(cfg: dict, source: str) -> tuple[FullVehicleParams, FullVehicleParams]:
    """Semi-active and passive (section 2.2's original damper) vehicles from a validated
    ``[plant] type = "full_vehicle"`` table."""
    p = _table(cfg, "full_vehicle", source)
    base = SUV_DEFAULT
    changes: dict[str, Any] = {}
    for key, (field, axle) in FULL_VEHICLE_KEYS.items():
        if p[key] is None:
            continue
        if axle is None:
            changes[field] = p[key]
        else:
            arr = np.asarray(changes.get(field, getattr(base, field)), dtype=float).copy()
            arr[[0, 1] if axle == "front" else [2, 3]] = p[key]
            changes[field] = arr
    mr = build_damper(p, source)
    veh = _wrap(source, base.replace, **changes, damper=mr, tyre_liftoff=p["tyre_liftoff"])
    passive = _wrap(source, veh.with_damper, passive_damper(p["passive_c_ns_per_m"]))
    return veh, passive


def _table(cfg: dict, plant_type: str, source: str) -> dict:
    p = cfg["plant"]
    if p["type"] != plant_type:
        raise ConfigError(
            f"{source}: key 'plant.type' = {p['type']!r} is not allowed here; allowed: "
            f"{plant_type!r}"
        )
    return p


def upgrade_legacy_tables(
    data: dict, plant_type: str | None, source: str
) -> tuple[dict, list[str]]:
    """Translate the tables that ``[plant]`` and the rates in Hz replace.

    ``[vehicle]`` (and, on the quarter car, ``[damper]`` with its ``preset``) become
    ``[plant]``; ``simulation.substeps`` becomes ``simulation.integration_rate_hz``.
    Returns the new data and one deprecation line per translation; a config that
    mixes the old tables with ``[plant]`` is refused. ``plant_type`` None: the kind
    has no plant (only ``substeps`` is translated).
    """
    data = dict(data)
    notes: list[str] = []
    old = [k for k in ("vehicle", "damper") if k in data] if plant_type else []
    if old and "plant" in data:
        raise ConfigError(
            f"{source}: tables {', '.join(f'[{k}]' for k in old)} and [plant] are both given; "
            "keep [plant] only"
        )
    if old:
        for k in old:
            if not isinstance(data[k], dict):
                raise ConfigError(f"{source}: key '{k}' must be a table")
        plant: dict[str, Any] = {"type": plant_type}
        vehicle = dict(data.pop("vehicle", {}))
        damper = dict(data.pop("damper", {}))
        if plant_type == "quarter_car":
            if "preset" in damper:
                plant["damper"] = damper.pop("preset")
            plant.update(vehicle)
            plant.update(damper)
        else:
            plant.update(damper)
            plant.update(vehicle)
        data["plant"] = plant
        notes.append(
            f"{source}: {' and '.join(f'[{k}]' for k in old)} are deprecated: their keys "
            f"now sit in [plant] with type = {plant_type!r}"
            + (" ([damper] preset is [plant] damper)" if "damper" in old else "")
        )
    sim = data.get("simulation")
    if isinstance(sim, dict) and "substeps" in sim:
        sim = dict(sim)
        n = sim.pop("substeps")
        if not isinstance(n, int) or isinstance(n, bool) or n < 1:
            raise ConfigError(
                f"{source}: key 'simulation.substeps' = {n!r} must be an integer >= 1"
            )
        if "integration_rate_hz" in sim:
            raise ConfigError(
                f"{source}: keys 'simulation.substeps' and 'simulation.integration_rate_hz' "
                "are both given; keep integration_rate_hz"
            )
        rate = sim.get("control_rate_hz", SIMULATION_SCHEMA["control_rate_hz"].default)
        if isinstance(rate, int | float) and not isinstance(rate, bool):
            sim["integration_rate_hz"] = float(rate) * n
            data["simulation"] = sim
            notes.append(
                f"{source}: key 'simulation.substeps' = {n} is deprecated: use "
                f"integration_rate_hz = {float(rate) * n:g} (control rate times substeps)"
            )
    return data, notes
