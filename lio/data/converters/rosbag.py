"""ROS bags: ``lio convert rosbag BAG OUT_DIR --imu-topic T [--gt-topic T]`` (the pure-Python ``rosbags``).

BAG: a ROS 1 ``.bag``, a ROS 2 bag folder (``metadata.yaml``) or its bare ``.db3`` / ``.mcap`` file;
a folder of such bags gives one sequence each (the same topics in all).

* IMU: ``sensor_msgs/Imu`` — ``angular_velocity`` [rad/s] and ``linear_acceleration`` [m/s^2, specific
  force, gravity included per REP 145] in the message's ``frame_id``, which is the body frame; time is
  ``header.stamp`` (``sec + nanosec 1e-9``), or the bag's receive time where every stamp is zero
  (recorded in ``imu_time_source``). Its ``orientation`` becomes ``device/q_xyzw`` unless
  ``orientation_covariance[0] == -1`` (REP: no estimate), or neither it nor its inverse rotates the mean
  specific force to within 30 deg of +z (not a z-up world); ``device_orientation`` says which.
* ground truth (optional): ``geometry_msgs/PoseStamped``, ``PoseWithCovarianceStamped``,
  ``TransformStamped`` (the pose of ``child_frame_id`` in ``header.frame_id``) or ``nav_msgs/Odometry``
  (pose, and ``twist.linear`` in ``child_frame_id`` rotated into the world as ``gt/v``); quaternions are
  ``x, y, z, w`` as in ROS. It must be the IMU's pose in a z-up world (checked against gravity).
* without ``--imu-topic`` the bag's IMU topics are listed in the error (exit 2 from the CLI).
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np

from lio.data.converters._phone import (
    device_orientation,
    safe_name,
    unique_names,
    unit_quaternions,
    with_gravity_check,
)
from lio.data.converters.common import build_sequence
from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import Rotation

DESCRIPTION = "ROS 1 .bag or ROS 2 .db3/.mcap: sensor_msgs/Imu (--imu-topic) + optional pose (--gt-topic)"

OPTIONS = ("imu_topic", "gt_topic")
BAG_SUFFIXES = (".bag", ".db3", ".mcap")
IMU_TYPE = "sensor_msgs/msg/Imu"
GT_TYPES = (
    "geometry_msgs/msg/PoseStamped",
    "geometry_msgs/msg/PoseWithCovarianceStamped",
    "geometry_msgs/msg/TransformStamped",
    "nav_msgs/msg/Odometry",
)


def _is_bag(p: Path) -> bool:
    return (p.is_file() and p.suffix in BAG_SUFFIXES) or (p.is_dir() and (p / "metadata.yaml").is_file())


def discover(src: Path, imu_topic: str | None = None, gt_topic: str | None = None) -> list[tuple[str, Path]]:
    """A bag (file or ROS 2 folder) or a folder of them, one sequence each; without ``imu_topic`` a
    :class:`LioError` lists the first bag's IMU topics."""
    src = Path(src)
    if _is_bag(src):
        bags = [src]
    elif src.is_dir():
        inside_bag_dir = {p for d in src.iterdir() if _is_bag(d) and d.is_dir() for p in d.iterdir()}
        bags = [p for p in sorted(src.iterdir()) if _is_bag(p) and p not in inside_bag_dir]
    else:
        raise LioError(f"not a ROS bag: expected a {', '.join(BAG_SUFFIXES)} file or a ROS 2 bag folder", path=src)
    if not bags:
        raise LioError("no ROS bags (.bag, .db3, .mcap, or folders with metadata.yaml) found", path=src)
    if imu_topic is None:
        with _open(bags[0]) as reader:
            imu = [f"{t} ({n} messages)" for t, (ty, n) in _topics(reader).items() if ty == IMU_TYPE]
        listed = "; ".join(imu) if imu else "none (no sensor_msgs/Imu topic)"
        raise LioError(f"choose --imu-topic; IMU topics in the bag: {listed}", path=bags[0])
    return unique_names([(safe_name(p.stem if p.is_file() else p.name), p) for p in bags])


