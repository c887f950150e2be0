# Benchmark `euroc` (lio benchmark euroc; schema in lio/benchmark.py; configurations by shipped name, the data source relative to the working folder):
# EuRoC MAV flights (ADIS16448, 200 Hz); six flights are available here (not MH_01 / MH_02).
name: euroc
description: EuRoC MAV flights (micro aerial vehicle, ETH Zurich ASL)
data:
  convert: {format: euroc, source: ../shared/data/euroc}
  licence: EuRoC MAV data set (Burri et al., IJRR 2016, ETH Zurich ASL; research use, see the data set's page)
split:                         # AirIO's roles for the flights we have: it trains on MH_03, MH_05, V2_01,
  train: [MH_05_difficult, V2_01_easy, V2_03_difficult]   #   V2_03 and tests on V1_01, V1_03; MH_03 is val
  val: [MH_03_medium]
  test: [V1_01_easy, V1_03_difficult]   # V1_01's ground-truth orientation is suspected to be off (AirIO)
models:
  - {name: ionext, model: ionext}
  - {name: resnet_tlio, model: resnet_tlio}
budgets:
  small: {train: small, max_epochs: 8}
  full: {train: ionext}
filter: {tune_trials: 20, tune_methods: [ekf, smoother], tune_each: true, config: null,   # lio tune on val per model and
         switches: [ekf.scale_states]}   # method, then the EKF's scale-factor states tried on at the tuned settings
methods: [network, network_ekf_att, ekf, smoother, motionless, imu_only]   # the last two: sanity baselines
workers: 2
pretrained: ionext
