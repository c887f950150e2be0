# lio tune's search space for a network with a stance head (IONext with stance_head: true; see
# docs/architecture.md, section Zero-velocity updates): tune/default's EKF and smoother
# parameters plus the zero-velocity detector, classical (SHOE) or learned, the learned one's
# probability threshold and the erosion of the stance runs. A network without a stance head fails
# every learned trial: use default.yaml.
ekf:
  - {path: ekf.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: ekf.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: ekf.update_rate_hz, kind: divisor, low: 1, high: 50}
  - {path: ekf.gate_chi2, kind: log_float, low: 3.0, high: 1000.0}
  - {path: ekf.zupt.detector, kind: categorical, choices: [shoe, learned]}
  - {path: ekf.zupt.stance_probability, kind: float, low: 0.2, high: 0.8}
  - {path: ekf.zupt.erode_samples, kind: int, low: 0, high: 10}
smoother:
  - {path: smoother.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: smoother.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: smoother.robust_kernel, kind: categorical, choices: [none, huber, cauchy]}
  - {path: smoother.meas_rate_hz, kind: categorical, choices: [2.0, 5.0, 10.0]}
  - {path: smoother.zupt.detector, kind: categorical, choices: [shoe, learned]}
  - {path: smoother.zupt.stance_probability, kind: float, low: 0.2, high: 0.8}
  - {path: smoother.zupt.erode_samples, kind: int, low: 0, high: 10}
