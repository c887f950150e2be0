#!/usr/bin/env python
"""Benchmark the factor-graph smoother on simulated walks: speed, scaling with length, memory.

Prints one JSON object; the measurements come from the oracle (ground-truth mean velocity + white
noise of ``--sigma``). The machine is shared: compare numbers measured in one run, not across runs.

Modes (default): for each mode (batch LM, fixed-lag iSAM2) the wall time of a whole
``run_smoother`` call (IMU preparation, source query, graph build, optimisation) is the median of
``--repeats`` runs; ``x_real_time`` = sequence duration / that time. Also reported: factors,
variables, iterations, the build / optimise split and the accuracy (ATE) next to integrating the
oracle velocities alone (the network-only protocol, 1 s windows every 1 s, true yaw).

``--scale``: the batch smoother on one simulated walk per duration in ``--durations`` (default 5 min,
30 min, 2 h), each in its own process: the median wall time, seconds per recorded minute and its
ratio to the first duration's, the peak RSS of the process (simulation included) and the RSS after
simulating, the number of chunks and the ATE. ``--full`` adds the single graph
(``batch_chunk_after_s: 0``) on every duration that is chunked: its time and ATE next to the chunks';
``--exact`` the exact forward-backward chunks (``batch_chunk_lookahead_s: 0``) likewise.

    python tools/bench_smoother.py                      # 10 min, both modes, 3 repeats
    python tools/bench_smoother.py --duration 120 --modes batch --repeats 1
    python tools/bench_smoother.py --scale              # 300, 1800, 7200 s, 3 repeats
    python tools/bench_smoother.py --scale --durations 300,900 --repeats 1 --full
    python tools/bench_smoother.py --scale --durations 300,1800 --repeats 1 --exact --full
"""

from __future__ import annotations

import argparse
import json
import resource
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np


def _oracle_only_ate(seq, sigma: float, seed: int) -> float:
    from filter.sources import OracleSource
    from lio.metrics import score_trajectory
    from lio.network_only import source_only_trajectory

    tr = source_only_trajectory(seq, OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma, seed=seed))
    return score_trajectory(tr.t_s, tr.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]


def _rss_mb() -> float:
    """The current resident set size (Linux), MB."""
    pages = int(Path("/proc/self/statm").read_text().split()[1])
    return pages * resource.getpagesize() / 2**20


def _timed_runs(seq, cfg, mode: str, sigma: float, repeats: int):
    """``repeats`` runs, each with a fresh oracle (its noise is drawn as it is called): walls and last result."""
    from filter.smoother import run_smoother
    from filter.sources import OracleSource

    walls, res = [], None
    for _ in range(repeats):
        src = OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma, seed=0)
        t0 = time.perf_counter()
        res = run_smoother(seq, src, cfg, mode=mode)
        walls.append(time.perf_counter() - t0)
    return walls, res


