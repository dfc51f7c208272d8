"""Compile generated C with gcc, load it with ``ctypes``, step it from Python.

- :func:`compile_program` writes ``NAME.h`` / ``NAME.c`` and a small driver
  (``NAME_run``: the step over an array of inputs) into a folder, compiles them with
  ``gcc -std=c99 -Wall -Wextra -Werror -pedantic -O2`` and returns a :class:`CModule`.
- :class:`CModule` runs the compiled step on recorded inputs (NumPy arrays in, NumPy
  arrays out) and reports the object file's size.
- :class:`CController` is a :class:`workbench.host.HostController` on a
  :class:`CModule`, so :func:`workbench.host.simulate_host` runs a closed loop on the
  exported C. On the full vehicle it reads :class:`SensorSample` from a
  :class:`MeasurementObserver` (the sensors without an estimator: the C holds the
  estimator).
- :class:`EstimatingController` is the JAX twin of a full-vehicle export (the
  estimator, then the rule, on a :class:`SensorSample`); :func:`record_observations`
  rebuilds what a run's controller saw at each sample, for replays.
"""

from __future__ import annotations

import ctypes
import dataclasses
import os
import shutil
import subprocess
import tempfile
from pathlib import Path
from typing import Any, ClassVar, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from design.export.codegen import CProgram, ExportError
from estimation.baseline import PaperEstimator, SensorObserver
from estimation.full_vehicle_kf import FullVehicleKalman, coil_currents
from workbench.controllers import Controller
from workbench.host import HostController
from workbench.sensors import Measurements
from workbench.simulate import TrueStateObserver

__all__ = [
    "GCC_FLAGS",
    "CController",
    "CModule",
    "EstimatingController",
    "MeasurementObserver",
    "SensorSample",
    "compile_program",
    "driver_source",
    "find_gcc",
    "record_observations",
]

GCC_FLAGS = ("-std=c99", "-Wall", "-Wextra", "-Werror", "-pedantic", "-O2")
_CTYPES = {"uint8_t": ctypes.c_uint8, "uint32_t": ctypes.c_uint32}


def find_gcc() -> str | None:
    """Path of ``gcc`` (``$CC`` is not consulted: the flags are gcc's), or ``None``."""
    return shutil.which("gcc")


def _struct(program: CProgram, name: str, fields) -> type[ctypes.Structure]:
    real = ctypes.c_float if program.precision == "float32" else ctypes.c_double
    members = []
    for f in fields:
        base = real if f.ctype == "real" else _CTYPES[f.ctype]
        members.append((f.name, base * f.n if f.n else base))
    return type(f"{program.prefix}_{name}", (ctypes.Structure,), {"_fields_": members})


def driver_source(program: CProgram) -> str:
    """C text of ``NAME_run``: the step over an array of inputs (for ctypes)."""
    p = program.prefix
    return f"""#include <stdint.h>
#include "{p}.h"

void {p}_run({p}_state *s, int32_t n, const {p}_input *in, {p}_output *out);

void {p}_run({p}_state *s, int32_t n, const {p}_input *in, {p}_output *out)
{{
    int32_t k;
    for (k = 0; k < n; ++k) {{
        {p}_step(s, &in[k], &out[k]);
    }}
}}
"""


def _gcc(gcc: str, args: list[str], cwd: Path) -> None:
    res = subprocess.run([gcc, *args], cwd=cwd, capture_output=True, text=True, check=False)
    if res.returncode != 0:
        raise ExportError(f"gcc {' '.join(args)} failed:\n{res.stdout}{res.stderr}")


