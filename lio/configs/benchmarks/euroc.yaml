# Benchmark `euroc` (lio benchmark euroc; schema in lio/benchmark.py; configurations by shipped name, the data source relative to the working folder):
# EuRoC MAV flights (ADIS16448, 200 Hz; ground truth at 200 Hz, V1_01's the recalibrated one); seven flights are
# available here (not MH_01 / MH_02 / MH_04 / V2_02).
name: euroc
description: EuRoC MAV flights (micro aerial vehicle, ETH Zurich ASL)
data:
  convert: {format: euroc, source: ../shared/data/euroc}
  licence: EuRoC MAV data set (Burri et al., IJRR 2016, ETH Zurich ASL; research use, see the data set's page)
split:                         # AirIO's protocol for the flights we have: it trains on MH_03, MH_05, V1_02,
  train: [MH_05_difficult, V1_02_medium, V2_01_easy, V2_03_difficult]   # V2_01, V2_03 (and MH_01) and tests
  val: [MH_03_medium]          # on V1_01, V1_03 (and MH_02, MH_04, V2_02); val: the final model's early stopping
  test: [V1_01_easy, V1_03_difficult]
models:
  - {name: ionext, model: ionext}
  - {name: resnet_tlio, model: resnet_tlio}
budgets:
  small: {train: small, max_epochs: 8}
  full: {train: ionext}
filter: {tune_trials: 20, tune_methods: [ekf, smoother], tune_each: true, config: null,   # lio tune per model and
         switches: [ekf.scale_states],   # method, then the EKF's scale-factor states tried on at the tuned settings;
         space: tune/physical,   # a small physical space;
         folds: 5}   # the pretrained model's filter selected out-of-fold: each of the 5 flights left out once
published:
  source: AirIO (Qiu et al. 2025; its training split, network with ground-truth orientation)
  ate_m:
    AirIO network: {V1_01_easy: 2.917, V1_03_difficult: 3.844}
    AirIO network + EKF: {V1_01_easy: 3.844, V1_03_difficult: 3.050}
    TLIO as re-run by AirIO: {V1_01_easy: 8.576, V1_03_difficult: 3.240}
  note: "AirIO's ATE: RMSE of the position error, no alignment, integrated from the ground-truth initial state (lio's
    ATE in metres is the same). AirIO also trains on MH_01, which is not available here."
methods: [network, network_ekf_att, ekf, smoother, motionless, imu_only]   # the last two: sanity baselines
workers: 2
pretrained: ionext
