"""IMU noise and bias random-walk densities for propagation (continuous-time, SI units).

Discretisation over a step ``dt``: white noise variance ``sigma^2 / dt`` on the rate/specific
force (so ``sigma^2 dt`` on the integrated angle/velocity increment), bias random-walk
variance ``eta^2 dt`` — densities, not TLIO's per-sample variances.
"""

from __future__ import annotations

from lio.config import PositiveFloat, lio_config
from lio.data.sensors import NOISE_PRESETS, SENSOR_NOISE


@lio_config
class ImuNoise:
    """Continuous-time noise densities of a 6-axis IMU."""

    gyro_noise_density_rad_s_sqrthz: PositiveFloat
    acc_noise_density_m_s2_sqrthz: PositiveFloat
    gyro_bias_rw_rad_s2_sqrthz: PositiveFloat
    acc_bias_rw_m_s3_sqrthz: PositiveFloat

    def scaled(self, s: float) -> ImuNoise:
        """All four densities times ``s``."""
        return ImuNoise(
            self.gyro_noise_density_rad_s_sqrthz * s,
            self.acc_noise_density_m_s2_sqrthz * s,
            self.gyro_bias_rw_rad_s2_sqrthz * s,
            self.acc_bias_rw_m_s3_sqrthz * s,
        )


IMU_NOISE_PRESETS: dict[str, ImuNoise] = {
    **{name: ImuNoise(*densities) for name, densities in NOISE_PRESETS.items()},
    # EuRoC MAV's ADIS16448, from the data set's Kalibr sensor.yaml (imu0).
    "euroc_adis16448": ImuNoise(*SENSOR_NOISE["ADIS16448"][:4]),
}

#: ``imu.noise: auto`` on a sequence without an ``imu_noise`` attribute uses this preset.
AUTO_FALLBACK_PRESET = "phone"
