"""Commands on models: ``lio train``, ``export`` and ``models``."""

from __future__ import annotations

import json
from enum import Enum
from pathlib import Path
from typing import Any

import typer

from lio.cli import options
from lio.errors import LioError


def train(
    config: Path = typer.Argument(
        ...,
        metavar="CONFIG",
        help="Training configuration: a YAML file or a shipped name (small, ionext, models/ctin; `lio configs`).",
    ),
    data: Path | None = typer.Option(
        None, "--data", help="Canonical data set folder with splits.json (train and val lists); overrides data.dir."
    ),
    settings: list[str] = typer.Option(
        [], "--set", metavar="KEY.PATH=VALUE", help="Override one config value (repeatable): --set model.name=ctin."
    ),
    out: Path = typer.Option(
        Path("runs/run"),
        "--out",
        help="Run folder, new or empty: config.yaml, checkpoints/best.ckpt and last.ckpt, logs/version_K/metrics.csv.",
    ),
    max_epochs: int | None = typer.Option(None, "--max-epochs", help="Overrides optim.max_epochs."),
    resume: bool = typer.Option(False, "--resume", help="Continue exactly where the run in --out stopped."),
) -> None:
    """Train a registered model (lio models) on 1 s windows: MSE warm-up, then Gaussian NLL.

    Adam lr 1e-4, batch 512, ReduceLROnPlateau, stop when lr < 1e-6 (the paper's recipe), with
    checkpoints every N steps so that a killed run resumes with --resume where it stopped. Prints a JSON
    summary (steps, epochs, checkpoints, validation metrics); use checkpoints/best.ckpt with lio filter.
    """
    from network.train import load_train_config
    from network.train import train as run_training

    cfg = load_train_config(config, data=data, max_epochs=max_epochs, overrides=settings)
    summary = run_training(cfg, out, resume=resume)
    if summary.pop("global_rank") == 0:  # DDP: every process returns; one reports
        typer.echo(json.dumps(summary, indent=2))


