"""Modal analysis and the calibration of the SUV set to Appendix A's frequencies."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from identification.modal import (
    CALIBRATED_NAMES,
    SUV_PRIORS,
    Prior,
    calibrate,
    calibration_loss,
    identifiability,
    params_from_vector,
    report,
)
from tests.conftest import assert_allclose
from workbench.full_vehicle import (
    APPENDIX_A_FREQUENCIES_HZ,
    SUV_DEFAULT,
    FullVehicleParams,
    modal_analysis,
    modal_frequencies,
)
from workbench.validate import ParameterError


def _default_vector() -> np.ndarray:
    p = SUV_DEFAULT
    return np.array(
        [
            float(p.m_s),
            float(p.i_yy),
            float(p.i_xx),
            float(p.l_f),
            float(p.l_r),
            float(p.b_f),
            float(p.b_r),
            float(p.k_s[0]),
            float(p.k_s[2]),
            float(p.k_t[0]),
            float(p.k_t[2]),
            float(p.m_u[0]),
            float(p.m_u[2]),
        ]
    )


def test_default_set_hits_appendix_a_within_2_percent():
    """Appendix A: heave 1.15, pitch 1.21, roll 1.39 Hz; wheel modes 6.31-6.79 Hz."""
    modes = modal_analysis(SUV_DEFAULT)
    f = np.asarray(modes.frequencies_hz)
    err = f / np.asarray(APPENDIX_A_FREQUENCIES_HZ) - 1.0
    assert np.max(np.abs(err)) < 0.02
    assert np.max(np.abs(err[:3])) < 1e-3  # body modes essentially exact
    assert modes.labels[:3] == ("heave", "pitch", "roll")
    assert {lab.split("_axle")[0] for lab in modes.labels[3:5]} == {"front"}
    assert {lab.split("_axle")[0] for lab in modes.labels[5:]} == {"rear"}
    # each body mode is at least 95 % its named motion (calibration constraint)
    frac = np.asarray(modes.energy_fractions)
    assert min(frac[0, 0], frac[1, 1], frac[2, 2]) > 0.949


def test_decoupled_limits_are_analytic():
    """Very stiff tyres and light wheels decouple the body modes: f = sqrt(k/m) / 2 pi."""
    p = FullVehicleParams(
        m_s=2000.0,
        i_yy=3000.0,
        i_xx=800.0,
        l_f=1.4,
        l_r=1.4,
        b_f=1.6,
        b_r=1.6,
        k_s=25e3,
        k_t=1e9,
        m_u=1.0,
    )
    f = np.sort(np.asarray(modal_frequencies(p)))[:3]
    heave = np.sqrt(4 * 25e3 / 2000.0) / (2 * np.pi)
    pitch = np.sqrt(4 * 25e3 * 1.4**2 / 3000.0) / (2 * np.pi)
    roll = np.sqrt(4 * 25e3 * 0.8**2 / 800.0) / (2 * np.pi)
    # the tyre in series softens each corner by k_s / k_t = 2.5e-5
    assert_allclose(f, np.sort([heave, pitch, roll]), rtol=2e-5)


def test_frequency_gradient_matches_central_differences():
    v = jnp.asarray(_default_vector())
    fun = jax.jit(
        lambda lv: jnp.sum(modal_frequencies(params_from_vector(jnp.exp(lv))) * jnp.arange(1, 8))
    )
    lv = jnp.log(v)
    g = np.asarray(jax.grad(fun)(lv))
    h = 1e-6
    fd = np.array([(fun(lv.at[i].add(h)) - fun(lv.at[i].add(-h))) / (2 * h) for i in range(13)])
    assert_allclose(g, fd, rtol=1e-5, atol=1e-8)


def test_default_set_is_the_calibration_optimum():
    """The stored SUV_DEFAULT is what calibrate() returns from the documented priors."""
    res = calibrate(steps=800)
    got = np.array([res.values[n] for n in CALIBRATED_NAMES])
    assert_allclose(got, _default_vector(), rtol=5e-5)
    assert np.max(np.abs(res.relative_errors)) < 1e-3
    g = jax.grad(calibration_loss)(jnp.log(jnp.asarray(_default_vector())))
    g0 = jax.grad(calibration_loss)(
        jnp.log(jnp.array([SUV_PRIORS[n].value for n in CALIBRATED_NAMES]))
    )
    assert float(jnp.linalg.norm(g)) < 1e-2 * float(jnp.linalg.norm(g0))
    text = report(res)
    assert "| heave | 1.15 |" in text and "posterior/prior" in text


def test_identifiability_names_undetermined_parameters():
    ident = identifiability(_default_vector())
    ratio = ident.posterior_ratio
    # seven frequencies, thirteen unknowns: a six-dimensional null space
    assert ident.null_directions.shape == (13, 6)
    # overall scale and geometry are set by the priors, not by the frequencies
    for name in ("m_s", "l_f", "l_r", "b_f", "b_r"):
        assert ratio[name] > 0.9, name
    # the front wheel rate is pinned by the frequencies
    assert ratio["k_s_front"] < 0.5


def test_calibration_rejects_bad_priors_and_targets():
    bad = dict(SUV_PRIORS)
    bad["m_s"] = Prior(1000.0, 0.05, 1500.0, 3000.0, "kg", "below its own bound")
    with pytest.raises(ParameterError, match="prior m_s"):
        calibrate(priors=bad, steps=1)
    with pytest.raises(ParameterError, match="7 positive"):
        calibrate(targets_hz=(1.0, 2.0), steps=1)
