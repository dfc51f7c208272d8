"""Full-vehicle parameters calibrated to the modal frequencies of Appendix A.

The paper gives only the seven undamped natural frequencies of its 7-DOF SUV
(heave 1.15, pitch 1.21, roll 1.39 Hz; wheel modes 6.31, 6.32, 6.78, 6.79 Hz) and
the quarter-car values of section 4.1. The thirteen unknowns (body mass and
inertias, geometry, front/rear wheel rates, tyre stiffnesses and unsprung masses)
are fitted by projected gradient descent (Adam) on their logarithms through the JAX
eigenvalue computation, minimising

``sum_j ((f_j(p) - f_j*) / (sigma_f f_j*))^2 + sum_k ((log p_k - log p0_k) / s_k)^2``

with the SUV priors ``p0_k`` (relative width ``s_k``) of :data:`SUV_PRIORS` inside
hard bounds. Front and rear axles are kept left/right symmetric. Seven frequencies
cannot fix thirteen numbers; :func:`identifiability` says which combinations the
data determine (the Jacobian's singular directions and the posterior-to-prior width
ratio of each parameter).

Run ``python -m identification.modal`` for the fit report.
"""

from __future__ import annotations

from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax
import scipy.optimize

from workbench.damper import TABLE1_CORRECTED, MRDamperParams
from workbench.full_vehicle import (
    APPENDIX_A_FREQUENCIES_HZ,
    FullVehicleParams,
    modal_analysis,
    modal_frequencies,
    stiffness_matrix,
)
from workbench.paper import SECTION41
from workbench.validate import ParameterError

__all__ = [
    "CALIBRATED_NAMES",
    "SUV_PRIORS",
    "CalibrationResult",
    "Identifiability",
    "Prior",
    "calibrate",
    "calibration_loss",
    "frequency_jacobian",
    "identifiability",
    "params_from_vector",
]


@dataclass(frozen=True)
class Prior:
    """Log-normal prior ``value`` (relative width ``rel_sigma``) inside ``[lo, hi]``."""

    value: float
    rel_sigma: float
    lo: float
    hi: float
    unit: str
    source: str


# Physically plausible priors for a mid-size SUV; sources in docs/full-vehicle.md.
SUV_PRIORS: dict[str, Prior] = {
    "m_s": Prior(
        4 * SECTION41["m_s"], 0.05, 1500.0, 3000.0, "kg", "4 x 510.6 kg, section 4.1 quarter car"
    ),
    "i_yy": Prior(3452.0, 0.25, 1500.0, 7000.0, "kg m^2", "m_s (1.30 m)^2, SUV pitch gyration"),
    "i_xx": Prior(863.0, 0.25, 300.0, 2000.0, "kg m^2", "m_s (0.65 m)^2, SUV roll gyration"),
    "l_f": Prior(1.316, 0.05, 0.9, 1.9, "m", "2.80 m wheelbase, 53 % front axle load"),
    "l_r": Prior(1.484, 0.05, 0.9, 1.9, "m", "2.80 m wheelbase, 53 % front axle load"),
    "b_f": Prior(1.60, 0.05, 1.3, 1.9, "m", "mid-size SUV front track"),
    "b_r": Prior(1.60, 0.05, 1.3, 1.9, "m", "mid-size SUV rear track"),
    "k_s_front": Prior(30e3, 0.30, 10e3, 90e3, "N/m", "wheel rate for ~1.2 Hz ride"),
    "k_s_rear": Prior(32e3, 0.30, 10e3, 90e3, "N/m", "wheel rate for ~1.2 Hz ride"),
    "k_t_front": Prior(SECTION41["k_s"], 0.15, 150e3, 450e3, "N/m", "section 4.1 (ks/kt swapped)"),
    "k_t_rear": Prior(SECTION41["k_s"], 0.15, 150e3, 450e3, "N/m", "section 4.1 (ks/kt swapped)"),
    "m_u_front": Prior(SECTION41["m_u"], 0.20, 60.0, 260.0, "kg", "section 4.1 quarter car"),
    "m_u_rear": Prior(SECTION41["m_u"], 0.20, 60.0, 260.0, "kg", "section 4.1 quarter car"),
}
CALIBRATED_NAMES = tuple(SUV_PRIORS)


def params_from_vector(
    values: jax.Array, damper: MRDamperParams = TABLE1_CORRECTED
) -> FullVehicleParams:
    """Build :class:`FullVehicleParams` from the 13 values in :data:`CALIBRATED_NAMES` order."""
    v = dict(zip(CALIBRATED_NAMES, values, strict=True))
    front_rear = lambda f, r: jnp.stack([f, f, r, r])  # noqa: E731
    return FullVehicleParams(
        m_s=v["m_s"],
        i_yy=v["i_yy"],
        i_xx=v["i_xx"],
        l_f=v["l_f"],
        l_r=v["l_r"],
        b_f=v["b_f"],
        b_r=v["b_r"],
        k_s=front_rear(v["k_s_front"], v["k_s_rear"]),
        k_t=front_rear(v["k_t_front"], v["k_t_rear"]),
        m_u=front_rear(v["m_u_front"], v["m_u_rear"]),
        damper=damper,
    )


