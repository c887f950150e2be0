"""TLIO, RNIN-VIO, EuRoC and PyShoe converters on tiny synthetic data sets.

Each test writes a few seconds of a known motion in the data set's ORIGINAL format, with its
traps (TLIO: world-frame IMU, microseconds; RNIN: non-uniform times, wxyz, columns in any
order, VIO bias; EuRoC: nanoseconds, wxyz, 17- or 8-column ground truth at 20 Hz; PyShoe:
z-down sensor, left-handed Vicon, no orientation), converts it with ``convert`` and checks the
canonical result against the truth put in.

The motion (``truth``): 1 s at rest, then the body ramps up (over 1 s, C2-smooth) to a circle of
radius R_CIRCLE at OMEGA rad/s, always facing along the path, with a constant roll/pitch tilt.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import scipy.io

from filter.noise import IMU_NOISE_PRESETS
from lio.data.converters import convert
from lio.data.converters import pyshoe as pyshoe_mod
from lio.data.sequence import IMU_NOISE_KEYS, read_sequence
from lio.data.splits import read_splits
from lio.errors import LioError
from lio.geometry import Rotation, interpolate_rotations, quat_xyzw_to_wxyz

G = 9.81
OMEGA, R_CIRCLE, RAMP_S, REST_S, YAW0 = 0.5, 1.0, 1.0, 1.0, 0.4
TILT = Rotation.from_euler("xy", [0.15, -0.1])
RATE = 200.0


# ----------------------------------------------------------------------------- truth


def _phase(t):
    """Path angle: 0 at rest, C2 ramp to rate OMEGA over RAMP_S, then constant rate."""
    x = np.clip(np.asarray(t, dtype=float) - REST_S, 0.0, None)
    ramp = x / 2 - RAMP_S / (2 * np.pi) * np.sin(np.pi * np.minimum(x, RAMP_S) / RAMP_S)
    after = RAMP_S / 2 + (x - RAMP_S)
    return OMEGA * np.where(x <= RAMP_S, ramp, after)


def _pos(t):
    ph = _phase(t)
    return np.stack([R_CIRCLE * np.cos(ph), R_CIRCLE * np.sin(ph), np.full_like(ph, 1.5)], axis=1)


def _rot(t):
    return Rotation.from_euler("z", (YAW0 + _phase(t))[:, None]) * TILT


def truth(t):
    """(R_wb, p, v, a, gyro_b, acc_b) at times ``t`` (numerical derivatives of analytic curves)."""
    t = np.asarray(t, dtype=float)
    h1, h2 = 1e-4, 1e-3
    p = _pos(t)
    v = (_pos(t + h1) - _pos(t - h1)) / (2 * h1)
    a = (_pos(t + h2) - 2 * p + _pos(t - h2)) / h2**2
    r = _rot(t)
    gyro = ((_rot(t - h1).inv() * _rot(t + h1)).as_rotvec()) / (2 * h1)
    acc = r.inv().apply(a + np.array([0.0, 0.0, G]))
    return r, p, v, a, gyro, acc


def rot_err_deg(q1_xyzw, q2_xyzw):
    return np.degrees((Rotation.from_quat(q1_xyzw).inv() * Rotation.from_quat(q2_xyzw)).magnitude())


def check_imu_against_truth(seq, t_offset=0.0, tol_acc=0.02, tol_gyro=2e-3):
    """Body-frame IMU equals the truth; gravity-aligned IMU points up; yaw rate shows in gyro."""
    assert seq.imu_rate_hz == RATE
    assert np.allclose(np.diff(seq.imu.t_s), 1 / RATE, rtol=0, atol=1e-6)
    rel = seq.imu.t_s - t_offset
    r, p, v, a, gyro, acc = truth(rel)
    inner = (rel > 0.05) & (rel < rel[-1] - 0.05)  # filter edge effects
    assert np.abs(seq.imu.acc_m_s2 - acc)[inner].max() < tol_acc
    assert np.abs(seq.imu.gyro_rad_s - gyro)[inner].max() < tol_gyro
    r_gt = interpolate_rotations(seq.imu.t_s, seq.gt.t_s, seq.gt.q_wb_xyzw)
    f_w = r_gt.apply(seq.imu.acc_m_s2)
    rest = rel < REST_S - 0.05
    assert rest.sum() > 20
    assert np.allclose(f_w[rest & inner], [0.0, 0.0, G], atol=tol_acc)  # at rest: +g up
    assert np.allclose((f_w - a)[inner], [0.0, 0.0, G], atol=2 * tol_acc)  # in motion: f = a - g
    w_w = r_gt.apply(seq.imu.gyro_rad_s)
    steady = rel > REST_S + RAMP_S + 0.05
    assert np.allclose(w_w[steady & inner], [0.0, 0.0, OMEGA], atol=tol_gyro)


def check_gt_against_truth(seq, t_offset=0.0, tol_deg=1e-3, tol_p=1e-6):
    r, p, v, *_ = truth(seq.gt.t_s - t_offset)
    assert rot_err_deg(seq.gt.q_wb_xyzw, r.as_quat()).max() < tol_deg
    assert np.abs(seq.gt.p_w_m - p).max() < tol_p
    return v


def no_partial(parent: Path):
    return [p.name for p in parent.iterdir() if p.name.startswith(".") and "partial" in p.name]


# ----------------------------------------------------------------------------- TLIO


def write_tlio_seq(
    folder: Path, t0_s: float, duration_s: float = 4.0, *, order: str = "xyzw", description: bool = True
) -> np.ndarray:
    folder.mkdir(parents=True)
    rel = np.arange(int(duration_s * RATE) + 1) / RATE
    r, p, v, a, gyro, acc = truth(rel)
    q = r.as_quat() if order == "xyzw" else quat_xyzw_to_wxyz(r.as_quat())
    arr = np.column_stack([(t0_s + rel) * 1e6, r.apply(gyro), r.apply(acc), q, p, v])
    np.save(folder / "imu0_resampled.npy", arr)
    if description:
        desc = {
            "columns_name(width)": [
                "ts_us(1)",
                "gyr_compensated_rotated_in_World(3)",
                "acc_compensated_rotated_in_World(3)",
                f"q{order}_World_Device(4)",
                "pos_World_Device(3)",
                "vel_World(3)",
            ],
            "num_rows": int(arr.shape[0]),
            "approximate_frequency_hz": 200.0,
            "t_start_us": float(arr[0, 0]),
            "t_end_us": float(arr[-1, 0]),
        }
        (folder / "imu0_resampled_description.json").write_text(json.dumps(desc))
    return arr


def test_tlio_world_imu_rotated_back_and_official_lists(tmp_path):
    root = tmp_path / "tlio"
    write_tlio_seq(root / "1000", 1.6e3)
    write_tlio_seq(root / "1001", 2.6e3, description=False)
    write_tlio_seq(root / "1002", 3.6e3, order="wxyz")  # a third-party export: qwxyz in the description
    (root / "train_list.txt").write_text("1000\n1002\n")
    (root / "val_list.txt").write_text("9999\n")  # not downloaded: ignored
    (root / "test_list.txt").write_text("1001\n")
    out = convert("tlio", root, tmp_path / "out", progress=False)
    for sid, t0 in (("1000", 1.6e3), ("1001", 2.6e3), ("1002", 3.6e3)):
        seq = read_sequence(out / f"{sid}.h5")
        check_imu_against_truth(seq, t0)
        v = check_gt_against_truth(seq, t0, tol_p=1e-9)
        assert np.abs(seq.gt.v_w_m_s - v).max() < 1e-9
    assert read_sequence(out / "1002.h5").attrs["quaternion_order_read"].startswith("wxyz")
    assert read_splits(out) == {"train": ["1000", "1002"], "val": [], "test": ["1001"]}


def test_tlio_single_folder_and_no_lists(tmp_path):
    write_tlio_seq(tmp_path / "tl" / "77", 10.0)
    out = convert("tlio", tmp_path / "tl" / "77", tmp_path / "out", progress=False)
    assert [p.name for p in out.glob("*.h5")] == ["77.h5"]
    assert "random" in json.loads((out / "splits.json").read_text())["method"]


def test_tlio_errors(tmp_path):
    arr = write_tlio_seq(tmp_path / "a" / "s", 1.0, description=False)
    npy = tmp_path / "a" / "s" / "imu0_resampled.npy"
    # truncated .npy
    raw = npy.read_bytes()
    npy.write_bytes(raw[: len(raw) // 2])
    with pytest.raises(LioError, match="imu0_resampled.npy.*not a readable"):
        convert("tlio", tmp_path / "a", tmp_path / "o1", progress=False)
    # wrong column count
    np.save(npy, arr[:, :16])
    with pytest.raises(LioError, match=r"imu0_resampled.npy.*\(N, 17\)"):
        convert("tlio", tmp_path / "a", tmp_path / "o2", progress=False)
    # non-monotonic time
    bad = arr.copy()
    bad[[10, 11]] = bad[[11, 10]]
    np.save(npy, bad)
    with pytest.raises(LioError, match="imu0_resampled.npy: ts_us: non-monotonic"):
        convert("tlio", tmp_path / "a", tmp_path / "o3", progress=False)
    # NaN in a column
    bad = arr.copy()
    bad[5, 12] = np.nan
    np.save(npy, bad)
    with pytest.raises(LioError, match="imu0_resampled.npy: pos_World_Device: NaN"):
        convert("tlio", tmp_path / "a", tmp_path / "o4", progress=False)
    # a z-down world (e.g. the wrong convention or shifted columns) is refused
    bad = arr.copy()
    bad[:, 4:7] *= -1
    np.save(npy, bad)
    with pytest.raises(LioError, match="acc_compensated_rotated_in_World.*z-up"):
        convert("tlio", tmp_path / "a", tmp_path / "o5", progress=False)
    # description disagrees with the array (truncated)
    np.save(npy, arr)
    (tmp_path / "a" / "s" / "imu0_resampled_description.json").write_text(json.dumps({"num_rows": 5000}))
    with pytest.raises(LioError, match="num_rows.*truncated"):
        convert("tlio", tmp_path / "a", tmp_path / "o6", progress=False)
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 7)) and not no_partial(tmp_path)


# ----------------------------------------------------------------------------- RNIN

BG, BA = np.array([0.01, -0.02, 0.005]), np.array([0.1, -0.05, 0.2])
EXTRA = ["gv_w", "gv_x", "gv_y", "gv_z", "magnet_x", "magnet_y", "magnet_z", "pressure"]


def nonuniform_times(t0, duration_s, seed):
    rng = np.random.default_rng(seed)
    dt = rng.uniform(1 / 428, 1 / 200, size=int(duration_s * 428))
    t = t0 + np.concatenate([[0.0], np.cumsum(dt)])
    return t[t <= t0 + duration_s]


def write_senseins(
    folder: Path, t0: float, *, with_gt: bool, seed: int, time_name: str = "times", duration_s: float = 4.0
) -> None:
    folder.mkdir(parents=True)
    t = nonuniform_times(t0, duration_s, seed)
    r, p, v, a, gyro, acc = truth(t - t0)
    cols = {time_name: t}
    for i, ax in enumerate("xyz"):
        cols[f"gyro_{ax}"] = gyro[:, i] + BG[i]  # raw = truth + bias
        cols[f"acce_{ax}"] = acc[:, i] + BA[i]
        cols[f"vio_gyro_bias_{ax}"] = np.full_like(t, BG[i])
        cols[f"vio_acce_bias_{ax}"] = np.full_like(t, BA[i])
    q = quat_xyzw_to_wxyz(r.as_quat())
    if with_gt:  # VIO is a shifted copy: the converter must pick gt_*
        vio_p, vio_q, vio_v = p + 10.0, quat_xyzw_to_wxyz((Rotation.from_euler("z", 0.3) * r).as_quat()), v
        gt_p, gt_q = p, q
    else:  # gt_* is filler with constant gt_q_w: the converter must fall back to VIO
        vio_p, vio_q, vio_v = p, q, v
        gt_p, gt_q = np.zeros_like(p), np.tile([1.0, 0.0, 0.0, 0.0], (len(t), 1))
    for i, ax in enumerate("xyz"):
        cols[f"vio_p_{ax}"], cols[f"vio_v_{ax}"], cols[f"gt_p_{ax}"] = vio_p[:, i], vio_v[:, i], gt_p[:, i]
    for i, c in enumerate("wxyz"):
        cols[f"vio_q_{c}"], cols[f"gt_q_{c}"] = vio_q[:, i], gt_q[:, i]
    for name in EXTRA:
        cols[name] = np.zeros_like(t)
    names = list(cols)
    names = names[::-1]  # any order: read by name
    rows = np.column_stack([cols[n] for n in names])
    with open(folder / "SenseINS.csv", "w") as fh:
        fh.write(",".join(names) + "\n")
        for row in rows:
            fh.write(",".join(f"{x:.12g}" if abs(x) < 1e3 else f"{x:.15f}" for x in row) + "\n")


def test_rnin_nonuniform_bias_gt_choice_and_splits(tmp_path):
    root = tmp_path / "rnin"
    write_senseins(root / "data_train" / "0", 5000.0, with_gt=True, seed=1, time_name="times (s)")
    write_senseins(root / "data_train" / "10", 6000.0, with_gt=False, seed=2)
    write_senseins(root / "data_train" / "2", 6500.0, with_gt=False, seed=5)
    write_senseins(root / "data_val" / "0", 7000.0, with_gt=False, seed=3)
    write_senseins(root / "data_test" / "0", 8000.0, with_gt=True, seed=4)
    out = convert("rnin", root, tmp_path / "out", progress=False)
    assert read_splits(out) == {"train": ["train_0", "train_2", "train_10"], "val": ["val_0"], "test": ["test_0"]}
    for name, t0, gt in (("train_0", 5000.0, True), ("train_10", 6000.0, False), ("test_0", 8000.0, True)):
        seq = read_sequence(out / f"{name}.h5")
        assert seq.attrs["gt_source"].startswith("gt" if gt else "vio")
        assert 200 < seq.attrs["original_rate_hz"] < 428
        check_imu_against_truth(seq, t0, tol_acc=0.03, tol_gyro=3e-3)  # biases removed
        v = check_gt_against_truth(seq, t0, tol_deg=1e-6, tol_p=1e-6)
        if gt:
            assert seq.gt.v_w_m_s is None
        else:
            assert np.abs(seq.gt.v_w_m_s - v).max() < 1e-6
        assert np.allclose(seq.attrs["vio_acce_bias_last_m_s2"], BA)


def test_rnin_single_folder(tmp_path):
    write_senseins(tmp_path / "seqA", 100.0, with_gt=False, seed=7)
    out = convert("rnin", tmp_path / "seqA", tmp_path / "out", progress=False)
    assert [p.stem for p in out.glob("*.h5")] == ["seqA"]


def test_rnin_errors(tmp_path):
    folder = tmp_path / "r" / "s1"
    write_senseins(folder, 100.0, with_gt=True, seed=1)
    csv = folder / "SenseINS.csv"
    good = csv.read_text().splitlines()
    header = good[0].split(",")
    # a NaN in a used column names the column
    j = header.index("gyro_y")
    cells = good[50].split(",")
    cells[j] = "nan"
    csv.write_text("\n".join(good[:50] + [",".join(cells)] + good[51:]) + "\n")
    with pytest.raises(LioError, match="SenseINS.csv: gyro_y: NaN or Inf at row 51"):
        convert("rnin", tmp_path / "r", tmp_path / "o1", progress=False)
    # an empty cell
    cells[j] = ""
    csv.write_text("\n".join(good[:50] + [",".join(cells)] + good[51:]) + "\n")
    with pytest.raises(LioError, match="SenseINS.csv: gyro_y: row 51 is not numeric"):
        convert("rnin", tmp_path / "r", tmp_path / "o2", progress=False)
    # truncated last row
    csv.write_text("\n".join(good[:-1] + [good[-1][: len(good[-1]) // 2]]) + "\n")
    with pytest.raises(LioError, match="SenseINS.csv.*truncated"):
        convert("rnin", tmp_path / "r", tmp_path / "o3", progress=False)
    # missing accelerometer columns

    def drop(prefixes):
        keep = [i for i, h in enumerate(header) if not h.startswith(prefixes)]
        csv.write_text("\n".join(",".join(ln.split(",")[i] for i in keep) for ln in good) + "\n")

    drop(("acce_",))
    with pytest.raises(LioError, match=r"SenseINS.csv: missing required column.*acce_x"):
        convert("rnin", tmp_path / "r", tmp_path / "o4", progress=False)
    drop(("gt_", "vio_p", "vio_q"))
    with pytest.raises(LioError, match="SenseINS.csv: no complete pose"):
        convert("rnin", tmp_path / "r", tmp_path / "o5", progress=False)
    # duplicate timestamp
    t_j = header.index("times")
    cells = good[31].split(",")
    cells[t_j] = good[30].split(",")[t_j]
    csv.write_text("\n".join(good[:31] + [",".join(cells)] + good[32:]) + "\n")
    with pytest.raises(LioError, match="SenseINS.csv: times: duplicate timestamp"):
        convert("rnin", tmp_path / "r", tmp_path / "o6", progress=False)
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 7)) and not no_partial(tmp_path)


# ----------------------------------------------------------------------------- EuRoC

T0_NS = 1403636579758555392
IMU_HEADER = (
    "#timestamp [ns],w_RS_S_x [rad s^-1],w_RS_S_y [rad s^-1],w_RS_S_z [rad s^-1],"
    "a_RS_S_x [m s^-2],a_RS_S_y [m s^-2],a_RS_S_z [m s^-2]"
)
GT8_HEADER = "#timestamp [ns], p_RS_R_x [m], p_RS_R_y [m], p_RS_R_z [m], q_RS_w [], q_RS_x [], q_RS_y [], q_RS_z []"
GT17_HEADER = GT8_HEADER + (
    ", v_RS_R_x [m s^-1], v_RS_R_y [m s^-1], v_RS_R_z [m s^-1], b_w_RS_S_x [rad s^-1], "
    "b_w_RS_S_y [rad s^-1], b_w_RS_S_z [rad s^-1], b_a_RS_S_x [m s^-2], "
    "b_a_RS_S_y [m s^-2], b_a_RS_S_z [m s^-2]"
)


def write_euroc_seq(
    root: Path,
    name: str,
    *,
    gt_cols: int,
    duration_s: float = 5.0,
    gt_rate_hz: float | None = None,
    gt_span_s: tuple[float, float] | None = None,
) -> Path:
    """An ASL sequence of the known motion; by default the ground truth (200 Hz with 17 columns, 20 Hz with
    8) runs from 0.5 s after the IMU to 0.25 s before its end, else at ``gt_rate_hz`` over ``gt_span_s``."""
    seq = root / name
    (seq / "mav0" / "imu0").mkdir(parents=True)
    (seq / "mav0" / "state_groundtruth_estimate0").mkdir(parents=True)
    k = np.arange(int(duration_s * RATE) + 1)
    ns = T0_NS + k * 5_000_000
    r, p, v, a, gyro, acc = truth(k / RATE)
    with open(seq / "mav0" / "imu0" / "data.csv", "w") as fh:
        fh.write(IMU_HEADER + "\n")
        for i in range(len(k)):
            fh.write(f"{ns[i]}," + ",".join(f"{x:.15g}" for x in (*gyro[i], *acc[i])) + "\n")
    if gt_span_s is None:  # ground truth starts 0.5 s after the IMU and ends 0.25 s before it
        gt_rate = 200 if gt_cols == 17 else 20
        kg = np.arange(int(0.5 * gt_rate), int((duration_s - 0.25) * gt_rate) + 1)
        tg = kg / gt_rate
    else:
        tg = np.arange(gt_span_s[0], gt_span_s[1] + 1e-9, 1.0 / float(gt_rate_hz or 120.0))
        kg = np.arange(tg.size)
    r, p, v, *_ = truth(tg)
    q = quat_xyzw_to_wxyz(r.as_quat())
    with open(seq / "mav0" / "state_groundtruth_estimate0" / "data.csv", "w") as fh:
        fh.write((GT17_HEADER if gt_cols == 17 else GT8_HEADER) + "\n")
        for i in range(len(kg)):
            vals = [*p[i], *q[i]]
            if gt_cols == 17:
                vals += [*v[i], 0.001, -0.002, 0.003, 0.01, 0.02, -0.03]
            fh.write(f"{T0_NS + int(round(tg[i] * 1e9))}," + ",".join(f"{x:.12f}" for x in vals) + "\n")
    return seq


def test_euroc_17_and_8_columns(tmp_path):
    root = tmp_path / "euroc"
    write_euroc_seq(root, "MH_01_easy", gt_cols=17)
    write_euroc_seq(root, "V1_01_easy", gt_cols=8)
    out = convert("euroc", root, tmp_path / "out", progress=False)
    t0 = T0_NS * 1e-9
    for name in ("MH_01_easy", "V1_01_easy"):
        seq = read_sequence(out / f"{name}.h5")
        assert abs(seq.imu.t_s[0] - (t0 + 0.5)) < 1e-6  # IMU cropped to the ground-truth span
        assert seq.imu.t_s[-1] <= seq.gt.t_s[-1] + 1e-9
        # absolute EuRoC seconds (~1.4e9) in float64 resolve 0.24 us: tolerances allow for that
        check_imu_against_truth(seq, t0, tol_acc=2e-3, tol_gyro=1e-3)  # 20 Hz slerp
        v = check_gt_against_truth(seq, t0, tol_deg=1e-4, tol_p=1e-6)
        err = np.abs(seq.gt.v_w_m_s - v)
        if name == "MH_01_easy":
            assert seq.attrs["gt_columns"] == 17 and err.max() < 1e-6
            assert np.allclose(seq.attrs["gt_acc_bias_mean_m_s2"], [0.01, 0.02, -0.03])
        else:  # derived from 20 Hz positions
            assert seq.attrs["gt_columns"] == 8 and seq.attrs["gt_rate_hz"] == 20.0
            assert "derived" in seq.attrs["gt_velocity_source"]
            assert err.max() < 0.02 and np.sqrt(np.mean(err**2)) < 0.005
            assert "suspect" in seq.attrs["gt_orientation_warning"]
    splits = read_splits(out)
    assert sorted(sum(splits.values(), [])) == ["MH_01_easy", "V1_01_easy"]


def test_euroc_and_tumvi_record_their_sensor_noise(tmp_path):
    """EuRoC's ADIS16448 (Kalibr sensor.yaml) and TUM-VI's BMI160 densities, read by the same ASL reader."""
    root = tmp_path / "asl"
    write_euroc_seq(root, "dataset-room1_512", gt_cols=8, duration_s=3.0)
    published = {
        "euroc": ((1.6968e-4, 2.0e-3, 1.9393e-5, 3.0e-3), "ADIS16448"),
        "tumvi": ((1.6e-4, 2.8e-3, 2.2e-5, 8.6e-4), "BMI160"),
    }
    for fmt, (densities, sensor) in published.items():
        out = convert(fmt, root, tmp_path / fmt, progress=False)
        seq = read_sequence(out / "dataset-room1_512.h5")
        noise = seq.attrs["imu_noise"]
        assert [noise[k] for k in IMU_NOISE_KEYS] == pytest.approx(densities, rel=1e-12)
        assert sensor in noise["source"] and seq.attrs["dataset"] == fmt
        assert seq.attrs["gt_starts_after_imu_s"] == pytest.approx(0.5, abs=1e-6)
        check_imu_against_truth(seq, T0_NS * 1e-9, tol_acc=2e-3, tol_gyro=1e-3)
    assert "few ms after the IMU" in seq.attrs["gt_start_note"]


@pytest.mark.parametrize("fmt", ["tumvi", "euroc"])
def test_imu_trimmed_to_mocap_starting_8_ms_late_and_every_estimator_runs(tmp_path, fmt):
    """TUM-VI's case: 120 Hz mocap from 8 ms after the 5 s of IMU to 4.9913 s. The IMU is trimmed to the
    mocap's span (first kept sample at 10 ms, last at 4.990 s), the notes say how much was cut, the
    ground truth covers every IMU sample, and the EKF and the smoother both run from the first one."""
    from lio.pipeline import run_methods

    write_euroc_seq(tmp_path / "src", "dataset-room9_512", gt_cols=8, gt_rate_hz=120.0, gt_span_s=(0.008, 4.997))
    out = convert(fmt, tmp_path / "src", tmp_path / "out", progress=False)
    seq = read_sequence(out / "dataset-room9_512.h5")
    t0 = T0_NS * 1e-9
    assert seq.imu.t_s[0] - t0 == pytest.approx(0.010, abs=1e-6)
    assert 4.985 - 1e-6 <= seq.imu.t_s[-1] - t0 <= 4.990 + 1e-6  # the resampled grid may end a sample early
    assert seq.gt.t_s[0] - t0 == pytest.approx(0.008, abs=1e-6)  # the first mocap sample is kept
    assert seq.gt.t_s[0] <= seq.imu.t_s[0] and seq.gt.t_s[-1] >= seq.imu.t_s[-1]
    assert seq.attrs["imu_trimmed_s"] == pytest.approx([0.010, 0.010], abs=1e-6)
    assert seq.attrs["gt_starts_after_imu_s"] == pytest.approx(0.008, abs=1e-6)
    assert "IMU trimmed to the ground-truth span: 0.010 s cut at the start, 0.010 s at the end" in seq.notes
    check_imu_against_truth(seq, t0, tol_acc=2e-3, tol_gyro=1e-3)
    check_gt_against_truth(seq, t0, tol_deg=1e-4, tol_p=1e-6)
    h5 = out / "dataset-room9_512.h5"
    runs = run_methods(h5, seq, ["ekf", "smoother"], oracle_sigma_m_s=0.05, log=lambda m: None)
    for name, run in runs.items():
        assert run.status.usable, (name, run.status)
        assert run.trajectory.t_s[0] == pytest.approx(seq.imu.t_s[0], abs=1e-9), name


def test_euroc_single_sequence_or_mav0(tmp_path):
    seq = write_euroc_seq(tmp_path / "e", "V2_02_medium", gt_cols=8, duration_s=3.0)
    out = convert("euroc", seq / "mav0", tmp_path / "out", progress=False)
    assert [p.stem for p in out.glob("*.h5")] == ["V2_02_medium"]


def test_euroc_errors_and_no_partial_output(tmp_path):
    root = tmp_path / "e"
    write_euroc_seq(root, "A_good", gt_cols=8, duration_s=3.0)
    bad = write_euroc_seq(root, "B_bad", gt_cols=8, duration_s=3.0)
    gt_csv = bad / "mav0" / "state_groundtruth_estimate0" / "data.csv"
    imu_csv = bad / "mav0" / "imu0" / "data.csv"
    gt_good, imu_good = gt_csv.read_text(), imu_csv.read_text()
    gt_csv.unlink()
    with pytest.raises(LioError, match="B_bad/mav0/state_groundtruth_estimate0/data.csv: missing file"):
        convert("euroc", root, tmp_path / "o1", progress=False)
    # wrong column count (10)
    gt_csv.write_text("\n".join(ln + ",0,0" if not ln.startswith("#") else ln for ln in gt_good.splitlines()) + "\n")
    with pytest.raises(LioError, match="state_groundtruth_estimate0/data.csv: 10 columns"):
        convert("euroc", root, tmp_path / "o2", progress=False)
    gt_csv.write_text(gt_good)
    # truncated IMU file (last row cut in the middle)
    lines = imu_good.splitlines()
    imu_csv.write_text("\n".join(lines[:-1] + [lines[-1][:25]]) + "\n")
    with pytest.raises(LioError, match=r"imu0/data.csv: row 602 has 2 columns.*truncated"):
        convert("euroc", root, tmp_path / "o3", progress=False)
    # duplicate timestamp
    lines2 = list(lines)
    lines2[40] = lines2[39].split(",")[0] + "," + lines2[40].split(",", 1)[1]
    imu_csv.write_text("\n".join(lines2) + "\n")
    with pytest.raises(LioError, match=r"imu0/data.csv: #timestamp \[ns\]: duplicate timestamp"):
        convert("euroc", root, tmp_path / "o4", progress=False)
    # NaN
    lines3 = list(lines)
    lines3[60] = ",".join(lines3[60].split(",")[:3] + ["nan"] + lines3[60].split(",")[4:])
    imu_csv.write_text("\n".join(lines3) + "\n")
    with pytest.raises(LioError, match="imu0/data.csv: row 61 holds NaN"):
        convert("euroc", root, tmp_path / "o5", progress=False)
    # xyzw written where wxyz belongs: the gravity self-check catches it
    imu_csv.write_text(imu_good)
    swapped = []
    for ln in gt_good.splitlines():
        if ln.startswith("#"):
            swapped.append(ln)
            continue
        c = ln.split(",")
        swapped.append(",".join(c[:4] + c[5:8] + c[4:5]))
    gt_csv.write_text("\n".join(swapped) + "\n")
    with pytest.raises(LioError, match="state_groundtruth_estimate0/data.csv: q_RS: .*quaternion order"):
        convert("euroc", root, tmp_path / "o6", progress=False)
    # the good sequence came first: nothing half-written is left anywhere
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 7))
    assert no_partial(tmp_path) == []


# ----------------------------------------------------------------------------- PyShoe

STANCE_S, SWING_S, N_STRIDES, STRIDE_M, TURN_RAD, H0 = 0.45, 0.6, 14, 1.0, np.radians(14.0), 0.7
MOUNT = Rotation.from_euler("x", 0.06)  # the IMU sits slightly rolled on the shoe
FIRST_REST_S = 1.5


def _mj(x):
    return 10 * x**3 - 15 * x**4 + 6 * x**5


def _foot(t):
    """Foot pose: rest, then N_STRIDES strides (stance, swing) turning by TURN_RAD each."""
    t = np.atleast_1d(np.asarray(t, dtype=float))
    period = STANCE_S + SWING_S
    x = np.clip(t - FIRST_REST_S, 0.0, None)
    k = np.minimum(np.floor(x / period), N_STRIDES)
    tau = np.clip((x - k * period - STANCE_S) / SWING_S, 0.0, 1.0)  # 0 during stance
    tau = np.where(k >= N_STRIDES, 0.0, tau)
    s = _mj(tau)
    heading_before = H0 + TURN_RAD * k
    heading = heading_before + TURN_RAD * s
    # position: sum of completed strides + progress along the current heading
    pos = np.zeros((t.shape[0], 3))
    for j in range(N_STRIDES):
        hj = H0 + TURN_RAD * (j + 0.5)
        frac = np.where(k > j, 1.0, np.where(k == j, s, 0.0))
        pos[:, 0] += STRIDE_M * frac * np.cos(hj)
        pos[:, 1] += STRIDE_M * frac * np.sin(hj)
    pos[:, 2] = 0.1 + 0.12 * np.sin(np.pi * tau) ** 2
    pitch = 0.5 * np.sin(2 * np.pi * tau) * np.sin(np.pi * tau)
    r = Rotation.from_euler("z", heading[:, None]) * Rotation.from_euler("y", pitch[:, None]) * MOUNT
    return r, pos, tau


def foot_truth(t):
    h1, h2 = 1e-4, 1e-3
    r, p, tau = _foot(t)
    a = (_foot(t + h2)[1] - 2 * p + _foot(t - h2)[1]) / h2**2
    gyro = (_foot(t - h1)[0].inv() * _foot(t + h1)[0]).as_rotvec() / (2 * h1)
    acc = r.inv().apply(a + np.array([0.0, 0.0, G]))
    return r, p, gyro, acc, tau


def write_pyshoe_mat(path: Path, *, labels: bool = True, seed: int = 0, drop: str | None = None) -> None:
    duration = FIRST_REST_S + N_STRIDES * (STANCE_S + SWING_S) + 1.0
    rng = np.random.default_rng(seed)
    ts = np.arange(int(duration * RATE)) / RATE + 0.005 + rng.uniform(-5e-4, 5e-4, int(duration * RATE))
    r, p, gyro, acc, tau = foot_truth(ts)
    D = np.diag([1.0, -1.0, -1.0])  # the PyShoe sensor's z points down
    imu = np.column_stack([acc @ D.T, gyro @ D.T])
    vicon = p * np.array([1.0, -1.0, 1.0])  # the processed Vicon frame is mirrored
    m = {"ts": ts[None, :], "imu": imu, "gt": vicon}
    if labels:
        zv = (tau == 0.0).astype(np.int64)[None, :]
        for det in ("shoe", "ared", "amvd", "mbgtd", "vicon"):
            m[f"zv_{det}_opt"] = zv
        m["best_detector"] = np.array(["shoe"])
        m["trial_error"] = np.array([[0.03, 0.031, 0.032, 0.04, 0.4]])
        m["best_error"] = np.array([[0.03]])
    if drop:
        m.pop(drop)
    scipy.io.savemat(path, m)


def test_ahrs_madgwick_returns_R_wb():
    """The estimator wrapper returns R_wb (body -> world), not R_bw, and handles ahrs' wxyz order."""
    t = np.arange(400) / RATE
    w_b = np.array([0.0, 0.0, 0.8])
    r0 = Rotation.from_euler("xy", [0.3, -0.2])
    r_true = r0 * Rotation.from_rotvec(np.outer(t, w_b))
    acc = r_true.inv().apply([0.0, 0.0, G])
    est = pyshoe_mod.estimate_orientation(t, acc, np.tile(w_b, (len(t), 1)), np.ones(len(t), bool), r0.as_quat())
    assert (est[-1].inv() * r_true[-1]).magnitude() < 2e-3
    assert (est[-1] * r_true[-1]).magnitude() > 0.5  # R_bw would be far off


