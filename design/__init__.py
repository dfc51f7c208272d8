"""Design package of the MR-suspension workbench."""
