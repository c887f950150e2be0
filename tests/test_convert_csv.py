"""``lio convert csv``: a simulated recording written as the generic export and as each logger preset's
files, converted back and compared with the truth put in; bad files fail with one line, leaving nothing.

Where the streams share the simulated timestamps the round trip is exact to 1e-9. Separate accelerometer
and gyroscope streams at other, jittery rates are checked against the analytic signal they sample.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import lio_error_line

from lio.data.converters import convert
from lio.data.converters.csv_read import axes_matrix
from lio.data.exporters import CSV_MAPPING, export_csv
from lio.data.sequence import ImuData, read_sequence
from lio.data.simulator import simulate_sequence
from lio.errors import LioError
from lio.geometry import Rotation

G0 = 9.80665
RATE = 200.0


@pytest.fixture(scope="module")
def sim():
    return simulate_sequence("walk", 12.0, seed=3)


def converted(tmp_path: Path, src: Path, name: str = "out", **options):
    out = convert("csv", src, tmp_path / name, progress=False, options=options)
    files = sorted(out.glob("*.h5"))
    assert (out / "splits.json").is_file()
    return [read_sequence(f) for f in files]


def assert_same_imu(seq, ref, atol=1e-9):
    assert seq.imu_rate_hz == ref.imu_rate_hz
    assert np.allclose(seq.imu.t_s, ref.imu.t_s, rtol=0, atol=atol)
    assert np.allclose(seq.imu.gyro_rad_s, ref.imu.gyro_rad_s, rtol=0, atol=atol)
    assert np.allclose(seq.imu.acc_m_s2, ref.imu.acc_m_s2, rtol=0, atol=atol)


def write_csv(path: Path, header: list[str], cols: list[np.ndarray], delimiter: str = ",", decimal: str = "."):
    path.parent.mkdir(parents=True, exist_ok=True)
    data = np.column_stack(cols)
    with open(path, "w") as fh:
        fh.write(delimiter.join(f'"{h}"' for h in header) + "\n")
        for row in data:
            fh.write(delimiter.join(f"{x:.17g}".replace(".", decimal) for x in row) + "\n")
    return path


# --------------------------------------------------------------------------- generic mapping


def test_export_round_trip_is_exact(tmp_path, sim):
    src = export_csv(sim, tmp_path / "rec.csv")
    (seq,) = converted(tmp_path, src, **CSV_MAPPING)
    assert_same_imu(seq, sim)
    assert np.allclose(seq.gt.p_w_m, sim.gt.p_w_m, atol=1e-9)
    assert np.allclose(seq.gt.q_wb_xyzw, sim.gt.q_wb_xyzw, atol=1e-9)
    assert seq.attrs["gravity_check_deg"] < 30 and seq.attrs["imu_streams"] == "one timeline"


def test_yaml_mapping_units_time_and_axes(tmp_path, sim):
    """ms integer time, g and deg/s, rotated sensor axes and the sensor's pose: back to the body frame in SI."""
    axes = "y,-x,z"  # body x = sensor y, body y = -sensor x
    m = axes_matrix(axes)
    t_ms = np.round(sim.imu.t_s * 1000).astype(np.int64)
    acc_s, gyro_s = sim.imu.acc_m_s2 @ m, sim.imu.gyro_rad_s @ m  # v_sensor = M^T v_body
    q_ws = (Rotation.from_quat(sim.gt.q_wb_xyzw) * Rotation.from_matrix(m)).as_quat()  # R_ws = R_wb M
    path = tmp_path / "rec.csv"
    with open(path, "w") as fh:
        fh.write("stamp,ax,ay,az,wx,wy,wz,px,py,pz,qw,qx,qy,qz\n")
        for i, t in enumerate(t_ms):
            vals = [*(acc_s[i] / G0), *np.degrees(gyro_s[i]), *sim.gt.p_w_m[i], q_ws[i, 3], *q_ws[i, :3]]
            fh.write(f"{t}," + ",".join(f"{x:.17g}" for x in vals) + "\n")
    cfg = tmp_path / "map.yaml"
    cfg.write_text(
        "time_col: stamp\ntime_unit: ms\nacc_cols: [ax, ay, az]\nacc_unit: g\ngyro_cols: [wx, wy, wz]\n"
        f"gyro_unit: deg/s\naxes: '{axes}'\ngt_p_cols: [px, py, pz]\ngt_q_cols: [qx, qy, qz, qw]\n"
        "device_q_cols: [qx, qy, qz, qw]\n"
    )
    (seq,) = converted(tmp_path, path, config=cfg)
    assert_same_imu(seq, sim)
    rel = Rotation.from_quat(seq.gt.q_wb_xyzw).inv() * Rotation.from_quat(sim.gt.q_wb_xyzw)
    assert rel.magnitude().max() < 1e-9  # the sensor's pose turned into the body's
    rel = Rotation.from_quat(seq.device_q_wb_xyzw).inv() * Rotation.from_quat(sim.gt.q_wb_xyzw)
    assert rel.magnitude().max() < 1e-9 and "as R_wb" in seq.attrs["device_orientation"]
    # an option overrides the YAML: reading the time as s is caught as an implausible rate
    with pytest.raises(LioError, match="wrong time unit"):
        converted(tmp_path, path, "o2", config=cfg, time_unit="s")


