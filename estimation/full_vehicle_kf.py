"""Kalman estimation of the 7-DOF full vehicle from 8 accelerometers and the IMU.

Two layers on the shared Kalman stack of :mod:`estimation.kalman` (JAX twin
:func:`~estimation.kalman.kf_predict` / :func:`~estimation.kalman.kf_update`,
filterpy reference :class:`~estimation.kalman.ReferenceKalman`, gain schedule
:func:`~estimation.kalman.riccati_gains`, DARE gain
:func:`~estimation.kalman.steady_state_gain`, smoother
:func:`~estimation.kalman.rts_smooth`), all on one
:class:`~estimation.linear.DiscreteGaussianModel` with the feedthrough ``D``:

- The full-vehicle model (:func:`full_vehicle_kalman`): state ``[q (7), q' (7), road
  (4), accelerometer biases (9), IMU angle biases (2)]`` (29), measurement ``[a_s (4),
  a_u (4), a_g, theta, phi]`` (11). Process model from :func:`workbench.full_vehicle.
  state_space` with a nominal damping inside ``A`` and the rest of the damper force as a
  known input computed from the coil currents and the estimate; roads as eq. (12)
  (first-order filtered white noise, ISO 8608 class and speed); biases as random walks;
  all discretised exactly at the sensor rate (:func:`estimation.linear.discretize`).
  Accelerometers measure rows of ``A x + B u``, the IMU angles measure ``theta``, ``phi``.
- :class:`FullVehicleKalman` (``init(plant, params)`` / ``step(state, y, current)``),
  the estimator that runs inside the jitted closed loop, and :class:`KalmanObserver`,
  the simulator's observer hook (a :class:`estimation.baseline.SensorObserver` whose
  estimator is the Kalman filter). Gains come from a table computed once by the
  Riccati recursion (time-varying for ``gain_schedule_s``, then the steady-state gain),
  so each step costs two matrix-vector products.

Offline: :func:`run_filterpy` and :func:`filter_inputs` feed
:func:`estimation.kalman.rts_smooth` for analysis plots.

Accelerometers on the full vehicle measure ``A x + B u`` directly, so the model has a
feedthrough ``D`` of the known inputs. docs/estimation-full-vehicle.md states the
model, the tuning method and the measured accuracy.
"""

from __future__ import annotations

import dataclasses
import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from estimation.baseline import SensorObserver
from estimation.kalman import (
    KalmanState,
    ReferenceKalman,
    kf_predict,
    kf_update,
    riccati_gains,
    steady_state_gain,
)
from estimation.linear import (
    DiscreteGaussianModel,
    LinearGaussianModel,
    check_covariance,
    discretize,
)
from workbench.damper import MRDamperParams
from workbench.full_vehicle import CORNERS, N_DOF, FullVehicleObs, FullVehicleParams, state_space
from workbench.full_vehicle import STATE_NAMES as PLANT_STATE_NAMES
from workbench.paper import SECTION42_ROAD, SECTION51_SENSORS
from workbench.roads import N0, iso8608_gd, kmh_to_ms
from workbench.sensors import SensorSpec
from workbench.validate import ParameterError, check_nonnegative, check_positive

__all__ = [
    "INPUT_NAMES",
    "MEAS_NAMES",
    "STATE_NAMES",
    "FullVehicleKalman",
    "KalmanObserver",
    "coil_currents",
    "filter_inputs",
    "full_vehicle_kalman",
    "measurement_noise_std",
    "run_filterpy",
    "run_scheduled",
    "run_twin",
    "scheduled_gain_error",
    "steady_state_gain",
]

# The plant's coordinates and their rates (its state order), then the filter's own.
STATE_NAMES = (
    *PLANT_STATE_NAMES[: 2 * N_DOF],
    *(f"road_{c}" for c in CORNERS),
    *(f"bias_a_s_{c}" for c in CORNERS),
    *(f"bias_a_u_{c}" for c in CORNERS),
    "bias_a_g",
    "bias_theta",
    "bias_phi",
)
MEAS_NAMES = (
    *(f"a_s_{c}" for c in CORNERS),
    *(f"a_u_{c}" for c in CORNERS),
    "a_g",
    "theta",
    "phi",
)
# Known inputs: damper force beyond the nominal damping at each corner [N], then the
# front road estimate one wheelbase back, at the rear left and right wheels [m].
INPUT_NAMES = (
    *(f"force_deviation_{c}" for c in CORNERS),
    "road_preview_LR",
    "road_preview_RR",
)
N_X = len(STATE_NAMES)  # 29
N_Z = len(MEAS_NAMES)  # 11
N_U = len(INPUT_NAMES)  # 6
I_REAR_ROAD = slice(16, 18)
I_ROAD = slice(14, 18)
I_BIAS_ACC = slice(18, 27)
I_BIAS_ANGLE = slice(27, 29)
N_DYN = 18  # mechanics (14) and roads (4); the 11 biases follow, one per measurement


