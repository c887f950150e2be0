"""``lio convert rosbag``: ROS 1 and ROS 2 bags written with ``rosbags`` from a simulated sequence, converted
back; the IMU must come back within 1e-9. Ground truth from each pose message type, the IMU's own
orientation, zero stamps; bad bags and topics fail with one line, leaving nothing."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import lio_error_line

from lio.data.converters import convert
from lio.data.exporters import export_rosbag
from lio.data.sequence import GroundTruth, read_sequence
from lio.data.simulator import simulate_sequence
from lio.errors import LioError
from lio.geometry import Rotation, interpolate_rotations


@pytest.fixture(scope="module")
def sim():
    return simulate_sequence("walk", 10.0, seed=5)


def converted(tmp_path: Path, src: Path, name: str = "out", **options):
    out = convert("rosbag", src, tmp_path / name, progress=False, options=options)
    return [read_sequence(f) for f in sorted(out.glob("*.h5"))]


def assert_same(seq, ref, atol=1e-9):
    assert np.allclose(seq.imu.t_s, ref.imu.t_s, rtol=0, atol=atol)
    assert np.abs(seq.imu.gyro_rad_s - ref.imu.gyro_rad_s).max() < atol
    assert np.abs(seq.imu.acc_m_s2 - ref.imu.acc_m_s2).max() < atol


@pytest.mark.parametrize(
    ("ros", "storage", "bare"), [(1, "", False), (2, "mcap", False), (2, "sqlite3", False), (2, "mcap", True)]
)
def test_round_trip(tmp_path, sim, ros, storage, bare):
    bag = export_rosbag(sim, tmp_path / ("rec.bag" if ros == 1 else "rec"), ros=ros, storage=storage or "mcap")
    src = next(bag.glob("*.mcap")) if bare else bag  # a ROS 2 storage file without its metadata.yaml
    (seq,) = converted(tmp_path, src, imu_topic="/imu", gt_topic="/ground_truth")
    assert_same(seq, sim)
    assert np.abs(seq.gt.p_w_m - sim.gt.p_w_m).max() < 1e-9
    assert np.abs(seq.gt.q_wb_xyzw - sim.gt.q_wb_xyzw).max() < 1e-9
    assert seq.device_q_wb_xyzw is None and seq.attrs["imu_time_source"] == "header.stamp"
    assert seq.attrs["gravity_check_deg"] < 30 and seq.attrs["gt_type"] == "geometry_msgs/msg/PoseStamped"


def write_bag(path: Path, ros: int, topics: dict[str, tuple[str, list]]):
    """A bag of ``{topic: (msgtype, [(stamp_ns, fields_fn(types, header))])}`` messages."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC if ros == 1 else Stores.LATEST)
    types = store.types
    if ros == 1:
        from rosbags.rosbag1 import Writer

        writer, ser = Writer(path), store.serialize_ros1
    else:
        from rosbags.rosbag2 import Writer

        writer, ser = Writer(path, version=9), store.serialize_cdr
    with writer:
        for topic, (msgtype, msgs) in topics.items():
            conn = writer.add_connection(topic, msgtype, typestore=store)
            for ns, make in msgs:
                stamp = types["builtin_interfaces/msg/Time"](sec=ns // 10**9, nanosec=ns % 10**9)
                header = types["std_msgs/msg/Header"](stamp=stamp, frame_id="world", **({"seq": 0} if ros == 1 else {}))
                writer.write(conn, ns + 1000, ser(make(types, header), msgtype))
    return path


def imu_msgs(seq, *, with_orientation: bool):
    def make(i):
        def f(types, header):
            q = seq.gt.q_wb_xyzw[i] if with_orientation else [0.0, 0.0, 0.0, 1.0]
            cov = np.zeros(9) if with_orientation else np.array([-1.0] + [0.0] * 8)
            vec = types["geometry_msgs/msg/Vector3"]
            return types["sensor_msgs/msg/Imu"](
                header=header,
                orientation=types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
                orientation_covariance=cov,
                angular_velocity=vec(*seq.imu.gyro_rad_s[i]),
                angular_velocity_covariance=np.zeros(9),
                linear_acceleration=vec(*seq.imu.acc_m_s2[i]),
                linear_acceleration_covariance=np.zeros(9),
            )

        return f

    ns = np.round(seq.imu.t_s * 1e9).astype(np.int64) + 7 * 10**9
    return [(int(n), make(i)) for i, n in enumerate(ns)], ns


def gt_msgs(seq, msgtype: str):
    v_body = Rotation.from_quat(seq.gt.q_wb_xyzw).inv().apply(seq.gt.v_w_m_s)  # Odometry twist: child frame

    def make(i):
        def f(types, header):
            p, q = seq.gt.p_w_m[i], seq.gt.q_wb_xyzw[i]
            point = types["geometry_msgs/msg/Point"](x=p[0], y=p[1], z=p[2])
            quat = types["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3])
            pose = types["geometry_msgs/msg/Pose"](position=point, orientation=quat)
            if msgtype.endswith("TransformStamped"):
                tr = types["geometry_msgs/msg/Vector3"](x=p[0], y=p[1], z=p[2])
                tf = types["geometry_msgs/msg/Transform"](translation=tr, rotation=quat)
                return types[msgtype](header=header, child_frame_id="imu", transform=tf)
            pwc = types["geometry_msgs/msg/PoseWithCovariance"](pose=pose, covariance=np.zeros(36))
            if msgtype.endswith("PoseWithCovarianceStamped"):
                return types[msgtype](header=header, pose=pwc)
            vec = types["geometry_msgs/msg/Vector3"]
            twist = types["geometry_msgs/msg/Twist"](linear=vec(*v_body[i]), angular=vec(0.0, 0.0, 0.0))
            twc = types["geometry_msgs/msg/TwistWithCovariance"](twist=twist, covariance=np.zeros(36))
            return types[msgtype](header=header, child_frame_id="imu", pose=pwc, twist=twc)

        return f

    ns = np.round(seq.gt.t_s[::4] * 1e9).astype(np.int64) + 7 * 10**9
    return [(int(n), make(4 * i)) for i, n in enumerate(ns)]


@pytest.mark.parametrize(
    ("ros", "msgtype"),
    [
        (1, "nav_msgs/msg/Odometry"),
        (2, "nav_msgs/msg/Odometry"),
        (2, "geometry_msgs/msg/TransformStamped"),
        (1, "geometry_msgs/msg/PoseWithCovarianceStamped"),
    ],
)
def test_ground_truth_types_and_imu_orientation(tmp_path, sim, ros, msgtype):
    imu, _ = imu_msgs(sim, with_orientation=True)
    name = "rec.bag" if ros == 1 else "rec"
    topics = {"/imu/data": ("sensor_msgs/msg/Imu", imu), "/vicon": (msgtype, gt_msgs(sim, msgtype))}
    bag = write_bag(tmp_path / name, ros, topics)
    (seq,) = converted(tmp_path, bag, imu_topic="/imu/data", gt_topic="/vicon")
    assert np.allclose(seq.imu.t_s - 7.0, sim.imu.t_s, atol=1e-9)
    assert np.abs(seq.imu.acc_m_s2 - sim.imu.acc_m_s2).max() < 1e-9
    assert np.abs(seq.gt.p_w_m - sim.gt.p_w_m[::4]).max() < 1e-9 and len(seq.gt) == len(sim.gt.t_s[::4])
    if msgtype.endswith("Odometry"):
        assert np.abs(seq.gt.v_w_m_s - sim.gt.v_w_m_s[::4]).max() < 1e-9  # twist rotated into the world
    else:
        assert seq.gt.v_w_m_s is None
    # the IMU's orientation is R_wb in a z-up world: kept as device/q_xyzw
    rel = Rotation.from_quat(seq.device_q_wb_xyzw).inv() * interpolate_rotations(
        sim.imu.t_s, sim.gt.t_s, sim.gt.q_wb_xyzw
    )
    assert rel.magnitude().max() < 1e-6
    assert seq.attrs["device_orientation"].startswith("sensor_msgs/Imu orientation (as R_wb")
    assert seq.attrs["gt_type"] == msgtype


def test_zero_stamps_use_receive_time(tmp_path, sim):
    imu, ns = imu_msgs(sim, with_orientation=False)
    bag = write_bag(tmp_path / "z.bag", 1, {"/imu": ("sensor_msgs/msg/Imu", [(0, make) for _, make in imu])})
    with pytest.raises(LioError, match="only 0 s of IMU data|duplicate"):  # every stamp and receive time 0
        converted(tmp_path, bag, imu_topic="/imu")
    from rosbags.rosbag1 import Writer
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS1_NOETIC)
    types = store.types
    zero = types["builtin_interfaces/msg/Time"](sec=0, nanosec=0)
    with Writer(tmp_path / "z2.bag") as w:
        conn = w.add_connection("/imu", "sensor_msgs/msg/Imu", typestore=store)
        for (_, make), n in zip(imu, ns, strict=True):
            header = types["std_msgs/msg/Header"](seq=0, stamp=zero, frame_id="")
            w.write(conn, int(n), store.serialize_ros1(make(types, header), "sensor_msgs/msg/Imu"))
    (seq,) = converted(tmp_path, tmp_path / "z2.bag", "out2", imu_topic="/imu")
    assert "receive time" in seq.attrs["imu_time_source"]
    assert np.allclose(seq.imu.t_s - 7.0, sim.imu.t_s, atol=1e-9)
    assert seq.gt is None and seq.device_q_wb_xyzw is None


def test_bad_bags_and_topics_one_line_nothing_left(tmp_path, capsys, sim):
    bag = export_rosbag(sim, tmp_path / "rec.bag", ros=1)
    parent = tmp_path / "out"
    parent.mkdir()
    out = str(parent / "conv")
    err = lio_error_line(["convert", "rosbag", str(bag), out], capsys)
    assert "--imu-topic" in err and "/imu (2001 messages)" in err
    err = lio_error_line(["convert", "rosbag", str(bag), out, "--imu-topic", "/imu0"], capsys)
    assert "/imu0" in err and "/ground_truth (geometry_msgs/msg/PoseStamped)" in err
    err = lio_error_line(["convert", "rosbag", str(bag), out, "--imu-topic", "/ground_truth"], capsys)
    assert "expected sensor_msgs/msg/Imu" in err
    err = lio_error_line(["convert", "rosbag", str(bag), out, "--imu-topic", "/imu", "--gt-topic", "/imu"], capsys)
    assert "--gt-topic" in err and "PoseStamped" in err
    err = lio_error_line(["convert", "rosbag", str(bag), out, "--imu-topic", "/imu", "--time-col", "t"], capsys)
    assert "--time-col" in err and "rosbag" in err
    junk = tmp_path / "junk.bag"
    junk.write_bytes(b"#ROSBAG V2.0\n" + bytes(range(256)) * 8)
    err = lio_error_line(["convert", "rosbag", str(junk), out, "--imu-topic", "/imu"], capsys)
    assert "junk.bag" in err and "not a readable ROS bag" in err
    truncated = tmp_path / "cut.bag"
    truncated.write_bytes(bag.read_bytes()[: bag.stat().st_size // 2])
    err = lio_error_line(["convert", "rosbag", str(truncated), out, "--imu-topic", "/imu"], capsys)
    assert "cut.bag" in err
    err = lio_error_line(["convert", "rosbag", str(tmp_path / "x.txt"), out, "--imu-topic", "/imu"], capsys)
    assert "x.txt" in err
    assert list(parent.iterdir()) == []


def test_ground_truth_of_another_body_is_refused(tmp_path, sim):
    q_other = (Rotation.from_quat(sim.gt.q_wb_xyzw) * Rotation.from_euler("x", 90, degrees=True)).as_quat()
    turned = sim.replace(gt=GroundTruth(sim.gt.t_s, sim.gt.p_w_m, q_other))  # a marker body turned 90 deg
    bag = export_rosbag(turned, tmp_path / "rec.bag", ros=1)
    with pytest.raises(LioError, match="ground_truth"):
        converted(tmp_path, bag, imu_topic="/imu", gt_topic="/ground_truth")
    assert not (tmp_path / "out").exists()


def test_folder_of_bags(tmp_path, sim):
    (tmp_path / "bags").mkdir()
    export_rosbag(sim, tmp_path / "bags" / "a.bag", ros=1)
    export_rosbag(sim, tmp_path / "bags" / "b", ros=2)
    seqs = converted(tmp_path, tmp_path / "bags", imu_topic="/imu")
    assert [s.name for s in seqs] == ["a", "b"]
    for s in seqs:
        assert_same(s, sim)


def test_zero_ground_truth_quaternion_is_an_error(tmp_path, sim):
    q = sim.gt.q_wb_xyzw.copy()
    q[10] = 0.0
    bag = export_rosbag(sim.replace(gt=GroundTruth(sim.gt.t_s, sim.gt.p_w_m, q)), tmp_path / "rec.bag", ros=1)
    with pytest.raises(LioError, match=r"/ground_truth orientation: quaternion norm 0 at row 10"):
        converted(tmp_path, bag, imu_topic="/imu", gt_topic="/ground_truth")
