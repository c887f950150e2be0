"""Bad input through the real CLI entry: one ``lio: error:`` line naming the file, exit 2, no traceback,
no output left behind (docs/architecture.md, section Errors)."""

from __future__ import annotations

import errno
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import yaml
from conftest import write_euroc_at_rest

from lio.cli import main
from lio.data.sequence import read_sequence, write_sequence
from lio.data.simulator import simulate_sequence
from lio.trajectory import Trajectory, write_tum

TINY = {
    "model": {"name": "ionext", "options": {"widths": [8, 16, 32, 64], "depths": [1, 1, 1, 1], "fused": False}},
    "data": {"num_workers": 0, "stride_samples": 20, "val_stride_samples": 20},
    "optim": {
        "batch_size": 16,
        "max_epochs": 1,
        "nll_start_epoch": 1,
        "checkpoint_every_n_steps": 2,
        "limit_train_batches": 2,
        "limit_val_batches": 1,
    },
    "trainer": {"accelerator": "cpu"},
}


def _run(args: list[str]) -> int:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return e.value.code


def _one_error_line(capsys, args: list, names: list[str], *, gone: Path | None = None) -> str:
    """Run ``args``: non-zero exit, exactly one ``lio: error:`` line naming every entry of ``names``."""
    capsys.readouterr()
    code = _run(args)
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err, err
    lines = [ln for ln in err.splitlines() if ln.startswith("lio: error:")]
    assert len(lines) == 1, err
    for name in names:
        assert name in lines[0], lines[0]
    if gone is not None:
        assert not gone.exists(), f"{gone} was left behind"
        left = [*gone.parent.glob(f".{gone.name}*"), *gone.parent.glob(".lio-*")]  # partial folders, temporaries
        assert not left, f"a partial output was left behind: {left}"
    return lines[0]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    """A tiny simulated data set, a tiny checkpoint trained through ``lio train``, and bad files."""
    d = tmp_path_factory.mktemp("clierr")
    assert _run(["simulate", d / "sim", "--sequences", "3", "--duration", "15"]) == 0
    cfg = d / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    assert _run(["train", cfg, "--data", d / "sim", "--out", d / "run"]) == 0
    seq_file = d / "sim" / "sim_001.h5"
    seq = read_sequence(seq_file)
    e = {
        "d": d,
        "sim": d / "sim",
        "seq": seq_file,
        "cfg": cfg,
        "ckpt": d / "run" / "checkpoints" / "best.ckpt",
        "est": write_tum(d / "est.tum", Trajectory(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw)),
    }
    raw = seq_file.read_bytes()

    # checkpoints of other kinds
    torch.save(torch.nn.Linear(3, 2).state_dict(), d / "state_dict.ckpt")
    (d / "text.ckpt").write_text("not a checkpoint\n")
    torch.jit.save(torch.jit.script(torch.nn.Linear(3, 2)), d / "unrelated.pt")
    shutil.copy(d / "unrelated.pt", d / "torchscript.ckpt")
    import lightning as L

    class Other(L.LightningModule):
        def __init__(self, width: int = 3) -> None:
            super().__init__()
            self.save_hyperparameters()
            self.layer = torch.nn.Linear(width, 2)

    trainer = L.Trainer(accelerator="cpu", logger=False, enable_checkpointing=False, enable_progress_bar=False)
    trainer.strategy.connect(Other())
    trainer.save_checkpoint(d / "lightning_other.ckpt")
    try:
        import onnx
        from onnx import TensorProto, helper

        x = helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])
        graph = helper.make_graph(
            [helper.make_node("Identity", ["x"], ["y"])],
            "g",
            [x],
            [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])],
        )
        onnx.save(helper.make_model(graph), d / "model.onnx")
    except ImportError:
        (d / "model.onnx").write_bytes(b"\x08\x07\x12\x04onnx")
    (d / "folder.ckpt").mkdir()

    # sequences
    write_sequence(seq.replace(gt=None), d / "nogt.h5")
    write_sequence(simulate_sequence("r100", 12.0, seed=1, imu_rate_hz=100.0), d / "rate100.h5")
    (d / "truncated.h5").write_bytes(raw[: len(raw) // 2])
    (d / "random.h5").write_bytes(np.random.default_rng(0).bytes(20_000))
    with h5py.File(d / "no_imu.h5", "w") as f:
        f.attrs["format_version"] = 1
        f.attrs["imu_rate_hz"] = 200.0
    shutil.copy(seq_file, d / "wrong_shape.h5")
    with h5py.File(d / "wrong_shape.h5", "a") as f:
        gyro = f["imu/gyro"][()]
        del f["imu/gyro"]
        f["imu/gyro"] = gyro[:, :2]
    shutil.copy(seq_file, d / "text_rate.h5")
    with h5py.File(d / "text_rate.h5", "a") as f:
        f.attrs["imu_rate_hz"] = "fast"

    # data sets: without ground truth, with a corrupt file, at another rate
    for name, fix in (
        ("nogt_data", lambda s, f: write_sequence(s.replace(gt=None), f)),
        ("corrupt_data", None),
        ("r100_data", None),
    ):
        (d / name).mkdir()
        shutil.copy(d / "sim" / "splits.json", d / name / "splits.json")
        for f in sorted((d / "sim").glob("*.h5")):
            if fix is not None:
                fix(read_sequence(f), d / name / f.name)
            elif name == "corrupt_data":
                (d / name / f.name).write_bytes(f.read_bytes()[:4000] if f.name == "sim_001.h5" else f.read_bytes())
            else:
                write_sequence(simulate_sequence(f.stem, 12.0, seed=3, imu_rate_hz=100.0), d / name / f.name)
    (d / "existing").mkdir()
    (d / "existing" / "keep.txt").write_text("keep")
    return e


# ------------------------------------------------------------------------------------------------ filter


@pytest.mark.parametrize(
    "name",
    [
        "missing.ckpt",
        "folder.ckpt",
        "state_dict.ckpt",
        "lightning_other.ckpt",
        "text.ckpt",
        "unrelated.pt",
        "torchscript.ckpt",
        "model.onnx",
        "missing.pt",
    ],
)
def test_filter_checkpoint_of_another_kind(env, capsys, name):
    out = env["d"] / "o_filter"
    _one_error_line(
        capsys,
        ["filter", env["seq"], "--checkpoint", env["d"] / name, "--methods", "network,ekf", "--out", out],
        [name],
        gone=out,
    )


@pytest.mark.parametrize(
    "name,why",
    [
        ("missing.h5", "no such file"),
        ("sim", "is a folder"),
        ("truncated.h5", "not a readable HDF5"),
        ("random.h5", "not a readable HDF5"),
        ("no_imu.h5", "imu/t"),
        ("wrong_shape.h5", "imu/gyro: shape"),
        ("text_rate.h5", "imu_rate_hz"),
    ],
)
def test_filter_bad_sequence(env, capsys, name, why):
    out = env["d"] / "o_filter"
    line = _one_error_line(capsys, ["filter", env["d"] / name, "--oracle", "0.1", "--out", out], [name], gone=out)
    assert why in line


def test_filter_rate_differs_from_checkpoint(env, capsys):
    out = env["d"] / "o_filter"
    line = _one_error_line(
        capsys,
        ["filter", env["d"] / "rate100.h5", "--checkpoint", env["ckpt"], "--methods", "ekf", "--out", out],
        ["rate100.h5", "best.ckpt"],
        gone=out,
    )
    assert "100 Hz" in line and "200 Hz" in line


def test_filter_without_ground_truth(env, capsys):
    nogt = env["d"] / "nogt.h5"
    out = env["d"] / "o_nogt"
    _one_error_line(
        capsys, ["filter", nogt, "--checkpoint", env["ckpt"], "--out", out], ["nogt.h5", "--init static"], gone=out
    )
    _one_error_line(
        capsys,
        ["filter", nogt, "--checkpoint", env["ckpt"], "--init", "static", "--methods", "ekf,network", "--out", out],
        ["nogt.h5", "network"],
        gone=out,
    )
    _one_error_line(
        capsys, ["filter", nogt, "--oracle", "0.1", "--init", "static", "--out", out], ["nogt.h5"], gone=out
    )
    assert (
        _run(["filter", nogt, "--checkpoint", env["ckpt"], "--init", "static", "--methods", "ekf", "--out", out]) == 0
    )
    assert (out / "ekf.tum").is_file() and not (out / "metrics.json").exists()
    assert "no metrics" in capsys.readouterr().err


def test_filter_existing_output_and_bad_options(env, capsys):
    existing = env["d"] / "existing"
    _one_error_line(capsys, ["filter", env["seq"], "--oracle", "0.1", "--out", existing], ["existing"])
    assert (existing / "keep.txt").read_text() == "keep"
    out = env["d"] / "o_filter"
    _one_error_line(
        capsys,
        ["filter", env["seq"], "--oracle", "0.1", "--config", env["seq"], "--out", out],
        ["sim_001.h5", "YAML"],
        gone=out,
    )
    no_dev = write_sequence(read_sequence(env["seq"]).replace(device_q_wb_xyzw=None), env["d"] / "no_device.h5")
    _one_error_line(
        capsys,
        ["filter", no_dev, "--oracle", "0.1", "--init", "device", "--out", out],
        ["no_device.h5", "device"],
        gone=out,
    )
    _one_error_line(capsys, ["filter", env["seq"], "--oracle", "-1", "--out", out], ["--oracle"], gone=out)


# ------------------------------------------------------------------------------------------------ evaluate


@pytest.mark.parametrize(
    "data,names",
    [
        ("missing_dir", ["missing_dir"]),
        ("tiny.yaml", ["tiny.yaml"]),
        ("nogt_data", ["sim_001.h5", "ground truth"]),
        ("corrupt_data", ["sim_001.h5", "HDF5"]),
    ],
)
def test_evaluate_bad_data(env, capsys, data, names):
    out = env["d"] / "o_eval"
    _one_error_line(
        capsys, ["evaluate", env["d"] / data, "--oracle", "0.1", "--workers", "1", "--out", out], names, gone=out
    )


@pytest.mark.parametrize("name", ["state_dict.ckpt", "unrelated.pt", "model.onnx"])
def test_evaluate_bad_checkpoint(env, capsys, name):
    out = env["d"] / "o_eval"
    _one_error_line(capsys, ["evaluate", env["sim"], "--checkpoint", env["d"] / name, "--out", out], [name], gone=out)


def test_evaluate_rate_and_output(env, capsys):
    out = env["d"] / "o_eval"
    _one_error_line(
        capsys,
        ["evaluate", env["d"] / "r100_data", "--checkpoint", env["ckpt"], "--out", out],
        ["sim_001.h5", "100 Hz"],
        gone=out,
    )
    _one_error_line(
        capsys, ["evaluate", env["sim"], "--oracle", "0.1", "--init", "sideways", "--out", out], ["--init"], gone=out
    )
    _one_error_line(capsys, ["evaluate", env["sim"], "--oracle", "0.1", "--out", env["d"] / "existing"], ["existing"])


# ------------------------------------------------------------------------------------------------ metrics


def test_metrics_bad_input(env, capsys):
    est = env["est"]
    _one_error_line(capsys, ["metrics", env["d"] / "missing.tum", env["seq"]], ["missing.tum"])
    _one_error_line(capsys, ["metrics", env["sim"], env["seq"]], ["sim", "folder"])
    _one_error_line(capsys, ["metrics", env["cfg"], env["seq"]], ["tiny.yaml", "columns"])
    for bad in ("missing.h5", "truncated.h5", "random.h5", "no_imu.h5", "wrong_shape.h5", "text_rate.h5"):
        _one_error_line(capsys, ["metrics", est, env["d"] / bad], [bad])
    _one_error_line(capsys, ["metrics", est, env["d"] / "nogt.h5"], ["nogt.h5", "ground truth"])


# ------------------------------------------------------------------------------------------------ export


@pytest.mark.parametrize(
    "name,why",
    [
        ("missing.ckpt", "no such"),
        ("state_dict.ckpt", "not a lio"),
        ("lightning_other.ckpt", "not a lio"),
        ("text.ckpt", "not a readable"),
        ("unrelated.pt", "TorchScript"),
        ("model.onnx", "ONNX"),
    ],
)
def test_export_bad_checkpoint(env, capsys, name, why):
    out = env["d"] / "o_export.pt"
    line = _one_error_line(capsys, ["export", env["d"] / name, out], [name], gone=out)
    assert why in line


def test_export_bad_output(env, capsys):
    _one_error_line(
        capsys, ["export", env["ckpt"], env["d"] / "model.txt"], ["model.txt", ".pt"], gone=env["d"] / "model.txt"
    )
    (env["d"] / "folder.pt").mkdir(exist_ok=True)
    _one_error_line(capsys, ["export", env["ckpt"], env["d"] / "folder.pt"], ["folder.pt", "folder"])


# ------------------------------------------------------------------------------------------------ train


def test_train_bad_input(env, capsys):
    d, out = env["d"], env["d"] / "o_run"
    _one_error_line(
        capsys, ["train", d / "missing.yaml", "--data", env["sim"], "--out", out], ["missing.yaml"], gone=out
    )
    _one_error_line(capsys, ["train", env["seq"], "--data", env["sim"], "--out", out], ["sim_001.h5", "YAML"], gone=out)
    _one_error_line(capsys, ["train", env["cfg"], "--data", d / "missing_dir", "--out", out], ["missing_dir"], gone=out)
    _one_error_line(
        capsys, ["train", env["cfg"], "--data", d / "nogt_data", "--out", out], ["nogt_data", "ground truth"], gone=out
    )
    _one_error_line(capsys, ["train", env["cfg"], "--data", env["sim"], "--out", d / "existing"], ["existing"])


def test_train_resume_from_a_corrupt_checkpoint(env, capsys):
    run = env["d"] / "broken_run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(env["ckpt"].read_bytes()[:1000])
    _one_error_line(capsys, ["train", env["cfg"], "--data", env["sim"], "--out", run, "--resume"], ["last.ckpt"])


def test_checkpoint_records_its_data_rate_and_motion_envelope(env):
    from lio.data.sequence import read_sequence
    from lio.data.splits import split_files
    from lio.envelope import MotionEnvelope, motion_envelope

    state = torch.load(env["ckpt"], map_location="cpu", weights_only=False)
    assert {k: state["lio_data"][k] for k in ("imu_rate_hz", "window_samples")} == {
        "imu_rate_hz": 200.0,
        "window_samples": 200,
    }
    seqs = [read_sequence(f) for f in split_files(env["sim"], "train")]  # the envelope of the train split
    direct = motion_envelope([(s.imu.gyro_rad_s, s.imu.acc_m_s2, s.gt.t_s, s.gt.p_w_m) for s in seqs])
    recorded = MotionEnvelope.from_json(state["lio_data"]["envelope"])
    assert recorded is not None
    for k, v in direct.to_json().items():  # float32 world-frame samples, positions slerped onto the IMU grid
        assert getattr(recorded, k) == pytest.approx(v, rel=0.02, abs=0.02), k


# ------------------------------------------------------------------------------------------------ a real process


def test_subprocess_corrupt_sequence(env):
    r = subprocess.run(
        [sys.executable, "-m", "lio.cli", "metrics", str(env["est"]), str(env["d"] / "truncated.h5")],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [r.stderr.strip()] and r.stderr.startswith("lio: error: ")
    assert "truncated.h5" in r.stderr


@pytest.mark.parametrize(
    "args,what",
    [
        (["filter"], "Missing argument"),
        (["filter", "x.h5", "--bogus"], "No such option"),
        (["simulate", "out", "--sequences", "abc"], "--sequences"),
        (["demo", "--sequences", "1"], "--sequences"),
        (["nosuchcommand"], "No such command"),
    ],
)
def test_usage_errors_are_one_line(capsys, args, what):
    """Command-line usage errors (click's) also end in one `lio: error:` line and exit 2."""
    with pytest.raises(SystemExit) as e:
        main(args)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lio: error: ") and what in err[0] and "--help" in err[0], err


def test_bare_command_prints_help(capsys):
    with pytest.raises(SystemExit) as e:
        main([])
    assert e.value.code == 0 and "Usage: lio" in capsys.readouterr().out


def test_train_resume_with_another_model_is_refused(env, capsys, tmp_path):
    """A run folder of one model resumed with a config for another: one line, the run untouched."""
    run = tmp_path / "run_other"
    shutil.copytree(env["d"] / "run", run)
    doc = yaml.safe_load(Path(env["cfg"]).read_text())
    doc["model"] = {"name": "resnet_tlio", "options": {}}
    other = tmp_path / "other.yaml"
    other.write_text(yaml.safe_dump(doc))
    before = sorted(p.name for p in (run / "checkpoints").iterdir())
    line = _one_error_line(
        capsys,
        ["train", other, "--data", env["sim"], "--out", run, "--resume"],
        ["last.ckpt", "resnet_tlio", "cannot resume"],
    )
    assert "ionext" in line
    assert sorted(p.name for p in (run / "checkpoints").iterdir()) == before


# ------------------------------------------------------------------------------------------------ the system refuses


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """A 3-walk simulated data set, a EuRoC-layout one (A, B) and a sequence whose ground truth is one sample."""
    d = tmp_path_factory.mktemp("oserr")
    assert _run(["simulate", d / "sim", "--sequences", "3", "--duration", "15"]) == 0
    write_euroc_at_rest(d / "euroc", ["A", "B"])
    one = d / "one_gt_sample.h5"
    shutil.copy(d / "sim" / "sim_000.h5", one)
    with h5py.File(one, "a") as f:
        for key in list(f["gt"].keys()):
            first = f["gt"][key][:1]
            del f["gt"][key]
            f["gt"][key] = first
    one_data = d / "one_gt_data"
    one_data.mkdir()
    shutil.copy(d / "sim" / "splits.json", one_data)
    for name in ("sim_000.h5", "sim_001.h5", "sim_002.h5"):
        shutil.copy(one if name == "sim_000.h5" else d / "sim" / name, one_data / name)
    (d / "afile").write_text("a file, not a folder\n")
    return d


def test_unreadable_csv_in_a_euroc_data_set(small, capsys, tmp_path):
    root = write_euroc_at_rest(tmp_path / "euroc", ["A", "B"])
    csv = root / "B" / "mav0" / "imu0" / "data.csv"
    csv.chmod(0)
    try:
        if os.access(csv, os.R_OK):
            pytest.skip("running as root: chmod 000 leaves the file readable")
        out = tmp_path / "out"
        _one_error_line(capsys, ["convert", "euroc", root, out], ["data.csv", "Permission denied"], gone=out)
    finally:
        csv.chmod(0o644)


def test_a_csv_the_system_refuses_to_read(small, capsys, tmp_path, monkeypatch):
    """The same refusal for any user (root included): open() of one CSV raises PermissionError."""
    import builtins

    csv = small / "euroc" / "B" / "mav0" / "imu0" / "data.csv"
    real_open = builtins.open

    def refusing_open(file, *args, **kwargs):
        if isinstance(file, (str, Path)) and Path(file) == csv:
            raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(file))
        return real_open(file, *args, **kwargs)

    monkeypatch.setattr(builtins, "open", refusing_open)
    out = tmp_path / "out"
    _one_error_line(capsys, ["convert", "euroc", small / "euroc", out], [str(csv), "Permission denied"], gone=out)


def test_output_folder_under_a_file(small, capsys):
    under = small / "afile" / "out"
    for args in (
        ["simulate", under, "--sequences", "1", "--duration", "5"],
        ["convert", "euroc", small / "euroc", under],
        ["evaluate", small / "sim", "--oracle", "0.1", "--split", "train", "--workers", "1", "--out", under],
        ["filter", small / "sim" / "sim_000.h5", "--oracle", "0.1", "--out", under],
    ):
        line = _one_error_line(capsys, args, ["afile", "is a file, not a folder"])
        assert str(under) in line, line
    assert (small / "afile").read_text() == "a file, not a folder\n"


def test_output_folder_that_cannot_be_written(small, capsys, tmp_path, monkeypatch):
    locked = tmp_path / "locked"
    locked.mkdir()
    locked.chmod(0o555)
    try:
        if not os.access(locked, os.W_OK):  # not root: the real refusal
            _one_error_line(capsys, ["simulate", locked / "out", "-n", "1", "--duration", "5"], ["no permission"])
    finally:
        locked.chmod(0o755)

    def refused(self, *args, **kwargs):
        raise PermissionError(errno.EACCES, os.strerror(errno.EACCES), str(self))

    monkeypatch.setattr(Path, "mkdir", refused)  # as a read-only or foreign file system would
    out = tmp_path / "new" / "out"
    args = ["simulate", out, "-n", "1", "--duration", "5"]
    line = _one_error_line(capsys, args, ["cannot create", "Permission denied"])
    assert str(out) in line
    assert not (tmp_path / "new").exists()


@pytest.mark.parametrize("rate", ["nan", "inf", "-inf"])
def test_convert_rate_must_be_a_finite_number(small, capsys, tmp_path, rate):
    out = tmp_path / "out"
    _one_error_line(capsys, ["convert", "euroc", small / "euroc", out, "--rate", rate], ["--rate"], gone=out)


def test_ground_truth_with_one_sample(small, capsys, tmp_path):
    one, out = small / "one_gt_sample.h5", tmp_path / "out"
    why = ["one_gt_sample.h5", "gt/t", "2 ground-truth samples"]
    _one_error_line(capsys, ["filter", one, "--oracle", "0.1", "--out", out], why, gone=out)
    seq = read_sequence(small / "sim" / "sim_000.h5")
    est = write_tum(tmp_path / "est.tum", Trajectory(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw))
    _one_error_line(capsys, ["metrics", est, one], why)
    data = small / "one_gt_data"
    for split in ("train", "val", "test"):
        if "sim_000" in json.loads((data / "splits.json").read_text())[split]:
            break
    args = ["evaluate", data, "--oracle", "0.1", "--split", split, "--workers", "1", "--out", out]
    _one_error_line(capsys, args, ["sim_000.h5", "2 ground-truth samples"], gone=out)


def test_the_loser_of_two_evaluates_writing_one_folder(small, capsys, tmp_path, monkeypatch):
    """Another run finished the same --out while this one worked: one line, that run's folder untouched."""
    import lio.evaluation

    out = tmp_path / "out"
    real_plot = lio.evaluation.cdf_plot

    def plot_then_the_other_run_finishes(*args, **kwargs):
        real_plot(*args, **kwargs)
        out.mkdir(exist_ok=True)
        (out / "summary.md").write_text("the other run's\n")

    monkeypatch.setattr(lio.evaluation, "cdf_plot", plot_then_the_other_run_finishes)
    args = ["evaluate", small / "sim", "--oracle", "0.1", "--split", "train", "--workers", "1", "--out", out]
    _one_error_line(capsys, args, [str(out), "appeared while this run was writing it"])
    assert [p.name for p in out.iterdir()] == ["summary.md"] and (out / "summary.md").read_text() == "the other run's\n"
    assert not [p for p in tmp_path.iterdir() if ".partial-" in p.name]


def test_huge_simulate_duration_is_refused_up_front(capsys, tmp_path, monkeypatch):
    import lio.data.simulator

    out = tmp_path / "out"
    t0 = time.monotonic()
    _one_error_line(capsys, ["simulate", out, "-n", "1", "--duration", "1e9"], ["duration", "24 h"], gone=out)
    monkeypatch.setattr(lio.data.simulator, "_available_memory_bytes", lambda: 2e9)
    line = _one_error_line(capsys, ["simulate", out, "-n", "1", "--duration", "20000"], ["duration"], gone=out)
    assert "GB of memory" in line and "2.0 GB available" in line
    assert time.monotonic() - t0 < 10.0


def test_full_disk_during_convert(small, capsys, tmp_path, monkeypatch):
    """ENOSPC while writing the second sequence's file: one line naming it, the partial folder removed; a
    disk already too full is refused before writing."""
    written = []
    real_write_bytes = Path.write_bytes

    def disk_fills_up(self, data):
        if written:
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
        written.append(self)
        return real_write_bytes(self, data)

    out = tmp_path / "out"
    with monkeypatch.context() as m:
        m.setattr(Path, "write_bytes", disk_fills_up)  # the one write of each .h5 (lio.data.sequence)
        args = ["convert", "euroc", small / "euroc", out]
        _one_error_line(capsys, args, [str(out), "B.h5", "No space left on device"], gone=out)
    assert len(written) == 1 and written[0].name.startswith(".lio-") and not written[0].exists()

    usage = shutil.disk_usage(tmp_path)
    monkeypatch.setattr(shutil, "disk_usage", lambda p: usage._replace(free=50_000))
    _one_error_line(capsys, args, [str(out), "not enough free space", "A.h5"], gone=out)
