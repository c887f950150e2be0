#!/usr/bin/env python
"""Benchmark the registered networks side by side: parameters, MACs, latency, training speed.

Prints one JSON object. For each model (default: ionext and resnet_tlio): parameters, MACs
per 1 s window (the registry's count), eager inference latency (``torch.inference_mode``,
eval mode) at batch 1 and at ``--large-batch``, and training throughput (forward + backward +
Adam on random data, train mode). For IONext, the fast path (``fused=True``) against the
three-branch reference (``fused=False``, same weights) at both batch sizes and for training,
and, with ``--script``, the TorchScript (script + freeze) batch-1 latency. ``ionext_runtimes``: the
full-size IONext's latency on one thread at batch 1 and at the EKF's closed-loop batch (20), torch eager
against the ``torch.export`` program (``lio export .pt2``), ONNX Runtime (``lio export .onnx``, the 2-D
form; one-thread session), its int8 graph (``lio export .onnx --quantize int8``, calibrated on windows of a
simulated walk) and ONNX Runtime on the 1-D three-branch graph, interleaved in the same run (goal: at most
4 ms at batch 1), beside the time to read every weight once at the measured one-thread memory bandwidth,
and the int8 graph's ``v_mean`` against torch's on windows of another simulated walk (``--no-runtimes``
skips it).

All timings are medians over ``--repeats`` passes, and every comparison is measured
interleaved in the same run (the machine is shared: compare ratios, not absolute numbers
across runs).

    python tools/bench_models.py                       # ~1 min on an idle 2-core machine
    python tools/bench_models.py --threads 1 --train-batch 128 --repeats 50
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from collections.abc import Callable
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from network.registry import build_model, model_info  # noqa: E402


def _interleaved(
    fns: dict[str, Callable[[], object]], repeats: int, warmup: int = 2, clock: Callable[[], float] = time.perf_counter
) -> dict[str, float]:
    """Median seconds per call of each fn (on ``clock``: wall by default), measured round-robin."""
    for fn in fns.values():
        for _ in range(warmup):
            fn()
    times: dict[str, list[float]] = {k: [] for k in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = clock()
            fn()
            times[name].append(clock() - t0)
    return {k: statistics.median(v) for k, v in times.items()}


def _infer(model: torch.nn.Module, x: torch.Tensor) -> Callable[[], object]:
    def run():
        with torch.inference_mode():
            return model(x)

    return run


def _train_step(model: torch.nn.Module, x: torch.Tensor, y: torch.Tensor) -> Callable[[], object]:
    opt = torch.optim.Adam(model.parameters(), lr=1e-4)

    def run():
        opt.zero_grad(set_to_none=True)
        loss = (model(x)["v_mean"] - y).pow(2).mean()
        loss.backward()
        opt.step()
        return loss

    return run


def _weight_read_floor_ms(model: torch.nn.Module, int8_onnx: bytes | None = None) -> dict:
    """The time one thread needs to read every weight once from memory (the batch-1 floor once the weights
    exceed the last-level cache): parameter bytes over a measured one-thread read bandwidth (sum of 256 MB);
    with ``int8_onnx``, also the bytes of that graph's weights (its initializers) and their floor."""
    import numpy as np

    big = np.ones(2**26, np.float32)
    seconds = min(_timed_once(big.sum) for _ in range(5))
    bandwidth = big.nbytes / seconds
    weight_bytes = sum(p.numel() * p.element_size() for p in model.parameters())
    out = {
        "weights_mb": round(weight_bytes / 1e6, 1),
        "read_bandwidth_gb_s": round(bandwidth / 1e9, 2),
        "floor_ms": round(1e3 * weight_bytes / bandwidth, 2),
    }
    if int8_onnx is not None:
        import onnx
        from onnx import numpy_helper

        int8_bytes = sum(numpy_helper.to_array(t).nbytes for t in onnx.load_from_string(int8_onnx).graph.initializer)
        out.update(int8_weights_mb=round(int8_bytes / 1e6, 1), int8_floor_ms=round(1e3 * int8_bytes / bandwidth, 2))
    return out


def _timed_once(fn: Callable[[], object]) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def sim_windows(seed: int, duration_s: float, window: int, stride: int = 20):
    """Network-frame windows (B, 6, window) float32 of a simulated walk (``lio.data.simulator``), cut by the
    project's window builder (``lio.data.windows``) every ``stride`` samples."""
    import numpy as np

    from lio.data.simulator import simulate_sequence
    from lio.data.windows import network_frame_windows, world_frame_arrays

    arrays = world_frame_arrays(simulate_sequence("bench", duration_s, seed))
    starts = np.arange(0, arrays["imu_w"].shape[0] - window, stride)
    return network_frame_windows(arrays["imu_w"], arrays["yaw"], starts, window)


