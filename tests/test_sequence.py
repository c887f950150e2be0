"""Canonical sequence: HDF5 round trip and validation errors that name file and field."""

from __future__ import annotations

import h5py
import numpy as np
import pytest

from lio.data.sequence import FORMAT_VERSION, GroundTruth, ImuData, read_sequence, write_sequence
from lio.errors import LioError


def test_round_trip_preserves_everything(tmp_path, make_sequence):
    seq = make_sequence().replace(notes="hello", attrs={"placement": "handheld", "gaps": [[1.0, 2.0]]})
    path = write_sequence(seq, tmp_path / "a.h5")
    back = read_sequence(path)
    assert back.name == seq.name and back.notes == "hello" and back.imu_rate_hz == 200.0
    np.testing.assert_array_equal(back.imu.t_s, seq.imu.t_s)
    np.testing.assert_array_equal(back.imu.acc_m_s2, seq.imu.acc_m_s2)
    np.testing.assert_array_equal(back.gt.q_wb_xyzw, seq.gt.q_wb_xyzw)
    np.testing.assert_array_equal(back.gt.v_w_m_s, seq.gt.v_w_m_s)
    np.testing.assert_array_equal(back.device_q_wb_xyzw, seq.device_q_wb_xyzw)
    assert back.attrs["placement"] == "handheld"
    with h5py.File(path) as f:
        assert f.attrs["format_version"] == FORMAT_VERSION
        assert f["imu"].attrs["imu_rate_hz"] == 200.0
        assert set(f["gt"].keys()) == {"t", "p", "q_xyzw", "v"}
    assert list(tmp_path.iterdir()) == [path]  # no temp file left


def _broken(seq, what):
    imu, gt = seq.imu, seq.gt
    if what == "nan_gyro":
        g = imu.gyro_rad_s.copy()
        g[5, 1] = np.nan
        return seq.replace(imu=ImuData(imu.t_s, g, imu.acc_m_s2)), "imu/gyro"
    if what == "duplicate_t":
        t = imu.t_s.copy()
        t[10] = t[9]
        return seq.replace(imu=ImuData(t, imu.gyro_rad_s, imu.acc_m_s2)), "imu/t"
    if what == "reversed_gt_t":
        t = gt.t_s.copy()
        t[3], t[4] = t[4], t[3]
        return seq.replace(gt=GroundTruth(t, gt.p_w_m, gt.q_wb_xyzw)), "gt/t"
    if what == "deg_per_s":
        return seq.replace(imu=ImuData(imu.t_s, np.rad2deg(imu.gyro_rad_s) * 200, imu.acc_m_s2)), "imu/gyro"
    if what == "g_units":
        return seq.replace(imu=ImuData(imu.t_s, imu.gyro_rad_s, imu.acc_m_s2 / 9.81)), "imu/acc"
    if what == "non_unit_q":
        return seq.replace(gt=GroundTruth(gt.t_s, gt.p_w_m, gt.q_wb_xyzw * 1.1)), "gt/q_xyzw"
    if what == "short_acc":
        return seq.replace(imu=ImuData(imu.t_s, imu.gyro_rad_s, imu.acc_m_s2[:-1])), "imu/acc"
    if what == "not_uniform":
        t = imu.t_s.copy()
        t[50:] += 0.003
        return seq.replace(imu=ImuData(t, imu.gyro_rad_s, imu.acc_m_s2)), "imu/t"
    if what == "bad_shape":
        return seq.replace(gt=GroundTruth(gt.t_s, gt.p_w_m[:, :2], gt.q_wb_xyzw)), "gt/p"
    raise AssertionError(what)


@pytest.mark.parametrize(
    "what",
    [
        "nan_gyro",
        "duplicate_t",
        "reversed_gt_t",
        "deg_per_s",
        "g_units",
        "non_unit_q",
        "short_acc",
        "not_uniform",
        "bad_shape",
    ],
)
def test_write_rejects_bad_data_naming_file_and_field(tmp_path, make_sequence, what):
    bad, field = _broken(make_sequence(), what)
    out = tmp_path / "bad.h5"
    with pytest.raises(LioError) as err:
        write_sequence(bad, out)
    assert str(out) in str(err.value) and field in str(err.value)
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_read_validates_what_another_tool_wrote(tmp_path, make_sequence):
    path = write_sequence(make_sequence(), tmp_path / "a.h5")
    with h5py.File(path, "r+") as f:
        f["imu/acc"][7, 2] = np.inf
    with pytest.raises(LioError, match="imu/acc: non-finite value at row 7"):
        read_sequence(path)


def test_read_errors(tmp_path, make_sequence):
    with pytest.raises(LioError, match="no such file"):
        read_sequence(tmp_path / "missing.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5 at all")
    with pytest.raises(LioError, match="not a readable HDF5"):
        read_sequence(junk)
    good = write_sequence(make_sequence(duration_s=30.0), tmp_path / "good.h5")
    data = good.read_bytes()
    trunc = tmp_path / "trunc.h5"
    trunc.write_bytes(data[: len(data) // 2])
    with pytest.raises(LioError) as err:
        read_sequence(trunc)
    assert "trunc.h5" in str(err.value)
    with h5py.File(good, "r+") as f:
        f.attrs["format_version"] = FORMAT_VERSION + 1
    with pytest.raises(LioError, match="newer than this lio reads"):
        read_sequence(good)
    other = tmp_path / "other.h5"
    with h5py.File(other, "w") as f:
        f.create_dataset("x", data=[1, 2])
    with pytest.raises(LioError, match="format_version"):
        read_sequence(other)


def test_stance_labels_round_trip_and_are_checked(tmp_path, make_sequence):
    seq = make_sequence(duration_s=2.0)
    n = len(seq.imu)
    lab = (np.arange(n) % 7 < 3).astype(np.uint8)
    back = read_sequence(write_sequence(seq.replace(stance_labels=lab), tmp_path / "s.h5"))
    assert back.stance_labels.dtype == bool
    np.testing.assert_array_equal(back.stance_labels, lab.astype(bool))
    assert read_sequence(write_sequence(seq, tmp_path / "n.h5")).stance_labels is None
    for bad, msg in ((lab[:-1], "expected"), (lab * 2, "0 or 1"), (lab.astype(str), "0 / 1")):
        with pytest.raises(LioError, match=f"imu/stance: .*{msg}"):
            write_sequence(seq.replace(stance_labels=bad), tmp_path / "bad.h5")
    assert not (tmp_path / "bad.h5").exists()
