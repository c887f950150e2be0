"""``lio demo``: the embedded default, end to end, with no downloads.

Stages that exist today (the learned estimators join as they land):

1. simulate a small pedestrian data set with exact truth (``data/``);
2. round-trip the test sequences through a public format: export to EuRoC/ASL, convert back
   with the ``euroc`` converter, and report the largest difference (``roundtrip/``);
3. cut the training split into 1 s gravity-aligned learning windows and time the loader;
4. score an *oracle* velocity source on the test split: each window's true mean velocity plus
   white noise of 0.1 m/s, integrated as the network-only protocol integrates a network's
   output (a stand-in for the network, clearly labelled), with ATE / RTE / ALE and the
   length-normalised table (``metrics.json``, ``summary.md``, ``trajectory.png``).
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from lio.errors import LioError
from lio.outputs import atomic_output_dir

MARKER = ".lio-demo"
ORACLE_SIGMA_M_S = 0.1


def _check_out(out: Path) -> None:
    """The demo replaces its own earlier output, never a folder it did not write."""
    if out.exists() and any(out.iterdir()) and not (out / MARKER).exists():
        raise LioError("exists and is not an earlier demo output; choose another --out", path=out)


def oracle_trajectory(seq, windows, seq_index: int, sigma_m_s: float, rng: np.random.Generator):
    """Integrate true window mean velocities + N(0, sigma^2) noise, stamped at window centres."""
    from lio.geometry import rot_z
    from lio.trajectory import integrate_velocity

    sel = np.nonzero(windows.seq_index == seq_index)[0]
    b = windows.__getitems__(sel)
    v_n = b["v_mean"].astype(float) + rng.normal(0.0, sigma_m_s, size=b["v_mean"].shape)
    v_w = np.einsum("bij,bj->bi", rot_z(b["yaw0"]), v_n)  # back from the network frame
    half = windows.window_samples // 2
    t_c = seq.imu.t_s[b["start"] + half]
    p0 = np.array([np.interp(t_c[0], seq.gt.t_s, seq.gt.p_w_m[:, k]) for k in range(3)])
    return integrate_velocity(t_c, v_w, p0)


def _plot(path: Path, runs: list[dict]) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    n = len(runs)
    fig, axes = plt.subplots(1, n, figsize=(4.5 * n, 4.5), squeeze=False)
    for ax, r in zip(axes[0], runs):
        ax.plot(r["gt"][:, 0], r["gt"][:, 1], "k-", lw=1.5, label="ground truth")
        ax.plot(r["est"][:, 0], r["est"][:, 1], "-", color="tab:orange", lw=1.0,
                label=f"oracle velocity ({ORACLE_SIGMA_M_S} m/s noise)")
        ax.set_title(f"{r['name']}  ATE {r['metrics']['ate_m']:.2f} m")
        ax.set_xlabel("x [m]")
        ax.set_ylabel("y [m]")
        ax.axis("equal")
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="best", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def run_demo(out: str | Path, seed: int = 0, n_sequences: int = 10, duration_s: float = 90.0,
             log=print) -> dict:
    """Run the demo into ``out`` (atomically: a partial folder is renamed at the end)."""
    from lio.data.converters import convert
    from lio.data.export import export_euroc
    from lio.data.sequence import read_sequence
    from lio.data.simulator import simulate_dataset
    from lio.data.splits import read_splits
    from lio.data.windows import Augmentation, WindowDataset
    from lio.metrics import length_normalised, score_trajectory
    from lio.trajectory import Trajectory, write_tum

    out = Path(out)
    _check_out(out)
    with atomic_output_dir(out, replace_existing=True) as work:
        t_start = time.perf_counter()
        log(f"[1/4] simulating {n_sequences} pedestrian sequences of {duration_s:g} s (seed {seed})")
        data = simulate_dataset(work / "data", n_sequences=n_sequences, duration_s=duration_s, seed=seed)
        splits = read_splits(data)
        test = splits["test"] + splits["val"]

        log("[2/4] round trip: export the test sequences to EuRoC/ASL and convert them back")
        asl = work / "roundtrip" / "asl"
        for name in test:
            export_euroc(read_sequence(data / f"{name}.h5"), asl / name)
        back = convert("euroc", asl, work / "roundtrip" / "converted", progress=True)
        roundtrip = {}
        for name in test:
            a, b = read_sequence(data / f"{name}.h5"), read_sequence(back / f"{name}.h5")
            roundtrip[name] = {
                "imu_max_abs_diff": float(max(np.abs(a.imu.acc_m_s2 - b.imu.acc_m_s2).max(),
                                              np.abs(a.imu.gyro_rad_s - b.imu.gyro_rad_s).max())),
                "gt_p_max_abs_diff_m": float(np.abs(a.gt.p_w_m - b.gt.p_w_m).max()),
            }

        log("[3/4] cutting the training split into 1 s gravity-aligned windows")
        train = WindowDataset.from_split(data, "train", augment=Augmentation())
        t0 = time.perf_counter()
        for i in range(0, min(len(train), 8 * 512), 512):
            train.__getitems__(np.arange(i, min(i + 512, len(train))))
        n_read = min(len(train), 8 * 512)
        windows_per_s = n_read / (time.perf_counter() - t0)

        log(f"[4/4] scoring the oracle velocity source (true mean velocity + {ORACLE_SIGMA_M_S} m/s noise)")
        rng = np.random.default_rng(seed)
        per_seq, plots = [], []
        for name in test:
            seq = read_sequence(data / f"{name}.h5")
            win = WindowDataset([data / f"{name}.h5"])
            traj = oracle_trajectory(seq, win, 0, ORACLE_SIGMA_M_S, rng)
            m = score_trajectory(traj.t_s, traj.p_w_m, seq.gt.t_s, seq.gt.p_w_m)
            gt_self = score_trajectory(seq.gt.t_s, seq.gt.p_w_m, seq.gt.t_s, seq.gt.p_w_m)
            (work / "trajectories").mkdir(exist_ok=True)
            write_tum(work / "trajectories" / f"{name}.oracle.tum", traj)
            write_tum(work / "trajectories" / f"{name}.gt.tum", Trajectory(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw))
            per_seq.append({"sequence": name, **m, "gt_vs_itself_ate_m": gt_self["ate_m"]})
            plots.append({"name": name, "gt": seq.gt.p_w_m, "est": traj.p_w_m, "metrics": m})
        summary = {
            "note": "Estimators (IONext, EKF, smoother) are not built yet; 'oracle' is the true window mean "
                    f"velocity plus N(0, {ORACLE_SIGMA_M_S}^2) m/s noise, integrated like a network's output.",
            "sequences": len(per_seq),
            "methods": {"oracle": length_normalised(per_seq)},
            "per_sequence": per_seq,
            "roundtrip_euroc": roundtrip,
            "train_windows": len(train),
            "train_windows_per_s": round(windows_per_s),
        }
        (work / "metrics.json").write_text(json.dumps(summary, indent=2) + "\n")
        norm = summary["methods"]["oracle"]
        lines = [
            "| method | ATE x100 | RTE x100 | ALE x100 | sequences | length [m] |",
            "|---|---|---|---|---|---|",
            f"| oracle velocity ({ORACLE_SIGMA_M_S} m/s) | {100 * norm['ate_norm']:.2f} | {100 * norm['rte_norm']:.2f} "
            f"| {100 * norm['ale_norm']:.2f} | {norm['sequences']} | {norm['total_length_m']:.1f} |",
        ]
        (work / "summary.md").write_text("\n".join(lines) + "\n")
        _plot(work / "trajectory.png", plots[:3])
        (work / MARKER).write_text("lio demo output\n")
    worst = max(r["imu_max_abs_diff"] for r in roundtrip.values())
    log("")
    log("\n".join(lines))
    log("")
    log(f"round trip through EuRoC/ASL: largest IMU difference {worst:.2e}")
    log(f"loader: {summary['train_windows']} training windows, {summary['train_windows_per_s']} windows/s")
    log(f"done in {time.perf_counter() - t_start:.0f} s. Outputs in {out}/: metrics.json, summary.md, trajectory.png,")
    log("  data/ (canonical .h5 + splits.json), trajectories/*.tum (score any of them: lio metrics EST.tum REF.h5)")
    log("NOTE: the learned estimators (IONext, EKF, smoother) are not part of the demo yet.")
    return summary
