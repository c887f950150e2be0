"""Phone data set converters (RoNIN, RIDI, IMUNet, OxIOD) on tiny synthetic data sets.

Each test writes a few seconds of a known motion in the data set's ORIGINAL layout, with its
traps (wxyz order, ns time, iOS G units and sign, RoNIN start_frame / calibration / chest
Tango), converts it and checks the canonical result against the truth put in.

The motion: the phone yaws at OMEGA rad/s about world z while rolled by TILT, walks along x
at V m/s and bobs vertically (so the specific force is not constant).
"""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import pytest

from lio.data.converters import convert
from lio.data.sequence import read_sequence
from lio.data.splits import read_splits
from lio.errors import LioError
from lio.geometry import Rotation, interpolate_rotations, yaw_rad

G = 9.80665
OMEGA, TILT, V, AMP, FREQ = 0.5, 0.3, 1.0, 0.03, 1.5


WOB_X, WOB_XF, WOB_Y, WOB_YF = 0.15, 0.7, 0.2, 0.4  # roll/pitch wobble [rad], [Hz]


def motion(rel: np.ndarray):
    """Truth at times ``rel`` [s]: (R_wb, p_w, specific force in body, gyro in body).

    ``R_wb = Rz(OMEGA t) Rx(TILT + wobble) Ry(wobble)``: a constant yaw rate (the yaw of R_wb
    is OMEGA t up to the small pitch coupling, see ``yaw_rad`` in the checks), plus a slow
    roll/pitch wobble so that the gyro is not constant and the hand-eye fit is observable.
    """
    rel = np.asarray(rel, dtype=float)
    wx, wy = 2 * np.pi * WOB_XF, 2 * np.pi * WOB_YF
    a, da = OMEGA * rel, np.full_like(rel, OMEGA)
    b, db = TILT + WOB_X * np.sin(wx * rel), WOB_X * wx * np.cos(wx * rel)
    c, dc = WOB_Y * np.sin(wy * rel), WOB_Y * wy * np.cos(wy * rel)
    rz, rx, ry = (Rotation.from_euler(ax, ang[:, None]) for ax, ang in (("z", a), ("x", b), ("y", c)))
    r = rz * rx * ry
    z = np.zeros_like(rel)
    gyro_b = (
        (rx * ry).inv().apply(np.stack([z, z, da], 1))
        + ry.inv().apply(np.stack([db, z, z], 1))
        + np.stack([z, dc, z], 1)
    )
    w = 2 * np.pi * FREQ
    p = np.stack([V * rel, z, AMP * np.sin(w * rel)], axis=1)
    a_w = np.stack([z, z, -AMP * w**2 * np.sin(w * rel)], axis=1)
    acc_b = r.inv().apply(a_w + np.array([0.0, 0.0, G]))
    return r, p, acc_b, gyro_b


def wxyz(r: Rotation) -> np.ndarray:
    q = r.as_quat()
    return np.concatenate([q[..., 3:], q[..., :3]], axis=-1)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


def angle_deg(r1: Rotation, r2: Rotation) -> np.ndarray:
    return np.degrees((r1.inv() * r2).magnitude())


def check_canonical(seq, t0: float, *, gt_fix: Rotation | None = None, p_offset=(0.0, 0.0, 0.0)):
    """Common checks against the truth of :func:`motion` started at absolute time ``t0``."""
    assert seq.imu_rate_hz == 200.0
    assert np.allclose(np.diff(seq.imu.t_s), 1 / 200.0, rtol=0, atol=1e-6)  # unix-epoch s: ~0.2 us steps
    rel = seq.imu.t_s - t0
    _, _, acc_true, gyro_true = motion(rel)
    assert np.allclose(seq.imu.gyro_rad_s, gyro_true, atol=2e-3), "gyro must be body-frame rad/s"
    assert np.allclose(seq.imu.acc_m_s2, acc_true, atol=0.06), "acc must be body-frame specific force"
    # ground truth: positions in metres, orientation R_wb with the known yaw
    gt = seq.gt
    r_true, p_true, _, _ = motion(gt.t_s - t0)
    assert np.allclose(gt.p_w_m, p_true + np.asarray(p_offset), atol=1e-6)
    r_gt = Rotation.from_quat(gt.q_wb_xyzw)
    if gt_fix is not None:
        r_gt = r_gt * gt_fix
    assert angle_deg(r_gt, r_true).max() < 0.05
    assert np.abs(wrap(yaw_rad(r_gt.as_matrix()) - yaw_rad(r_true.as_matrix()))).max() < 1e-3
    # R_wb @ acc: +g (plus the known vertical acceleration) on world z
    inside = (seq.imu.t_s >= gt.t_s[0]) & (seq.imu.t_s <= gt.t_s[-1])
    r_i = interpolate_rotations(seq.imu.t_s[inside], gt.t_s, gt.q_wb_xyzw)
    if gt_fix is not None:
        r_i = r_i * gt_fix
    f_w = r_i.apply(seq.imu.acc_m_s2[inside])
    w = 2 * np.pi * FREQ
    az = -AMP * w**2 * np.sin(w * rel[inside])
    assert np.allclose(f_w[:, :2], 0.0, atol=0.08)
    assert np.allclose(f_w[:, 2], G + az, atol=0.08)
    assert abs((f_w[:, 2] - az).mean() - 9.81) < 0.02


