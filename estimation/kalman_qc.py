"""Kalman estimator of the quarter car: model from the plant, sensors, JAX twin observer.

State of the filter (n = 6 + 2 n_f, n_f the low-pass order)::

    s = [x_rel, x_tyre, v_s, v_u, b_s, b_u, q_s (n_f), q_u (n_f)]

``x_rel = z_s - z_u`` [m], ``x_tyre = z_u - z_r`` [m], velocities [m/s], the two
accelerometer biases [m/s^2] and the anti-alias low-pass states of each
accelerometer [m/s^2]. Relative coordinates leave out the absolute heave, which
two accelerometers cannot observe; the road enters through its velocity
``z_r' = w_r``, white with the intensity of the ISO 8608 road (eq. 11-12):
``(2 pi n0)^2 G_d(n0) v / 2``.

The mechanics come from :func:`workbench.quarter_car.linear_state_space` (eq. 10)
with a nominal linear damper ``F_nom = c(I_n) v_rel + k(I_n) x_rel`` (eq. 2-3 at
the nominal current ``I_n``) folded into the state matrix. The rest of the damper
force, ``dF = F_BW(x_rel, v_rel, z, I) - F_nom``, is the filter's known input: it
is evaluated each sample with the Bouc-Wen model (eq. 1-3,
:func:`workbench.damper.bouc_wen_force`) at the posterior estimate, the measured
coil current ``I`` and an estimate ``z`` of the hysteretic state integrated along
the estimated relative velocity, and held over the next sample (ZOH). With the
calibrated damper (alpha = 0) the damper is bilinear in state and current and
``dF = c1 (I - I_n) v_rel + k1 (I - I_n) x_rel``.

Noise (all from the specs, no hand tuning): the road velocity, the accelerometer
noise density entering the low-pass states, a slow random walk of each bias, and
the quantisation of the ADC plus the travel sensor's noise as ``R``.
"""

from __future__ import annotations

import math
from typing import Any, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from estimation.kalman import (
    KalmanState,
    ReferenceKalman,
    check_measurement,
    kf_predict,
    kf_update,
    steady_state_gain,
    steady_step_matrix,
)
from estimation.linear import (
    DiscreteGaussianModel,
    LinearGaussianModel,
    check_covariance,
    discretize,
    small_matvec,
)
from workbench.damper import MRDamperParams, bouc_wen_force, bouc_wen_zdot
from workbench.quarter_car import QuarterCarObs, QuarterCarParams, linear_state_space
from workbench.roads import N0
from workbench.sensors import QuarterCarSensors
from workbench.simulate import Observer
from workbench.validate import ParameterError, check_nonnegative, check_positive, check_range

__all__ = [
    "BIAS_DRIFT_DEFAULT",
    "GAIN_MODES",
    "QC_STATE_NAMES",
    "QuarterCarKalman",
    "QuarterCarKalmanState",
    "filterpy_reference_run",
    "quarter_car_kalman",
    "quarter_car_model",
    "road_velocity_intensity",
]

XS, XT, VS, VU, BS, BU = range(6)
QC_STATE_NAMES = ("x_rel", "x_tyre", "v_s", "v_u", "b_s", "b_u")
GAIN_MODES = ("steady", "full")
BIAS_DRIFT_DEFAULT = 1e-3  # m/s^2/sqrt(s): random walk of the offsets (0.8 mg in a minute)


def road_velocity_intensity(gd: float, speed: float) -> float:
    """Two-sided intensity of ``z_r'`` for an ISO 8608 road, ``(2 pi n0)^2 G_d v / 2``.

    ``gd`` is ``G_d(n0)`` [m^3] at n0 = 0.1 cycles/m, ``speed`` [m/s]; the one-sided
    PSD of the road velocity is flat at ``(2 pi n0)^2 G_d v`` (eq. 11 with f = n v).
    """
    check_nonnegative("road_velocity_intensity", "gd", gd)
    check_positive("road_velocity_intensity", "speed", speed)
    return 0.5 * (2.0 * math.pi * N0) ** 2 * float(gd) * float(speed)


