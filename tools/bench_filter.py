#!/usr/bin/env python
"""Benchmark the EKF: speed as a multiple of real time on a simulated sequence (default 10 min,
phone-grade IMU at 200 Hz, updates at 20 Hz). Prints one JSON object. Benchmarks the checkout it is
run from (the working directory goes first on ``sys.path``).

Modes (medians over ``--repeats`` runs, after one untimed warm-up run of each mode on a short
sequence, so that first-call costs such as loading the compiled kernels are not counted; wall clock
and process CPU time, since the machine may be shared: ``load_avg_1min`` and
``calibration_us_per_tiny_numpy_op`` (0.3 us on an idle 2-core development VM) are reported
alongside):

* ``propagation_only``   no source: strapdown preintegration + covariance + clones (speed check
  off: dead reckoning with a phone IMU reaches 50 m/s within a minute)
* ``open_loop_oracle``   oracle measurements requested in one batch before the run (goal: 1000x)
* ``open_loop_oracle_scale_states`` the same with the scale-factor states (21 evolving states)

* ``closed_loop_oracle`` closed loop, one source call per update, ``needs_imu = False``. The stock
  :class:`filter.sources.OracleSource` re-interpolates (slerp) the whole ground truth on every call
  (``oracle_source_ms_per_call``, measured separately), which would dominate; this mode therefore
  uses a subclass that looks the same values up on the IMU grid (identical numbers and noise).
* ``closed_loop_imu_windows`` closed loop with a source that needs the 6x200 network-frame windows
  (built from the filter's clones and biases by :func:`filter.ekf.build_closed_loop_windows`,
  ``closed_loop_batch`` = 20 updates per call) and answers instantly from precomputed oracle values:
  the difference to ``closed_loop_oracle`` is the window-building cost (``window_build_us``).
* ``closed_loop_<network>`` closed loop with the network in the loop (``closed_loop_batch`` windows
  per call, default 20) on torch, ``closed_loop_<network>_onnx`` the same on ONNX Runtime and
  ``closed_loop_<network>_onnx_int8`` on its int8 graph (calibrated on another simulated walk), interleaved
  (medians over ``--repeats``; ``network_runtimes`` side by side, goal 40x for IONext; the network on
  ``--network-threads`` threads, default 1), and
  ``..._unbatched`` with one call per update (TLIO; each window built alone by
  :func:`filter.ekf.build_closed_loop_windows`) against the batched run on the same sequence

Measurement sources are constructed before the clock starts (the oracle's slerp over the whole
ground truth is not the filter's work); their calls are timed.

``--compare-with PATH`` runs the same benchmark (this script, same arguments) in this checkout and
in the checkout at ``PATH``, as subprocesses with that working directory, alternating the two for
each of the ``--repeats`` runs so that both see the same machine load, and prints both sets of
real-time factors and their ratios (this / other) in one JSON object.

    python tools/bench_filter.py [--duration 600] [--repeats 3] [--seed 0] [--compare-with ../baseline]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, os.getcwd())  # the checkout under test, not the installed one


def _timed(fn, repeats: int, setup=lambda: None):
    """Medians of wall and CPU time of ``fn(setup())`` over ``repeats`` (``setup`` untimed)."""
    walls, cpus, out = [], [], None
    for _ in range(repeats):
        arg = setup()
        w0, c0 = time.perf_counter(), time.process_time()
        out = fn(arg)
        cpus.append(time.process_time() - c0)
        walls.append(time.perf_counter() - w0)
    return statistics.median(walls), statistics.median(cpus), out


def _git_head(path: str) -> str:
    out = subprocess.run(
        ["git", "-C", path, "log", "-1", "--format=%h %s"], capture_output=True, text=True, check=False
    )
    return out.stdout.strip()[:100]


def _compare(args) -> dict:
    """This benchmark in this checkout and in ``args.compare_with``, one subprocess per repeat and tree,
    alternating; per mode the medians of wall and CPU time and the real-time factors' ratios."""
    trees = {"this": os.getcwd(), "other": os.path.abspath(args.compare_with)}
    argv, skip = [], False
    for a in sys.argv[1:]:  # same arguments, one repeat per child
        if skip:
            skip = False
        elif a in ("--compare-with", "--repeats"):
            skip = True
        elif not a.startswith(("--compare-with=", "--repeats=")):
            argv.append(a)
    runs: dict[str, list[dict]] = {name: [] for name in trees}
    for r in range(args.repeats):
        for name in ("this", "other") if r % 2 == 0 else ("other", "this"):
            env = {**os.environ, "PYTHONPATH": trees[name]}
            proc = subprocess.run(
                [sys.executable, os.path.abspath(__file__), *argv, "--repeats", "1"],
                cwd=trees[name],
                env=env,
                capture_output=True,
                text=True,
                check=False,
            )
            if proc.returncode != 0:
                raise SystemExit(f"benchmark failed in {trees[name]}:\n{proc.stderr[-3000:]}")
            runs[name].append(json.loads(proc.stdout))
    first = runs["this"][0]
    modes = [k for k, v in first.items() if isinstance(v, dict) and "wall_s" in v and k in runs["other"][0]]
    out: dict = {
        "trees": {n: {"path": p, "head": _git_head(p)} for n, p in trees.items()},
        "repeats": args.repeats,
        "sequence": first["sequence"],
        "load_avg_1min": [r["load_avg_1min"] for n in trees for r in runs[n]],
        "calibration_us_per_tiny_numpy_op": {
            n: [r["calibration_us_per_tiny_numpy_op"] for r in runs[n]] for n in trees
        },
        "goal_realtime_factor": first["goal_realtime_factor"],
        "modes": {},
    }
    for m in modes:
        entry: dict = {}
        for n in trees:
            span = runs[n][0][m].get("sequence_s") or first["sequence"]["duration_s"]
            wall = statistics.median(r[m]["wall_s"] for r in runs[n])
            cpus = [r[m]["cpu_s"] for r in runs[n] if "cpu_s" in r[m]]
            entry[n] = {
                "status": runs[n][0][m]["status"],
                "wall_s": round(wall, 4),
                "realtime_factor": round(span / wall, 1),
            }
            if cpus:
                entry[n]["cpu_s"] = round(statistics.median(cpus), 4)
                entry[n]["realtime_factor_cpu"] = round(span / statistics.median(cpus), 1)
        entry["ratio_this_over_other"] = {
            k: round(entry["this"][k] / entry["other"][k], 2)
            for k in ("realtime_factor", "realtime_factor_cpu")
            if k in entry["other"]
        }
        out["modes"][m] = entry
    return out


