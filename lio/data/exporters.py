"""Exporters from canonical sequences to formats other tools read.

* :func:`export_euroc` writes the EuRoC/ASL layout (``mav0/imu0/data.csv`` and the 8-column
  ``state_groundtruth_estimate0/data.csv``), so simulated data can feed VIO/IO tools and the
  ``euroc`` converter can be checked by a round trip;
* :func:`export_csv` writes one CSV (:data:`CSV_COLUMNS`) that ``lio convert csv`` reads back with
  :data:`CSV_MAPPING`;
* :func:`export_rosbag` writes a ROS 1 ``.bag`` or a ROS 2 bag (MCAP or SQLite) with ``sensor_msgs/Imu``
  and ``geometry_msgs/PoseStamped`` ground truth, as ``lio convert rosbag`` reads.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import quat_xyzw_to_wxyz
from lio.outputs import atomic_path

#: Columns of :func:`export_csv`: time [s], gyro [rad/s], specific force [m/s^2], ground truth p [m], q_wb.
CSV_COLUMNS = (
    "t_s",
    *(f"gyro_{a}_rad_s" for a in "xyz"),
    *(f"acc_{a}_m_s2" for a in "xyz"),
    *(f"p_{a}_m" for a in "xyz"),
    *(f"q_{a}" for a in "xyzw"),
)
#: The ``lio convert csv`` column mapping of :func:`export_csv`'s files.
CSV_MAPPING = {
    "time_col": "t_s",
    "acc_cols": CSV_COLUMNS[4:7],
    "gyro_cols": CSV_COLUMNS[1:4],
    "gt_p_cols": CSV_COLUMNS[7:10],
    "gt_q_cols": CSV_COLUMNS[10:14],
}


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


def export_csv(seq: Sequence, path: str | Path) -> Path:
    """Write ``seq`` as one CSV of :data:`CSV_COLUMNS` (17 significant digits): a row per timestamp of the
    IMU or the ground truth, the other stream's cells empty where it has no sample at that time."""
    path = Path(path)
    if path.exists():
        raise LioError("already exists", path=path)
    rows: dict[float, list[str]] = {}
    empty = [""] * (len(CSV_COLUMNS) - 1)
    imu = np.column_stack([seq.imu.gyro_rad_s, seq.imu.acc_m_s2])
    for t, r in zip(seq.imu.t_s, imu, strict=True):
        rows.setdefault(float(t), list(empty))[0:6] = [f"{x:.17g}" for x in r]
    if seq.gt is not None:
        gt = np.column_stack([seq.gt.p_w_m, seq.gt.q_wb_xyzw])
        for t, r in zip(seq.gt.t_s, gt, strict=True):
            rows.setdefault(float(t), list(empty))[6:13] = [f"{x:.17g}" for x in r]
    with atomic_path(path) as tmp, open(tmp, "w") as fh:
        fh.write(",".join(CSV_COLUMNS) + "\n")
        for t in sorted(rows):
            fh.write(f"{t:.17g}," + ",".join(rows[t]) + "\n")
    return path


def _ros_msgs(types: dict, t_s: float, frame: str, ros1: bool) -> tuple:
    """(Header, Time) of a stamp at ``t_s`` (integer nanoseconds)."""
    ns = int(round(t_s * 1e9))
    stamp = types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
    kw = {"seq": 0} if ros1 else {}
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame, **kw), ns


def export_rosbag(
    seq: Sequence,
    path: str | Path,
    *,
    ros: int = 2,
    storage: str = "mcap",
    imu_topic: str = "/imu",
    gt_topic: str = "/ground_truth",
) -> Path:
    """Write ``seq`` as a ROS bag: ``ros=1`` a ``.bag`` file, ``ros=2`` a bag folder (``storage`` ``mcap`` or
    ``sqlite3``). IMU as ``sensor_msgs/Imu`` (no orientation: ``orientation_covariance[0] = -1``), ground
    truth as ``geometry_msgs/PoseStamped``; stamps in integer nanoseconds."""
    from rosbags.typesys import Stores, get_typestore

    path = Path(path)
    if path.exists():
        raise LioError("already exists", path=path)
    if ros not in (1, 2) or storage not in ("mcap", "sqlite3"):
        raise LioError(f"ros must be 1 or 2 and storage mcap or sqlite3, got {ros!r}, {storage!r}", path=path)
    store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.LATEST)
    types = store.types
    if ros == 1:
        from rosbags.rosbag1 import Writer as Writer1

        writer: Any = Writer1(path)
        serialize = store.serialize_ros1
    else:
        from rosbags.rosbag2 import StoragePlugin
        from rosbags.rosbag2 import Writer as Writer2

        plugin = StoragePlugin.MCAP if storage == "mcap" else StoragePlugin.SQLITE3
        writer = Writer2(path, version=9, storage_plugin=plugin)
        serialize = store.serialize_cdr
    vec, quat = types["geometry_msgs/msg/Vector3"], types["geometry_msgs/msg/Quaternion"]
    no_cov, cov = np.array([-1.0] + [0.0] * 8), np.zeros(9)
    with writer:
        imu_type = "sensor_msgs/msg/Imu"
        conn = writer.add_connection(imu_topic, imu_type, typestore=store)
        for t, w, a in zip(seq.imu.t_s, seq.imu.gyro_rad_s, seq.imu.acc_m_s2, strict=True):
            header, ns = _ros_msgs(types, t, "imu", ros == 1)
            msg = types[imu_type](
                header=header,
                orientation=quat(x=0.0, y=0.0, z=0.0, w=1.0),
                orientation_covariance=no_cov,
                angular_velocity=vec(x=w[0], y=w[1], z=w[2]),
                angular_velocity_covariance=cov,
                linear_acceleration=vec(x=a[0], y=a[1], z=a[2]),
                linear_acceleration_covariance=cov,
            )
            writer.write(conn, ns, serialize(msg, imu_type))
        if seq.gt is not None:
            pose_type = "geometry_msgs/msg/PoseStamped"
            conn = writer.add_connection(gt_topic, pose_type, typestore=store)
            point = types["geometry_msgs/msg/Point"]
            for t, p, q in zip(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, strict=True):
                header, ns = _ros_msgs(types, t, "world", ros == 1)
                pose = types["geometry_msgs/msg/Pose"](
                    position=point(x=p[0], y=p[1], z=p[2]), orientation=quat(x=q[0], y=q[1], z=q[2], w=q[3])
                )
                writer.write(conn, ns, serialize(types[pose_type](header=header, pose=pose), pose_type))
    return path
