# The filter configuration tuned for the pretrained model euroc (lio filter / evaluate --config; the default
# when --checkpoint euroc is given without --config). How it was made: its MODEL_CARD.md
ekf:
  imu:
    noise_scale: 21.72960840313278
  meas_cov_scale: 0.33665994614803596
  update_rate_hz: 10
  gate_chi2: 802.7980042218879
  scale_states: true
smoother:
  imu:
    noise_scale: 120.08362827599854
  meas_cov_scale: 34.439980549935406
  robust_kernel: huber
  meas_rate_hz: 5.0
