# The filter configuration tuned for models/sim (lio filter / evaluate --config; the default
# when --checkpoint sim is given without --config). How it was made: models/sim/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 0.12360645812844784
  meas_cov_scale: 0.8412181880004304
  update_rate_hz: 5
  gate_chi2: 19.92157479154594
