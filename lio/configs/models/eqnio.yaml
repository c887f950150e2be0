# EqNIO's published TLIO recipe (eq_o2_frame_fullCov, TLIO training): 1 s windows at 20 Hz (stride 10 at
# 200 Hz), batch 1024, Adam 1e-4, 50 epochs, MSE for 10 epochs then Gaussian NLL (TLIO detaches log sigma
# instead: optim.nll_start_epoch is lio's closest switch), TLIO's yaw / bias / gravity-tilt augmentation.
#   lio train models/eqnio --data DATA_DIR --out runs/eqnio
model:
  name: eqnio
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
  batch_size: 1024
  lr: 1.0e-4
  weight_decay: 0.0
  max_epochs: 50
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
