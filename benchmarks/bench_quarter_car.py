"""Timing of the quarter-car closed loop (a script, not a test).

Case: sky-hook (eq. 4), ISO 8608 class B road at 20 km/h sampled at 2 kHz, 20 s,
400 Hz control with zero-order hold, 5 RK4 substeps per period (2 kHz), Table 1
damper with the corrected sign of A, section 4.1 masses with k_s and k_t swapped.

Measured in one process, each fast case as the median of repeats after
``block_until_ready``:

* the JIT compile time (first call minus a steady call),
* one 20 s loop through ``simulate`` (with its divergence check) and through a
  bare ``jax.jit(closed_loop)``,
* a batch of 1024 runs on different road seeds returning each run's RMS body
  acceleration, as one ``jax.vmap`` over all runs (the target) and, for comparison,
  as ``jax.lax.map`` over chunks of 32 vmapped runs (each chunk a one-kernel loop),
* the same closed loop with ``scipy.integrate.solve_ivp``: numpy right-hand side,
  the current held per control period, one RK45 solve per period
  (rtol 1e-6, atol 1e-9), restarted from the state at the end of the last one.

Run: ``python benchmarks/bench_quarter_car.py [--batch 1024] [--repeats 20]``.
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np
import scipy.integrate

import workbench._xla_flags  # noqa: F401  (before any JAX computation: sets the XLA flag)
from workbench._xla_flags import small_loop_flag_status
from workbench.controllers import SkyHook
from workbench.damper import TABLE1_CORRECTED
from workbench.quarter_car import SECTION41_SWAPPED, QuarterCar
from workbench.roads import iso8608_gd, iso8608_white_noise, kmh_to_ms
from workbench.simulate import closed_loop, simulate

jax.config.update("jax_enable_x64", True)

DURATION = 20.0  # s
DT_CONTROL = 1.0 / 400.0  # s
N_SUBSTEPS = 5
DT_ROAD = 1.0 / 2000.0  # s
SPEED = kmh_to_ms(20.0)
PARAMS = SECTION41_SWAPPED.replace(damper=TABLE1_CORRECTED)
PLANT = QuarterCar()
CONTROLLER = SkyHook()
N_STEPS = round(DURATION / DT_CONTROL)
# At rest at the level reference, as the solve_ivp reference starts.
X0 = PLANT.initial_state(PARAMS)
TARGETS = {"single_ms": 10.0, "compile_s": 5.0, "batch_s": 5.0, "speedup": 300.0}


def _road(key):
    return iso8608_white_noise(key, iso8608_gd("B"), SPEED, DURATION, DT_ROAD)


def _timed(fn, repeats: int) -> tuple[float, float]:
    """Median and minimum wall time [s] of ``fn()`` (results blocked on)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times)


def _rms_body_acc(road):
    traj = closed_loop(PLANT, PARAMS, CONTROLLER, road, duration_s=DURATION, x0=X0)
    return jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2))


