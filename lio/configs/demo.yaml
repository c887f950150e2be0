# The small IONext that `lio demo` trains on its simulated data set (a few minutes on 2 CPU cores).
# Same recipe as ionext (MSE warm-up, then Gaussian NLL for the covariance), scaled
# down: widths 24-192 instead of 96-768, one block per stage but two in the third, batch 128,
# a 30x higher learning rate for the short schedule (16 epochs, NLL from epoch 6).
#   lio train demo --data lio_demo/data --out runs/demo
model:
  name: ionext
  options: {widths: [24, 48, 96, 192], depths: [1, 1, 2, 1]}
data:
  dir: null               # set by the demo (or --data)
  orientation_source: gt
  stride_samples: 10
  val_stride_samples: 20
  num_workers: 0          # the windows are memory-mapped: loading in the main process is fastest here
optim:
  batch_size: 128
  lr: 3.0e-3
  max_epochs: 16
  nll_start_epoch: 6
  plateau_patience: 3
  checkpoint_every_n_steps: 1000
  seed: 0
trainer:
  accelerator: cpu
  devices: 1
  threads: 1              # robust on a shared machine (two threads collapse when another process is busy)
