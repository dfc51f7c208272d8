"""Design package of the MR-suspension workbench: synthesis and tuning of controllers.

- :mod:`design.semiactive`: the feasible damper force at a plant state and the current
  that gives a desired force (the inverse damper model of clipped-optimal control);
- :mod:`design.lqr`: clipped-optimal LQR on the plant's force model, both plants (fed
  by :class:`workbench.simulate.FullStateObserver`).
"""

# workbench first: it sets XLA's flags, which XLA reads only when its first backend starts.
import workbench  # noqa: F401
from design.lqr import ClippedLQR, LQRDesign, clipped_lqr, lqr_design, output_weights
from design.semiactive import (
    ForceInterval,
    coil_state_indices,
    current_for_force,
    force_interval,
)

__all__ = [
    "ClippedLQR",
    "ForceInterval",
    "LQRDesign",
    "clipped_lqr",
    "coil_state_indices",
    "current_for_force",
    "force_interval",
    "lqr_design",
    "output_weights",
]