class NumpyQuarterCar:
    """The quarter car of :mod:`workbench.quarter_car` in plain numpy, for solve_ivp."""

    def __init__(self, params, road_values: np.ndarray, road_dt: float):
        d = params.damper
        self.p = {
            k: float(getattr(d, k))
            for k in (
                "c0",
                "c1",
                "k0",
                "k1",
                "alpha",
                "gamma",
                "zeta",
                "A",
                "n",
                "i_min",
                "i_max",
                "tau_coil",
            )
        }
        self.m_s, self.m_u = float(params.m_s), float(params.m_u)
        self.k_s, self.k_t = float(params.k_s), float(params.k_t)
        self.lam, self.cos_beta = float(params.lam), math.cos(float(params.beta))
        self.road_t = np.arange(road_values.shape[0]) * road_dt
        self.road_values = road_values

    def rhs(self, t, x, u):
        p = self.p
        z_s, z_u, v_s, v_u, z_bw, i_coil = x
        v = v_s - v_u
        f_damper = (p["c1"] * i_coil + p["c0"]) * v + (p["k1"] * i_coil + p["k0"]) * (z_s - z_u)
        f_damper += p["alpha"] * z_bw
        f_d = (self.k_s * (z_u - z_s) - f_damper) / self.cos_beta
        road = np.interp(t, self.road_t, self.road_values)
        a_s = self.lam * f_d / self.m_s
        a_u = (-self.lam * f_d + self.k_t * (road - z_u)) / self.m_u
        az = abs(z_bw) ** p["n"]
        zdot = -p["gamma"] * abs(v) * math.copysign(az, z_bw) - p["zeta"] * v * az + p["A"] * v
        idot = (min(max(u, p["i_min"]), p["i_max"]) - i_coil) / p["tau_coil"]
        return [v_s, v_u, a_s, a_u, zdot, idot]

    def run(self) -> np.ndarray:
        """Sky-hook at 400 Hz, current held per period, one RK45 solve per period."""
        x = np.zeros(6)
        x[5] = self.p["i_min"]
        states = np.empty((N_STEPS, 6))
        i_max, i_min = float(CONTROLLER.i_max), float(CONTROLLER.i_min)
        for k in range(N_STEPS):
            states[k] = x
            u = i_max if x[2] * (x[2] - x[3]) >= 0.0 else i_min  # eq. (4)
            t0 = k * DT_CONTROL
            sol = scipy.integrate.solve_ivp(
                self.rhs,
                (t0, t0 + DT_CONTROL),
                x,
                method="RK45",
                args=(u,),
                rtol=1e-6,
                atol=1e-9,
            )
            x = sol.y[:, -1]
        return states

    def body_acc(self, states: np.ndarray) -> np.ndarray:
        t = np.arange(states.shape[0]) * DT_CONTROL
        # u only changes idot, not the body acceleration
        return np.array([self.rhs(ti, xi, 0.0)[2] for ti, xi in zip(t, states, strict=True)])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batch", type=int, default=1024, help="runs in the batched case")
    ap.add_argument("--chunk", type=int, default=32, help="runs per vmapped chunk (lax.map)")
    ap.add_argument("--repeats", type=int, default=20, help="repeats of the single run")
    ap.add_argument("--batch-repeats", type=int, default=3)
    ap.add_argument("--skip-scipy", action="store_true")
    args = ap.parse_args()

    print(
        f"# quarter-car benchmark: {platform.processor() or platform.machine()}, "
        f"{os.cpu_count()} CPUs, load average {os.getloadavg()[0]:.2f}"
    )
    print(
        f"# jax {jax.__version__} on {jax.devices()[0].platform}; XLA small-loop threshold "
        f"{small_loop_flag_status()}"
    )

    road = _road(jax.random.PRNGKey(0))
    jax.block_until_ready(road.values)

    # 1. compile: first call = trace + compile + run; compile = first - steady
    t0 = time.perf_counter()
    traj = jax.block_until_ready(simulate(PLANT, PARAMS, CONTROLLER, road, DURATION, x0=X0))
    first = time.perf_counter() - t0
    bare = jax.jit(lambda p, r: closed_loop(PLANT, p, CONTROLLER, r, duration_s=DURATION, x0=X0))
    jax.block_until_ready(bare(PARAMS, road))
    # Interleaved, so that a change of machine load hits both alike.
    sims, bares = [], []
    for _ in range(args.repeats):
        sims.append(
            _timed(lambda: simulate(PLANT, PARAMS, CONTROLLER, road, DURATION, x0=X0), 1)[0]
        )
        bares.append(_timed(lambda: bare(PARAMS, road), 1)[0])
    sim_med, sim_min = statistics.median(sims), min(sims)
    bare_med, bare_min = statistics.median(bares), min(bares)
    compile_s = first - sim_med
    rms_jax = float(jnp.sqrt(jnp.mean(traj.signals["body_acc"] ** 2)))

    # 2. batch over road seeds
    keys = jax.random.split(jax.random.PRNGKey(1), args.batch)
    roads = jax.block_until_ready(jax.vmap(_road)(keys))
    chunked = jax.jit(lambda rr: jax.lax.map(_rms_body_acc, rr, batch_size=args.chunk))
    t0 = time.perf_counter()
    rms_chunked = np.asarray(jax.block_until_ready(chunked(roads)))
    chunk_first = time.perf_counter() - t0
    chunk_med, chunk_min = _timed(lambda: chunked(roads), args.batch_repeats)
    vmapped = jax.jit(jax.vmap(_rms_body_acc))
    t0 = time.perf_counter()
    rms_vmapped = np.asarray(jax.block_until_ready(vmapped(roads)))
    vmap_first = time.perf_counter() - t0
    vmap_med, vmap_min = _timed(lambda: vmapped(roads), args.batch_repeats)
    batch_agree = float(np.max(np.abs(rms_chunked - rms_vmapped) / rms_vmapped))

    # 3. scipy solve_ivp, same loop
    if not args.skip_scipy:
        ref = NumpyQuarterCar(PARAMS, np.asarray(road.values), road.dt)
        t0 = time.perf_counter()
        states = ref.run()
        scipy_s = time.perf_counter() - t0
        rms_scipy = float(np.sqrt(np.mean(ref.body_acc(states) ** 2)))
    else:
        scipy_s, rms_scipy = math.nan, math.nan

    rows = [
        (
            "JIT compile (first call - steady call)",
            f"{compile_s:.2f} s",
            f"<= {TARGETS['compile_s']:.0f} s",
            compile_s <= TARGETS["compile_s"],
        ),
        (
            "one 20 s loop, simulate() (median)",
            f"{1e3 * sim_med:.2f} ms",
            f"<= {TARGETS['single_ms']:.0f} ms",
            1e3 * sim_med <= TARGETS["single_ms"],
        ),
        ("  (min)", f"{1e3 * sim_min:.2f} ms", "", None),
        ("one 20 s loop, jit(closed_loop) (median)", f"{1e3 * bare_med:.2f} ms", "", None),
        ("  (min)", f"{1e3 * bare_min:.2f} ms", "", None),
        (
            "simulate() / jit(closed_loop) (medians)",
            f"{sim_med / bare_med:.2f}x",
            "<= 1.2x",
            sim_med / bare_med <= 1.2,
        ),
        (
            f"{args.batch} runs, jax.vmap (median)",
            f"{vmap_med:.2f} s",
            f"<= {TARGETS['batch_s']:.0f} s",
            vmap_med <= TARGETS["batch_s"],
        ),
        ("  (min)", f"{vmap_min:.2f} s", "", None),
        ("  per run", f"{1e3 * vmap_med / args.batch:.2f} ms", "", None),
        ("  first call (compile + run)", f"{vmap_first:.2f} s", "", None),
        (
            f"{args.batch} runs, lax.map of vmap x{args.chunk} (median)",
            f"{chunk_med:.2f} s",
            "",
            None,
        ),
        ("  (min)", f"{chunk_min:.2f} s", "", None),
        ("  first call (compile + run)", f"{chunk_first:.2f} s", "", None),
        ("scipy solve_ivp RK45 per period (1 run)", f"{scipy_s:.2f} s", "", None),
        (
            "speed-up solve_ivp / simulate()",
            f"{scipy_s / sim_med:.0f}x",
            f">= {TARGETS['speedup']:.0f}x",
            scipy_s / sim_med >= TARGETS["speedup"],
        ),
        (
            "speed-up solve_ivp / vmapped per run",
            f"{scipy_s / (vmap_med / args.batch):.0f}x",
            "",
            None,
        ),
    ]
    print()
    print(f"| {'case':48s} | {'measured':>10s} | {'target':>9s} | {'':4s} |")
    print(f"|{'-' * 50}|{'-' * 12}|{'-' * 11}|{'-' * 6}|")
    for name, value, target, ok in rows:
        flag = "" if ok is None else ("PASS" if ok else "FAIL")
        print(f"| {name:48s} | {value:>10s} | {target:>9s} | {flag:4s} |")
    print()
    print(
        f"RMS body acceleration: jax {rms_jax:.5f} m/s^2, solve_ivp {rms_scipy:.5f} m/s^2 "
        f"(relative difference {abs(rms_jax - rms_scipy) / rms_jax:.1e}); "
        f"batched variants agree to {batch_agree:.1e}"
    )
    print(f"load average after the run: {os.getloadavg()[0]:.2f}")


if __name__ == "__main__":
    main()