def _network_predictors(args, n_win: int, rate: float) -> dict:
    """``runtime -> LoadedNet`` for ``--network`` (a file, or a registered model with random weights: speed
    only) on each of ``--runtimes``, on ``--network-threads`` threads (torch, and the ONNX Runtime session)."""

    import torch
    from bench_models import sim_windows

    from lio.inference import LoadedNet, load_velocity_net
    from network.export import onnx_bytes, onnx_form, quantize_onnx
    from network.model_files import VelocityNet, metadata, onnx_session
    from network.registry import build_model

    runtimes = [r.strip() for r in args.runtimes.split(",") if r.strip()]
    if Path(args.network).is_file():
        if "onnx_int8" in runtimes:
            raise SystemExit("--runtimes onnx_int8 takes a registered model's name (a file: lio export --quantize)")
        return {rt: load_velocity_net(args.network, runtime=rt) for rt in runtimes}
    model = build_model(args.network).eval()
    torch.set_num_threads(args.network_threads)
    meta = {"window_samples": n_win, "imu_rate_hz": rate}
    nets = {}
    for rt in runtimes:
        if rt == "torch":
            net = VelocityNet(model).eval()

            def predict(imu, net=net):
                with torch.inference_mode():
                    v, c = net(torch.from_numpy(np.ascontiguousarray(imu, dtype=np.float32)))
                return v.double().numpy(), c.double().numpy()

        else:
            cfg = {"model": {"name": args.network, "options": {}}}
            graph = onnx_bytes(onnx_form(model), {**metadata(cfg, model), **meta})
            if rt == "onnx_int8":  # calibrated on another walk than the one the filter runs on
                graph = quantize_onnx(graph, sim_windows(args.seed + 2, 60.0, n_win))
            session, _ = onnx_session(graph, threads=args.network_threads)

            def predict(imu, session=session):
                v, c = session.run(None, {"imu": np.ascontiguousarray(imu, dtype=np.float32)})
                return v.astype(np.float64), c.astype(np.float64)

        nets[rt] = LoadedNet(predict, meta, Path(args.network))
    return nets