def _check_z(z: jax.Array, p: int, where: str) -> None:
    if tuple(z.shape) != (p,):
        raise ParameterError(
            f"{where}: measurement vector has shape {tuple(z.shape)}; the filter expects "
            f"({p},)" + (f" = [{', '.join(MEAS_NAMES)}]" if p == N_Z else "")
        )


def measurement_noise_std(sensors: SensorSpec) -> np.ndarray:
    """Noise std of the 11 channels ``[a_s (4), a_u (4), a_g, theta, phi]`` (SI)."""
    acc = np.broadcast_to(np.asarray(sensors.acc_noise_std, dtype=float), (4,))
    return np.concatenate(
        [
            acc,
            acc,
            [
                float(sensors.imu_acc_noise_std),
                float(sensors.angle_noise_std),
                float(sensors.angle_noise_std),
            ],
        ]
    )


def _corner_gradients(p: FullVehicleParams) -> np.ndarray:
    a, b = np.asarray(p.pitch_levers), np.asarray(p.roll_levers)
    return np.concatenate([np.stack([np.ones(4), a, b], axis=1), -np.eye(4)], axis=1)


def _vehicle_model(p: FullVehicleParams, c_nom: float, road_pole: float, preview_pole):
    """Continuous ``A`` (29 x 29), input ``B`` (29 x 6) and the 11 x 29 / 11 x 6
    measurement matrices of accelerations and angles.

    With ``preview_pole`` (1/s) the rear road states are the deviation of the rear road
    from the delayed front road estimate (inputs 4, 5), a first-order process with
    that pole; without it (``None``) they are roads like the front ones.
    """
    a14, b14, _, _ = (np.asarray(m, dtype=float) for m in state_space(p, c_nom))
    a = np.zeros((N_X, N_X))
    a[:14, :14] = a14
    a[:14, I_ROAD] = b14[:, :4]  # road displacement through the tyre stiffness
    a[I_ROAD, I_ROAD] = -road_pole * np.eye(4)
    b = np.zeros((N_X, N_U))
    b[:14, :4] = b14[:, 4:]
    if preview_pole is not None:
        b[:14, 4:6] = b14[:, 2:4]  # rear road = delayed front estimate + deviation
        a[I_REAR_ROAD, I_REAR_ROAD] = -preview_pole * np.eye(2)
    body = np.stack([np.ones(4), np.asarray(p.pitch_levers), np.asarray(p.roll_levers)], axis=1)
    acc_of_qdd = np.zeros((9, 7))
    acc_of_qdd[0:4, 0:3] = body  # a_si = z_g'' + a_i theta'' + b_i phi''
    acc_of_qdd[4:8, 3:7] = np.eye(4)  # a_ui = z_ui''
    acc_of_qdd[8, 0] = 1.0  # IMU a_g = z_g''
    h = np.zeros((N_Z, N_X))
    d = np.zeros((N_Z, N_U))
    h[:9] = acc_of_qdd @ a[7:14]
    d[:9] = acc_of_qdd @ b[7:14]
    h[9, 1] = h[10, 2] = 1.0
    h[:9, I_BIAS_ACC] = np.eye(9)
    h[9:11, I_BIAS_ANGLE] = np.eye(2)
    return a, b, h, d


def _preview_taps(delay: float) -> tuple[tuple[int, ...], tuple[float, float]]:
    """Rows and weights of the two rear-road reads of step ``k``, relative to ``k``.

    The prediction into step ``k`` needs the front road at sample ``k - 0.5 - delay``
    (mid-period), the measurement at ``k - delay``; both lie at a fixed distance
    behind ``k``, so the rows read are ``k + offsets`` and the interpolation weights
    are constants: ``(i0, i0 + 1, j0, j0 + 1)`` and ``(w_mid, w_now)``.
    """
    t_mid, t_now = -0.5 - delay, -delay
    i0, j0 = math.floor(t_mid), math.floor(t_now)
    return (i0, i0 + 1, j0, j0 + 1), (t_mid - i0, t_now - j0)


