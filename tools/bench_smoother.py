#!/usr/bin/env python
"""Benchmark the factor-graph smoother on a simulated walk: speed as a multiple of real time.

Prints one JSON object. For each mode (batch LM, fixed-lag iSAM2) the wall time of a whole
``run_smoother`` call (IMU preparation, source query, graph build, optimisation) is the median of
``--repeats`` runs; ``x_real_time`` = sequence duration / that time. Also reported: factors,
variables, iterations, the build / optimise split and the accuracy (ATE) next to integrating the
oracle velocities alone (the network-only protocol, 1 s windows every 1 s, true yaw). The
measurements come from the oracle (ground-truth mean velocity + white noise of ``--sigma``).
The machine is shared: compare numbers measured in one run, not across runs.

    python tools/bench_smoother.py                      # 10 min, both modes, 3 repeats
    python tools/bench_smoother.py --duration 120 --modes batch --repeats 1
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np


def _oracle_only_ate(seq, sigma: float, seed: int) -> float:
    from filter.sources import OracleSource
    from lio.geometry import interpolate_rotations, rot_z, yaw_rad
    from lio.metrics import score_trajectory
    from lio.trajectory import integrate_velocity

    src = OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma, seed=seed)
    t_i = np.arange(0.0, seq.duration_s - 1.0 + 1e-9, 1.0)
    z, _ = src(t_i, t_i + 1.0)
    psi = yaw_rad(interpolate_rotations(t_i, seq.gt.t_s, seq.gt.q_wb_xyzw).as_matrix())
    v_w = np.einsum("bij,bj->bi", rot_z(psi), z)
    tr = integrate_velocity(t_i + 1.0, v_w, seq.gt.p_w_m[0], t0_s=0.0, scheme="hold")
    return score_trajectory(tr.t_s, tr.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]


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
    args = ap.parse_args()

    from filter.smoother import SmootherConfig, run_smoother
    from filter.sources import OracleSource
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
        walls, res = [], None
        for _ in range(args.repeats):
            src = OracleSource(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, args.sigma, seed=0)
            t0 = time.perf_counter()
            res = run_smoother(seq, src, cfg, mode=mode)
            walls.append(time.perf_counter() - t0)
        wall = statistics.median(walls)
        entry = {
            "status": res.status,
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
        }
        if res.ok:
            entry["ate_m"] = score_trajectory(res.t_s, res.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]
            if res.p_lagged_w_m is not None:
                entry["ate_lagged_m"] = score_trajectory(res.t_s, res.p_lagged_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]
        out["modes"][mode] = entry
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