def only_h5(out: Path) -> list[Path]:
    return sorted(out.glob("*.h5"))


# =========================================================================== RoNIN

RONIN_T0 = 1234.5
RONIN_CALIB = Rotation.from_euler("xyz", [0.1, -0.2, 0.3])
RONIN_GRV_YAW = 1.0


def write_ronin(root: Path, name: str, *, dur=4.0, start_frame=100, t_scale=1.0, pose=True, info_extra=None):
    seq = root / name
    seq.mkdir(parents=True)
    n = int(dur * 200) + 1
    t = RONIN_T0 + np.arange(n) / 200.0
    r, p, acc, gyro = motion(t - RONIN_T0)
    bias_g, bias_a, scale = np.array([0.01, -0.02, 0.005]), np.array([0.1, -0.05, 0.2]), np.array([1.01, 0.99, 1.02])
    r_grv = Rotation.from_euler("z", RONIN_GRV_YAW) * r  # game_rv: own arbitrary-yaw world
    r_tango0 = r[0] * RONIN_CALIB.inv()  # chest Tango: tango_ori[0] * calib == phone at frame 0
    # the chest Tango does not turn with the phone: using tango_ori(t) as gt would be wrong
    r_tango = Rotation.from_quat(np.tile(r_tango0.as_quat(), (n, 1)))
    with h5py.File(seq / "data.hdf5", "w") as f:
        f["synced/time"] = t * t_scale
        f["synced/gyro_uncalib"] = gyro + bias_g
        f["synced/gyro"] = gyro
        f["synced/acce"] = acc / scale + bias_a
        f["synced/game_rv"] = wxyz(r_grv)
        f["synced/rv"] = wxyz(r_grv)
        f["synced/linacce"] = np.zeros((n, 3))
        if pose:
            f["pose/tango_pos"] = p
            f["pose/tango_ori"] = wxyz(r_tango)
    info = {
        "type": "annotated",
        "device": "asus1",
        "imu_init_gyro_bias": bias_g.tolist(),
        "imu_acce_bias": bias_a.tolist(),
        "imu_acce_scale": scale.tolist(),
        "start_frame": start_frame,
        "start_calibration": wxyz(RONIN_CALIB).tolist(),
        "grv_ori_error": 3.0,
    }
    info.update(info_extra or {})
    (seq / "info.json").write_text(json.dumps(info))
    return seq, t


def test_ronin_frames_orientation_start_frame(tmp_path):
    root = tmp_path / "ronin"
    _, t = write_ronin(root / "train_dataset_1", "a000_1", start_frame=100)
    out = convert("ronin", root, tmp_path / "out", progress=False)
    (h5,) = only_h5(out)
    assert h5.name == "a000_1.h5"
    seq = read_sequence(h5)
    assert seq.imu.t_s[0] == pytest.approx(t[100], abs=1e-9)  # starts at info.start_frame
    assert seq.gt.t_s[0] == pytest.approx(t[100], abs=1e-9)
    check_canonical(seq, RONIN_T0)
    # device/q = the raw game_rv (own world, yaw offset RONIN_GRV_YAW), reordered wxyz -> xyzw
    r_dev = Rotation.from_quat(seq.device_q_wb_xyzw)
    r_true, _, _, _ = motion(seq.imu.t_s - RONIN_T0)
    assert angle_deg(r_dev, Rotation.from_euler("z", RONIN_GRV_YAW) * r_true).max() < 0.05
    assert "chest" in seq.attrs["gt_position_source"]
    assert "game_rv" in seq.attrs["gt_orientation_source"]
    assert seq.attrs["original_rate_hz"] == pytest.approx(200.0)
    assert seq.attrs["start_frame"] == 100
    assert seq.attrs["gravity_check_deg"] < 1.0
    splits = json.loads((out / "splits.json").read_text())
    assert splits["method"].startswith("random 8:1:1")


