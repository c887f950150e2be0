"""Factor-graph smoother: preintegrated IMU factors + the network's mean-velocity factors in gtsam,
solved in batch (Levenberg-Marquardt) or over a fixed lag (iSAM2). The derivations are in
docs/filters_smoother.md; where it sits among the estimators: docs/architecture.md, section Estimators.

==============  ==================================================================================
module          concern
==============  ==================================================================================
config          :class:`SmootherConfig`, :class:`SmootherInitConfig`
result          :class:`SmootherResult`; a solve's inputs, building its result (``_Solve``)
factors         the network factor: error and Jacobians in gtsam's Pose3 convention
prepare         IMU stream, initial state and rest gyro-bias prior, keyframes, gaps, stance
measurements    requested keyframe pairs, network-frame windows, usable source answers
graph           :class:`_GraphBuilder` (priors, IMU, network, zero-velocity factors), segment graphs
lm              Levenberg-Marquardt driven from Python, failures as a status
initial         batch initial values: single pass or chunk by chunk
marginals       position / yaw sigmas, the Gaussian marginal on a set of keys
batch           one graph over the whole sequence
chunked         consecutive chunks joined by their marginals (long sequences)
fixed_lag       ``IncrementalFixedLagSmoother`` over iSAM2
driver          :func:`run_smoother`: the entry point, window refinement, plausibility checks
==============  ==================================================================================
"""

from filter.smoother.config import SmootherConfig, SmootherInitConfig
from filter.smoother.driver import run_smoother
from filter.smoother.factors import network_error_and_jacobians, network_factor
from filter.smoother.result import SmootherResult

__all__ = [
    "SmootherConfig",
    "SmootherInitConfig",
    "SmootherResult",
    "network_error_and_jacobians",
    "network_factor",
    "run_smoother",
]