def _network_modes(args, cfg, n_win: int, rate: float) -> dict:
    """Closed loop with the network in the loop on each runtime, interleaved over ``--repeats`` (medians), and
    with one call per update (torch) for the batching speed-up."""
    from dataclasses import replace

    from filter.ekf import run_ekf
    from lio.data.simulator import simulate_sequence
    from lio.inference import NetworkSource

    nets = _network_predictors(args, n_win, rate)

    def net_run(seq_n, net, batch):
        source = NetworkSource(net)
        t0, c0 = time.perf_counter(), time.process_time()
        res_n = run_ekf(seq_n, source, replace(cfg, closed_loop_batch=batch))
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        n_u = int(res_n.counters["updates"])
        return {
            "status": str(res_n.status),
            "sequence_s": round(seq_n.duration_s, 1),
            "closed_loop_batch": batch,
            "wall_s": wall,
            "cpu_s": cpu,
            "network_calls": source.calls,
            "updates": n_u,
        }

    def summary(runs: list[dict]) -> dict:
        out = dict(runs[0])
        span = out["sequence_s"]
        wall, cpu = statistics.median(r["wall_s"] for r in runs), statistics.median(r["cpu_s"] for r in runs)
        out.update(
            wall_s=round(wall, 3),
            cpu_s=round(cpu, 3),
            realtime_factor=round(span / wall, 1),
            realtime_factor_cpu=round(span / cpu, 1),
            ms_per_update=round(wall / max(out["updates"], 1) * 1e3, 2),
            repeats=len(runs),
        )
        return out

    if args.warmup_duration:
        warm = simulate_sequence("warmup_net", max(args.warmup_duration, 2 * cfg.window_s), seed=args.seed + 1)
        for net in nets.values():
            net_run(warm, net, cfg.closed_loop_batch)
    seq_n = simulate_sequence("bench_net", args.network_duration, seed=args.seed + 1, imu_grade=args.grade)
    runs: dict[str, list[dict]] = {rt: [] for rt in nets}
    for r in range(args.repeats):  # interleaved: each runtime sees the same machine load
        for rt in list(nets) if r % 2 == 0 else list(nets)[::-1]:
            runs[rt].append(net_run(seq_n, nets[rt], cfg.closed_loop_batch))
    name = Path(args.network).stem
    results: dict = {}
    for rt in nets:
        results[f"closed_loop_{name}" + ("" if rt == "torch" else f"_{rt}")] = {"runtime": rt, **summary(runs[rt])}
    if len(nets) > 1:
        rtf = {rt: results[f"closed_loop_{name}" + ("" if rt == "torch" else f"_{rt}")] for rt in nets}
        results["network_runtimes"] = {
            "realtime_factor": {rt: e["realtime_factor"] for rt, e in rtf.items()},
            "realtime_factor_cpu": {rt: e["realtime_factor_cpu"] for rt, e in rtf.items()},
            "goal_realtime_factor": 40,
            "network_threads": args.network_threads,
        }
    if args.unbatched_duration > 0 and "torch" in nets:  # TLIO's one call per update, for the ratio
        seq_u = simulate_sequence("bench_net", args.unbatched_duration, seed=args.seed + 1, imu_grade=args.grade)
        unbatched = summary([net_run(seq_u, nets["torch"], 1)])
        results[f"closed_loop_{name}_unbatched"] = unbatched
        batched = summary([net_run(seq_u, nets["torch"], cfg.closed_loop_batch)])
        results["network_batching_speedup"] = round(batched["realtime_factor"] / unbatched["realtime_factor"], 2)
    return results


def _parse_args() -> argparse.Namespace:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="simulated sequence length [s]")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--grade", default="phone")
    ap.add_argument("--sigma", type=float, default=0.1, help="oracle noise [m/s]")
    ap.add_argument(
        "--network",
        default="ionext",
        help="closed loop with this registered model in the loop "
        "(random weights: speed only) or a checkpoint/exported file; 'none' to skip",
    )
    ap.add_argument(
        "--network-duration",
        type=float,
        default=600.0,
        help="length of the (separate) simulated sequence for the network-in-the-loop run [s]",
    )
    ap.add_argument(
        "--unbatched-duration",
        type=float,
        default=60.0,
        help="also run the network in the loop with one call per update (closed_loop_batch=1) "
        "on this long a sequence [s], for the batching speed-up; 0 to skip",
    )
    ap.add_argument(
        "--compare-with",
        metavar="PATH",
        default=None,
        help="also benchmark the checkout at PATH, alternating runs, and report the ratios",
    )
    ap.add_argument(
        "--runtimes",
        default="torch,onnx,onnx_int8",
        help="the network in the loop on these runtimes (torch, onnx, onnx_int8: lio export --quantize int8 "
        "calibrated on a simulated walk), interleaved, medians over --repeats",
    )
    ap.add_argument(
        "--network-threads",
        type=int,
        default=1,
        help="threads of the network in the loop (torch and the ONNX Runtime session) [default: 1]",
    )
    ap.add_argument(
        "--warmup-duration",
        type=float,
        default=10.0,
        help="length of the untimed warm-up sequence run once in each mode [s]; 0 to skip",
    )
    return ap.parse_args()


