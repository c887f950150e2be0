# lio tune's default search space: per method, the parameters it tunes. Each parameter is a dotted
# path into the --config document (the sections ekf:, smoother:, velocity_rts: of lio filter --config),
# a kind and its range:
#   log_float  low .. high, sampled on a log scale (scales, densities, thresholds)
#   float      low .. high
#   int        low .. high (inclusive)
#   categorical  choices: [a, b, ...]
#   divisor    the divisors of the data's IMU rate in low .. high (update rates)
# A file given with --space replaces the list of every method it names; the other chosen methods keep
# these. Any config field can be tuned by naming its path, e.g. ekf.init.sigma_b_g_rad_s.
# The smoother's robust kernel on the network factor plays the part of the EKF's chi-square gate.
# The scales span 0.01-1000 (IMU noise) and 0.1-1000 (network covariance): a network whose errors are
# correlated over many overlapping windows is best weighted far below its per-window covariance (on
# the sim benchmark's val split the EKF's best trials lay at meas_cov_scale 750-1000; on EuRoC's the
# smoother's at noise_scale 120-440 with 5 network factors per second).
ekf:
  - {path: ekf.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: ekf.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: ekf.update_rate_hz, kind: divisor, low: 1, high: 50}
  - {path: ekf.gate_chi2, kind: log_float, low: 3.0, high: 1000.0}
smoother:
  - {path: smoother.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: smoother.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: smoother.robust_kernel, kind: categorical, choices: [none, huber, cauchy]}
  - {path: smoother.meas_rate_hz, kind: categorical, choices: [2.0, 5.0, 10.0]}
smoother_fixed_lag:
  - {path: smoother.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: smoother.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: smoother.robust_kernel, kind: categorical, choices: [none, huber, cauchy]}
  - {path: smoother.meas_rate_hz, kind: categorical, choices: [2.0, 5.0, 10.0]}
network_rts:
  - {path: velocity_rts.accel_noise_m_s2_sqrthz, kind: log_float, low: 0.03, high: 3.0}
  - {path: velocity_rts.meas_cov_scale, kind: log_float, low: 0.1, high: 100.0}