class CModule:
    """A compiled export: ``init``, ``step`` and ``run`` over NumPy arrays.

    Attributes
    ----------
    program : the :class:`~design.export.codegen.CProgram` it was built from.
    folder : where the sources, the object file and the shared library lie.
    object_path : ``NAME.o`` of the export alone (without the driver).
    """

    def __init__(self, program: CProgram, folder: Path, library: Path) -> None:
        self.program = program
        self.folder = Path(folder)
        self.object_path = self.folder / f"{program.prefix}.o"
        self.Input = _struct(program, "input", program.inputs)
        self.Output = _struct(program, "output", program.outputs)
        self.State = _struct(program, "state", program.state)
        self._lib = ctypes.CDLL(str(library))
        p = program.prefix
        self._init = getattr(self._lib, f"{p}_init")
        self._init.argtypes = [ctypes.POINTER(self.State)]
        self._init.restype = None
        self._step = getattr(self._lib, f"{p}_step")
        self._step.argtypes = [
            ctypes.POINTER(self.State),
            ctypes.POINTER(self.Input),
            ctypes.POINTER(self.Output),
        ]
        self._step.restype = None
        self._run = getattr(self._lib, f"{p}_run")
        self._run.argtypes = [
            ctypes.POINTER(self.State),
            ctypes.c_int32,
            ctypes.c_void_p,
            ctypes.c_void_p,
        ]
        self._run.restype = None

    def init(self) -> ctypes.Structure:
        """A state at rest (``NAME_init``)."""
        s = self.State()
        self._init(ctypes.byref(s))
        return s

    def step(self, state: ctypes.Structure, values: dict[str, Any]) -> dict[str, np.ndarray]:
        """One ``NAME_step`` on the named inputs; returns the outputs by name."""
        inp = self.Input()
        for f in self.program.inputs:
            v = values.get(f.name, 0.0)
            if f.n:
                getattr(inp, f.name)[:] = [float(x) for x in np.broadcast_to(v, (f.n,))]
            else:
                setattr(inp, f.name, float(v))
        out = self.Output()
        self._step(ctypes.byref(state), ctypes.byref(inp), ctypes.byref(out))
        return {f.name: np.array(getattr(out, f.name)) for f in self.program.outputs}

    def run(self, values: dict[str, Any], state: ctypes.Structure | None = None):
        """The step over ``n`` samples: ``values[name]`` has shape ``(n,)`` or ``(n, len)``;
        returns the outputs as arrays ``(n, ...)`` (from ``state``, else from rest)."""
        n = len(next(iter(values.values())))
        inp = np.zeros(n, dtype=np.dtype(self.Input))
        for f in self.program.inputs:
            if f.name in values:
                inp[f.name] = np.asarray(values[f.name], dtype=float).reshape(inp[f.name].shape)
        out = np.zeros(n, dtype=np.dtype(self.Output))
        state = self.init() if state is None else state
        self._run(ctypes.byref(state), n, inp.ctypes.data, out.ctypes.data)
        return {f.name: np.array(out[f.name]) for f in self.program.outputs}

    def run_raw(self, state, n: int, inp: np.ndarray, out: np.ndarray) -> None:
        """``NAME_run`` on prepared structured arrays (for timing: no conversion)."""
        self._run(ctypes.byref(state), n, inp.ctypes.data, out.ctypes.data)

    def size(self) -> dict[str, int]:
        """``text``, ``data`` and ``bss`` of ``NAME.o`` in bytes (GNU ``size``)."""
        tool = shutil.which("size")
        if tool is None:
            raise ExportError("the 'size' tool (GNU binutils) is not on PATH")
        res = subprocess.run(
            [tool, str(self.object_path)], capture_output=True, text=True, check=True
        )
        text, data, bss = (int(v) for v in res.stdout.splitlines()[1].split()[:3])
        return {"text": text, "data": data, "bss": bss}


def compile_program(
    program: CProgram, folder: str | Path | None = None, provenance: dict | None = None
) -> CModule:
    """Write, compile (gcc, :data:`GCC_FLAGS`) and load ``program``.

    ``folder`` defaults to a new temporary folder (kept while the module is loaded).

    Raises
    ------
    ExportError
        Without gcc on PATH, or when gcc rejects the generated code (its message).
    """
    gcc = find_gcc()
    if gcc is None:
        raise ExportError("gcc not found on PATH: compiling the generated C needs gcc")
    folder = Path(tempfile.mkdtemp(prefix="wb_export_") if folder is None else folder)
    folder.mkdir(parents=True, exist_ok=True)
    p = program.prefix
    (folder / f"{p}.h").write_text(program.header(provenance or {"source": "harness"}))
    (folder / f"{p}.c").write_text(program.source())
    (folder / f"{p}_driver.c").write_text(driver_source(program))
    flags = [*GCC_FLAGS, "-fPIC"]
    _gcc(gcc, [*flags, "-c", f"{p}.c", "-o", f"{p}.o"], folder)
    _gcc(gcc, [*flags, "-c", f"{p}_driver.c", "-o", f"{p}_driver.o"], folder)
    lib = folder / f"lib{p}.so"
    _gcc(gcc, ["-shared", f"{p}.o", f"{p}_driver.o", "-o", lib.name, "-lm"], folder)
    return CModule(program, folder, lib)


