"""Design package of the MR-suspension workbench: synthesis and tuning of controllers.

- :mod:`design.semiactive`: the feasible damper force at a plant state and the current
  that gives a desired force (the inverse damper model of clipped-optimal control).
"""

# workbench first: it sets XLA's flags, which XLA reads only when its first backend starts.
import workbench  # noqa: F401
from design.semiactive import (
    ForceInterval,
    coil_state_indices,
    current_for_force,
    force_interval,
)

__all__ = ["ForceInterval", "coil_state_indices", "current_for_force", "force_interval"]
