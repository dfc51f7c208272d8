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
* the Appendix D tuning of ``experiments/tuning_appendix_d.toml`` (Adam steps x tuning
  seeds) against the 11 x 11 grid on the same tuning seeds, wall time of each.

Target: a gradient at most 4 times the forward cost.

Run: ``python benchmarks/bench_tuning.py [--repeats 5] [--skip-appendix-d]``.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import statistics
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import workbench  # noqa: F401  (sets the XLA flags and 64-bit JAX first)
from design.tuning import adam_tune
from experiments.cli import parse_config
from experiments.registry import load_kinds
from experiments.tuning import build_tuning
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


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-appendix-d", action="store_true")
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


if __name__ == "__main__":
    main()
