"""Hostile but well-formed input: names with control characters, ragged CSV rows, a ground truth that
covers a sliver of the recording, TUM stamps offset in time or written in another unit."""

from __future__ import annotations

import dataclasses
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import lio_error_line

from lio.data.converters import convert
from lio.data.sequence import check_name, read_header, read_sequence, write_sequence
from lio.data.simulator import simulate_sequence
from lio.errors import LioError, LioWarning
from lio.trajectory import Trajectory, write_tum


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    return write_sequence(simulate_sequence("ref", 30.0, seed=2), tmp_path_factory.mktemp("ref") / "ref.h5")


# --------------------------------------------------------------------------- 1: control characters in names


@pytest.mark.parametrize("name", ["a\nb", "a\tb", "a\rb", "a\x1bb", "a\x7fb", "a\x85b", "a\u2028b"])
def test_name_with_control_character_is_refused_on_write(tmp_path, name):
    seq = dataclasses.replace(simulate_sequence("ok", 2.0, seed=1), name=name)
    with pytest.raises(LioError, match="control character") as e:
        write_sequence(seq, tmp_path / "x.h5")
    assert e.value.field == "name"
    assert not (tmp_path / "x.h5").exists()


def test_nul_in_name_is_refused():
    with pytest.raises(LioError) as e:
        check_name("a\0b")
    assert e.value.field == "name"


@pytest.mark.parametrize("name", ["Ünïcødé_walk", "步行-1", "run 2 (café)", "walk🚶"])
def test_printable_unicode_names_stay_allowed(name):
    assert check_name(name) == name


def test_name_with_newline_is_refused_on_read(reference, tmp_path):
    path = tmp_path / "bad.h5"
    path.write_bytes(reference.read_bytes())
    with h5py.File(path, "r+") as f:
        f.attrs["name"] = "a\nb"
    for reader in (read_sequence, read_header):
        with pytest.raises(LioError, match="control character") as e:
            reader(path)
        assert e.value.field == "name" and str(path) in str(e.value)
        assert "\n" not in str(e.value)


def test_converter_refuses_a_folder_name_with_a_newline(tmp_path):
    from conftest import write_euroc_at_rest

    root = write_euroc_at_rest(tmp_path / "src", ["a\nb"])
    with pytest.raises(LioError, match="control character") as e:
        convert("euroc", root, tmp_path / "out", progress=False)
    assert e.value.field == "name"
    assert not (tmp_path / "out").exists()


# --------------------------------------------------------------------------- 2: ragged CSV rows

HEADER = "t,ax,ay,az,gx,gy,gz\n"


def _csv_rows(n: int = 1200) -> list[str]:
    return [f"{k / 200:.3f},0,0,9.81,0,0,0\n" for k in range(n)]


def _convert_csv(tmp_path: Path, path: Path):
    return convert(
        "csv",
        path,
        tmp_path / "out",
        progress=False,
        options={"time_col": "t", "acc_cols": "ax,ay,az", "gyro_cols": "gx,gy,gz"},
    )


@pytest.mark.parametrize(("row", "n"), [("2.495,1,2,3\n", 4), ("2.495,0,0,9.81,0,0,0,7\n", 8)])
def test_csv_row_with_wrong_field_count_is_refused(tmp_path, row, n):
    rows = _csv_rows()
    rows[499] = row  # file line 501 (header is line 1)
    path = tmp_path / "rec.csv"
    path.write_text(HEADER + "".join(rows))
    with pytest.raises(LioError, match=rf"line 501: {n} fields, but the header has 7") as e:
        _convert_csv(tmp_path, path)
    assert str(path) in str(e.value)
    assert not (tmp_path / "out").exists()


def test_csv_ragged_row_is_one_error_line_from_the_cli(tmp_path, capsys):
    rows = _csv_rows()
    rows[10] = "0.050,1,2,3\n"
    path = tmp_path / "rec.csv"
    path.write_text(HEADER + "".join(rows))
    args = ["convert", "csv", path, tmp_path / "out", "--time-col", "t"]
    args += ["--acc-cols", "ax,ay,az", "--gyro-cols", "gx,gy,gz"]
    line = lio_error_line([str(a) for a in args], capsys)
    assert f"{path}: line 12: 4 fields" in line


def test_csv_trailing_delimiter_and_full_rows_still_convert(tmp_path):
    path = tmp_path / "rec.csv"
    path.write_text(HEADER + "".join(r.rstrip("\n") + ",\n" for r in _csv_rows()))
    out = _convert_csv(tmp_path, path)
    assert len(list(out.glob("*.h5"))) == 1


# --------------------------------------------------------------------------- 3: ground truth covering a sliver


