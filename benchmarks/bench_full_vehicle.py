"""Timing of the full-vehicle closed loop (sensors + the paper's estimator + combined rule).

Prints three numbers:

1. one 20-s closed loop after JIT (median wall time of repeated calls);
2. 256 runs batched with ``vmap`` (different noise draws and rho values);
3. the same loop with the plant integrated by ``scipy.integrate.solve_ivp`` (RK45,
   rtol 1e-6) between control instants, sensors, estimator and controller in numpy,
   and the ratio of its time to (1). Both loops use the same noise draws; their RMS
   body accelerations are printed side by side as a consistency check.

Run ``python benchmarks/bench_full_vehicle.py [--ivp-duration 20]`` from the repository root.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import jax

jax.config.update("jax_enable_x64", True)

import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402
import scipy.integrate  # noqa: E402
import scipy.signal  # noqa: E402

from estimation.baseline import (  # noqa: E402
    PaperEstimator,
    SensorObserver,
    band_integrator_coefficients,
)
from workbench.attitude import MixedController  # noqa: E402
from workbench.full_vehicle import SECTION22_LINEAR, SUV_DEFAULT, FullVehicle  # noqa: E402
from workbench.sensors import (  # noqa: E402
    N_CHANNELS,
    SensorSpec,
    digital_butterworth,
)
from workbench.simulate import closed_loop  # noqa: E402
from workbench.tracks import four_wheel_road, make_track  # noqa: E402

DURATION = 20.0


def setup():
    params = SUV_DEFAULT.with_damper(SECTION22_LINEAR)
    road = four_wheel_road(
        make_track("random_mix"), float(params.wheelbase), 7.0, DURATION, 5e-4, seed=1
    )
    ctrl = MixedController.for_vehicle(params)
    return params, road, ctrl


def time_single(params, road, ctrl, repeats: int):
    plant = FullVehicle.for_params(params, signal_set="metrics")
    obs = SensorObserver(SensorSpec(), PaperEstimator())

    @jax.jit
    def run(key):
        return closed_loop(
            plant, params, ctrl, road, duration_s=DURATION, observer=obs, key=key
        ).signals["body_acc"]

    t0 = time.perf_counter()
    out = jax.block_until_ready(run(jax.random.PRNGKey(0)))
    compile_s = time.perf_counter() - t0
    walls, cpus = [], []
    for i in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        jax.block_until_ready(run(jax.random.PRNGKey(i)))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return compile_s, statistics.median(walls), min(walls), statistics.median(cpus), np.asarray(out)


def time_batch(params, road, ctrl, n: int, repeats: int = 3):
    plant = FullVehicle.for_params(params, signal_set="body_acc")
    obs = SensorObserver(SensorSpec(), PaperEstimator())
    rhos = jnp.linspace(0.5, 1.0, n)
    keys = jax.random.split(jax.random.PRNGKey(1), n)

    @jax.jit
    def run(rhos, keys):
        def one(rho, key):
            c = MixedController(
                ctrl.geometry,
                rho=rho,
                mu=ctrl.mu,
                theta_threshold=ctrl.theta_threshold,
                phi_threshold=ctrl.phi_threshold,
            )
            sig = closed_loop(
                plant, params, c, road, duration_s=DURATION, observer=obs, key=key
            ).signals["body_acc"]
            return jnp.sqrt(jnp.mean(sig**2))

        return jax.vmap(one)(rhos, keys)

    t0 = time.perf_counter()
    jax.block_until_ready(run(rhos, keys))
    compile_s = time.perf_counter() - t0
    walls, cpus = [], []
    for _ in range(repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        out = jax.block_until_ready(run(rhos, keys))
        walls.append(time.perf_counter() - t0)
        cpus.append(time.process_time() - c0)
    return compile_s, statistics.median(walls), statistics.median(cpus), np.asarray(out)


class NumpyLoop:
    """The same loop in numpy: plant rhs, sensors, estimator, mixed rule; solve_ivp plant."""

    def __init__(self, params, road, ctrl, noise):
        p = params
        self.ms, self.iy, self.ix = float(p.m_s), float(p.i_yy), float(p.i_xx)
        self.a, self.b = np.asarray(p.pitch_levers), np.asarray(p.roll_levers)
        self.ks, self.kt, self.mu = np.asarray(p.k_s), np.asarray(p.k_t), np.asarray(p.m_u)
        self.preload = np.asarray(p.tyre_preload)
        d = p.damper
        self.c0, self.c1, self.tau = float(d.c0), float(d.c1), float(d.tau_coil)
        self.i_lo, self.i_hi = float(d.i_min), float(d.i_max)
        self.road_v, self.road_dt = np.asarray(road.values), float(road.dt)
        self.rho, self.mu_mix = float(ctrl.rho), float(ctrl.mu)
        self.th_thr, self.ph_thr = float(ctrl.theta_threshold), float(ctrl.phi_threshold)
        spec = SensorSpec()
        self.std = np.r_[
            np.full(8, spec.acc_noise_std),
            spec.imu_acc_noise_std,
            spec.angle_noise_std,
            spec.angle_noise_std,
        ]
        self.noise = noise
        self.lp = digital_butterworth(2, 100.0, 400.0)
        self.bi = band_integrator_coefficients(0.1, 400.0)
        g = np.stack([np.ones(4), self.a, self.b], axis=1)
        self.pinv = np.linalg.pinv(g)

    def road(self, t):
        s = t / self.road_dt
        i = int(np.clip(np.floor(s), 0, self.road_v.shape[0] - 2))
        w = min(max(s - i, 0.0), 1.0)
        return self.road_v[i] + (self.road_v[i + 1] - self.road_v[i]) * w

    def rhs(self, t, x, u):
        zs = x[0] + self.a * x[1] + self.b * x[2]
        vs = x[7] + self.a * x[8] + self.b * x[9]
        defl, vrel = zs - x[3:7], vs - x[10:14]
        cur = x[18:22]
        fd = (self.c1 * cur + self.c0) * vrel
        fb = -self.ks * defl - fd
        ft = np.maximum(self.kt * (self.road(t) - x[3:7]), -self.preload)
        acc = [fb.sum() / self.ms, (self.a * fb).sum() / self.iy, (self.b * fb).sum() / self.ix]
        accw = (ft - fb) / self.mu
        idot = (np.clip(u, self.i_lo, self.i_hi) - cur) / self.tau
        return np.concatenate([x[7:14], acc, accw, np.zeros(4), idot])

    def run(self, duration):
        dt = 1 / 400
        n = round(duration / dt)
        x = np.zeros(22)
        u = np.zeros(4)
        zl = np.zeros((2, N_CHANNELS))
        zi = np.zeros((2, 7))
        body = np.empty(n)

        def iir(b, a, z, v):
            y = b[0] * v + z[0]
            z = np.stack([z[1] + b[1] * v - a[1] * y, b[2] * v - a[2] * y])
            return z, y

        for k in range(n):
            t = k * dt
            xd = self.rhs(t, x, u)
            body[k] = xd[7]
            a_s = xd[7] + self.a * xd[8] + self.b * xd[9]
            raw = np.r_[a_s, xd[10:14], xd[7], x[1], x[2]] + self.std * self.noise[k]
            zl, y = iir(*self.lp, zl, raw)
            bod = self.pinv @ y[:4]
            zi, vel = iir(*self.bi, zi, np.r_[y[8], bod[1], bod[2], y[4:8]])
            v_s = vel[0] + self.a * vel[1] + self.b * vel[2]
            v_rel = v_s - vel[3:7]
            th, ph = y[9], y[10]
            vertical = v_s * v_rel >= 0
            p_, r_ = self.a * th, self.b * ph
            comp = (
                ((p_ < 0) & (r_ < 0))
                | ((p_ < 0) & (r_ >= 0) & (abs(p_) >= abs(r_)))
                | ((p_ >= 0) & (r_ < 0) & (abs(p_) < abs(r_)))
            )
            att = np.where(comp, v_rel < 0, v_rel >= 0)
            active = abs(th) > self.th_thr or abs(ph) > self.ph_thr
            both = np.where(vertical, 3.0, 0.0)
            split = np.where(vertical, self.rho * 3.0, self.mu_mix * 3.0)
            u = np.where(active, np.where(vertical == att, both, split), both)
            sol = scipy.integrate.solve_ivp(
                self.rhs, (t, t + dt), x, args=(u,), rtol=1e-6, atol=1e-9, method="RK45"
            )
            x = sol.y[:, -1]
        return body


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--batch", type=int, default=256)
    ap.add_argument("--batch-repeats", type=int, default=3)
    ap.add_argument("--ivp-duration", type=float, default=DURATION)
    args = ap.parse_args()
    params, road, ctrl = setup()
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    print(
        f"[bench] {platform.processor() or platform.machine()}, {os.cpu_count()} cores "
        f"(load average {load:.1f}), jax {jax.__version__}, backend {jax.default_backend()}, "
        "float64"
    )
    print(
        "[bench] full vehicle 7-DOF + 4 MR dampers, 400 Hz sensors/control, 2 kHz RK4, "
        "random_mix track, combined controller, paper estimator"
    )
    c1, med, best, cpu, acc_jax = time_single(params, road, ctrl, args.repeats)
    print(
        f"single 20-s loop: compile {c1:.2f} s; run median {1e3 * med:.1f} ms wall "
        f"(best {1e3 * best:.1f} ms, CPU {1e3 * cpu:.1f} ms) [target <= 50 ms]"
    )
    c2, tb, tcpu, _ = time_batch(params, road, ctrl, args.batch, args.batch_repeats)
    print(
        f"{args.batch} vmapped 20-s loops: compile {c2:.2f} s; run median of "
        f"{args.batch_repeats} {tb:.2f} s wall, "
        f"{tcpu:.2f} s CPU ({1e3 * tb / args.batch:.1f} ms per run) [target <= 10 s]"
    )
    # the same draws as SensorObserver.with_noise
    noise = np.asarray(
        SensorObserver()
        .with_noise(jax.random.fold_in(jax.random.PRNGKey(0), 0x5E45), round(DURATION * 400))
        .noise
    )
    loop = NumpyLoop(params, road, ctrl, noise)
    t0 = time.perf_counter()
    acc_ivp = loop.run(args.ivp_duration)
    t_ivp = time.perf_counter() - t0
    scale = DURATION / args.ivp_duration
    n = len(acc_ivp)
    rms = lambda v: float(np.sqrt(np.mean(v**2)))  # noqa: E731
    print(
        f"solve_ivp loop ({args.ivp_duration:g} s simulated): {t_ivp:.2f} s"
        f"{f' (x{scale:.1f} for 20 s)' if scale != 1 else ''}; ratio solve_ivp / JAX = "
        f"{t_ivp * scale / med:.0f}"
    )
    print(
        f"consistency: RMS body acc JAX {rms(acc_jax[:n]):.5f} m/s^2, solve_ivp "
        f"{rms(acc_ivp):.5f} m/s^2"
    )


if __name__ == "__main__":
    main()
