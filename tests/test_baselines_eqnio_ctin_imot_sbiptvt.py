"""Baselines EqNIO, CTIN, iMoT, SBIPTVT build, count, overfit, train through ``lio train`` and
serve ``lio filter``; EqNIO is SO(2)-equivariant about gravity; the MAC counter sees attention."""

from __future__ import annotations

import json
import math
import time

import pytest
import torch
import yaml
from conftest import assert_onnx_matches_eager, save_model_checkpoint

from lio.cli import main
from lio.data.sequence import write_sequence
from lio.data.simulator import simulate_dataset, simulate_sequence
from lio.errors import LioError
from network.attention import MultiHeadAttention, causal_mask
from network.eqnio import EqNIO, EqNIOConfig, rotate_xy
from network.heads import covariance
from network.imot import decouple, moving_average
from network.losses import mse_loss, nll_loss
from network.registry import build_model, count_macs, model_info

MODELS = ["eqnio", "ctin", "imot", "sbiptvt"]
SMALL = {
    "eqnio": {"widths": [16, 32, 64, 128], "depths": [1, 1, 1, 1], "fc_dim": 64, "frame_hidden": 16},
    "ctin": {"d_model": 32, "heads": 4, "decoder_layers": 1, "d_ff": 64},
    "imot": {"heads": 4, "encoder_layers": 1, "decoder_layers": 1, "particles": 16, "ffn_ratio": 1},
    "sbiptvt": {"d_model": 32, "heads": 4, "layers": 2},
}
NO_DROPOUT = {
    "eqnio": {"dropout": 0.0},
    "ctin": {"encoder_dropout": 0.0, "decoder_dropout": 0.0},
    "imot": {"dropout": 0.0},
    "sbiptvt": {"dropout": 0.0},
}


pytestmark = pytest.mark.usefixtures("seed_and_one_thread")


def _rot_z(theta: torch.Tensor) -> torch.Tensor:
    c, s = theta.cos(), theta.sin()
    R = torch.zeros(theta.shape[0], 3, 3, dtype=theta.dtype)
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    return R


# ----------------------------------------------------------------------------- full size


@pytest.mark.parametrize("name", MODELS)
def test_full_size_forward_backward(name):
    model = build_model(name)
    out = model(torch.randn(2, 6, 200))
    assert out["v_mean"].shape == (2, 3) and out["log_var"].shape == (2, 3)
    nll_loss(out, torch.randn(2, 3)).backward()
    grads = [p.grad for p in model.parameters()]
    assert all(g is not None and torch.isfinite(g).all() for g in grads)


def test_parameters_and_macs_in_the_registry():
    infos = {n: model_info(n) for n in MODELS}
    # CTIN and iMoT: no code was published; widths inferred (docs/models.md), counts below the papers'
    assert 0.40e6 < infos["ctin"].parameters < 0.557e6
    assert 6.5e6 < infos["imot"].parameters < 14.49e6
    # EqNIO = TLIO's ResNet on the shared full-covariance head + the frame network
    frame = sum(p.numel() for p in EqNIO().frame.parameters())
    assert infos["eqnio"].parameters == 4_636_934 + 3 * 513 + frame
    for n, info in infos.items():
        assert info.parameters == sum(p.numel() for p in build_model(n).parameters())
        assert info.macs_per_window > 0 and "published" in info.description


def test_mac_counter_counts_attention_products():
    b_tokens, d, heads = 21, 32, 4
    attn = MultiHeadAttention(d, heads)

    class Wrap(torch.nn.Module):  # count_macs feeds (1, C, T): T tokens of width C
        def forward(self, x):
            t = x.transpose(1, 2)
            return attn(t, t, t)

    linear = 4 * b_tokens * d * d  # q, k, v, out projections
    products = 2 * b_tokens * b_tokens * d  # Q K^T and A V over all heads
    assert count_macs(Wrap(), b_tokens, d) == linear + products
    # SBIPTVT analytically: patch embedding, 4 layers of (4 N d^2 + 8 N d^2 + 2 N^2 d), the head
    n, d = 21, 128
    expected = 6 * 10 * 128 * 20 + 4 * (12 * n * d * d + 2 * n * n * d) + 2 * 3 * 128
    assert model_info("sbiptvt").macs_per_window == expected


def test_models_json_lists_them(capsys):
    with pytest.raises(SystemExit) as e:
        main(["models", "--json"])
    assert e.value.code in (0, None)
    rows = {r["name"]: r for r in json.loads(capsys.readouterr().out)}
    for n in MODELS:
        assert rows[n]["parameters"] > 0 and rows[n]["macs_per_window"] > 0


# ---------------------------------------------------------------------------- EqNIO


