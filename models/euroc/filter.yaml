# The filter configuration tuned for models/euroc (lio filter / evaluate --config; the default
# when --checkpoint euroc is given without --config). How it was made: models/euroc/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 13.623122853029587
  meas_cov_scale: 0.468648374236153
  update_rate_hz: 10
  gate_chi2: 15.418126640738686
  scale_states: false
smoother:
  imu:
    noise_scale: 120.08362827599854
  meas_cov_scale: 34.439980549935406
  robust_kernel: huber
  meas_rate_hz: 5.0
