"""network/: IONext (fast path == reference), the TLIO ResNet, the shared head, losses, registry."""

from __future__ import annotations

import copy
import math
import warnings

import pytest
import torch

from lio.errors import LioError
from network import build_model, get_config, list_models, model_info
from network.heads import LOG_VAR_MAX, LOG_VAR_MIN, VelocityHead, covariance
from network.ionext import IONext, IONextConfig, _dw_conv_raw, _DynDWConvFn
from network.losses import gaussian_nll_diag, gaussian_nll_full, loss_for_epoch, mse_loss, nll_loss
from network.registry import count_parameters, model_names, register_model
from network.resnet_tlio import ResNetTLIO, ResNetTLIOConfig

TINY = dict(widths=(16, 32, 64, 128), depths=(1, 1, 1, 1))


pytestmark = pytest.mark.usefixtures("seed_and_one_thread")


def _max_diff(a: dict, b: dict) -> float:
    assert a.keys() == b.keys()
    return max((a[k] - b[k]).abs().max().item() for k in a)


# ---------------------------------------------------------------------------------- shapes


@pytest.mark.parametrize("name", model_names())
@pytest.mark.parametrize("cov", ["diag", "full"])
def test_every_registered_model_gives_velocity_and_covariance(name, cov):
    model = build_model(name, cov=cov).eval()
    with torch.no_grad():
        out = model(torch.randn(2, 6, 200))
    assert out["v_mean"].shape == (2, 3)
    assert out["log_var"].shape == (2, 3)
    if cov == "full":
        assert out["chol"].shape == (2, 3, 3)
    else:
        assert "chol" not in out
    assert all(torch.isfinite(v).all() for v in out.values())


def test_ionext_parameter_count_matches_the_paper():
    model = IONext()
    n = count_parameters(model)
    assert 10_000_000 <= n <= 11_500_000
    # 4.5 C^2 + 35 C per ADE block, the reference note's count for a 2-D head without
    # covariance (10,641,506), plus our head (2 x Linear(768, 3)) instead of Linear(768, 2).
    assert n == 10_641_506 - (768 * 2 + 2) + 2 * (768 * 3 + 3) == 10_644_582
    block = model.stages[2].blocks[0]
    assert count_parameters(block) == 4.5 * 384**2 + 35 * 384


def test_resnet_tlio_parameter_count():
    model = ResNetTLIO()
    n = count_parameters(model)
    # TLIO: backbone + 2 FcBlocks with their Linear(512, 3) = 5,424,646; here one FcBlock and the
    # shared head's two Linear(512, 3).
    fc = count_parameters(model.fc)
    assert n - 2 * (512 * 3 + 3) + fc + 2 * (512 * 3 + 3) == 5_424_646
    assert n == 4_636_934


def test_input_validation_raises_lio_error():
    with pytest.raises(LioError, match="input"):
        IONext(IONextConfig(**TINY))(torch.randn(2, 5, 200))
    with pytest.raises(LioError, match="input"):
        IONext(IONextConfig(**TINY))(torch.randn(2, 6, 16))
    with pytest.raises(LioError, match="window"):
        ResNetTLIO()(torch.randn(2, 6, 100))


# ------------------------------------------------------------------------ fast path == reference


FUSED_CONFIGS = [
    {},
    {"softmax_axis": "channel", "cov": "full"},
    {"adm": "single"},
    {"agu": "ffn", "dw_bias": False},
    {"adm": "single", "agu": "ffn", "ffn_ratio": 2.0},
]


def _ids(d: dict) -> str:
    return ",".join(f"{k}={v}" for k, v in d.items()) or "paper"


@pytest.mark.parametrize("overrides", FUSED_CONFIGS, ids=_ids)
def test_fused_equals_three_branch_reference_float64(overrides):
    # Small widths keep float64 (no oneDNN) fast; kernels, wings and the T < K crop of the
    # last stage are width-independent. The full-size network is checked below.
    model = IONext(IONextConfig(**TINY, **overrides)).double().eval()
    for window, batch in ((200, 3), (200, 1), (256, 2), (33, 2), (32, 1)):
        for _ in range(2):
            x = torch.randn(batch, 6, window, dtype=torch.float64) * 3.0
            with torch.no_grad():
                fast = model.set_fused(True)(x)
                ref = model.set_fused(False)(x)
            assert _max_diff(fast, ref) < 1e-10


