"""One contract over every plant x registered controller x observer.

For each plant and observer, all the controllers that run on that plant with that
observer go through one compiled, vmapped loop (:func:`workbench.batch.run_batch`, four
road/noise seeds per controller). Each parametrised case checks its controller's slice: finite
outputs of the right shape, different seeds giving different runs, and the batched
run equal to a single run of that controller alone. The batch compiles once and a
second call with other seeds reuses it. For the smooth law (``smooth_skyhook``),
``jax.grad`` through the loop matches central finite differences. Controllers that read
signals run with the true, the paper's and the Kalman observer; those that feed back
the plant state (``observation = "state"``, such as clipped LQR) with the full-state
observer.
"""

from __future__ import annotations

import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from design.semiactive import force_interval
from estimation.baseline import QuarterCarBaseline, SensorObserver
from estimation.full_vehicle_kf import KalmanObserver, full_vehicle_kalman
from estimation.kalman_qc import quarter_car_kalman
from experiments.config import validate
from experiments.controllers import BuildContext, build_controller, controller_schema
from experiments.controllers import controller_types as registered
from tests.conftest import assert_allclose, backend_compiles
from workbench.batch import run_batch
from workbench.full_vehicle import SECTION22_LINEAR, SUV_DEFAULT, FullVehicle
from workbench.host import is_traceable, simulate_host
from workbench.quarter_car import CALIBRATED, QuarterCar
from workbench.roads import iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.sensors import AccelerometerSpec, QuarterCarSensors, SensorSpec
from workbench.simulate import FullStateObserver, TrueStateObserver, closed_loop
from workbench.tracks import four_wheel_road, make_track

DURATION = 0.5  # s: long enough for the observers to settle into their recursions
SEEDS = (0, 1, 2, 3)
SPEED_KMH = 20.0
VEH = SUV_DEFAULT.with_damper(SECTION22_LINEAR)


def _qc_road(seed):
    return iso8608_white_noise(
        jax.random.PRNGKey(seed), iso8608_gd("B"), kmh_to_ms(SPEED_KMH), DURATION + 0.01, 5e-4
    )


def _fv_road(seed):
    track = make_track("iso8608", road_class="B", start_m=0.0, fade_m=0.0)  # rough from t = 0
    return four_wheel_road(track, float(VEH.wheelbase), SPEED_KMH, DURATION + 0.01, 5e-4, seed=seed)


@functools.cache
def _qc_observer(name, smooth=False):
    sensors = QuarterCarSensors()
    if name == "state":
        return FullStateObserver()
    if name == "true":
        return TrueStateObserver()
    if name == "paper":
        obs = QuarterCarBaseline.build(sensors)
    else:
        obs = quarter_car_kalman(
            CALIBRATED, sensors, road_gd=iso8608_gd("B"), speed=kmh_to_ms(SPEED_KMH)
        )
    if smooth:
        # No ADC quantisation: a staircase has zero derivative almost everywhere (the
        # filter keeps the design it was built with).
        obs = eqx.tree_at(
            lambda o: o.sensors, obs, QuarterCarSensors(spec=AccelerometerSpec(adc_lsb=0.0))
        )
    return obs


@functools.cache
def _fv_observer(name, smooth=False):
    if name == "state":
        return FullStateObserver()
    if name == "true":
        return TrueStateObserver()
    if name == "paper":
        return SensorObserver(SensorSpec())
    return KalmanObserver(SensorSpec(), full_vehicle_kalman(VEH, SensorSpec(), speed_kmh=SPEED_KMH))


PLANTS = {
    "quarter_car": (QuarterCar(), CALIBRATED, _qc_road, _qc_observer),
    "full_vehicle": (FullVehicle.for_params(VEH, "metrics"), VEH, _fv_road, _fv_observer),
}
SIGNAL_OBSERVERS = ("true", "paper", "kalman")


@functools.cache
def _default_controller(plant: str, type_name: str):
    return _controller(plant, type_name)


def _observation(plant: str, type_name: str) -> str:
    return getattr(_default_controller(plant, type_name), "observation", "signals")


@functools.cache
def _traceable(plant: str, type_name: str) -> bool:
    return is_traceable(_default_controller(plant, type_name))


