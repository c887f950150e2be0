# The filter configuration tuned for models/euroc (lio filter / evaluate --config; the default
# when --checkpoint euroc is given without --config). How it was made: models/euroc/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 4.430375245218266
  meas_cov_scale: 13.981961408994046
  update_rate_hz: 50
  gate_chi2: 27.829007166108305