# -- the full vehicle's measurements, as the exported C reads them --------------------------
class SensorSample(NamedTuple):
    """One sample of what the full vehicle's exported controller reads: the 11 channels
    ``[a_s (4), a_u (4), a_g, theta, phi]`` [m/s^2, rad] after the 100 Hz anti-alias
    low-pass (``lowpass``, what the paper's estimator reads) and before it (``raw``,
    what the Kalman filter reads, as in :class:`estimation.full_vehicle_kf.KalmanObserver`),
    and the coil currents (4,) [A] of the current drivers."""

    lowpass: jax.Array
    raw: jax.Array
    i_coil: jax.Array


MEAS_INPUTS = ("lowpass", "raw")


def _check_input(owner: str, value: str) -> None:
    if value not in MEAS_INPUTS:
        raise ExportError(f"{owner}.input = {value!r}; allowed: {', '.join(MEAS_INPUTS)}")


class MeasurementObserver(SensorObserver):
    """The full vehicle's sensors without an estimator: hands over :class:`SensorSample`.

    The noise draws are those of :class:`estimation.baseline.SensorObserver` for the same
    key, so a run sees the same sensor noise as with the estimating observers.
    """

    def with_noise(self, key: jax.Array, n_samples: int) -> MeasurementObserver:
        table = SensorObserver(self.sensors, self.estimator).with_noise(key, n_samples).noise
        return dataclasses.replace(self, noise=table)

    def init(self, plant, params):
        return params, self.sensors.init(), ()

    def step(self, state, plant, x, xdot, road_value, t, key):
        params, s_state, e_state = state
        raw = self.sensors.sample(plant, x, xdot, params, key, self.normals(t))
        s_state, y = self.sensors.lowpass(s_state, raw)
        return (params, s_state, e_state), SensorSample(y, raw, coil_currents(plant, x))


class EstimatingController(Controller):
    """The JAX twin of a full-vehicle export: the estimator on a :class:`SensorSample`
    (``input``: its ``"lowpass"`` or ``"raw"`` channels), then the rule (``law``)."""

    estimator: Any
    law: Any
    input: str = eqx.field(static=True, default="lowpass")

    def __check_init__(self) -> None:
        _check_input("EstimatingController", self.input)

    def init(self, plant, params):
        return self.estimator.init(plant, params), self.law.init(plant, params)

    def estimate(self, e_state, obs: SensorSample):
        """The estimator's step: ``(e_state, FullVehicleObs)``."""
        y = obs.raw if self.input == "raw" else obs.lowpass
        if isinstance(self.estimator, FullVehicleKalman):
            return self.estimator.step(e_state, y, obs.i_coil)
        if isinstance(self.estimator, PaperEstimator):
            return self.estimator.step(e_state, Measurements(y[0:4], y[4:8], y[8], y[9], y[10]))
        raise ExportError(f"estimator {type(self.estimator).__name__} is not supported")

    def step(self, state, obs, ctx):
        e_state, l_state = state
        e_state, est = self.estimate(e_state, obs)
        l_state, u = self.law.step(l_state, est, ctx)
        return (e_state, l_state), u


def c_inputs(plant_kind: str, obs, measurement: str = "lowpass") -> dict[str, np.ndarray]:
    """The exported C's input fields from observations (one sample or stacked); on the
    full vehicle the ``measurement`` channels (``"lowpass"`` or ``"raw"``) of a
    :class:`SensorSample`."""
    if plant_kind == "quarter_car" and hasattr(obs, "x"):  # StateObs: state feedback
        x = np.asarray(obs.x)
        return {
            "z_s_m": x[..., 0],
            "z_u_m": x[..., 1],
            "v_s_m_per_s": x[..., 2],
            "v_u_m_per_s": x[..., 3],
            "z_bw": x[..., 4],
            "road_m": np.asarray(obs.road).reshape(x.shape[:-1]),
            # the QP-MPC export reads the whole state (design.export.mpc)
            "x_plant": x,
        }
    if hasattr(obs, "x"):  # the full vehicle's StateObs: state feedback
        return {"x_plant": np.asarray(obs.x), "road_m": np.asarray(obs.road)}
    if plant_kind == "quarter_car":
        return {
            "v_s_m_per_s": np.asarray(obs.v_s),
            "v_u_m_per_s": np.asarray(obs.v_u),
            "a_s_m_per_s2": np.asarray(obs.a_s),
        }
    _check_input("c_inputs", measurement)
    y = np.asarray(obs.raw if measurement == "raw" else obs.lowpass)
    return {
        "a_s_m_per_s2": y[..., 0:4],
        "a_u_m_per_s2": y[..., 4:8],
        "a_g_m_per_s2": y[..., 8],
        "theta_rad": y[..., 9],
        "phi_rad": y[..., 10],
        "i_coil_a": np.asarray(obs.i_coil),
    }