@pytest.mark.parametrize("labels", [True, False])
def test_pyshoe_frames_orientation_and_yaw_fit(tmp_path, labels):
    src = tmp_path / "vicon"
    src.mkdir()
    write_pyshoe_mat(src / "2017-01-01-00-00-00.mat", labels=labels)
    out = convert("pyshoe", src / "2017-01-01-00-00-00.mat", tmp_path / "out", progress=False)
    seq = read_sequence(out / "2017-01-01-00-00-00.h5")
    a = seq.attrs
    assert "estimated, not measured" in a["orientation_source"] and "ahrs" in a["orientation_source"]
    assert a["yaw_fit_reliable"] and a["yaw_fit_strides"] >= N_STRIDES - 1
    assert a["yaw_fit_rel_rms"] < 0.02
    assert a["sensor_to_body"] == [[1.0, 0.0, 0.0], [0.0, -1.0, 0.0], [0.0, 0.0, -1.0]]
    if labels:
        assert a["zero_velocity_source"].startswith("zv_shoe_opt")
        assert a["pyshoe_trial_error_m"]["vicon"] == 0.4 and a["pyshoe_best_detector"] == "shoe"
        # the file's labels are kept as the stance target, on the resampled grid (nearest raw sample)
        _, _, _, _, tau = foot_truth(seq.imu.t_s)
        agree = seq.stance_labels == (tau == 0.0)
        assert seq.stance_labels.shape == seq.imu.t_s.shape and agree.mean() > 0.995
    else:
        assert a["zero_velocity_source"].startswith("simple")
        assert seq.stance_labels is None  # a detector's guess is no label
    # world = Vicon with y negated; gt/p is the true (right-handed) position
    r_true, p_true, gyro_b, acc_b, _ = foot_truth(seq.gt.t_s)
    assert np.abs(seq.gt.p_w_m - p_true).max() < 1e-9
    # estimated orientation matches the truth, yaw included (the yaw offset was fitted)
    err = rot_err_deg(seq.gt.q_wb_xyzw, r_true.as_quat())
    assert err.max() < 2.0 and np.median(err) < 0.5
    assert abs(np.degrees(np.angle(np.exp(1j * (np.radians(a["yaw_offset_deg"]) - H0))))) < 1.0
    inside = seq.imu.t_s <= seq.gt.t_s[-1]
    q_gt_on_imu = interpolate_rotations(seq.imu.t_s[inside], seq.gt.t_s, seq.gt.q_wb_xyzw).as_quat()
    assert rot_err_deg(seq.device_q_wb_xyzw[inside], q_gt_on_imu).max() < 0.05  # same, slerped
    # the body frame: +g up at rest, and the gyro is the true body rate
    f_w = interpolate_rotations(seq.imu.t_s, seq.gt.t_s, seq.gt.q_wb_xyzw).apply(seq.imu.acc_m_s2)
    rest = seq.imu.t_s < FIRST_REST_S - 0.1
    assert np.allclose(f_w[rest], [0.0, 0.0, G], atol=0.02)
    _, _, gyro_true, acc_true, _ = foot_truth(seq.imu.t_s)
    assert np.median(np.abs(seq.imu.gyro_rad_s - gyro_true)) < 0.01
    assert np.median(np.abs(seq.imu.acc_m_s2 - acc_true)) < 0.05


