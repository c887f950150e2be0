# RNIN-VIO's network with its published training (zju3dv/rnin-vio config/default.yaml): 10 consecutive
# 1 s windows 0.05 s apart (1.45 s in all) at 20 Hz, augmentation yaw, bias (acc 0.1 m/s^2, gyro
# 0.002 rad/s), gravity tilt 5 deg, Adam 1e-4, batch 32, MSE (its NLL phase starts after 2000 epochs,
# i.e. never).
#   lio train models/rnin --data DATA_DIR --out runs/rnin
# RNIN resamples to 100 Hz (100-sample windows, step 5); lio keeps the data's rate, so at 200 Hz the
# same spans are sub_window 200 and window 290 (starts 10 samples = 0.05 s apart), T' = 13 instead
# of 7 (a wider LSTM input than RNIN's). Differences lio cannot avoid: the target is the 1.45 s window-mean
# velocity of the step-mean adapter (RNIN: each window's displacement, plus 8 x the MSE of their
# cumulative sum); lio does not subtract gravity or compensate biases in the input (its frame
# convention, docs/architecture.md, section Network frame). Calibrate the covariance head with `lio calibrate`.
model:
  name: rnin
  options: {window: 290, sub_window: 200, seq_len: 10}
data:
  dir: null
  orientation_source: gt
  window_s: 1.45          # 290 samples at 200 Hz
  stride_samples: 10      # 20 Hz at 200 Hz
  val_stride_samples: 10
  random_shift: true
  augment: {yaw: true, gyro_bias_rad_s: 0.002, acc_bias_m_s2: 0.1, gravity_tilt_deg: 5.0}
  num_workers: 2
optim:
  batch_size: 32
  lr: 1.0e-4
  weight_decay: 0.0
  max_epochs: 100         # RNIN's epoch budget is not part of the reference; lr < min_lr stops earlier
  nll_start_epoch: 1000000  # MSE only with RNIN's defaults
  plateau_factor: 0.1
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