@pytest.mark.parametrize("overrides", FUSED_CONFIGS, ids=_ids)
def test_2d_form_equals_three_branch_reference_float64(overrides):
    model = IONext(IONextConfig(**TINY, **overrides)).double().eval()
    for window, batch in ((200, 3), (200, 1), (33, 2)):
        x = torch.randn(batch, 6, window, dtype=torch.float64) * 3.0
        with torch.no_grad():
            ref = model.set_fused(False)(x)
            assert _max_diff(model.set_layout_2d()(x), ref) < 1e-10
    assert model.set_fused(True).layout_2d is False


def test_2d_form_equals_reference_in_training_bn_statistics():
    ref = IONext(IONextConfig(**TINY)).double().train().set_fused(False)
    two_d = copy.deepcopy(ref).set_layout_2d()
    x = torch.randn(4, 6, 200, dtype=torch.float64)
    assert _max_diff(two_d(x), ref(x)) < 1e-10
    for a, b in zip(two_d.buffers(), ref.buffers(), strict=True):
        assert torch.allclose(a.double(), b.double(), atol=1e-12)


def test_fused_equals_three_branch_reference_full_size_float64():
    model = IONext().double().eval()
    for batch in (1, 3):
        x = torch.randn(batch, 6, 200, dtype=torch.float64) * 3.0
        with torch.no_grad():
            assert _max_diff(model.set_fused(True)(x), model.set_fused(False)(x)) < 1e-10


def test_fused_equals_reference_in_training_gradients_and_bn_statistics():
    cfg = IONextConfig(**TINY, cov="full")
    fast = IONext(cfg).double().train()
    ref = copy.deepcopy(fast).set_fused(False)
    x = torch.randn(4, 6, 200, dtype=torch.float64)
    out_f, out_r = fast(x), ref(x)
    assert _max_diff(out_f, out_r) < 1e-10
    loss_f = nll_loss(out_f, torch.zeros(4, 3, dtype=torch.float64))
    loss_r = nll_loss(out_r, torch.zeros(4, 3, dtype=torch.float64))
    g_f = torch.autograd.grad(loss_f, list(fast.parameters()))
    g_r = torch.autograd.grad(loss_r, list(ref.parameters()))
    assert max((a - b).abs().max().item() for a, b in zip(g_f, g_r, strict=True)) < 1e-10
    for a, b in zip(fast.buffers(), ref.buffers(), strict=True):
        assert torch.allclose(a.double(), b.double(), atol=1e-12)


def test_fused_equals_reference_in_float32():
    model = IONext().eval()
    x = torch.randn(2, 6, 200)
    with torch.no_grad():
        assert _max_diff(model.set_fused(True)(x), model.set_fused(False)(x)) < 1e-4