def signal(t: np.ndarray):
    """Smooth analytic body-frame gyro [rad/s] and specific force [m/s^2] at times ``t``."""
    w = np.stack([0.3 * np.sin(2.1 * t), 0.2 * np.cos(1.3 * t), 0.5 * np.sin(0.7 * t + 1)], axis=1)
    f = np.stack([0.8 * np.sin(3.0 * t), 0.5 * np.cos(2.3 * t), G0 + 0.6 * np.sin(4.1 * t)], axis=1)
    return w, f


def jittery_times(rate_hz: float, t0: float, dur: float, rng) -> np.ndarray:
    n = int(dur * rate_hz)
    return t0 + np.arange(n) / rate_hz + rng.uniform(-0.2, 0.2, n) / rate_hz


def test_separate_files_at_different_jittery_rates(tmp_path):
    rng = np.random.default_rng(0)
    t_acc, t_gyro = jittery_times(400.0, 10.0, 12.0, rng), jittery_times(100.0, 10.3, 11.0, rng)
    write_csv(tmp_path / "rec" / "acc.csv", ["t", "fx", "fy", "fz"], [t_acc, signal(t_acc)[1]])
    write_csv(tmp_path / "rec" / "gyro.csv", ["t", "wx", "wy", "wz"], [t_gyro, signal(t_gyro)[0]])
    (seq,) = converted(
        tmp_path, tmp_path / "rec", time_col="t", acc_cols="fx,fy,fz", gyro_cols="wx,wy,wz", axes="x,y,z"
    )
    t = seq.imu.t_s
    assert t[0] >= 10.3 and t[-1] <= 21.3 + 1e-9 and np.allclose(np.diff(t), 1 / RATE)
    w, f = signal(t)
    inner = (t > t[0] + 0.1) & (t < t[-1] - 0.1)  # the zero-phase low-pass's edges
    assert np.abs(seq.imu.gyro_rad_s - w)[inner].max() < 2e-3  # linear interpolation of 100 Hz: h^2 w^2 A / 8
    assert np.abs(seq.imu.acc_m_s2 - f)[inner].max() < 2e-3
    assert "accelerometer timestamps" in seq.attrs["imu_streams"]
    assert 90 < seq.attrs["gyro_rate_hz"] < 110 and 380 < seq.attrs["acc_rate_hz"] < 420


