"""The simulator's guards: state limits, the RK4 step check, memory, road length, shapes
and 64-bit mode."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import assert_allclose, backend_compiles, run_python
from workbench.batch import run_batch
from workbench.controllers import Passive, SkyHook
from workbench.full_vehicle import SUV_DEFAULT, FullVehicle
from workbench.metrics import rms
from workbench.quarter_car import CALIBRATED, QuarterCar
from workbench.roads import SampledRoad, SineRoad, iso8608_white_noise
from workbench.simulate import (
    RK4_STEP_MARGIN,
    MemoryLimitError,
    SimulationDiverged,
    StepTooCoarse,
    Trajectory,
    check_finite,
    check_integration_step,
    estimate_memory_bytes,
    first_bad_step,
    rk4_step_limit,
    road_reference,
    simulate,
    state_limits,
)
from workbench.validate import ParameterError

# -- RK4 stability ---------------------------------------------------------------------


def test_rk4_step_limit_on_the_axes():
    # |1 + z + z^2/2 + z^3/6 + z^4/24| = 1 on the negative real axis at z = -2.78529
    # (the real root of R(z) = -1), on the imaginary axis at |z| = 2 sqrt(2) (|R(iy)|^2 =
    # 1 - y^6/72 + y^8/576); Hairer & Wanner, Solving ODEs II, section IV.2.
    assert_allclose(rk4_step_limit([-1.0]), 2.78529, atol=1e-3)
    assert_allclose(rk4_step_limit([-10.0]), 0.278529, atol=1e-4)
    assert_allclose(rk4_step_limit([1j, -1j]), 2 * math.sqrt(2), atol=1e-3)
    real_root = np.roots([1 / 24, 1 / 6, 1 / 2, 1])  # (R(z) - 1) / z = 0
    z = min(r.real for r in real_root if abs(r.imag) < 1e-9)
    assert_allclose(rk4_step_limit([-1.0]), -z, atol=1e-3)
    assert rk4_step_limit([0.0, 0.0]) == math.inf
    # an unstable mode is taken on the imaginary axis: its growth is the plant's
    assert_allclose(rk4_step_limit([0.5 + 1j]), 2 * math.sqrt(2), atol=1e-3)


def test_step_check_finds_the_wheel_mode_and_the_smallest_rate():
    stiff = CALIBRATED.replace(k_t=3e7)  # wheel hop at ~66 Hz instead of 7 Hz
    with pytest.raises(StepTooCoarse) as info:
        check_integration_step(QuarterCar(), stiff, 400.0, sensor_rate_hz=400.0)
    exc = info.value
    assert exc.min_rate_hz == 1200.0
    assert "integration_rate_hz = 400 Hz is too low" in str(exc)
    assert "66.3" in str(exc) and "allowed: integration_rate_hz >= 1200" in str(exc)
    with pytest.raises(StepTooCoarse):
        check_integration_step(QuarterCar(), stiff, 800.0, sensor_rate_hz=400.0)
    assert check_integration_step(QuarterCar(), stiff, 1200.0, sensor_rate_hz=400.0) == 1200.0
    # the default rates pass with room on both plants
    assert check_integration_step(QuarterCar(), CALIBRATED, 2000.0) < 200.0
    assert check_integration_step(FullVehicle(), SUV_DEFAULT, 2000.0) < 400.0


def test_step_check_compiles_once_for_every_parameter_value():
    """The step check's linearisation is one compiled program per plant and parameter
    structure: other values (a cell of a sweep) compile nothing, and the smallest rate
    is the one of the eager ``linearize``'s eigenvalues (to rounding)."""
    plant = FullVehicle()
    check_integration_step(plant, SUV_DEFAULT, 2000.0)  # compiled (or found) here
    # other tyre rates (arrays) and another damper (Python floats)
    damper = SUV_DEFAULT.damper.replace(c0=1.5 * SUV_DEFAULT.damper.c0)
    stiff = SUV_DEFAULT.replace(k_t=1.3 * np.asarray(SUV_DEFAULT.k_t), damper=damper)
    with backend_compiles() as compiles:
        rate = check_integration_step(plant, stiff, 2000.0)
    assert not [c for c in compiles if "rest_state_matrix" in c], compiles
    lam = np.linalg.eigvals(np.asarray(plant.linearize(stiff).A))
    assert_allclose(rate, RK4_STEP_MARGIN / rk4_step_limit(lam), rtol=1e-9)
    assert rate > check_integration_step(plant, SUV_DEFAULT, 2000.0)  # stiffer tyres


