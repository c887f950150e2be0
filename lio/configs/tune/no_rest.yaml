# lio tune search space for recordings that start in motion (no initial rest: the gyro bias is not
# measured at the start, so its prior is all the filter knows of it): tune/default's
# parameters plus the gyro-bias prior sigma of each filter. Too loose a prior lets systematic network
# errors drive the yaw-rate bias (on TUM-VI room 3 the EKF's z bias ran to 1.9 deg/s, yaw 170 deg off,
# against 0.02 deg/s from the ground truth).
#   lio tune DATA --checkpoint CKPT --space tune/no_rest
ekf:
  - {path: ekf.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: ekf.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: ekf.update_rate_hz, kind: divisor, low: 1, high: 50}
  - {path: ekf.gate_chi2, kind: log_float, low: 3.0, high: 1000.0}
  - {path: ekf.init.sigma_b_g_rad_s, kind: log_float, low: 1.0e-5, high: 1.0e-2}
smoother:
  - {path: smoother.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: smoother.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: smoother.robust_kernel, kind: categorical, choices: [none, huber, cauchy]}
  - {path: smoother.meas_rate_hz, kind: categorical, choices: [2.0, 5.0, 10.0]}
  - {path: smoother.init.sigma_b_g_rad_s, kind: log_float, low: 1.0e-5, high: 1.0e-2}
