"""The paper's test-rig protocol (section 2.2) as a synthetic data generator.

Section 2.2: sinusoidal strokes of 30 mm amplitude at 4.0 and 5.5 Hz, DC coil
currents 0, 1, 2 and 3 A, force measured by a load cell. Each loop is one
record that starts at rest (``x = a sin(2 pi f t)``, internal states zero) and
runs ``n_cycles`` cycles; the force of the chosen damper model is computed on a
grid ``oversample`` times finer than the recording rate from the analytic
stroke and decimated, so the generator does not share the fitting
discretisation. Sensor noise is Gaussian: force noise with standard deviation
``force_noise_rel`` times the loop's peak noise-free force, displacement noise
``displacement_noise_m``, velocity noise ``velocity_noise_rel`` times the peak
velocity.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from identification.data import Dataset
from identification.models import IdentModel
from workbench.paper import SECTION22_RIG
from workbench.validate import ParameterError, check_nonnegative, check_positive

__all__ = ["RigProtocol", "generate_rig_data", "steady_cycle"]


@dataclass(frozen=True)
class RigProtocol:
    """Sinusoidal test-rig protocol; defaults are the paper's section 2.2.

    Attributes
    ----------
    amplitude_m : float
        Stroke amplitude [m] (paper: 30 mm).
    frequencies_hz : tuple of float
        Stroke frequencies [Hz] (paper: 4.0 and 5.5).
    currents_a : tuple of float
        DC coil currents [A] (paper: 0-3 A in 1 A steps).
    fs_hz : float
        Recording rate [Hz].
    n_cycles : int
        Cycles per record (the first is the transient from rest).
    force_noise_rel, displacement_noise_m, velocity_noise_rel : float
        Sensor noise levels (see module docstring).
    oversample : int
        Generation grid refinement over ``fs_hz``.
    """

    amplitude_m: float = SECTION22_RIG["amplitude_m"]
    frequencies_hz: tuple[float, ...] = SECTION22_RIG["frequencies_hz"]
    currents_a: tuple[float, ...] = SECTION22_RIG["currents_a"]
    fs_hz: float = 5000.0
    n_cycles: int = 3
    force_noise_rel: float = 0.01
    displacement_noise_m: float = 0.0
    velocity_noise_rel: float = 0.0
    oversample: int = 8

    def __post_init__(self) -> None:
        o = "RigProtocol"
        check_positive(o, "amplitude_m", self.amplitude_m)
        check_positive(o, "fs_hz", self.fs_hz)
        for name in ("force_noise_rel", "displacement_noise_m", "velocity_noise_rel"):
            check_nonnegative(o, name, getattr(self, name))
        if not self.frequencies_hz or not self.currents_a:
            raise ParameterError(f"{o}: frequencies_hz and currents_a must not be empty")
        for f in self.frequencies_hz:
            check_positive(o, "frequencies_hz", f)
            if f * 20.0 > self.fs_hz:
                raise ParameterError(
                    f"{o}.fs_hz = {self.fs_hz} Hz gives fewer than 20 samples per cycle at {f} Hz"
                )
        for c in self.currents_a:
            check_nonnegative(o, "currents_a", c)
        if int(self.n_cycles) != self.n_cycles or self.n_cycles < 1:
            raise ParameterError(f"{o}.n_cycles = {self.n_cycles!r}; need an integer >= 1")
        if int(self.oversample) != self.oversample or self.oversample < 1:
            raise ParameterError(f"{o}.oversample = {self.oversample!r}; need an integer >= 1")

    def samples(self, frequency_hz: float) -> int:
        """Samples per record at ``frequency_hz`` (``n_cycles`` whole cycles, both ends)."""
        return round(self.n_cycles * self.fs_hz / frequency_hz) + 1


def _stroke(a: float, f: float, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    w = 2.0 * math.pi * f
    return a * np.sin(w * t), a * w * np.cos(w * t)


def generate_rig_data(
    model: IdentModel,
    values: Mapping[str, float],
    protocol: RigProtocol = RigProtocol(),
    *,
    seed: int = 0,
) -> list[Dataset]:
    """One dataset per (frequency, current) of the protocol, frequency-major.

    ``model`` must read ``x``, ``v`` and ``current`` (or ``voltage``, set equal to
    the current level). Each dataset's ``meta`` holds ``frequency_hz``,
    ``current_a``, ``amplitude_m`` and ``force_clean`` (the noise-free force).
    """
    model.make_params(values)
    rng = np.random.default_rng(seed)
    out = []
    cmd_cols = [c for c in model.inputs() if c in ("current", "voltage")]
    for f in protocol.frequencies_hz:
        n = protocol.samples(f)
        m = int(protocol.oversample)
        t = np.arange(n) / protocol.fs_hz
        t_fine = np.arange((n - 1) * m + 1) / (protocol.fs_hz * m)
        x_f, v_f = _stroke(protocol.amplitude_m, f, t_fine)
        for c in protocol.currents_a:
            cols = {"x": x_f, "v": v_f, **{k: np.full(t_fine.size, c) for k in cmd_cols}}
            fine = Dataset(t=t_fine, fs=protocol.fs_hz * m, name="fine", **cols)
            force_clean = model.predict(values, fine)[::m]
            x, v = x_f[::m], v_f[::m]
            sigma_f = protocol.force_noise_rel * float(np.max(np.abs(force_clean)))
            force = force_clean + sigma_f * rng.standard_normal(n)
            x_meas = x + protocol.displacement_noise_m * rng.standard_normal(n)
            v_meas = v + protocol.velocity_noise_rel * float(np.max(np.abs(v))) * (
                rng.standard_normal(n)
            )
            out.append(
                Dataset(
                    t=t,
                    x=x_meas,
                    v=v_meas,
                    force=force,
                    fs=protocol.fs_hz,
                    name=f"loop_{f:g}Hz_{c:g}A",
                    meta={
                        "frequency_hz": float(f),
                        "current_a": float(c),
                        "amplitude_m": float(protocol.amplitude_m),
                        "force_clean": force_clean,
                        "force_noise_std_n": sigma_f,
                    },
                    **{k: np.full(n, float(c)) for k in cmd_cols},
                )
            )
    return out


def steady_cycle(ds: Dataset) -> slice:
    """Index range of the last full stroke cycle of a protocol record."""
    f = ds.meta.get("frequency_hz")
    if f is None:
        raise ParameterError(f"dataset {ds.name!r} has no meta 'frequency_hz'")
    per = round(ds.fs / float(f))
    return slice(max(ds.n - per - 1, 0), ds.n)
