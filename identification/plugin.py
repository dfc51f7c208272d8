"""Plugin entry point: importing it registers the identification kinds and CLI command."""

from identification import cli, experiments, table3  # noqa: F401  (decorators register on import)
