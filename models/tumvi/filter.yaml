# The filter configuration tuned for models/tumvi (lio filter / evaluate --config; the default
# when --checkpoint tumvi is given without --config). How it was made: models/tumvi/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 15.672652709309647
  meas_cov_scale: 29.074411533250753
  update_rate_hz: 8
  gate_chi2: 81.03581178823164