def _delayed_pair(ring, k, taps):
    """The two rear-road reads of :func:`_preview_taps` from a ring buffer (one gather).

    Rows ``k + offset`` with a negative index wrap to rows not yet written (the buffer
    is longer than the delay), which hold zero: the road is flat behind the start.
    (A ring buffer, not a shift register: in a ``vmap``-ed batch a shift copies the
    whole buffer every step, 14 % slower.)
    """
    offsets, (w_mid, w_now) = taps
    rows = ring[(k + jnp.asarray(offsets, dtype=k.dtype)) % ring.shape[0]]
    return rows[0] + w_mid * (rows[1] - rows[0]), rows[2] + w_now * (rows[3] - rows[2])


def _check_block_structure(f: np.ndarray, bd: np.ndarray, h: np.ndarray) -> None:
    """The biases evolve on their own (diagonal block of ``F``, no input) and each adds to
    one measurement; the in-loop step relies on it (exact zeros, by construction)."""
    tail = f[N_DYN:, N_DYN:]
    if (
        np.any(f[N_DYN:, :N_DYN] != 0.0)
        or np.any(f[:N_DYN, N_DYN:] != 0.0)
        or np.any(tail != np.diag(np.diag(tail)))
        or np.any(bd[N_DYN:] != 0.0)
        or np.any(h[:, N_DYN:] != np.eye(N_X - N_DYN))
    ):
        raise AssertionError("full_vehicle_kalman: the bias block of the model is coupled")


def _delayed_np(history: np.ndarray, t: float) -> np.ndarray:
    i0 = math.floor(t)
    w = t - i0
    v0 = history[i0] if i0 >= 0 else np.zeros(history.shape[1])
    v1 = history[i0 + 1] if i0 + 1 >= 0 else np.zeros(history.shape[1])
    return v0 + w * (v1 - v0)


