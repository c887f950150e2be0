# Benchmark `tumvi` (lio benchmark tumvi; schema in lio/benchmark.py; configurations by shipped name, the data source relative to the working folder):
# TUM-VI room sequences, a handheld rig carried by a walking person (BMI160, 200 Hz, mocap truth).
# Only three rooms are available: one each for train, val and test.
name: tumvi
description: TUM-VI rooms 1-3, handheld rig carried by a walking person (mocap ground truth)
data:
  convert: {format: tumvi, source: ../shared/data/tumvi}
  licence: CC BY 4.0 (TUM-VI, Schubert et al., IROS 2018)
split:
  train: [dataset-room1_512]
  val: [dataset-room2_512]
  test: [dataset-room3_512]
models:                        # IONext pretrained on the simulator (models/sim), fine-tuned on room 1;
  - {name: ionext, model: ionext, init_from: sim}   # the same from scratch, and the TLIO ResNet
  - {name: ionext_scratch, model: ionext}           # from scratch, all at the same budget
  - {name: resnet_tlio, model: resnet_tlio}
budgets:                       # one 2-min room to train on: 8 epochs are 168 steps; 60 (stopped at lr < 1e-6
  small: {train: small, max_epochs: 60}   # after ~30) took val ATE 4.69 -> 2.86 m
  full: {train: ionext}
filter: {tune_trials: 20, tune_methods: [ekf, smoother], tune_each: true, config: null,   # lio tune on val per model and
         space: tune/no_rest,   # method; the rooms start in motion: the gyro-bias prior is tuned too;
         switches: [ekf.scale_states],       # then the EKF's scale-factor states tried on at the tuned settings;
         folds: 2}   # the pretrained model's filter selected out-of-fold: each non-test room held out once
methods: [network, network_ekf_att, ekf, smoother, motionless, imu_only]   # the last two: sanity baselines
workers: 2
pretrained: ionext
