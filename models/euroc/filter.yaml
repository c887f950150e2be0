# The filter configuration tuned for models/euroc (lio filter / evaluate --config; the default
# when --checkpoint euroc is given without --config). How it was made: models/euroc/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 10.175937030210246
  meas_cov_scale: 0.7578386991205203
  update_rate_hz: 8
  gate_chi2: 54.90377296674259
smoother:
  imu:
    noise_scale: 86.26905220714896
  meas_cov_scale: 24.973286104060584
  robust_kernel: huber
