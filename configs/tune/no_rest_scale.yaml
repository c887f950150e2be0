# configs/tune/no_rest.yaml (recordings that start in motion: the gyro-bias priors are tuned) with the
# EKF's optional scale-factor states as a switch (configs/tune/scale.yaml).
#   lio tune DATA --checkpoint CKPT --space configs/tune/no_rest_scale.yaml
ekf:
  - {path: ekf.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: ekf.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: ekf.update_rate_hz, kind: divisor, low: 1, high: 50}
  - {path: ekf.gate_chi2, kind: log_float, low: 3.0, high: 1000.0}
  - {path: ekf.init.sigma_b_g_rad_s, kind: log_float, low: 1.0e-5, high: 1.0e-2}
  - {path: ekf.scale_states, kind: categorical, choices: [false, true]}
smoother:
  - {path: smoother.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: smoother.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: smoother.robust_kernel, kind: categorical, choices: [none, huber, cauchy]}
  - {path: smoother.meas_rate_hz, kind: categorical, choices: [2.0, 5.0, 10.0]}
  - {path: smoother.init.sigma_b_g_rad_s, kind: log_float, low: 1.0e-5, high: 1.0e-2}
