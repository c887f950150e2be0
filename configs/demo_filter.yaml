# The filter settings `lio demo` runs with (`lio filter / evaluate --config`). EKF values from
#   lio simulate /tmp/simA --sequences 30 --duration 60 --seed 7
#   lio tune /tmp/simA --checkpoint lio_demo/model/checkpoints/best.ckpt --split train --trials 30 --methods ekf
# i.e. tuned with the seed-0 demo network on 24 simulated walks that neither the network nor the demo's
# test split contain (val ATE x100 10.10 -> 9.53). On 24 further unseen walks (--seed 8): network 8.64,
# EKF with the defaults 9.25, with these 8.18. They weight the network's 1 s velocities lightly
# (meas_cov_scale 62 at 5 Hz, tight gating) against an IMU trusted beyond its noise model: the
# network's errors are correlated over many windows, which the filter does not model.
ekf:
  imu:
    noise_scale: 0.1734
  meas_cov_scale: 62.45
  update_rate_hz: 5
  gate_chi2: 3.448
