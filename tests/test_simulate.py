"""Closed-loop simulator: convergence order, compile-once, divergence, vmap, observer hook."""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import assert_allclose, backend_compiles
from workbench import ParameterError
from workbench._xla_flags import small_loop_flag_status
from workbench.controllers import HybridSkyGround, Passive, SkyHook
from workbench.damper import TABLE1_CORRECTED
from workbench.quarter_car import SECTION41_SWAPPED, QuarterCar, QuarterCarObs
from workbench.roads import SampledRoad, SineRoad, iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.simulate import STATE_LIMIT, SimulationDiverged, closed_loop, rk4_step, simulate

PLANT = QuarterCar()
PARAMS = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
X0_COIL = jnp.zeros(6).at[5].set(1.5)  # coil already at the passive current


SMOOTH_ROAD = SineRoad(0.02, 1.7)


def _states(params, n_sub, *, dt, duration=1.0, road=SMOOTH_ROAD):
    f = jax.jit(
        lambda p: (
            closed_loop(
                PLANT,
                p,
                Passive(1.5),
                road,
                duration_s=duration,
                control_rate_hz=1.0 / dt,
                integration_rate_hz=n_sub / dt,
                x0=X0_COIL,
            ).states
        )
    )
    return np.asarray(f(params))


def _errors(params, subs, ref_sub, dt, cols):
    ref = _states(params, ref_sub, dt=dt)
    scale = np.max(np.abs(ref[:, cols]), axis=0)
    return np.array(
        [np.max(np.abs(_states(params, s, dt=dt)[:, cols] - ref[:, cols]) / scale) for s in subs]
    )


def test_rk4_converges_at_fourth_order_for_a_smooth_rhs():
    """Linear damper (alpha = 0), fixed current, sine road: the rhs is smooth and halving the
    RK4 substep divides the error by 2^4 (observed order >= 3.7 against a 16x finer run).
    The Bouc-Wen state is left out: with alpha = 0 it does not feed back, and its own rate
    has kinks at v = 0 and z = 0."""
    params = PARAMS.replace(damper=TABLE1_CORRECTED.replace(alpha=0.0))
    err = _errors(params, [1, 2, 4, 8], 128, dt=0.01, cols=[0, 1, 2, 3, 5])
    order = np.log2(err[:-1] / err[1:])
    print(f"smooth rhs: errors {err}, observed orders {order}")
    assert np.all(order >= 3.7)
    assert err[-1] < 1e-6


@pytest.mark.parametrize("alpha", [300.0, 1327.9])
def test_rk4_converges_with_bouc_wen_term(alpha):
    """With alpha z active the rhs is non-smooth at velocity reversals (|v|) and at z = 0
    (zeta v |z|), so fourth order is not expected; the error must still fall."""
    params = PARAMS.replace(damper=TABLE1_CORRECTED.replace(alpha=alpha))
    err = _errors(params, [1, 2, 4, 8], 128, dt=0.0025, cols=list(range(6)))
    print(f"Bouc-Wen alpha = {alpha}: errors {err}, observed orders {np.log2(err[:-1] / err[1:])}")
    assert np.all(np.diff(err) < 0.0)
    assert err[-1] < 1e-4


def test_loop_equals_rk4_step_reference():
    """The scan (road sampled once per period) reproduces a plain loop of ``rk4_step``."""
    road = iso8608_white_noise(jax.random.PRNGKey(2), iso8608_gd("C"), 10.0, 0.3, 1e-3)
    ctrl = SkyHook()
    traj = jax.jit(
        lambda p: closed_loop(
            PLANT, p, ctrl, road, duration_s=0.1, x0=PLANT.initial_state(PARAMS, road(0.0))
        )
    )(PARAMS)

    @jax.jit
    def period(x, u_prev, t):
        xdot = PLANT.rhs(x, u_prev, road(t), PARAMS)
        _, u = ctrl.step((), PLANT.observe(x, xdot, road(t), PARAMS), None)
        xn = x
        for j in range(5):
            xn = rk4_step(PLANT.rhs, xn, u, road, PARAMS, t + j * 0.0005, 0.0005)
        return xn, u, xdot

    x, u_prev = PLANT.initial_state(PARAMS, road(0.0)), PLANT.initial_command(PARAMS)
    for k in range(40):
        assert_allclose(traj.states[k], x, rtol=1e-12, atol=1e-15)
        xn, u, xdot = period(x, u_prev, k * 0.0025)
        assert float(traj.commands[k]) == float(u)
        assert_allclose(traj.signals["body_acc"][k], xdot[2], rtol=1e-12, atol=1e-12)
        x, u_prev = xn, u


