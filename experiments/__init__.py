"""The top of the stack: CLI, config schema, experiment kinds, the results writer.

Each experiment kind is one module here (``quarter_car``, ``full_vehicle``,
``estimation_qc``, ``estimation_full_vehicle``, ``identify``, ``table3``) and
registers itself in :mod:`experiments.registry`; the TOML configs of the paper's
studies lie beside them (``workbench reproduce`` runs them all). Nothing below
this package imports it.
"""
