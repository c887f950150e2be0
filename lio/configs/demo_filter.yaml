# The filter settings `lio demo` runs with (`lio filter / evaluate --config`). EKF values from
#   lio simulate /tmp/simA --sequences 30 --duration 60 --seed 7
#   lio tune /tmp/simA --checkpoint lio_demo/model/checkpoints/best.ckpt --split train --trials 30 --methods ekf
# i.e. tuned with the seed-0 demo network on 24 simulated walks that neither the network nor the
# demo's test split contain (ATE x100: network 7.87, EKF with the defaults 7.44, with these 7.15).
# On 24 further unseen walks (--seed 8): network 6.91, EKF with the defaults 6.52, with these 6.73.
# On the val splits of `lio demo --seed 0/1/2` (each with its own network): network 8.01 / 5.09 /
# 6.43, EKF with these 6.41 / 5.97 / 5.69. The earlier values (meas_cov_scale 62 at 5 Hz, gate 3.4)
# did best with the seed-0 network (7.00, 6.35, 6.32) but failed with the others (10.15, 10.68).
# They weight the network's 1 s velocities lightly (meas_cov_scale 50) against an IMU trusted
# beyond its noise model (noise_scale 0.18), with loose gating.
ekf:
  imu:
    noise_scale: 0.1838
  meas_cov_scale: 50.12
  update_rate_hz: 25
  gate_chi2: 253.6
