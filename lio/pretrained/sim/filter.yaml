# The filter configuration tuned for the pretrained model sim (lio filter / evaluate --config; the default
# when --checkpoint sim is given without --config). How it was made: its MODEL_CARD.md
ekf:
  imu:
    noise_scale: 0.011581841397368817
  meas_cov_scale: 993.5087688162599
  update_rate_hz: 25
  gate_chi2: 26.454998993268937
smoother:
  imu:
    noise_scale: 0.013525482503260997
  meas_cov_scale: 255.16944770214533
  robust_kernel: none
  meas_rate_hz: 5.0
