# A small, physical search space for selection on cross-validation folds (lio tune --folds): a few scales
# with priors around 1 instead of tune/default's 0.01-1000. The IMU noise densities are the sensor's
# (converters record them) or a preset: a foot's shocks and a handheld's swings may raise them by a few
# times, rarely lower them. The network's covariance is calibrated (lio calibrate --folds) and its
# time-correlated part modelled (ekf.network_bias_*): what is left to scale is the overlap of the windows,
# one every clone interval, between 1 (independent) and the windows per second (20 at 20 Hz).
ekf:
  - {path: ekf.imu.noise_scale, kind: log_float, low: 0.3, high: 30.0}
  - {path: ekf.meas_cov_scale, kind: log_float, low: 1.0, high: 30.0}
  - {path: ekf.gate_chi2, kind: log_float, low: 7.8, high: 100.0}
smoother:
  - {path: smoother.imu.noise_scale, kind: log_float, low: 0.3, high: 30.0}
  - {path: smoother.meas_cov_scale, kind: log_float, low: 0.3, high: 30.0}
  - {path: smoother.robust_kernel, kind: categorical, choices: [none, huber, cauchy]}