def crossval(
    config: Path = typer.Argument(
        ...,
        metavar="CONFIG",
        help="Training configuration: a YAML file or a shipped name (small, ionext; lio configs).",
    ),
    data: Path = typer.Option(
        ..., "--data", help="Canonical data set folder with splits.json: its train and val sequences are folded."
    ),
    folds: int = typer.Option(5, "--folds", min=2, help="Number of folds k."),
    out: Path = typer.Option(
        Path("lio_crossval"), "--out", help="Output folder: new, or an earlier lio crossval to continue."
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the fold assignment."),
    settings: list[str] = typer.Option(
        [], "--set", metavar="KEY.PATH=VALUE", help="Override one training config value (repeatable)."
    ),
    max_epochs: int | None = typer.Option(None, "--max-epochs", help="Overrides optim.max_epochs."),
    scheduler: str | None = options.SCHEDULER,
) -> None:
    """Train one network per cross-validation fold, for selection on sequences no network saw.

    The train and val sequences (never test) are dealt into k seeded folds; fold f's network trains on the
    others, stops early on fold f+1 and predicts fold f. Writes OUT/crossval.json and OUT/folds/<f>/ (data links,
    splits.json, the run folder). A killed run continues where it stopped (finished folds are reused). Then
    select on all non-test sequences: lio tune DATA --folds OUT, lio calibrate DATA --folds OUT.
    """
    from lio.cluster import scheduler as dask_scheduler
    from lio.crossval import CROSSVAL_FILE, train_folds

    with dask_scheduler(scheduler):  # every fold's training at once on its workers
        cv = train_folds(
            data,
            config,
            out,
            k=folds,
            seed=seed,
            overrides=settings,
            max_epochs=max_epochs,
            log=lambda m: typer.echo(m, err=True),
        )
    typer.echo(json.dumps(cv.to_json(), indent=2))
    typer.echo(f"wrote {out / CROSSVAL_FILE}", err=True)


class Quantize(str, Enum):
    """``lio export --quantize``: network.export quantizes to int8 only (no registry to take the names from)."""

    int8 = "int8"


def _calibration_windows(checkpoint: Path, meta: dict[str, Any], data: Path, split: str, n: int) -> Any:
    """Up to ``n`` windows of ``split`` of the data folder ``data``, evenly spread over it, cut as the inputs
    of the network with export metadata ``meta`` (window length, orientation source) by the one window builder."""
    import tempfile

    import numpy as np

    from lio.data.windows import WindowConfig, WindowDataset
    from lio.inference import check_trained_rate

    rate_hz = float(meta["imu_rate_hz"])
    config = WindowConfig(
        window_s=int(meta["window_samples"]) / rate_hz,
        orientation_source=meta.get("orientation_source", "gt"),
        input_frame=meta.get("input_frame", "network"),
    )
    with tempfile.TemporaryDirectory() as tmp:
        ds = WindowDataset.from_split(data, split, config, cache_dir=tmp, require_targets=False)
        check_trained_rate(rate_hz, checkpoint, ds.imu_rate_hz, data)
        pick = np.unique(np.linspace(0, len(ds) - 1, min(n, len(ds))).round().astype(np.int64))
        return ds.__getitems__(pick)["imu"]


def export(
    checkpoint: Path = typer.Argument(
        ..., metavar="CKPT", help="Training checkpoint (runs/<run>/checkpoints/best.ckpt)."
    ),
    out: Path = typer.Argument(
        ...,
        metavar="OUT.pt2|OUT.onnx",
        help="Output file: .pt2 (torch.export program; .pt is taken as .pt2) or .onnx (replaced if it exists).",
    ),
    quantize: Quantize | None = typer.Option(
        None,
        "--quantize",
        help="int8: static int8 quantization of the .onnx (its pointwise convolutions; see docs/models.md), "
        "calibrated on --calibration-data.",
    ),
    calibration_data: Path | None = typer.Option(
        None, "--calibration-data", metavar="DATA_DIR", help="--quantize: data set folder to calibrate on."
    ),
    split: str = typer.Option("train", "--split", help="--quantize: the list of splits.json to calibrate on."),
    calibration_windows: int = typer.Option(
        1024, "--calibration-windows", min=1, help="--quantize: at most this many windows, evenly spread."
    ),
) -> None:
    """Export a trained model with its config embedded: imu (B, 6, W) -> (v_mean, cov), any batch size.

    .pt2 is a torch.export program: it loads with torch alone (torch.export.load(path, extra_files=...)
    .module(), metadata in the extra file lio.json). .onnx traces IONext's 2-D form, a dynamic batch
    axis (metadata property lio.json) for ONNX Runtime and other runtimes; --quantize int8 makes it an int8
    (QDQ) graph calibrated on 1 s windows of a data set, which loads like any .onnx. Both are accepted wherever
    a checkpoint is (lio filter / evaluate / run; .onnx runs on ONNX Runtime), as are TorchScript .pt files of
    earlier lio versions.
    """
    from lio.zoo import resolve_checkpoint
    from network.export import export_onnx, export_program

    checkpoint = resolve_checkpoint(checkpoint)
    if out.suffix not in (".pt2", ".pt", ".onnx"):
        raise LioError("output must end in .pt2 (torch.export) or .onnx", path=out)
    if out.is_dir():
        raise LioError("is a folder; give the output file's name", path=out)
    if quantize is None:
        if calibration_data is not None:
            raise LioError("calibration data is only read with --quantize int8", field="--calibration-data")
        path = export_onnx(checkpoint, out) if out.suffix == ".onnx" else export_program(checkpoint, out)
        typer.echo(f"wrote {path}")
        return
    if out.suffix != ".onnx":
        raise LioError("--quantize int8 writes an ONNX model: the output must end in .onnx", path=out)
    if calibration_data is None:
        raise LioError("--quantize int8 needs --calibration-data DATA_DIR (windows to calibrate on)")
    cut: list[int] = []

    def windows(meta: dict[str, Any]) -> Any:
        w = _calibration_windows(checkpoint, meta, calibration_data, split, calibration_windows)
        cut.append(len(w))
        return w

    path = export_onnx(checkpoint, out, calibration=windows)
    typer.echo(f"wrote {path} (int8, calibrated on {cut[0]} windows of {calibration_data} split {split})")


def models(
    as_json: bool = typer.Option(False, "--json", help="Machine-readable output."),
    pretrained: bool = typer.Option(
        False, "--pretrained", help="List the pretrained models that ship with lio (lio/pretrained/<name>/) instead."
    ),
) -> None:
    """List the model registry: names, parameters and MACs per 1 s window (200 samples).

    The names go into a training config's model.name (lio train ionext --set model.name=NAME). With
    --pretrained: the trained models that ship with lio, whose names work wherever a checkpoint path does
    (--checkpoint NAME); the filter configuration tuned for each (its filter.yaml) is then the default --config.
    """
    from network.registry import list_models

    if pretrained:
        from lio.zoo import list_pretrained

        rows = list_pretrained()
        if as_json:
            typer.echo(json.dumps(rows, indent=2))
            return
        typer.echo(f"{'name':<12}{'model':<14}{'parameters':>12}{'rate':>8}{'window':>8}{'MB':>7}  description")
        for r in rows:
            typer.echo(
                f"{r['name']:<12}{r['model']:<14}{r['parameters']:>12,}{r['imu_rate_hz']:>8g}"
                f"{r['window_samples']:>8}{r['size_mb']:>7.2f}  {r['card']}"
            )
        return

    infos = list_models()
    if as_json:
        typer.echo(json.dumps([info.as_dict() for info in infos], indent=2))
        return
    typer.echo(f"{'name':<24}{'parameters':>14}{'MACs/window':>16}  description")
    for i in infos:
        typer.echo(f"{i.name:<24}{i.parameters:>14,}{i.macs_per_window:>16,}  {i.description}")
