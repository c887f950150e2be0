# The filter configuration tuned for the pretrained model pyshoe (lio filter / evaluate --config; the default
# when --checkpoint pyshoe is given without --config). How it was made: its MODEL_CARD.md
ekf:
  imu:
    noise_scale: 1.0
  meas_cov_scale: 10.0
  update_rate_hz: 20
  gate_chi2: 11.345
smoother:
  imu:
    noise_scale: 0.62739276022936
  meas_cov_scale: 5.599223654063343
  robust_kernel: none
  meas_rate_hz: 2.0