def _prior_arrays(priors: dict[str, Prior]):
    if tuple(priors) != CALIBRATED_NAMES:
        raise ParameterError(f"priors must name exactly {CALIBRATED_NAMES}; got {tuple(priors)}")
    for name, pr in priors.items():
        if not (0 < pr.lo <= pr.value <= pr.hi and pr.rel_sigma > 0):
            raise ParameterError(
                f"prior {name}: need 0 < lo <= value <= hi and rel_sigma > 0; got {pr}"
            )
    mean = jnp.log(jnp.array([p.value for p in priors.values()]))
    sig = jnp.array([p.rel_sigma for p in priors.values()])
    lo = jnp.log(jnp.array([p.lo for p in priors.values()]))
    hi = jnp.log(jnp.array([p.hi for p in priors.values()]))
    return mean, sig, lo, hi


def frequency_jacobian(values) -> np.ndarray:
    """``d log f_j / d log p_k`` (7 x 13) at ``values`` (sensitivities, dimensionless)."""
    logv = jnp.log(jnp.asarray(values, dtype=float))
    jac = jax.jacfwd(lambda lv: jnp.log(modal_frequencies(params_from_vector(jnp.exp(lv)))))
    return np.asarray(jac(logv))


@dataclass(frozen=True)
class Identifiability:
    """What seven frequencies say about thirteen parameters."""

    singular_values: np.ndarray  # of the weighted Jacobian, descending
    null_directions: np.ndarray  # (13, 13 - rank) orthonormal, in log-parameter space
    posterior_ratio: dict[str, float]  # posterior / prior log-width, 1 = not determined


@dataclass(frozen=True)
class CalibrationResult:
    """Fitted parameters, frequencies and the fit diagnostics."""

    values: dict[str, float]
    params: FullVehicleParams
    frequencies_hz: np.ndarray
    targets_hz: np.ndarray
    relative_errors: np.ndarray
    labels: tuple[str, ...]
    loss_history: np.ndarray
    identifiability: Identifiability


def identifiability(
    values, priors: dict[str, Prior] = SUV_PRIORS, sigma_f: float = 0.002
) -> Identifiability:
    """Linearised Bayesian view of the fit at ``values``.

    With ``J = d log f / d log p`` and frequency noise ``sigma_f`` (relative), the
    posterior information is ``J^T J / sigma_f^2 + diag(1 / s^2)``; the ratio of the
    posterior to the prior standard deviation of each log-parameter is near 1 where
    the frequencies carry no information about it.
    """
    _, sig, _, _ = _prior_arrays(priors)
    sig = np.asarray(sig)
    jac = frequency_jacobian(values)
    sv = np.linalg.svd(jac, compute_uv=False)
    _, s_full, vt = np.linalg.svd(jac)
    rank = int(np.sum(s_full > 1e-8 * s_full[0]))
    null = vt[rank:].T
    info = jac.T @ jac / sigma_f**2 + np.diag(1.0 / sig**2)
    post = np.sqrt(np.diag(np.linalg.inv(info)))
    ratio = {n: float(r) for n, r in zip(CALIBRATED_NAMES, post / sig, strict=True)}
    return Identifiability(sv, null, ratio)


def calibration_loss(
    log_values: jax.Array,
    targets_hz=APPENDIX_A_FREQUENCIES_HZ,
    priors: dict[str, Prior] = SUV_PRIORS,
    sigma_f: float = 0.002,
    min_purity: float = 0.95,
) -> jax.Array:
    """Objective of :func:`calibrate` at the log-parameters (dimensionless).

    Data term on the sorted frequencies, log-normal prior, and a hinge that keeps
    the three lowest modes at least ``min_purity`` heave, pitch and roll (share of
    modal kinetic energy), as Appendix A names them.
    """
    mean, sig, _, _ = _prior_arrays(priors)
    targets = jnp.sort(jnp.asarray(targets_hz, dtype=float))
    p = params_from_vector(jnp.exp(log_values))
    s = 1.0 / jnp.sqrt(p.mass_vector)
    k = stiffness_matrix(p) * s[:, None] * s[None, :]
    w2, v = jnp.linalg.eigh(0.5 * (k + k.T))
    f = jnp.sqrt(jnp.clip(w2, 0.0)) / (2.0 * jnp.pi)
    data = jnp.sum(((f - targets) / (sigma_f * targets)) ** 2)
    purity = jnp.array([v[0, 0] ** 2, v[1, 1] ** 2, v[2, 2] ** 2])
    shortfall = jnp.sum(jax.nn.relu(min_purity - purity) ** 2) / sigma_f**2
    return data + jnp.sum(((log_values - mean) / sig) ** 2) + shortfall