# -- the full-vehicle estimator ------------------------------------------------------
class FullVehicleKalman(eqx.Module):
    """Kalman filter of the full vehicle, stepping inside the jitted closed loop.

    State ``init(plant, params) -> (x_post, current_prev, k, front)``: the posterior,
    the previous coil currents, the step count and a ring buffer of the front road
    estimates (wheelbase preview). ``step(state, y, current)`` takes the 11
    measurements ``y`` and the four coil currents [A] and returns the estimate as
    :class:`workbench.full_vehicle.FullVehicleObs` (body velocities above the dampers,
    wheel velocities, angles; bias-corrected accelerations). Build it with
    :func:`full_vehicle_kalman`.

    Attributes
    ----------
    model : the discrete model (:class:`~estimation.linear.DiscreteGaussianModel`,
        29 states, 6 known inputs, 11 measurements with feedthrough ``D``).
    x0, P0 : the prior at the first sample (29,), (29, 29).
    gains : (n_schedule + 1, 29, 11) gains of steps ``0..n_schedule-1`` of the
        time-varying filter, then the steady-state gain (used from step
        ``n_schedule`` on).
    damper : the damper parameters of the known input.
    c_nom : nominal damping inside ``F`` [N s/m].
    corner_grad : (4, 7) ``d(z_si - z_ui)/dq``; body_levers (4, 3) ``[1, a_i, b_i]``.
    fb, f_tail, hd : the discrete model split by its block structure (checked when
        built): the mechanics and roads (the first :data:`N_DYN` states) evolve by
        ``fb @ [x_dyn, u]``, the biases by the diagonal ``f_tail``, and the
        measurements are ``hd @ [x_dyn, u]`` plus one bias each. The same arithmetic
        as ``F x + B u`` and ``H x + D u`` without the products with exact zeros.
    delay_samples : wheelbase / speed in samples (the rear wheels' lag behind the front).
    rate_hz : sensor (and filter) rate [Hz].
    n_buffer : length of the front-road ring buffer (0: no preview).
    """

    model: DiscreteGaussianModel
    x0: jax.Array
    P0: jax.Array
    gains: jax.Array
    damper: MRDamperParams
    c_nom: jax.Array
    corner_grad: jax.Array
    body_levers: jax.Array
    fb: jax.Array
    f_tail: jax.Array
    hd: jax.Array
    delay_samples: float = eqx.field(static=True, default=0.0)
    rate_hz: float = eqx.field(static=True, default=SECTION51_SENSORS["rate_hz"])
    n_buffer: int = eqx.field(static=True, default=0)

    def __check_init__(self) -> None:
        check_positive("FullVehicleKalman", "rate_hz", self.rate_hz)
        n, p = self.model.n_states, self.model.n_outputs
        if tuple(np.shape(self.x0)) != (n,):
            raise ParameterError(
                f"FullVehicleKalman.x0 has shape {np.shape(self.x0)}; expected ({n},)"
            )
        check_covariance("FullVehicleKalman", "P0", self.P0, n)
        if tuple(self.gains.shape[1:]) != (n, p):
            raise ParameterError(
                f"FullVehicleKalman.gains has shape {tuple(self.gains.shape)}; expected "
                f"(n_schedule + 1, {n}, {p})"
            )

    @property
    def n_schedule(self) -> int:
        """Number of time-varying steps before the steady-state gain."""
        return int(self.gains.shape[0]) - 1

    @property
    def preview(self) -> bool:
        return self.n_buffer > 0

    def damper_input(self, x: jax.Array, current: jax.Array) -> jax.Array:
        """Damper force beyond the nominal damping at each corner [N], eq. (2)-(3):
        ``(c(I) - c_nom) v + k(I) x`` at the estimated deflection and rate."""
        d = self.damper
        a, b = self.body_levers[:, 1], self.body_levers[:, 2]
        # elementwise (fused in the loop), not a product with corner_grad
        defl = x[0] + a * x[1] + b * x[2] - x[3:7]
        v_rel = x[7] + a * x[8] + b * x[9] - x[10:14]
        c = d.c1 * current + d.c0
        k = d.k1 * current + d.k0
        return (c - self.c_nom) * v_rel + k * defl

    def known_input(self, x: jax.Array, current: jax.Array, rear_road=None) -> jax.Array:
        """The six known inputs: damper forces (4) and the previewed rear road (2)."""
        rear = jnp.zeros(2, dtype=x.dtype) if rear_road is None else rear_road
        return jnp.concatenate([self.damper_input(x, current), rear])

    def init(self, plant, params):
        x0 = jnp.asarray(self.x0)
        front = jnp.zeros((max(self.n_buffer, 1), 2), dtype=x0.dtype)
        return x0, jnp.zeros(4, dtype=x0.dtype), jnp.zeros((), dtype=jnp.int32), front

    def inputs(self, state, x_pred, current):
        """Known inputs of the prediction into step ``k`` and of its measurement."""
        x, i_prev, k, front = state
        if self.preview:
            mid, now = _delayed_pair(front, k, _preview_taps(self.delay_samples))
        else:
            mid = now = None
        # The coil current changes during the sample (first-order lag): its mean over
        # the period is taken as the trapezoid of the two ends.
        u_pred = self.known_input(x, 0.5 * (i_prev + current), mid)
        u_meas = None if x_pred is None else self.known_input(x_pred, current, now)
        return u_pred, u_meas

    def _advance(self, state, x_post, current):
        _, _, k, front = state
        if self.preview:
            front = front.at[k % self.n_buffer].set(x_post[14:16])
        return (x_post, current, k + 1, front)

    def predict_update(self, state, y: jax.Array, current: jax.Array):
        """One filter step with the scheduled gain; returns ``(state, x_post)``."""
        _check_z(y, N_Z, "FullVehicleKalman.step")
        x, _, k, _ = state
        u_pred, _ = self.inputs(state, None, current)
        prior = jnp.concatenate(
            [self.fb @ jnp.concatenate([x[:N_DYN], u_pred]), self.f_tail * x[N_DYN:]]
        )
        x_pred = jnp.where(k == 0, x, prior)
        _, u_meas = self.inputs(state, x_pred, current)
        gain = self.gains[jnp.minimum(k, self.n_schedule)]
        y_pred = self.hd @ jnp.concatenate([x_pred[:N_DYN], u_meas]) + x_pred[N_DYN:]
        x_post = x_pred + gain @ (y - y_pred)
        return self._advance(state, x_post, current), x_post

    def observation(self, x: jax.Array, y: jax.Array) -> FullVehicleObs:
        """Controller inputs from a state estimate and the measurements."""
        bias = x[I_BIAS_ACC]
        a, b = self.body_levers[:, 1], self.body_levers[:, 2]
        return FullVehicleObs(
            v_s=x[7] + a * x[8] + b * x[9],
            v_u=x[10:14],
            a_s=y[0:4] - bias[0:4],
            theta=x[1],
            phi=x[2],
            a_g=y[8] - bias[8],
        )

    def step(self, state, y: jax.Array, current: jax.Array):
        state, x = self.predict_update(state, y, current)
        return state, self.observation(x, y)


