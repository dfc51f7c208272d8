"""Timing of gradient-based tuning (a script, not a test; issue 12, Done-when 4).

Cases, each the median of ``--repeats`` steady calls after compilation:

* quarter car: the smooth sky-hook (eq. 4, width 1e-4 m^2/s^2), ISO 8608 class B at
  20 km/h, 20 s, 400 Hz control, 2 kHz RK4; RMS body acceleration and its gradient
  w.r.t. ``I_max`` (one closed loop forward and backward, or forward with one tangent)
  against one forward run;
* full vehicle: the smooth mixed rule (:class:`workbench.attitude.SmoothMixedController`)
  on Appendix D's 1-10 Hz white noise, 20 s, through
  :class:`design.tuning.ClosedLoopProblem` on one road: the smooth objective's value
  and gradient w.r.t. (rho, mu), by reverse and by forward mode, against its value
  alone;
* QP-MPC (:class:`design.mpc.WeightedQPMPC`, horizon 20, coil lag, the QP assembled
  in JAX from the weights), the same quarter car and road: RMS body acceleration and
  its gradient w.r.t. the log travel, tyre-load and force weights, by reverse and by
  forward mode, against one forward run;
* the Appendix D tuning of ``experiments/tuning_appendix_d.toml`` (Adam steps x tuning
  seeds) against the 11 x 11 grid on the same tuning seeds, wall time of each;
* checkpointing (``closed_loop(checkpoint_every=k)``): the full vehicle's reverse-mode
  gradient of RMS body acceleration w.r.t. (rho, mu) on one road, 20 s, plain and in
  checkpointed blocks of k periods: XLA's temporary memory of the compiled gradient
  (``memory_analysis``), its compile time and its run time.

Target: a gradient at most 4 times the forward cost.

Run: ``python benchmarks/bench_tuning.py [--repeats 5] [--skip-appendix-d] [--skip-mpc]
[--checkpoint 90,400]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

import workbench  # noqa: F401  (sets the XLA flags and 64-bit JAX first)
from design.tuning import adam_tune
from experiments.cli import parse_config
from experiments.registry import load_kinds
from experiments.tuning import build_tuning
from workbench.attitude import SmoothMixedController
from workbench.controllers import SmoothSkyHook
from workbench.damper import TABLE1_CORRECTED
from workbench.quarter_car import SECTION41_SWAPPED, QuarterCar
from workbench.roads import iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.simulate import closed_loop

ROOT = Path(__file__).resolve().parents[1]
TARGET_RATIO = 4.0


def _median(fn, repeats: int) -> float:
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return statistics.median(times)


def quarter_car(repeats: int) -> tuple[float, float, float]:
    params = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
    plant = QuarterCar()
    road = iso8608_white_noise(
        jax.random.PRNGKey(1), iso8608_gd("B"), kmh_to_ms(20.0), 20.0, 1.0 / 2000.0
    )

    def rms(i_max):
        ctrl = SmoothSkyHook(1e-4, 0.0, i_max)
        traj = closed_loop(plant, params, ctrl, road, duration_s=20.0)
        return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))

    fwd = jax.jit(rms)
    grad = jax.jit(jax.value_and_grad(rms))
    tangent = jax.jit(lambda x: jax.jvp(rms, (x,), (jnp.ones_like(x),)))
    x = jnp.asarray(2.0)
    for f in (fwd, grad, tangent):
        jax.block_until_ready(f(x))
    return tuple(_median(lambda f=f: f(x), repeats) for f in (fwd, grad, tangent))


def qp_mpc(repeats: int) -> tuple[float, float, float]:
    from design.mpc import weighted_qp_mpc
    from workbench.simulate import FullStateObserver

    params = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
    plant = QuarterCar()
    road = iso8608_white_noise(
        jax.random.PRNGKey(1), iso8608_gd("B"), kmh_to_ms(20.0), 20.0, 1.0 / 2000.0
    )
    weights = {"body_acc": 1.0, "suspension_travel": 1e4, "tyre_load": 1e-7}
    base = weighted_qp_mpc(plant, params, weights=weights, force_weight=1e-6, horizon=20)

    def rms(log_w):
        w = jnp.exp(log_w)
        ctrl = eqx.tree_at(
            lambda c: (c.w_suspension_travel, c.w_tyre_load, c.force_weight), base, tuple(w)
        )
        obs = FullStateObserver()
        traj = closed_loop(plant, params, ctrl, road, duration_s=20.0, observer=obs)
        return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))

    fwd = jax.jit(rms)
    grad = jax.jit(jax.value_and_grad(rms))
    jac = jax.jit(lambda x: (rms(x), jax.jacfwd(rms)(x)))
    x = jnp.log(jnp.asarray([1e4, 1e-7, 1e-6]))
    for f in (fwd, grad, jac):
        jax.block_until_ready(f(x))
    return tuple(_median(lambda f=f: f(x), repeats) for f in (fwd, grad, jac))


def full_vehicle(repeats: int):
    load_kinds()
    setup = build_tuning(*parse_config(ROOT / "experiments" / "tuning_appendix_d.toml"))
    prob = setup.problem
    one = prob.stack([jax.tree_util.tree_map(lambda v: v[0], setup.tuning_roads)])
    u = prob.space.to_u(setup.start)
    prob.smooth_values(u, 1.0, one)
    prob.value_and_grad(u, 1.0, one)
    fwd = dataclasses.replace(prob, gradient="forward")
    fwd.value_and_grad(u, 1.0, one)
    t_f = _median(lambda: prob.smooth_values(u, 1.0, one), repeats)
    t_g = _median(lambda: prob.value_and_grad(u, 1.0, one), repeats)
    t_gf = _median(lambda: fwd.value_and_grad(u, 1.0, one), repeats)
    return t_f, t_g, t_gf, setup


def appendix_d(setup) -> tuple[float, float, int, int]:
    prob = setup.problem
    cfg, _ = parse_config(ROOT / "experiments" / "tuning_appendix_d.toml")
    opt = cfg["optimiser"]
    t = time.perf_counter()
    res = adam_tune(
        prob,
        setup.start,
        setup.tuning_roads,
        steps=opt["steps"],
        learning_rate=opt["learning_rate"],
        scale_start=opt["scale_start"],
        scale_end=opt["scale_end"],
    )
    t_tune = time.perf_counter() - t
    g = np.linspace(0.0, 1.0, 11)
    pts = np.array([[r, m] for r in g for m in g])
    prob.exact_values(pts[0], setup.tuning_roads)  # compiled before timing
    n0 = prob.n_simulations
    t = time.perf_counter()
    prob.exact_grid(pts, setup.tuning_roads)
    t_grid = time.perf_counter() - t
    return t_tune, t_grid, res.n_simulations, prob.n_simulations - n0


def checkpointing(setup, blocks: list[int], repeats: int) -> list[tuple[int, float, float, float]]:
    """Per block length k (0: plain scan): temporary memory [bytes] of the compiled
    reverse-mode gradient, compile time and run time [s]. The road and the controller
    are arguments of the compiled function (as in ClosedLoopProblem), not constants."""
    prob = setup.problem
    road = jax.tree_util.tree_map(lambda v: v[0], setup.tuning_roads)

    def loss(x, road, ctrl, every):
        ctrl = SmoothMixedController.from_exact(prob.space.apply(ctrl, x), scale=1.0)
        traj = closed_loop(
            prob.plant,
            prob.params,
            ctrl,
            road,
            duration_s=prob.duration_s,
            control_rate_hz=prob.control_rate_hz,
            integration_rate_hz=prob.integration_rate_hz,
            checkpoint_every=every,
        )
        return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))

    x = jnp.asarray(setup.start)
    args = (x, road, prob.controller)
    out = []
    for every in [0, *blocks]:
        t = time.perf_counter()
        vg = eqx.filter_jit(lambda y, r, c, e=every: jax.value_and_grad(loss)(y, r, c, e))
        compiled = vg.lower(*args).compile()
        t_compile = time.perf_counter() - t
        jax.block_until_ready(compiled(*args))
        mem = compiled.compiled.memory_analysis()
        temp = float(getattr(mem, "temp_size_in_bytes", float("nan")))
        out.append((every, temp, t_compile, _median(lambda c=compiled: c(*args), repeats)))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-appendix-d", action="store_true")
    ap.add_argument("--skip-mpc", action="store_true")
    ap.add_argument(
        "--checkpoint",
        default="90,400",
        help="block lengths k to time beside the plain scan (comma-separated; '' skips)",
    )
    args = ap.parse_args()
    print(
        f"{platform.processor() or platform.machine()}, {os.cpu_count()} cores, load "
        f"{os.getloadavg()[0]:.1f}, jax {jax.__version__}, float64"
    )
    f, g, gf = quarter_car(args.repeats)
    print(
        f"quarter car, 20 s: forward {1e3 * f:.1f} ms, value and gradient by reverse mode "
        f"{1e3 * g:.1f} ms, ratio {g / f:.2f}; by forward mode {1e3 * gf:.1f} ms, ratio "
        f"{gf / f:.2f} (target <= {TARGET_RATIO:g})"
    )
    if not args.skip_mpc:
        f, g, gf = qp_mpc(args.repeats)
        print(
            f"QP-MPC (horizon 20), quarter car, 20 s: forward {1e3 * f:.1f} ms, value and "
            f"gradient in 3 weights by reverse mode {1e3 * g:.1f} ms, ratio {g / f:.2f}; by "
            f"forward mode {1e3 * gf:.1f} ms, ratio {gf / f:.2f} (target <= {TARGET_RATIO:g})"
        )
    f, g, gf, setup = full_vehicle(args.repeats)
    print(
        f"full vehicle, 20 s, one road: forward {1e3 * f:.1f} ms, value and gradient "
        f"(rho, mu) by reverse mode {1e3 * g:.1f} ms, ratio {g / f:.2f}; by forward mode "
        f"{1e3 * gf:.1f} ms, ratio {gf / f:.2f} (target <= {TARGET_RATIO:g})"
    )
    if not args.skip_appendix_d:
        t_tune, t_grid, n_tune, n_grid = appendix_d(setup)
        print(
            f"Appendix D: Adam {t_tune:.1f} s for {n_tune} gradient runs; the 11 x 11 grid on "
            f"the same seeds {t_grid:.1f} s for {n_grid} forward runs"
        )
    blocks = [int(v) for v in args.checkpoint.split(",") if v.strip()]
    if blocks:
        rows = checkpointing(setup, blocks, args.repeats)
        base = rows[0]
        for every, temp, t_c, t_r in rows:
            what = "plain scan" if every == 0 else f"checkpointed blocks of {every} periods"
            print(
                f"reverse mode, full vehicle, 20 s, {what}: temporary memory {temp / 1e6:.1f} MB "
                f"({temp / base[1]:.2f} of plain), compile {t_c:.1f} s, gradient "
                f"{1e3 * t_r:.0f} ms ({t_r / base[3]:.2f} of plain)"
            )


if __name__ == "__main__":
    main()
