# Benchmark `pyshoe` (lio benchmark pyshoe; schema in lio/benchmark.py; configurations by shipped name, the data source relative to the working folder):
# a foot-mounted IMU walking, running and climbing in a Vicon room (42 trials, 200 Hz).
name: pyshoe
description: foot-mounted IMU with Vicon positions (PyShoe / UofT data set, 42 trials)
data:
  convert: {format: pyshoe, source: ../shared/data/pyshoe_vicon, seed: 0}
  licence: MIT (PyShoe data as redistributed in mtahakoroglu/gait-driven-inertial-navigation-dataset;
    Wagstaff, Peretroukhin, Kelly, IEEE Sensors Journal 2020, doi:10.21227/v1z6-9z84)
split: null                    # the converter's seeded 8:1:1 split (seed 0: 34 / 4 / 4 trials)
models:                        # trained at the same budget: same data, recipe, loss and epochs
  # The small budget scales each architecture down to train on 2 CPU cores in minutes: IONext to
  # small's widths, which a swapped-in model with the same options (widths, depths)
  # takes too; budget_options shrink the others (the page lists every model's size). The full
  # budget trains every model at its published size.
  - {name: ionext, model: ionext}
  - {name: resnet_tlio, model: resnet_tlio}
  - {name: ronin_resnet, model: ronin_resnet}
  - {name: ronin_lstm, model: ronin_lstm, budget_options: {small: {hidden_size: 32, num_layers: 2}}}
  - {name: ronin_tcn, model: ronin_tcn, budget_options: {small: {channels: [8, 16, 32, 32, 16, 8]}}}
  - {name: imunet, model: imunet, budget_options: {small: {stem_width: 16, widths: [16, 16, 32, 64, 128, 256]}}}
  - name: rnin
    model: rnin
    budget_options:
      small: {widths: [16, 32, 64, 128], depths: [1, 1, 1, 1], code_channels: 32, lstm_size: 64, fc_dim: 64, seq_len: 5}
  - {name: eqnio, model: eqnio, budget_options: {small: {frame_hidden: 16}}}
  - {name: ctin, model: ctin, budget_options: {small: {d_model: 32, heads: 1, key_groups: 2, decoder_layers: 1, d_ff: 128}}}
  - {name: imot, model: imot, budget_options: {small: {particles: 16, heads: 2, encoder_layers: 1, decoder_layers: 1, ffn_ratio: 1}}}
  - {name: sbiptvt, model: sbiptvt, budget_options: {small: {d_model: 64, layers: 2}}}
budgets:
  small: {train: small, max_epochs: 8}
  full: {train: ionext}
filter: {tune_trials: 20, tune_methods: [ekf, smoother], tune_each: true, config: null,   # lio tune per model and
         select: one_se,   # method: a trial replaces the base config only beyond one standard error;
         space: tune/physical,   # a small physical space;
         folds: 5}   # the pretrained model's filter selected on all 38 non-test trials out-of-fold (5 folds)
methods: [network, network_ekf_att, ekf, smoother, motionless, imu_only]   # the last two: sanity baselines
workers: 2
pretrained: ionext