def full_vehicle_kalman(
    params: FullVehicleParams,
    sensors: SensorSpec | None = None,
    *,
    speed_kmh: float,
    road_class: str = SECTION42_ROAD["road_class"],
    n1_per_m: float = 0.011,
    force_noise_n: float = 20.0,
    force_corr_s: float = 0.005,
    acc_bias_prior_ms2: float = 0.05,
    acc_bias_walk_ms2_per_sqrt_s: float = 1e-4,
    angle_bias_prior_deg: float = 0.05,
    angle_bias_walk_deg_per_sqrt_s: float = 1e-4,
    acc_bias_corr_s: float | None = None,
    angle_bias_corr_s: float | None = None,
    i_nominal_a: float | None = None,
    gain_schedule_s: float = 20.0,
    wheelbase_preview: bool = True,
    preview_corner_hz: float = 1.0,
) -> FullVehicleKalman:
    """Build the full-vehicle Kalman filter from the vehicle and the sensor spec.

    Tuning from physical specs (docs/estimation-full-vehicle.md):

    - ``R``: the sensors' white-noise variances (``sensors``), per sample.
    - Road: eq. (12) at the vehicle speed, ``z_r' = -2 pi n1 v z_r + w`` with
      intensity ``(2 pi n0)^2 G_d(n0) v / 2`` (ISO 8608 class ``road_class``,
      one-sided PSD, the convention of :func:`workbench.roads.iso8608_white_noise`).
    - Damper-force model error: white force noise at each corner with std
      ``force_noise_n`` over a correlation time ``force_corr_s`` (intensity
      ``force_noise_n^2 force_corr_s``).
    - Biases: random walks, initial std from the prior, rate from the walk; or, with
      ``acc_bias_corr_s`` / ``angle_bias_corr_s``, first-order Gauss-Markov processes
      with that correlation time and the prior as stationary std.
    - ``i_nominal_a``: current of the nominal damping in ``F`` (default: the middle of
      the damper's current range).
    - ``gain_schedule_s``: time-varying gains for this long, then the steady state.
    - ``wheelbase_preview``: the rear wheels run in the front wheels' tracks
      ``wheelbase / v`` later; the rear road is modelled as the filter's own front road
      estimate of that time (a known input) plus a deviation, a first-order process
      with corner ``preview_corner_hz`` and the road's intensity.

    Raises
    ------
    ParameterError
        For a damper with a hysteretic force (``alpha != 0``; the filter's damper
        model is eq. (2)-(3) without the Bouc-Wen state) or a value out of range.
    """
    o = "full_vehicle_kalman"
    sensors = SensorSpec() if sensors is None else sensors
    v = kmh_to_ms(speed_kmh)
    gd = iso8608_gd(road_class)
    for name, val in (
        ("n1_per_m", n1_per_m),
        ("force_corr_s", force_corr_s),
    ):
        check_positive(o, name, val)
    for name, val in (
        ("force_noise_n", force_noise_n),
        ("acc_bias_prior_ms2", acc_bias_prior_ms2),
        ("acc_bias_walk_ms2_per_sqrt_s", acc_bias_walk_ms2_per_sqrt_s),
        ("angle_bias_prior_deg", angle_bias_prior_deg),
        ("angle_bias_walk_deg_per_sqrt_s", angle_bias_walk_deg_per_sqrt_s),
        ("gain_schedule_s", gain_schedule_s),
    ):
        check_nonnegative(o, name, val)
    damper = params.damper
    for name in ("alpha", "alpha1"):
        if np.any(np.asarray(getattr(damper, name), dtype=float) != 0.0):
            raise ParameterError(
                f"{o}: damper {name} = {np.asarray(getattr(damper, name))}; the Kalman filter "
                "models the damper by eq. (2)-(3) only (alpha = alpha1 = 0, e.g. "
                "'section22_linear')"
            )
    i_lo, i_hi = float(np.min(damper.i_min)), float(np.max(damper.i_max))
    i_nom = 0.5 * (i_lo + i_hi) if i_nominal_a is None else float(i_nominal_a)
    if not (i_lo <= i_nom <= i_hi):
        raise ParameterError(f"{o}: i_nominal_a = {i_nom} A is outside [{i_lo}, {i_hi}]")
    c_nom = float(np.mean(np.asarray(damper.c0, float) + np.asarray(damper.c1, float) * i_nom))
    rate = float(sensors.rate_hz)
    dt = 1.0 / rate
    road_pole = 2.0 * math.pi * n1_per_m * v
    q_road = (2.0 * math.pi * N0) ** 2 * gd * v / 2.0
    delay = float(params.wheelbase) / v * rate
    preview_pole = None
    if wheelbase_preview:
        check_positive(o, "preview_corner_hz", preview_corner_hz)
        preview_pole = 2.0 * math.pi * preview_corner_hz
        if delay < 2.0:
            raise ParameterError(
                f"{o}: wheelbase preview needs the rear wheels at least 2 samples behind the "
                f"front ones; wheelbase / speed = {delay:.3g} samples at {speed_kmh:g} km/h"
            )
    a, b, h, d = _vehicle_model(params, c_nom, road_pole, preview_pole)
    # continuous noise intensities mapped onto the states
    w = np.zeros((N_X, N_X))
    w[I_ROAD, I_ROAD] = q_road * np.eye(4)
    w += (force_noise_n**2 * force_corr_s) * (b[:, :4] @ b[:, :4].T)
    angle_prior = math.radians(angle_bias_prior_deg)
    angle_walk = math.radians(angle_bias_walk_deg_per_sqrt_s)
    for idx, prior, walk, corr in (
        (I_BIAS_ACC, acc_bias_prior_ms2, acc_bias_walk_ms2_per_sqrt_s, acc_bias_corr_s),
        (I_BIAS_ANGLE, angle_prior, angle_walk, angle_bias_corr_s),
    ):
        k = idx.stop - idx.start
        if corr is None:
            w[idx, idx] += walk**2 * np.eye(k)
        else:
            check_positive(o, "bias correlation time", corr)
            a[idx, idx] = -np.eye(k) / corr
            w[idx, idx] += 2.0 * prior**2 / corr * np.eye(k)
    std = measurement_noise_std(sensors)
    r = np.diag(std**2)
    cont = LinearGaussianModel.from_matrices(
        a,
        b,
        np.eye(N_X),  # w is already the intensity on the states
        w,
        h,
        r,
        d,
        state_names=STATE_NAMES,
        input_names=INPUT_NAMES,
        output_names=MEAS_NAMES,
    )
    # numpy backend: the matrices of the stated results (see discretize)
    model = discretize(cont, dt, backend="numpy")
    f, bd = np.asarray(model.F), np.asarray(model.B)
    _check_block_structure(f, bd, h)
    p0 = np.zeros((N_X, N_X))
    # The plant starts at rest in static equilibrium: small position/rate uncertainty.
    p0[:7, :7] = (1e-3) ** 2 * np.eye(7)
    p0[7:14, 7:14] = (1e-2) ** 2 * np.eye(7)
    p0[I_ROAD, I_ROAD] = (q_road / (2.0 * road_pole)) * np.eye(4)  # stationary road
    if preview_pole is not None:
        p0[I_REAR_ROAD, I_REAR_ROAD] = (q_road / (2.0 * preview_pole)) * np.eye(2)
    p0[I_BIAS_ACC, I_BIAS_ACC] = acc_bias_prior_ms2**2 * np.eye(9)
    p0[I_BIAS_ANGLE, I_BIAS_ANGLE] = math.radians(angle_bias_prior_deg) ** 2 * np.eye(2)
    n_sched = round(gain_schedule_s * rate)
    k_ss, _ = steady_state_gain(model)
    if n_sched > 0:
        ks, _ = jax.jit(riccati_gains, static_argnums=2)(model, jnp.asarray(p0), n_sched)
        gains = jnp.concatenate([ks, jnp.asarray(k_ss)[None]], axis=0)
    else:
        gains = jnp.asarray(k_ss)[None]
    levers = (np.asarray(params.pitch_levers), np.asarray(params.roll_levers))
    body = np.stack([np.ones(4), *levers], axis=1)
    return FullVehicleKalman(
        model=model,
        x0=jnp.zeros(N_X),
        P0=jnp.asarray(p0),
        gains=gains,
        damper=damper,
        c_nom=jnp.asarray(c_nom),
        corner_grad=jnp.asarray(_corner_gradients(params)),
        body_levers=jnp.asarray(body),
        fb=jnp.asarray(np.concatenate([f[:N_DYN, :N_DYN], bd[:N_DYN]], axis=1)),
        f_tail=jnp.asarray(np.diag(f[N_DYN:, N_DYN:]).copy()),
        hd=jnp.asarray(np.concatenate([h[:, :N_DYN], d], axis=1)),
        delay_samples=delay,
        rate_hz=rate,
        n_buffer=math.ceil(delay) + 3 if wheelbase_preview else 0,
    )