@pytest.mark.parametrize("t,n,k", [(7, 5, 3), (12, 6, 17), (6, 4, 17), (1, 3, 1)])
def test_dynamic_depthwise_conv_custom_backward(t, n, k):
    x = torch.randn(t, n, dtype=torch.float64, requires_grad=True)
    w = torch.randn(n, k, dtype=torch.float64, requires_grad=True)
    b = torch.randn(n, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(_DynDWConvFn.apply, (x, w, b))
    g = torch.randn(t, n, dtype=torch.float64)
    ours = torch.autograd.grad(_DynDWConvFn.apply(x, w, b), (x, w, b), g)
    theirs = torch.autograd.grad(_dw_conv_raw(x, w, b, k // 2), (x, w, b), g)
    for a, c in zip(ours, theirs, strict=True):
        assert torch.allclose(a, c, atol=1e-12)


# --------------------------------------------------------------------------------- options


def test_softmax_axis_option():
    x = torch.randn(3, 96, 50)
    branch = IONext(IONextConfig(widths=(96, 32, 64, 128), depths=(1, 1, 1, 1)))
    adm = branch.stages[0].blocks[0].adm
    w = adm.fusion_weights(x)  # (B, wings, branches, h)
    assert w.shape == (3, 2, 3, 48)
    assert torch.allclose(w.sum(2), torch.ones(3, 2, 48), atol=1e-6)  # per channel over branches
    channel = copy.deepcopy(branch)
    channel_adm = channel.stages[0].blocks[0].adm
    channel_adm.branch_softmax = False  # the same parameters, the paper's literal axis
    wc = channel_adm.fusion_weights(x)
    assert torch.allclose(wc.sum((2, 3)), torch.ones(3, 2), atol=1e-6)  # over all 3h of a wing
    assert not torch.allclose(wc.sum(2), torch.ones(3, 2, 48), atol=1e-3)
    cfg = IONext(IONextConfig(**TINY, softmax_axis="channel")).stages[0].blocks[0].adm
    assert cfg.branch_softmax is False
    # same parameters, different axis -> different network output
    x6 = torch.randn(2, 6, 200)
    branch.eval(), channel.eval()
    with torch.no_grad():
        assert _max_diff(branch(x6), channel(x6)) > 1e-6


def test_ablations_have_fewer_parameters_and_train():
    full = model_info("ionext").parameters
    counts = {}
    for name in ("ionext_no_agu", "ionext_no_adm", "ionext_no_adm_no_agu"):
        counts[name] = model_info(name).parameters
        assert counts[name] < full
        model = build_model(name, **TINY)
        out = model(torch.randn(4, 6, 200))
        mse_loss(out, torch.randn(4, 3)).backward()
        assert all(p.grad is not None for n, p in model.named_parameters() if not n.startswith("head.cov"))
    assert counts["ionext_no_adm_no_agu"] < min(counts["ionext_no_agu"], counts["ionext_no_adm"])
    assert get_config("ionext_no_agu").agu == "ffn"
    assert get_config("ionext_no_adm").adm == "single"


def test_config_validation():
    for bad in (
        {"adm": "nope"},
        {"agu": "mlp"},
        {"softmax_axis": "time"},
        {"widths": (95, 192, 384, 768)},
        {"wing_kernels": (4, 5)},
        {"agu_kernel": 4},
        {"widths": (96, 192), "depths": (2, 2, 6)},
        {"cov": "spherical"},
        {"log_var_min": 1.0, "log_var_max": 0.0},
    ):
        with pytest.raises(LioError) as err:
            IONextConfig(**bad)
        assert any(k in str(err.value) for k in bad)


# ------------------------------------------------------------------------------------ head


def test_full_covariance_head_is_psd_and_consistent():
    head = VelocityHead(8, cov="full").double()
    for scale in (1.0, 100.0):  # 100: diagonals clamped at 1 mm/s, off-diagonals at 10 m/s
        out = head(torch.randn(64, 8, dtype=torch.float64) * scale)
        chol = out["chol"]
        assert torch.equal(chol, torch.tril(chol))
        d = torch.diagonal(chol, dim1=-2, dim2=-1)
        assert (d >= math.exp(0.5 * LOG_VAR_MIN) * (1 - 1e-9)).all()
        assert (d <= math.exp(0.5 * LOG_VAR_MAX) * (1 + 1e-9)).all()
        cov = covariance(out)
        assert torch.allclose(cov, cov.transpose(-1, -2))
        eig = torch.linalg.eigvalsh(cov)
        if scale == 1.0:
            assert (eig > 0).all()
            assert torch.allclose(torch.linalg.cholesky(cov), chol, atol=1e-9)  # L is its factor
        else:  # clamped extremes can be numerically singular, never indefinite beyond round-off
            assert (eig > -1e-12 * eig.abs().amax(-1, keepdim=True)).all()
        assert torch.allclose(out["log_var"], torch.log(torch.diagonal(cov, dim1=-2, dim2=-1)), atol=1e-9)


def test_diag_head_clamps_log_variance():
    head = VelocityHead(8)
    out = head(torch.randn(256, 8) * 1e4)
    assert out["log_var"].min() >= LOG_VAR_MIN and out["log_var"].max() <= LOG_VAR_MAX
    assert math.isclose(LOG_VAR_MIN, 2 * math.log(1e-3))  # TLIO's log sigma >= log 1e-3
    cov = covariance(out)
    assert torch.allclose(torch.diagonal(cov, dim1=-2, dim2=-1), out["log_var"].exp())


# ---------------------------------------------------------------------------------- losses


def test_diag_nll_matches_torch_normal():
    v, lv, y = torch.randn(3, 32, 3, dtype=torch.float64)
    ref = -torch.distributions.Normal(v, torch.exp(0.5 * lv)).log_prob(y).mean() - 0.5 * math.log(2 * math.pi)
    assert torch.allclose(gaussian_nll_diag(v, lv, y), ref, atol=1e-12)


def test_full_nll_matches_torch_multivariate_normal():
    b = 32
    head = VelocityHead(5, cov="full").double()
    out = head(torch.randn(b, 5, dtype=torch.float64) * 3)
    y = torch.randn(b, 3, dtype=torch.float64)
    mvn = torch.distributions.MultivariateNormal(out["v_mean"], scale_tril=out["chol"])
    ref = (-mvn.log_prob(y) / 3).mean() - 0.5 * math.log(2 * math.pi)
    assert torch.allclose(gaussian_nll_full(out["v_mean"], out["chol"], y), ref, atol=1e-12)
    assert torch.allclose(nll_loss(out, y), ref, atol=1e-12)
    # zero off-diagonals: the full NLL is the diagonal NLL
    sig = torch.rand(b, 3, dtype=torch.float64) + 0.1
    diag = gaussian_nll_diag(out["v_mean"], torch.log(sig**2), y)
    assert torch.allclose(gaussian_nll_full(out["v_mean"], torch.diag_embed(sig), y), diag, atol=1e-12)


def test_loss_schedule_switches_from_mse_to_nll():
    head = VelocityHead(4)
    feat, y = torch.randn(16, 4), torch.randn(16, 3)
    out = head(feat)
    early = loss_for_epoch(out, y, epoch=9, switch_epoch=10)
    assert torch.allclose(early, mse_loss(out, y))
    early.backward()
    assert head.cov.weight.grad is None and head.mean.weight.grad is not None  # covariance not trained
    head.zero_grad(set_to_none=True)
    out = head(feat)
    late = loss_for_epoch(out, y, epoch=10, switch_epoch=10)
    assert torch.allclose(late, nll_loss(out, y))
    late.backward()
    assert head.cov.weight.grad is not None and head.cov.weight.grad.abs().sum() > 0
    head.zero_grad(set_to_none=True)
    out = head(feat)
    detached = loss_for_epoch(out, y, epoch=0, warmup="detached_nll")
    assert torch.allclose(detached, nll_loss(out, y))
    detached.backward()
    assert head.cov.weight.grad is None and head.mean.weight.grad is not None
    assert torch.allclose(loss_for_epoch(out, y, epoch=0, switch_epoch=None), nll_loss(out, y))
    with pytest.raises(LioError, match="warmup"):
        loss_for_epoch(out, y, epoch=0, warmup="nope")
    with pytest.raises(LioError, match="target"):
        mse_loss(out, y[:, :2])


# ------------------------------------------------------------------------------ TorchScript


def test_torchscript_trace_matches_eager():
    model = IONext().eval()
    x = torch.randn(2, 6, 200)
    with torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")
        ref = model(x)
        traced = torch.jit.trace(model, x, strict=False)
        out = traced(x)
        assert _max_diff(out, ref) < 1e-5
        # The traced fast path bakes groups = B*C (trace with the batch size you run); the
        # reference path traces batch-agnostic, and scripting keeps both paths general.
        tiny = IONext(IONextConfig(**TINY)).eval()
        ref_traced = torch.jit.trace(copy.deepcopy(tiny).set_fused(False), x, strict=False)
        x5 = torch.randn(5, 6, 200)
        assert _max_diff(ref_traced(x5), tiny(x5)) < 1e-5


def test_torchscript_script_is_batch_agnostic():
    model = build_model("ionext", **TINY, cov="full").eval()
    scripted = torch.jit.script(model)
    for batch in (1, 3):
        x = torch.randn(batch, 6, 200)
        with torch.no_grad():
            assert _max_diff(scripted(x), model(x)) < 1e-5
    resnet = torch.jit.script(ResNetTLIO(ResNetTLIOConfig(widths=(8, 16, 16, 32), fc_dim=16)).eval())
    assert resnet(torch.randn(2, 6, 200))["v_mean"].shape == (2, 3)


# -------------------------------------------------------------------------------- training


def test_small_ionext_overfits_a_fixed_batch():
    model = IONext(IONextConfig(**TINY))
    x, y = torch.randn(16, 6, 200), torch.randn(16, 3)
    opt = torch.optim.Adam(model.parameters(), lr=1e-2)
    first = None
    for _ in range(150):
        opt.zero_grad()
        loss = mse_loss(model(x), y)
        first = loss.item() if first is None else first
        loss.backward()
        opt.step()
    assert first > 0.3
    assert loss.item() < 1e-4


def test_fused_path_trains_under_autocast():
    model = IONext(IONextConfig(**TINY))
    x = torch.randn(4, 6, 200)
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x)
    mse_loss({"v_mean": out["v_mean"].float()}, torch.zeros(4, 3)).backward()
    grad = model.stages[0].blocks[0].adm.dw_weight.grad
    assert grad is not None and grad.dtype == torch.float32 and torch.isfinite(grad).all() and grad.abs().sum() > 0


def test_resnet_tlio_trains_one_step():
    model = ResNetTLIO(ResNetTLIOConfig(cov="full"))
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x, y = torch.randn(8, 6, 200), torch.randn(8, 3)
    before = nll_loss(model.eval()(x), y).item()
    model.train()
    for _ in range(5):
        opt.zero_grad()
        loss_for_epoch(model(x), y, epoch=20).backward()
        opt.step()
    assert math.isfinite(before) and math.isfinite(nll_loss(model.eval()(x), y).item())


# -------------------------------------------------------------------------------- registry


def test_registry_lists_models_with_params_and_macs():
    infos = {i.name: i for i in list_models()}
    assert {"ionext", "ionext_no_agu", "ionext_no_adm", "ionext_no_adm_no_agu", "resnet_tlio"} <= set(infos)
    assert infos["ionext"].parameters == count_parameters(build_model("ionext"))
    assert 35e6 < infos["ionext"].macs_per_window < 36.5e6  # the card's 35.6 M at T = 200
    assert infos["resnet_tlio"].parameters == 4_636_934
    assert all(i.macs_per_window > 0 and i.window == 200 and i.description for i in infos.values())


def test_registry_errors_name_the_key():
    with pytest.raises(LioError, match="no_such_model"):
        build_model("no_such_model")
    with pytest.raises(LioError, match="kernel_size"):
        build_model("ionext", kernel_size=3)
    with pytest.raises(LioError, match="fc_dim"):
        build_model("ionext", fc_dim=3)  # a resnet option is not an IONext option
    with pytest.raises(LioError, match="depths"):
        build_model("ionext", depths=3)
    with pytest.raises(LioError, match="adm"):
        build_model("ionext", adm="attention")
    with pytest.raises(LioError, match="already registered"):
        register_model("ionext", IONext, IONextConfig())
    model = build_model("ionext", widths=[16, 32, 64, 128], depths=[1, 1, 1, 1], fused=False)
    assert model.config.widths == (16, 32, 64, 128) and model.fused is False


def test_network_never_imports_filter():
    import pathlib
    import re

    root = pathlib.Path(__file__).resolve().parents[1] / "network"
    pattern = re.compile(r"^\s*(from|import)\s+filter\b", re.M)
    for path in root.rglob("*.py"):
        assert not pattern.search(path.read_text()), path