def test_one_file_with_interleaved_streams(tmp_path):
    """Rows of one stream leave the other's cells empty."""
    rng = np.random.default_rng(1)
    t_acc, t_gyro = jittery_times(250.0, 0.0, 6.0, rng), jittery_times(90.0, 0.0, 6.0, rng)
    rows = [(t, "a", v) for t, v in zip(t_acc, signal(t_acc)[1], strict=True)]
    rows += [(t, "g", v) for t, v in zip(t_gyro, signal(t_gyro)[0], strict=True)]
    path = tmp_path / "mixed.csv"
    with open(path, "w") as fh:
        fh.write("time,ax,ay,az,gx,gy,gz\n")
        for t, kind, v in sorted(rows, key=lambda r: r[0]):
            cells = [f"{x:.17g}" for x in v]
            fh.write(f"{t:.17g}," + (",".join(cells) + ",,," if kind == "a" else ",,," + ",".join(cells)) + "\n")
    (seq,) = converted(tmp_path, path, time_col="time", acc_cols="ax,ay,az", gyro_cols="gx,gy,gz")
    w, f = signal(seq.imu.t_s)
    inner = slice(20, -20)
    assert np.abs(seq.imu.gyro_rad_s - w)[inner].max() < 3e-3
    assert np.abs(seq.imu.acc_m_s2 - f)[inner].max() < 3e-3


# --------------------------------------------------------------------------- presets


def phyphox_dir(root: Path, seq, *, linear: bool = False, delimiter: str = ",", decimal: str = "."):
    t, f, w = seq.imu.t_s, seq.imu.acc_m_s2, seq.imu.gyro_rad_s
    kind = "Linear Acceleration" if linear else "Acceleration"
    acc_h = ["Time (s)", *(f"{kind} {a} (m/s^2)" for a in "xyz"), "Absolute acceleration (m/s^2)"]
    gyro_h = ["Time (s)", *(f"Gyroscope {a} (rad/s)" for a in "xyz"), "Absolute (rad/s)"]
    write_csv(root / "Accelerometer.csv", acc_h, [t, f, np.linalg.norm(f, axis=1)], delimiter, decimal)
    write_csv(root / "Gyroscope.csv", gyro_h, [t, w, np.linalg.norm(w, axis=1)], delimiter, decimal)
    (root / "meta").mkdir()
    (root / "meta" / "device.csv").write_text('"property","value"\n"deviceModel","Pixel"\n')
    return root


def test_phyphox_round_trip(tmp_path, sim):
    (seq,) = converted(tmp_path, phyphox_dir(tmp_path / "Gyro Acc 2026-01-01", sim), preset="phyphox")
    assert_same_imu(seq, sim)
    assert seq.name == "Gyro_Acc_2026-01-01" and seq.attrs["logger"] == "phyphox"


def test_phyphox_semicolon_decimal_comma(tmp_path, sim):
    src = phyphox_dir(tmp_path / "rec", sim, delimiter=";", decimal=",")
    (seq,) = converted(tmp_path, src, preset="phyphox")
    assert_same_imu(seq, sim)


def test_phyphox_without_g_is_refused(tmp_path, sim):
    src = phyphox_dir(tmp_path / "rec", sim, linear=True)
    with pytest.raises(LioError, match="Acceleration with g") as exc:
        converted(tmp_path, src, preset="phyphox")
    assert "Accelerometer.csv" in str(exc.value) and "Linear Acceleration x" in str(exc.value)


T0_NS = 1_767_225_600_000_000_000  # 2026-01-01 UTC: Sensor Logger's UNIX-ns clock