def _nominal_damper(damper: MRDamperParams, current: float) -> tuple[Any, Any]:
    """Linear part of eq. (2)-(3) at ``current``: ``(c, k)`` [N s/m, N/m]."""
    return damper.c1 * current + damper.c0, damper.k1 * current + damper.k0


def quarter_car_model(
    params: QuarterCarParams,
    sensors: QuarterCarSensors,
    *,
    road_gd: float,
    speed: float,
    bias_drift: float = BIAS_DRIFT_DEFAULT,
    nominal_current: float = 0.0,
) -> LinearGaussianModel:
    """Continuous model of the filter (state layout in the module docstring).

    Parameters
    ----------
    params : the plant's parameters (masses, stiffnesses, geometry, damper).
    sensors : the sensor arrangement (noise, low-pass, travel sensor).
    road_gd : ``G_d(0.1)`` of the design road [m^3]; speed : its speed [m/s].
    bias_drift : random-walk intensity of each bias [m/s^2/sqrt(s)].
    nominal_current : ``I_n`` [A] of the damper part kept in the state matrix.
    """
    check_nonnegative("quarter_car_model", "bias_drift", bias_drift)
    check_range("quarter_car_model", "nominal_current", nominal_current, 0.0, 3.0)
    c_n, k_n = _nominal_damper(params.damper, nominal_current)
    a4, b4, _, _ = (np.asarray(m, dtype=float) for m in linear_state_space(params, float(c_n)))
    # eq. (10) order X = [z_u, z_s, z_u', z_s'], inputs [z_r, F]; relative coordinates
    # xi = [x_rel, x_tyre, v_s, v_u] give X = M xi + e z_r.
    m_map = np.array(
        [[0.0, 1.0, 0.0, 0.0], [1.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0], [0.0, 0.0, 1.0, 0.0]]
    )
    e = np.array([1.0, 1.0, 0.0, 0.0])
    acc_u, acc_s = a4[2] @ m_map, a4[3] @ m_map
    # Translation invariance: a common shift of z_u, z_s and z_r exerts no force.
    for row, br in ((a4[2], b4[2, 0]), (a4[3], b4[3, 0])):
        if abs(row @ e + br) > 1e-9 * max(1.0, np.abs(row).max()):
            raise AssertionError("linear_state_space is not translation invariant")
    bf_u, bf_s = b4[2, 1], b4[3, 1]
    acc_u = acc_u + bf_u * float(k_n) * np.eye(4)[XS]  # damper stiffness k(I_n) x_rel
    acc_s = acc_s + bf_s * float(k_n) * np.eye(4)[XS]

    lp_a = np.asarray(sensors.accel.lp_a)
    lp_b = np.asarray(sensors.accel.lp_b)
    lp_c = np.asarray(sensors.accel.lp_c)
    nf = lp_a.shape[0]
    n = 6 + 2 * nf
    qs, qu = slice(6, 6 + nf), slice(6 + nf, 6 + 2 * nf)
    a = np.zeros((n, n))
    b = np.zeros((n, 1))
    a[XS, VS], a[XS, VU] = 1.0, -1.0
    a[XT, VU] = 1.0
    a[VS, :4], a[VU, :4] = acc_s, acc_u
    b[VS, 0], b[VU, 0] = bf_s, bf_u
    for sl, row in ((qs, VS), (qu, VU)):
        a[sl, sl] = lp_a
        a[sl, :] += np.outer(lp_b, a[row, :])
        b[sl, 0] = lp_b * b[row, 0]
    # noise w = [road velocity, sensor noise s, sensor noise u, bias walk s, bias walk u]
    g = np.zeros((n, 5))
    g[XT, 0] = -1.0
    g[qs, 1], g[qu, 2] = lp_b, lp_b
    g[BS, 3], g[BU, 4] = 1.0, 1.0
    spec = sensors.accel.spec
    qc = np.diag(
        [
            road_velocity_intensity(road_gd, speed),
            spec.noise_intensity,
            spec.noise_intensity,
            float(bias_drift) ** 2,
            float(bias_drift) ** 2,
        ]
    )
    h = np.zeros((sensors.dim_z, n))
    h[0, qs], h[1, qu] = lp_c, lp_c
    h[0, BS], h[1, BU] = 1.0, 1.0
    r = [spec.quantisation_variance] * 2
    if sensors.travel_sensor:
        h[2, XS] = 1.0
        r.append(float(sensors.travel_noise) ** 2)
    lp_names = tuple(f"lp_{s}_{i}" for s in ("s", "u") for i in range(nf))
    return LinearGaussianModel.from_matrices(
        jnp.asarray(a),
        jnp.asarray(b),
        jnp.asarray(g),
        jnp.asarray(qc),
        jnp.asarray(h),
        jnp.asarray(np.diag(r)),
        state_names=QC_STATE_NAMES + lp_names,
        input_names=("force_deviation",),
        output_names=("a_s", "a_u", "x_rel")[: sensors.dim_z],
    )


