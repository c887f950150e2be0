# The filter configuration tuned for models/sim (lio filter / evaluate --config; the default
# when --checkpoint sim is given without --config). How it was made: models/sim/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 1.0
  meas_cov_scale: 10.0
  update_rate_hz: 20
  gate_chi2: 11.345
