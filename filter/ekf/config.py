"""The EKF's settings (YAML section ``ekf``)."""

from __future__ import annotations

from dataclasses import field
from typing import Literal

import numpy as np

from filter.frontend import ImuConfig, ImuInitSections, InitConfig
from filter.health import HealthConfig
from filter.zupt import ZuptConfig
from lio.config import NonNegativeFloat, PositiveFloat, PositiveInt, lio_config

#: The 99 % quantile of the chi-square distribution with 3 degrees of freedom (the default gate).
CHI2_3DOF_99 = 11.345


@lio_config
class EkfConfig(ImuInitSections):
    """Settings of the EKF (YAML section ``ekf``; sections ``imu`` and ``init`` shared with the smoother)."""

    imu: ImuConfig = field(default_factory=ImuConfig)
    init: InitConfig = field(default_factory=InitConfig)
    # --- clones and measurements
    update_rate_hz: PositiveFloat = 20.0
    """Clone (and update) rate; must divide the IMU rate."""
    window_s: PositiveFloat = 1.0
    """T: time between the two clones of a measurement = network window length."""
    meas_cov_scale: PositiveFloat = 10.0
    """R = scale x source covariance. TLIO's 10 for overlapping (correlated) network windows; 1 for the
    oracle, whose noise is independent per request."""
    loop: Literal["closed", "open"] = "closed"
    """``closed``: each update's network window is cut from the filter's own state; ``open``: from
    ``open_loop_orientation``, all windows up front."""
    open_loop_orientation: Literal["gt", "device"] = "gt"
    """Open loop: the orientation the windows are cut with (ground truth or the device's)."""
    closed_loop_batch: PositiveInt = 20
    """Closed loop with a window-needing source: the windows of this many consecutive updates are built
    together when the first is due and sent in one call; 1 = one call per update (TLIO). Capped at
    ``window_s * update_rate_hz + 1`` (clone ``i`` must exist)."""
    # --- gating (TLIO's)
    gating: bool = True
    gate_chi2: PositiveFloat = CHI2_3DOF_99
    gate_start_delay_s: NonNegativeFloat = 10.0
    """No gating for this long after the start (the filter converges on the first updates)."""
    # --- divergence
    max_speed_m_s: PositiveFloat = 50.0
    """A speed above this stops the run as diverged."""
    # --- optional calibration states
    scale_states: bool = False
    """Also estimate per-axis gyro and accelerometer scale-factor corrections ``k_g, k_a`` (21 evolving
    states): the IMU is read as ``w = (1 + k_g) (gyro - b_g)``, ``a = (1 + k_a) (acc - b_a)``; the
    corrections are constants with the prior ``N(0, sigma^2)`` below (docs/architecture.md, section
    Scale-factor states)."""
    sigma_gyro_scale: PositiveFloat = 0.01
    sigma_acc_scale: PositiveFloat = 0.01
    # --- the network's time-correlated error
    network_bias_sigma_m_s: tuple[NonNegativeFloat, NonNegativeFloat, NonNegativeFloat] = (0.0, 0.0, 0.0)
    """Stationary sigma [m/s] per network-frame axis of a first-order Gauss-Markov error in the source's
    velocities, ``z = h(x) + b + w`` (docs/filters_ekf.md, section Correlated measurement error): 3 more
    error states when any is > 0; fitted with ``lio calibrate`` on the network's windows. All 0: white
    measurement errors (the oracle's)."""
    network_bias_tau_s: PositiveFloat = 10.0
    """Its correlation time [s]: ``b_k+1 = exp(-T / tau) b_k + w_b``."""
    zupt: ZuptConfig = field(default_factory=ZuptConfig)
    """Zero-velocity updates at stance clones (:mod:`filter.zupt`; chi-square gated like the velocity
    updates, with their own gate)."""
    health: HealthConfig = field(default_factory=HealthConfig)
    """Plausibility checks of the finished run (:mod:`filter.health`): a failed one makes the status
    ``diverged at t=...: ...``."""

    @property
    def network_bias(self) -> bool:
        """Whether the source's velocity error is modelled as white noise plus a Gauss-Markov bias."""
        return any(s > 0 for s in self.network_bias_sigma_m_s)

    @property
    def scale_sigma(self) -> np.ndarray | None:
        """Prior sigmas of ``(k_g, k_a)`` (6,), or ``None`` without scale-factor states."""
        if not self.scale_states:
            return None
        return np.repeat([self.sigma_gyro_scale, self.sigma_acc_scale], 3).astype(float)