def test_closed_loop_compiles_once():
    """New parameter values, road realisations and controller gains of the same type reuse
    the one compiled loop (counted through jax.monitoring's backend-compile events)."""
    v = kmh_to_ms(20.0)
    roads = [iso8608_white_noise(jax.random.PRNGKey(s), 64e-6, v, 0.7, 5e-4) for s in range(3)]
    cases = [
        (PARAMS, HybridSkyGround(weight=0.3), roads[0]),
        (PARAMS.replace(k_s=120e3), HybridSkyGround(weight=0.8), roads[1]),
        (
            PARAMS.replace(damper=TABLE1_CORRECTED.replace(c0=1500.0, alpha=800.0, n=2.0)),
            HybridSkyGround(weight=0.5, i_max=2.5),
            roads[2],
        ),
    ]
    with backend_compiles() as compiles:
        outs = [simulate(PLANT, p, c, r, 0.65) for p, c, r in cases]  # 0.65 s: unique length
    assert compiles.count("jit(_jitted_loop)") == 1, compiles
    assert len(compiles) == 1, compiles  # nothing else compiled per call either
    rms = [float(jnp.sqrt(jnp.mean(o.signals["body_acc"] ** 2))) for o in outs]
    assert len(set(rms)) == 3  # three different runs, not one cached result


@pytest.mark.skipif(
    not small_loop_flag_status().startswith("set"),
    reason="XLA small-loop threshold not set by workbench",
)
def test_loop_body_compiles_to_one_kernel():
    """The XLA setting of workbench._xla_flags took effect: the scan is one hoisted kernel."""
    f = jax.jit(lambda p, r: closed_loop(PLANT, p, SkyHook(), r, duration_s=0.02))
    road = SampledRoad(jnp.zeros(200), 5e-4)
    assert "xla_cpu_small_call" in f.lower(PARAMS, road).compile().as_text()


def test_blow_up_raises_with_time_and_state():
    """RK4 with h = 0.05 s on the 0.01 s coil lag (h lambda = -5, outside RK4's stability
    interval) grows by |R(-5)| = 13.7 per step until |state| > STATE_LIMIT."""
    road = SineRoad(0.01, 1.0)
    with pytest.raises(SimulationDiverged, match=r"diverged at t = [0-9.]+ s .*state = \[") as exc:
        simulate(
            PLANT, PARAMS, Passive(1.5), road, 5.0, control_rate_hz=20.0, integration_rate_hz=20.0
        )
    traj = closed_loop(
        PLANT,
        PARAMS,
        Passive(1.5),
        road,
        duration_s=5.0,
        control_rate_hz=20.0,
        integration_rate_hz=20.0,
    )
    xs = np.asarray(traj.states)
    first = int(np.argmax(~(np.abs(xs) <= STATE_LIMIT).all(axis=1)))
    assert f"t = {first * 0.05:.6g} s (control step {first})" in str(exc.value)
    # The same loop at the default 400 Hz / 2 kHz stays bounded.
    simulate(PLANT, PARAMS, Passive(1.5), road, 1.0)


def test_non_finite_road_raises():
    values = jnp.zeros(2001).at[1000:].set(jnp.nan)
    with pytest.raises(SimulationDiverged, match=r"t = 0\.5 s"):
        simulate(PLANT, PARAMS, SkyHook(), SampledRoad(values, 5e-4), 1.0)