def calibrate(
    targets_hz=APPENDIX_A_FREQUENCIES_HZ,
    priors: dict[str, Prior] = SUV_PRIORS,
    *,
    sigma_f: float = 0.002,
    min_purity: float = 0.95,
    steps: int = 3000,
    learning_rate: float = 0.02,
    polish: bool = True,
    damper: MRDamperParams = TABLE1_CORRECTED,
) -> CalibrationResult:
    """Fit the 13 unknowns to the sorted modal frequencies ``targets_hz``.

    Parameters
    ----------
    targets_hz : seven natural frequencies [Hz] (Appendix A by default).
    priors : prior value, relative width and bounds of each parameter.
    sigma_f : relative frequency tolerance weighting the data term.
    min_purity : least share of modal kinetic energy of the heave, pitch and roll
        modes in their own coordinate (0 disables the constraint).
    steps, learning_rate : Adam iterations on the log-parameters (cosine-decayed
        step from ``learning_rate``), each followed by projection onto the bounds.
    polish : finish with L-BFGS-B on the same objective and JAX gradient.
    """
    targets = jnp.sort(jnp.asarray(targets_hz, dtype=float))
    if targets.shape != (7,) or not bool(jnp.all(targets > 0)):
        raise ParameterError(f"targets_hz must be 7 positive frequencies; got {targets_hz!r}")
    mean, _, lo, hi = _prior_arrays(priors)

    def loss(lv):
        return calibration_loss(lv, targets, priors, sigma_f, min_purity)

    # Decaying steps: a constant Adam step keeps oscillating in the narrow valley that
    # the frequency terms cut through the prior.
    schedule = optax.cosine_decay_schedule(learning_rate, steps, alpha=1e-3)
    opt = optax.adam(schedule)
    vg = jax.value_and_grad(loss)

    @jax.jit
    def run(lv0):
        def step(carry, _):
            lv, state = carry
            val, grad = vg(lv)
            upd, state = opt.update(grad, state)
            lv = jnp.clip(optax.apply_updates(lv, upd), lo, hi)
            return (lv, state), val

        (lv, _), hist = jax.lax.scan(step, (lv0, opt.init(lv0)), None, length=steps)
        return lv, hist

    lv, hist = run(mean)
    if polish:
        # Quasi-Newton polish of the same objective and gradient inside the bounds.
        fun = jax.jit(vg)
        sol = scipy.optimize.minimize(
            lambda z: tuple(np.asarray(v, dtype=float) for v in fun(jnp.asarray(z))),
            np.asarray(lv),
            jac=True,
            method="L-BFGS-B",
            bounds=list(zip(np.asarray(lo), np.asarray(hi), strict=True)),
            options={"maxiter": 2000, "ftol": 1e-15, "gtol": 1e-10},
        )
        lv = jnp.asarray(sol.x)
        hist = jnp.concatenate([hist, jnp.asarray([sol.fun])])
    values = np.exp(np.asarray(lv))
    params = params_from_vector(jnp.asarray(values), damper)
    modes = modal_analysis(params)
    f = np.asarray(modes.frequencies_hz)
    return CalibrationResult(
        values={n: float(v) for n, v in zip(CALIBRATED_NAMES, values, strict=True)},
        params=params,
        frequencies_hz=f,
        targets_hz=np.asarray(targets),
        relative_errors=f / np.asarray(targets) - 1.0,
        labels=modes.labels,
        loss_history=np.asarray(hist),
        identifiability=identifiability(values, priors, sigma_f),
    )


def report(result: CalibrationResult, priors: dict[str, Prior] = SUV_PRIORS) -> str:
    """Markdown tables of the fit: frequencies, parameters and their identifiability."""
    lines = ["| mode | Appendix A [Hz] | fitted [Hz] | error [%] |", "|---|---|---|---|"]
    for lab, t, f, e in zip(
        result.labels,
        result.targets_hz,
        result.frequencies_hz,
        result.relative_errors,
        strict=True,
    ):
        lines.append(f"| {lab} | {t:.2f} | {f:.4f} | {100 * e:+.3f} |")
    lines += [
        "",
        "| parameter | prior | fitted | unit | posterior/prior width |",
        "|---|---|---|---|---|",
    ]
    for n, pr in priors.items():
        ratio = result.identifiability.posterior_ratio[n]
        lines.append(f"| {n} | {pr.value:.6g} | {result.values[n]:.6g} | {pr.unit} | {ratio:.3f} |")
    sv = ", ".join(f"{s:.3g}" for s in result.identifiability.singular_values)
    lines += ["", f"Singular values of d log f / d log p: {sv}."]
    null = result.identifiability.null_directions
    if null.size:
        lines.append(f"{null.shape[1]} parameter combinations leave every frequency unchanged;")
        for j in range(null.shape[1]):
            comp = null[:, j]
            top = np.argsort(-np.abs(comp))[:4]
            terms = " ".join(f"{comp[i]:+.2f} log {CALIBRATED_NAMES[i]}" for i in top)
            lines.append(f"- direction {j + 1}: {terms} ...")
    return "\n".join(lines)


def main() -> None:  # pragma: no cover - report printer
    """Print the calibration report."""
    jax.config.update("jax_enable_x64", True)
    res = calibrate()
    print(report(res))
    print()
    print("final loss", float(res.loss_history[-1]))
    print("values:", {k: float(f"{v:.6g}") for k, v in res.values.items()})


if __name__ == "__main__":  # pragma: no cover
    main()
