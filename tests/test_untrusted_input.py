"""Untrusted inputs. A checkpoint is data, never code: a pickled object whose ``__reduce__`` would run
a command on load, alone or as one extra key of a real checkpoint, is refused with one line before
anything runs. A sequence's ``name`` is used as a file name: a path there is refused."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch

from lio.cli import main
from lio.data.sequence import write_sequence
from lio.data.simulator import simulate_sequence
from tests.conftest import save_tiny_checkpoint


class _Payload:
    """Unpickling this calls ``os.system``: it would create ``marker``."""

    def __init__(self, marker: Path) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def _lio(args: list) -> int:
    with pytest.raises(SystemExit) as e:
        main([str(a) for a in args])
    return int(e.value.code)


@pytest.fixture(scope="module")
def files(tmp_path_factory):
    d = tmp_path_factory.mktemp("untrusted")
    marker = d / "pwned"
    alone = d / "alone.ckpt"
    torch.save({"state_dict": {}, "payload": _Payload(marker)}, alone)
    real = save_tiny_checkpoint(d / "real.ckpt")
    state = torch.load(real, map_location="cpu", weights_only=True)
    state["extra"] = _Payload(marker)
    spiked = d / "spiked.ckpt"
    torch.save(state, spiked)
    seq = write_sequence(simulate_sequence("s", 12.0, seed=1), d / "s.h5")
    return {"d": d, "marker": marker, "alone": alone, "spiked": spiked, "seq": seq}


@pytest.mark.parametrize("which", ["alone", "spiked"])
def test_filter_and_export_refuse_code_in_a_checkpoint(files, capsys, which):
    ckpt = files[which]
    assert _lio(["filter", files["seq"], "--checkpoint", ckpt, "--methods", "network", "--out", files["d"] / "o"]) == 2
    assert _lio(["export", ckpt, files["d"] / "m.pt"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err and all(line.startswith("lio: error:") and ckpt.name in line for line in err), err
    assert not files["marker"].exists(), "the payload ran"
    assert not (files["d"] / "o").exists() and not (files["d"] / "m.pt").exists()


def test_resume_refuses_code_in_last_ckpt(files, capsys):
    from network.train import prepare_run_dir

    run = files["d"] / "run"
    (run / "checkpoints").mkdir(parents=True)
    (run / "checkpoints" / "last.ckpt").write_bytes(files["spiked"].read_bytes())
    with pytest.raises(Exception, match="not a readable checkpoint"):
        prepare_run_dir(run, resume=True)
    assert not files["marker"].exists(), "the payload ran"


# ------------------------------------------------------------------------------------------------
# A sequence's name attribute is used as a file name: it must be one


@pytest.mark.parametrize("name", ["../escape", "/tmp/abs", "a/b", "..", " padded"])
def test_sequence_name_that_is_a_path_is_refused(tmp_path, capsys, name):
    import h5py

    f = write_sequence(simulate_sequence("ok", 12.0, seed=1), tmp_path / "s.h5")
    with h5py.File(f, "r+") as h:
        h.attrs["name"] = name
    out = tmp_path / "o"
    assert _lio(["filter", f, "--oracle", "0.1", "--methods", "ekf", "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a plain file name" in err[0], err
    assert not out.exists()


def test_evaluate_refuses_two_sequences_with_one_name(tmp_path, capsys):
    import json
    import shutil

    d = tmp_path / "data"
    d.mkdir()
    write_sequence(simulate_sequence("same", 12.0, seed=1), d / "a.h5")
    shutil.copy(d / "a.h5", d / "b.h5")
    (d / "splits.json").write_text(json.dumps({"train": [], "val": [], "test": ["a", "b"], "method": "given"}))
    out = tmp_path / "ev"
    assert _lio(["evaluate", d, "--oracle", "0.1", "--methods", "ekf", "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "two sequences named 'same'" in err[0], err
    assert not out.exists()


@pytest.mark.parametrize("sigma", ["inf", "nan", "0", "-0.1"])
def test_oracle_sigma_must_be_finite_and_positive(tmp_path, capsys, sigma):
    f = write_sequence(simulate_sequence("s", 12.0, seed=1), tmp_path / "s.h5")
    out = tmp_path / "o"
    assert _lio(["filter", f, f"--oracle={sigma}", "--methods", "ekf", "--out", out]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("lio: error:") and "oracle" in err[0], err
    assert not out.exists()


def test_output_folders_follow_the_umask(tmp_path):
    """A converted data set or an evaluation is readable by colleagues when the umask says so."""
    from lio.outputs import atomic_output_dir

    old = os.umask(0o022)
    try:
        with atomic_output_dir(tmp_path / "out") as work:
            (work / "a.txt").write_text("x")
    finally:
        os.umask(old)
    assert ((tmp_path / "out").stat().st_mode & 0o777) == 0o755