# -- observer hook ---------------------------------------------------------------------
INPUTS = ("raw", "lowpass")


def coil_currents(plant, x: jax.Array) -> jax.Array:
    """The four coil currents of the full-vehicle state [A] (the current drivers'
    feedback; equal to the commands passed through the known coil lag)."""
    return x[18:22]


class KalmanObserver(SensorObserver):
    """Sensors, then the Kalman filter, behind the simulator's observer hook.

    ``input = "raw"`` (default) feeds the filter the samples before the 100 Hz
    low-pass (the filter is its own noise filter and replaces the low-pass of the
    paper's chain, section 3.1); ``"lowpass"`` feeds it the low-passed signals the
    paper's estimator sees (the filter's model ignores the low-pass's lag).
    """

    input: str = eqx.field(static=True, default="raw")

    def __check_init__(self) -> None:
        if not isinstance(self.estimator, FullVehicleKalman):
            raise ParameterError(
                f"KalmanObserver.estimator must be a FullVehicleKalman, got "
                f"{type(self.estimator).__name__}"
            )
        if self.input not in INPUTS:
            raise ParameterError(f"KalmanObserver.input = {self.input!r}; allowed: raw, lowpass")
        if float(self.estimator.rate_hz) != float(self.sensors.rate_hz):
            raise ParameterError(
                f"KalmanObserver: the filter is discretised at rate_hz = "
                f"{self.estimator.rate_hz:g} Hz but the sensors sample at rate_hz = "
                f"{self.sensors.rate_hz:g} Hz; build the filter from the same SensorSpec"
            )

    def with_noise(self, key: jax.Array, n_samples: int) -> KalmanObserver:
        """A copy with the noise draws of :meth:`SensorObserver.with_noise` (the same
        draws for the same key, so both observers see the same sensor noise)."""
        table = SensorObserver.with_noise(self, key, n_samples).noise
        return dataclasses.replace(self, noise=table)

    def step(self, state, plant, x, xdot, road_value, t, key):
        params, s_state, e_state = state
        normal = self.normals(t)
        if self.input == "raw":
            y = self.sensors.sample(plant, x, xdot, params, key, normal)
        else:
            s_state, meas = self.sensors.step(s_state, plant, x, xdot, params, key, normal)
            y = jnp.concatenate([meas.a_s, meas.a_u, jnp.stack([meas.a_g, meas.theta, meas.phi])])
        e_state, obs = self.estimator.step(e_state, y, coil_currents(plant, x))
        return (params, s_state, e_state), obs


