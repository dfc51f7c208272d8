"""Estimation: the paper's integrating baseline, Kalman filters (filterpy reference and JAX twin).

Generic machinery (:mod:`estimation.linear`, :mod:`estimation.kalman`,
:mod:`estimation.sensors`) and its quarter-car instance (:mod:`estimation.sensors_qc`,
:mod:`estimation.kalman_qc`, :mod:`estimation.baseline`); see ``docs/estimation.md``.
The full-vehicle filter: :mod:`estimation.full_vehicle_kf`
(``docs/estimation-full-vehicle.md``).
"""

# workbench first: it sets XLA's flags, which XLA reads only when its first backend starts.
import workbench  # noqa: F401
from estimation.baseline import (
    BASELINE_CORNER_HZ,
    BandLimitedIntegrator,
    QuarterCarBaseline,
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
from estimation.sensors import (
    AccelerometerChain,
    AccelerometerSpec,
    butterworth_lowpass,
    counter_normals,
)
from estimation.sensors_qc import QuarterCarSensors

__all__ = [
    "BASELINE_CORNER_HZ",
    "AccelerometerChain",
    "AccelerometerSpec",
    "BandLimitedIntegrator",
    "DiscreteGaussianModel",
    "FullVehicleKalman",
    "KalmanObserver",
    "KalmanState",
    "LinearGaussianModel",
    "QuarterCarBaseline",
    "QuarterCarKalman",
    "QuarterCarSensors",
    "ReferenceKalman",
    "butterworth_lowpass",
    "check_covariance",
    "check_observer_rate",
    "counter_normals",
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
