"""XLA:CPU setting that lets small ``lax.scan`` loops run as one compiled kernel.

XLA:CPU executes every fused operation of a while-loop body as a separate
runtime "thunk" (of the order of 0.1 us each). A quarter-car control period
(observer, controller, five RK4 steps) is about fifty such operations, so the
dispatch, not the arithmetic, sets the speed. XLA hoists a loop into a single
kernel when the bytes its body touches per iteration are below
``xla_cpu_small_while_loop_byte_threshold`` (1 KiB by default, too small for
one RK4 step). The bytes counted include every array the body reads, such as
the sampled road and the table of sensor-noise draws of the whole run. 32 MiB
covers one full-vehicle run of 20 s with its sensors and the Kalman filter's gain
table (1 MiB did not: the road of four wheels alone is 1.3 MB), which makes a
single 20 s quarter-car loop about four times faster and a full-vehicle loop
about 2.7 times; large batched (``vmap``) loops stay above the threshold and
keep the multi-threaded thunk path, where per-operation overhead is amortised.

Importing this module also turns on JAX's 64-bit mode (``jax_enable_x64``), before
any module of the package builds an array: parameter objects made at import (such as
``SUV_DEFAULT``) would otherwise hold float32 values for the rest of the session.

XLA reads ``XLA_FLAGS`` once, when the first JAX backend starts, so this module
must be imported before any JAX computation runs (``workbench`` imports it
first). Set ``WORKBENCH_XLA_SMALL_LOOP_BYTES=0`` to leave ``XLA_FLAGS``
untouched, or to another byte count to choose the threshold; a threshold the
user already put in ``XLA_FLAGS`` is never overridden.
"""

from __future__ import annotations

import os
import warnings

__all__ = ["SMALL_LOOP_OPTION", "small_loop_flag_status"]

SMALL_LOOP_OPTION = "xla_cpu_small_while_loop_byte_threshold"
DEFAULT_SMALL_LOOP_BYTES = 32 << 20


def _configure() -> str:
    """Add the threshold to ``XLA_FLAGS`` when allowed; return what was done."""
    flags = os.environ.get("XLA_FLAGS", "")
    if SMALL_LOOP_OPTION in flags:
        return "set by user"
    raw = os.environ.get("WORKBENCH_XLA_SMALL_LOOP_BYTES", str(DEFAULT_SMALL_LOOP_BYTES))
    try:
        nbytes = int(raw)
    except ValueError:
        return f"ignored invalid WORKBENCH_XLA_SMALL_LOOP_BYTES = {raw!r}"
    if nbytes <= 0:
        return "disabled"
    if "xla_backend_extra_options" in flags:
        # A second copy of the map flag would replace the user's entries.
        return "left alone (XLA_FLAGS already has xla_backend_extra_options)"
    try:
        from jax._src import xla_bridge

        if xla_bridge.backends_are_initialized():
            warnings.warn(
                "workbench was imported after a JAX computation had started the backend, so "
                f"XLA_FLAGS could not get {SMALL_LOOP_OPTION}; closed loops will run several "
                "times slower. Import workbench before running JAX code, or set the flag in "
                "XLA_FLAGS yourself (see workbench/_xla_flags.py).",
                RuntimeWarning,
                stacklevel=2,
            )
            return "too late (a JAX backend was already running)"
    except (ImportError, AttributeError):  # pragma: no cover - private API moved
        pass
    os.environ["XLA_FLAGS"] = f"{flags} --xla_backend_extra_options={SMALL_LOOP_OPTION}={nbytes}"
    return f"set to {nbytes} bytes"


_STATUS = _configure()


def small_loop_flag_status() -> str:
    """How the small-loop threshold was handled when ``workbench`` was imported."""
    return _STATUS


def _enable_x64() -> None:
    import jax

    jax.config.update("jax_enable_x64", True)


_enable_x64()