def test_ronin_official_lists_and_single_folder(tmp_path):
    root = tmp_path / "ronin"
    for i, name in enumerate(["a001_1", "a002_1", "a003_1", "a004_1"]):
        write_ronin(root / ("seen" if i < 3 else "unseen"), name, dur=2.0, start_frame=0)
    (root / "lists").mkdir()
    (root / "lists" / "list_train.txt").write_text("a001_1\na002_1\n")
    (root / "lists" / "list_val.txt").write_text("a003_1\n")
    (root / "lists" / "list_test_seen.txt").write_text("a004_1\n")
    (root / "lists" / "list_test_unseen.txt").write_text("# none of ours\nzzz_9\n")
    out = convert("ronin", root, tmp_path / "out", progress=False)
    s = read_splits(out)
    assert s == {"train": ["a001_1", "a002_1"], "val": ["a003_1"], "test": ["a004_1"]}
    assert "official" in json.loads((out / "splits.json").read_text())["method"]
    # a single sequence folder works too
    out2 = convert("ronin", root / "seen" / "a002_1", tmp_path / "out2", progress=False)
    assert [p.name for p in only_h5(out2)] == ["a002_1.h5"]


def test_ronin_gyro_fallback_and_unannotated(tmp_path):
    root = tmp_path / "r"
    seq, _ = write_ronin(root, "a000_2", dur=2.0, start_frame=0)
    info = json.loads((seq / "info.json").read_text())
    del info["imu_init_gyro_bias"]
    (seq / "info.json").write_text(json.dumps(info))
    s = read_sequence(only_h5(convert("ronin", root, tmp_path / "o", progress=False))[0])
    assert "synced/gyro" in s.attrs["gyro_source"]
    check_canonical(s, RONIN_T0)

    root2 = tmp_path / "r2"
    write_ronin(root2, "u000_1", dur=2.0, start_frame=0, pose=False, info_extra={"type": "unannotated"})
    s2 = read_sequence(only_h5(convert("ronin", root2, tmp_path / "o2", progress=False))[0])
    assert s2.gt is None and s2.device_q_wb_xyzw is not None