def _grid_oracle_class():
    """:class:`filter.sources.OracleSource` with the ground truth looked up on the IMU grid (requests lie on it)."""
    from filter.sources import OracleSource
    from lio.geometry import Rotation, rot_z, yaw_rad

    class GridOracle(OracleSource):
        def __init__(self, *a, imu_rate_hz: float, **k):
            super().__init__(*a, **k)
            self._rate = imu_rate_hz
            self._yaw = yaw_rad(Rotation.from_quat(self.q_gt_wb_xyzw).as_matrix())

        def mean_velocity(self, t_i_s, t_j_s):
            ti, tj = np.atleast_1d(t_i_s), np.atleast_1d(t_j_s)
            ki, kj = np.rint(ti * self._rate).astype(int), np.rint(tj * self._rate).astype(int)
            dp = self.p_gt_w_m[kj] - self.p_gt_w_m[ki]
            return np.einsum("bji,bj->bi", rot_z(self._yaw[ki]), dp) / (tj - ti)[:, None]

    return GridOracle


class _InstantWindowSource:
    """Needs IMU windows; answers instantly with precomputed oracle values ``Z[k], C[k]`` of update ``k``."""

    needs_imu = True

    def __init__(self, Z: np.ndarray, C: np.ndarray, rate: float, stride: int, n_win: int):
        self.Z, self.C, self.rate, self.stride, self.n_win = Z, C, rate, stride, n_win
        self.calls = 0

    def __call__(self, t_i, t_j, imu_n):
        assert imu_n is not None and imu_n.shape == (len(t_i), 6, self.n_win)
        self.calls += 1
        k = np.rint(np.asarray(t_i) * self.rate / self.stride).astype(int)
        return self.Z[k], self.C[k]


def _update_times(seq, cfg) -> tuple[np.ndarray, int, int]:
    """Start times [s] of the update windows on the IMU grid, samples per window, samples between updates."""
    rate = seq.imu_rate_hz
    n_win = int(round(cfg.window_s * rate))
    stride = int(round(rate / cfg.update_rate_hz))
    return seq.imu.t_s[: len(seq.imu.t_s) - n_win : stride], n_win, stride


def _mode_entry(seq, res, wall: float, cpu: float) -> dict:
    """One mode's JSON entry: real-time factors of wall and CPU time, update counts, final position error."""
    span = float(res.t_s[-1] - res.t_s[0])
    entry = {
        "status": str(res.status),
        "sequence_s": round(span, 3),
        "wall_s": round(wall, 4),
        "cpu_s": round(cpu, 4),
        "realtime_factor": round(span / wall, 1),
        "realtime_factor_cpu": round(span / cpu, 1),
        "us_per_imu_sample": round(wall / len(seq.imu.t_s) * 1e6, 2),
        "updates": int(res.counters["updates"]),
        "accepted": int(res.counters["accepted"]),
    }
    if res.counters["updates"]:
        e = res.p_w_m[-1] - seq.gt.p_w_m[int(round(res.t_s[-1] * seq.imu_rate_hz))]
        entry["final_position_error_m"] = round(float(np.linalg.norm(e)), 3)
    return entry


