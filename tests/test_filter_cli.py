"""lio filter end to end: oracle and network sources, outputs as docs/architecture.md, section Command line
specifies."""

from __future__ import annotations

import json

import pytest
import torch
from conftest import save_tiny_checkpoint

from lio.cli import main
from lio.data.sequence import read_sequence, write_sequence
from lio.data.simulator import simulate_sequence


@pytest.fixture(scope="module")
def seq_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("seq")
    return write_sequence(simulate_sequence("walk", 40.0, seed=2), d / "walk.h5")


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")


def _main(args):
    with pytest.raises(SystemExit) as e:
        main(args)
    return e.value.code


def test_oracle_writes_tum_metrics_and_plot(tmp_path, seq_file, capsys):
    out = tmp_path / "out"
    assert _main(["filter", str(seq_file), "--oracle", "0.1", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["sequence"] == "walk" and set(m["methods"]) == {"ekf", "smoother"}
    assert m["length_m"] > 20 and m["duration_s"] > 30
    for name, v in m["methods"].items():
        assert {"ate_m", "rte_m", "ale_m"} <= set(v) and v["status"] == "ok"
        assert v["ate_m"] < 0.1 * m["length_m"], (name, v)
    from evo.tools import file_interface

    traj = file_interface.read_tum_trajectory_file(str(out / "ekf.tum"))
    assert traj.num_poses > 100
    assert (out / "trajectory.png").stat().st_size > 10_000
    # the same output folder is refused the second time
    assert _main(["filter", str(seq_file), "--oracle", "0.1", "--out", str(out)]) == 2


def test_network_source_end_to_end(tmp_path, seq_file, tiny_ckpt):
    out = tmp_path / "net"
    assert (
        _main(["filter", str(seq_file), "--checkpoint", str(tiny_ckpt), "--out", str(out), "--methods", "network,ekf"])
        == 0
    )
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["methods"]) == {"network", "ekf"}
    assert (out / "network.tum").is_file() and (out / "ekf.tum").is_file()


def test_bad_input(tmp_path, seq_file, tiny_ckpt, capsys):
    assert _main(["filter", str(tmp_path / "missing.h5"), "--oracle", "0.1"]) == 2
    assert _main(["filter", str(seq_file)]) == 2  # neither source
    assert _main(["filter", str(seq_file), "--oracle", "0.1", "--methods", "network"]) == 2
    assert _main(["filter", str(seq_file), "--oracle", "0.1", "--methods", "magic"]) == 2
    bad = tmp_path / "corrupt.h5"
    bad.write_bytes(seq_file.read_bytes()[:5000])
    assert _main(["filter", str(bad), "--oracle", "0.1"]) == 2
    junk = tmp_path / "junk.ckpt"
    torch.save({"state_dict": {}}, junk)
    assert _main(["filter", str(seq_file), "--checkpoint", str(junk)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("lio: error:") and "junk.ckpt" in err[-1]


def test_sequence_without_ground_truth(tmp_path, seq_file, tiny_ckpt, capsys):
    seq = read_sequence(seq_file)
    no_gt = write_sequence(seq.replace(gt=None), tmp_path / "nogt.h5")
    assert _main(["filter", str(no_gt), "--checkpoint", str(tiny_ckpt), "--methods", "ekf"]) == 2  # init gt
    out = tmp_path / "o"
    assert (
        _main(
            [
                "filter",
                str(no_gt),
                "--checkpoint",
                str(tiny_ckpt),
                "--methods",
                "ekf",
                "--init",
                "static",
                "--out",
                str(out),
            ]
        )
        == 0
    )
    assert (out / "ekf.tum").is_file() and not (out / "metrics.json").exists()
    assert "no metrics" in capsys.readouterr().err


def test_source_spec_is_exactly_one_source(tmp_path, seq_file, capsys):
    from lio.errors import LioError
    from lio.pipeline import SourceSpec

    oracle, net = SourceSpec(oracle_sigma_m_s=0.1), SourceSpec("sim", runtime="onnx")
    assert oracle.is_oracle and not oracle.needs_network and oracle.load_net() is None
    assert net.needs_network and not net.is_oracle and net.runtime == "onnx"
    resolved, config = net.resolved(None)  # a pretrained name: its checkpoint and its tuned filter.yaml
    assert resolved.checkpoint == config.parent / "model.ckpt" and resolved.runtime == "onnx"
    for bad in ({}, {"checkpoint": "sim", "oracle_sigma_m_s": 0.1}):
        with pytest.raises(LioError, match="exactly one of --checkpoint CKPT or --oracle SIGMA"):
            SourceSpec(**bad)
    for sigma in (0.0, -1.0, float("nan"), float("inf")):
        with pytest.raises(LioError, match="must be a finite number > 0 m/s"):
            SourceSpec(oracle_sigma_m_s=sigma)
    capsys.readouterr()
    assert _main(["filter", str(seq_file), "--oracle", "0.1", "--checkpoint", "sim", "--out", str(tmp_path / "o")]) == 2
    assert "exactly one of --checkpoint" in capsys.readouterr().err
    assert _main(["evaluate", str(tmp_path), "--out", str(tmp_path / "e")]) == 2
    assert "exactly one of --checkpoint" in capsys.readouterr().err
