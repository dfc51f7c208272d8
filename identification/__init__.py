"""Identification package of the MR-suspension workbench."""