def test_the_margin_separates_accurate_from_inaccurate_steps():
    """At one RK4 step per 400 Hz period (|h lambda| = 1.04, inside the stability region
    but outside the margin) the stiff-tyre car's RMS body acceleration is off by 16 %,
    at 800 Hz (|h lambda| = 0.52, still refused) by 3 %; at 1200 Hz, the smallest whole
    multiple of 400 Hz that the check accepts, it is within 1 % of a 13x finer step."""
    stiff = CALIBRATED.replace(k_t=3e7)
    road = iso8608_white_noise(jax.random.PRNGKey(0), 4.4e-5, 20 / 3.6, 5.0, 1 / 16000)

    def acc(rate):
        tr = simulate(QuarterCar(), stiff, Passive(0.0), road, 5.0, integration_rate_hz=rate)
        return rms(tr.signals["body_acc"])

    ref = acc(16000.0)
    assert abs(acc(400.0) / ref - 1) > 0.1
    assert abs(acc(800.0) / ref - 1) > 0.02
    assert abs(acc(1200.0) / ref - 1) < 0.01
    assert RK4_STEP_MARGIN == 8.0


# -- state limits ----------------------------------------------------------------------


def test_full_vehicle_divergence_names_time_and_state():
    # A tyre 400 times stiffer, no lift-off, one RK4 step per 200 Hz control period: the
    # wheel modes (817 rad/s, |h lambda| = 4.1 > 2.83) blow up within a fraction of a second.
    stiff = SUV_DEFAULT.replace(k_t=np.asarray(SUV_DEFAULT.k_t) * 400.0, tyre_liftoff=False)
    with pytest.raises(SimulationDiverged) as info:
        simulate(
            FullVehicle(),
            stiff,
            Passive(0.0),
            SineRoad(0.01, 2.0),
            2.0,
            control_rate_hz=200.0,
            integration_rate_hz=200.0,
        )
    msg = str(info.value)
    assert "simulation diverged at t = " in msg and "previous state" in msg
    assert "from static equilibrium on the road; limit " in msg
    t = float(msg.split("t = ")[1].split()[0])
    assert t < 0.5


def test_limits_are_measured_from_the_static_equilibrium_on_the_road():
    # A car on a road 5 m up and sloping (a hill): far from the level-road rest state but
    # at rest on the road, so nothing diverges; the reference follows the road exactly.
    road = SampledRoad(5.0 + jnp.linspace(0.0, 0.5, 2001), 1 / 400)
    tr = simulate(QuarterCar(), CALIBRATED, Passive(0.0), road, 5.0)
    ref = road_reference(QuarterCar(), CALIBRATED, road, tr.t)
    x_static = jax.vmap(lambda r: QuarterCar().initial_state(CALIBRATED, r))(road(tr.t))
    assert_allclose(ref, x_static, rtol=1e-12, atol=1e-12)
    assert float(np.max(np.abs(np.asarray(tr.states)[:, 0]))) > 5.0


def test_full_vehicle_state_limit_catches_a_finite_runaway():
    # A finite pitch of 15 rad (the 858 degrees of an unstable road test) passed the old
    # check (non-finite or |x| > 1e3); the full vehicle's own limits (1 rad) catch it.
    plant = FullVehicle()
    limits = dict(zip(plant.state_names, state_limits(plant), strict=True))
    assert limits["theta"] == 1.0 and limits["phi"] == 1.0 and limits["z_g"] == 2.0
    states = jnp.zeros((10, plant.n_states)).at[6, plant.state_index("theta")].set(15.0)
    traj = Trajectory(jnp.arange(10) / 400, states, jnp.zeros((10, 4)), {})
    assert int(first_bad_step(traj, state_limits(plant))) == 6
    assert int(first_bad_step(traj)) == -1  # the default bound, 1e3, misses it
    with pytest.raises(SimulationDiverged, match=r"theta = 15; limit 1\)"):
        check_finite(traj, plant=plant)