# -- reference runs (filterpy) and the twin (full covariance) ---------------------------
def _check_run(est: FullVehicleKalman, ys, currents) -> tuple[np.ndarray, np.ndarray]:
    ys = np.asarray(ys, dtype=float)
    currents = np.asarray(currents, dtype=float)
    if ys.ndim != 2 or ys.shape[1] != N_Z:
        raise ParameterError(
            f"measurements have shape {ys.shape}; expected (n_samples, {N_Z}) = "
            f"[{', '.join(MEAS_NAMES)}] per sample"
        )
    if currents.shape != (ys.shape[0], 4):
        raise ParameterError(
            f"currents have shape {currents.shape}; expected ({ys.shape[0]}, 4) (one row "
            "per measurement sample)"
        )
    return ys, currents


def _numpy_inputs(est: FullVehicleKalman, history: np.ndarray):
    """numpy twin of :meth:`FullVehicleKalman.inputs`: ``u(x, current, t)`` with the
    damper part at ``x`` and the previewed rear road at sample time ``t`` read from
    ``history`` (posterior front road estimates, rows = samples)."""
    c0, c1 = np.asarray(est.damper.c0, float), np.asarray(est.damper.c1, float)
    k0, k1 = np.asarray(est.damper.k0, float), np.asarray(est.damper.k1, float)
    g, c_nom = np.asarray(est.corner_grad), float(est.c_nom)
    delay = float(est.delay_samples)

    def known(x, current, k, offset):
        force = (c1 * current + c0 - c_nom) * (g @ x[7:14]) + (k1 * current + k0) * (g @ x[0:7])
        rear = _delayed_np(history, k - offset - delay) if est.preview else np.zeros(2)
        return np.concatenate([force, rear])

    return known


