"""Design package of the MR-suspension workbench: synthesis and tuning of controllers.

- :mod:`design.semiactive`: the feasible damper force at a plant state and the current
  that gives a desired force (the inverse damper model of clipped-optimal control);
- :mod:`design.lqr`: clipped-optimal LQR on the plant's force model, both plants (fed
  by :class:`workbench.simulate.FullStateObserver`);
- :mod:`design.objective`: the cost ``J`` shared by the MPCs, the bound and the
  benchmark;
- :mod:`design.mpc`: QP-MPC (OSQP, DAQP, ProxQP), both plants, in the host loop, and
  its JAX twin (:mod:`design.boxqp`'s solver) inside the jitted loop;
- :mod:`design.nmpc`: nonlinear MPC on CasADi (quarter car), in the host loop;
- :mod:`design.bound`: the offline optimal bound (whole road known), by CasADi/IPOPT
  and by L-BFGS-B with JAX gradients;
- :mod:`design.tuning`: gradient tuning of the controllers through the closed loop
  (:class:`design.lqr.WeightedLQR` and :class:`design.mpc.WeightedQPMPC`: the clipped
  LQR and the JAX QP-MPC with their weights differentiable).
"""

# workbench first: it sets XLA's flags, which XLA reads only when its first backend starts.
import workbench  # noqa: F401
from design.bound import (
    BOUND_OUTPUTS,
    BoundResult,
    CommandSequence,
    bound_casadi,
    bound_jax,
    sequence_cost,
    stage_roads,
    symbolic_period,
    symbolic_rhs,
)
from design.boxqp import BoxQPResult, box_qp
from design.lqr import (
    LQR_OUTPUTS,
    LQR_WEIGHT_KEYS,
    ClippedLQR,
    LQRDesign,
    OutputWeighted,
    WeightedLQR,
    clipped_current,
    clipped_lqr,
    dare,
    force_model,
    lqr_design,
    output_bases,
    output_weights,
    weighted_lqr,
)
from design.mpc import (
    QP_SOLVERS,
    QPMPC,
    QPData,
    QPMPCJax,
    WeightedQPMPC,
    qp_mpc,
    qp_mpc_jax,
    weighted_qp_mpc,
)
from design.nmpc import NMPCState, NonlinearMPC, casadi_outputs, casadi_rhs, nonlinear_mpc
from design.objective import COMFORT, check_weights, objective
from design.semiactive import (
    ForceInterval,
    coil_state_indices,
    current_for_force,
    force_interval,
)

__all__ = [
    "BOUND_OUTPUTS",
    "COMFORT",
    "LQR_OUTPUTS",
    "LQR_WEIGHT_KEYS",
    "QPMPC",
    "QP_SOLVERS",
    "BoundResult",
    "BoxQPResult",
    "ClippedLQR",
    "CommandSequence",
    "ForceInterval",
    "LQRDesign",
    "NMPCState",
    "NonlinearMPC",
    "OutputWeighted",
    "QPData",
    "QPMPCJax",
    "WeightedLQR",
    "WeightedQPMPC",
    "bound_casadi",
    "bound_jax",
    "box_qp",
    "casadi_outputs",
    "casadi_rhs",
    "check_weights",
    "clipped_current",
    "clipped_lqr",
    "coil_state_indices",
    "current_for_force",
    "dare",
    "force_interval",
    "force_model",
    "lqr_design",
    "nonlinear_mpc",
    "objective",
    "output_bases",
    "output_weights",
    "qp_mpc",
    "qp_mpc_jax",
    "sequence_cost",
    "stage_roads",
    "symbolic_period",
    "symbolic_rhs",
    "weighted_lqr",
    "weighted_qp_mpc",
]
