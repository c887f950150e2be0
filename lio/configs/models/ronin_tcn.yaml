# RoNIN TCN with RoNIN's published training (Sachini/ronin ronin_lstm_tcn.py, temporal_model_defaults.json):
# 400-sample windows, step 100 with a random shift, random horizontal rotation, Adam 3e-4, batch 72,
# ReduceLROnPlateau(0.75, 10).
#   lio train models/ronin_tcn --data DATA_DIR --out runs/ronin_tcn
# Differences lio cannot avoid: RoNIN's loss is GlobalPosLoss('part', history=253), the MSE of 253-frame position increments, on per-frame 2-D velocity targets; lio's windows
# carry one 3-D window-mean velocity, so the loss is lio's MSE on the window mean (the frame-mean
# adapter, network/sequence_adapter.py). NLL never starts: calibrate the covariance with `lio calibrate`.
model:
  name: ronin_tcn
  options: {window: 400}
data:
  dir: null
  orientation_source: gt
  window_s: 2.0           # 400 samples at 200 Hz
  stride_samples: 100
  val_stride_samples: 100
  random_shift: true      # RoNIN: random_shift = step // 2
  augment: {yaw: true, gyro_bias_rad_s: 0.0, acc_bias_m_s2: 0.0, gravity_tilt_deg: 0.0}  # RandomHoriRotateSeq only
  num_workers: 2
optim:
  batch_size: 72
  lr: 3.0e-4
  weight_decay: 0.0
  max_epochs: 100         # RoNIN's epoch budget is not part of the reference; lr < min_lr stops earlier
  nll_start_epoch: 1000000  # MSE only, as RoNIN
  plateau_factor: 0.75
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
