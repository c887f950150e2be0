# An ablation experiment (lio ablate; schema in lio/ablation.py): IONext and its ADM / AGU ablations
# against the TLIO ResNet baseline, each with the three estimators, on one or more data sets.
# Copy this file (`lio configs ablation > ablation.yaml`) into the folder that holds your data and
# runs: relative paths resolve against the file's folder; `train:` may name a shipped config (`ionext`).
#   lio simulate data/sim --sequences 50 --duration 120
#   lio ablate ablation.yaml --out runs/ablation
datasets:                     # canonical data folders with splits.json; `split` is what is evaluated
  - {name: sim, dir: data/sim, split: test}
  # - {name: ronin, dir: data/ronin, split: test}   # three or more data sets add radar_ate/rte/ale.png
  # - {name: ridi, dir: data/ridi, split: test}
methods: [network, ekf, smoother]   # any of network, network_rts, ekf, smoother, smoother_fixed_lag
models:                       # one row block per variant; names label the table and the plots
  - name: ionext
    train: ionext             # a `lio train` config; data.dir becomes each data set
    # checkpoint: runs/ionext/checkpoints/best.ckpt   # or give one: a path, or {sim: path, ronin: path}
  - name: ionext_no_agu
    train: ionext
    model: ionext_no_agu      # registry name (`lio models`); default: the train config's model.name
  - name: ionext_no_adm
    train: ionext
    model: ionext_no_adm
  - name: resnet_tlio
    train: ionext             # same data, loss and recipe; only the network differs
    model: resnet_tlio
    options: {}               # merged over the train config's model.options that this model defines
    # max_epochs: 20          # overrides optim.max_epochs
workers: 2                    # evaluation worker processes (one sequence each)
init: gt                      # filter start: gt, static or device
filter_config: null           # optional YAML with ekf: / smoother: / velocity_rts: sections (lio filter --config)
runs_dir: runs/ablation_runs   # trained runs are kept here; an identical run is reused (or resumed)