def test_ronin_errors(tmp_path):
    # corrupt (truncated) HDF5
    root = tmp_path / "a"
    seq, _ = write_ronin(root, "a000_1", dur=2.0)
    h5 = seq / "data.hdf5"
    data = h5.read_bytes()
    h5.write_bytes(data[: len(data) // 2])
    with pytest.raises(LioError, match="data.hdf5"):
        convert("ronin", root, tmp_path / "o1", progress=False)
    # missing info.json
    root = tmp_path / "b"
    seq, _ = write_ronin(root, "a000_1", dur=2.0)
    (seq / "info.json").unlink()
    with pytest.raises(LioError, match=r"info\.json.*missing file"):
        convert("ronin", root, tmp_path / "o2", progress=False)
    # missing dataset, named
    root = tmp_path / "c"
    seq, _ = write_ronin(root, "a000_1", dur=2.0)
    with h5py.File(seq / "data.hdf5", "a") as f:
        del f["synced/acce"]
    with pytest.raises(LioError, match="synced/acce"):
        convert("ronin", root, tmp_path / "o3", progress=False)
    # time in ns instead of s -> implausible rate, named
    root = tmp_path / "d"
    write_ronin(root, "a000_1", dur=2.0, t_scale=1e9)
    with pytest.raises(LioError, match="synced/time.*time unit"):
        convert("ronin", root, tmp_path / "o4", progress=False)
    # NaN in a dataset
    root = tmp_path / "e"
    seq, _ = write_ronin(root, "a000_1", dur=2.0)
    with h5py.File(seq / "data.hdf5", "a") as f:
        f["synced/gyro_uncalib"][5, 1] = np.nan
    with pytest.raises(LioError, match="gyro_uncalib.*NaN"):
        convert("ronin", root, tmp_path / "o5", progress=False)
    # start_frame out of range
    root = tmp_path / "f"
    write_ronin(root, "a000_1", dur=2.0, start_frame=10**6)
    with pytest.raises(LioError, match="start_frame"):
        convert("ronin", root, tmp_path / "o6", progress=False)
    assert not any(tmp_path.glob("o*"))


# =========================================================================== RIDI

RIDI_T0_NS = 12_345_678_901_234
RIDI_RV_YAW = -0.8
RIDI_COLUMNS = ["time", "acce_x", "acce_y", "acce_z", "gyro_x", "gyro_y", "gyro_z",
                "linacce_x", "linacce_y", "linacce_z", "grav_x", "grav_y", "grav_z",
                "magnet_x", "magnet_y", "magnet_z", "rv_w", "rv_x", "rv_y", "rv_z",
                "ori_w", "ori_x", "ori_y", "ori_z", "pos_x", "pos_y", "pos_z"]  # fmt: skip


def ridi_table(*, dur=3.0, rate=202.0, ori_fn=None, seed=0):
    """Rows in RIDI's column order (pandas index first); ``ori_fn`` maps truth R_wb to the file's ori."""
    rng = np.random.default_rng(seed)
    n = int(dur * rate) + 1
    rel = np.arange(n) / rate + rng.uniform(-2e-4, 2e-4, n) * (np.arange(n) > 0)
    t_ns = RIDI_T0_NS + np.round(rel * 1e9).astype(np.int64)
    rel = (t_ns - RIDI_T0_NS) / 1e9
    r, p, acc, gyro = motion(rel)
    ori = r if ori_fn is None else ori_fn(r)
    rv = Rotation.from_euler("z", RIDI_RV_YAW) * r
    cols = {
        "time": t_ns,
        "acce": acc,
        "gyro": gyro,
        "linacce": np.zeros((n, 3)),
        "grav": np.zeros((n, 3)),
        "magnet": rng.normal(size=(n, 3)),
        "rv": wxyz(rv),
        "ori": wxyz(ori),
        "pos": p,
    }
    return cols, n


def write_ridi_csv(csv: Path, cols: dict, n: int, *, mutate=None):
    csv.parent.mkdir(parents=True, exist_ok=True)
    lines = ["," + ",".join(RIDI_COLUMNS)]
    for i in range(n):
        vals = [str(int(cols["time"][i]))]
        for key in ("acce", "gyro", "linacce", "grav", "magnet", "rv", "ori", "pos"):
            vals += [repr(float(v)) for v in cols[key][i]]
        lines.append(f"{i}," + ",".join(vals))
    if mutate is not None:
        lines = mutate(lines)
    csv.write_text("\n".join(lines) + "\n")


def write_ridi(root: Path, name: str, **kw):
    mutate = kw.pop("mutate", None)
    cols, n = ridi_table(**kw)
    write_ridi_csv(root / name / "processed" / "data.csv", cols, n, mutate=mutate)
    return root / name


def test_ridi_frames_orientation_ns_time(tmp_path):
    root = tmp_path / "data_publish_v2"
    write_ridi(root, "hang_handheld_normal1")
    out = convert("ridi", root, tmp_path / "out", progress=False)
    seq = read_sequence(only_h5(out)[0])
    assert seq.name == "hang_handheld_normal1"
    t0 = RIDI_T0_NS / 1e9
    assert seq.imu.t_s[0] == pytest.approx(t0, abs=1e-6)  # ns -> s
    assert seq.attrs["original_rate_hz"] == pytest.approx(202.0, rel=1e-2)
    check_canonical(seq, t0)
    # device = ori[0] * rv[0]^-1 * rv(t): the game rv aligned to the Tango world -> equals the truth here
    r_true, _, _, _ = motion(seq.imu.t_s - t0)
    assert angle_deg(Rotation.from_quat(seq.device_q_wb_xyzw), r_true).max() < 0.05


def test_ridi_official_lists_carve_val(tmp_path):
    root = tmp_path / "ridi"
    names = [f"s{i}_handheld{i}" for i in range(6)]
    for i, nm in enumerate(names):
        write_ridi(root, nm, dur=1.0, seed=i)
    (root / "list_train_publish_v2.txt").write_text("".join(f"{nm},handheld\n" for nm in names[:4]))
    (root / "list_test_publish_v2.txt").write_text(f"{names[4]},handheld\nnot_here,bag\n")
    out = convert("ridi", root, tmp_path / "out", progress=False)
    s = read_splits(out)
    assert s["test"] == [names[4]]
    assert len(s["val"]) == 1 and set(s["train"]) | set(s["val"]) == set(names[:4])
    assert not set(s["train"]) & set(s["val"])
    assert names[5] not in s["train"] + s["val"] + s["test"]  # in no official list
    assert len(only_h5(out)) == 6


def test_ridi_random_split_without_lists(tmp_path):
    root = tmp_path / "ridi"
    for i in range(3):
        write_ridi(root, f"seq{i}", dur=1.0, seed=i)
    out = convert("ridi", root, tmp_path / "out", progress=False)
    s = read_splits(out)
    assert sorted(s["train"] + s["val"] + s["test"]) == ["seq0", "seq1", "seq2"]
    assert [len(s[k]) for k in ("train", "val", "test")] == [1, 1, 1]
    assert json.loads((out / "splits.json").read_text())["method"] == "random 8:1:1, seed 0"


def _truncate_last_row(lines):
    last = lines[-1]
    return lines[:-1] + [last[: len(last) // 2]]


def _nan_row(lines):
    parts = lines[10].split(",")
    parts[5] = "nan"
    return lines[:10] + [",".join(parts)] + lines[11:]


def _duplicate_time(lines):
    p9, p10 = lines[9].split(","), lines[10].split(",")
    p10[1] = p9[1]
    return lines[:10] + [",".join(p10)] + lines[11:]


def _backwards_time(lines):
    p = lines[20].split(",")
    p[1] = str(int(p[1]) - 50_000_000)
    return lines[:20] + [",".join(p)] + lines[21:]


def _ori_not_unit(lines):
    """ori columns scaled: what a column shift / order mix-up looks like."""
    hdr = lines[0].split(",")
    k = hdr.index("ori_w")
    out = [lines[0]]
    for line in lines[1:]:
        p = line.split(",")
        p[k : k + 4] = [repr(2 * float(v)) for v in p[k : k + 4]]
        out.append(",".join(p))
    return out


def _drop_column(lines):
    return [",".join(line.split(",")[:-1]) for line in lines]


@pytest.mark.parametrize(
    "mutate, pattern",
    [
        (_truncate_last_row, r"data\.csv.*columns, expected 28 \(truncated"),
        (_nan_row, r"data\.csv.*NaN"),
        (_duplicate_time, r"data\.csv.*duplicate timestamp"),
        (_backwards_time, r"data\.csv.*non-monotonic timestamp"),
        (_ori_not_unit, r"data\.csv: ori_w/x/y/z: quaternion norm"),
        (_drop_column, r"data\.csv.*missing column\(s\) pos_z"),
    ],
)
def test_ridi_bad_input(tmp_path, mutate, pattern):
    root = tmp_path / "ridi"
    write_ridi(root, "bad_seq", dur=1.0, mutate=mutate)
    with pytest.raises(LioError, match=pattern):
        convert("ridi", root, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_failed_conversion_leaves_nothing(tmp_path):
    root = tmp_path / "ridi"
    write_ridi(root, "a_good", dur=1.0)
    write_ridi(root, "b_bad", dur=1.0, mutate=_nan_row)  # converted second
    parent = tmp_path / "converted"
    parent.mkdir()
    with pytest.raises(LioError, match="b_bad"):
        convert("ridi", root, parent / "ridi_out", progress=False)
    assert not (parent / "ridi_out").exists()
    assert list(parent.iterdir()) == []  # no hidden .ridi_out.partial-* left


def test_cli_convert(tmp_path, capsys):
    from lio.cli import main

    root = tmp_path / "ridi"
    write_ridi(root, "seq_a", dur=1.0)
    out = tmp_path / "cli_out"
    try:
        main(["convert", "ridi", str(root), str(out)])
    except SystemExit as exc:  # typer's standalone mode exits 0 on success
        assert exc.code in (0, None)
    assert (out / "seq_a.h5").is_file() and (out / "splits.json").is_file()
    with pytest.raises(SystemExit) as exc:
        main(["convert", "nosuchformat", str(root), str(tmp_path / "x")])
    assert exc.value.code == 2
    # bad input: one-line error and exit 2
    write_ridi(tmp_path / "bad", "seq_b", dur=1.0, mutate=_nan_row)
    capsys.readouterr()
    with pytest.raises(SystemExit) as exc:
        main(["convert", "ridi", str(tmp_path / "bad"), str(tmp_path / "y")])
    assert exc.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()[-1]  # after the progress bar
    assert err.startswith("lio: error:") and "data.csv" in err
    assert not (tmp_path / "y").exists()


# =========================================================================== IMUNet

_RX90 = Rotation.from_euler("x", 90, degrees=True)
_RZ90 = Rotation.from_euler("z", 90, degrees=True)


def _arcore_ori(r_wb: Rotation) -> Rotation:
    """What the ARCore phones store: the camera pose in the y-up world."""
    return _RX90.inv() * r_wb * _RZ90.inv()


def test_imunet_tango_and_arcore(tmp_path):
    root = tmp_path / "IMUNet_dataset"
    write_ridi(root, "Indoor_Subject_1_Tango_2", dur=2.0, rate=200.0)
    write_ridi(root, "Outdoor_Subjetc_2_S10_13", dur=2.0, rate=200.0, ori_fn=_arcore_ori, seed=1)
    write_ridi(root, "Outdoor_Subject_4_Pixel_1", dur=2.0, rate=200.0, ori_fn=_arcore_ori, seed=2)  # unknown device
    (root / "list_train.txt").write_text("Indoor_Subject_1_Tango_2\nOutdoor_Subject_4_Pixel_1\n")
    (root / "list_test.txt").write_text("Outdoor_Subjetc_2_S10_13\n")
    out = convert("imunet", root, tmp_path / "out", progress=False)
    t0 = RIDI_T0_NS / 1e9
    for h5 in only_h5(out):
        seq = read_sequence(h5)
        check_canonical(seq, t0)
        r_true, _, _, _ = motion(seq.imu.t_s - t0)
        assert angle_deg(Rotation.from_quat(seq.device_q_wb_xyzw), r_true).max() < 0.05
    assert read_sequence(out / "Outdoor_Subjetc_2_S10_13.h5").attrs["gt_convention"].startswith("arcore")
    assert read_sequence(out / "Outdoor_Subject_4_Pixel_1.h5").attrs["gt_convention"].startswith("arcore")
    assert read_sequence(out / "Indoor_Subject_1_Tango_2.h5").attrs["gt_convention"].startswith("tango")
    s = read_splits(out)
    assert s["test"] == ["Outdoor_Subjetc_2_S10_13"]
    assert sorted(s["train"] + s["val"]) == ["Indoor_Subject_1_Tango_2", "Outdoor_Subject_4_Pixel_1"]
    assert len(s["val"]) == 1


def test_imunet_wrong_convention_is_caught(tmp_path):
    # an S10 folder whose ori is NOT the ARCore camera pose: the gravity check must refuse it
    root = tmp_path / "imunet"
    write_ridi(root, "Indoor_Subject_1_S10_1", dur=2.0, rate=200.0)
    with pytest.raises(LioError, match=r"data\.csv: orientation: .*mean specific force"):
        convert("imunet", root, tmp_path / "out", progress=False)


# =========================================================================== OxIOD

OX_T0 = 1_500_000_000.0
OX_ATT_YAW = 0.6  # CoreMotion's arbitrary yaw
OX_X = Rotation.from_euler("z", 175, degrees=True) * Rotation.from_euler("x", 3, degrees=True)  # phone -> marker


def ox_rows(dur=3.0, rate=100.0, seed=0):
    rng = np.random.default_rng(seed)
    n = int(dur * rate) + 1
    t = np.round(OX_T0 + np.arange(n) / rate, 2)
    rel = t - OX_T0
    r, p, acc, gyro = motion(rel)
    r_att = Rotation.from_euler("z", OX_ATT_YAW) * r
    ypr = r_att.as_euler("ZXY")  # yaw, pitch, roll: R = Rz(yaw) Rx(pitch) Ry(roll)
    gravity = r_att.inv().apply(np.tile([0.0, 0.0, -1.0], (n, 1)))  # G, iOS sign: (0,0,-1) screen up
    user = -acc / G - gravity  # iOS raw acceleration = gravity + user = -specific force / g
    imu = np.column_stack([t, ypr[:, 2], ypr[:, 1], ypr[:, 0], gyro, gravity, user, rng.normal(size=(n, 3))])
    r_m = r * OX_X
    vt = np.round(t * 1e9).astype(np.int64)
    vi = [(int(vt[i]), i + 1, *p[i], *r_m[i].as_quat()) for i in range(n)]
    return imu, vi


def write_oxiod(root: Path, scene: str, session: str, k: int, *, imu_mutate=None, vi_mutate=None, vi=True, **kw):
    raw = root / scene / session / "raw"
    raw.mkdir(parents=True, exist_ok=True)
    imu, vrows = ox_rows(**kw)
    lines = [f"{r[0]:.2f}," + ",".join(repr(float(v)) for v in r[1:]) for r in imu]
    if imu_mutate:
        lines = imu_mutate(lines)
    (raw / f"imu{k}.csv").write_text("\n".join(lines) + "\n")
    if vi:
        vl = [f"{r[0]},{r[1]}," + ",".join(repr(float(v)) for v in r[2:]) for r in vrows]
        if vi_mutate:
            vl = vi_mutate(vl)
        (raw / f"vi{k}.csv").write_text("\n".join(vl) + "\n")
    return raw


def test_oxiod_ios_units_sign_and_vicon(tmp_path):
    root = tmp_path / "Oxford Inertial Odometry Dataset"
    write_oxiod(root, "slow walking", "data1", 1)
    out = convert("oxiod", root, tmp_path / "out", progress=False)
    (h5,) = only_h5(out)
    assert h5.name == "slow_walking_data1_1.h5"  # filename-safe
    seq = read_sequence(h5)
    assert seq.attrs["original_rate_hz"] == pytest.approx(100.0, rel=1e-3)
    assert "ns" in seq.attrs["gt_time"]
    # gt/q is the Vicon marker body: the truth times the (unknown to lio) extrinsic
    x_est = Rotation.from_quat(seq.attrs["oxiod_extrinsic_phone_to_marker_xyzw"])
    assert angle_deg(x_est, OX_X)[()] < 0.2  # the recorded estimate recovers it
    check_canonical(seq, OX_T0, gt_fix=OX_X.inv())
    assert seq.attrs["oxiod_extrinsic_residual_deg"] < 0.2
    assert seq.attrs["gravity_check_deg"] > 5  # raw marker orientation: recorded, not enforced
    # device/q = iOS attitude: truth in CoreMotion's own yaw; rotates the specific force to +z
    r_true, _, _, _ = motion(seq.imu.t_s - OX_T0)
    r_dev = Rotation.from_quat(seq.device_q_wb_xyzw)
    assert angle_deg(r_dev, Rotation.from_euler("z", OX_ATT_YAW) * r_true).max() < 0.05
    w = 2 * np.pi * FREQ
    az = -AMP * w**2 * np.sin(w * (seq.imu.t_s - OX_T0))
    assert np.allclose(r_dev.apply(seq.imu.acc_m_s2), np.column_stack([0 * az, 0 * az, G + az]), atol=0.08)
    assert seq.attrs["oxiod_world_yaw_offset_rad"] == pytest.approx(OX_ATT_YAW, abs=5e-3)


def test_oxiod_official_lists_and_quirks(tmp_path):
    root = tmp_path / "oxiod"
    write_oxiod(root, "handheld", "data1", 1, dur=1.5)
    write_oxiod(root, "handheld", "data1", 2, dur=1.5, seed=1)
    write_oxiod(root, "handheld", "data2", 1, dur=1.5, seed=2)
    write_oxiod(root, "handheld", "data3", 1, dur=1.5, seed=3)
    write_oxiod(root, "multi users", "user2", 1, dur=1.5, seed=4)
    write_oxiod(root, "handbag", "data2", 3, dur=1.5)  # a known-broken recording: skipped
    write_oxiod(root, "large scale", "floor1", 1, dur=1.5, vi=False)  # Tango truth: skipped
    (root / "handheld" / "Train.txt").write_text("data1\ndata2/imu1.csv\n")
    (root / "handheld" / "Test.txt").write_text("data3/raw/imu1.csv\n")
    out = convert("oxiod", root, tmp_path / "out", progress=False)
    assert [p.stem for p in only_h5(out)] == [
        "handheld_data1_1",
        "handheld_data1_2",
        "handheld_data2_1",
        "handheld_data3_1",
        "multi_users_user2_1",
    ]
    s = read_splits(out)
    assert s["test"] == ["handheld_data3_1"]
    assert sorted(s["train"] + s["val"]) == ["handheld_data1_1", "handheld_data1_2", "handheld_data2_1"]
    assert len(s["val"]) == 1


def test_oxiod_row_sync_fallback_and_swapped_rows(tmp_path):
    def relative_vicon_time(lines):  # a Vicon clock unrelated to the phone's, same rows
        return [f"{i * 10_000_000}," + line.split(",", 1)[1] for i, line in enumerate(lines)]

    def swap_rows(lines):
        return lines[:50] + [lines[51], lines[50]] + lines[52:]

    root = tmp_path / "ox"
    write_oxiod(root, "pocket", "data1", 1, vi_mutate=relative_vicon_time, imu_mutate=swap_rows)
    seq = read_sequence(only_h5(convert("oxiod", root, tmp_path / "out", progress=False))[0])
    assert "row by row" in seq.attrs["gt_time"]
    assert seq.attrs["imu_rows_swapped"] == 1
    check_canonical(seq, OX_T0, gt_fix=OX_X.inv())


def test_oxiod_android_long_table(tmp_path):
    root = tmp_path / "ox"
    raw = root / "multi devices" / "nexus 5" / "raw"
    raw.mkdir(parents=True)
    imu, vrows = ox_rows(dur=2.0)
    t_ms = np.round(imu[:, 0] * 1e3).astype(np.int64)
    _, _, acc, _ = motion(t_ms / 1e3 - OX_T0)
    _, _, _, gyro = motion((t_ms + 3) / 1e3 - OX_T0)  # the gyroscope has its own timestamps
    lines = []
    for i in range(len(t_ms)):
        lines.append(f"{t_ms[i]},1," + ",".join(repr(float(v)) for v in acc[i]))
        lines.append(f"{t_ms[i] + 3},4," + ",".join(repr(float(v)) for v in gyro[i]))
        lines.append(f"{t_ms[i] + 5},2,1.0,2.0,3.0")
    (raw / "imu1.csv").write_text("\n".join(lines) + "\n")
    (raw / "vi1.csv").write_text(
        "\n".join(f"{r[0]},{r[1]}," + ",".join(repr(float(v)) for v in r[2:]) for r in vrows) + "\n"
    )
    seq = read_sequence(only_h5(convert("oxiod", root, tmp_path / "out", progress=False))[0])
    assert seq.name == "multi_devices_nexus_5_1" and seq.device_q_wb_xyzw is None
    rel = seq.imu.t_s - OX_T0
    _, _, acc_t, gyro_t = motion(rel)
    assert np.allclose(seq.imu.gyro_rad_s, gyro_t, atol=2e-3)
    assert np.allclose(seq.imu.acc_m_s2, acc_t, atol=0.1)


def _dup_time(lines):
    return lines[:30] + [lines[29].split(",", 1)[0] + "," + lines[30].split(",", 1)[1]] + lines[31:]


def _drop_col(lines):
    return [",".join(line.split(",")[:-1]) for line in lines]


def _nan(lines):
    p = lines[7].split(",")
    p[4] = "NaN"
    return lines[:7] + [",".join(p)] + lines[8:]


def _trunc(lines):
    return lines[:-1] + [lines[-1][:20]]


@pytest.mark.parametrize(
    "where, mutate, pattern",
    [
        ("imu", _dup_time, r"imu1\.csv.*duplicate timestamp"),
        ("imu", _drop_col, r"imu1\.csv: has 15 columns; expected 16"),
        ("imu", _nan, r"imu1\.csv: row 8 holds NaN"),
        ("imu", _trunc, r"imu1\.csv: row \d+ has \d+ columns, expected 16 \(truncated"),
        ("vi", _drop_col, r"vi1\.csv: row 1 has 8 columns, expected 9"),
        ("vi", _dup_time, r"vi1\.csv: time \(column 1\): duplicate timestamp"),
    ],
)
def test_oxiod_bad_input(tmp_path, where, mutate, pattern):
    root = tmp_path / "ox"
    kw = {"imu_mutate": mutate} if where == "imu" else {"vi_mutate": mutate}
    write_oxiod(root, "handheld", "data1", 1, dur=1.0, **kw)
    with pytest.raises(LioError, match=pattern):
        convert("oxiod", root, tmp_path / "out", progress=False)
    assert not (tmp_path / "out").exists()


def test_oxiod_missing_vicon_and_unsynchronisable(tmp_path):
    root = tmp_path / "ox"
    write_oxiod(root, "handheld", "data1", 1, dur=1.0, vi=False)
    with pytest.raises(LioError, match=r"vi1\.csv: missing file"):
        convert("oxiod", root, tmp_path / "out", progress=False)

    def other_clock_fewer_rows(lines):
        return [f"{i * 10_000_000}," + line.split(",", 1)[1] for i, line in enumerate(lines)][:-5]

    root2 = tmp_path / "ox2"
    write_oxiod(root2, "handheld", "data1", 1, dur=1.0, vi_mutate=other_clock_fewer_rows)
    with pytest.raises(LioError, match=r"vi1\.csv: time \(column 1\): Vicon times .* overlap"):
        convert("oxiod", root2, tmp_path / "out2", progress=False)


def test_oxiod_single_session_and_degenerate_extrinsic(tmp_path, monkeypatch):
    import sys

    mod = sys.modules[__name__]
    monkeypatch.setattr(mod, "WOB_X", 0.0)  # pure yaw: the hand-eye fit is not observable
    monkeypatch.setattr(mod, "WOB_Y", 0.0)
    root = tmp_path / "ox"
    write_oxiod(root, "trolley", "data1", 2, dur=2.0)
    out = convert("oxiod", root / "trolley" / "data1", tmp_path / "out", progress=False)
    seq = read_sequence(out / "trolley_data1_2.h5")
    assert "oxiod_extrinsic_phone_to_marker_xyzw" not in seq.attrs
    assert seq.attrs["oxiod_extrinsic_note"].startswith("not estimated")
    check_canonical(seq, OX_T0, gt_fix=OX_X.inv())