@contextmanager
def _open(path: Path) -> Iterator[Any]:
    """An open ``rosbags`` AnyReader of the bag; an unreadable bag raises :class:`LioError`."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    try:
        reader = AnyReader([path], default_typestore=get_typestore(Stores.LATEST))
        reader.open()
    except Exception as exc:  # rosbags raises its own error types, and OSError/KeyError on damage
        raise LioError(f"not a readable ROS bag ({type(exc).__name__}: {str(exc)[:120]})", path=path) from None
    try:
        yield reader
    finally:
        reader.close()


def _topics(reader) -> dict[str, tuple[str, int]]:
    return {name: (info.msgtype or "?", info.msgcount) for name, info in reader.topics.items()}


def _messages(reader, path: Path, topic: str, types: tuple[str, ...], option: str):
    """``(receive_time_ns, msgtype, message)`` of ``topic``; :class:`LioError` for a missing topic, another
    message type or a message that does not deserialize."""
    topics = _topics(reader)
    if topic not in topics:
        have = ", ".join(f"{t} ({ty})" for t, (ty, _) in topics.items())
        raise LioError(f"no topic {topic!r} in the bag; it has: {have}", path=path, field=option)
    if topics[topic][0] not in types:
        raise LioError(f"{topic} is {topics[topic][0]}, expected {' or '.join(types)}", path=path, field=option)
    conns = [c for c in reader.connections if c.topic == topic]
    try:
        for conn, t_ns, raw in reader.messages(connections=conns):
            yield t_ns, conn.msgtype, reader.deserialize(raw, conn.msgtype)
    except LioError:
        raise
    except Exception as exc:
        raise LioError(f"unreadable message ({type(exc).__name__}: {str(exc)[:120]})", path=path, field=topic) from None


def _stamp_s(header) -> float:
    return float(header.stamp.sec) + float(header.stamp.nanosec) * 1e-9


def _xyz(v) -> list[float]:
    return [v.x, v.y, v.z]


def _xyzw(q) -> list[float]:
    return [q.x, q.y, q.z, q.w]


def read_imu(reader, path: Path, topic: str) -> dict[str, Any]:
    """Times [s], gyro, acc, orientation (or None) and frame of the IMU topic."""
    stamps, recv, gyro, acc, quat = [], [], [], [], []
    has_orientation = True
    frame = ""
    for t_ns, _, msg in _messages(reader, path, topic, (IMU_TYPE,), "--imu-topic"):
        stamps.append(_stamp_s(msg.header))
        recv.append(t_ns)
        gyro.append(_xyz(msg.angular_velocity))
        acc.append(_xyz(msg.linear_acceleration))
        quat.append(_xyzw(msg.orientation))
        has_orientation &= bool(msg.orientation_covariance[0] != -1.0)
        frame = msg.header.frame_id
    if len(stamps) < 2:
        raise LioError(f"{len(stamps)} messages, expected a recording", path=path, field=topic)
    t = np.asarray(stamps)
    source = "header.stamp"
    if not np.any(t):
        t, source = np.asarray(recv, dtype=np.int64) * 1e-9, "bag receive time (all header stamps are zero)"
    q = np.asarray(quat) if has_orientation else None
    return {"t": t, "gyro": np.asarray(gyro), "acc": np.asarray(acc), "q": q, "frame": frame, "time_source": source}


def read_gt(reader, path: Path, topic: str) -> dict[str, Any]:
    """Times [s], positions, ``q_xyzw`` and (Odometry only) world-frame velocity of the ground-truth topic."""
    t, p, q, v_body = [], [], [], []
    kind, frames = "", ("", "")
    for _, msgtype, msg in _messages(reader, path, topic, GT_TYPES, "--gt-topic"):
        kind = msgtype
        if msgtype.endswith("TransformStamped"):
            pos, rot = msg.transform.translation, msg.transform.rotation
        elif msgtype.endswith("PoseStamped"):
            pos, rot = msg.pose.position, msg.pose.orientation
        else:  # PoseWithCovarianceStamped, Odometry
            pos, rot = msg.pose.pose.position, msg.pose.pose.orientation
        if msgtype.endswith("Odometry"):
            v_body.append(_xyz(msg.twist.twist.linear))
        frames = (msg.header.frame_id, getattr(msg, "child_frame_id", ""))
        t.append(_stamp_s(msg.header))
        p.append(_xyz(pos))
        q.append(_xyzw(rot))
    if len(t) < 2:
        raise LioError(f"{len(t)} messages, expected a trajectory", path=path, field=topic)
    qa = unit_quaternions(np.asarray(q), path=path, field=f"{topic} orientation")
    v = Rotation.from_quat(qa).apply(np.asarray(v_body)) if v_body else None
    return {"t": np.asarray(t), "p": np.asarray(p), "q": qa, "v": v, "type": kind, "frames": frames}


def load(
    name: str, path: Path, imu_rate_hz: float, imu_topic: str | None = None, gt_topic: str | None = None
) -> Sequence:
    path = Path(path)
    if imu_topic is None:
        raise LioError("choose --imu-topic", path=path, field="--imu-topic")
    with _open(path) as reader:
        imu = read_imu(reader, path, imu_topic)
        gt = read_gt(reader, path, gt_topic) if gt_topic is not None else None
    dev_t, dev_q, dev_note = None, None, "none (orientation_covariance[0] == -1)"
    if imu["q"] is not None:
        what = "sensor_msgs/Imu orientation"
        dev_t, dev_q, dev_note = device_orientation(imu["t"], imu["acc"], imu["t"], imu["q"], what=what)
    attrs: dict[str, Any] = {
        "imu_topic": imu_topic,
        "imu_frame_id": imu["frame"],
        "imu_time_source": imu["time_source"],
        "device_orientation": dev_note,
    }
    gt_kw: dict[str, Any] = {}
    if gt is not None:
        attrs.update({"gt_topic": gt_topic, "gt_type": gt["type"], "gt_frames": list(gt["frames"])})
        gt_kw = {"gt_t_s": gt["t"], "gt_p_w_m": gt["p"], "gt_q_wb_xyzw": gt["q"], "gt_v_w_m_s": gt["v"]}
    seq = build_sequence(
        name,
        source=f"rosbag:{path}",
        imu_rate_hz=imu_rate_hz,
        t_imu_s=imu["t"],
        gyro_rad_s=imu["gyro"],
        acc_m_s2=imu["acc"],
        device_t_s=dev_t,
        device_q_wb_xyzw=dev_q,
        notes=f"ROS bag {path.name}: {imu_topic}" + (f", ground truth {gt_topic}" if gt_topic else ""),
        attrs=attrs,
        path=path,
        **gt_kw,
    )
    return seq if gt is None else with_gravity_check(seq, path=path, field=f"{gt_topic} orientation")


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    """Bags have no official lists: None (the driver makes a seeded 8:1:1 split)."""
    return None
