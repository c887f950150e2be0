"""The ``lio`` command line (DESIGN section 5): thin wrappers over the library.

Heavy modules are imported inside each command so that ``lio --help`` stays fast.
Bad input raises :class:`~lio.errors.LioError`; :func:`main` prints it as one line on
stderr and exits with status 2. Any other exception is a bug and keeps its traceback.
"""

from __future__ import annotations

import json
import sys
from enum import Enum
from pathlib import Path
from typing import Optional

import typer

from lio.errors import LioError

app = typer.Typer(
    name="lio",
    help="Learned inertial odometry: IONext velocity + covariance, fused by an error-state EKF and a gtsam "
    "smoother. Data is converted once into canonical HDF5 sequences (one file per recording, plus splits.json).",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


class Format(str, Enum):
    ronin = "ronin"
    ridi = "ridi"
    oxiod = "oxiod"
    tlio = "tlio"
    rnin = "rnin"
    imunet = "imunet"
    euroc = "euroc"
    pyshoe = "pyshoe"


class ImuGrade(str, Enum):
    phone = "phone"
    consumer = "consumer"
    ideal = "ideal"


@app.command()
def convert(
    fmt: Format = typer.Argument(..., metavar="FORMAT", help="Source data set layout."),
    src: Path = typer.Argument(..., help="The data set's root folder (or one sequence's folder/file)."),
    out_dir: Path = typer.Argument(..., help="New folder for the canonical .h5 files and splits.json."),
    imu_rate_hz: float = typer.Option(200.0, "--rate", help="Uniform IMU rate to resample to [Hz]."),
    seed: int = typer.Option(0, help="Seed of the 8:1:1 split used where the data set has no official lists."),
) -> None:
    """Convert a public data set into canonical sequences.

    Formats: ronin (data.hdf5 + info.json), ridi and imunet (processed/data.csv), oxiod (imuK.csv +
    viK.csv), tlio (imu0_resampled.npy), rnin (SenseINS.csv), euroc (ASL mav0/ layout), pyshoe (.mat with
    Vicon positions). The IMU is resampled to a uniform rate, frames/units/quaternion order are turned into
    lio's conventions, and the output folder appears only when everything succeeded.
    """
    from lio.data.converters import convert as run

    out = run(fmt.value, src, out_dir, imu_rate_hz=imu_rate_hz, seed=seed)
    n = len(list(out.glob("*.h5")))
    typer.echo(f"wrote {n} sequences and splits.json to {out}")


@app.command()
def simulate(
    out_dir: Path = typer.Argument(..., help="New folder for the simulated .h5 sequences and splits.json."),
    sequences: int = typer.Option(10, "--sequences", "-n", min=1, help="Number of sequences."),
    duration: float = typer.Option(120.0, "--duration", min=2.0, help="Duration of each sequence [s]."),
    seed: int = typer.Option(0, help="Master seed; the output is deterministic per seed."),
    imu: ImuGrade = typer.Option(ImuGrade.phone, "--imu", help="IMU error model grade."),
    imu_rate_hz: float = typer.Option(200.0, "--rate", help="IMU rate [Hz]."),
) -> None:
    """Simulate pedestrians carrying a phone, with exact ground truth.

    Walking with speed-dependent cadence, bounce, sway, stops, turns and stairs; the device is handheld,
    in a pocket or in a bag; the IMU has white noise, bias instability and turn-on bias. The split is 8:1:1.
    """
    from lio.data.simulator import simulate_dataset

    out = simulate_dataset(out_dir, n_sequences=sequences, duration_s=duration, seed=seed, imu_grade=imu.value,
                           imu_rate_hz=imu_rate_hz)
    typer.echo(f"wrote {sequences} simulated sequences and splits.json to {out}")


@app.command()
def metrics(
    est: Path = typer.Argument(..., metavar="EST.tum", help="Estimated trajectory, TUM format (t x y z qx qy qz qw)."),
    reference: Path = typer.Argument(..., metavar="REFERENCE.h5", help="Canonical sequence with ground truth."),
    rte_window: float = typer.Option(60.0, "--rte-window", help="RTE window D [s]."),
    grid: float = typer.Option(1.0, "--length-grid", help="Time grid spacing for path lengths (ALE) [s]."),
    two_d: bool = typer.Option(False, "--2d", help="Horizontal (x, y) errors only."),
    ronin: bool = typer.Option(False, "--ronin", help="RoNIN-compatible per-component RMSE (Euclidean/sqrt(dims))."),
) -> None:
    """Score any trajectory against a sequence's ground truth: prints ATE, RTE, ALE and length as JSON.

    No alignment beyond the shared start pose: the estimate is shifted so that it starts at the ground-truth
    position at its first timestamp, as the paper's protocol integrates from the true start.
    """
    from lio.data.sequence import read_sequence
    from lio.metrics import MetricOptions, score_trajectory
    from lio.trajectory import read_tum

    traj = read_tum(est)
    seq = read_sequence(reference)
    if seq.gt is None:
        raise LioError("has no ground truth to score against", path=reference, field="gt")
    opts = MetricOptions(rte_window_s=rte_window, length_grid_s=grid, dims=2 if two_d else 3, ronin=ronin)
    result = score_trajectory(traj.t_s, traj.p_w_m, seq.gt.t_s, seq.gt.p_w_m, opts)
    typer.echo(json.dumps(result, indent=2))


@app.command()
def train(
    config: Path = typer.Argument(..., metavar="CONFIG.yaml", help="Training configuration (see configs/ionext.yaml)."),
    data: Optional[Path] = typer.Option(None, "--data", help="Canonical data set folder; overrides data.dir."),
    out: Path = typer.Option(Path("runs/run"), "--out", help="Run folder: checkpoints/, metrics.csv, config.yaml."),
    max_epochs: Optional[int] = typer.Option(None, "--max-epochs", help="Overrides optim.max_epochs."),
    resume: bool = typer.Option(False, "--resume", help="Continue exactly where the run in --out stopped."),
) -> None:
    """Train a registered model (IONext by default) on 1 s windows: MSE warm-up, then Gaussian NLL.

    Adam lr 1e-4, batch 512, ReduceLROnPlateau, stop when lr < 1e-6 (the paper's recipe), with
    checkpoints every N steps so that a killed run resumes with --resume where it stopped.
    """
    from network.train import load_train_config, train as run_training

    cfg = load_train_config(config, data=data, max_epochs=max_epochs)
    summary = run_training(cfg, out, resume=resume)
    if summary.pop("global_rank") == 0:  # DDP: every process returns; one reports
        typer.echo(json.dumps(summary, indent=2))


@app.command()
def export(
    checkpoint: Path = typer.Argument(..., metavar="CKPT", help="Training checkpoint (runs/<run>/checkpoints/best.ckpt)."),
    out: Path = typer.Argument(..., help="Output file: .pt (TorchScript) or .onnx."),
) -> None:
    """Export a trained model with its config embedded: imu (B, 6, W) -> (v_mean, cov).

    The TorchScript file loads with torch alone (torch.jit.load, metadata in the extra file lio.json);
    .onnx traces the three-branch form with a dynamic batch axis (needs the onnx package).
    """
    from network.export import export_onnx, export_torchscript

    path = export_onnx(checkpoint, out) if out.suffix == ".onnx" else export_torchscript(checkpoint, out)
    typer.echo(f"wrote {path}")


@app.command()
def models(as_json: bool = typer.Option(False, "--json", help="Machine-readable output.")) -> None:
    """List the model registry: names, parameters and MACs per 1 s window (200 samples)."""
    from network.registry import list_models

    infos = list_models()
    if as_json:
        typer.echo(json.dumps([info.as_dict() for info in infos], indent=2))
        return
    typer.echo(f"{'name':<24}{'parameters':>14}{'MACs/window':>16}  description")
    for i in infos:
        typer.echo(f"{i.name:<24}{i.parameters:>14,}{i.macs_per_window:>16,}  {i.description}")


@app.command(name="filter")
def filter_cmd(
    seq_file: Path = typer.Argument(..., metavar="SEQ.h5", help="A canonical sequence."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Trained model: .ckpt or exported .pt."),
    oracle: Optional[float] = typer.Option(None, "--oracle", metavar="SIGMA",
                                           help="No network: ground-truth mean velocity + white noise of SIGMA m/s."),
    methods: Optional[str] = typer.Option(None, "--methods",
                                          help="Comma list of network, ekf, smoother, smoother_fixed_lag "
                                               "[default: network,ekf,smoother; ekf,smoother with --oracle]."),
    out: Optional[Path] = typer.Option(None, "--out", help="New output folder [default: lio_filter_<name>]."),
    init: str = typer.Option("gt", "--init", help="Filter start: gt (first ground-truth pose), static (levelling "
                                                  "at rest, yaw 0) or device (levelling, yaw from device/q_xyzw)."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML with ekf: / smoother: settings."),
    seed: int = typer.Option(0, help="Seed of the oracle's noise."),
    rerun: bool = typer.Option(False, "--rerun", help="Also write recording.rrd (IMU, trajectories, filter "
                                                      "diagnostics) for the Rerun viewer."),
) -> None:
    """Run the estimators on one sequence: <method>.tum, metrics.json, trajectory.png (+ recording.rrd).

    The network-only estimator integrates the network's window velocities (the IONext paper's protocol);
    the EKF propagates the IMU at its rate and uses the network's velocity + covariance as updates; the
    smoother puts the same measurements in a gtsam graph. Without ground truth there are no metrics.
    """
    from lio.data.sequence import read_sequence
    from lio.outputs import atomic_output_dir, check_new_output_dir
    from lio.pipeline import load_filter_settings, load_velocity_net, plot_trajectories, run_methods, score_runs
    from lio.trajectory import write_tum

    if init not in ("gt", "static", "device"):
        raise LioError(f"must be gt, static or device, got {init!r}", field="--init")
    seq = read_sequence(seq_file)
    if (checkpoint is None) == (oracle is None):
        raise LioError("give exactly one of --checkpoint CKPT or --oracle SIGMA")
    chosen = [m.strip() for m in (methods or ("ekf,smoother" if oracle is not None else "network,ekf,smoother"))
              .split(",") if m.strip()]
    if init == "gt" and seq.gt is None:
        raise LioError("has no ground truth; use --init static (or device) to start the filter without it",
                       path=seq_file)
    out = out or Path(f"lio_filter_{seq.name}")
    check_new_output_dir(out)
    settings = load_filter_settings(config, oracle=oracle is not None)
    net = load_velocity_net(checkpoint) if checkpoint is not None else None
    typer.echo(f"{seq.name}: {seq.duration_s:.1f} s at {seq.imu_rate_hz:g} Hz; methods {', '.join(chosen)}", err=True)
    runs = run_methods(seq_file, seq, chosen, net=net, oracle_sigma_m_s=oracle, settings=settings, init=init,
                       seed=seed, log=lambda m: typer.echo(m, err=True))
    with atomic_output_dir(out) as work:
        for name, run in runs.items():
            write_tum(work / f"{name}.tum", run.trajectory)
        plot_trajectories(work / "trajectory.png", seq, runs)
        if rerun:
            from lio.viz_rerun import write_recording

            write_recording(work / "recording.rrd", seq, runs)
        if seq.gt is not None:
            result = score_runs(seq, runs)
            (work / "metrics.json").write_text(json.dumps(result, indent=2) + "\n")
    if seq.gt is None:
        typer.echo(f"no ground truth in {seq_file}: trajectories written, no metrics", err=True)
    else:
        typer.echo(json.dumps(result, indent=2))
    typer.echo(f"outputs in {out}/", err=True)


@app.command()
def evaluate(
    data_dir: Path = typer.Argument(..., metavar="DATA_DIR", help="Canonical data set folder with splits.json."),
    checkpoint: Optional[Path] = typer.Option(None, "--checkpoint", help="Trained model: .ckpt or exported .pt."),
    oracle: Optional[float] = typer.Option(None, "--oracle", metavar="SIGMA", help="Oracle source instead of a net."),
    split: str = typer.Option("test", "--split", help="Which list of splits.json."),
    methods: Optional[str] = typer.Option(None, "--methods", help="Comma list [default: network,ekf,smoother; "
                                                                  "ekf,smoother with --oracle]."),
    out: Path = typer.Option(Path("lio_evaluate"), "--out", help="New output folder."),
    workers: int = typer.Option(2, "--workers", min=1, help="Parallel worker processes (one sequence each)."),
    init: str = typer.Option("gt", "--init", help="Filter start: gt, static or device."),
    config: Optional[Path] = typer.Option(None, "--config", help="YAML with ekf: / smoother: settings."),
    seed: int = typer.Option(0, help="Seed of the oracle's noise (sequence i uses seed + i)."),
) -> None:
    """Evaluate a split: summary.json, summary.md (the paper's table, x100) and CDF plots of ATE and RTE."""
    from lio.evaluation import evaluate as run_eval

    if (checkpoint is None) == (oracle is None):
        raise LioError("give exactly one of --checkpoint CKPT or --oracle SIGMA")
    chosen = [m.strip() for m in (methods or ("ekf,smoother" if oracle is not None else "network,ekf,smoother"))
              .split(",") if m.strip()]
    run_eval(data_dir, out, split=split, methods=chosen, checkpoint=checkpoint, oracle_sigma_m_s=oracle,
             workers=workers, init=init, config=config, seed=seed)
    typer.echo((out / "summary.md").read_text())
    typer.echo(f"outputs in {out}/: summary.json, summary.md, cdf_ate.png, cdf_rte.png, sequences/", err=True)


@app.command()
def demo(
    out: Path = typer.Option(Path("lio_demo"), "--out", help="Output folder (replaced if it holds an earlier demo)."),
    seed: int = typer.Option(0, help="Seed of the simulated data set."),
) -> None:
    """Run the embedded default end to end, no downloads: simulate, convert round trip, score.

    The estimators (network, EKF, smoother) join the demo as they land; today it simulates a small data set,
    round-trips it through the canonical format, cuts learning windows and scores the ground truth and a
    dead-reckoning baseline with ATE / RTE / ALE.
    """
    from lio.demo import run_demo

    run_demo(out, seed=seed)


def main(argv: Optional[list[str]] = None) -> None:
    """Console entry point: one line on stderr and exit 2 for bad input."""
    try:
        app(args=argv, prog_name="lio")
    except LioError as exc:
        print(f"lio: error: {exc}", file=sys.stderr)
        sys.exit(2)
    except KeyboardInterrupt:
        print("lio: interrupted", file=sys.stderr)
        sys.exit(130)


if __name__ == "__main__":
    main()
