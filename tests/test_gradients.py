"""Gradients through the damper and the closed loop against central finite differences."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tests.conftest import assert_allclose
from workbench.controllers import Passive
from workbench.damper import TABLE1_CORRECTED, energy_per_cycle, sinusoid_loop
from workbench.quarter_car import SECTION41_SWAPPED, QuarterCar
from workbench.roads import iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.simulate import closed_loop, simulate
from workbench.validate import ParameterError

# Table 1 with the corrected sign of A and a moderate hysteretic force (alpha = 500 N).
BASE = TABLE1_CORRECTED.replace(alpha=500.0)
NAMES = ("c0", "c1", "k0", "k1", "alpha", "gamma", "zeta", "A", "n", "tau_coil")
THETA0 = np.array([float(getattr(BASE, k)) for k in NAMES])
# Central differences: truncation ~ (h/p)^2 and round-off ~ eps / (h/p) are both < 1e-9 of
# the value at a relative step of 1e-6.
REL_STEP = 1e-6


def _damper(theta):
    return BASE.replace(**{k: theta[i] for i, k in enumerate(NAMES)})


def _central_differences(f, theta):
    f = jax.jit(f)
    grad = np.empty(theta.size)
    for i in range(theta.size):
        h = REL_STEP * max(abs(theta[i]), 1e-3)
        up, down = theta.copy(), theta.copy()
        up[i] += h
        down[i] -= h
        grad[i] = (float(f(jnp.asarray(up))) - float(f(jnp.asarray(down)))) / (2.0 * h)
    return grad


def _loop_energy(theta):
    """Energy per cycle of a 10 mm, 2 Hz stroke at 1.5 A (depends on all but tau_coil)."""
    return energy_per_cycle(sinusoid_loop(_damper(theta), 0.01, 2.0, 1.5, n_cycles=2))


def _loop_force_rms(theta):
    loop = sinusoid_loop(_damper(theta), 0.01, 2.0, 1.5, n_cycles=2)
    return jnp.sqrt(jnp.mean(loop.force**2))


def test_damper_force_rms_gradient_matches_finite_differences():
    grad = np.asarray(jax.grad(_loop_force_rms)(jnp.asarray(THETA0)))
    fd = _central_differences(_loop_force_rms, THETA0)
    assert_allclose(grad[:-1], fd[:-1], rtol=1e-4)
    assert grad[-1] == 0.0 and fd[-1] == 0.0  # the force law has no coil lag
    assert np.all(grad[:-1] != 0.0)


def test_loop_energy_gradient_matches_finite_differences():
    """The spring terms k0, k1 store and return energy: dE/dk = 0 (to round-off in the FD)."""
    grad = np.asarray(jax.grad(_loop_energy)(jnp.asarray(THETA0)))
    fd = _central_differences(_loop_energy, THETA0)
    spring = [NAMES.index("k0"), NAMES.index("k1")]
    rest = [i for i in range(len(NAMES) - 1) if i not in spring]
    assert_allclose(grad[rest], fd[rest], rtol=1e-4)
    assert np.all(np.abs(grad[rest]) > 1e-4)
    assert_allclose(grad[spring], 0.0, atol=1e-15)
    assert_allclose(fd[spring], 0.0, atol=1e-10)


ROAD = iso8608_white_noise(jax.random.PRNGKey(3), iso8608_gd("B"), kmh_to_ms(20.0), 2.0, 5e-4)
PLANT = QuarterCar()


def _closed_loop_rms(theta):
    """RMS body acceleration of a 2 s passive (1.5 A) run on an ISO B road at 20 km/h."""
    params = SECTION41_SWAPPED.replace(damper=_damper(theta))
    traj = closed_loop(
        PLANT, params, Passive(1.5), ROAD, duration_s=2.0, x0=PLANT.initial_state(params)
    )
    return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))


def test_closed_loop_rms_gradient_matches_finite_differences():
    grad = np.asarray(jax.jit(jax.grad(_closed_loop_rms))(jnp.asarray(THETA0)))
    fd = _central_differences(_closed_loop_rms, THETA0)
    for name, g, d in zip(NAMES, grad, fd, strict=True):
        assert_allclose(g, d, rtol=1e-4, err_msg=name)
    assert np.all(grad != 0.0)


def _rms_checkpointed(theta, every: int):
    p = SECTION41_SWAPPED.replace(damper=_damper(theta))
    traj = closed_loop(QuarterCar(), p, Passive(1.0), ROAD, duration_s=0.5, checkpoint_every=every)
    return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))


def test_checkpointed_closed_loop_gives_the_plain_gradient():
    """``closed_loop(checkpoint_every=k)`` (the periods in blocks of k under
    jax.checkpoint, for reverse mode on long runs): the value and the reverse-mode
    gradient in the ten damper parameters equal the plain loop's to 1e-12 relative, for
    k = 7 (28 blocks and a remainder of 4 periods); a negative k is refused, and
    simulate (forward only) refuses any k."""
    theta = jnp.asarray(THETA0)
    v0, g0 = jax.jit(jax.value_and_grad(lambda t: _rms_checkpointed(t, 0)))(theta)
    v, g = jax.jit(jax.value_and_grad(lambda t: _rms_checkpointed(t, 7)))(theta)
    assert_allclose(v, v0, rtol=1e-12)
    assert_allclose(g, g0, rtol=1e-12, atol=1e-12 * float(jnp.max(jnp.abs(g0))))
    p = SECTION41_SWAPPED.replace(damper=BASE)
    with pytest.raises(ParameterError, match=r"checkpoint_every = -1; allowed: a whole number"):
        closed_loop(QuarterCar(), p, Passive(1.0), ROAD, duration_s=0.1, checkpoint_every=-1)
    with pytest.raises(ParameterError, match="simulate runs forward only"):
        simulate(QuarterCar(), p, Passive(1.0), ROAD, 0.1, checkpoint_every=10)
