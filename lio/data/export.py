"""Exporters from canonical sequences to formats other tools read.

* :func:`export_euroc` writes the EuRoC/ASL layout (``mav0/imu0/data.csv`` and the 8-column
  ``state_groundtruth_estimate0/data.csv``), so simulated data can feed VIO/IO tools and the
  ``euroc`` converter can be checked by a round trip.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import quat_xyzw_to_wxyz


def _ns(t_s: np.ndarray) -> np.ndarray:
    return np.round(np.asarray(t_s) * 1e9).astype(np.int64)


def export_euroc(seq: Sequence, seq_dir: str | Path) -> Path:
    """Write ``seq`` as ``seq_dir/mav0/...`` in the ASL layout (ns timestamps, q as w, x, y, z)."""
    seq_dir = Path(seq_dir)
    if seq_dir.exists():
        raise LioError("already exists", path=seq_dir)
    imu_dir = seq_dir / "mav0" / "imu0"
    imu_dir.mkdir(parents=True)
    rows = np.column_stack([seq.imu.gyro_rad_s, seq.imu.acc_m_s2])
    header = (
        "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
        "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
    )
    with open(imu_dir / "data.csv", "w") as fh:
        fh.write(header + "\n")
        for t, r in zip(_ns(seq.imu.t_s), rows, strict=True):
            fh.write(f"{t}," + ",".join(f"{x:.17g}" for x in r) + "\n")
    if seq.gt is not None:
        gt_dir = seq_dir / "mav0" / "state_groundtruth_estimate0"
        gt_dir.mkdir(parents=True)
        q = quat_xyzw_to_wxyz(seq.gt.q_wb_xyzw)
        with open(gt_dir / "data.csv", "w") as fh:
            fh.write("#timestamp [ns],p_RS_R_x [m],p_RS_R_y [m],p_RS_R_z [m],q_RS_w [],q_RS_x [],q_RS_y [],q_RS_z []\n")
            for t, p, qq in zip(_ns(seq.gt.t_s), seq.gt.p_w_m, q, strict=True):
                fh.write(f"{t}," + ",".join(f"{x:.17g}" for x in np.concatenate([p, qq])) + "\n")
    return seq_dir