def _runtimes(
    model: torch.nn.Module, x1: torch.Tensor, repeats: int, closed_loop_batch: int = 20, seed: int = 0
) -> dict:
    """Latency [ms] of ``model`` on one thread at batch 1 and at the EKF's closed-loop batch: torch eager, its
    ``torch.export`` program, ONNX Runtime on the exported 2-D form, on its int8 graph (calibrated on a
    simulated walk) and on the 1-D three-branch graph (the export before the 2-D form), interleaved."""
    import copy

    import numpy as np

    from network.export import onnx_bytes, onnx_form, quantize_onnx
    from network.model_files import VelocityNet, metadata, onnx_session

    torch.set_num_threads(1)
    cfg = {"model": {"name": "ionext", "options": {}}}
    net = VelocityNet(model).eval()
    batch = torch.export.Dim("batch", min=1, max=2**20)
    with torch.no_grad():
        program = torch.export.export(net, (torch.zeros(2, *x1.shape[1:]),), dynamic_shapes=({0: batch},)).module()
    meta = {**metadata(cfg, model), "window_samples": int(x1.shape[-1])}
    fp32 = onnx_bytes(onnx_form(model), meta)
    session, _ = onnx_session(fp32, threads=1)
    int8 = quantize_onnx(fp32, sim_windows(seed, 60.0, meta["window_samples"]))
    session_int8, _ = onnx_session(int8, threads=1)
    session_1d, _ = onnx_session(onnx_bytes(copy.deepcopy(model).set_fused(False), meta), threads=1)
    out: dict = {"threads": 1}
    xb = torch.randn(closed_loop_batch, *x1.shape[1:])
    for label, x, n in (("batch_1", x1, repeats), (f"batch_{closed_loop_batch}", xb, max(5, repeats // 4))):
        x_np = x.numpy()
        fns = {
            "torch_eager": _infer(net, x),
            "torch_export": _infer(program, x),
            "onnxruntime": lambda x_np=x_np: session.run(None, {"imu": x_np}),
            "onnxruntime_int8": lambda x_np=x_np: session_int8.run(None, {"imu": x_np}),
            "onnxruntime_1d_graph": lambda x_np=x_np: session_1d.run(None, {"imu": x_np}),
        }
        lat = _interleaved(fns, n, warmup=3)
        out[f"{label}_ms"] = {k: round(1e3 * v, 3) for k, v in lat.items()}
        out[f"{label}_onnxruntime_speedup_over_torch"] = round(lat["torch_eager"] / lat["onnxruntime"], 2)
        out[f"{label}_onnxruntime_int8_speedup_over_torch"] = round(lat["torch_eager"] / lat["onnxruntime_int8"], 2)
    cpu = _interleaved(
        {
            "torch_eager": _infer(net, x1),
            "onnxruntime": lambda: session.run(None, {"imu": x1.numpy()}),
            "onnxruntime_int8": lambda: session_int8.run(None, {"imu": x1.numpy()}),
        },
        repeats,
        warmup=1,
        clock=time.thread_time,
    )  # one thread: less sensitive to load
    out["batch_1_cpu_ms"] = {k: round(1e3 * v, 3) for k, v in cpu.items()}
    out["goal_ms"] = 4.0
    out["weight_read"] = _weight_read_floor_ms(model, int8)
    with torch.inference_mode():
        v_ref = net(x1)[0].numpy()
    out["onnxruntime_max_abs_diff_m_s"] = float(np.abs(session.run(None, {"imu": x1.numpy()})[0] - v_ref).max())
    x_sim = sim_windows(seed + 1, 30.0, meta["window_samples"])  # not the calibration walk
    with torch.inference_mode():
        v_sim = net(torch.from_numpy(x_sim))[0].numpy()
    dv = session_int8.run(None, {"imu": x_sim})[0] - v_sim
    out["int8_v_mean_vs_torch"] = {
        "windows": len(x_sim),
        "max_abs_diff_m_s": float(np.abs(dv).max()),
        "rel_diff": float(np.linalg.norm(dv) / np.linalg.norm(v_sim)),  # ||v_int8 - v|| / ||v|| over all windows
    }
    return out


def _parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--models", default="ionext,resnet_tlio", help="comma-separated registry names")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--window", type=int, default=200)
    ap.add_argument("--large-batch", type=int, default=512)
    ap.add_argument("--repeats", type=int, default=30, help="timed passes at batch 1")
    ap.add_argument("--large-repeats", type=int, default=5, help="timed passes at the large batch")
    ap.add_argument("--train-batch", type=int, default=64)
    ap.add_argument("--train-steps", type=int, default=5, help="timed training steps (after 2 warm-up)")
    ap.add_argument("--no-reference", action="store_true", help="skip IONext's three-branch reference path")
    ap.add_argument("--script", action="store_true", help="also time IONext as TorchScript (script + freeze)")
    ap.add_argument("--no-runtimes", action="store_true", help="skip IONext on torch.export and ONNX Runtime")
    ap.add_argument("--seed", type=int, default=0)
    return ap.parse_args()


def _model_entry(name: str, lat1: dict, latl: dict, train: dict, args: argparse.Namespace) -> dict:
    """One model's size, latency [ms] and throughput [windows/s] at batch 1 and the large batch, and training step."""
    info = model_info(name)
    return {
        "parameters": info.parameters,
        "macs_per_window": info.macs_per_window,
        "latency_ms": {"batch_1": 1e3 * lat1[name], f"batch_{args.large_batch}": 1e3 * latl[name]},
        "inference_windows_per_s": {
            "batch_1": 1 / lat1[name],
            f"batch_{args.large_batch}": args.large_batch / latl[name],
        },
        "train_step_s": train[name],
        "train_windows_per_s": args.train_batch / train[name],
    }


def _fused_vs_reference(lat1: dict, latl: dict, train: dict, large_batch: int) -> dict:
    """IONext's fused path against its three-branch reference: times and speed-ups (reference / fused)."""
    r = "ionext[reference]"
    return {
        "batch_1": {
            "fused_ms": 1e3 * lat1["ionext"],
            "reference_ms": 1e3 * lat1[r],
            "speedup": lat1[r] / lat1["ionext"],
        },
        f"batch_{large_batch}": {
            "fused_ms": 1e3 * latl["ionext"],
            "reference_ms": 1e3 * latl[r],
            "speedup": latl[r] / latl["ionext"],
        },
        "train_step": {"fused_s": train["ionext"], "reference_s": train[r], "speedup": train[r] / train["ionext"]},
    }


def _torchscript_batch_1_ms(model: torch.nn.Module, x1: torch.Tensor, repeats: int) -> dict:
    """Batch-1 latency [ms] of ``model`` eager and as frozen TorchScript, interleaved."""
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        scripted = torch.jit.freeze(torch.jit.script(model))
    lat = _interleaved({"eager": _infer(model, x1), "script": _infer(scripted, x1)}, repeats)
    return {"eager": 1e3 * lat["eager"], "script_frozen": 1e3 * lat["script"]}


def main() -> None:
    args = _parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(args.seed)
    names = [n.strip() for n in args.models.split(",") if n.strip()]
    x1 = torch.randn(1, 6, args.window)
    xl = torch.randn(args.large_batch, 6, args.window)
    xt = torch.randn(args.train_batch, 6, args.window)
    yt = torch.randn(args.train_batch, 3)

    result: dict = {
        "torch": torch.__version__,
        "threads": args.threads,
        "window": args.window,
        "large_batch": args.large_batch,
        "train_batch": args.train_batch,
        "models": {},
    }
    t_start = time.perf_counter()

    models = {n: build_model(n, window=args.window).eval() for n in names}
    variants: dict[str, torch.nn.Module] = dict(models)
    compare_ref = "ionext" in models and not args.no_reference
    if compare_ref:
        ref = build_model("ionext", window=args.window, fused=False).eval()
        ref.load_state_dict(models["ionext"].state_dict())
        variants["ionext[reference]"] = ref

    lat1 = _interleaved({k: _infer(m, x1) for k, m in variants.items()}, args.repeats)
    latl = _interleaved({k: _infer(m, xl) for k, m in variants.items()}, args.large_repeats, warmup=1)
    for m in variants.values():
        m.train()
    train = _interleaved({k: _train_step(m, xt, yt) for k, m in variants.items()}, args.train_steps)
    for m in variants.values():
        m.eval()

    for n in names:
        result["models"][n] = _model_entry(n, lat1, latl, train, args)
    if compare_ref:
        result["ionext_fused_vs_reference"] = _fused_vs_reference(lat1, latl, train, args.large_batch)
    if args.script and "ionext" in models:
        result["ionext_torchscript_batch_1_ms"] = _torchscript_batch_1_ms(models["ionext"], x1, args.repeats)
    if not args.no_runtimes and "ionext" in models:
        result["ionext_runtimes"] = _runtimes(models["ionext"], x1, args.repeats, seed=args.seed)
        torch.set_num_threads(args.threads)
    result["bench_seconds"] = time.perf_counter() - t_start
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