def _write_euroc(root: Path, name: str, imu_s: float, gt_from_s: float, gt_to_s: float) -> Path:
    t0 = 1_403_636_579_758_555_392
    ns = t0 + np.arange(int(imu_s * 200) + 1) * 5_000_000
    gt_ns = ns[(ns >= t0 + int(gt_from_s * 1e9)) & (ns <= t0 + int(gt_to_s * 1e9))]
    imu = "#timestamp\n" + "".join(f"{t},0,0,0,0,0,9.81\n" for t in ns)
    gt = "#timestamp\n" + "".join(f"{t},0,0,0,1,0,0,0\n" for t in gt_ns)
    for sub, text in (("imu0", imu), ("state_groundtruth_estimate0", gt)):
        (root / name / "mav0" / sub).mkdir(parents=True)
        (root / name / "mav0" / sub / "data.csv").write_text(text)
    return root


def test_euroc_ground_truth_covering_a_sliver_warns(tmp_path):
    root = _write_euroc(tmp_path / "src", "short_gt", imu_s=145.0, gt_from_s=20.0, gt_to_s=30.0)
    with pytest.warns(LioWarning) as rec:
        convert("euroc", root, tmp_path / "out", progress=False)
    msgs = [str(w.message) for w in rec if issubclass(w.category, LioWarning)]
    assert len(msgs) == 1, msgs
    msg = msgs[0]
    assert "short_gt" in msg and "135.0 s (93 %) of the IMU dropped" in msg, msg
    assert "20.0 s at the start" in msg and "115.0 s at the end" in msg
    assert "\n" not in msg
    seq = read_sequence(tmp_path / "out" / "short_gt.h5")
    assert seq.imu.t_s[-1] - seq.imu.t_s[0] == pytest.approx(10.0, abs=0.01)


@pytest.mark.parametrize(("imu_s", "gt_from_s", "gt_to_s"), [(30.0, 1.0, 29.0), (3.0, 0.5, 2.8), (60.0, 2.5, 57.6)])
def test_euroc_trim_of_a_few_seconds_does_not_warn(tmp_path, imu_s, gt_from_s, gt_to_s):
    """EuRoC's own recordings drop up to ~3.5 s; a short recording may drop a large fraction of a second."""
    root = _write_euroc(tmp_path / "src", "normal", imu_s=imu_s, gt_from_s=gt_from_s, gt_to_s=gt_to_s)
    with warnings.catch_warnings():
        warnings.simplefilter("error", LioWarning)
        convert("euroc", root, tmp_path / "out", progress=False)


# --------------------------------------------------------------------------- 4: offset vs unit mix-up


def test_metrics_offset_stamps_are_diagnosed_as_offset(reference, tmp_path, capsys):
    gt = read_sequence(reference).gt
    path = write_tum(tmp_path / "late.tum", Trajectory(gt.t_s + 1000.0, gt.p_w_m, gt.q_wb_xyzw))
    line = lio_error_line(["metrics", str(path), str(reference)], capsys)
    assert f"{path}: " in line and "t_est" not in line
    assert "offset by about 1000 s" in line
    assert "look like" not in line and "ms" not in line.split("offset")[1]


@pytest.mark.parametrize(("unit", "scale"), [("ms", 1e3), ("us", 1e6), ("ns", 1e9)])
def test_metrics_unit_mixup_is_diagnosed_as_unit(reference, tmp_path, capsys, unit, scale):
    gt = read_sequence(reference).gt
    path = write_tum(tmp_path / f"{unit}.tum", Trajectory(gt.t_s * scale, gt.p_w_m, gt.q_wb_xyzw))
    line = lio_error_line(["metrics", str(path), str(reference)], capsys)
    assert f"{path}: " in line and "t_est" not in line
    assert f"look like {unit}" in line and "offset" not in line


def test_metrics_unit_mixup_with_an_offset_clock_is_still_a_unit(reference, tmp_path, capsys):
    gt = read_sequence(reference).gt
    t = (gt.t_s + 1.4e9) * 1e9  # absolute UNIX ns, as EuRoC's files
    path = write_tum(tmp_path / "abs_ns.tum", Trajectory(t, gt.p_w_m, gt.q_wb_xyzw))
    line = lio_error_line(["metrics", str(path), str(reference)], capsys)
    assert "look like ns" in line and "the lengths match" in line


def test_a_sequence_named_in_characters_the_font_lacks_plots_without_warnings(tmp_path):
    """Issue 27, item 17: a CJK / emoji sequence name draws boxes for the missing glyphs, silently (matplotlib
    warned once per character), and the figures are written."""
    from lio.data.simulator import simulate_sequence
    from lio.plots import cdf_plot, plot_trajectories
    from lio.trajectory import Trajectory

    seq = simulate_sequence("走路_🚶", 5.0, seed=1)
    gt = seq.gt
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        plot_trajectories(tmp_path / "t.png", seq, {"ekf 走": Trajectory(gt.t_s, gt.p_w_m, gt.q_wb_xyzw)})
        cdf_plot(tmp_path / "c.png", {"走路 🚶": [np.linspace(0.0, 1.0, 20)]}, "ATE")
    assert not [w for w in caught if "Glyph" in str(w.message)]
    assert (tmp_path / "t.png").stat().st_size > 0 and (tmp_path / "c.png").stat().st_size > 0
