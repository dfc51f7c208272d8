"""Models to identify, all pure JAX and differentiable in their parameters.

Each model maps a parameter dict (name -> SI value) and the input columns of a
:class:`~identification.data.Dataset` to the predicted output column by free-run
simulation from a fixed initial state: nothing measured is fed back.

- :class:`PaperBoucWen`: the paper's eq. (1)-(3) (``workbench.damper``), c and k
  linear in current, ``n`` free or fixed.
- :class:`SpencerBoucWen`: Spencer et al. (1997) modified Bouc-Wen model with
  alpha, c0, c1 linear in the filtered command and the first-order lag eta.
- :class:`HyperbolicTangent`: Kwok et al. (2006) hyperbolic tangent model with
  c, k, alpha linear in current.
- :class:`BoucWenOscillator`: the Noel & Schoukens (2016) benchmark system.

Integration is fixed-step RK4 inside ``lax.scan``; between samples the measured
inputs are interpolated linearly (damper models) or upsampled (benchmark).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import scipy.signal

from identification.data import DataError, Dataset
from workbench.damper import TABLE1_CORRECTED, MRDamperParams, bouc_wen_force, bouc_wen_zdot
from workbench.paper import BOUCWEN_BENCHMARK_TRUE_SI, SPENCER_1997_SI
from workbench.validate import (
    FINITE,
    NONNEGATIVE,
    POSITIVE,
    check_fields,
    check_nonnegative,
    check_positive,
    check_range,
)

__all__ = [
    "BOUCWEN_BENCHMARK_TRUE",
    "MODELS",
    "SPENCER_1997",
    "BoucWenOscillator",
    "BoucWenOscillatorParams",
    "HyperbolicTangent",
    "IdentModel",
    "PaperBoucWen",
    "SpencerBoucWen",
    "SpencerParams",
    "TanhParams",
    "make_model",
]

INF = float("inf")


def _field_names(cls) -> tuple[str, ...]:
    """Parameter names of a params class, in declaration order (no class variables)."""
    return tuple(f.name for f in dataclasses.fields(cls))


def _rk4(f, s, h, a0, am, a1):
    """One RK4 step of ``s' = f(s, a)`` where ``a`` is the interpolation fraction."""
    k1 = f(s, a0)
    k2 = f(s + 0.5 * h * k1, am)
    k3 = f(s + 0.5 * h * k2, am)
    k4 = f(s + h * k3, a1)
    return s + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def _substeps(f, s, h: float, m: int):
    """``m`` RK4 steps of ``s' = f(s, a)`` over one sample, ``a`` in [0, 1] the sample fraction.

    An inner ``lax.scan`` (not unrolled): XLA compiles and runs it faster on CPU than
    a Python-unrolled body, and far faster under ``jacfwd``.
    """
    j = np.arange(m, dtype=float)
    fr = (j / m, (j + 0.5) / m, (j + 1.0) / m)

    def one(ss, a):
        return _rk4(f, ss, h, a[0], a[1], a[2]), None

    out, _ = jax.lax.scan(one, s, jnp.asarray(np.stack(fr, axis=1)))
    return out


