"""Damaged or questionable input: long IMU gaps a converter fills are a warning or a refusal, a CSV
cut inside its last line is an error naming the line, a trajectory that does not overlap the ground
truth (nanosecond stamps) is refused, damaged HDF5 bytes fail their checksum; errors name the option or
method the user chose."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
import yaml
from conftest import lio_subprocess

from lio.cli import main
from lio.data.converters import check_gaps, convert
from lio.data.converters.common import build_sequence, read_numeric_csv
from lio.data.sequence import GroundTruth, read_sequence, write_sequence
from lio.data.simulator import simulate_dataset, simulate_sequence
from lio.errors import LioError, LioWarning
from lio.trajectory import Trajectory, read_tum, write_tum
from tests.test_converters_nav import write_euroc_seq


def _lio(args: list, capsys) -> tuple[int, str, str]:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    out = capsys.readouterr()
    return int(e.value.code), out.out, out.err


def _one_error_line(err: str) -> str:
    """The ``lio: error:`` line that ends stderr (after any progress output), and no traceback."""
    lines = err.strip().splitlines()
    assert lines and lines[-1].startswith("lio: error:") and "Traceback" not in err, err
    assert sum(ln.startswith("lio: error:") for ln in lines) == 1, err
    return lines[-1]


def _raw_imu(duration_s: float, gap: tuple[float, float] | None, rate_hz: float = 200.0):
    """Raw IMU at rest (gravity on z) with the samples inside ``gap`` removed."""
    t = np.arange(int(duration_s * rate_hz) + 1) / rate_hz
    if gap is not None:
        t = t[(t <= gap[0]) | (t >= gap[1])]
    rng = np.random.default_rng(0)
    gyro = 1e-3 * rng.standard_normal((t.size, 3))
    acc = np.array([0.0, 0.0, 9.81]) + 1e-2 * rng.standard_normal((t.size, 3))
    return t, gyro, acc


# ----------------------------------------------------------------------------- 7a: IMU gaps


def test_a_gap_of_seconds_is_a_warning_and_a_note():
    t, gyro, acc = _raw_imu(20.0, (8.0, 10.5))
    with pytest.warns(LioWarning, match=r"IMU gap of 2\.5 s at t = 8\.000 s"):
        seq = build_sequence("g", source="test", imu_rate_hz=100.0, t_imu_s=t, gyro_rad_s=gyro, acc_m_s2=acc)
    assert "IMU gap of 2.5 s" in seq.notes and "interpolation" in seq.notes
    assert seq.attrs["imu_gaps_s"] == [(8.0, 10.5)]
    assert check_gaps(seq, max_gap_s=5.0) is seq  # below the limit: kept, with the warning
    with pytest.raises(LioError, match=r"IMU gap of 2\.5 s .* longer than --max-gap 2 s"):
        check_gaps(seq, max_gap_s=2.0)


def test_short_dropouts_are_recorded_but_not_warned():
    t, gyro, acc = _raw_imu(20.0, (8.0, 8.2))
    with warnings.catch_warnings():
        warnings.simplefilter("error", LioWarning)
        seq = build_sequence("g", source="test", imu_rate_hz=100.0, t_imu_s=t, gyro_rad_s=gyro, acc_m_s2=acc)
    assert len(seq.attrs["imu_gaps_s"]) == 1 and "gap" not in seq.notes


def _drop_imu_rows(seq_dir: Path, t0_s: float, t1_s: float) -> None:
    """Remove the EuRoC IMU rows between ``t0_s`` and ``t1_s`` after the first sample."""
    csv = seq_dir / "mav0" / "imu0" / "data.csv"
    lines = csv.read_text().splitlines(keepends=True)
    first = int(lines[1].split(",")[0])
    keep = [ln for ln in lines[1:] if not t0_s < (int(ln.split(",")[0]) - first) * 1e-9 < t1_s]
    csv.write_text(lines[0] + "".join(keep))


def test_convert_refuses_a_gap_above_max_gap_and_says_how_to_keep_it(tmp_path, capsys):
    src = tmp_path / "euroc"
    _drop_imu_rows(write_euroc_seq(src, "MH_gap", gt_cols=17, duration_s=14.0), 3.0, 9.5)
    with pytest.warns(LioWarning, match="IMU gap of 6.5 s"):
        code, _, err = _lio(["convert", "euroc", src, tmp_path / "out"], capsys)
    line = _one_error_line(err)
    assert code == 2 and "MH_gap" in line and "IMU gap of 6.5 s" in line and "--max-gap" in line
    assert not (tmp_path / "out").exists()
    # a real process: stderr as a user sees it (pytest records warnings in-process)
    r = lio_subprocess(["convert", "euroc", src, tmp_path / "out", "--max-gap", "10"], timeout=300)
    warned = [ln for ln in r.stderr.splitlines() if ln.startswith("lio: warning:")]
    assert r.returncode == 0 and len(warned) == 1 and "IMU gap of 6.5 s" in warned[0], r.stderr
    assert "IMU gap of 6.5 s" in read_sequence(tmp_path / "out" / "MH_gap.h5").notes


# ----------------------------------------------------------------------------- 7b: a CSV cut inside a line


def test_csv_cut_inside_its_last_column_names_the_line(tmp_path, capsys):
    src = tmp_path / "euroc"
    seq = write_euroc_seq(src, "MH_cut", gt_cols=17, duration_s=5.0)
    csv = seq / "mav0" / "imu0" / "data.csv"
    text = csv.read_text()
    n_lines = text.count("\n")
    cut = text.rstrip("\n")
    cut = cut[: cut.rindex(",") + 3]  # the last number keeps two characters
    csv.write_text(cut)
    with pytest.raises(LioError, match=rf"data.csv: line {n_lines} ends inside a number"):
        read_numeric_csv(csv, min_cols=7, exact_cols=7)
    code, _, err = _lio(["convert", "euroc", src, tmp_path / "out"], capsys)
    assert code == 2 and f"line {n_lines}" in _one_error_line(err) and "truncated" in err
    # a complete last line without its newline is not a cut
    csv.write_text(text.rstrip("\n"))
    assert read_numeric_csv(csv, min_cols=7, exact_cols=7).shape[0] == n_lines - 1


def test_tum_cut_inside_its_last_column_names_the_line(tmp_path):
    t = np.arange(50) * 0.1
    path = write_tum(tmp_path / "e.tum", Trajectory(t, np.column_stack([t, 2 * t, 0 * t])))
    text = path.read_text().rstrip("\n")
    path.write_text(text[:-7])
    with pytest.raises(LioError, match=r"line 51 ends inside a number"):
        read_tum(path)


# ----------------------------------------------------------------------------- 7c: time overlap in lio metrics


@pytest.fixture(scope="module")
def reference(tmp_path_factory) -> Path:
    return write_sequence(simulate_sequence("ref", 30.0, seed=2), tmp_path_factory.mktemp("ref") / "ref.h5")


def test_metrics_refuses_nanosecond_stamps_and_says_so(reference, tmp_path, capsys):
    gt = read_sequence(reference).gt
    ns = write_tum(tmp_path / "ns.tum", Trajectory(gt.t_s * 1e9, gt.p_w_m, gt.q_wb_xyzw))
    code, out, err = _lio(["metrics", ns, reference], capsys)
    assert code == 2 and out == "" and "look like ns" in _one_error_line(err)
    # one pose inside the ground-truth span, the rest in nanoseconds: the span covers the ground truth
    t = np.concatenate([gt.t_s[:1] + 1.0, gt.t_s[1:] * 1e9 + 1e12])
    mixed = write_tum(tmp_path / "mixed.tum", Trajectory(t, gt.p_w_m, gt.q_wb_xyzw))
    code, out, err = _lio(["metrics", mixed, reference], capsys)
    line = _one_error_line(err)
    assert code == 2 and out == "" and f"only 1 of {t.size} estimated poses" in line
    # the true stamps score as before
    ok = write_tum(tmp_path / "ok.tum", Trajectory(gt.t_s, gt.p_w_m, gt.q_wb_xyzw))
    code, out, _ = _lio(["metrics", ok, reference], capsys)
    assert code == 0 and json.loads(out)["ate_m"] == pytest.approx(0.0, abs=1e-6)


# ----------------------------------------------------------------------------- 7d: HDF5 checksums


def _flip_inside_data(path: Path, dataset: str, n_bytes: int = 4096) -> Path:
    """A copy of ``path`` with ``n_bytes`` inverted in the middle of the stored bytes of ``dataset``
    (where the values are not zero: Fletcher-32 cannot tell a 0x0000 word from 0xFFFF)."""
    with h5py.File(path, "r") as f:
        info = f[dataset].id.get_chunk_info(0)
    assert info.size > 2 * n_bytes
    raw = bytearray(path.read_bytes())
    start = info.byte_offset + info.size // 2
    for i in range(start, start + n_bytes):
        raw[i] ^= 0xFF
    bad = path.with_name("damaged.h5")
    bad.write_bytes(bytes(raw))
    return bad


def test_every_dataset_has_a_checksum_and_damaged_bytes_are_refused(tmp_path, capsys):
    seq = simulate_sequence("crc", 60.0, seed=4)
    path = write_sequence(seq, tmp_path / "crc.h5")
    with h5py.File(path, "r") as f:
        names: list[str] = []
        f.visit(lambda k: names.append(k) if isinstance(f[k], h5py.Dataset) else None)
        assert names and all(f[k].fletcher32 for k in names), names
    bad = _flip_inside_data(path, "gt/p")
    with pytest.raises(LioError, match="gt/p: unreadable: the stored data fail their checksum"):
        read_sequence(bad)
    traj = write_tum(tmp_path / "e.tum", Trajectory(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw))
    code, out, err = _lio(["metrics", traj, bad], capsys)
    assert code == 2 and out == "" and "checksum" in _one_error_line(err)


def test_files_without_checksums_are_refused(tmp_path):
    seq = simulate_sequence("old", 10.0, seed=5)
    path = write_sequence(seq, tmp_path / "old.h5")
    old = tmp_path / "plain.h5"
    with h5py.File(path, "r") as src, h5py.File(old, "w") as dst:
        for k, v in src.attrs.items():
            dst.attrs[k] = v
        for group in src:
            g = dst.create_group(group)
            for k, v in src[group].attrs.items():
                g.attrs[k] = v
            for name, ds in src[group].items():
                g.create_dataset(name, data=ds[()])  # contiguous, no checksum: as older lio wrote
    with h5py.File(old, "r") as f:
        assert not f["imu/acc"].fletcher32
    with pytest.raises(LioError, match="without its Fletcher-32 checksum"):  # the digest alone would not say where
        read_sequence(old)


# ----------------------------------------------------------------------------- 9: messages in the user's words


def test_rate_zero_is_reported_as_the_rate(tmp_path, capsys):
    src = tmp_path / "euroc"
    write_euroc_seq(src, "MH_x", gt_cols=17)
    for rate in ("0", "-5"):
        code, _, err = _lio(["convert", "euroc", src, tmp_path / "out", "--rate", rate], capsys)
        line = _one_error_line(err)
        assert code == 2 and "--rate" in line and "> 0 Hz" in line and "only" not in line
    with pytest.raises(LioError, match="--rate"):
        convert("euroc", src, tmp_path / "out", imu_rate_hz=0.0)


def test_unknown_split_is_named_as_unknown(tmp_path, capsys):
    data = tmp_path / "data"
    simulate_dataset(data, n_sequences=3, duration_s=10.0, seed=1, progress=False)
    code, _, err = _lio(["evaluate", data, "--split", "tset", "--oracle", "0.1", "--out", tmp_path / "ev"], capsys)
    line = _one_error_line(err)
    assert code == 2 and "unknown split 'tset'" in line and "train, val, test" in line and "empty" not in line


def test_oracle_and_short_sequence_errors_name_the_method(tmp_path, capsys):
    s = simulate_sequence("gtshort", 20.0, seed=1)
    keep = s.gt.t_s < s.gt.t_s[0] + 8.0
    gt = GroundTruth(s.gt.t_s[keep], s.gt.p_w_m[keep], s.gt.q_wb_xyzw[keep], s.gt.v_w_m_s[keep])
    f = write_sequence(s.replace(gt=gt), tmp_path / "gtshort.h5")
    code, _, err = _lio(["filter", f, "--oracle", "0.1", "--methods", "ekf", "--out", tmp_path / "o1"], capsys)
    line = _one_error_line(err)
    assert code == 2 and "ekf: --oracle:" in line and "t_i_s" not in line and "ground-truth time span" in line
    short = write_sequence(simulate_sequence("short", 0.5, seed=1), tmp_path / "short.h5")
    code, _, err = _lio(["filter", short, "--oracle", "0.1", "--methods", "smoother", "--out", tmp_path / "o2"], capsys)
    line = _one_error_line(err)
    assert code == 2 and "smoother: " in line and "shorter than one network window" in line


@pytest.mark.slow
def test_train_prints_only_json_on_stdout(tmp_path):
    from tests.test_train import TINY

    data = tmp_path / "data"
    simulate_dataset(data, n_sequences=4, duration_s=20.0, seed=3, progress=False)
    cfg = tmp_path / "tiny.yaml"
    optim = {**TINY["optim"], "max_epochs": 1, "limit_train_batches": 2, "limit_val_batches": 2}
    cfg.write_text(yaml.safe_dump({**TINY, "optim": optim}))
    r = lio_subprocess(["train", cfg, "--data", data, "--out", tmp_path / "run"])
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout)  # the whole of stdout: no progress bar mixed in
    assert summary["epochs"] == 1 and "it/s" not in r.stdout


def test_demo_config_names_the_final_data_folder(tmp_path):
    from lio.demo import _record_final_paths

    work, out = tmp_path / ".demo.partial-x", tmp_path / "demo"
    (work / "model").mkdir(parents=True)
    doc = {"data": {"dir": str(work / "data"), "cache_dir": None}, "model": {"name": "ionext"}}
    (work / "model" / "config.yaml").write_text(yaml.safe_dump(doc))
    _record_final_paths(work, out)
    back = yaml.safe_load((work / "model" / "config.yaml").read_text())
    assert back == {**doc, "data": {"dir": str((out / "data").resolve()), "cache_dir": None}}


def test_demo_rerun_keeps_what_a_user_added(tmp_path):
    from lio.demo import MARKER, _check_out, _write_marker

    out = tmp_path / "demo"
    (out / "data" / ".lio_cache").mkdir(parents=True)
    (out / "summary.md").write_text("table")
    (out / "data" / "sim_000.h5").write_bytes(b"x")
    _write_marker(out)
    _check_out(out)  # only the demo's own files: may be replaced
    (out / "data" / ".lio_cache" / "w.npy").write_bytes(b"cache")  # regenerable, not the user's
    _check_out(out)
    (out / "data" / "my_notes.txt").write_text("keep")
    with pytest.raises(LioError, match="my_notes.txt.*did not write"):
        _check_out(out)
    (out / "data" / "my_notes.txt").unlink()
    (out / MARKER).write_text("lio demo output\n")  # an older demo's marker lists nothing: refuse
    with pytest.raises(LioError, match="older lio demo"):
        _check_out(out)
