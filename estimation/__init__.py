"""Estimation package of the MR-suspension workbench."""