def sensorlogger_dir(root: Path, seq, *, ios: bool = False):
    """Gyroscope.csv + TotalAcceleration.csv (Android) or Accelerometer.csv + Gravity.csv (iOS)."""
    root.mkdir(parents=True)
    ns = T0_NS + np.round(seq.imu.t_s * 1e9).astype(np.int64)
    elapsed = seq.imu.t_s - 0.05

    def write(name: str, v: np.ndarray):
        with open(root / name, "w") as fh:
            fh.write("time,seconds_elapsed,z,y,x\n")
            for i in range(len(ns)):
                fh.write(f"{ns[i]},{elapsed[i]:.9f},{v[i, 2]:.17g},{v[i, 1]:.17g},{v[i, 0]:.17g}\n")

    write("Gyroscope.csv", seq.imu.gyro_rad_s)
    q = seq.gt.q_wb_xyzw if not ios else Rotation.from_quat(seq.gt.q_wb_xyzw).inv().as_quat()  # either direction
    with open(root / "Orientation.csv", "w") as fh:
        fh.write("time,seconds_elapsed,qz,qy,qx,qw,roll,pitch,yaw\n")
        for i in range(len(ns)):
            fh.write(f"{ns[i]},{elapsed[i]:.9f},{q[i, 2]:.17g},{q[i, 1]:.17g},{q[i, 0]:.17g},{q[i, 3]:.17g},0,0,0\n")
    if ios:
        from lio.geometry import interpolate_rotations

        g_b = interpolate_rotations(seq.imu.t_s, seq.gt.t_s, seq.gt.q_wb_xyzw).inv().apply([0.0, 0.0, G0])
        write("Gravity.csv", g_b)
        write("Accelerometer.csv", seq.imu.acc_m_s2 - g_b)  # acceleration without gravity
    else:
        write("TotalAcceleration.csv", seq.imu.acc_m_s2)
        write("Accelerometer.csv", np.zeros_like(seq.imu.acc_m_s2))  # gravity removed: not used
    platform = "ios" if ios else "android"
    (root / "Metadata.csv").write_text(f"version,device name,recording time,platform\n3,phone,2026-01-01,{platform}\n")
    return root


@pytest.mark.parametrize("ios", [False, True])
def test_sensorlogger_round_trip(tmp_path, sim, ios):
    """Times are UNIX seconds in float64 (0.24 us resolution in 2026): the samples land within ~1e-5 m/s^2."""
    root = tmp_path / "exports"
    sensorlogger_dir(root / "2026-01-01_10-00-00", sim, ios=ios)
    sensorlogger_dir(root / "2026-01-01_11-00-00", sim, ios=ios)
    seqs = converted(tmp_path, root, preset="sensorlogger")
    assert [s.name for s in seqs] == ["2026-01-01_10-00-00", "2026-01-01_11-00-00"]
    for seq in seqs:
        assert np.allclose(seq.imu.t_s - T0_NS * 1e-9, sim.imu.t_s, atol=1e-6)
        assert np.allclose(seq.imu.gyro_rad_s, sim.imu.gyro_rad_s, atol=1e-4)
        assert np.allclose(seq.imu.acc_m_s2, sim.imu.acc_m_s2, atol=1e-4)
        assert seq.attrs["platform"] == ("ios" if ios else "android")
        assert ("Gravity.csv" in seq.attrs["acc_source"]) == ios
        rel = Rotation.from_quat(seq.device_q_wb_xyzw).inv() * Rotation.from_quat(sim.gt.q_wb_xyzw)
        assert rel.magnitude().max() < 1e-4
        assert ("inverted" in seq.attrs["device_orientation"]) == ios


def test_sensorlogger_acc_sign_for_unstandardised_ios(tmp_path, sim):
    flipped = sim.replace(imu=ImuData(sim.imu.t_s, sim.imu.gyro_rad_s, -sim.imu.acc_m_s2))  # iOS: -f
    src = sensorlogger_dir(tmp_path / "rec", flipped)
    (seq,) = converted(tmp_path, src, preset="sensorlogger", acc_sign=-1)
    assert np.allclose(seq.imu.acc_m_s2, sim.imu.acc_m_s2, atol=1e-4)


def test_sensorlogger_without_gravity_is_refused(tmp_path, sim):
    src = sensorlogger_dir(tmp_path / "rec", sim)
    (src / "TotalAcceleration.csv").unlink()
    with pytest.raises(LioError, match="Gravity.csv"):
        converted(tmp_path, src, preset="sensorlogger")


YAW_RATE = 0.3  # rad/s, of the AHRS orientation in the GetSensorData logs


