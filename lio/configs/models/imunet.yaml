# IMUNet with its published training (BehnamZeinali/IMUNet RONIN_torch/main.py, the RoNIN pipeline):
# 200-sample windows, step 10 with a random shift, random horizontal rotation, Adam 1e-4, batch 128,
# 300 epochs, MSE on velocity.
#   lio train models/imunet --data DATA_DIR --out runs/imunet
# Differences lio cannot avoid: the target is the 3-D window-mean velocity (IMUNet: 2-D); NLL never
# starts, so calibrate the covariance head with `lio calibrate`.
model:
  name: imunet
  options: {}
data:
  dir: null
  orientation_source: gt
  window_s: 1.0           # 200 samples at 200 Hz; IMUNet's noise layer fixes T = 200
  stride_samples: 10
  val_stride_samples: 10
  random_shift: true
  augment: {yaw: true, gyro_bias_rad_s: 0.0, acc_bias_m_s2: 0.0, gravity_tilt_deg: 0.0}
  num_workers: 2
optim:
  batch_size: 128
  lr: 1.0e-4
  weight_decay: 0.0
  max_epochs: 300
  nll_start_epoch: 1000000  # MSE only
  plateau_factor: 0.1     # RoNIN's ReduceLROnPlateau(0.1, 10)
  plateau_patience: 10
  min_lr: 1.0e-6
  grad_clip_norm: null
  seed: 0
  checkpoint_every_n_steps: 100
trainer:
  accelerator: auto
  devices: 1
  num_nodes: 1
  strategy: auto
  precision: 32-true