def test_pyshoe_records_vn100_noise_and_foot_mounting(tmp_path):
    """The PyShoe INS's process noise (0.5 deg/s, 0.5 m/s^2 per 200 Hz sample) as white-noise densities;
    bias random walks: the consumer preset's, said in the source."""
    write_pyshoe_mat(tmp_path / "t.mat")
    seq = read_sequence(convert("pyshoe", tmp_path / "t.mat", tmp_path / "out", progress=False) / "t.h5")
    noise = seq.attrs["imu_noise"]
    assert noise["gyro_noise_density_rad_s_sqrthz"] == pytest.approx(np.radians(0.5) / np.sqrt(200.0), rel=1e-9)
    assert noise["acc_noise_density_m_s2_sqrthz"] == pytest.approx(0.5 / np.sqrt(200.0), rel=1e-9)
    consumer = IMU_NOISE_PRESETS["consumer"]
    assert noise["gyro_bias_rw_rad_s2_sqrthz"] == consumer.gyro_bias_rw_rad_s2_sqrthz
    assert noise["acc_bias_rw_m_s3_sqrthz"] == consumer.acc_bias_rw_m_s3_sqrthz
    assert "VN-100" in noise["source"] and "PyShoe" in noise["source"] and "consumer" in noise["source"]
    assert seq.attrs["imu_mounting"] == "foot"