def gsd_log(path: Path, rng, *, dur: float = 8.0, t0: float = 5000.0):
    """A GetSensorData log: % header, ACCE ~ 200 Hz and GYRO ~ 100 Hz jittery, other sensors' lines."""
    t_acc, t_gyro = jittery_times(200.0, t0, dur, rng), jittery_times(100.0, t0 + 0.02, dur - 0.05, rng)

    def line(tag: str, t: float, v: np.ndarray) -> tuple[float, str]:
        return t, f"{tag};{t - t0 + 0.1:.3f};{t:.6f};" + ";".join(f"{x:.8f}" for x in v) + ";3"

    lines = [line("ACCE", t, f) for t, f in zip(t_acc, signal(t_acc)[1], strict=True)]
    lines += [line("GYRO", t, w) for t, w in zip(t_gyro, signal(t_gyro)[0], strict=True)]
    lines += [(t, f"MAGN;{t - t0:.3f};{t:.6f};10.0;-20.0;30.0;3") for t in t_gyro[::5]]
    t_ahrs = jittery_times(50.0, t0, dur, rng)
    q = Rotation.from_euler("z", YAW_RATE * (t_ahrs - t0)[:, None]).as_quat()  # rotation vector: x, y, z with w >= 0
    lines += [line("AHRS", t, np.concatenate([[1.0, 2.0, 3.0], v[:3]])) for t, v in zip(t_ahrs, q, strict=True)]
    lines += [(t0 + 1, "POSI;1.000;1;40.31;-3.48;0;0")]
    header = "% LogFile created by the 'GetSensorData' App for Android.\n% Phone used for this logfile:\n"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(header + "\n".join(s for _, s in sorted(lines)) + "\n")
    return path


def test_getsensordata_round_trip(tmp_path):
    rng = np.random.default_rng(2)
    gsd_log(tmp_path / "ipin" / "T01_01.txt", rng)
    gsd_log(tmp_path / "ipin" / "T01_02.txt", rng)
    (tmp_path / "ipin" / "notes.txt").write_text("not a log\n")
    seqs = converted(tmp_path, tmp_path / "ipin", preset="getsensordata")
    assert [s.name for s in seqs] == ["T01_01", "T01_02"]
    for seq in seqs:
        w, f = signal(seq.imu.t_s)
        inner = slice(20, -20)
        assert np.abs(seq.imu.gyro_rad_s - w)[inner].max() < 3e-3  # 1e-8 rounding in the file, 100 Hz interp
        assert np.abs(seq.imu.acc_m_s2 - f)[inner].max() < 3e-3
        assert seq.attrs["time_column_read"] == "SensorTimestamp"
        yaw = Rotation.from_euler("z", YAW_RATE * (seq.imu.t_s - 5000.0)[:, None])
        assert (Rotation.from_quat(seq.device_q_wb_xyzw).inv() * yaw).magnitude()[inner].max() < 1e-3


# --------------------------------------------------------------------------- bad input


