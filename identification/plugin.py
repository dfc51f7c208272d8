"""Imported by the ``workbench`` CLI: registers identification kinds and commands."""

from identification import table3  # noqa: F401