class QuarterCarKalmanState(NamedTuple):
    """Sensor state, the filter's prior at the coming sample, Bouc-Wen estimate."""

    sensor: Any
    kf: KalmanState
    z_bw: jax.Array


class QuarterCarKalman(Observer):
    """Quarter-car Kalman estimator as a closed-loop observer (pure JAX twin).

    ``init(plant, params)`` / ``step(state, plant, x, xdot, road_value, t, key)`` as the
    observer hook of :func:`workbench.simulate.closed_loop`. Each call samples the
    sensors, updates with the measurement, hands out a :class:`QuarterCarObs` from
    the posterior, and predicts to the next sample with the damper-force input.

    ``mode = "full"`` propagates the covariance with the pure twin of filterpy's
    filter (:func:`~estimation.kalman.kf_update`, :func:`~estimation.kalman.kf_predict`);
    ``mode = "steady"`` uses the steady-state (DARE) gain from the first sample, with
    the update and the prediction in one matrix-vector product
    (:func:`~estimation.kalman.steady_step_matrix`), the cheap form for long closed
    loops. The covariance recursion of a linear filter does not depend on the data;
    the two differ only while the full filter's gain converges.

    Build it with :func:`quarter_car_kalman`.
    """

    model: DiscreteGaussianModel
    sensors: QuarterCarSensors
    damper: MRDamperParams
    nominal_current: float
    x0: jax.Array
    P0: jax.Array
    acc_rows: jax.Array
    acc_input: jax.Array
    gain: jax.Array
    step_matrix: jax.Array
    mode: str = eqx.field(static=True)

    def __check_init__(self) -> None:
        o = "QuarterCarKalman"
        n = self.model.n_states
        if self.model.n_outputs != self.sensors.dim_z:
            raise ParameterError(
                f"{o}: the model has {self.model.n_outputs} measurements but the sensors give "
                f"{self.sensors.dim_z} (travel_sensor = {self.sensors.travel_sensor})"
            )
        rate = self.sensors.rate_hz
        if abs(rate * self.model.dt - 1.0) > 1e-9:
            raise ParameterError(
                f"{o}: sensors.rate_hz = {rate:g} Hz does not match the filter, discretised "
                f"at {1.0 / self.model.dt:g} Hz; allowed: {1.0 / self.model.dt:g} Hz"
            )
        if tuple(np.shape(self.x0)) != (n,):
            raise ParameterError(f"{o}.x0 has shape {np.shape(self.x0)}; expected ({n},)")
        check_covariance(o, "P0", self.P0, n)
        if self.mode not in GAIN_MODES:
            raise ParameterError(
                f"{o}.mode = {self.mode!r} is not allowed; allowed: {', '.join(GAIN_MODES)}"
            )

    def with_seed(self, seed) -> QuarterCarKalman:
        """The same estimator on sensors with noise stream ``seed``."""
        return eqx.tree_at(lambda o: o.sensors, self, self.sensors.with_seed(seed))

    @property
    def rate_hz(self) -> float:
        return self.model.rate_hz

    @property
    def n_lowpass(self) -> int:
        return (self.model.n_states - 6) // 2

    def init(self, plant=None, params=None) -> QuarterCarKalmanState:
        """Prior at the first sample; the filter keeps the parameters it was built for."""
        return QuarterCarKalmanState(
            self.sensors.init(), KalmanState(self.x0, self.P0), jnp.zeros((), self.x0.dtype)
        )

    def force_deviation(self, s: jax.Array, z_bw: jax.Array, current: jax.Array) -> jax.Array:
        """Known input ``dF = F_BW - F_nom`` [N] at the estimate ``s`` (eq. 1-3)."""
        x_rel, v_rel = s[XS], s[VS] - s[VU]
        c_n, k_n = _nominal_damper(self.damper, self.nominal_current)
        f = bouc_wen_force(self.damper, x_rel, v_rel, z_bw, current)
        return f - (c_n * v_rel + k_n * x_rel)

    def bouc_wen_next(self, z_bw: jax.Array, s: jax.Array) -> jax.Array:
        """Eq. (1) integrated over one sample (midpoint rule) at the estimated ``v_rel``."""
        v = s[VS] - s[VU]
        h = self.model.dt
        k1 = bouc_wen_zdot(self.damper, v, z_bw)
        return z_bw + h * bouc_wen_zdot(self.damper, v, z_bw + 0.5 * h * k1)

    def observation(self, s: jax.Array, du: jax.Array) -> QuarterCarObs:
        """Controller signals from the estimate; ``a_s`` from the model's accelerations."""
        a_s = jnp.sum(self.acc_rows[0] * s) + self.acc_input[0] * du
        return QuarterCarObs(v_s=s[VS], v_u=s[VU], a_s=a_s, x_rel=s[XS])

    def step_detail(self, state, plant, x, xdot, road_value, t, key):
        """:meth:`step` plus a dict of the measurement, posterior, input and current."""
        sensor, y, current = self.sensors.measure(state.sensor, x, xdot, t, key)
        n = self.model.n_states
        if self.mode == "full":
            post = kf_update(self.model, state.kf, y)
        else:
            check_measurement("QuarterCarKalman.step", y, self.model.n_outputs)
            both = small_matvec(self.step_matrix, jnp.concatenate([state.kf.x, y]))
            post = KalmanState(both[:n], state.kf.P)
        du = self.force_deviation(post.x, state.z_bw, current)
        obs = self.observation(post.x, du)
        if self.mode == "full":
            prior = kf_predict(self.model, post, du)
        else:
            prior = KalmanState(both[n:] + self.model.B[:, 0] * du, post.P)
        z_next = self.bouc_wen_next(state.z_bw, post.x)
        info = {"y": y, "x_post": post.x, "u": du, "current": current}
        if self.mode == "full":
            info["P_post"] = post.P
        return QuarterCarKalmanState(sensor, prior, z_next), obs, info

    def step(self, state, plant, x, xdot, road_value, t, key):
        """Observer hook: sample the sensors at ``t`` [s], return ``(state, QuarterCarObs)``."""
        state, obs, _ = self.step_detail(state, plant, x, xdot, road_value, t, key)
        return state, obs


