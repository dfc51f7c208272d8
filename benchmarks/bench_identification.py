"""Timing of the identification fits, against scipy ``least_squares`` with FD Jacobians.

Run from the repository root::

    python benchmarks/bench_identification.py [--skip-benchmark] [--skip-scipy]

Problems (the same as the experiment configs):

1. the section 2.2 synthetic fit: 8 loops (4.0 and 5.5 Hz x 0-3 A, 10 cycles at
   10 kHz, 1 % force noise), paper Bouc-Wen, 7 free parameters, start 50 % off;
2. the Bouc-Wen benchmark: 40960 estimation samples, RK4 at 15 kHz, 7 free
   parameters, start 50 % off.

Each is solved by our Levenberg-Marquardt (forward-mode JAX Jacobians through the
simulator; the time includes JIT compilation, shown separately) and by
``scipy.optimize.least_squares`` (``trf``, 2-point finite-difference Jacobian) on
the same jitted residual in the same unconstrained coordinates from the same start.
Targets: synthetic <= 30 s, benchmark <= 120 s on 2 cores.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import jax

jax.config.update("jax_enable_x64", True)

import numpy as np  # noqa: E402
import scipy.optimize  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from identification.data import load_boucwen_estimation  # noqa: E402
from identification.fit import FitProblem, levenberg_marquardt  # noqa: E402
from identification.models import BoucWenOscillator, PaperBoucWen  # noqa: E402
from identification.params import ParameterSpace  # noqa: E402
from identification.protocol import RigProtocol, generate_rig_data  # noqa: E402


def _start(truth: dict, free: list[str], pct: float = 50.0) -> dict:
    init = dict(truth)
    for i, k in enumerate(free):
        init[k] = truth[k] * (1.0 + (pct if i % 2 == 0 else -pct) / 100.0)
    return init


def _problem(model, datasets, init, free, weighting):
    bounds = {k: v for k, v in model.default_bounds().items() if k in free}
    space = ParameterSpace.create(init, free, bounds)
    return FitProblem(model, datasets, space, weighting=weighting), space


def _max_error(space, u, truth) -> float:
    theta = np.asarray(space.from_u(u))
    return max(abs(th / truth[k] - 1.0) * 100.0 for k, th in zip(space.free, theta, strict=True))


def _run(label, model, datasets, truth, free, weighting, ftol, scipy_too, max_nfev):
    """Our LM (time split into JIT compilation and iterations) and scipy on one problem."""
    init = _start(truth, free)
    rows = []
    t0 = time.perf_counter()
    prob, space = _problem(model, datasets, init, free, weighting)
    u0 = space.to_u(space.vector(init))
    prob.residual(u0)
    prob.residual_and_jacobian(u0)
    t_compile = time.perf_counter() - t0
    t1 = time.perf_counter()
    res = levenberg_marquardt(
        prob.residual, prob.residual_and_jacobian, u0, ftol=ftol, max_iter=100
    )
    t_lm = time.perf_counter() - t1
    rows.append(
        (
            label,
            "JAX LM, forward-mode Jacobian",
            t_compile + t_lm,
            t_compile,
            res.cost,
            res.n_iter,
            res.n_fev,
            res.n_jev,
            _max_error(space, res.u, truth),
        )
    )
    if scipy_too:
        calls = {"n": 0, "best": math.inf}

        def residual(u):
            r = np.asarray(prob.residual(u))
            calls["n"] += 1
            if np.all(np.isfinite(r)):
                calls["best"] = min(calls["best"], 0.5 * float(r @ r))
            return r

        t0 = time.perf_counter()
        try:
            sol = scipy.optimize.least_squares(
                residual, u0, jac="2-point", method="trf", max_nfev=max_nfev
            )
        except ValueError as err:
            # A finite-difference step into parameters where the free-run simulation
            # diverges gives a non-finite Jacobian, which scipy refuses.
            dt = time.perf_counter() - t0
            rows.append(
                (
                    label,
                    f"scipy trf, 2-point FD Jacobian (FAILED: {str(err)[:40]})",
                    dt,
                    0.0,
                    calls["best"],
                    math.nan,
                    calls["n"],
                    math.nan,
                    math.nan,
                )
            )
            return rows
        dt = time.perf_counter() - t0
        n_fd = sol.njev * len(free)
        rows.append(
            (
                label,
                f"scipy trf, 2-point FD Jacobian ({sol.message[:25]}...)",
                dt,
                0.0,
                float(sol.cost),
                sol.njev,
                sol.nfev + n_fd,
                sol.njev,
                _max_error(space, sol.x, truth),
            )
        )
    return rows


def bench_synthetic(scipy_too: bool) -> list[tuple]:
    model = PaperBoucWen()
    truth = model.defaults()
    proto = RigProtocol(fs_hz=10000.0, n_cycles=10, force_noise_rel=0.01)
    data = generate_rig_data(model, truth, proto, seed=1)
    free = ["c0", "c1", "k0", "k1", "alpha", "gamma", "zeta"]
    print(f"  synthetic: {sum(d.n for d in data)} samples in {len(data)} loops", flush=True)
    return _run("synthetic 8 loops", model, data, truth, free, "peak", 1e-12, scipy_too, 2000)


def bench_benchmark(scipy_too: bool, folder: Path) -> list[tuple]:
    model = BoucWenOscillator()
    truth = model.defaults()
    est = load_boucwen_estimation(folder)
    free = ["m", "c", "k", "alpha", "gamma", "delta", "nu"]
    print(f"  benchmark: {est.n} samples, RK4 at 15 kHz", flush=True)
    return _run("Bouc-Wen benchmark", model, [est], truth, free, "none", 1e-10, scipy_too, 600)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--skip-benchmark", action="store_true")
    ap.add_argument("--skip-scipy", action="store_true")
    args = ap.parse_args()
    print(
        f"cores visible: {os.cpu_count()}, jax {jax.__version__}, backend {jax.default_backend()}",
        flush=True,
    )
    rows = bench_synthetic(not args.skip_scipy)
    folder = Path(os.environ.get("WORKBENCH_SHARED_DATA", ROOT.parent / "shared" / "data"))
    folder = folder / "boucwen_benchmark"
    if not args.skip_benchmark:
        if folder.is_dir():
            rows += bench_benchmark(not args.skip_scipy, folder)
        else:
            print(f"  benchmark data not found in {folder}: skipped")
    print()
    print(
        "| problem | solver | time (s) | of which JIT compile (s) | final cost 0.5|r|^2 | "
        "iterations | residual evals (incl. FD) | Jacobian evals | max param error % |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    for prob, solver, t, tc, cost, nit, nfev, njev, err in rows:
        print(
            f"| {prob} | {solver} | {t:.1f} | {tc:.1f} | {cost:.6e} | {nit} | {nfev} | "
            f"{njev} | {err:.3f} |"
        )
    targets = {"synthetic 8 loops": 30.0, "Bouc-Wen benchmark": 120.0}
    print()
    for prob, solver, t, *_ in rows:
        if solver.startswith("JAX LM"):
            ok = t <= targets[prob]
            print(
                f"{prob}: {t:.1f} s (target <= {targets[prob]:.0f} s): {'met' if ok else 'NOT met'}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
