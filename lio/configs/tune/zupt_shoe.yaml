# lio tune's search space for the EKF's SHOE stance detector alone (the other settings stay those of
# --config): its threshold and the erosion of the stance runs. With zupt_learned.yaml, the two
# detectors tuned on equal terms (README, section on zero-velocity updates).
ekf:
  - {path: ekf.zupt.threshold, kind: log_float, low: 1.0e4, high: 1.0e6}
  - {path: ekf.zupt.erode_samples, kind: int, low: 0, high: 10}