def _filter_modes(args, seq, cfg) -> dict:
    """The modes without a network: propagation only, open- and closed-loop oracle, closed loop with IMU
    windows, and the window-building cost from their CPU times."""
    from filter.ekf import EkfConfig, run_ekf
    from filter.sources import OracleSource
    from lio.data.simulator import simulate_sequence

    rate = seq.imu_rate_hz
    t_req, n_win, stride = _update_times(seq, cfg)
    GridOracle = _grid_oracle_class()
    gt = seq.gt
    pre = GridOracle(gt.t_s, gt.p_w_m, gt.q_wb_xyzw, args.sigma, seed=1, imu_rate_hz=rate)
    Z, C = pre(t_req, t_req + cfg.window_s)
    results: dict = {}
    warm = simulate_sequence("warmup", args.warmup_duration, args.seed, args.grade) if args.warmup_duration else None

    def record(name, fn, source=lambda s: None):
        """Time ``fn(seq, source(seq))``; the measurement source is built before the clock starts."""
        if warm is not None:
            fn(warm, source(warm))
        wall, cpu, res = _timed(lambda src: fn(seq, src), args.repeats, lambda: source(seq))
        results[name] = _mode_entry(seq, res, wall, cpu)
        return cpu

    # pure dead reckoning of a phone IMU exceeds any speed check within a minute: disable it here
    def oracle(s):
        return OracleSource(s.gt.t_s, s.gt.p_w_m, s.gt.q_wb_xyzw, args.sigma, seed=1)

    def grid_oracle(s):
        return GridOracle(s.gt.t_s, s.gt.p_w_m, s.gt.q_wb_xyzw, args.sigma, seed=1, imu_rate_hz=rate)

    record("propagation_only", lambda s, src: run_ekf(s, None, EkfConfig(max_speed_m_s=1e9)))
    record("open_loop_oracle", lambda s, src: run_ekf(s, src, EkfConfig(meas_cov_scale=1.0, loop="open")), oracle)
    if hasattr(EkfConfig(), "scale_states"):  # absent in a --compare-with checkout older than the option
        scaled = EkfConfig(meas_cov_scale=1.0, loop="open", scale_states=True)
        record("open_loop_oracle_scale_states", lambda s, src: run_ekf(s, src, scaled), oracle)
    w_c = record("closed_loop_oracle", lambda s, src: run_ekf(s, src, cfg), grid_oracle)

    def windows(s):
        return _InstantWindowSource(Z, C, rate, stride, n_win)

    w_d = record("closed_loop_imu_windows", lambda s, src: run_ekf(s, src, cfg), windows)
    n_upd = results["closed_loop_imu_windows"]["updates"]
    results["window_build_us"] = round((w_d - w_c) / max(n_upd, 1) * 1e6, 1)  # from CPU times
    return results


def _oracle_source_ms_per_call(seq, cfg, sigma: float, k: int = 20) -> float:
    """Milliseconds per call of the stock :class:`filter.sources.OracleSource` (one window per call)."""
    from filter.sources import OracleSource

    gt = seq.gt
    t_req = _update_times(seq, cfg)[0]
    stock = OracleSource(gt.t_s, gt.p_w_m, gt.q_wb_xyzw, sigma, seed=1)
    t0 = time.perf_counter()
    for t in t_req[:k]:
        stock(np.array([t]), np.array([t + cfg.window_s]))
    return round((time.perf_counter() - t0) / k * 1e3, 2)


def _tiny_numpy_op_us() -> float:
    """Machine-speed calibration: CPU microseconds of one tiny numpy operation (the filter is overhead-bound)."""
    a = np.ones(3)
    c0 = time.process_time()
    for _ in range(200000):
        a + a
    return (time.process_time() - c0) / 200000 * 1e6


def main() -> None:
    args = _parse_args()
    if args.compare_with:
        print(json.dumps(_compare(args), indent=2))
        return

    from filter.ekf import EkfConfig
    from lio.data.simulator import simulate_sequence

    seq = simulate_sequence("bench", args.duration, args.seed, args.grade)
    rate = seq.imu_rate_hz
    cfg = EkfConfig(meas_cov_scale=1.0)
    results = _filter_modes(args, seq, cfg)
    if args.network != "none":
        results.update(_network_modes(args, cfg, int(round(cfg.window_s * rate)), rate))
    results["oracle_source_ms_per_call"] = _oracle_source_ms_per_call(seq, cfg, args.sigma)
    calib = _tiny_numpy_op_us()
    out = {
        "sequence": {
            "duration_s": args.duration,
            "imu_rate_hz": rate,
            "imu_samples": len(seq.imu.t_s),
            "seed": args.seed,
            "grade": args.grade,
            "update_rate_hz": cfg.update_rate_hz,
        },
        "repeats": args.repeats,
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "cpu_count": os.cpu_count(),
        "calibration_us_per_tiny_numpy_op": round(calib, 3),
        "goal_realtime_factor": {"without_network": 200, "open_loop_oracle": 1000, "with_network": 20},
        **results,
    }
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