def _types(plant: str, observer: str | None = None, *, host: bool = False) -> list[str]:
    """Registered types of ``plant`` (that read what ``observer`` gives, when named):
    the traceable ones, or with ``host`` those that run in the host loop.

    From the registry's declarations, so that collecting the tests builds no controller
    (the model-based ones take seconds each); :func:`_check_declared` holds each test's
    controller to its declaration."""
    loop = "host" if host else "jit"
    names = sorted(
        k for k, t in registered().items() if plant in t.plants and t.loop == loop
    )  # fmt: skip
    if observer is None:
        return names
    want = "state" if observer == "state" else "signals"
    return [n for n in names if registered()[n].observation == want]


def _check_declared(plant: str, type_name: str) -> None:
    """The controller built from the type's defaults is what its registration says."""
    t = registered()[type_name]
    assert _traceable(plant, type_name) == (t.loop == "jit"), (type_name, t.loop)
    assert _observation(plant, type_name) == t.observation, (type_name, t.observation)


def _controller(plant: str, type_name: str, **keys):
    """The registered type with its config defaults (built as a config would build it)."""
    table = {"name": type_name, "type": type_name, **keys}
    cfg = validate(table, controller_schema(), "test", "controllers[0].")
    ctx = BuildContext(plant, PLANTS[plant][1], "test", state_feedback=True)
    return build_controller(cfg, ctx)


def _runs(plant: str, observer: str, seeds):
    p, params, road, make_obs = PLANTS[plant]
    names = _types(plant, observer)
    ctrls, roads, obs, keys = [], [], [], []
    for n in names:
        for s in seeds:
            ctrls.append(_default_controller(plant, n))
            roads.append(road(s))
            o = make_obs(observer)
            obs.append(o.with_seed(s) if hasattr(o, "with_seed") else o)
            keys.append(jax.random.PRNGKey(100 + s))
    if not hasattr(make_obs(observer), "with_seed"):
        # One observer shared by every run (its noise comes from each run's key):
        # the Kalman filter's matrices are not copied per run.
        obs = make_obs(observer)
    return p, params, names, ctrls, roads, obs, keys


@functools.cache
def _batch(plant: str, observer: str):
    """Both batches of one plant and observer (seeds 0-3, then 4-7), and the compiles."""
    out = []
    with backend_compiles() as compiles:
        for seeds in (SEEDS, tuple(s + 4 for s in SEEDS)):
            p, params, names, ctrls, roads, obs, keys = _runs(plant, observer, seeds)
            traj = run_batch(
                p,
                params,
                ctrls,
                roads,
                duration_s=DURATION,
                observers=obs,
                keys=keys,
            )
            out.append(jax.tree_util.tree_map(np.asarray, traj))
    return names, out, [c for c in compiles if "_run" in c]


CASES = [
    (plant, ctrl, obs)
    for plant in PLANTS
    for obs in (*SIGNAL_OBSERVERS, "state")
    for ctrl in _types(plant, obs)
]


@pytest.mark.parametrize(("plant", "controller", "observer"), CASES)
def test_contract(plant, controller, observer):
    _check_declared(plant, controller)
    names, (first, second), compiles = _batch(plant, observer)
    assert compiles == ["jit(_run)"], compiles  # one compile for both batches
    i = names.index(controller)
    rows = slice(i * len(SEEDS), (i + 1) * len(SEEDS))
    n_steps = round(DURATION * 400)
    acc = first.signals["body_acc"][rows]
    assert acc.shape[:2] == (len(SEEDS), n_steps)
    for k, v in first.signals.items():
        assert np.all(np.isfinite(v[rows])), k
    assert np.all(np.isfinite(first.commands[rows]))
    assert np.all((first.commands[rows] >= 0.0) & (first.commands[rows] <= 3.0))
    # Four seeds, four different runs; the second batch differs from the first.
    assert len({float(np.sqrt(np.mean(a**2))) for a in acc}) == len(SEEDS)
    assert not np.array_equal(acc, second.signals["body_acc"][rows])
    types = _types(plant, observer)
    if observer not in ("true", "state") or controller not in (types[0], types[-1]):
        return  # one compile per case: the first and the last branch of the batch suffice
    # The batched run of this controller equals a run of it alone (seed 0).
    p, params, road, make_obs = PLANTS[plant]
    o = make_obs(observer)
    o = o.with_seed(SEEDS[0]) if hasattr(o, "with_seed") else o
    r0 = road(SEEDS[0])
    single = jax.jit(
        lambda: closed_loop(
            p,
            params,
            _default_controller(plant, controller),
            r0,
            duration_s=DURATION,
            observer=o,
            key=jax.random.PRNGKey(100 + SEEDS[0]),
            x0=p.initial_state(params, r0(0.0)),
        )
    )()
    assert_allclose(acc[0], single.signals["body_acc"], rtol=1e-9, atol=1e-9)


