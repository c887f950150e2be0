"""IMU error model of the simulator: white noise, bias instability, bias random walk,
turn-on bias and scale-factor errors, plus an overlapping Allan deviation.

The measured signals are (per axis, body frame)::

    gyro_m(t) = (1 + s_g) * omega_b(t) + b_g(t) + n_g(t)
    acc_m(t)  = (1 + s_a) * f_b(t)     + b_a(t) + n_a(t)
    b(t)      = b_turn_on + b_gm(t) + b_rw(t)

* ``n``: white noise of spectral density ``N`` (``*_noise_density``, unit/sqrt(Hz)); each
  sample at rate ``r`` has standard deviation ``N * sqrt(r)``. Its Allan deviation is
  ``N / sqrt(tau)`` (the "angle / velocity random walk" line of a datasheet).
* ``b_gm``: **bias instability** as a first-order Gauss-Markov process
  ``db = -b / T dt + q dW`` with correlation time ``T`` (``*_bias_correlation_time_s``),
  started from its stationary distribution. The model parameter ``B``
  (``*_bias_instability``) is the datasheet number, i.e. the *height of the Allan-deviation
  floor*: the process's stationary standard deviation is ``B / 0.6174``, because the Allan
  deviation of a Gauss-Markov process peaks at ``0.6174 sigma`` at ``tau = 1.89 T``.
  Discretised exactly: ``b[k+1] = exp(-dt/T) b[k] + sigma sqrt(1 - exp(-2 dt/T)) w[k]``.
* ``b_rw``: bias **random walk** of density ``K`` (unit/s/sqrt(Hz)); starts at zero, its
  increment per sample has standard deviation ``K sqrt(dt)``; Allan deviation ``K sqrt(tau/3)``.
* ``b_turn_on``: constant per run (per sequence), drawn from N(0, sigma^2) per axis.
* ``s``: per-axis scale-factor errors from N(0, sigma^2); 0 switches them off.

Every field is in SI units (rad, s, m) and ``0`` switches that term off.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from lio.config import NonNegativeFloat, PositiveFloat, lio_config
from lio.errors import LioError

__all__ = [
    "ImuErrorModel",
    "IMU_GRADES",
    "GM_ADEV_PEAK_RATIO",
    "GM_ADEV_PEAK_TAU_RATIO",
    "ImuErrors",
    "get_imu_grade",
    "sample_imu_errors",
    "apply_imu_errors",
    "allan_deviation",
]

#: Peak of the Allan deviation of a first-order Gauss-Markov process, in units of its sigma,
#: ``max_x sqrt((2x - 3 + 4 e^-x - e^-2x) / x^2)``, reached at ``tau = 1.8927 T``.
GM_ADEV_PEAK_RATIO = 0.6173643
GM_ADEV_PEAK_TAU_RATIO = 1.8927

_DEG = np.pi / 180.0
_DEG_H = _DEG / 3600.0  # deg/h -> rad/s
_UG = 9.80665e-6  # micro-g -> m/s^2
_MG = 9.80665e-3  # milli-g -> m/s^2


@lio_config
class ImuErrorModel:
    """Documented IMU error densities, SI units; see the module docstring for the equations."""

    gyro_noise_density_rad_s_sqrthz: NonNegativeFloat = 0.0
    """White rate noise N_g [rad/s/sqrt(Hz)] (ARW; deg/sqrt(h) = 60 x deg/s/sqrt(Hz))."""
    acc_noise_density_m_s2_sqrthz: NonNegativeFloat = 0.0
    """White acceleration noise N_a [m/s^2/sqrt(Hz)] (VRW)."""
    gyro_bias_instability_rad_s: NonNegativeFloat = 0.0
    """Gyro Allan-deviation floor B_g [rad/s], realised as a Gauss-Markov process."""
    acc_bias_instability_m_s2: NonNegativeFloat = 0.0
    """Accelerometer Allan-deviation floor B_a [m/s^2], realised as a Gauss-Markov process."""
    gyro_bias_random_walk_rad_s2_sqrthz: NonNegativeFloat = 0.0
    """Gyro rate random walk K_g [rad/s^2/sqrt(Hz)] (= rad/s/sqrt(s))."""
    acc_bias_random_walk_m_s3_sqrthz: NonNegativeFloat = 0.0
    """Accelerometer bias random walk K_a [m/s^3/sqrt(Hz)] (= m/s^2/sqrt(s))."""
    gyro_turn_on_bias_sigma_rad_s: NonNegativeFloat = 0.0
    """Per-axis standard deviation of the constant run-to-run gyro bias [rad/s]."""
    acc_turn_on_bias_sigma_m_s2: NonNegativeFloat = 0.0
    """Per-axis standard deviation of the constant run-to-run accelerometer bias [m/s^2]."""
    gyro_scale_error_sigma: NonNegativeFloat = 0.0
    """Per-axis standard deviation of the gyro scale-factor error (0.01 = 1 %)."""
    acc_scale_error_sigma: NonNegativeFloat = 0.0
    """Per-axis standard deviation of the accelerometer scale-factor error."""
    gyro_bias_correlation_time_s: PositiveFloat = 100.0
    """Correlation time T_g of the gyro Gauss-Markov bias [s]."""
    acc_bias_correlation_time_s: PositiveFloat = 100.0
    """Correlation time T_a of the accelerometer Gauss-Markov bias [s]."""

    @property
    def gyro_bias_gm_sigma_rad_s(self) -> float:
        """Stationary standard deviation of the gyro Gauss-Markov bias: ``B_g / 0.6174``."""
        return self.gyro_bias_instability_rad_s / GM_ADEV_PEAK_RATIO

    @property
    def acc_bias_gm_sigma_m_s2(self) -> float:
        """Stationary standard deviation of the accelerometer Gauss-Markov bias: ``B_a / 0.6174``."""
        return self.acc_bias_instability_m_s2 / GM_ADEV_PEAK_RATIO

    def as_dict(self) -> dict[str, float]:
        return {k: float(v) for k, v in asdict(self).items()}

    @property
    def gyro_bias_rw_equivalent_rad_s2_sqrthz(self) -> float:
        """One random-walk density for the gyro bias: ``sqrt(K_g^2 + 2 sigma_gm^2 / T_g)``, the
        Gauss-Markov bias as the random walk it is over times well below its correlation time."""
        return _rw_equivalent(
            self.gyro_bias_random_walk_rad_s2_sqrthz, self.gyro_bias_gm_sigma_rad_s, self.gyro_bias_correlation_time_s
        )

    @property
    def acc_bias_rw_equivalent_m_s3_sqrthz(self) -> float:
        """As :attr:`gyro_bias_rw_equivalent_rad_s2_sqrthz`, for the accelerometer bias."""
        return _rw_equivalent(
            self.acc_bias_random_walk_m_s3_sqrthz, self.acc_bias_gm_sigma_m_s2, self.acc_bias_correlation_time_s
        )


def _rw_equivalent(k: float, sigma_gm: float, tau_s: float) -> float:
    """``db = -b / T dt + q dW`` has stationary variance ``q^2 T / 2``: ``q = sigma sqrt(2 / T)``."""
    return float(np.hypot(k, sigma_gm * np.sqrt(2.0 / tau_s)))


IMU_GRADES: dict[str, ImuErrorModel] = {
    # Smartphone-class 6-axis MEMS (Bosch BMI160 / BMI270, TDK ICM-42688-P, ST LSM6DSO),
    # after the factory trim and the phone OS's own calibration.
    # Datasheets: gyro noise density BMI160 0.007, BMI270 0.008, ICM-42688-P 0.0028 deg/s/sqrt(Hz);
    # accel noise BMI160 180, BMI270 160, ICM-42688-P 70 ug/sqrt(Hz). Bias instability
    # (Allan floor) of such parts is typically 2-10 deg/h and 40-100 ug; zero-rate offsets are
    # +-0.5 deg/s (ICM-42688-P) up to +-3 deg/s (BMI160) raw, a few 0.1 deg/s after calibration;
    # zero-g offsets +-20..40 mg raw, a few mg calibrated; sensitivity tolerance 0.5-1 %.
    "phone": ImuErrorModel(
        gyro_noise_density_rad_s_sqrthz=0.007 * _DEG,  # 1.22e-4 rad/s/sqrt(Hz) (0.42 deg/sqrt(h))
        acc_noise_density_m_s2_sqrthz=150 * _UG,  # 1.47e-3 m/s^2/sqrt(Hz) (0.088 m/s/sqrt(h))
        gyro_bias_instability_rad_s=8.0 * _DEG_H,  # 3.9e-5 rad/s
        acc_bias_instability_m_s2=60 * _UG,  # 5.9e-4 m/s^2
        gyro_bias_random_walk_rad_s2_sqrthz=2e-6,  # ~ +-0.003 deg/s drift over 10 min
        acc_bias_random_walk_m_s3_sqrthz=3e-5,  # ~ +-0.7 mm/s^2 over 10 min
        gyro_turn_on_bias_sigma_rad_s=0.2 * _DEG,  # 3.5e-3 rad/s (calibrated zero-rate offset)
        acc_turn_on_bias_sigma_m_s2=5 * _MG,  # 0.049 m/s^2 (calibrated zero-g offset)
        gyro_scale_error_sigma=0.005,
        acc_scale_error_sigma=0.003,
        gyro_bias_correlation_time_s=100.0,
        acc_bias_correlation_time_s=100.0,
    ),
    # Cheap consumer MEMS (InvenSense MPU-6050 / MPU-9250 class on a hobby board): MPU-9250 gyro
    # 0.01 deg/s/sqrt(Hz), accel 300 ug/sqrt(Hz), zero-rate offset +-5 deg/s, zero-g +-60..80 mg,
    # sensitivity +-3 %; here after a crude start-up calibration, with board/vibration noise added.
    "consumer": ImuErrorModel(
        gyro_noise_density_rad_s_sqrthz=0.015 * _DEG,  # 2.6e-4 rad/s/sqrt(Hz)
        acc_noise_density_m_s2_sqrthz=300 * _UG,  # 2.9e-3 m/s^2/sqrt(Hz)
        gyro_bias_instability_rad_s=30.0 * _DEG_H,  # 1.45e-4 rad/s
        acc_bias_instability_m_s2=200 * _UG,  # 2.0e-3 m/s^2
        gyro_bias_random_walk_rad_s2_sqrthz=1e-5,
        acc_bias_random_walk_m_s3_sqrthz=1e-4,
        gyro_turn_on_bias_sigma_rad_s=1.0 * _DEG,  # 0.0175 rad/s
        acc_turn_on_bias_sigma_m_s2=20 * _MG,  # 0.196 m/s^2
        gyro_scale_error_sigma=0.01,
        acc_scale_error_sigma=0.01,
        gyro_bias_correlation_time_s=50.0,
        acc_bias_correlation_time_s=50.0,
    ),
    # Perfect sensor: the samples are the exact instantaneous angular rate and specific force.
    "ideal": ImuErrorModel(),
}


def get_imu_grade(grade: str | ImuErrorModel) -> ImuErrorModel:
    """An :class:`ImuErrorModel` by grade name (``phone``, ``consumer``, ``ideal``) or as given."""
    if isinstance(grade, ImuErrorModel):
        return grade
    if grade not in IMU_GRADES:
        raise LioError(f"unknown IMU grade {grade!r}; choose one of: {', '.join(IMU_GRADES)}", field="imu_grade")
    return IMU_GRADES[grade]


@dataclass(frozen=True)
class ImuErrors:
    """One realisation of the error model on ``n`` samples (all body frame)."""

    gyro_bias_rad_s: np.ndarray  # (n, 3) total true bias b_g(t)
    acc_bias_m_s2: np.ndarray  # (n, 3) total true bias b_a(t)
    gyro_noise_rad_s: np.ndarray  # (n, 3) white noise
    acc_noise_m_s2: np.ndarray  # (n, 3)
    gyro_turn_on_rad_s: np.ndarray  # (3,)
    acc_turn_on_m_s2: np.ndarray  # (3,)
    gyro_scale: np.ndarray  # (3,) scale-factor errors s_g
    acc_scale: np.ndarray  # (3,)


def _gauss_markov(rng: np.random.Generator, n: int, dt: float, sigma: float, tau_s: float) -> np.ndarray:
    if sigma == 0.0:
        return np.zeros((n, 3))
    from scipy.signal import lfilter

    a = float(np.exp(-dt / tau_s))
    w = rng.standard_normal((n, 3)) * (sigma * np.sqrt(1.0 - a * a))
    x0 = rng.standard_normal(3) * sigma  # stationary start
    w[0] = x0
    return lfilter([1.0], [1.0, -a], w, axis=0)


def _random_walk(rng: np.random.Generator, n: int, dt: float, density: float) -> np.ndarray:
    if density == 0.0:
        return np.zeros((n, 3))
    steps = rng.standard_normal((n, 3)) * (density * np.sqrt(dt))
    steps[0] = 0.0
    return np.cumsum(steps, axis=0)


def sample_imu_errors(model: ImuErrorModel, n: int, rate_hz: float, rng: np.random.Generator) -> ImuErrors:
    """Draw biases, noise and scale errors for ``n`` samples at ``rate_hz`` (vectorised)."""
    dt = 1.0 / float(rate_hz)
    m = model
    g_on = rng.standard_normal(3) * m.gyro_turn_on_bias_sigma_rad_s
    a_on = rng.standard_normal(3) * m.acc_turn_on_bias_sigma_m_s2
    g_s = rng.standard_normal(3) * m.gyro_scale_error_sigma
    a_s = rng.standard_normal(3) * m.acc_scale_error_sigma
    bg = g_on + _gauss_markov(rng, n, dt, m.gyro_bias_gm_sigma_rad_s, m.gyro_bias_correlation_time_s)
    bg = bg + _random_walk(rng, n, dt, m.gyro_bias_random_walk_rad_s2_sqrthz)
    ba = a_on + _gauss_markov(rng, n, dt, m.acc_bias_gm_sigma_m_s2, m.acc_bias_correlation_time_s)
    ba = ba + _random_walk(rng, n, dt, m.acc_bias_random_walk_m_s3_sqrthz)
    ng = rng.standard_normal((n, 3)) * (m.gyro_noise_density_rad_s_sqrthz * np.sqrt(rate_hz))
    na = rng.standard_normal((n, 3)) * (m.acc_noise_density_m_s2_sqrthz * np.sqrt(rate_hz))
    return ImuErrors(bg, ba, ng, na, g_on, a_on, g_s, a_s)


def apply_imu_errors(gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, errors: ImuErrors) -> tuple[np.ndarray, np.ndarray]:
    """Measured ``(gyro, acc)`` from the true body rate and specific force (see module docstring)."""
    gyro = (1.0 + errors.gyro_scale) * gyro_rad_s + errors.gyro_bias_rad_s + errors.gyro_noise_rad_s
    acc = (1.0 + errors.acc_scale) * acc_m_s2 + errors.acc_bias_m_s2 + errors.acc_noise_m_s2
    return gyro, acc


def allan_deviation(x: np.ndarray, rate_hz: float, taus_s: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Overlapping Allan deviation of a rate signal ``x`` (N,) or (N, D) sampled at ``rate_hz``.

    ``AVAR(tau) = sum_k (theta[k+2m] - 2 theta[k+m] + theta[k])^2 / (2 tau^2 (N - 2m))`` with
    ``theta`` the integrated signal and ``tau = m / rate``. ``taus_s`` defaults to ~10 per
    decade up to a ninth of the record. Returns ``(taus_s, adev)`` with adev (T,) or (T, D).
    """
    x = np.asarray(x, dtype=float)
    squeeze = x.ndim == 1
    if squeeze:
        x = x[:, None]
    n = x.shape[0]
    dt = 1.0 / float(rate_hz)
    if taus_s is None:
        m_all = np.unique(np.round(np.logspace(0, np.log10(max(n // 9, 1)), 50)).astype(int))
    else:
        m_all = np.unique(np.maximum(np.round(np.asarray(taus_s, dtype=float) / dt).astype(int), 1))
    m_all = m_all[2 * m_all < n]
    if m_all.size == 0:
        raise LioError("record too short for the requested Allan deviation times", field="taus_s")
    theta = np.concatenate([np.zeros((1, x.shape[1])), np.cumsum(x, axis=0) * dt])
    out = np.empty((m_all.size, x.shape[1]))
    for i, m in enumerate(m_all):
        d = theta[2 * m :] - 2.0 * theta[m:-m] + theta[: -2 * m]
        tau = m * dt
        out[i] = np.sqrt(np.sum(d * d, axis=0) / (2.0 * tau * tau * d.shape[0]))
    taus = m_all * dt
    return taus, (out[:, 0] if squeeze else out)
