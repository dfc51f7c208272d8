"""Design package of the MR-suspension workbench."""

# workbench first: it sets XLA's flags, which XLA reads only when its first backend starts.
import workbench  # noqa: F401