def _ate(res, seq) -> float | None:
    from lio.metrics import score_trajectory

    return score_trajectory(res.t_s, res.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"] if res.ok else None


def _modes(args) -> dict:
    from filter.smoother import SmootherConfig
    from lio.data.simulator import simulate_sequence
    from lio.metrics import score_trajectory

    seq = simulate_sequence("bench", args.duration, args.seed, args.imu_grade)
    cfg = SmootherConfig(keyframe_dt_s=args.keyframe_dt, lag_s=args.lag)
    out: dict = {
        "duration_s": seq.duration_s,
        "imu_grade": args.imu_grade,
        "oracle_sigma_m_s": args.sigma,
        "keyframe_dt_s": cfg.keyframe_dt_s,
        "meas_rate_hz": cfg.meas_rate_hz,
        "lag_s": cfg.lag_s,
        "repeats": args.repeats,
        "ate_oracle_only_m": _oracle_only_ate(seq, args.sigma, 0),
        "modes": {},
    }
    for mode in [m.strip() for m in args.modes.split(",") if m.strip()]:
        walls, res = _timed_runs(seq, cfg, mode, args.sigma, args.repeats)
        wall = statistics.median(walls)
        entry = {
            "status": str(res.status),
            "wall_s_median": wall,
            "wall_s_all": walls,
            "x_real_time": seq.duration_s / wall,
            "timings_s_last": res.timings_s,
            "keyframes": res.counters["keyframes"],
            "factors": res.counters["factors"],
            "variables": res.counters["variables"],
            "net_factors": res.counters["net_factors"],
            "imu_factors": res.counters["imu_factors"],
            "iterations": res.iterations,
            "final_error": res.final_error,
            "ate_m": _ate(res, seq),
        }
        if res.ok and res.p_lagged_w_m is not None:
            lagged = score_trajectory(res.t_s, res.p_lagged_w_m, seq.gt.t_s, seq.gt.p_w_m)
            entry["ate_lagged_m"] = lagged["ate_m"]
        out["modes"][mode] = entry
    return out


def _one_duration(args) -> dict:
    """One duration of ``--scale`` (run in its own process for its peak RSS)."""
    from filter.smoother import SmootherConfig
    from lio.data.simulator import simulate_sequence

    seq = simulate_sequence("bench", args.duration, args.seed, args.imu_grade)
    rss_sim = _rss_mb()
    cfg = SmootherConfig(keyframe_dt_s=args.keyframe_dt)
    walls, res = _timed_runs(seq, cfg, "batch", args.sigma, args.repeats)
    wall = statistics.median(walls)
    out = {
        "duration_s": seq.duration_s,
        "status": str(res.status),
        "batch_chunks": res.counters["batch_chunks"],
        "init_chunked": res.counters["init_chunked"],
        "wall_s_median": wall,
        "wall_s_all": walls,
        "s_per_recorded_min": wall / (seq.duration_s / 60.0),
        "timings_s_last": res.timings_s,
        "iterations": res.iterations,
        "final_error": res.final_error,
        "ate_m": _ate(res, seq),
        "rss_after_simulation_mb": rss_sim,
        "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
    }
    if args.exact and res.counters["batch_chunks"] > 1:
        exact_cfg = SmootherConfig(keyframe_dt_s=args.keyframe_dt, batch_chunk_lookahead_s=0.0)
        ewalls, eres = _timed_runs(seq, exact_cfg, "batch", args.sigma, args.repeats)
        out["exact"] = {
            "status": str(eres.status),
            "wall_s_median": statistics.median(ewalls),
            "s_per_recorded_min": statistics.median(ewalls) / (seq.duration_s / 60.0),
            "final_error": eres.final_error,
            "ate_m": _ate(eres, seq),
            "max_position_difference_m": float(np.max(np.linalg.norm(eres.p_w_m - res.p_w_m, axis=1))),
        }
    if args.full and res.counters["batch_chunks"] > 1:
        full_cfg = SmootherConfig(keyframe_dt_s=args.keyframe_dt, batch_chunk_after_s=0.0)
        fwalls, fres = _timed_runs(seq, full_cfg, "batch", args.sigma, 1)
        out["full"] = {
            "status": str(fres.status),
            "wall_s": fwalls[0],
            "final_error": fres.final_error,
            "ate_m": _ate(fres, seq),
            "peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "max_position_difference_m": float(np.max(np.linalg.norm(fres.p_w_m - res.p_w_m, axis=1))),
        }
        if out["ate_m"] is not None and out["full"]["ate_m"]:
            out["ate_chunked_over_full"] = out["ate_m"] / out["full"]["ate_m"]
    return out


def _scale(args) -> dict:
    runs = []
    for d in [float(x) for x in args.durations.split(",") if x.strip()]:
        cmd = [sys.executable, __file__, "--one-duration", "--duration", str(d), "--seed", str(args.seed)]
        cmd += ["--imu-grade", args.imu_grade, "--sigma", str(args.sigma), "--repeats", str(args.repeats)]
        cmd += ["--keyframe-dt", str(args.keyframe_dt)] + (["--full"] if args.full else [])
        cmd += ["--exact"] if args.exact else []
        done = subprocess.run(cmd, capture_output=True, text=True)
        if done.returncode != 0:
            sys.exit(f"{d:g} s failed:\n{done.stderr}")
        runs.append(json.loads(done.stdout))
        print(f"{d:g} s: {runs[-1]['wall_s_median']:.1f} s", file=sys.stderr, flush=True)
    base = runs[0]["s_per_recorded_min"]
    for r in runs:
        r["per_min_ratio_to_first"] = r["s_per_recorded_min"] / base
    return {"imu_grade": args.imu_grade, "oracle_sigma_m_s": args.sigma, "repeats": args.repeats, "runs": runs}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=600.0, help="simulated seconds (default 600)")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--imu-grade", default="phone")
    ap.add_argument("--sigma", type=float, default=0.1, help="oracle noise, m/s")
    ap.add_argument("--modes", default="batch,fixed_lag")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--keyframe-dt", type=float, default=0.1)
    ap.add_argument("--lag", type=float, default=5.0)
    ap.add_argument("--scale", action="store_true", help="batch time per recorded minute over --durations")
    ap.add_argument("--durations", default="300,1800,7200", help="--scale: simulated seconds, comma-separated")
    ap.add_argument("--full", action="store_true", help="--scale: also the single graph where chunked")
    ap.add_argument("--exact", action="store_true", help="--scale: also the exact forward-backward chunks")
    ap.add_argument("--one-duration", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one_duration:
        out = _one_duration(args)
    elif args.scale:
        out = _scale(args)
    else:
        out = _modes(args)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
