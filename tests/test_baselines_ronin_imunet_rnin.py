"""Baselines RoNIN ResNet1D / LSTM / TCN, IMUNet, RNIN-VIO's network.

Each builds from the registry, runs forward and backward on ``(B, 6, 200)``, has the parameter
count of its published network up to the shared head, overfits a small batch, trains through
``lio train`` and drives ``lio filter``; the sequence models' adapter returns the mean of their
per-frame velocities.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import torch
import yaml
from conftest import assert_onnx_matches_eager, save_model_checkpoint

from lio.cli import main
from lio.config import apply_overrides, load_yaml
from lio.errors import LioError
from network import build_model, model_info
from network.losses import mse_loss
from network.registry import count_parameters
from network.rnin import sub_window_starts
from network.train import load_train_config

REPO = Path(__file__).resolve().parents[1]
MODELS = ["ronin_resnet", "ronin_lstm", "ronin_tcn", "imunet", "rnin"]
SEQUENCE_MODELS = ["ronin_lstm", "ronin_tcn", "rnin"]
# Small variants for the slow paths (overfitting, lio train, lio filter): the architecture's layout, fewer channels.
SMALL: dict[str, dict] = {
    "ronin_resnet": {"widths": [16, 32, 64, 128], "depths": [1, 1, 1, 1], "fc_dim": 64, "dropout": 0.0},
    "ronin_lstm": {"hidden_size": 32, "proj_dim": 32},
    "ronin_tcn": {"channels": [16, 16, 32, 32, 16, 16], "dropout": 0.0},
    "imunet": {"stem_width": 16, "widths": [16, 16, 32, 32, 64, 64]},
    "rnin": {
        "widths": [8, 16, 32, 64],
        "depths": [1, 1, 1, 1],
        "code_channels": 8,
        "lstm_size": 64,
        "fc_dim": 64,
        "dropout": 0.0,
    },
}


pytestmark = pytest.mark.usefixtures("seed_and_one_thread")


def _lstm_parameters(n_in: int, hidden: int, layers: int) -> int:
    """``nn.LSTM``: per layer 4 gates x (W_ih, W_hh, b_ih, b_hh)."""
    return sum(4 * hidden * ((n_in if i == 0 else hidden) + hidden) + 8 * hidden for i in range(layers))


# ------------------------------------------------------------------------------ build, shapes


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("cov", ["diag", "full"])
def test_forward_and_backward_on_200_sample_windows(name, cov):
    model = build_model(name, cov=cov)
    out = model(torch.randn(3, 6, 200))
    assert out["v_mean"].shape == (3, 3) and out["log_var"].shape == (3, 3)
    assert ("chol" in out) == (cov == "full")
    (out["v_mean"].square().sum() + out["log_var"].sum()).backward()
    missing = [n for n, p in model.named_parameters() if p.grad is None or not torch.isfinite(p.grad).all()]
    assert not missing, missing


@pytest.mark.parametrize("name", MODELS)
def test_registry_reports_parameters_and_macs(name):
    info = model_info(name)
    assert info.parameters == count_parameters(build_model(name))
    assert info.macs_per_window > 0 and info.window == 200 and info.description


def test_lstm_macs_count_the_gate_products():
    # 200 frames x (4H (6 + H) + 2 x 4H (H + H)) gate products + 200 x Linear(100, 10) + the head once (2 x 10 x 3)
    lstm = 200 * (4 * 100 * (6 + 100) + 2 * 4 * 100 * (100 + 100))
    assert model_info("ronin_lstm").macs_per_window == lstm + 200 * 100 * 10 + 2 * 10 * 3 == 40_680_060


def test_parameter_counts_against_the_published_networks():
    from network import imunet, rnin, ronin_resnet

    # RoNIN ResNet1D: 4,634,882 with its Linear(512, 2) (the paper's "4.6 M"); the shared head adds 2,052.
    model = build_model("ronin_resnet")
    assert ronin_resnet.published_parameters(model) == 4_634_882
    assert count_parameters(model) == 4_634_882 - (512 * 2 + 2) + 2 * (512 * 3 + 3) == 4_636_934
    # RoNIN LSTM: LSTM(6, 100, 3) + Linear(100, 10) + Linear(10, 2) = 205,832; head: 2 x Linear(10, 3).
    lstm = _lstm_parameters(6, 100, 3)
    assert count_parameters(build_model("ronin_lstm")) == lstm + (100 * 10 + 10) + 2 * (10 * 3 + 3)
    assert lstm + (100 * 10 + 10) + (10 * 2 + 2) == 205_832
    # RoNIN TCN: per block 2 weight-normed convs (v, g, bias), 1x1 residual where the width changes, 3 PReLUs.
    chans, k, c_in, tcn = [32, 64, 128, 256, 72, 36], 3, 6, 0
    for c in chans:
        tcn += (c * c_in * k + 2 * c) + (c * c * k + 2 * c) + (c * c_in + c if c != c_in else 0) + 3
        c_in = c
    assert count_parameters(build_model("ronin_tcn")) == tcn + 2 * (36 * 3 + 3)
    assert tcn + (36 * 2 + 2) == 540_488  # RoNIN's Conv1d(36, 2, 1) output
    assert build_model("ronin_tcn").config.receptive_field() == 253
    # IMUNet: the noise layer is 2 x 1200, the head input 400 * 3 = 1200.
    im = build_model("imunet")
    n, c_in = 6 * 64 * 7 + 2 * 64, 64  # stem conv + BN
    for i, c in enumerate([64, 64, 128, 256, 512, 1024]):
        n += 3 * c_in + 2 * c_in + c_in * c + 2 * c + (c_in * c + 2 * c if i > 0 else 0)  # DSConv(c_in -> c)
        n += 3 * c + 2 * c + c * c + 2 * c  # DSConv(c -> c)
        c_in = c
    n += 1024 * 400 * 2 + 400 + 2 * 400 + 2 * 1200  # Conv1d(1024, 400, 2) + BN + noise layer
    assert count_parameters(im) == n + 2 * (1200 * 3 + 3)
    assert imunet.published_parameters(im) == n + 1200 * 2 + 2 == 3_661_618
    assert im.feature_dim == 1200 and im.noise_weight.numel() == 1200
    assert imunet.published_parameters(im) == count_parameters(im) - 2 * (1200 * 3 + 3) + (1200 * 2 + 2)
    # RNIN: LSTM(128 * 7, 256) at RNIN's 100-sample windows (T' = 100 / 16 + 1 = 7), as at lio's 110.
    for sub in (100, 110):
        m = build_model("rnin", sub_window=sub, window=max(sub, 200))
        assert m.config.code_length() == int(sub / 16 + 1) == 7
        assert count_parameters(m.lstm) == _lstm_parameters(128 * 7, 256, 1)
    # RNIN's own output: two FcBlocks 256-256-256-3 instead of one trunk + the shared head.
    m = build_model("rnin")
    fc = 2 * (256 * 256 + 256)
    assert rnin.published_parameters(m) == count_parameters(m) - 2 * (256 * 3 + 3) + fc + 2 * (256 * 3 + 3)


# ------------------------------------------------------------------------------ adapter


@pytest.mark.parametrize("name", SEQUENCE_MODELS)
def test_adapter_mean_is_the_mean_of_per_frame_velocities(name):
    model = build_model(name, cov="full").eval()
    x = torch.randn(2, 6, 200)
    with torch.no_grad():
        feat = model.features(x)
        per_frame = model.head.per_frame(feat)
        out = model(x)
    frames = 10 if name == "rnin" else 200
    assert feat.shape == (2, frames, model.feature_dim) and per_frame.shape == (2, frames, 3)
    torch.testing.assert_close(out["v_mean"], per_frame.mean(dim=1), atol=1e-6, rtol=1e-5)


@pytest.mark.parametrize("name", ["ronin_lstm", "ronin_tcn"])
def test_sequence_models_take_any_window_length(name):
    model = build_model(name).eval()
    with torch.no_grad():
        assert model(torch.randn(2, 6, 400))["v_mean"].shape == (2, 3)
        assert model(torch.randn(2, 6, 37))["v_mean"].shape == (2, 3)


def test_tcn_is_causal():
    model = build_model("ronin_tcn").double().eval()
    x = torch.randn(1, 6, 200, dtype=torch.float64)
    y = x.clone()
    y[:, :, 150:] += 1.0
    with torch.no_grad():
        fx, fy = model.features(x), model.features(y)
    assert torch.equal(fx[:, :150], fy[:, :150])
    assert (fx[:, 150:] - fy[:, 150:]).abs().min() > 0


def test_rnin_sub_windows_cover_the_window():
    assert sub_window_starts(200, 110, 10) == list(range(0, 100, 10))  # lio's 1 s default
    assert sub_window_starts(290, 200, 10) == list(range(0, 100, 10))  # RNIN's 1.45 s span at 200 Hz
    model = build_model("rnin").eval()
    x = torch.randn(1, 6, 200)
    with torch.no_grad():
        ref = model(x)["v_mean"]
        for t, changed in ((199, True), (0, True)):
            y = x.clone()
            y[:, :, t] += 5.0
            assert (not torch.equal(model(y)["v_mean"], ref)) == changed
    m = build_model("rnin", window=290, sub_window=200)
    assert m(torch.randn(2, 6, 290))["v_mean"].shape == (2, 3)


@pytest.mark.parametrize("name", MODELS)
def test_torchscript_export_matches_eager(name):
    from network.model_files import VelocityNet

    net = VelocityNet(build_model(name, **SMALL[name], cov="full")).eval()
    scripted = torch.jit.script(net)  # what `lio export` writes
    with torch.no_grad():
        for batch in (1, 3):
            x = torch.randn(batch, 6, 200)
            for a, b in zip(scripted(x), net(x), strict=True):
                torch.testing.assert_close(a, b)


@pytest.mark.parametrize("name", MODELS)
def test_onnx_export_matches_eager(tmp_path, name):
    pytest.importorskip("onnx")
    ckpt = save_model_checkpoint(tmp_path / f"{name}.ckpt", name, SMALL[name])
    assert_onnx_matches_eager(ckpt, tmp_path / f"{name}.onnx")


def test_input_and_config_errors_are_lio_errors():
    with pytest.raises(LioError, match="noise layer"):
        build_model("imunet", window=300)  # 400 * 4 != 6 * 300 (T = 400 happens to fit: 400 * 6)
    with pytest.raises(LioError, match="stem_width"):
        build_model("imunet", widths=[32, 64, 128, 256, 512, 1024])
    with pytest.raises(LioError, match="input"):
        build_model("imunet")(torch.randn(2, 6, 201))
    with pytest.raises(LioError, match="sub_window"):
        build_model("rnin", sub_window=300)
    with pytest.raises(LioError, match="input"):
        build_model("rnin")(torch.randn(2, 6, 100))
    with pytest.raises(LioError, match="input"):
        build_model("ronin_lstm")(torch.randn(2, 5, 200))
    with pytest.raises(LioError, match="channels"):
        build_model("ronin_tcn", channels=[])


# ------------------------------------------------------------------------------ training


# (lr, steps): three stacked LSTMs read out through the mean of 200 frames need 200 steps.
OVERFIT = {
    "ronin_resnet": (3e-3, 100),
    "ronin_lstm": (1e-2, 200),
    "ronin_tcn": (3e-3, 100),
    "imunet": (3e-3, 100),
    "rnin": (1e-2, 100),
}


@pytest.mark.parametrize("name", MODELS)
def test_overfits_a_small_batch(name):
    model = build_model(name, **SMALL[name])
    x, y = torch.randn(8, 6, 200), torch.randn(8, 3)
    lr, steps = OVERFIT[name]
    opt = torch.optim.Adam(model.parameters(), lr=lr)
    losses = []
    for _ in range(steps):
        opt.zero_grad()
        loss = mse_loss(model(x), y)
        losses.append(loss.item())
        loss.backward()
        opt.step()
    assert losses[0] > 0.3
    assert min(losses[-5:]) < losses[0] / 10, (losses[0], losses[-5:])


@pytest.mark.parametrize("name", MODELS)
def test_recipes_load(name):
    published = load_train_config(f"models/{name}", data=REPO)
    common = load_train_config("ionext", data=REPO, overrides=[f"model.name={name}"])  # lio's common recipe
    for cfg in (published, common):
        assert cfg.model.name == name
        model = build_model(name, **cfg.model.options)
        assert count_parameters(model) > 0
        window = int(round(cfg.data.window_s * 200.0))
        assert model.config.window == window  # the model is built for the recipe's window
    ionext = load_train_config("ionext", data=REPO)
    assert (common.data, common.optim, common.trainer) == (ionext.data, ionext.optim, ionext.trainer)


def _main(args: list[str]) -> int:
    with pytest.raises(SystemExit) as e:
        main(args)
    return int(e.value.code or 0)


@pytest.mark.slow
def test_each_model_trains_two_epochs_through_lio_train(tmp_path, capsys):
    data = tmp_path / "sim"
    assert _main(["simulate", str(data), "-n", "4", "--duration", "10", "--seed", "5"]) == 0
    capsys.readouterr()
    for name in MODELS:
        doc = apply_overrides(load_yaml("ionext"), [f"model.name={name}"])  # lio's common recipe
        doc["model"]["options"] = SMALL[name]
        doc["data"].update(num_workers=0, stride_samples=20, val_stride_samples=20)
        doc["optim"].update(batch_size=16, lr=1e-3, nll_start_epoch=1, limit_train_batches=4, limit_val_batches=2)
        doc["trainer"]["accelerator"] = "cpu"
        cfg = tmp_path / f"{name}.yaml"
        cfg.write_text(yaml.safe_dump(doc))
        out = tmp_path / f"run_{name}"
        assert _main(["train", str(cfg), "--data", str(data), "--out", str(out), "--max-epochs", "2"]) == 0, name
        summary = json.loads(capsys.readouterr().out)
        assert summary["epochs"] == 2 and summary["global_step"] == 8, (name, summary)
        assert (out / "checkpoints" / "best.ckpt").is_file() and (out / "checkpoints" / "last.ckpt").is_file()
        assert summary["metrics"].get("val_mse", float("nan")) >= 0, (name, summary["metrics"])


@pytest.fixture(scope="module")
def short_sequence(tmp_path_factory):
    from lio.data.sequence import write_sequence
    from lio.data.simulator import simulate_sequence

    return write_sequence(simulate_sequence("walk", 15.0, seed=4), tmp_path_factory.mktemp("seq") / "walk.h5")


@pytest.mark.parametrize("name", MODELS)
def test_each_model_is_the_ekf_measurement_source(tmp_path, short_sequence, name):
    ckpt = save_model_checkpoint(tmp_path / f"{name}.ckpt", name, SMALL[name])
    out = tmp_path / "out"
    args = ["filter", str(short_sequence), "--checkpoint", str(ckpt), "--out", str(out), "--methods", "network,ekf"]
    assert _main(args) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["methods"]) == {"network", "ekf"}
    assert all("ate_m" in v for v in m["methods"].values()), m["methods"]
    assert (out / "network.tum").is_file() and (out / "ekf.tum").is_file()
