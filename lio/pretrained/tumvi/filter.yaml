# The filter configuration tuned for the pretrained model tumvi (lio filter / evaluate --config; the default
# when --checkpoint tumvi is given without --config). How it was made: its MODEL_CARD.md
ekf:
  imu:
    noise_scale: 0.8328651008646416
  meas_cov_scale: 1.671196473577091
  update_rate_hz: 5
  gate_chi2: 242.20873037980036
  init:
    sigma_b_g_rad_s: 0.007814565736006049
smoother:
  imu:
    noise_scale: 0.27595393860677003
  meas_cov_scale: 0.10822962069729958
  robust_kernel: none
  meas_rate_hz: 10.0
  init:
    sigma_b_g_rad_s: 0.0002881344836259364