def test_batch_divergence_names_the_run_label():
    road = iso8608_white_noise(jax.random.PRNGKey(1), 100.0, 20 / 3.6, 5.0, 1 / 2000)
    ok = iso8608_white_noise(jax.random.PRNGKey(1), 4.4e-5, 20 / 3.6, 5.0, 1 / 2000)
    with pytest.raises(
        SimulationDiverged, match=r"^controller 'sky', seed 1: .*z_[su] = .*; limit 2\)"
    ):
        run_batch(
            QuarterCar(),
            CALIBRATED,
            SkyHook(),
            [ok, road],
            duration_s=5.0,
            labels=["controller 'sky', seed 0", "controller 'sky', seed 1"],
        )
    with pytest.raises(ParameterError, match="labels has 1 items; expected 2"):
        run_batch(QuarterCar(), CALIBRATED, SkyHook(), [ok, ok], duration_s=1.0, labels=["a"])


# -- memory ----------------------------------------------------------------------------


def test_memory_estimate_and_limit(monkeypatch):
    one = estimate_memory_bytes(QuarterCar(), CALIBRATED, 1000)
    # 6 states and their derivatives, 1 command, 4 road samples (RK4 stages and the
    # sample), 10 signals: 27 float64 per sample, doubled for temporaries
    assert one == 2 * 8 * 27 * 1000
    assert estimate_memory_bytes(QuarterCar(), CALIBRATED, 1000, 8) == 8 * one
    monkeypatch.setenv("WORKBENCH_MEMORY_LIMIT_GB", "1e-4")
    road = SineRoad(0.01, 1.0)
    with pytest.raises(MemoryLimitError, match=r"1 run\(s\) of 40000 samples need about"):
        simulate(QuarterCar(), CALIBRATED, SkyHook(), road, 100.0)
    monkeypatch.setenv("WORKBENCH_MEMORY_LIMIT_GB", "-1")
    with pytest.raises(ParameterError, match="WORKBENCH_MEMORY_LIMIT_GB = '-1'"):
        simulate(QuarterCar(), CALIBRATED, SkyHook(), road, 1.0)


# -- roads and shapes ------------------------------------------------------------------


def test_a_road_shorter_than_the_run_is_refused_unless_extended():
    values = jnp.linspace(0.0, 0.01, 401)
    short = SampledRoad(values, 1 / 400)  # 1 s
    with pytest.raises(ParameterError, match=r"the road covers 1 s but the run lasts .* 2 s"):
        simulate(QuarterCar(), CALIBRATED, SkyHook(), short, 2.0)
    tr = simulate(QuarterCar(), CALIBRATED, SkyHook(), SampledRoad(values, 1 / 400, True), 2.0)
    assert_allclose(tr.signals["road"][-1], 0.01)


def test_shapes_that_do_not_fit_the_plant_are_named():
    road = SineRoad(0.01, 1.0)
    with pytest.raises(ParameterError, match=r"x0 has shape \(5,\); QuarterCar expects \(6,\)"):
        simulate(QuarterCar(), CALIBRATED, SkyHook(), road, 1.0, x0=jnp.zeros(5))

    def three_roads(t):
        return jnp.zeros(3) + 0.0 * t

    with pytest.raises(ParameterError, match=r"road\(t\) has shape \(3,\); FullVehicle expects"):
        simulate(FullVehicle(), SUV_DEFAULT, Passive(0.0), three_roads, 1.0)

    class ThreeCurrents(Passive):
        def step(self, state, obs, ctx):
            return state, jnp.zeros(3)

    with pytest.raises(ParameterError, match=r"command has shape \(3,\); the plant expects \(4,\)"):
        simulate(FullVehicle(), SUV_DEFAULT, ThreeCurrents(0.0), road, 1.0)


# -- 64-bit mode -----------------------------------------------------------------------


def test_import_turns_on_x64_and_a_later_switch_off_warns_once():
    out = run_python(
        "import warnings, jax",
        "import workbench",
        "from workbench.simulate import warn_if_not_x64",
        "print('x64 on import:', jax.config.jax_enable_x64)",
        "jax.config.update('jax_enable_x64', False)",
        "with warnings.catch_warnings(record=True) as w:",
        "    warnings.simplefilter('always')",
        "    warn_if_not_x64(); warn_if_not_x64()",
        "print('warnings:', len(w), w[0].category.__name__)",
    )
    assert "x64 on import: True" in out
    assert "warnings: 1 RuntimeWarning" in out
