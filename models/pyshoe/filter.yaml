# The filter configuration tuned for models/pyshoe (lio filter / evaluate --config; the default
# when --checkpoint pyshoe is given without --config). How it was made: models/pyshoe/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 0.6218230782016851
  meas_cov_scale: 21.023308743480115
  update_rate_hz: 50
  gate_chi2: 157.49660458753468
smoother:
  imu:
    noise_scale: 0.6218230782016851
  meas_cov_scale: 21.023308743480115
  robust_kernel: huber