@pytest.mark.parametrize("dtype, tol", [(torch.float64, 1e-10), (torch.float32, 1e-4)])
def test_eqnio_is_equivariant_about_gravity(dtype, tol):
    model = EqNIO(EqNIOConfig(**SMALL["eqnio"])).to(dtype).eval()
    x = torch.randn(4, 6, 200, dtype=dtype)
    x[:, 5] += 9.81
    theta = torch.tensor([0.3, -1.7, 2.9, math.pi], dtype=dtype)
    with torch.no_grad():
        out = model(x)
        out_rot = model(rotate_xy(x, theta.cos(), theta.sin(), [0, 3]))
    R = _rot_z(theta)
    scale = out["v_mean"].abs().max().item() + 1.0
    assert (out_rot["v_mean"] - (R @ out["v_mean"][..., None])[..., 0]).abs().max() < tol * scale
    cov, cov_rot = covariance(out), covariance(out_rot)
    assert (cov_rot - R @ cov @ R.transpose(1, 2)).abs().max() < tol * (cov.abs().max().item() + 1.0)
    assert torch.equal(out_rot["chol"], torch.tril(out_rot["chol"]))
    # not trivially invariant: the output does turn with the input
    assert (out_rot["v_mean"] - out["v_mean"]).abs().max() > 1e-3 * scale


def test_eqnio_diagonal_head_rotates_the_marginals():
    model = EqNIO(EqNIOConfig(**SMALL["eqnio"], cov="diag")).double().eval()
    x = torch.randn(3, 6, 200, dtype=torch.float64)
    theta = torch.tensor([0.5, 1.0, -2.0], dtype=torch.float64)
    with torch.no_grad():
        cos, sin = model.frame(x)
        canon = model.backbone(rotate_xy(x, cos, -sin, [0, 3]))
        out = model(x)
        out_rot = model(rotate_xy(x, theta.cos(), theta.sin(), [0, 3]))
    R = _rot_z(torch.atan2(sin, cos))
    sigma = R @ torch.diag_embed(canon["log_var"].exp()) @ R.transpose(1, 2)
    assert torch.allclose(out["log_var"].exp(), torch.diagonal(sigma, dim1=1, dim2=2), atol=1e-12)
    assert "chol" not in out
    Rt = _rot_z(theta)
    assert torch.allclose(out_rot["v_mean"], (Rt @ out["v_mean"][..., None])[..., 0], atol=1e-10)


def test_eqnio_zero_window_uses_the_identity_frame():
    model = EqNIO(EqNIOConfig(**SMALL["eqnio"])).eval()
    cos, sin = model.frame(torch.zeros(2, 6, 200))
    assert torch.equal(cos, torch.ones(2)) and torch.equal(sin, torch.zeros(2))


# ------------------------------------------------------------------------- CTIN / iMoT parts


def test_causal_mask_hides_the_future():
    m = causal_mask(4)
    assert torch.isinf(m[0, 1]) and m[1, 0] == 0 and m[2, 2] == 0 and torch.isinf(m[1, 3])


def test_imot_series_decoupling():
    const = torch.full((2, 6, 200), 3.5)
    tokens = decouple(const, (9, 3))
    assert tokens.shape == (2, 18, 200)
    assert torch.allclose(tokens[:, 3:6], const[:, :3]) and tokens[:, 6:9].abs().max() < 1e-6
    ramp = torch.arange(200.0).expand(1, 6, 200)
    seasonal = decouple(ramp, (9, 3))[:, 6:9]
    assert seasonal[..., 10:-10].abs().max() < 1e-4  # a centred average keeps a ramp away from the edges
    x = torch.randn(1, 6, 200)
    t = decouple(x, (9, 3))
    assert torch.allclose(t[:, 3:6] + t[:, 6:9], x[:, :3], atol=1e-6)
    assert moving_average(x, 9).shape == x.shape


def test_bad_options_raise_lio_error():
    for name, bad in (("ctin", {"d_model": 30}), ("imot", {"window": 201}), ("sbiptvt", {"patch": 7})):
        with pytest.raises(LioError):
            build_model(name, **bad)
    with pytest.raises(LioError, match="windows"):
        build_model("ctin", **SMALL["ctin"])(torch.randn(2, 6, 100))


# ------------------------------------------------------------------------------ training


@pytest.mark.parametrize("name", MODELS)
def test_small_model_overfits_eight_windows(name):
    model = build_model(name, **SMALL[name], **NO_DROPOUT[name])
    x, y = torch.randn(8, 6, 200), torch.randn(8, 3)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    start, losses = time.perf_counter(), []
    for _ in range(100):  # stops once the loss is down 10x
        opt.zero_grad()
        loss = mse_loss(model(x), y)
        losses.append(loss.item())
        if losses[-1] < 0.1 * losses[0]:
            break
        loss.backward()
        opt.step()
    assert losses[-1] < 0.1 * losses[0], losses[::10]
    assert time.perf_counter() - start < 30


@pytest.fixture(scope="module")
def seq_file(tmp_path_factory):
    d = tmp_path_factory.mktemp("seq")
    return write_sequence(simulate_sequence("walk", 30.0, seed=2), d / "walk.h5")


