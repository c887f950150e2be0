"""Studies over whole data sets: ``lio tune``, ``ablate``, ``benchmark`` and ``demo``."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from lio.cli import choices, options

if TYPE_CHECKING:
    from lio.tuning import TuningReport


def _echo_tune_report(report: TuningReport, objective: str) -> None:
    """Print the study's best trial, the base config's score, the selected trial and its values."""
    best, base, chosen = report.best, report.summary["baseline"], report.selected
    typer.echo(
        f"best: trial {best['number']} of {report.summary['complete_trials']}, {objective} = {best['value']:.6g}"
    )
    if base is not None:
        typer.echo(f"base config (trial {base['number']}): {objective} = {base['value']:.6g}")
    sel = report.summary["selection"]
    if sel["rule"] != "best":
        se = f", difference {sel['difference']:.3g} +- {sel['standard_error']:.3g}" if "standard_error" in sel else ""
        typer.echo(f"tuned.yaml: trial {chosen['number']} ({sel['why']}{se})")
    for path, value in chosen["params"].items():
        typer.echo(f"  {path}: {value:.6g}" if isinstance(value, float) else f"  {path}: {value}")
    typer.echo(f"outputs in {report.out}/: tuned.yaml, tuning.json, tuning.png", err=True)


def tune(
    data_dir: Path = typer.Argument(
        ...,
        metavar="DATA_DIR",
        help="Canonical data set folder with splits.json; the split's sequences need ground truth.",
    ),
    checkpoint: Path | None = options.CHECKPOINT,
    oracle: float | None = options.ORACLE,
    split: str = typer.Option(
        "val", "--split", help="The split the trials are scored on (train or val; see --allow-test)."
    ),
    trials: int = typer.Option(
        30, "--trials", min=1, help="Complete trials the study holds when done (a rerun adds more)."
    ),
    methods: str = typer.Option("ekf", "--methods", help="Comma list of the estimators tuned and scored together."),
    objective: choices.Objective = typer.Option(
        "ate", "--objective", help="ate: length-normalised ATE; ate+rte: ATE + RTE (mean over the methods)."
    ),
    space: Path | None = typer.Option(
        None,
        "--space",
        help="Search space YAML (method -> list of {path, kind, low, high | choices}); replaces the lists of the "
        "methods it names in the shipped tune/default (lio configs tune/default).",
    ),
    config: Path | None = typer.Option(None, "--config", help="Base config (" + options.FILTER_CONFIG_HELP + ")"),
    out: Path = typer.Option(Path("lio_tune"), "--out", help="Output folder: new, or an earlier run of this study."),
    workers: int = options.WORKERS,
    init: choices.InitMode = options.INIT,
    seed: int = typer.Option(0, help="Seed of the sampler and of the oracle's noise (sequence i uses seed + i)."),
    storage: str | None = typer.Option(
        None,
        "--storage",
        metavar="URL",
        help="Shared optuna RDB storage (e.g. postgresql://host/db) for one study run from several machines "
        "[default: sqlite in OUT/study.db].",
    ),
    study_name: str | None = typer.Option(None, "--study-name", help="Study name in the storage [default: lio_tune]."),
    allow_test: bool = typer.Option(False, "--allow-test", help="Allow --split test (its score is then no test)."),
    select: choices.Selection = typer.Option(
        "best",
        "--select",
        help="Which trial tuned.yaml takes: best, or one_se (the base config unless the best trial beats it by "
        "more than one standard error over the split's sequences).",
    ),
    folds: Path | None = options.FOLDS,
    scheduler: str | None = options.SCHEDULER,
) -> None:
    """Search the estimators' settings (optuna, TPE) that minimise the normalised ATE on one split.

    Each trial sets values at the dotted config paths of the search space (default: the shipped tune/default,
    lio configs tune/default; e.g. ekf.imu.noise_scale, ekf.meas_cov_scale, ekf.update_rate_hz, ekf.gate_chi2,
    smoother.imu.noise_scale; any config field can be added by its path), runs the methods on every sequence
    of the split in parallel and scores sum(ATE) / sum(length); a diverged or failed run costs an error as
    long as its path. Trial 0 is the base config. Writes OUT/tuned.yaml (the base config plus the selected
    trial's values, see --select: lio filter / evaluate --config tuned.yaml), tuning.json (every trial, the
    best, the baseline, the selection) and tuning.png. Rerunning the same command continues the study in OUT
    up to --trials. Tune on val, then report lio evaluate on test.
    """
    from lio.cluster import scheduler as dask_scheduler
    from lio.pipeline import SourceSpec
    from lio.tuning import DEFAULT_STUDY_NAME, TuneRequest, run_study
    from lio.zoo import resolve_model

    checkpoint, config = resolve_model(options.folds_checkpoint(folds, checkpoint), config)
    request = TuneRequest(
        data_dir,
        tuple(options.comma_list(methods)),
        SourceSpec(checkpoint, oracle),
        split=split,
        trials=trials,
        objective=objective.value,
        space=space,
        config=config,
        workers=workers,
        init=init.value,
        seed=seed,
        storage=storage,
        study_name=study_name or DEFAULT_STUDY_NAME,
        allow_test=allow_test,
        select=select.value,
        folds=folds,
    )
    with dask_scheduler(scheduler):
        report = run_study(request, out, log=lambda m: typer.echo(m, err=True))
    _echo_tune_report(report, objective.value)


def ablate(
    config: Path = typer.Argument(
        ..., metavar="CONFIG.yaml", help="Experiment file or a shipped one's name (see lio configs ablation)."
    ),
    out: Path = typer.Option(Path("lio_ablate"), "--out", help="New output folder."),
) -> None:
    """Run an experiment's comparisons: every model variant x data set x estimator, in one table.

    The experiment file names data sets, methods (network, ekf, smoother, ...) and model variants
    (e.g. IONext, without AGU, without ADM, baselines): each variant takes a given checkpoint or is
    trained on the data set's train split (reused from runs_dir when an identical run exists), then
    evaluated as lio evaluate does. Writes ablation.json (length-normalised ATE/RTE/ALE, plain ratios),
    ablation.md (x100 table), radar_<dataset>.png and, with 3+ data sets, radar_ate/rte/ale.png
    (axes = data sets, the IONext paper's Fig. 6), and each evaluation under evaluate/.
    """
    from lio.ablation import run_ablation

    run_ablation(config, out, log=lambda m: typer.echo(m, err=True))
    typer.echo((out / "ablation.md").read_text())
    typer.echo(f"outputs in {out}/: ablation.json, ablation.md, radar_*.png, evaluate/", err=True)


def benchmark(
    name: Annotated[str, typer.Argument(metavar="NAME|FILE", help=choices.benchmarks_help())],
    out: Path | None = typer.Option(
        None, "--out", help="Working folder, kept between runs (data, runs, tuning) [default: lio_benchmark_<name>]."
    ),
    budget: choices.Budget = typer.Option("small", "--budget", help="Training budget: small (2 CPU cores) or full."),
    data_root: Path | None = typer.Option(
        None, "--data-root", help="Folder holding the raw data sets [default: the benchmark's source path]."
    ),
    scheduler: str | None = options.SCHEDULER,
) -> None:
    """Run a benchmark: prepare its data, train what is missing, tune the filter on val, evaluate on test.

    Every model of the benchmark is trained at the same budget (IONext against resnet_tlio), tuned with
    lio tune on the val split (or given a fixed filter configuration) and evaluated with lio evaluate on
    the test split. OUT/benchmark.json and benchmark.md hold the command, git commit, CPU, threads,
    budget, wall time per stage, date and per model and method the x100 and metre errors; OUT/pretrained/
    the benchmark's model as it would ship. `python tools/publish_benchmark.py OUT` (in a checkout) copies
    them into docs/results/ and lio/pretrained/.
    """
    from lio.benchmark import run_benchmark
    from lio.benchmark_report import benchmark_table
    from lio.cluster import scheduler as dask_scheduler

    with dask_scheduler(scheduler):  # the folds' trainings, the tuning trials and the evaluations as its jobs
        result = run_benchmark(
            name, out, budget=budget.value, data_root=data_root, log=lambda m: typer.echo(m, err=True)
        )
    typer.echo(benchmark_table(result))


def demo(
    out: Path = typer.Option(Path("lio_demo"), "--out", help="Output folder (replaced if it holds an earlier demo)."),
    seed: int = typer.Option(
        0, help="Seed of the simulated data set (training uses the demo config's: lio configs demo)."
    ),
    sequences: int = typer.Option(60, "--sequences", min=3, help="Simulated walks (split 8:1:1 train/val/test)."),
    duration: float = typer.Option(30.0, "--duration", min=5.0, help="Length of each walk [s]."),
    epochs: int | None = typer.Option(None, "--epochs", min=1, help="Training epochs [default: the demo config's]."),
    workers: int = typer.Option(2, "--workers", min=1, help="Parallel evaluation workers."),
) -> None:
    """The embedded default, end to end, no downloads (about 4 minutes on 2 cores).

    Simulates a small pedestrian data set, trains a small IONext (velocity + covariance), runs the
    network alone, its IMU-free KF + RTS smoothing, the EKF with the network in the loop and the
    gtsam smoother (batch and fixed-lag) on the test split, and writes summary.md (ATE / RTE / ALE
    per 100 m), CDF plots, trajectory.png and a rerun recording (open with: rerun OUT/recording.rrd).
    """
    from lio.demo import run_demo

    run_demo(out, seed=seed, n_sequences=sequences, duration_s=duration, max_epochs=epochs, workers=workers)
