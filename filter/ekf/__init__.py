"""TLIO-style error-state EKF with stochastic cloning, fed by a 1 s mean-velocity measurement source.

The filter (:class:`ErrorStateEkf`) holds the nominal state ``R_wb, v_w, p_w, b_g, b_a`` (and
optionally scale-factor corrections), a ring of pose clones and the error covariance in
right-invariant coordinates (docs/architecture.md, section Error-state coordinates);
:func:`run_ekf` drives it over a sequence. The derivations are in docs/filters_ekf.md.

=================  ==================================================================================
module             what
=================  ==================================================================================
``config``         :class:`EkfConfig`, the YAML section ``ekf``; ``CHI2_3DOF_99``
``result``         :class:`Outcome` of an update, :class:`UpdateLog`, :class:`ZuptLog`, :class:`EkfResult`
``state``          :class:`ErrorStateEkf` (propagate, clone, update, inject) and :class:`UpdateOutcome`
``kernels``        the numba kernels of the filter's methods (covariance propagation, cloning, update)
``measurement``    the velocity measurement model and Jacobian, its covariance, closed-loop windows
``propagator``     IMU preintegrated in chunks, relinearisation; the constant-velocity gap model
``schedule``       the clone grid; open- and closed-loop measurement requests
``monitor``        chi-square :class:`Gate`, :class:`DivergenceMonitor`
``zupt_updates``   zero-velocity updates at stance clones
``log``            per-clone and per-update logs, additive covariances, the :class:`EkfResult`
``driver``         :func:`run_ekf`: one run over a sequence
=================  ==================================================================================
"""

from filter.ekf.config import CHI2_3DOF_99, EkfConfig
from filter.ekf.driver import run_ekf
from filter.ekf.measurement import (
    build_closed_loop_window,
    build_closed_loop_windows,
    invariant_jacobian,
    measurement_model,
)
from filter.ekf.monitor import DivergenceMonitor, Gate
from filter.ekf.result import UPDATE_OUTCOMES, EkfResult, Outcome, UpdateLog, ZuptLog
from filter.ekf.state import ErrorStateEkf, UpdateOutcome
from filter.frontend import InitialState

__all__ = [
    "EkfConfig",
    "InitialState",
    "ErrorStateEkf",
    "Outcome",
    "UpdateOutcome",
    "Gate",
    "DivergenceMonitor",
    "UpdateLog",
    "ZuptLog",
    "EkfResult",
    "UPDATE_OUTCOMES",
    "run_ekf",
    "measurement_model",
    "invariant_jacobian",
    "build_closed_loop_window",
    "build_closed_loop_windows",
    "CHI2_3DOF_99",
]
