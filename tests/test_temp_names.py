"""Temporary names (issue 27, item 17): short and not derived from the user's name, so every name the file
system takes can be written; errors name the user's path, never the hidden temporary one; a ``.pt2``'s top
folder is the user's file stem; a long CSV name converts; an ``--out`` that is a symbolic link is refused
before the run starts."""

from __future__ import annotations

import errno
import os
import re
import zipfile
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import lio_error_line, save_tiny_checkpoint

from lio.cli import main
from lio.data.exporters import CSV_MAPPING, export_csv
from lio.data.sequence import MAX_NAME_BYTES, read_sequence, write_sequence
from lio.data.simulator import simulate_sequence
from lio.errors import LioError
from lio.outputs import NAME_MAX_BYTES, WriteError, atomic_output_dir, atomic_path, atomic_write_text

TMP_NAME = re.compile(r"^\.lio-[0-9a-f]{8}\.tmp(\.[a-z0-9]+)?$")
PARTIAL_NAME = re.compile(r"^\.lio-[0-9a-f]{8}\.partial-\d+-[0-9a-f]{8}$")


def _lio(args: list) -> int:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return int(e.value.code)


# ----------------------------------------------------------------------------- files


def test_a_temporary_name_is_short_and_keeps_only_the_suffix(tmp_path):
    path = tmp_path / ("n" * (NAME_MAX_BYTES - 4) + ".csv")  # the longest name the file system takes
    with atomic_path(path) as tmp:
        assert TMP_NAME.match(tmp.name) and tmp.suffix == ".csv" and tmp.parent == tmp_path, tmp.name
        tmp.write_text("a,b\n")
    assert path.read_text() == "a,b\n" and os.listdir(tmp_path) == [path.name]
    odd = tmp_path / ("x." + "s" * 40)  # a long "suffix" is not carried over
    atomic_write_text(odd, "x")
    assert odd.read_text() == "x"


@pytest.mark.parametrize("name", ["é" * 128, "n" * 256])
def test_a_name_longer_than_255_bytes_is_refused_before_writing(tmp_path, name):
    with pytest.raises(LioError, match="256 bytes long; file systems take at most 255"):
        atomic_write_text(tmp_path / name, "x")
    assert os.listdir(tmp_path) == []
    atomic_write_text(tmp_path / name[:-1], "x")  # 254 / 255 bytes: written
    assert os.listdir(tmp_path) == [name[:-1]]


def test_errors_name_the_users_file_not_the_temporary(tmp_path):
    path = tmp_path / "out.tum"
    with pytest.raises(LioError) as e, atomic_path(path) as tmp:
        raise LioError("cannot encode", path=tmp)
    assert str(e.value) == f"{path}: cannot encode" and e.value.path == str(path)
    with pytest.raises(WriteError) as w, atomic_path(path) as tmp:
        raise OSError(errno.EFBIG, os.strerror(errno.EFBIG), str(tmp))
    assert str(w.value) == f"{path}: cannot write: File too large"
    other = tmp_path / "input.csv"  # an error about another file is that file's, unchanged
    with pytest.raises(FileNotFoundError) as f, atomic_path(path):
        other.read_text()
    assert f.value.filename == str(other)
    assert os.listdir(tmp_path) == []


# ----------------------------------------------------------------------------- folders


def test_partial_folder_names_are_bounded_and_errors_name_the_target(tmp_path):
    out = tmp_path / ("d" * NAME_MAX_BYTES)
    with atomic_output_dir(out) as work:
        assert PARTIAL_NAME.match(work.name) and work.parent == tmp_path, work.name
        with pytest.raises(LioError, match="another lio process"), atomic_output_dir(out):
            pass  # a second run writing the same (long) name is refused while the first runs
        atomic_write_text(work / "a.txt", "a")
    assert (out / "a.txt").read_text() == "a"

    out2 = tmp_path / "o2"
    with pytest.raises(WriteError) as e, atomic_output_dir(out2) as work:
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(work / "x.tum"))
    assert str(e.value) == f"{out2 / 'x.tum'}: cannot write: No space left on device"
    with pytest.raises(LioError) as e, atomic_output_dir(out2) as work:
        atomic_write_text(work / "sub" / "m.json", "{}")
        raise LioError("bad values", path=work / "sub" / "m.json")
    assert str(e.value) == f"{out2 / 'sub' / 'm.json'}: bad values"
    assert sorted(os.listdir(tmp_path)) == [out.name]


@pytest.fixture(scope="module")
def seq_file(tmp_path_factory) -> Path:
    return write_sequence(simulate_sequence("walk", 12.0, seed=1), tmp_path_factory.mktemp("seq") / "walk.h5")


