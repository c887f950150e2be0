# The filter configuration tuned for models/sim (lio filter / evaluate --config; the default
# when --checkpoint sim is given without --config). How it was made: models/sim/MODEL_CARD.md
ekf:
  imu:
    noise_scale: 0.6218230782016851
  meas_cov_scale: 21.023308743480115
  update_rate_hz: 50
  gate_chi2: 157.49660458753468
smoother:
  imu:
    noise_scale: 0.3499783268530936
  meas_cov_scale: 86.46381904687803
