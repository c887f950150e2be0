# Benchmark `pyshoe` (lio benchmark pyshoe; schema in lio/benchmark.py; paths relative to the repository root):
# a foot-mounted IMU walking, running and climbing in a Vicon room (42 trials, 200 Hz).
name: pyshoe
description: foot-mounted IMU with Vicon positions (PyShoe / UofT data set, 42 trials)
data:
  convert: {format: pyshoe, source: ../shared/data/pyshoe_vicon, seed: 0}
  licence: MIT (PyShoe data as redistributed in mtahakoroglu/gait-driven-inertial-navigation-dataset;
    Wagstaff, Peretroukhin, Kelly, IEEE Sensors Journal 2020, doi:10.21227/v1z6-9z84)
split: null                    # the converter's seeded 8:1:1 split (seed 0: 34 / 4 / 4 trials)
models:
  - {name: ionext, model: ionext}
  - {name: resnet_tlio, model: resnet_tlio}
budgets:
  small: {train: configs/small.yaml, max_epochs: 8}
  full: {train: configs/ionext.yaml}
filter: {tune_trials: 12, tune_methods: [ekf], config: null}
methods: [network, network_ekf_att, ekf, smoother]
workers: 2
pretrained: ionext