def run_filterpy(est: FullVehicleKalman, ys, currents) -> tuple[np.ndarray, np.ndarray]:
    """Reference: the same filter run by ``filterpy.kalman.KalmanFilter``.

    Returns the posterior states ``(n, 29)`` and covariances ``(n, 29, 29)``.
    """
    ys, currents = _check_run(est, ys, currents)
    ref = ReferenceKalman(est.model, np.asarray(est.x0), np.asarray(est.P0))
    n = est.model.n_states
    xs = np.zeros((len(ys), n))
    ps = np.zeros((len(ys), n, n))
    front = xs[:, 14:16]  # a view: the history grows as the posteriors are stored
    known = _numpy_inputs(est, front)
    i_prev = np.zeros(4)
    for k, (y, i) in enumerate(zip(ys, currents, strict=True)):
        if k > 0:
            ref.predict(known(ref.kf.x, 0.5 * (i_prev + i), k, 0.5))
        ref.update(y, known(ref.kf.x, i, k, 0.0))
        xs[k], ps[k] = ref.kf.x, ref.kf.P
        i_prev = i
    return xs, ps


def run_twin(est: FullVehicleKalman, ys, currents) -> tuple[jax.Array, jax.Array]:
    """The JAX twin with full covariance propagation
    (:func:`~estimation.kalman.kf_predict`, :func:`~estimation.kalman.kf_update`);
    returns posterior states and covariances."""
    ys, currents = _check_run(est, ys, currents)
    m = est.model

    def step(carry, yi):
        state, P = carry
        y, i = yi
        x, _, k, _ = state
        u_pred, _ = est.inputs(state, None, i)
        xp, Pp = kf_predict(m, KalmanState(x, P), u_pred)
        xp = jnp.where(k == 0, x, xp)
        Pp = jnp.where(k == 0, P, Pp)
        _, u_meas = est.inputs(state, xp, i)
        x, P = kf_update(m, KalmanState(xp, Pp), y, u_meas)
        return (est._advance(state, x, i), P), (x, P)

    carry0 = (est.init(None, None), est.P0)
    _, (xs, ps) = jax.lax.scan(step, carry0, (jnp.asarray(ys), jnp.asarray(currents)))
    return xs, ps


def run_scheduled(est: FullVehicleKalman, ys, currents) -> jax.Array:
    """The in-loop filter (scheduled gains) over recorded data; posterior states."""
    ys, currents = _check_run(est, ys, currents)

    def step(state, yi):
        return est.predict_update(state, yi[0], yi[1])

    _, xs = jax.lax.scan(step, est.init(None, None), (jnp.asarray(ys), jnp.asarray(currents)))
    return xs


def filter_inputs(est: FullVehicleKalman, xs, currents) -> np.ndarray:
    """The known inputs the filter applied: row ``k`` drives the prediction from sample
    ``k`` to ``k + 1`` (computed from the posteriors, as in the filter)."""
    xs = np.asarray(xs, dtype=float)
    currents = np.asarray(currents, dtype=float)
    known = _numpy_inputs(est, xs[:, 14:16])
    us = np.zeros((len(xs), N_U))
    for k in range(len(xs) - 1):
        us[k] = known(xs[k], 0.5 * (currents[k] + currents[k + 1]), k + 1, 0.5)
    return us


def scheduled_gain_error(est: FullVehicleKalman) -> float:
    """Relative jump of the gain when the schedule hands over to the steady state."""
    if est.n_schedule == 0:
        return 0.0
    last, ss = np.asarray(est.gains[-2]), np.asarray(est.gains[-1])
    return float(np.linalg.norm(last - ss) / np.linalg.norm(ss))
