"""IMU propagation in preintegrated chunks (:class:`_Propagator`) and the model bridging a gap
(:func:`_gap_model`; docs/filters_ekf.md, sections Propagation and Gaps and divergence)."""

from __future__ import annotations

import numpy as np

from filter.ekf.config import EkfConfig
from filter.ekf.state import ErrorStateEkf
from filter.frontend import ImuStream
from filter.noise import ImuNoise
from filter.strapdown import Preintegrated, preintegrate

#: Intervals preintegrated per batch (100 = 5 s at 20 Hz): long enough to amortise a preintegration call,
#: short enough that a relinearisation redoes little.
CHUNK_INTERVALS = 100
#: Re-preintegrate when the gyro-bias estimate moved this far [rad/s] from the linearisation point (the
#: nominal state is bias-corrected to first order; this bounds the bias error at which F and Q are evaluated).
RELIN_BG_RAD_S = 5e-3
#: ... the accelerometer-bias estimate this far [m/s^2].
RELIN_BA_M_S2 = 0.05
#: ... a scale-factor correction this far (with ``scale_states``; first-order corrected like the biases).
RELIN_SCALE = 5e-3
#: White attitude-rate noise density [rad/s/sqrt(Hz)] across an IMU gap (constant-velocity model): a
#: pedestrian's turns over a few seconds without gyro.
GAP_GYRO_NOISE_RAD_S_SQRTHZ = 0.3
#: White acceleration noise density [m/s^2/sqrt(Hz)] across an IMU gap: walking accelerations.
GAP_ACC_NOISE_M_S2_SQRTHZ = 1.0


class _Propagator:
    """IMU preintegrated in chunks of :data:`CHUNK_INTERVALS` intervals at a bias linearisation point,
    re-preintegrated when the bias estimate moved more than ``RELIN_*`` from it (checked 4 times a second
    after an update)."""

    def __init__(self, imu: ImuStream, k0: int, steps: int, n_int: int, cfg: EkfConfig) -> None:
        self.imu, self.k0, self.steps, self.n_int = imu, k0, steps, n_int
        self.chunk, self.noise = CHUNK_INTERVALS, imu.noise
        self.relin_g, self.relin_a, self.relin_k = RELIN_BG_RAD_S, RELIN_BA_M_S2, RELIN_SCALE
        self.relin_every = max(1, int(round(cfg.update_rate_hz / 4)))
        self.pre: Preintegrated | None = None
        self.c0 = self.c1 = 0
        self.check_relin = False
        self.relinearisations = 0

    def interval(self, m: int, ekf: ErrorStateEkf) -> tuple[Preintegrated, int]:
        """The preintegrated chunk holding interval ``m`` and ``m``'s index in it."""
        if m >= self.c1 or (self.check_relin and m % self.relin_every == 0 and self._drifted(ekf)):
            if m < self.c1:
                self.relinearisations += 1
            self.c0, self.c1 = m, min(self.n_int, m + self.chunk)
            ka, kb = self.k0 + self.c0 * self.steps, self.k0 + self.c1 * self.steps
            imu = self.imu
            self.pre = preintegrate(
                imu.gyro_rad_s[ka : kb + 1],
                imu.acc_m_s2[ka : kb + 1],
                imu.omega_int[ka:kb],
                imu.dt_s,
                self.steps,
                ekf.b_g,
                ekf.b_a,
                self.noise,
                None if imu.gyro_var_extra_rad2 is None else imu.gyro_var_extra_rad2[ka:kb],
                ekf.scale,
            )
            u_, _, vt_ = np.linalg.svd(ekf.R)  # keep R orthonormal against round-off
            ekf.R = u_ @ vt_
        if m % self.relin_every == 0:
            self.check_relin = False
        assert self.pre is not None  # set on the first interval
        return self.pre, m - self.c0

    def _drifted(self, ekf: ErrorStateEkf) -> bool:
        pre = self.pre
        assert pre is not None
        k = ekf.scale
        return bool(
            np.abs(ekf.b_g - pre.b_g_lin).max() > self.relin_g
            or np.abs(ekf.b_a - pre.b_a_lin).max() > self.relin_a
            or (k is not None and pre.scale_lin is not None and np.abs(k - pre.scale_lin).max() > self.relin_k)
        )


def _gap_model(T: float, noise: ImuNoise, ne: int) -> tuple[np.ndarray, np.ndarray]:
    """Additive ``F``, ``Q`` (ne x ne) of one interval without IMU: constant velocity and attitude, white
    attitude and acceleration noise of the ``GAP_*`` densities, the biases' random walk (scale held)."""
    F = np.eye(ne)
    F[6:9, 3:6] = T * np.eye(3)
    Q = np.zeros((ne, ne))
    qg2, qa2 = GAP_GYRO_NOISE_RAD_S_SQRTHZ**2, GAP_ACC_NOISE_M_S2_SQRTHZ**2
    for d in range(3):
        Q[d, d] = qg2 * T
        Q[3 + d, 3 + d] = qa2 * T
        Q[3 + d, 6 + d] = Q[6 + d, 3 + d] = qa2 * T**2 / 2
        Q[6 + d, 6 + d] = qa2 * T**3 / 3
        Q[9 + d, 9 + d] = noise.gyro_bias_rw_rad_s2_sqrthz**2 * T
        Q[12 + d, 12 + d] = noise.acc_bias_rw_m_s3_sqrthz**2 * T
    return F, Q