def quarter_car_kalman(
    params: QuarterCarParams,
    sensors: QuarterCarSensors,
    *,
    road_gd: float,
    speed: float,
    bias_drift: float = BIAS_DRIFT_DEFAULT,
    nominal_current: float = 0.0,
    bias_std: float = 0.1,
    position_std: float = 1e-3,
    velocity_std: float = 1e-2,
    acceleration_std: float = 0.1,
    mode: str = "steady",
    rate_hz: float | None = None,
) -> QuarterCarKalman:
    """The quarter-car Kalman estimator, discretised at the sensor rate.

    The prior at the first sample (car at rest in static equilibrium) has
    independent zero-mean states with standard deviations ``position_std`` [m],
    ``velocity_std`` [m/s], ``bias_std`` [m/s^2] and ``acceleration_std`` [m/s^2]
    on top of the low-pass noise's stationary covariance. ``mode`` is the gain
    computation (:class:`QuarterCarKalman`). ``rate_hz`` defaults to
    ``sensors.rate_hz``; any other value is rejected.
    """
    if mode not in GAIN_MODES:
        raise ParameterError(
            f"quarter_car_kalman: mode = {mode!r} is not allowed; allowed: {', '.join(GAIN_MODES)}"
        )
    for name, v in (
        ("bias_std", bias_std),
        ("position_std", position_std),
        ("velocity_std", velocity_std),
        ("acceleration_std", acceleration_std),
    ):
        check_nonnegative("quarter_car_kalman", name, v)
    rate = sensors.rate_hz if rate_hz is None else float(rate_hz)
    check_positive("quarter_car_kalman", "rate_hz", rate)
    cont = quarter_car_model(
        params,
        sensors,
        road_gd=road_gd,
        speed=speed,
        bias_drift=bias_drift,
        nominal_current=nominal_current,
    )
    model = discretize(cont, 1.0 / rate)
    n = model.n_states
    nf = (n - 6) // 2
    p0 = np.zeros((n, n))
    p0[XS, XS] = p0[XT, XT] = position_std**2
    p0[VS, VS] = p0[VU, VU] = velocity_std**2
    p0[BS, BS] = p0[BU, BU] = bias_std**2
    chol = np.asarray(sensors.accel.stationary_chol)
    dc = np.asarray(sensors.accel.lp_dc)
    p_lp = chol @ chol.T + acceleration_std**2 * np.outer(dc, dc)
    for sl in (slice(6, 6 + nf), slice(6 + nf, n)):
        p0[sl, sl] = p_lp
    a = np.asarray(cont.A)
    acc_rows = jnp.asarray(np.stack([a[VS], a[VU]]))
    acc_input = jnp.asarray(np.asarray(cont.B)[[VS, VU], 0])
    gain = steady_state_gain(model)[0]
    return QuarterCarKalman(
        model=model,
        sensors=sensors,
        damper=params.damper,
        nominal_current=float(nominal_current),
        x0=jnp.zeros(n),
        P0=jnp.asarray(p0),
        acc_rows=acc_rows,
        acc_input=acc_input,
        gain=jnp.asarray(gain),
        step_matrix=jnp.asarray(steady_step_matrix(model, gain)),
        mode=mode,
    )


