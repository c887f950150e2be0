# The filter configuration tuned for models/tumvi (lio filter / evaluate --config; the default
# when --checkpoint tumvi is given without --config). How it was made: models/tumvi/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 0.8993930726120073
  meas_cov_scale: 1.7489966737814584
  update_rate_hz: 8
  gate_chi2: 663.1669581580443
smoother:
  imu:
    noise_scale: 1.0
  meas_cov_scale: 1.0
