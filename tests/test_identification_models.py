"""Identification models against independent integrators, closed forms and third-party data."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.integrate
import scipy.signal

from identification.data import DataError, Dataset, load_boucwen_test, load_dyke
from identification.metrics import fit_percent, rmse
from identification.models import (
    SPENCER_1997,
    BoucWenOscillator,
    HyperbolicTangent,
    PaperBoucWen,
    SpencerBoucWen,
    make_model,
)
from tests.conftest import assert_allclose
from workbench.damper import TABLE1_CORRECTED, sinusoid_loop


def _signed_pow_np(z, n):
    a = abs(z)
    return (a**n, np.sign(z) * a**n)


def test_paper_model_matches_workbench_sinusoid_loop():
    # workbench.damper.sinusoid_loop integrates eq. (1) with the analytic velocity;
    # the identification model interpolates the sampled velocity: same loop.
    a, f, cur = 0.03, 4.0, 2.0
    ref = sinusoid_loop(TABLE1_CORRECTED, a, f, cur, n_cycles=3, samples_per_cycle=2000)
    fs = 2000 * f
    t = np.arange(3 * 2000 + 1) / fs
    w = 2 * np.pi * f
    ds = Dataset(t=t, x=a * np.sin(w * t), v=a * w * np.cos(w * t), current=np.full(t.size, cur))
    model = PaperBoucWen(substeps=2)
    force = model.predict(model.defaults(), ds)
    peak = np.max(np.abs(np.asarray(ref.force)))
    # Linear interpolation of v at 2000 samples per cycle: O(h^2) ~ 2e-6 of the peak.
    assert_allclose(force[-2001:], np.asarray(ref.force), atol=1e-5 * peak)


def test_paper_model_matches_scipy_solve_ivp_non_integer_n():
    values = PaperBoucWen().defaults() | {"n": 1.5, "gamma": 3000.0, "zeta": -500.0, "A": 60.0}
    fs, dur = 5000.0, 0.5
    t = np.arange(int(dur * fs) + 1) / fs

    def xv(tt):
        x = 0.02 * np.sin(2 * np.pi * 3 * tt) + 0.005 * np.sin(2 * np.pi * 11 * tt + 1.0)
        v = 0.02 * 2 * np.pi * 3 * np.cos(2 * np.pi * 3 * tt) + 0.005 * 2 * np.pi * 11 * np.cos(
            2 * np.pi * 11 * tt + 1.0
        )
        return x, v

    def rhs(tt, z):
        _, v = xv(tt)
        an, sn = _signed_pow_np(z[0], values["n"])
        return [-values["gamma"] * abs(v) * sn - values["zeta"] * v * an + values["A"] * v]

    sol = scipy.integrate.solve_ivp(
        rhs, (0, dur), [0.0], t_eval=t, rtol=1e-11, atol=1e-13, method="DOP853"
    )
    x, v = xv(t)
    cur = 1.5
    f_ref = (values["c1"] * cur + values["c0"]) * v + (values["k1"] * cur + values["k0"]) * x
    f_ref = f_ref + values["alpha"] * sol.y[0]
    ds = Dataset(t=t, x=x, v=v, current=np.full(t.size, cur))
    f = PaperBoucWen(substeps=4).predict(values, ds)
    assert_allclose(f, f_ref, atol=2e-5 * np.max(np.abs(f_ref)))


def test_spencer_matches_scipy_solve_ivp_with_voltage_step():
    p = SPENCER_1997
    fs, dur = 20000.0, 0.3
    t = np.arange(int(dur * fs) + 1) / fs
    k_switch = t.size // 2
    cmd = np.where(np.arange(t.size) < k_switch, 1.0, 2.0)

    def xv(tt):
        return 0.01 * np.sin(2 * np.pi * 5 * tt), 0.01 * 2 * np.pi * 5 * np.cos(2 * np.pi * 5 * tt)

    def rhs_for(c):
        def rhs(tt, s):
            x, v = xv(tt)
            y, z, u = s
            alpha = p.alpha_a + p.alpha_b * u
            c0, c1 = p.c0a + p.c0b * u, p.c1a + p.c1b * u
            yd = (alpha * z + c0 * v + p.k0 * (x - y)) / (c0 + c1)
            w = v - yd
            an, sn = _signed_pow_np(z, p.n)
            zd = -p.gamma * abs(w) * sn - p.beta * w * an + p.A * w
            return [yd, zd, -p.eta * (u - c)]

        return rhs

    ts = t[k_switch]
    opts = {"rtol": 1e-10, "atol": 1e-13, "method": "DOP853"}
    s1 = scipy.integrate.solve_ivp(
        rhs_for(1.0), (0, ts), [0.0, 0.0, 1.0], t_eval=t[: k_switch + 1], **opts
    )
    s2 = scipy.integrate.solve_ivp(
        rhs_for(2.0), (ts, t[-1]), s1.y[:, -1], t_eval=t[k_switch:], **opts
    )
    states = np.concatenate([s1.y[:, :-1], s2.y], axis=1)
    x, v = xv(t)
    y, z, u = states
    alpha = p.alpha_a + p.alpha_b * u
    c0, c1 = p.c0a + p.c0b * u, p.c1a + p.c1b * u
    yd = (alpha * z + c0 * v + p.k0 * (x - y)) / (c0 + c1)
    f_ref = c1 * yd + p.k1 * (x - p.x0)
    ds = Dataset(t=t, x=x, v=v, voltage=cmd)
    model = SpencerBoucWen(substeps=4)
    f = model.predict(model.defaults(), ds)
    assert_allclose(f, f_ref, atol=2e-4 * np.max(np.abs(f_ref)))


def test_boucwen_oscillator_linear_limit_matches_lsim():
    # alpha = 0 keeps z = 0: m y'' + c y' + k y = u, which scipy's lsim solves exactly for a
    # piecewise-linear input (the "linear" upsampling).
    values = BoucWenOscillator().defaults() | {"alpha": 0.0}
    fs, n = 750.0, 1500
    rng = np.random.default_rng(3)
    u = scipy.signal.lfilter([0.2], [1, -0.8], rng.standard_normal(n)) * 50
    t = np.arange(n) / fs
    sys = scipy.signal.lti([1.0], [values["m"], values["c"], values["k"]])
    _, y_ref, _ = scipy.signal.lsim(sys, u, t, interp=True)
    model = BoucWenOscillator(upsample=5, interpolation="linear")
    y = model.predict(values, Dataset(t=t, force=u, fs=fs))
    # RK4 at 3.75 kHz on the 35.6 Hz mode: local error ~ (w h)^5 / 120, global ~1e-5.
    assert_allclose(y, y_ref, atol=1e-4 * np.max(np.abs(y_ref)))


def test_boucwen_oscillator_true_parameters_on_benchmark_test(shared_data):
    # Data README: RK4 at 15 kHz with the true parameters gives 2.3e-7 m on the multisine
    # test (steady state) against the official Newmark simulator. (The sweep, 2.6e-6 m, is
    # checked by experiments/identify_boucwen_benchmark.toml: 3e6 RK4 steps.)
    folder = shared_data / "boucwen_benchmark"
    model = BoucWenOscillator()
    ms = load_boucwen_test(folder, "multisine")
    u = np.tile(ms.force, 3)
    y = model.predict(model.defaults(), Dataset(t=np.arange(u.size) / 750.0, force=u, fs=750.0))
    assert rmse(ms.x, y[-ms.n :]) < 2.5e-7


def test_spencer_published_parameters_on_dyke_files(shared_data):
    # Issue's independent check: Spencer's published parameters give about 76 % fit on the
    # estimation file and about 52 % on the validation file.
    model = SpencerBoucWen(substeps=8)
    folder = shared_data / "mr_damper_dyke"
    est = load_dyke(folder / "dyke_ranran_50_converted.npz")
    val = load_dyke(folder / "dyke_ransim_u_converted.npz")
    fe = fit_percent(est.force, model.predict(model.defaults(), est))
    fv = fit_percent(val.force, model.predict(model.defaults(), val))
    assert 75.5 < fe < 77.5
    assert 50.5 < fv < 53.0


def test_tanh_model_closed_form():
    model = HyperbolicTangent()
    vals = model.defaults() | {"delta": 0.3, "f0": 12.0}
    t = np.arange(200) / 1000.0
    x = 0.01 * np.sin(2 * np.pi * 4 * t)
    v = 0.01 * 2 * np.pi * 4 * np.cos(2 * np.pi * 4 * t)
    cur = np.full(t.size, 2.0)
    f = model.predict(vals, Dataset(t=t, x=x, v=v, current=cur))
    z = np.tanh(vals["beta"] * v + vals["delta"] * np.sign(x))
    ref = (
        (vals["c0"] + 2 * vals["c1"]) * v
        + (vals["k0"] + 2 * vals["k1"]) * x
        + (vals["alpha0"] + 2 * vals["alpha1"]) * z
        + vals["f0"]
    )
    assert_allclose(f, ref, rtol=1e-12)


def test_model_options_validated():
    with pytest.raises(DataError, match=r"model 'nope' is not known"):
        make_model("nope")
    with pytest.raises(DataError, match=r"command = 'x'"):
        SpencerBoucWen(command="x")
    with pytest.raises(DataError, match=r"interpolation = 'cubic'"):
        BoucWenOscillator(interpolation="cubic")
    assert make_model("spencer", substeps=3).substeps == 3
