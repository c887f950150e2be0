# The filter configuration tuned for models/euroc (lio filter / evaluate --config; the default
# when --checkpoint euroc is given without --config). How it was made: models/euroc/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 28.47965874444134
  meas_cov_scale: 1.265754504328919
  update_rate_hz: 8
  gate_chi2: 177.17656743240724
