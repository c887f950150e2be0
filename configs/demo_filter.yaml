# The filter settings `lio demo` runs with (`lio filter / evaluate --config`). EKF values from
#   lio simulate /tmp/simA --sequences 30 --duration 60 --seed 7
#   lio tune /tmp/simA --checkpoint lio_demo/model/checkpoints/best.ckpt --split train --trials 30 --methods ekf
# on 24 simulated walks that neither the network nor the demo's test split contain (found with an
# earlier demo network; they still do best). With the seed-0 demo network of configs/demo.yaml,
# ATE x100 on those walks: network 7.87, EKF with the defaults 7.44, with these 7.00 (the same tune
# rerun with this network reached 7.15: noise_scale 0.18, meas_cov_scale 50, 25 Hz, gate 254).
# On 24 further unseen walks (--seed 8): network 6.91, EKF with the defaults 6.52, with these 6.35
# (the rerun's values 6.73). They weight the network's 1 s velocities lightly (meas_cov_scale 62 at
# 5 Hz, tight gating) against an IMU trusted beyond its noise model: the network's errors are
# correlated over many windows, which the filter does not model.
ekf:
  imu:
    noise_scale: 0.1734
  meas_cov_scale: 62.45
  update_rate_hz: 5
  gate_chi2: 3.448
