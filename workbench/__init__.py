"""MR-suspension workbench: damper and vehicle models, roads, controllers, simulation."""

# First, before anything can start a JAX backend: XLA reads its flags only then.
import workbench._xla_flags  # noqa: F401
from workbench._validate import ParameterError
from workbench.controllers import (
    ADD,
    Controller,
    FuzzyController,
    Groundhook,
    HybridSkyGround,
    Passive,
    SkyHook,
)
from workbench.damper import (
    TABLE1_CORRECTED,
    TABLE1_PRINTED,
    MRDamperParams,
    bouc_wen_force,
    bouc_wen_zdot,
    dissipation_check,
    energy_per_cycle,
    hysteretic_envelope,
    sinusoid_loop,
)
from workbench.geometry import (
    TABLE_B1,
    DoubleWishboneGeometry,
    damper_dip_angle,
    lambda_closed_form,
    lambda_numeric,
    lower_arm_angle,
    upper_arm_angle,
)
from workbench.metrics import peak, psd, reduction_ratio, rms, wk_response, wk_weighted_rms
from workbench.quarter_car import (
    SECTION41_PRINTED,
    SECTION41_SWAPPED,
    QuarterCar,
    QuarterCarObs,
    QuarterCarParams,
    linear_state_space,
)
from workbench.roads import (
    SampledRoad,
    SineRoad,
    iso8608_band,
    iso8608_gd,
    iso8608_harmonics,
    iso8608_white_noise,
    kmh_to_ms,
)
from workbench.simulate import SimulationDiverged, Trajectory, closed_loop, simulate

__version__ = "0.1.0"

__all__ = [
    "ADD",
    "SECTION41_PRINTED",
    "SECTION41_SWAPPED",
    "TABLE1_CORRECTED",
    "TABLE1_PRINTED",
    "TABLE_B1",
    "Controller",
    "DoubleWishboneGeometry",
    "FuzzyController",
    "Groundhook",
    "HybridSkyGround",
    "MRDamperParams",
    "ParameterError",
    "Passive",
    "QuarterCar",
    "QuarterCarObs",
    "QuarterCarParams",
    "SampledRoad",
    "SimulationDiverged",
    "SineRoad",
    "SkyHook",
    "Trajectory",
    "bouc_wen_force",
    "bouc_wen_zdot",
    "closed_loop",
    "damper_dip_angle",
    "dissipation_check",
    "energy_per_cycle",
    "hysteretic_envelope",
    "iso8608_band",
    "iso8608_gd",
    "iso8608_harmonics",
    "iso8608_white_noise",
    "kmh_to_ms",
    "lambda_closed_form",
    "lambda_numeric",
    "linear_state_space",
    "lower_arm_angle",
    "peak",
    "psd",
    "reduction_ratio",
    "rms",
    "simulate",
    "sinusoid_loop",
    "upper_arm_angle",
    "wk_response",
    "wk_weighted_rms",
]
