# iMoT's published recipe (AAAI 2025, implementation details): 1 s windows, Adam lr 1e-4, batch 128,
# velocity MSE only (nll_start_epoch >= max_epochs: no NLL phase). Stride, epochs, scheduler and augmentation
# are not published: stride 10, 100 epochs, RoNIN's ReduceLROnPlateau(0.1, 10), no augmentation are assumed.
#   lio train models/imot --data DATA_DIR --out runs/imot
model:
  name: imot
  options: {}
data:
  dir: null
  orientation_source: gt
  window_s: 1.0
  stride_samples: 10
  val_stride_samples: 10
  random_shift: false
  augment: {yaw: false, gyro_bias_rad_s: 0.0, acc_bias_m_s2: 0.0, gravity_tilt_deg: 0.0}
  num_workers: 2
optim:
  batch_size: 128
  lr: 1.0e-4
  weight_decay: 0.0
  max_epochs: 100
  nll_start_epoch: 100
  plateau_patience: 10
  plateau_factor: 0.1
  min_lr: 1.0e-6
  grad_clip_norm: 1.0
  seed: 0
  checkpoint_every_n_steps: 100
trainer:
  accelerator: auto
  devices: 1
  precision: 32-true
