# The filter configuration tuned for models/tumvi (lio filter / evaluate --config; the default
# when --checkpoint tumvi is given without --config). How it was made: models/tumvi/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 1.198184512601387
  meas_cov_scale: 2.046896396312667
  update_rate_hz: 5
  gate_chi2: 24.815294187334548