class CController(HostController):
    """A compiled export as a host-loop controller (:func:`workbench.host.simulate_host`).

    On the quarter car it reads the signals of :class:`workbench.quarter_car.QuarterCarObs`
    (true or estimated); on the full vehicle :class:`SensorSample` from a
    :class:`MeasurementObserver`. The C state lives in the run's controller state.
    """

    observation: ClassVar[str] = "signals"

    def __init__(self, module: CModule, plant_kind: str, measurement: str | None = None) -> None:
        if plant_kind not in ("quarter_car", "full_vehicle"):
            raise ExportError(
                f"plant_kind = {plant_kind!r}; allowed: 'quarter_car', 'full_vehicle'"
            )
        self.module = module
        self.plant_kind = plant_kind
        # the clipped LQR feeds back the plant state (workbench.simulate.FullStateObserver)
        self.observation = (
            "state" if module.program.gains.get("law") in ("clipped_lqr", "qp_mpc") else "signals"
        )
        # the Kalman filter reads the raw samples, the paper's estimator the low-passed
        kalman = module.program.gains.get("estimator") == "kalman"
        self.measurement = measurement or ("raw" if kalman else "lowpass")
        _check_input("CController", self.measurement)

    def init(self, plant, params):
        return {"c": self.module.init(), "steps": 0}

    def step(self, state, obs, ctx):
        out = self.module.step(state["c"], c_inputs(self.plant_kind, obs, self.measurement))
        state["steps"] += 1
        u = out["current_a"]
        return state, (float(np.ravel(u)[0]) if self.plant_kind == "quarter_car" else np.asarray(u))

    def stats(self, state) -> dict[str, float]:
        """``steps``; with the QP-MPC also ``fallbacks`` (steps on sky-hook, from the C
        state)."""
        out = {"steps": float(state["steps"])}
        if hasattr(state["c"], "fallbacks"):
            out["fallbacks"] = float(state["c"].fallbacks)
        return out


def record_observations(plant, params, observer, traj, road, key=None):
    """What the controller of a run saw at every sample, stacked on a leading axis.

    Re-runs ``observer`` along the trajectory ``traj`` of
    :func:`workbench.simulate.simulate` (with the same ``observer``, ``key`` and
    ``road``; the observer sampling at the control rate): at sample ``k`` the state
    ``traj.states[k]``, its derivative under the command held before it, the road at
    ``t_k`` and the same noise draws as the run. The twin of the run's controller,
    stepped on these observations, gives the run's commands (the replay tests check it).
    """
    observer = TrueStateObserver() if observer is None else observer
    key = jax.random.PRNGKey(0) if key is None else key
    n = int(traj.states.shape[0])
    if getattr(observer, "prepare", None) is not None:
        observer = observer.prepare(jax.random.fold_in(key, 0x5E45), n)
    return _record(plant, params, observer, traj.states, traj.commands, traj.t, road, key)


@eqx.filter_jit
def _record(plant, params, observer, xs, us, ts, road, key):
    u0 = jnp.broadcast_to(jnp.asarray(plant.initial_command(params), xs.dtype), us.shape[1:])
    u_prev = jnp.concatenate([u0[None], us[:-1]])

    def body(o_state, k):
        r = road(ts[k])
        xdot = plant.rhs(xs[k], u_prev[k], r, params)
        o_state, obs = observer.step(
            o_state, plant, xs[k], xdot, r, ts[k], jax.random.fold_in(key, k)
        )
        return o_state, obs

    _, obs = jax.lax.scan(body, observer.init(plant, params), jnp.arange(xs.shape[0]))
    return obs


def os_replace_tree(stage: Path, out: Path) -> None:
    """Move every file of ``stage`` into ``out`` (each an atomic rename), then remove
    ``stage``; ``out`` is created by renaming ``stage`` when it does not exist."""
    if not out.exists():
        os.replace(stage, out)
        return
    for f in sorted(stage.iterdir()):
        os.replace(f, out / f.name)
    stage.rmdir()
