"""Experiment kinds implemented by ``workbench`` itself (quarter-car studies)."""
