"""Commands that run the estimators: ``lio filter``, ``run``, ``evaluate`` and ``calibrate``."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated

import typer

from lio.cli import choices, options


def filter_cmd(
    seq_file: Path = typer.Argument(..., metavar="SEQ.h5", help="A canonical sequence (from lio convert or simulate)."),
    checkpoint: Path | None = options.CHECKPOINT,
    oracle: float | None = options.ORACLE,
    methods: Annotated[
        str | None, typer.Option("--methods", help=choices.methods_help("with --oracle or without ground truth"))
    ] = None,
    out: Path | None = typer.Option(None, "--out", help="New output folder [default: lio_filter_<name>]."),
    init: choices.InitMode = typer.Option(
        "gt",
        "--init",
        help="Filter start: gt (first ground-truth pose), static (levelling "
        "at rest, yaw 0) or device (levelling, yaw from device/q_xyzw).",
    ),
    config: Path | None = options.FILTER_CONFIG,
    seed: int = typer.Option(0, help="Seed of the oracle's noise."),
    rerun: bool = typer.Option(
        False, "--rerun", help="Also write recording.rrd (IMU, trajectories, filter diagnostics) for the Rerun viewer."
    ),
    runtime: choices.Runtime = options.RUNTIME,
) -> None:
    """Run the estimators on one sequence: <method>.tum, metrics.json, trajectory.png (+ recording.rrd).

    Give --checkpoint or --oracle. network integrates the network's window velocities (the IONext paper's
    protocol); ekf propagates the IMU and uses the network's velocity + covariance as updates; smoother puts
    the same measurements in a gtsam graph; network_rts smooths the network's window velocities with a
    velocity Kalman filter + RTS smoother (no IMU). Without ground truth (use --init static) the trajectories
    are written but there are no metrics. motionless (the first ground-truth position held) and imu_only
    (strapdown from the ground-truth start) are the sanity baselines. metrics.json (also printed) holds
    ate_m, rte_m (60 s), rte_5s_m (5 s), ale_m per method.
    """
    from lio.pipeline import SourceSpec, filter_sequence

    report = filter_sequence(
        seq_file,
        out,
        source=SourceSpec(checkpoint, oracle, runtime.value),
        methods=options.comma_list(methods) if methods else None,
        init=init.value,
        config=config,
        seed=seed,
        rerun=rerun,
        log=lambda m: typer.echo(m, err=True),
    )
    if report.metrics is None:
        typer.echo(f"no ground truth in {seq_file}: trajectories written, no metrics", err=True)
    else:
        typer.echo(json.dumps(report.metrics, indent=2))
    typer.echo(f"outputs in {report.out}/", err=True)


def run_cmd(
    recording: Path = typer.Argument(
        ..., metavar="RECORDING", help="A raw recording (CSV file or folder, ROS bag, a data set's sequence) or a .h5."
    ),
    model: str = typer.Option(
        ..., "--model", metavar="NAME|CKPT", help="A pretrained model's name, or a .ckpt / .pt2 / .onnx file."
    ),
    fmt: Annotated[choices.Format | None, typer.Option("--format", help=choices.format_by_suffix_help())] = None,
    out: Path | None = typer.Option(None, "--out", help="New output folder [default: lio_run_<name>]."),
    config: Path | None = typer.Option(
        None,
        "--config",
        help="Filter settings [default: the pretrained model's filter.yaml]. " + options.FILTER_CONFIG_HELP,
    ),
    runtime: choices.Runtime = options.RUNTIME,
    preset: choices.CsvPreset | None = typer.Option(
        None, "--preset", help="csv: a phone logger's export (see lio convert)."
    ),
    mapping: Path | None = typer.Option(
        None, "--mapping", metavar="MAPPING.yaml", help="csv: the column mapping (lio convert csv --config)."
    ),
    imu_topic: str | None = typer.Option(None, "--imu-topic", help="rosbag: the sensor_msgs/Imu topic."),
    max_gap: float = typer.Option(5.0, "--max-gap", help="Refuse a raw IMU gap longer than this [s]."),
) -> None:
    """From your own recording to a trajectory: convert, start without ground truth, EKF and smoother.

    The recording is converted in memory at the model's IMU rate; the filter starts at rest (levelled, yaw 0;
    the device's yaw where the recording has the device's orientation) and runs the network in the loop
    with the model's filter settings. Writes ekf.tum, smoother.tum, trajectory.png, recording.rrd (rerun) and
    summary.json into a new folder and prints a summary: duration, path length, status, warnings.
    """
    from lio.run import run_recording

    report = run_recording(
        recording,
        model,
        out,
        fmt=None if fmt is None else fmt.value,
        options={"preset": None if preset is None else preset.value, "config": mapping, "imu_topic": imu_topic},
        config=config,
        runtime=runtime.value,
        max_gap_s=max_gap,
        log=lambda m: typer.echo(m, err=True),
    )
    typer.echo("\n".join(report.summary_lines()))


def evaluate(
    data_dir: Path = typer.Argument(
        ...,
        metavar="DATA_DIR",
        help="Canonical data set folder with splits.json; every sequence of the split needs ground truth.",
    ),
    checkpoint: Path | None = options.CHECKPOINT,
    oracle: float | None = options.ORACLE,
    split: str = typer.Option("test", "--split", help="Which list of splits.json (train, val or test)."),
    methods: Annotated[str | None, typer.Option("--methods", help=choices.methods_help("with --oracle"))] = None,
    out: Path = typer.Option(Path("lio_evaluate"), "--out", help="New output folder."),
    workers: int = options.WORKERS,
    init: choices.InitMode = options.INIT,
    config: Path | None = options.FILTER_CONFIG,
    seed: int = typer.Option(0, help="Seed of the oracle's noise (sequence i uses seed + i)."),
    runtime: choices.Runtime = options.RUNTIME,
    folds: Path | None = options.FOLDS,
    scheduler: str | None = options.SCHEDULER,
) -> None:
    """Evaluate every sequence of a split with the chosen estimators.

    Writes summary.json (length-normalised ATE/RTE/ALE as plain ratios, plus per-sequence metres),
    summary.md (the paper's table, x100, also printed), cdf_ate.png, cdf_rte.png and
    sequences/<name>/<method>.tum. Give --checkpoint or --oracle, or --folds (lio crossval's: every non-test
    sequence with the network of the fold that held it out, the score settings are selected on).
    """
    from lio.cluster import scheduler as dask_scheduler
    from lio.evaluation import evaluate as run_eval
    from lio.pipeline import SourceSpec, default_methods

    checkpoint = options.folds_checkpoint(folds, checkpoint)
    source, config = SourceSpec(checkpoint, oracle, runtime.value).resolved(config)
    with dask_scheduler(scheduler):
        run_eval(
            data_dir,
            out,
            split=split,
            methods=options.comma_list(methods) if methods else default_methods(oracle=source.is_oracle, has_gt=True),
            checkpoint=source.checkpoint,
            oracle_sigma_m_s=source.oracle_sigma_m_s,
            workers=workers,
            init=init.value,
            config=config,
            seed=seed,
            runtime=source.runtime,
            folds=folds,
        )
    typer.echo((out / "summary.md").read_text())
    typer.echo(f"outputs in {out}/: summary.json, summary.md, cdf_ate.png, cdf_rte.png, sequences/", err=True)


def calibrate(
    data_dir: Path = typer.Argument(
        ..., metavar="DATA_DIR", help="Canonical data set folder with splits.json; the split needs ground truth."
    ),
    checkpoint: Path | None = typer.Option(None, "--checkpoint", metavar="CKPT", help=options.CHECKPOINT_HELP),
    split: str = typer.Option("val", "--split", help="Which list of splits.json to fit on (train, val or test)."),
    out: Path | None = typer.Option(
        None, "--out", metavar="FILE.yaml", help="Write the network_calibration: section here (replaced if it exists)."
    ),
    folds: Path | None = options.FOLDS,
) -> None:
    """Fit the network's covariance calibration on a split: a per-axis variance scale and a sigma floor.

    Predicts the split's 1 s windows (ground-truth orientation, the paper's protocol), fits the per-axis
    scale s_k = mean(e_k^2 / sigma_k^2) (the Gaussian maximum likelihood) and, where it lowers the NLL, a
    sigma floor, and prints the NLL and the % of errors inside 1/2/3 sigma before and after (a Gaussian:
    68.3 / 95.4 / 99.7; 3d: the Mahalanobis distance against the chi-square(3) quantiles). It also fits the
    errors' time correlation: past the windows' overlap their autocorrelation is phi exp(-lag / tau), the
    part of the error the EKF and the smoother model as a Gauss-Markov state (network_bias_sigma_m_s,
    network_bias_tau_s). --out writes a YAML with the network_calibration:, ekf: and smoother: sections, to
    merge into (or pass as) the --config of lio filter / evaluate; every network estimator then uses the
    calibrated covariance.
    """
    from lio.evaluation import calibrate as run_calibration
    from lio.evaluation import calibration_table
    from lio.zoo import resolve_checkpoint

    checkpoint = None if checkpoint is None else resolve_checkpoint(checkpoint)
    fit = run_calibration(data_dir, checkpoint, split=split, out=out, folds=folds)
    cal = fit.calibration
    typer.echo(f"cov_scale {[round(s, 4) for s in cal.cov_scale]}, sigma_floor_m_s {cal.sigma_floor_m_s:.4g}")
    if fit.correlation is not None:
        c = fit.correlation
        typer.echo(
            f"time-correlated error: sigma_m_s {[round(x, 4) for x in c.sigma_m_s]} (fraction of the variance "
            f"{[round(x, 3) for x in c.bias_fraction]}), tau {c.tau_s:.3g} s"
        )
    for what, diag in (("before", fit.before), ("after", fit.after)):
        typer.echo(f"\n{what}: " + "\n".join(calibration_table(diag.to_json())))
    if out is not None:
        typer.echo(f"wrote {out}", err=True)
