"""Pretrained models in lio/pretrained/: size, format, model card, and their names wherever a checkpoint path goes."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
import torch
from conftest import REPO, save_tiny_checkpoint

import lio.zoo as zoo
from lio.benchmark_report import MAX_MODEL_BYTES, slim_checkpoint
from lio.cli import main
from lio.data.sequence import write_sequence
from lio.data.simulator import simulate_sequence
from lio.errors import LioError
from lio.inference import load_velocity_net
from lio.settings import load_filter_settings
from lio.zoo import pretrained_names, resolve_model

NAMES = pretrained_names()
CARD_FIELDS = ("data", "licence", "split", "budget", "validation", "IMU rate", "window", "orientation source")


def _main(args):
    with pytest.raises(SystemExit) as e:
        main(args)
    return e.value.code


@pytest.fixture(scope="module")
def seq_file(tmp_path_factory):
    return write_sequence(simulate_sequence("walk", 30.0, seed=4), tmp_path_factory.mktemp("seq") / "walk.h5")


def test_the_pyshoe_and_sim_models_ship():
    assert {"pyshoe", "sim"} <= set(NAMES)


@pytest.mark.parametrize("name", NAMES)
def test_pretrained_model_is_small_loadable_and_documented(name):
    folder = REPO / "lio" / "pretrained" / name
    ckpt = folder / "model.ckpt"
    assert ckpt.stat().st_size <= MAX_MODEL_BYTES
    torch.load(ckpt, map_location="cpu", weights_only=True)  # tensors and plain containers only
    net = load_velocity_net(name)
    assert net.path == ckpt and net.imu_rate_hz > 0 and net.window_samples > 0
    v, cov = net.predict(torch.zeros(2, 6, net.window_samples).numpy())
    assert v.shape == (2, 3) and cov.shape == (2, 3, 3)
    load_filter_settings(folder / "filter.yaml", oracle=False)
    card = (folder / "MODEL_CARD.md").read_text()
    for word in CARD_FIELDS:
        assert word in card, word


def test_name_resolves_to_checkpoint_and_its_filter_config(tmp_path, monkeypatch):
    name = NAMES[0]
    assert resolve_model(name, None) == (
        REPO / "lio" / "pretrained" / name / "model.ckpt",
        REPO / "lio" / "pretrained" / name / "filter.yaml",
    )
    mine = tmp_path / "mine.yaml"
    assert resolve_model(name, mine)[1] == mine  # an explicit --config wins
    ckpt = save_tiny_checkpoint(tmp_path / "tiny.ckpt")
    assert resolve_model(ckpt, None) == (ckpt, None)  # a path: no default config
    # a folder named like the model (the data converted into ./<name>) does not hide it
    (tmp_path / name).mkdir()
    monkeypatch.chdir(tmp_path)
    assert resolve_model(name, None)[0] == REPO / "lio" / "pretrained" / name / "model.ckpt"


def test_unknown_name_lists_the_pretrained_models(tmp_path):
    with pytest.raises(LioError) as e:
        load_velocity_net("nosuchmodel")
    assert "nosuchmodel" in str(e.value) and all(n in str(e.value) for n in NAMES)
    with pytest.raises(LioError, match="no such checkpoint"):
        load_velocity_net(tmp_path / "missing.ckpt")  # a path keeps its own error


def test_lio_filter_with_a_pretrained_name(tmp_path, seq_file, capsys):
    out = tmp_path / "out"
    assert (
        _main(["filter", str(seq_file), "--checkpoint", "pyshoe", "--methods", "network,ekf", "--out", str(out)]) == 0
    )
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["methods"]) == {"network", "ekf"}
    assert all(v["ate_m"] >= 0 for v in m["methods"].values())


def test_unknown_name_is_one_line_in_the_cli(tmp_path, seq_file):
    r = subprocess.run(
        [sys.executable, "-m", "lio.cli", "filter", str(seq_file), "--checkpoint", "nosuchmodel"],
        capture_output=True,
        text=True,
        cwd=REPO,
    )
    lines = r.stderr.strip().splitlines()
    assert r.returncode == 2 and len(lines) == 1
    assert "nosuchmodel" in lines[0] and "pyshoe" in lines[0]


def test_models_pretrained_lists_them(capsys):
    assert _main(["models", "--pretrained", "--json"]) == 0
    rows = json.loads(capsys.readouterr().out)
    assert [r["name"] for r in rows] == NAMES
    for r in rows:
        assert r["size_mb"] <= MAX_MODEL_BYTES / 1e6 and r["filter_config"] and r["parameters"] > 0
    assert _main(["models", "--pretrained"]) == 0
    assert "pyshoe" in capsys.readouterr().out


def test_export_takes_a_name(tmp_path, capsys):
    out = tmp_path / "pyshoe.pt2"
    assert _main(["export", "pyshoe", str(out)]) == 0
    net = load_velocity_net(out)
    assert net.meta["model"]["name"] == "ionext"


def test_slim_checkpoint_keeps_the_prediction_and_falls_back_to_fp16(tmp_path, monkeypatch):
    full = save_tiny_checkpoint(tmp_path / "full.ckpt")
    x = torch.randn(3, 6, 200).numpy()
    want = load_velocity_net(full).predict(x)[0]
    slim = slim_checkpoint(full, tmp_path / "slim.ckpt")
    assert slim.stat().st_size < full.stat().st_size
    assert (load_velocity_net(slim).predict(x)[0] == want).all()
    monkeypatch.setattr("lio.benchmark_report.MAX_MODEL_BYTES", int(slim.stat().st_size * 0.8))
    half = slim_checkpoint(full, tmp_path / "half.ckpt")
    state = torch.load(half, weights_only=True)
    assert all(v.dtype != torch.float32 for v in state["state_dict"].values())
    got = load_velocity_net(half).predict(x)[0]
    assert abs(got - want).max() < 1e-2 * max(1.0, abs(want).max())


def test_ablate_checkpoint_takes_a_name(tmp_path):
    from lio.ablation import load_ablation_config

    path = tmp_path / "ab.yaml"
    path.write_text("datasets: [{name: d, dir: data}]\nmodels: [{name: m, checkpoint: pyshoe}]\n")
    cfg = load_ablation_config(path)
    assert cfg.models[0].checkpoint == zoo.MODELS_DIR / "pyshoe" / "model.ckpt"
    path.write_text("datasets: [{name: d, dir: data}]\nmodels: [{name: m, checkpoint: nosuch}]\n")
    with pytest.raises(LioError) as e:
        load_ablation_config(path)
    assert str(path) in str(e.value) and "models[0].checkpoint" in str(e.value)
