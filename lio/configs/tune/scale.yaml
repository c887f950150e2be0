# lio tune search space with the EKF's optional scale-factor states as a switch (docs/architecture.md,
# section Scale-factor states): tune/default's EKF parameters plus ekf.scale_states, so
# the study may turn them on where they lower the objective on the tuning split. TPE need not try both
# settings near its optimum (on the euroc benchmark's val flight it never tried them on there), so the
# benchmarks score both at the tuned settings instead (filter.switches in benchmarks/*).
# The other methods keep the default space.
#   lio tune DATA --checkpoint CKPT --space tune/scale
ekf:
  - {path: ekf.imu.noise_scale, kind: log_float, low: 0.01, high: 1000.0}
  - {path: ekf.meas_cov_scale, kind: log_float, low: 0.1, high: 1000.0}
  - {path: ekf.update_rate_hz, kind: divisor, low: 1, high: 50}
  - {path: ekf.gate_chi2, kind: log_float, low: 3.0, high: 1000.0}
  - {path: ekf.scale_states, kind: categorical, choices: [false, true]}
