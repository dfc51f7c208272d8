"""Export of controllers to embedded C99 (code generation, gcc/ctypes harness).

:mod:`design.export.codegen` turns a controller (and, on the full vehicle, its
estimator) into a :class:`~design.export.codegen.CProgram`: the gains as constant data
and the step as C text, emitted as ``NAME.h`` / ``NAME.c``.
:mod:`design.export.harness` compiles a program with gcc, loads it with ``ctypes``,
steps it on recorded inputs, and runs it as a :class:`workbench.host.HostController`
inside the simulator's host loop. :mod:`design.export.qp_mpc` exports the QP-MPC as
self-contained C (its box QP solved by primal-dual active sets in the generated code;
what ``workbench export`` writes), :mod:`design.export.mpc` through OSQP's own code
generation. docs/export.md describes the generated API.
"""

from __future__ import annotations

import workbench  # noqa: F401  (64-bit JAX before the first array)
from design.export.codegen import (
    EXPORTABLE,
    CProgram,
    ExportError,
    FullVehicleLaw,
    QuarterCarLaw,
    full_vehicle_program,
    quarter_car_program,
)
from design.export.harness import (
    CController,
    CModule,
    EstimatingController,
    MeasurementObserver,
    SensorSample,
    compile_program,
    find_gcc,
    record_observations,
)
from design.export.mpc import (
    GENERATED_EPS,
    OSQP_FLAGS,
    OSQP_HOST_FILES,
    OSQP_PATCHES,
    UNPATCHED_OSQP_FLAGS,
    compile_mpc,
    mpc_program,
    patch_osqp_sources,
)
from design.export.qp_mpc import qp_mpc_program

__all__ = [
    "EXPORTABLE",
    "GENERATED_EPS",
    "OSQP_FLAGS",
    "OSQP_HOST_FILES",
    "OSQP_PATCHES",
    "UNPATCHED_OSQP_FLAGS",
    "CController",
    "CModule",
    "CProgram",
    "EstimatingController",
    "ExportError",
    "FullVehicleLaw",
    "MeasurementObserver",
    "QuarterCarLaw",
    "SensorSample",
    "compile_mpc",
    "compile_program",
    "find_gcc",
    "full_vehicle_program",
    "mpc_program",
    "patch_osqp_sources",
    "qp_mpc_program",
    "quarter_car_program",
    "record_observations",
]