@pytest.mark.parametrize("name", MODELS)
def test_serves_the_ekf_in_lio_filter(tmp_path, seq_file, name):
    ckpt = save_model_checkpoint(tmp_path / f"{name}.ckpt", name, SMALL[name])
    out = tmp_path / "out"
    with pytest.raises(SystemExit) as e:
        main(["filter", str(seq_file), "--checkpoint", str(ckpt), "--out", str(out), "--methods", "network,ekf"])
    assert e.value.code == 0
    m = json.loads((out / "metrics.json").read_text())
    assert set(m["methods"]) == {"network", "ekf"}
    assert all(math.isfinite(v["ate_m"]) for v in m["methods"].values())


@pytest.mark.slow
@pytest.mark.parametrize("name", MODELS)
def test_trains_two_epochs_through_lio_train(tmp_path_factory, name):
    data = tmp_path_factory.getbasetemp() / "baselines_b_sim"
    if not data.exists():
        simulate_dataset(data, n_sequences=4, duration_s=20.0, seed=3, progress=False)
    doc = {
        "model": {"name": name, "options": SMALL[name]},
        "data": {"num_workers": 0, "stride_samples": 20, "val_stride_samples": 20},
        "optim": {"batch_size": 16, "lr": 1e-3, "max_epochs": 2, "nll_start_epoch": 1, "limit_train_batches": 6},
        "trainer": {"accelerator": "cpu", "threads": 1},
    }
    run = tmp_path_factory.mktemp(name)
    f = run / "c.yaml"
    f.write_text(yaml.safe_dump(doc))
    with pytest.raises(SystemExit) as e:
        main(["train", str(f), "--data", str(data), "--out", str(run / "run")])
    assert e.value.code in (0, None)
    assert (run / "run" / "checkpoints" / "last.ckpt").is_file()
    assert (run / "run" / "checkpoints" / "best.ckpt").is_file()


@pytest.mark.parametrize("name", MODELS)
def test_recipes_load(name):
    from network.train import load_train_config

    published = load_train_config(f"models/{name}")
    common = load_train_config("ionext", overrides=[f"model.name={name}"])
    ionext = load_train_config("ionext")
    assert published.model.name == common.model.name == name
    assert (common.data, common.optim, common.trainer) == (ionext.data, ionext.optim, ionext.trainer)


def test_ctin_window_velocity_is_the_mean_of_per_step_velocities():
    model = build_model("ctin", **SMALL["ctin"]).eval()
    x = torch.randn(3, 6, 200)
    with torch.no_grad():
        per_step = model.head.mean(model.step_features(x))  # (B, T, 3): the linear read-out at every step
        out = model(x)
    assert torch.allclose(out["v_mean"], per_step.mean(1), atol=1e-5)
    # not causal (BiLSTM, non-causal encoder): the last sample moves the first step's output
    x2 = x.clone()
    x2[:, :, -1] += 1.0
    with torch.no_grad():
        assert (model.head.mean(model.step_features(x2))[:, 0] - per_step[:, 0]).abs().max() > 1e-7


def test_imot_untrained_output_is_the_scored_particle_mix():
    model = build_model("imot", **SMALL["imot"]).eval()
    x = torch.randn(2, 6, 200)
    particles: list[torch.Tensor] = []
    handle = model.score.register_forward_hook(lambda m, inp, out: particles.append(inp[0]))
    with torch.no_grad():
        v = model(x)["v_mean"]
    handle.remove()
    v_p = particles[0]  # (B, 3, P) refined particle velocities per axis
    assert (v >= v_p.amin(-1) - 1e-6).all() and (v <= v_p.amax(-1) + 1e-6).all()  # a convex mix


@pytest.mark.parametrize("name", MODELS)
@pytest.mark.parametrize("cov", ["diag", "full"])
def test_torchscript_matches_eager(name, cov):
    model = build_model(name, cov=cov, **SMALL[name]).eval()
    scripted = torch.jit.script(model)
    x = torch.randn(3, 6, 200)
    with torch.no_grad():
        ref, out = model(x), scripted(x)
    assert ref.keys() == out.keys() and all(torch.allclose(ref[k], out[k], atol=1e-5) for k in ref)


def test_rotated_cholesky_is_the_cholesky_factor():
    from network.eqnio import rotated_cholesky

    g = torch.Generator().manual_seed(1)
    L = torch.tril(torch.randn(64, 3, 3, generator=g, dtype=torch.float64))
    L.diagonal(dim1=1, dim2=2).copy_(torch.rand(64, 3, generator=g, dtype=torch.float64) + 1e-3)
    theta = torch.rand(64, generator=g, dtype=torch.float64) * 2 * math.pi
    R = _rot_z(theta)
    sigma = R @ L @ L.transpose(1, 2) @ R.transpose(1, 2)
    assert torch.allclose(rotated_cholesky(L, theta.cos(), theta.sin()), torch.linalg.cholesky(sigma), atol=1e-10)


@pytest.mark.parametrize("name", MODELS)
def test_onnx_export(tmp_path, name):
    pytest.importorskip("onnx")
    ckpt = save_model_checkpoint(tmp_path / f"{name}.ckpt", name, SMALL[name])
    assert_onnx_matches_eager(ckpt, tmp_path / f"{name}.onnx")