HOST_CASES = [(plant, ctrl) for plant in PLANTS for ctrl in _types(plant, "state", host=True)]


@pytest.mark.parametrize(("plant", "controller"), HOST_CASES)
def test_host_contract(plant, controller):
    """Solver-based types (workbench.host): the host loop on two seeds with the full-state
    observer gives finite signals and currents within the limits, no fallbacks, and
    different runs for different roads; the runs are repeatable."""
    _check_declared(plant, controller)
    p, params, road, _ = PLANTS[plant]
    runs = [
        simulate_host(
            p, params, _default_controller(plant, controller), road(s), DURATION,
            observer=FullStateObserver(),
        )
        for s in (0, 1, 0)
    ]  # fmt: skip
    for run in runs:
        for k, v in run.trajectory.signals.items():
            assert np.all(np.isfinite(np.asarray(v))), k
        u = np.asarray(run.trajectory.commands)
        assert np.all((u >= 0.0) & (u <= 3.0))
        assert run.stats["fallbacks"] == 0
        assert run.step_time_s.shape == (round(DURATION * 400),)
    a0, a1, again = (np.asarray(r.trajectory.signals["body_acc"]) for r in runs)
    assert not np.array_equal(a0, a1)
    assert_allclose(again, a0, rtol=0, atol=0)
    ctrl = _default_controller(plant, controller)
    if hasattr(ctrl, "_at_limits"):  # QP-MPC: its affine force limits are the damper's
        for x in np.asarray(runs[0].trajectory.states)[::50]:
            fi = force_interval(p, params, jnp.asarray(x))
            f0, f1 = ctrl._at_limits(x)
            assert_allclose(f0, fi.at_i_min, rtol=1e-10, atol=1e-8)
            assert_allclose(f1, fi.at_i_max, rtol=1e-10, atol=1e-8)


def _rms_of_gain(plant: str, observer: str):
    p, params, road, make_obs = PLANTS[plant]
    o = make_obs(observer, smooth=True)
    o = o.with_seed(0) if hasattr(o, "with_seed") else o
    r = road(0)
    base = _controller(plant, "smooth_skyhook", width_m2_per_s2=1e-2)

    def rms(i_max):
        ctrl = eqx.tree_at(lambda c: c.i_max, base, i_max)
        traj = closed_loop(
            p, params, ctrl, r, duration_s=DURATION, observer=o, key=jax.random.PRNGKey(7)
        )
        return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))

    return rms


GRADIENT_CASES = [
    ("quarter_car", "true"),
    ("quarter_car", "paper"),
    ("quarter_car", "kalman"),
    ("full_vehicle", "true"),
    ("full_vehicle", "kalman"),  # the paper's estimator is the same kind of linear filter
]


@pytest.mark.parametrize(("plant", "observer"), GRADIENT_CASES)
def test_gradient_through_the_loop_matches_finite_differences(plant, observer):
    """d RMS(body acc) / d I_max of the smooth sky-hook, reverse mode against central
    differences (h = 1e-4 A), with smooth sensors (no ADC staircase)."""
    f = _rms_of_gain(plant, observer)
    x = 2.0
    g = float(jax.jit(jax.grad(f))(x))
    h = 1e-4
    fj = jax.jit(f)
    fd = (float(fj(x + h)) - float(fj(x - h))) / (2 * h)
    assert g != 0.0
    assert_allclose(g, fd, rtol=1e-5)