def test_bad_csv_one_line_and_nothing_left(tmp_path, capsys, sim):
    src = export_csv(sim, tmp_path / "rec.csv")
    parent = tmp_path / "out"
    parent.mkdir()
    base = ["convert", "csv", str(src), str(parent / "conv"), "--time-col", "t_s"]
    cols = ["--acc-cols", "acc_x_m_s2,acc_y_m_s2,acc_z_m_s2", "--gyro-cols", "gyro_x_rad_s,gyro_y_rad_s,gyro_z_rad_s"]
    err = lio_error_line([*base, "--acc-cols", "acc_x,acc_y,acc_z", cols[2], cols[3]], capsys)
    assert "rec.csv" in err and "acc_x" in err and "accelerometer" in err
    err = lio_error_line([*base, *cols, "--axes", "x,-y,z"], capsys)
    assert "mirrors" in err
    err = lio_error_line([*base, *cols, "--gt-p-cols", "p_x_m,p_y_m,p_z_m", "--gt-q-cols", "q_w,q_x,q_y,q_z"], capsys)
    assert "q_w" in err  # wxyz read as xyzw: caught by the gravity check
    err = lio_error_line(
        ["convert", "csv", str(src), str(parent / "conv"), "--preset", "phyphox", "--time-col", "t"], capsys
    )
    assert "time_col" in err and "preset" in err
    err = lio_error_line([*base, *cols, "--imu-topic", "/imu"], capsys)
    assert "--imu-topic" in err
    lines = src.read_text().splitlines()
    lines[50] = lines[50].replace(lines[50].split(",")[5], "abc", 1)
    bad = tmp_path / "bad.csv"
    bad.write_text("\n".join(lines) + "\n")
    err = lio_error_line(["convert", "csv", str(bad), str(parent / "conv"), "--time-col", "t_s", *cols], capsys)
    assert "bad.csv" in err and "line 51" in err and "acc_y_m_s2" in err
    assert list(parent.iterdir()) == []


def test_mapping_errors_name_the_key(tmp_path):
    cfg = tmp_path / "m.yaml"
    cfg.write_text("time_col: t\nacc_cols: [a, b]\ngyro_cols: [x, y, z]\n")
    with pytest.raises(LioError, match="acc_cols"):
        converted(tmp_path, cfg, config=cfg)
    cfg.write_text("time_col: t\nacc_cols: [a, b, c]\ngyro_cols: [x, y, z]\ncolumns: 3\n")
    with pytest.raises(LioError, match="columns"):
        converted(tmp_path, cfg, config=cfg)
    with pytest.raises(LioError, match="gt_q_cols"):
        converted(tmp_path, cfg, time_col="t", acc_cols="a,b,c", gyro_cols="x,y,z", gt_p_cols="p,q,r")
    assert not math.isnan(axes_matrix("-x,-y,z")[0, 0])
    with pytest.raises(LioError, match="axes"):
        axes_matrix("x,x,z")


def zip_folder(folder: Path, zip_path: Path, *, top: bool) -> Path:
    import zipfile

    with zipfile.ZipFile(zip_path, "w") as zf:
        for f in sorted(folder.rglob("*")):
            if f.is_file():
                zf.write(f, (Path(folder.name) if top else Path()) / f.relative_to(folder))
    return zip_path


def test_zipped_exports(tmp_path, sim):
    """Sensor Logger zips (with a top folder) beside an unzipped recording; a flat phyphox zip."""
    import shutil

    root = tmp_path / "exports"
    sensorlogger_dir(root / "walk_a", sim)
    sensorlogger_dir(tmp_path / "walk_b", sim)
    zip_folder(tmp_path / "walk_b", root / "walk_b.zip", top=True)
    seqs = converted(tmp_path, root, preset="sensorlogger")
    assert [s.name for s in seqs] == ["walk_a", "walk_b"]
    assert np.allclose(seqs[1].imu.acc_m_s2, sim.imu.acc_m_s2, atol=1e-4)
    src = phyphox_dir(tmp_path / "phy", sim)
    zipped = zip_folder(src, tmp_path / "phy.zip", top=False)
    shutil.rmtree(src)  # read from the zip alone
    (seq,) = converted(tmp_path, zipped, "o2", preset="phyphox")
    assert_same_imu(seq, sim)
    assert seq.name == "phy"
    # errors name the zip, not the temporary folder; a damaged zip is one error
    phyphox_dir(tmp_path / "lin", sim, linear=True)
    with pytest.raises(LioError, match=r"lin\.zip/Accelerometer\.csv"):
        converted(tmp_path, zip_folder(tmp_path / "lin", tmp_path / "lin.zip", top=False), "o3", preset="phyphox")
    bad = tmp_path / "bad.zip"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(LioError, match="not a readable zip"):
        converted(tmp_path, bad, "o4", preset="phyphox")


