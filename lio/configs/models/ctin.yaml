# CTIN's published recipe (AAAI 2022, appendix A.2-A.3): window 200, train stride 10 (RoNIN; RIDI 50,
# OxIOD 20) with a random shift, Adam lr 5e-4, weight decay 1e-6, random yaw and bias (acc 0.2 m/s^2,
# gyro 0.05 rad/s) augmentation, velocity and NLL losses trained jointly from the start (nll_start_epoch 0;
# CTIN's integrated-position loss IVL is not in lio), early stopping with patience 30 (here: the plateau
# patience). Batch size and epoch budget are not published: 128 / 300 are assumed.
#   lio train models/ctin --data DATA_DIR --out runs/ctin
model:
  name: ctin
  options: {}
data:
  dir: null
  orientation_source: gt
  window_s: 1.0
  stride_samples: 10
  val_stride_samples: 10
  random_shift: true
  augment: {yaw: true, gyro_bias_rad_s: 0.05, acc_bias_m_s2: 0.2, gravity_tilt_deg: 0.0}
  num_workers: 2
optim:
  batch_size: 128
  lr: 5.0e-4
  weight_decay: 1.0e-6
  max_epochs: 300
  nll_start_epoch: 0
  plateau_patience: 30
  plateau_factor: 0.1
  min_lr: 1.0e-6
  grad_clip_norm: 1.0
  seed: 0
  checkpoint_every_n_steps: 100
trainer:
  accelerator: auto
  devices: 1
  precision: 32-true
