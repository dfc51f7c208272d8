"""Imported by the ``workbench`` CLI: registers the estimation experiment kinds."""

from estimation import experiment_qc  # noqa: F401