@pytest.mark.parametrize(
    ("kwargs", "pattern"),
    [
        ({"duration_s": 0.0}, r"duration_s = 0\.0 must be a number > 0"),
        ({"duration_s": math.nan}, "duration_s = nan"),
        ({"duration_s": 1e-4}, "shorter than one control period"),
        ({"duration_s": 1.0, "control_rate_hz": -100.0}, "control_rate_hz = -100.0"),
        ({"duration_s": 1.0, "control_rate_hz": math.inf}, "control_rate_hz = inf"),
        ({"duration_s": 1.0, "integration_rate_hz": 0}, "integration_rate_hz = 0 must"),
        ({"duration_s": 1.0, "integration_rate_hz": 1000.0}, "integration_rate_hz = 1000 is"),
        ({"duration_s": 1.0, "integration_rate_hz": True}, "integration_rate_hz = True"),
    ],
)
def test_invalid_inputs_raise_parameter_error(kwargs, pattern):
    with pytest.raises(ParameterError, match=pattern):
        simulate(PLANT, PARAMS, SkyHook(), SineRoad(0.01, 1.0), **kwargs)


N_VMAP = 60  # control periods in the vmap checks


def _run(params, road, ctrl=None):
    ctrl = SkyHook() if ctrl is None else ctrl
    return closed_loop(PLANT, params, ctrl, road, duration_s=N_VMAP / 400.0)


def _assert_traj_close(batched, i, single):
    assert_allclose(batched.states[i], single.states, rtol=1e-12, atol=1e-15)
    assert np.array_equal(np.asarray(batched.commands[i]), np.asarray(single.commands))
    for k in single.signals:
        assert_allclose(batched.signals[k][i], single.signals[k], rtol=1e-12, atol=1e-12)


def test_vmap_over_roads_equals_single_runs():
    keys = jax.random.split(jax.random.PRNGKey(9), 4)
    make = jax.vmap(lambda k: iso8608_white_noise(k, 256e-6, kmh_to_ms(30.0), 0.2, 5e-4))
    roads = make(keys)
    batched = jax.jit(jax.vmap(lambda r: _run(PARAMS, r)))(roads)
    single = jax.jit(_run)
    for i in range(4):
        road_i = jax.tree.map(lambda a, i=i: a[i], roads)
        _assert_traj_close(batched, i, single(PARAMS, road_i))


def test_vmap_over_parameters_equals_single_runs():
    road = iso8608_white_noise(jax.random.PRNGKey(4), 256e-6, kmh_to_ms(30.0), 0.2, 5e-4)
    c0s = jnp.array([1200.0, 2019.6, 2600.0])
    k_ss = jnp.array([90e3, 110e3, 140e3])

    def with_values(c0, k_s):
        return PARAMS.replace(k_s=k_s, damper=PARAMS.damper.replace(c0=c0))

    batched = jax.jit(jax.vmap(lambda c0, k_s: _run(with_values(c0, k_s), road)))(c0s, k_ss)
    single = jax.jit(_run)
    for i in range(3):
        _assert_traj_close(batched, i, single(with_values(c0s[i], k_ss[i]), road))


class _DelayedNoisyObserver(eqx.Module):
    """Observer-hook double: before t = 0.1 s it reports v_u = 2 v_s (sky-hook off); after,
    v_u = v_s + noise drawn from the per-step key, so sky-hook is on exactly when noise <= 0."""

    def init(self, plant, params):
        return jnp.zeros(())

    def step(self, state, plant, x, xdot, road_value, t, key):
        noise = jax.random.normal(key)
        v_u = jnp.where(t < 0.1, 2.0, 1.0 + noise)
        obs = QuarterCarObs(v_s=jnp.asarray(1.0), v_u=v_u, a_s=xdot[2], x_rel=x[0] - x[1])
        return state + 1.0, obs


@jax.jit
def _hook_commands(key):
    traj = closed_loop(
        PLANT,
        PARAMS,
        SkyHook(),
        SineRoad(0.01, 1.0),
        duration_s=0.2,
        integration_rate_hz=800.0,
        observer=_DelayedNoisyObserver(),
        key=key,
    )
    return traj.t, traj.commands


def test_observer_hook_gets_time_and_per_step_keys():
    t, cmd = (np.asarray(a) for a in _hook_commands(jax.random.PRNGKey(1)))
    early, late = cmd[t < 0.1 - 1e-9], cmd[t > 0.1 + 1e-9]
    assert np.all(early == 0.0)
    assert set(np.unique(late)) == {0.0, 3.0}  # a fresh key every step, not one draw
    assert np.array_equal(cmd, _hook_commands(jax.random.PRNGKey(1))[1])
    assert not np.array_equal(cmd, _hook_commands(jax.random.PRNGKey(2))[1])