def test_real_euroc_files_through_a_mapping(tmp_path):
    """EuRoC's own CSVs (``#timestamp [ns]`` header, integer ns) read by a column mapping give the same IMU
    and ground truth as the ``euroc`` converter, on the same grid points."""
    from conftest import EUROC_DIR, need_real_data

    need_real_data(EUROC_DIR)
    mav0 = EUROC_DIR / "V2_01_easy" / "mav0"
    rec = tmp_path / "V2_01_easy"
    rec.mkdir()
    (rec / "imu.csv").symlink_to((mav0 / "imu0" / "data.csv").resolve())
    (rec / "gt.csv").symlink_to((mav0 / "state_groundtruth_estimate0" / "data.csv").resolve())
    ax = [f"{k}_RS_S_{a} [{u}]" for k, u in (("w", "rad s^-1"), ("a", "m s^-2")) for a in "xyz"]
    cfg = tmp_path / "euroc.yaml"
    cfg.write_text(
        "time_col: '#timestamp [ns]'\ntime_unit: ns\n"
        f"gyro_cols: {ax[:3]}\nacc_cols: {ax[3:]}\n"
        "gt_p_cols: ['p_RS_R_x [m]', 'p_RS_R_y [m]', 'p_RS_R_z [m]']\n"
        "gt_q_cols: ['q_RS_x []', 'q_RS_y []', 'q_RS_z []', 'q_RS_w []']\n"
    )
    (seq,) = converted(tmp_path, rec, config=cfg)
    ref = read_sequence(next(convert("euroc", mav0.parent, tmp_path / "ref", progress=False).glob("*.h5")))
    k0 = int(np.argmin(np.abs(seq.imu.t_s - ref.imu.t_s[0])))  # the euroc converter crops to the truth's span
    assert abs(seq.imu.t_s[k0] - ref.imu.t_s[0]) < 1e-6
    n = min(len(ref.imu), len(seq.imu) - k0)
    assert n > 0.95 * len(ref.imu)
    # measured 2.1e-5 rad/s and 3.5e-4 m/s^2: the two grids differ by one float64 step of UNIX seconds (0.24 us)
    assert np.abs(seq.imu.gyro_rad_s[k0 : k0 + n] - ref.imu.gyro_rad_s[:n]).max() < 1e-4
    assert np.abs(seq.imu.acc_m_s2[k0 : k0 + n] - ref.imu.acc_m_s2[:n]).max() < 2e-3
    assert np.allclose(seq.gt.p_w_m[: len(ref.gt)], ref.gt.p_w_m[: len(seq.gt)], atol=1e-9)
    assert seq.attrs["gravity_check_deg"] < 5


def test_headerless_file_by_column_index(tmp_path, sim):
    """Without a header row the columns are named by their 0-based index; integer us time."""
    t_us = np.round(sim.imu.t_s * 1e6).astype(np.int64) + 10**12
    path = tmp_path / "raw.txt.csv"
    with open(path, "w") as fh:
        fh.write("# logger v1, no header\n")
        for i, t in enumerate(t_us):
            v = [*sim.imu.gyro_rad_s[i], *sim.imu.acc_m_s2[i]]
            fh.write(f"{t};" + ";".join(f"{x:.17g}".replace(".", ",") for x in v) + "\n")
    (seq,) = converted(tmp_path, path, time_col="0", time_unit="us", gyro_cols="1,2,3", acc_cols="4,5,6")
    assert np.allclose(seq.imu.t_s - 1e6, sim.imu.t_s, atol=1e-9)
    assert np.abs(seq.imu.acc_m_s2 - sim.imu.acc_m_s2).max() < 1e-9


def test_folder_of_recordings(tmp_path, sim):
    root = tmp_path / "walks"
    for name in ("a", "b"):
        (root / name).mkdir(parents=True)
        export_csv(sim, root / name / "rec.csv")
    seqs = converted(tmp_path, root, **CSV_MAPPING)
    assert [s.name for s in seqs] == ["a", "b"]
    for s in seqs:
        assert_same_imu(s, sim)
