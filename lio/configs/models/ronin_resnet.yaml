# RoNIN ResNet1D with RoNIN's published training (Sachini/ronin ronin_resnet.py): 200-sample windows,
# step 10 with a random shift, random horizontal rotation only, Adam 1e-4, batch 128,
# ReduceLROnPlateau(0.1, 10), MSE on velocity.
#   lio train models/ronin_resnet --data DATA_DIR --out runs/ronin_resnet
# Differences lio cannot avoid: the target is the 3-D window-mean velocity in the yaw-aligned frame
# (RoNIN: 2-D per-window velocity in its heading-agnostic frame); the loss is lio's MSE on it (NLL
# never starts, so the covariance head stays untrained: calibrate it with `lio calibrate`).
model:
  name: ronin_resnet
  options: {}
data:
  dir: null
  orientation_source: gt
  window_s: 1.0           # 200 samples at 200 Hz
  stride_samples: 10
  val_stride_samples: 10
  random_shift: true      # RoNIN: random_shift = step // 2
  augment: {yaw: true, gyro_bias_rad_s: 0.0, acc_bias_m_s2: 0.0, gravity_tilt_deg: 0.0}  # RandomHoriRotate only
  num_workers: 2
optim:
  batch_size: 128
  lr: 1.0e-4
  weight_decay: 0.0
  max_epochs: 100         # RoNIN's epoch budget is not part of the reference; lr < min_lr stops earlier
  nll_start_epoch: 1000000  # MSE only, as RoNIN
  plateau_factor: 0.1
  plateau_patience: 10
  min_lr: 1.0e-6
  grad_clip_norm: null    # RoNIN does not clip
  seed: 0
  checkpoint_every_n_steps: 100
trainer:
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  precision: 32-true