def test_pyshoe_errors(tmp_path):
    d = tmp_path / "p"
    d.mkdir()
    write_pyshoe_mat(d / "a.mat", drop="gt")
    with pytest.raises(LioError, match=r"a.mat: gt: missing key"):
        convert("pyshoe", d, tmp_path / "o1", progress=False)
    write_pyshoe_mat(d / "a.mat")
    raw = (d / "a.mat").read_bytes()
    (d / "a.mat").write_bytes(raw[: len(raw) // 3])
    with pytest.raises(LioError, match=r"a.mat: not a readable MATLAB file"):
        convert("pyshoe", d, tmp_path / "o2", progress=False)
    (d / "a.mat").write_bytes(b"not a mat file at all")
    with pytest.raises(LioError, match=r"a.mat: not a readable MATLAB file"):
        convert("pyshoe", d, tmp_path / "o3", progress=False)
    write_pyshoe_mat(d / "a.mat")
    m = {k: v for k, v in scipy.io.loadmat(d / "a.mat").items() if not k.startswith("__")}
    m["imu"][100, 4] = np.nan
    scipy.io.savemat(d / "a.mat", m)
    with pytest.raises(LioError, match=r"a.mat: imu: NaN or Inf at row 100"):
        convert("pyshoe", d, tmp_path / "o4", progress=False)
    m["imu"][100, 4] = 0.0
    m["ts"][0, 200] = m["ts"][0, 199]
    scipy.io.savemat(d / "a.mat", m)
    with pytest.raises(LioError, match=r"a.mat: ts: duplicate timestamp"):
        convert("pyshoe", d, tmp_path / "o5", progress=False)
    m["ts"][0, 200] = m["ts"][0, 201] - 0.001
    m["imu"] = m["imu"][:, :5]
    scipy.io.savemat(d / "a.mat", m)
    with pytest.raises(LioError, match=r"a.mat: imu: shape .* expected \(N, 6\)"):
        convert("pyshoe", d, tmp_path / "o6", progress=False)
    assert not any((tmp_path / f"o{i}").exists() for i in range(1, 7)) and not no_partial(tmp_path)
