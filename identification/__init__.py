"""Identification package of the MR-suspension workbench: data, models, fitting, reports."""

# workbench first: it sets XLA's flags, which XLA reads only when its first backend starts.
import workbench  # noqa: F401
from identification.data import (
    DataError,
    Dataset,
    load_boucwen_estimation,
    load_boucwen_test,
    load_csv,
    load_dataset,
    load_dyke,
    load_mat,
    load_npz,
    save_npz,
)
from identification.fit import (
    Covariance,
    FitProblem,
    FitResult,
    adam,
    covariance,
    fit,
    levenberg_marquardt,
    multistart_points,
)
from identification.metrics import fit_percent, mape, mape_mask, nrmse, rmse
from identification.models import (
    BOUCWEN_BENCHMARK_TRUE,
    SPENCER_1997,
    BoucWenOscillator,
    BoucWenOscillatorParams,
    HyperbolicTangent,
    IdentModel,
    PaperBoucWen,
    SpencerBoucWen,
    SpencerParams,
    TanhParams,
    make_model,
)
from identification.params import BoundsError, ParameterSpace
from identification.protocol import RigProtocol, generate_rig_data, steady_cycle

__all__ = [
    "BOUCWEN_BENCHMARK_TRUE",
    "SPENCER_1997",
    "BoucWenOscillator",
    "BoucWenOscillatorParams",
    "BoundsError",
    "Covariance",
    "DataError",
    "Dataset",
    "FitProblem",
    "FitResult",
    "HyperbolicTangent",
    "IdentModel",
    "PaperBoucWen",
    "ParameterSpace",
    "RigProtocol",
    "SpencerBoucWen",
    "SpencerParams",
    "TanhParams",
    "adam",
    "covariance",
    "fit",
    "fit_percent",
    "generate_rig_data",
    "levenberg_marquardt",
    "load_boucwen_estimation",
    "load_boucwen_test",
    "load_csv",
    "load_dataset",
    "load_dyke",
    "load_mat",
    "load_npz",
    "make_model",
    "mape",
    "mape_mask",
    "multistart_points",
    "nrmse",
    "rmse",
    "save_npz",
    "steady_cycle",
]
