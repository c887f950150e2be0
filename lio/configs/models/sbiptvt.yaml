# SBIPTVT: no published recipe (nor architecture) is known. This file is lio's common recipe (ionext)
# with the model swapped, the same as `lio train ionext --set model.name=sbiptvt`.
#   lio train models/sbiptvt --data DATA_DIR --out runs/sbiptvt
model:
  name: sbiptvt
  options: {}
data:
  dir: null
  orientation_source: gt
  window_s: 1.0
  stride_samples: 10
  val_stride_samples: 10
  random_shift: true
  augment: {yaw: true, gyro_bias_rad_s: 0.05, acc_bias_m_s2: 0.2, gravity_tilt_deg: 5.0}
  num_workers: 2
optim:
  batch_size: 512
  lr: 1.0e-4
  weight_decay: 0.0
  max_epochs: 100
  nll_start_epoch: 10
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
