# lio tune's search space for the EKF's learned stance detector alone (a network with a stance head;
# the other settings stay those of --config): its probability threshold and the erosion of the
# stance runs. With zupt_shoe.yaml, the two detectors tuned on equal terms.
ekf:
  - {path: ekf.zupt.stance_probability, kind: float, low: 0.2, high: 0.8}
  - {path: ekf.zupt.erode_samples, kind: int, low: 0, high: 10}
