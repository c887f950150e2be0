"""IMU noise densities, the one home of their numbers: the published models of the supported data sets' IMUs
(the canonical ``imu_noise`` attribute) and the generic grades the filters fall back on.

Continuous-time densities in SI units, keyed as :data:`lio.data.sequence.IMU_NOISE_KEYS`: white rate
noise ``N_g`` [rad/s/sqrt(Hz)], white specific-force noise ``N_a`` [m/s^2/sqrt(Hz)], gyro bias random
walk ``K_g`` [rad/s^2/sqrt(Hz)], accelerometer bias random walk ``K_a`` [m/s^3/sqrt(Hz)]; ``source``
says where they were published. Converters write :func:`imu_noise_attr` of their sensor.
"""

from __future__ import annotations

import math
from typing import Any

from lio import STANDARD_GRAVITY_M_S2
from lio.data.sequence import IMU_NOISE_KEYS
from lio.errors import LioError

__all__ = ["NOISE_PRESETS", "SENSOR_NOISE", "VN100_BIAS_RW_FALLBACK", "imu_noise_attr"]

_DEG = math.pi / 180.0
_G0 = STANDARD_GRAVITY_M_S2

#: Generic grades ``(N_g, N_a, K_g, K_a)``: the filters' presets ``imu.noise: phone | consumer``
#: (:data:`filter.noise.IMU_NOISE_PRESETS`) where a recording carries no ``imu_noise``.
NOISE_PRESETS: dict[str, tuple[float, float, float, float]] = {
    # Smartphone MEMS (BMI160 / ICM-42688 class), densities of lio's "phone" simulator grade
    # with a x1.5-2 margin for unmodelled errors (scale, misalignment, vibration).
    "phone": (2.0e-4, 2.5e-3, 1.0e-5, 2.0e-4),
    # Consumer MEMS (MPU-9250 class), matching the simulator's "consumer" grade with margin.
    "consumer": (4.0e-4, 5.0e-3, 4.0e-5, 6.0e-4),
}

#: Bias random walks used for the VN-100, whose datasheet publishes none: the ``consumer`` preset's
#: ``(K_g, K_a)``.
VN100_BIAS_RW_FALLBACK = NOISE_PRESETS["consumer"][2:]

#: sensor -> (N_g, N_a, K_g, K_a, source)
SENSOR_NOISE: dict[str, tuple[float, float, float, float, str]] = {
    "ADIS16448": (1.6968e-4, 2.0e-3, 1.9393e-5, 3.0e-3, "ADIS16448, EuRoC imu0 sensor.yaml (Kalibr)"),
    "BMI160": (1.6e-4, 2.8e-3, 2.2e-5, 8.6e-4, "BMI160, TUM-VI IMU calibration (as in OpenVINS config/tum_vi)"),
    "VN-100": (
        0.0035 * _DEG,  # 0.0035 deg/s/sqrt(Hz) = 6.11e-5 rad/s/sqrt(Hz)
        0.14e-3 * _G0,  # 0.14 mg/sqrt(Hz) = 1.373e-3 m/s^2/sqrt(Hz)
        *VN100_BIAS_RW_FALLBACK,
        "VN-100, VectorNav datasheet (white noise); bias random walks not published: "
        "lio's 'consumer' preset (4e-5 rad/s^2/sqrt(Hz), 6e-4 m/s^3/sqrt(Hz))",
    ),
    # The PyShoe data set's own zero-velocity-aided INS runs on these files with per-sample process
    # noise 0.5 deg/s (gyro) and 0.5 m/s^2 (acc) at 200 Hz: densities 10x (gyro) and 26x (acc) the
    # datasheet's, which cover the shocks of a foot-mounted sensor.
    "VN-100 foot-mounted (PyShoe)": (
        0.5 * _DEG / math.sqrt(200.0),
        0.5 / math.sqrt(200.0),
        *VN100_BIAS_RW_FALLBACK,
        "VN-100 on a foot: the PyShoe INS's process noise (0.5 deg/s, 0.5 m/s^2 per 200 Hz sample; the "
        "datasheet's white noise is 6.1e-5 rad/s/sqrt(Hz), 1.37e-3 m/s^2/sqrt(Hz)); bias random walks: "
        "lio's 'consumer' preset",
    ),
}


def imu_noise_attr(sensor: str) -> dict[str, Any]:
    """The ``imu_noise`` attribute of a sensor of :data:`SENSOR_NOISE`."""
    if sensor not in SENSOR_NOISE:
        raise LioError(f"unknown sensor {sensor!r}; known: {', '.join(SENSOR_NOISE)}", field="imu_noise")
    n_g, n_a, k_g, k_a, source = SENSOR_NOISE[sensor]
    return {**dict(zip(IMU_NOISE_KEYS, (n_g, n_a, k_g, k_a), strict=True)), "source": source}
