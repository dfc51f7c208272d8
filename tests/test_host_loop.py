"""The host loop (workbench.host.simulate_host): the same trajectory as the jitted scan for
a traceable controller, on both plants; blow-ups and bad commands raise; the preview must
fit the road."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from tests.conftest import assert_allclose
from workbench.controllers import Passive, SkyHook
from workbench.full_vehicle import SUV_DEFAULT, FullVehicle
from workbench.host import HostController, simulate_host, skyhook_fallback
from workbench.quarter_car import CALIBRATED, CALIBRATED_GD, QuarterCar
from workbench.roads import SampledRoad, iso8608_white_noise, kmh_to_ms
from workbench.simulate import FullStateObserver, SimulationDiverged, simulate
from workbench.tracks import white_noise_road
from workbench.validate import ParameterError


def _qc_road(seed: int, duration: float) -> SampledRoad:
    return iso8608_white_noise(
        jax.random.PRNGKey(seed), CALIBRATED_GD, kmh_to_ms(20.0), duration + 0.01, 1 / 2000
    )


@pytest.mark.parametrize("controller", [SkyHook(), Passive(current=1.5)], ids=["skyhook", "1.5A"])
def test_traceable_controller_gives_the_scan_trajectory_quarter_car(controller):
    road = _qc_road(4, 1.0)
    scan = simulate(QuarterCar(), CALIBRATED, controller, road, 1.0)
    host = simulate_host(QuarterCar(), CALIBRATED, controller, road, 1.0)
    # same jitted integrator and road samples; only XLA's fusion may differ (rounding)
    assert_allclose(host.trajectory.states, scan.states, rtol=1e-10, atol=1e-12)
    assert_allclose(host.trajectory.commands, scan.commands, atol=0.0)
    for name, v in scan.signals.items():
        assert_allclose(host.trajectory.signals[name], v, rtol=1e-10, atol=1e-10, err_msg=name)
    assert host.step_time_s.shape == (400,)
    assert host.stats == {}


def test_traceable_controller_gives_the_scan_trajectory_full_vehicle():
    plant = FullVehicle(signal_set="metrics")
    road = white_noise_road(2, 0.51, 5e-4)  # four independent wheel inputs
    scan = simulate(plant, SUV_DEFAULT, SkyHook(), road, 0.5)
    host = simulate_host(plant, SUV_DEFAULT, SkyHook(), road, 0.5)
    assert_allclose(host.trajectory.states, scan.states, rtol=1e-10, atol=1e-12)
    assert_allclose(host.trajectory.commands, scan.commands, atol=0.0)


class _Nan(HostController):
    def step(self, state, obs, ctx):
        return state, np.nan if ctx.t >= 0.1 else 0.0


class _Wrong(HostController):
    def step(self, state, obs, ctx):
        return state, np.zeros(3)


class _Preview(HostController):
    preview_steps = 40

    def step(self, state, obs, ctx):
        assert ctx.preview.shape == (40,)
        return state, 0.0


def test_a_blow_up_raises_naming_the_time():
    with pytest.raises(SimulationDiverged, match=r"t = 0\.1"):
        simulate_host(QuarterCar(), CALIBRATED, _Nan(), _qc_road(0, 0.5), 0.5)


def test_a_command_of_the_wrong_shape_is_refused():
    with pytest.raises(ParameterError, match=r"shape \(3,\).*_Wrong"):
        simulate_host(QuarterCar(), CALIBRATED, _Wrong(), _qc_road(0, 0.2), 0.2)


def test_the_preview_must_fit_on_the_road():
    road = _qc_road(0, 0.5)  # covers 0.51 s; the preview reaches 0.1 s past the run
    with pytest.raises(ParameterError, match="preview"):
        simulate_host(QuarterCar(), CALIBRATED, _Preview(), road, 0.5, observer=FullStateObserver())
    run = simulate_host(
        QuarterCar(), CALIBRATED, _Preview(), road, 0.5, observer=FullStateObserver(), preview=False
    )
    assert np.all(np.isfinite(run.trajectory.states))


def test_skyhook_fallback_is_eq4_on_both_plants():
    x = np.asarray(QuarterCar().initial_state(CALIBRATED)).copy()
    x[2], x[3] = 0.2, -0.1  # v_s (v_s - v_u) > 0: on
    assert skyhook_fallback(QuarterCar(), CALIBRATED, x, 0.0, 0.0, 3.0) == 3.0
    x[3] = 0.4  # v_s (v_s - v_u) < 0: off
    assert skyhook_fallback(QuarterCar(), CALIBRATED, x, 0.0, 0.0, 3.0) == 0.0
    plant = FullVehicle()
    xf = np.asarray(plant.initial_state(SUV_DEFAULT)).copy()
    xf[7] = 0.3  # heave rate: every corner moves up, wheels at rest
    u = skyhook_fallback(plant, SUV_DEFAULT, xf, np.zeros(4), 0.0, 3.0)
    assert_allclose(u, np.full(4, 3.0))
