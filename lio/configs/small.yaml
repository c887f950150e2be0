# The small-budget training recipe of the benchmarks (`lio benchmark NAME --budget small`; each
# benchmark sets the epochs): a small IONext, widths 24-192 instead of 96-768, one block per stage
# but two in the third, batch 128, MSE warm-up then Gaussian NLL, a 10x higher learning rate for the
# short schedule. Kept apart from demo (the demo's own, tuned on its simulated walks)
# so that the published benchmarks stay reproducible when the demo's recipe moves.
#   lio train small --data DIR --out RUN
model:
  name: ionext
  options: {widths: [24, 48, 96, 192], depths: [1, 1, 2, 1]}
data:
  dir: null               # set by lio benchmark (or --data)
  orientation_source: gt
  stride_samples: 10
  val_stride_samples: 20
  num_workers: 0          # the windows are memory-mapped: loading in the main process is fastest here
optim:
  batch_size: 128
  lr: 1.0e-3
  max_epochs: 8
  nll_start_epoch: 3
  plateau_patience: 3
  checkpoint_every_n_steps: 1000
  seed: 0
trainer:
  accelerator: cpu
  devices: 1
  threads: 1              # robust on a shared machine (two threads collapse when another process is busy)
