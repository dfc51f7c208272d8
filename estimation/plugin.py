"""Imported by the ``workbench`` CLI: registers the estimation experiment kinds."""

from estimation import (
    experiment_qc,  # noqa: F401
    full_vehicle_eval,  # noqa: F401
)