def filterpy_reference_run(observer: QuarterCarKalman, ys, currents):
    """The observer's filter run by filterpy on recorded measurements and currents.

    The same sequence as :meth:`QuarterCarKalman.step`: update with ``ys[k]``, damper
    input from the posterior and ``currents[k]``, predict. Returns posterior means
    ``(N, n)``, covariances ``(N, n, n)`` and inputs ``(N,)``.
    """
    ys = np.asarray(ys, dtype=float)
    currents = np.asarray(currents, dtype=float)
    ref = ReferenceKalman(observer.model, np.asarray(observer.x0), np.asarray(observer.P0))
    force = eqx.filter_jit(observer.force_deviation)
    advance = eqx.filter_jit(observer.bouc_wen_next)
    z = jnp.zeros(())
    xs = np.empty((len(ys), observer.model.n_states))
    ps = np.empty((len(ys), observer.model.n_states, observer.model.n_states))
    us = np.empty(len(ys))
    for k, (y, i) in enumerate(zip(ys, currents, strict=True)):
        ref.update(y)
        xs[k], ps[k] = ref.x, ref.P
        us[k] = float(force(jnp.asarray(xs[k]), z, jnp.asarray(i)))
        ref.predict(us[k])
        z = advance(z, jnp.asarray(xs[k]))
    return xs, ps, us