def test_filter_writes_a_255_byte_out_folder(seq_file, tmp_path):
    out = tmp_path / ("q" * NAME_MAX_BYTES)
    assert _lio(["filter", seq_file, "--oracle", "0.1", "--methods", "ekf", "--out", out]) == 0
    assert sorted(os.listdir(out)) == ["ekf.tum", "metrics.json", "trajectory.png"]
    assert os.listdir(tmp_path) == [out.name]


# ----------------------------------------------------------------------------- symbolic links


@pytest.mark.parametrize("kind", ["folder", "dangling"])
def test_an_out_that_is_a_symlink_is_refused_before_the_run(seq_file, tmp_path, capsys, monkeypatch, kind):
    import lio.pipeline

    target = tmp_path / "elsewhere"
    if kind == "folder":
        target.mkdir()
        (target / "keep.txt").write_text("mine")
    link = tmp_path / "link"
    link.symlink_to(target)

    def must_not_run(*a, **k):
        raise AssertionError("the estimators ran before --out was refused")

    monkeypatch.setattr(lio.pipeline, "run_methods", must_not_run)
    for args in (
        ["filter", seq_file, "--oracle", "0.1", "--methods", "ekf", "--out", link],
        ["simulate", link, "-n", "1", "--duration", "5"],
    ):
        line = lio_error_line([str(a) for a in args], capsys)
        assert line == f"lio: error: {link}: is a symbolic link (to {target}); give the folder's own path or a new name"
        assert link.is_symlink() and os.readlink(link) == str(target)
    if kind == "folder":
        assert os.listdir(target) == ["keep.txt"]
    assert sorted(os.listdir(tmp_path)) == sorted(["link"] + (["elsewhere"] if kind == "folder" else []))


def test_train_refuses_a_dangling_symlink_out(tmp_path):
    from network.train import TrainConfig, train

    link = tmp_path / "run"
    link.symlink_to(tmp_path / "missing")
    with pytest.raises(LioError, match="is a symbolic link to .*missing, which does not exist"):
        train(TrainConfig(), link, progress=False)
    assert os.listdir(tmp_path) == ["run"]


# ----------------------------------------------------------------------------- long CSV names


def test_a_230_character_csv_name_converts_and_a_too_long_one_is_refused(tmp_path, capsys):
    sim = simulate_sequence("walk", 6.0, seed=3)
    mapping = tmp_path / "map.yaml"
    mapping.write_text(yaml.safe_dump(CSV_MAPPING))
    src = export_csv(sim, tmp_path / ("w" * 226 + ".csv"))  # 230 characters: refused as "not a plain file name"
    out = tmp_path / "out"
    assert _lio(["convert", "csv", src, out, "--config", mapping]) == 0
    (h5,) = out.glob("*.h5")
    assert h5.name == "w" * 226 + ".h5" and read_sequence(h5).name == "w" * 226

    long_src = export_csv(sim, tmp_path / ("v" * (MAX_NAME_BYTES + 1) + ".csv"))
    args = ["convert", "csv", long_src, tmp_path / "out2", "--config", mapping]
    line = lio_error_line([str(a) for a in args], capsys)
    assert f"is too long: at most {MAX_NAME_BYTES} bytes" in line and not (tmp_path / "out2").exists()


# ----------------------------------------------------------------------------- exported models


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory) -> Path:
    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")


@pytest.mark.parametrize("suffix", [".pt2", ".pt"])
def test_a_240_character_pt2_has_the_users_stem_as_its_top_folder(tiny_ckpt, tmp_path, suffix):
    import torch

    from network.export import export_program

    stem = "p" * (240 - len(suffix))
    out = export_program(tiny_ckpt, tmp_path / f"{stem}{suffix}")
    assert os.listdir(tmp_path) == [out.name]
    with zipfile.ZipFile(out) as z:
        assert {n.split("/")[0] for n in z.namelist()} == {stem}
    extra = {"lio.json": ""}
    net = torch.export.load(out, extra_files=extra).module()
    v, cov = net(torch.zeros(3, 6, 200))
    assert v.shape == (3, 3) and cov.shape == (3, 3, 3) and "window_samples" in extra["lio.json"]


def test_a_240_character_onnx_name_exports(tiny_ckpt, tmp_path):
    pytest.importorskip("onnx")
    ort = pytest.importorskip("onnxruntime")
    from network.export import export_onnx

    out = export_onnx(tiny_ckpt, tmp_path / ("o" * 235 + ".onnx"))
    assert os.listdir(tmp_path) == [out.name]
    v, cov = ort.InferenceSession(str(out)).run(None, {"imu": np.zeros((2, 6, 200), np.float32)})
    assert v.shape == (2, 3) and cov.shape == (2, 3, 3)