def _signed_pow(z: jax.Array, n: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(|z|^n, z |z|^(n-1))`` with finite gradients at ``z = 0``."""
    a = jnp.abs(z)
    nz = a > 0.0
    p = jnp.where(nz, jnp.where(nz, a, 1.0) ** n, 0.0)
    return p, jnp.sign(z) * p


def _parameter_table(text: str) -> tuple[dict[str, str], dict[str, tuple[float, float]]]:
    """``(units, bounds)`` from lines ``name | SI unit | lo | hi`` (``-``: unbounded)."""
    units, bounds = {}, {}
    for line in text.strip().splitlines():
        name, unit, lo, hi = (f.strip() for f in line.split("|"))
        units[name] = unit
        if lo != "-":
            bounds[name] = (float(lo), float(hi))
    return units, bounds


# The paper's Bouc-Wen (eq. 1-3): parameter | SI unit | physical bounds (- = none).
_PAPER_BOUC_WEN_TABLE = _parameter_table("""
c0    | N s/m     | 0   | inf
c1    | N s/(m A) | -   | -
k0    | N/m       | -   | -
k1    | N/(m A)   | -   | -
alpha | N         | 0   | inf
gamma | 1/m^n     | 0   | inf
zeta  | 1/m^n     | -   | -
A     | 1/m^(n-1) | 0   | inf
n     | -         | 0.5 | 10
""")
# The Bouc-Wen benchmark oscillator (Noel & Schoukens 2016), same columns.
_OSCILLATOR_TABLE = _parameter_table("""
m     | kg         | 0   | inf
c     | N s/m      | 0   | inf
k     | N/m        | 0   | inf
alpha | N/m        | 0   | inf
beta  | N^(1-nu)/m | 0   | inf
gamma | -          | -   | -
delta | -          | -   | -
nu    | -          | 0.5 | 10
""")


class IdentModel(eqx.Module):
    """Interface of an identifiable model.

    Subclasses set ``name``, ``output``, ``param_names`` and implement
    :meth:`inputs`, :meth:`defaults`, :meth:`default_bounds`, :meth:`units`,
    :meth:`make_params` and :meth:`simulate`.
    """

    name: ClassVar[str] = ""
    output: ClassVar[str] = "force"
    param_names: ClassVar[tuple[str, ...]] = ()

    def inputs(self) -> tuple[str, ...]:
        """Dataset columns the model reads."""
        raise NotImplementedError

    def defaults(self) -> dict[str, float]:
        """Reference parameter values (SI)."""
        raise NotImplementedError

    def default_bounds(self) -> dict[str, tuple[float, float]]:
        """Physical bounds used unless a config overrides them."""
        raise NotImplementedError

    def units(self) -> dict[str, str]:
        """SI unit of every parameter."""
        raise NotImplementedError

    def make_params(self, values: Mapping[str, float | jax.Array]) -> eqx.Module:
        """The model's parameter object (validated when the values are concrete)."""
        raise NotImplementedError

    def simulate(
        self, values: Mapping[str, jax.Array], inputs: Mapping[str, jax.Array], dt: float
    ) -> jax.Array:
        """Free-run prediction of the output at every input sample (traceable)."""
        raise NotImplementedError

    def check_data(self, ds: Dataset) -> None:
        """Raise :class:`DataError` unless ``ds`` has every column the model needs."""
        ds.require((*self.inputs(), self.output), f"model {self.name!r}")

    def prepare(self, ds: Dataset, *, need_output: bool = True) -> dict[str, jax.Array]:
        """Input arrays of ``ds`` as JAX arrays (checked)."""
        cols = self.inputs()
        ds.require((*cols, self.output) if need_output else cols, f"model {self.name!r}")
        return {c: jnp.asarray(getattr(ds, c)) for c in cols}

    def predict(self, values: Mapping[str, float], ds: Dataset) -> np.ndarray:
        """Free-run prediction on a dataset (numpy)."""
        self.make_params(values)  # validate the concrete values
        inp = self.prepare(ds, need_output=False)
        vals = {k: jnp.asarray(float(v)) for k, v in values.items()}
        return np.asarray(_jit_simulate(self, vals, inp, ds.dt))


@eqx.filter_jit
def _jit_simulate(model: IdentModel, values, inputs, dt):
    return model.simulate(values, inputs, dt)


# --------------------------------------------------------------------------- paper


class PaperBoucWen(IdentModel):
    """The paper's Bouc-Wen damper, eq. (1)-(3), with ``n`` a parameter.

    ``F = (c1 I + c0) v + (k1 I + k0) x + alpha z`` and eq. (1) for ``z``, ``z(0) = 0``.
    Inputs: ``x`` [m], ``v`` [m/s], ``current`` [A] (held at each sample).
    """

    name: ClassVar[str] = "paper_bouc_wen"
    output: ClassVar[str] = "force"
    param_names: ClassVar[tuple[str, ...]] = (
        "c0",
        "c1",
        "k0",
        "k1",
        "alpha",
        "gamma",
        "zeta",
        "A",
        "n",
    )
    substeps: int = eqx.field(static=True, default=2)

    def inputs(self) -> tuple[str, ...]:
        return ("x", "v", "current")

    def defaults(self) -> dict[str, float]:
        return {k: float(getattr(TABLE1_CORRECTED, k)) for k in self.param_names}

    def default_bounds(self) -> dict[str, tuple[float, float]]:
        return dict(_PAPER_BOUC_WEN_TABLE[1])

    def units(self) -> dict[str, str]:
        return dict(_PAPER_BOUC_WEN_TABLE[0])

    def make_params(self, values: Mapping[str, float | jax.Array]) -> MRDamperParams:
        return MRDamperParams(**{k: values[k] for k in self.param_names})

    def simulate(self, values, inputs, dt):
        prm = self.make_params(values)
        x, v, cur = inputs["x"], inputs["v"], inputs["current"]
        m = self.substeps
        h = dt / m

        def step(z, seg):
            v0, v1 = seg

            def f(zz, a):
                return bouc_wen_zdot(prm, v0 + (v1 - v0) * a, zz)

            return _substeps(f, z, h, m), z

        z_last, zs = jax.lax.scan(step, jnp.zeros((), x.dtype), (v[:-1], v[1:]))
        z = jnp.concatenate([zs, z_last[None]])
        return bouc_wen_force(prm, x, v, z, cur)


# --------------------------------------------------------------------------- Spencer


class SpencerParams(eqx.Module):
    """Spencer et al. (1997) modified Bouc-Wen parameters (SI).

    ``alpha = alpha_a + alpha_b u``, ``c1 = c1a + c1b u``, ``c0 = c0a + c0b u`` with
    ``u`` the filtered command (V or A): ``du/dt = -eta (u - cmd)``.
    Units: c [N s/m], c..b [N s/(m V)], k [N/m], x0 [m], alpha [N/m], gamma, beta
    [1/m^n], A [-], n [-], eta [1/s].
    """

    c0a: float | jax.Array = SPENCER_1997_SI["c0a"]
    c0b: float | jax.Array = SPENCER_1997_SI["c0b"]
    k0: float | jax.Array = SPENCER_1997_SI["k0"]
    c1a: float | jax.Array = SPENCER_1997_SI["c1a"]
    c1b: float | jax.Array = SPENCER_1997_SI["c1b"]
    k1: float | jax.Array = SPENCER_1997_SI["k1"]
    x0: float | jax.Array = SPENCER_1997_SI["x0"]
    alpha_a: float | jax.Array = SPENCER_1997_SI["alpha_a"]
    alpha_b: float | jax.Array = SPENCER_1997_SI["alpha_b"]
    gamma: float | jax.Array = SPENCER_1997_SI["gamma"]
    beta: float | jax.Array = SPENCER_1997_SI["beta"]
    A: float | jax.Array = SPENCER_1997_SI["A"]
    n: float | jax.Array = SPENCER_1997_SI["n"]
    eta: float | jax.Array = SPENCER_1997_SI["eta"]

    # bounds checked at construction, in this order (workbench.validate.check_fields)
    BOUNDS: ClassVar[dict] = {
        **dict.fromkeys(("c0a", "c1a"), POSITIVE),
        **dict.fromkeys(("c0b", "c1b", "k0", "k1", "alpha_a", "alpha_b"), NONNEGATIVE),
        **dict.fromkeys(("x0", "gamma", "beta", "A"), FINITE),
        "n": (0.5, 10.0, False),
        "eta": POSITIVE,
    }

    def __check_init__(self) -> None:
        check_fields("SpencerParams", self, self.BOUNDS)


# Spencer, Dyke, Sain & Carlson (1997), Table 1 (workbench.paper.SPENCER_1997_SI).
SPENCER_1997 = SpencerParams(**SPENCER_1997_SI)


class SpencerBoucWen(IdentModel):
    """Spencer et al. (1997) modified Bouc-Wen model.

    ``F = c1 dy/dt + k1 (x - x0)``,
    ``dy/dt = (alpha z + c0 dx/dt + k0 (x - y)) / (c0 + c1)``,
    ``dz/dt = -gamma |w| z |z|^(n-1) - beta w |z|^n + A w`` with ``w = dx/dt - dy/dt``,
    ``du/dt = -eta (u - cmd)``. Initial state ``y = x(0)``, ``z = 0``, ``u = cmd(0)``.
    The command (``voltage`` or ``current`` column) is held over each sample.
    """

    name: ClassVar[str] = "spencer"
    output: ClassVar[str] = "force"
    param_names: ClassVar[tuple[str, ...]] = _field_names(SpencerParams)
    substeps: int = eqx.field(static=True, default=8)
    command: str = eqx.field(static=True, default="voltage")

    def __check_init__(self) -> None:
        if self.command not in ("voltage", "current"):
            raise DataError(
                f"SpencerBoucWen.command = {self.command!r}; allowed: 'voltage', 'current'"
            )

    def inputs(self) -> tuple[str, ...]:
        return ("x", "v", self.command)

    def defaults(self) -> dict[str, float]:
        return {k: float(getattr(SPENCER_1997, k)) for k in self.param_names}

    def default_bounds(self) -> dict[str, tuple[float, float]]:
        b = {k: (0.0, INF) for k in self.param_names if k not in ("x0", "n")}
        b["n"] = (0.5, 10.0)
        return b

    def units(self) -> dict[str, str]:
        cu = "V" if self.command == "voltage" else "A"
        return {
            "c0a": "N s/m",
            "c0b": f"N s/(m {cu})",
            "k0": "N/m",
            "c1a": "N s/m",
            "c1b": f"N s/(m {cu})",
            "k1": "N/m",
            "x0": "m",
            "alpha_a": "N/m",
            "alpha_b": f"N/(m {cu})",
            "gamma": "1/m^n",
            "beta": "1/m^n",
            "A": "-",
            "n": "-",
            "eta": "1/s",
        }

    def make_params(self, values: Mapping[str, float | jax.Array]) -> SpencerParams:
        return SpencerParams(**{k: values[k] for k in self.param_names})

    @staticmethod
    def _ydot(p: SpencerParams, s, x, v):
        y, z, u = s[0], s[1], s[2]
        alpha = p.alpha_a + p.alpha_b * u
        c0 = p.c0a + p.c0b * u
        c1 = p.c1a + p.c1b * u
        return (alpha * z + c0 * v + p.k0 * (x - y)) / (c0 + c1), c1

    def rhs(self, p: SpencerParams, s, x, v, cmd):
        """State rate ``(dy/dt, dz/dt, du/dt)``."""
        yd, _ = self._ydot(p, s, x, v)
        w = v - yd
        abs_zn, signed_zn = _signed_pow(s[1], p.n)
        zd = -p.gamma * jnp.abs(w) * signed_zn - p.beta * w * abs_zn + p.A * w
        ud = -p.eta * (s[2] - cmd)
        return jnp.stack([yd, zd, ud])

    def force(self, p: SpencerParams, s, x, v):
        """Damper force [N] at state ``s``."""
        yd, c1 = self._ydot(p, s, x, v)
        return c1 * yd + p.k1 * (x - p.x0)

    def simulate(self, values, inputs, dt):
        p = self.make_params(values)
        x, v, cmd = inputs["x"], inputs["v"], inputs[self.command]
        m = self.substeps
        h = dt / m

        def step(s, seg):
            x0, x1, v0, v1, c = seg

            def f(ss, a):
                return self.rhs(p, ss, x0 + (x1 - x0) * a, v0 + (v1 - v0) * a, c)

            return _substeps(f, s, h, m), s

        s0 = jnp.stack([x[0], jnp.zeros((), x.dtype), cmd[0]])
        s_last, ss = jax.lax.scan(step, s0, (x[:-1], x[1:], v[:-1], v[1:], cmd[:-1]))
        states = jnp.concatenate([ss, s_last[None]], axis=0)
        return jax.vmap(lambda s, xx, vv: self.force(p, s, xx, vv))(states, x, v)


# --------------------------------------------------------------------------- tanh


class TanhParams(eqx.Module):
    """Hyperbolic tangent damper model parameters (SI).

    ``F = (c0 + c1 I) v + (k0 + k1 I) x + (alpha0 + alpha1 I) tanh(beta v + delta sign(x)) + f0``.
    Units: c [N s/m], c1 [N s/(m A)], k [N/m], k1 [N/(m A)], alpha0 [N], alpha1 [N/A],
    beta [s/m], delta [-], f0 [N].
    """

    c0: float | jax.Array = 2000.0
    c1: float | jax.Array = 330.0
    k0: float | jax.Array = 1900.0
    k1: float | jax.Array = 960.0
    alpha0: float | jax.Array = 1500.0
    alpha1: float | jax.Array = 600.0
    beta: float | jax.Array = 30.0
    delta: float | jax.Array = 0.0
    f0: float | jax.Array = 0.0

    def __check_init__(self) -> None:
        o = "TanhParams"
        check_nonnegative(o, "c0", self.c0)
        check_positive(o, "beta", self.beta)
        for name in ("c1", "k0", "k1", "alpha0", "alpha1", "delta", "f0"):
            check_range(o, name, getattr(self, name))


class HyperbolicTangent(IdentModel):
    """Kwok et al. (2006) hyperbolic tangent model (static: no internal state).

    ``z = tanh(beta v + delta sign(x))``; c, k and alpha linear in current, as
    eq. (2)-(3) make c and k.
    """

    name: ClassVar[str] = "hyperbolic_tangent"
    output: ClassVar[str] = "force"
    param_names: ClassVar[tuple[str, ...]] = _field_names(TanhParams)

    def inputs(self) -> tuple[str, ...]:
        return ("x", "v", "current")

    def defaults(self) -> dict[str, float]:
        return {k: float(getattr(TanhParams(), k)) for k in self.param_names}

    def default_bounds(self) -> dict[str, tuple[float, float]]:
        return {"c0": (0.0, INF), "beta": (0.0, INF)}

    def units(self) -> dict[str, str]:
        return {
            "c0": "N s/m",
            "c1": "N s/(m A)",
            "k0": "N/m",
            "k1": "N/(m A)",
            "alpha0": "N",
            "alpha1": "N/A",
            "beta": "s/m",
            "delta": "-",
            "f0": "N",
        }

    def make_params(self, values: Mapping[str, float | jax.Array]) -> TanhParams:
        return TanhParams(**{k: values[k] for k in self.param_names})

    def simulate(self, values, inputs, dt):
        p = self.make_params(values)
        x, v, cur = inputs["x"], inputs["v"], inputs["current"]
        z = jnp.tanh(p.beta * v + p.delta * jnp.sign(x))
        return (
            (p.c0 + p.c1 * cur) * v
            + (p.k0 + p.k1 * cur) * x
            + (p.alpha0 + p.alpha1 * cur) * z
            + p.f0
        )


# --------------------------------------------------------------------------- benchmark


class BoucWenOscillatorParams(eqx.Module):
    """Noel & Schoukens (2016) Bouc-Wen benchmark system (SI).

    ``m y'' + c y' + k y + z = u``,
    ``z' = alpha y' - beta (gamma |y'| |z|^(nu-1) z + delta y' |z|^nu)``.
    Units: m [kg], c [N s/m], k [N/m], alpha [N/m], beta [N^(1-nu)/m], gamma, delta [-],
    nu [-]; ``z`` is a force [N].
    """

    m: float | jax.Array = BOUCWEN_BENCHMARK_TRUE_SI["m"]
    c: float | jax.Array = BOUCWEN_BENCHMARK_TRUE_SI["c"]
    k: float | jax.Array = BOUCWEN_BENCHMARK_TRUE_SI["k"]
    alpha: float | jax.Array = BOUCWEN_BENCHMARK_TRUE_SI["alpha"]
    beta: float | jax.Array = BOUCWEN_BENCHMARK_TRUE_SI["beta"]
    gamma: float | jax.Array = BOUCWEN_BENCHMARK_TRUE_SI["gamma"]
    delta: float | jax.Array = BOUCWEN_BENCHMARK_TRUE_SI["delta"]
    nu: float | jax.Array = BOUCWEN_BENCHMARK_TRUE_SI["nu"]

    BOUNDS: ClassVar[dict] = {
        "m": POSITIVE,
        "c": NONNEGATIVE,
        **dict.fromkeys(("k", "alpha", "beta", "gamma", "delta"), FINITE),
        "nu": (0.5, 10.0, False),
    }

    def __check_init__(self) -> None:
        check_fields("BoucWenOscillatorParams", self, self.BOUNDS)


# The benchmark's true values (Noel & Schoukens 2016, section 2).
BOUCWEN_BENCHMARK_TRUE = BoucWenOscillatorParams(**BOUCWEN_BENCHMARK_TRUE_SI)


class BoucWenOscillator(IdentModel):
    """The Bouc-Wen benchmark oscillator: input ``force`` u [N], output ``x`` = y [m].

    The input sampled at ``fs`` is upsampled ``upsample`` times and integrated by
    RK4 at ``fs * upsample`` from rest, the input varying linearly over each fine
    step; the output is the displacement at each input sample. ``interpolation``
    builds the fine input: ``"fft"`` (band-limited, periodic; the benchmark's
    multisine is defined on the fine grid with lines below 150 Hz, so this recovers
    it exactly), ``"linear"`` or ``"zoh"``.
    """

    name: ClassVar[str] = "boucwen_oscillator"
    output: ClassVar[str] = "x"
    param_names: ClassVar[tuple[str, ...]] = _field_names(BoucWenOscillatorParams)
    upsample: int = eqx.field(static=True, default=20)
    interpolation: str = eqx.field(static=True, default="fft")

    def __check_init__(self) -> None:
        if self.interpolation not in ("fft", "linear", "zoh"):
            raise DataError(
                f"BoucWenOscillator.interpolation = {self.interpolation!r}; allowed: 'fft', "
                "'linear', 'zoh'"
            )
        if self.upsample < 1:
            raise DataError(f"BoucWenOscillator.upsample = {self.upsample}; need >= 1")

    def inputs(self) -> tuple[str, ...]:
        return ("force",)

    def defaults(self) -> dict[str, float]:
        return {k: float(getattr(BOUCWEN_BENCHMARK_TRUE, k)) for k in self.param_names}

    def default_bounds(self) -> dict[str, tuple[float, float]]:
        return dict(_OSCILLATOR_TABLE[1])

    def units(self) -> dict[str, str]:
        return dict(_OSCILLATOR_TABLE[0])

    def make_params(self, values: Mapping[str, float | jax.Array]) -> BoucWenOscillatorParams:
        return BoucWenOscillatorParams(**{k: values[k] for k in self.param_names})

    def fine_input(self, u: np.ndarray) -> np.ndarray:
        """Input on the integration grid, shape ``(n, upsample + 1)``: row ``k`` holds the
        fine samples from ``t_k`` to ``t_{k+1}`` (both ends)."""
        u = np.asarray(u, dtype=float)
        n, m = u.size, self.upsample
        if self.interpolation == "fft":
            fine = scipy.signal.resample(u, n * m)
        elif self.interpolation == "linear":
            fine = np.interp(np.arange(n * m) / m, np.arange(n), u)
        else:
            fine = np.repeat(u, m)
        fine = np.concatenate([fine, fine[-1:]])
        idx = np.arange(n)[:, None] * m + np.arange(m + 1)[None, :]
        return fine[idx]

    def prepare(self, ds: Dataset, *, need_output: bool = True) -> dict[str, jax.Array]:
        ds.require(("force", "x") if need_output else ("force",), f"model {self.name!r}")
        return {"force_fine": jnp.asarray(self.fine_input(ds.force))}

    @staticmethod
    def rhs(p: BoucWenOscillatorParams, s, u):
        """State rate of ``(y, y', z)``."""
        y, yd, z = s[0], s[1], s[2]
        abs_zn, signed_zn = _signed_pow(z, p.nu)
        ydd = (u - p.c * yd - p.k * y - z) / p.m
        zd = p.alpha * yd - p.beta * (p.gamma * jnp.abs(yd) * signed_zn + p.delta * yd * abs_zn)
        return jnp.stack([yd, ydd, zd])

    def simulate(self, values, inputs, dt):
        p = self.make_params(values)
        uf = inputs["force_fine"]
        m = self.upsample
        h = dt / m

        def step(s, seg):
            def one(ss, uu):
                u0, u1 = uu

                def f(st, a):
                    return self.rhs(p, st, u0 + (u1 - u0) * a)

                return _rk4(f, ss, h, 0.0, 0.5, 1.0), None

            s_next, _ = jax.lax.scan(one, s, (seg[:-1], seg[1:]))
            return s_next, s[0]

        _, y = jax.lax.scan(step, jnp.zeros(3, uf.dtype), uf)
        return y


MODELS: dict[str, type[IdentModel]] = {
    PaperBoucWen.name: PaperBoucWen,
    SpencerBoucWen.name: SpencerBoucWen,
    HyperbolicTangent.name: HyperbolicTangent,
    BoucWenOscillator.name: BoucWenOscillator,
}


def make_model(name: str, **options) -> IdentModel:
    """A model by name (``MODELS`` keys) with its static options."""
    if name not in MODELS:
        raise DataError(f"model {name!r} is not known; allowed: {', '.join(MODELS)}")
    return MODELS[name](**options)
