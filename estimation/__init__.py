"""Estimation: the paper's integrating baseline, Kalman filters (filterpy reference and JAX twin).

Generic machinery (:mod:`estimation.linear`, :mod:`estimation.kalman`), the paper's
estimator of section 3.1 on both plants and the sensors-then-estimator observer hook
(:mod:`estimation.baseline`), the quarter-car filter (:mod:`estimation.kalman_qc`); see
``docs/estimation.md``. The sensors themselves are part of the simulated world
(:mod:`workbench.sensors`).
The full-vehicle filter: :mod:`estimation.full_vehicle_kf`
(``docs/estimation-full-vehicle.md``).
"""

# workbench first: it sets XLA's flags, which XLA reads only when its first backend starts.
import workbench  # noqa: F401
from estimation.baseline import (
    BASELINE_CORNER_HZ,
    BandLimitedIntegrator,
    PaperEstimator,
    QuarterCarBaseline,
    SensorObserver,
)
from estimation.evaluate import (
    check_observer_rate,
    estimation_errors,
    replay_batch,
    replay_observer,
    run_observed_batch,
)
from estimation.full_vehicle_kf import (
    FullVehicleKalman,
    KalmanObserver,
    full_vehicle_kalman,
)
from estimation.kalman import (
    KalmanState,
    ReferenceKalman,
    kalman_smooth,
    kf_predict,
    kf_update,
    riccati_gains,
    rts_smooth,
    steady_state_gain,
    steady_step_matrix,
)
from estimation.kalman_qc import (
    QuarterCarKalman,
    filterpy_reference_run,
    quarter_car_kalman,
    quarter_car_model,
    road_velocity_intensity,
)
from estimation.linear import (
    DiscreteGaussianModel,
    LinearGaussianModel,
    check_covariance,
    discretize,
    van_loan,
    zoh,
)

__all__ = [
    "BASELINE_CORNER_HZ",
    "BandLimitedIntegrator",
    "DiscreteGaussianModel",
    "FullVehicleKalman",
    "KalmanObserver",
    "KalmanState",
    "LinearGaussianModel",
    "PaperEstimator",
    "QuarterCarBaseline",
    "QuarterCarKalman",
    "ReferenceKalman",
    "SensorObserver",
    "check_covariance",
    "check_observer_rate",
    "discretize",
    "estimation_errors",
    "filterpy_reference_run",
    "full_vehicle_kalman",
    "kalman_smooth",
    "kf_predict",
    "kf_update",
    "quarter_car_kalman",
    "quarter_car_model",
    "replay_batch",
    "replay_observer",
    "riccati_gains",
    "road_velocity_intensity",
    "rts_smooth",
    "run_observed_batch",
    "steady_state_gain",
    "steady_step_matrix",
    "van_loan",
    "zoh",
]
