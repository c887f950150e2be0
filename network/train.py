"""Training IONext (or any registered model) with Lightning: the paper's recipe, TLIO's loss schedule.

``lio train CONFIG.yaml`` loads a :class:`TrainConfig` (sections ``model``, ``data``, ``optim``,
``trainer``), trains, and writes into the run folder::

    config.yaml              the resolved configuration
    checkpoints/best.ckpt    lowest validation NLL after the closed-form per-axis variance scale
                             (``val_nll_cal``; ``optim.best_checkpoint: nll`` for the raw NLL), or MSE
                             without an NLL phase
    checkpoints/last.ckpt    the resume point: every ``optim.checkpoint_every_n_steps`` steps (but not
                             on an epoch's last batch) and at every epoch's end
    logs/version_K/metrics.csv  CSVLogger output per session (losses, val ATE of integrated windows, lr),
                             flushed at every checkpoint

``--resume`` reproduces the uninterrupted run (weights, learning-rate schedule): the checkpoint holds
the loader's epoch and position, the scheduler (stepped before the epoch-end checkpoint), the stop
decision and torch's random state, and the windows are a function of (seed, epoch, index).

Recipe (IONext v2 section IV-A, TLIO): Adam (lr 1e-4), batch 512, at most 100 epochs,
ReduceLROnPlateau(0.1, patience 10) on the validation loss, stop when lr < 1e-6; MSE on the mean
velocity until ``optim.nll_start_epoch``, then Gaussian NLL; gradient-norm clipping; seeded.
Scaling out is Lightning's: ``trainer.devices``, ``trainer.num_nodes``, ``trainer.strategy`` (DDP).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import shutil
import sys
from collections.abc import Sequence
from dataclasses import field, replace
from pathlib import Path
from typing import Annotated, Any, Literal

import lightning as L
import numpy as np
import torch
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.plugins.io import TorchCheckpointIO
from pydantic import Field

from lio.calibration import calibrate_cov, closed_form_scale, gaussian_nll
from lio.config import (
    apply_overrides,
    from_dict,
    lio_config,
    load_yaml,
    to_dict,
)
from lio.errors import LioError
from lio.geometry import rot_z
from lio.metrics import MetricOptions, ate_m
from lio.outputs import WriteError, atomic_write_bytes, atomic_write_text, exclusive_folder, write_error
from network.body_frame import build_velocity_model
from network.data import DataConfig, WindowDataModule
from network.heads import covariance
from network.losses import loss_for_epoch, mse_loss, nll_loss, stance_loss, stance_targets
from network.registry import check_model_size


@lio_config
class ModelConfig:
    name: str = "ionext"
    options: dict[str, Any] = field(default_factory=dict)  # overrides of the model's default config


# Bounds a typo cannot cross (every float is also finite: lio.config refuses inf and NaN).
_LearningRate = Annotated[float, Field(gt=0, le=1)]
_Count = Annotated[int, Field(ge=1, le=10**9)]
_Epochs = Annotated[int, Field(ge=0, le=10**6)]
_Weight = Annotated[float, Field(ge=0, le=1e6)]


@lio_config
class OptimConfig:
    batch_size: Annotated[int, Field(ge=1, le=2**20)] = 512
    lr: _LearningRate = 1e-4
    weight_decay: Annotated[float, Field(ge=0, le=1)] = 0.0
    max_epochs: Annotated[int, Field(ge=1, le=10**6)] = 100
    nll_start_epoch: _Epochs = 10  # TLIO: MSE warm-up for 10 epochs, then Gaussian NLL
    plateau_factor: Annotated[float, Field(gt=0, lt=1)] = 0.1
    plateau_patience: _Epochs = 10
    min_lr: Annotated[float, Field(ge=0, le=1)] = 1e-6  # the paper stops when lr falls below this
    grad_clip_norm: Annotated[float, Field(gt=0, le=1e6)] | None = 1.0
    stance_loss_weight: _Weight = 1.0
    """Weight of the stance head's cross-entropy (:func:`network.losses.stance_loss`) in the loss, from the
    first epoch; only for a model with a stance head and windows with labels."""
    seed: Annotated[int, Field(ge=0, le=2**32 - 1)] = 0  # numpy's seed range
    checkpoint_every_n_steps: _Count = 100
    limit_train_batches: _Count | None = None  # for quick experiments; None = whole epoch
    limit_val_batches: _Count | None = None
    best_checkpoint: Literal["nll_calibrated", "nll"] = "nll_calibrated"
    """What ``best.ckpt`` minimises in a run with an NLL phase: the validation NLL after the per-axis
    variance scale fitted on the validation windows themselves (``lio calibrate``'s closed form; the
    network is used calibrated), or the raw NLL, which prefers over-confident epochs on small data."""


@lio_config
class TrainerConfig:
    accelerator: Literal["auto", "cpu", "gpu", "cuda", "mps", "tpu"] = "auto"
    devices: Annotated[int, Field(ge=-1, le=4096)] | str = 1  # Lightning: a count, -1 (all) or "auto"
    num_nodes: Annotated[int, Field(ge=1, le=4096)] = 1
    strategy: str = "auto"
    precision: Literal[
        "64-true", "64", "32-true", "32", "16-mixed", "16", "bf16-mixed", "bf16", "16-true", "bf16-true"
    ] = "32-true"
    threads: Annotated[int, Field(ge=1, le=4096)] | None = None
    """torch intra-op CPU threads per process (None: torch's default, one per core). 1 is the robust
    choice on a shared machine: a tiny IONext epoch took 16 s with 2 threads and 21 s with 1 on an
    idle 2-core box, but 112 s with 2 threads while another process was busy."""


@lio_config
class TrainConfig:
    model: ModelConfig = field(default_factory=ModelConfig)
    data: DataConfig = field(default_factory=DataConfig)
    optim: OptimConfig = field(default_factory=OptimConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)

    @property
    def monitor(self) -> str:
        """The learning-rate scheduler's metric."""
        return "val_nll" if self.optim.nll_start_epoch < self.optim.max_epochs else "val_mse"

    @property
    def checkpoint_monitor(self) -> str:
        """``best.ckpt``'s metric (see ``OptimConfig.best_checkpoint``)."""
        if self.monitor == "val_nll" and self.optim.best_checkpoint == "nll_calibrated":
            return "val_nll_cal"
        return self.monitor


def load_train_config(
    path: str | Path,
    *,
    data: Path | None = None,
    max_epochs: int | None = None,
    overrides: Sequence[str] = (),
) -> TrainConfig:
    """Load a training YAML (a file or a shipped name, ``base:`` composed); ``overrides`` (``KEY.PATH=VALUE``,
    the CLI's ``--set``), then ``data`` / ``max_epochs`` override the file."""
    cfg = from_dict(TrainConfig, apply_overrides(load_yaml(path), overrides), path=path)
    if data is not None:
        cfg = replace(cfg, data=replace(cfg.data, dir=Path(data)))
    if max_epochs is not None:
        if max_epochs < 1:
            raise LioError(f"must be >= 1, got {max_epochs}", field="--max-epochs")
        cfg = replace(cfg, optim=replace(cfg.optim, max_epochs=int(max_epochs)))
    try:  # fail before any data is touched: the model name, its options and its size, the machine
        check_model_size(cfg.model.name, **cfg.model.options)
        check_machine(cfg.trainer)
    except LioError as exc:
        raise LioError(str(exc), path=path) from None
    return cfg


def _device_count(devices: int | str) -> int | None:
    """How many devices ``trainer.devices`` asks for (None: ``auto`` or all, ``-1``)."""
    if isinstance(devices, int):
        return None if devices == -1 else devices
    text = devices.strip()
    if text in ("auto", "-1"):
        return None
    parts = [p.strip() for p in text.strip("[]").split(",") if p.strip()]
    if text.isdigit():
        return int(text)
    if parts and all(p.isdigit() for p in parts):
        return len(parts)  # device indices
    raise LioError(f"expected a count, -1, 'auto' or device indices '0,1', got {devices!r}", field="trainer.devices")


def check_machine(t: TrainerConfig) -> None:
    """Refuse a trainer section this machine cannot run: a GPU accelerator without a GPU, more CPU
    processes than cores, more GPUs than there are, threads over the cores."""
    import os

    cores = os.cpu_count() or 1
    n = _device_count(t.devices)
    if n == 0:
        raise LioError("must be at least 1 (or -1 / auto)", field="trainer.devices")
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if t.accelerator in ("gpu", "cuda") and gpus == 0:
        raise LioError(f"{t.accelerator!r} needs a CUDA GPU and this machine has none", field="trainer.accelerator")
    on_cpu = t.accelerator == "cpu" or (t.accelerator == "auto" and gpus == 0)
    if on_cpu and n is not None and n > cores:
        raise LioError(f"{n} CPU processes on a machine with {cores} cores", field="trainer.devices")
    if t.accelerator in ("gpu", "cuda", "auto") and not on_cpu and n is not None and n > gpus:
        raise LioError(f"{n} GPUs asked, this machine has {gpus}", field="trainer.devices")
    if t.threads is not None and t.threads > cores:
        raise LioError(f"{t.threads} threads per process on a machine with {cores} cores", field="trainer.threads")


class VelocityModule(L.LightningModule):
    """A registered model trained on (window -> mean velocity [+ covariance]) pairs."""

    def __init__(self, config: dict[str, Any]) -> None:
        super().__init__()
        self.save_hyperparameters({"config": config})
        self.cfg: TrainConfig = from_dict(TrainConfig, config)
        self.model = build_velocity_model(self.cfg.model.name, self.cfg.model.options, self.cfg.data.input_frame)
        self._val_rows: list[dict[str, np.ndarray]] = []

    def forward(self, imu: torch.Tensor) -> dict[str, torch.Tensor]:
        return self.model(imu)

    def training_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> torch.Tensor:
        out = self.model(batch["imu"])
        loss = loss_for_epoch(out, batch["v_mean"], self.current_epoch, self.cfg.optim.nll_start_epoch)
        # during the MSE warm-up the covariance outputs get no gradient; a zero-weighted term keeps them
        # in the graph so that DDP does not stop on "parameters not used in producing the loss"
        loss = loss + 0.0 * sum(v.sum() for k, v in out.items() if k != "v_mean")
        if "stance_logit" in out:
            s_loss = stance_loss(out["stance_logit"], batch["stance"])
            if s_loss is not None:
                self.log("train_stance_bce", s_loss, on_step=False, on_epoch=True, batch_size=batch["imu"].shape[0])
                loss = loss + self.cfg.optim.stance_loss_weight * s_loss
        self.log("train_loss", loss, prog_bar=True, on_step=True, on_epoch=True, batch_size=batch["imu"].shape[0])
        return loss

    def validation_step(self, batch: dict[str, torch.Tensor], batch_idx: int) -> None:
        out = self.model(batch["imu"])
        n = batch["imu"].shape[0]
        # every rank validates the whole val split (see WindowDataModule), so values agree across ranks
        self.log("val_mse", mse_loss(out, batch["v_mean"]), prog_bar=True, batch_size=n, sync_dist=True)
        self.log("val_nll", nll_loss(out, batch["v_mean"]), prog_bar=True, batch_size=n, sync_dist=True)
        if "stance_logit" in out:
            self._log_stance(out["stance_logit"], batch["stance"])
        self._val_rows.append(
            {k: batch[k].cpu().numpy() for k in ("seq", "start", "yaw0", "v_mean")}
            | {
                "v_pred": out["v_mean"].detach().cpu().numpy(),
                "cov": covariance(out).detach().cpu().numpy().astype(np.float64),
            }
        )

    def _log_stance(self, logit: torch.Tensor, stance: torch.Tensor) -> None:
        """``val_stance_bce`` and ``val_stance_acc`` (blocks classified at probability 0.5) on labelled blocks."""
        bce = stance_loss(logit, stance)
        if bce is None:
            return
        target, known = stance_targets(stance, logit.shape[-1])
        n = int(known.sum())
        acc = ((logit[known] > 0) == (target[known] >= 0.5)).float().mean()
        self.log("val_stance_bce", bce, batch_size=n, sync_dist=True)
        self.log("val_stance_acc", acc, batch_size=n, sync_dist=True)

    def on_validation_epoch_end(self) -> None:
        """``val_nll_cal``: the NLL after the closed-form per-axis variance scale of these windows
        (:mod:`lio.calibration`). Val ATE of integrated windows: per val sequence, integrate predicted vs
        true mean velocities (rotated back to the world by each window's yaw) over the window stride;
        length-weighted mean."""
        if not self._val_rows:
            return
        rows = {k: np.concatenate([r[k] for r in self._val_rows]) for k in self._val_rows[0]}
        self._val_rows.clear()
        err = rows["v_pred"].astype(np.float64) - rows["v_mean"]
        cal_cov = calibrate_cov(rows["cov"], closed_form_scale(err, rows["cov"]))
        self.log("val_nll_cal", gaussian_nll(err, cal_cov), prog_bar=True, sync_dist=True)
        dm: WindowDataModule = self.trainer.datamodule  # type: ignore[attr-defined]
        rate_hz = dm.datasets()[1].imu_rate_hz
        assert rate_hz is not None  # set by the dataset's first sequence
        dt = dm.config.val_stride_samples / rate_hz
        ates, lengths = [], []
        for s in np.unique(rows["seq"]):
            sel = np.nonzero(rows["seq"] == s)[0]
            sel = sel[np.argsort(rows["start"][sel])]
            R_wn = rot_z(rows["yaw0"][sel])  # network frame -> world, (n, 3, 3)
            p_est = np.cumsum(np.einsum("nij,nj->ni", R_wn, rows["v_pred"][sel]) * dt, axis=0)
            p_true = np.cumsum(np.einsum("nij,nj->ni", R_wn, rows["v_mean"][sel]) * dt, axis=0)
            ates.append(ate_m(p_est, p_true, MetricOptions()))
            lengths.append(float(np.sum(np.linalg.norm(np.diff(p_true, axis=0), axis=1))))
        w = np.asarray(lengths) / max(sum(lengths), 1e-9)
        self.log("val_ate_m", float(np.dot(w, ates)), prog_bar=True, sync_dist=True)

    def on_train_epoch_end(self) -> None:
        """Step ReduceLROnPlateau on this epoch's validation metric, here rather than in Lightning.

        Lightning steps epoch schedulers after the epoch-end checkpoint is written and skips the step
        in an epoch it resumed into, so a resumed run reduced the lr one epoch late. Stepped here
        (after the callbacks' hooks, before the checkpoints'), every epoch steps once and the
        epoch-end ``last.ckpt`` holds the stepped scheduler."""
        metric = self.trainer.callback_metrics.get(self.cfg.monitor)
        if metric is None:  # no validation ran (limit_val_batches=0 and the like): nothing to compare
            return
        sched = self.lr_schedulers()
        assert isinstance(sched, torch.optim.lr_scheduler.ReduceLROnPlateau)
        sched.step(float(metric))

    def lr_scheduler_step(self, scheduler: Any, metric: Any) -> None:
        """Lightning's scheduler step: done in :meth:`on_train_epoch_end` instead."""

    def on_save_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """Record what the windows were cut from and the training data's motion envelope (the export metadata
        and ``lio filter`` check them) and
        torch's random state (for models that draw, e.g. dropout), and flush the loggers so that
        ``metrics.csv`` holds every row up to a resume point."""
        checkpoint["lio_rng"] = {"torch": torch.get_rng_state()}
        if torch.cuda.is_available() and torch.cuda.is_initialized():
            checkpoint["lio_rng"]["cuda"] = torch.cuda.get_rng_state()
        try:
            ds = getattr(self.trainer.datamodule, "train_ds", None)  # type: ignore[attr-defined]
            loggers = self.trainer.loggers
        except RuntimeError:  # not attached to a Trainer
            ds, loggers = None, []
        if ds is not None:
            checkpoint["lio_data"] = {
                "imu_rate_hz": float(ds.imu_rate_hz),
                "window_samples": int(ds.window_samples),
                "envelope": ds.motion_envelope().to_json(),  # lio.envelope: what a run may be held against
            }
        for logger in loggers:
            logger.save()

    def on_load_checkpoint(self, checkpoint: dict[str, Any]) -> None:
        """A resumed run continues torch's random stream where the checkpoint left it."""
        rng = checkpoint.get("lio_rng", {})
        if "torch" in rng:
            torch.set_rng_state(rng["torch"])
        if "cuda" in rng and torch.cuda.is_available():
            torch.cuda.set_rng_state(rng["cuda"])

    def configure_optimizers(self):
        o = self.cfg.optim
        opt = torch.optim.Adam(self.model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
        sched = torch.optim.lr_scheduler.ReduceLROnPlateau(
            opt, mode="min", factor=o.plateau_factor, patience=o.plateau_patience
        )
        return {
            "optimizer": opt,
            "lr_scheduler": {"scheduler": sched, "monitor": self.cfg.monitor, "interval": "epoch"},
        }


class StopBelowLr(L.Callback):
    """End training when every parameter group's learning rate is below ``min_lr`` (the paper's rule).

    The decision is checkpointed: a run resumed from the checkpoint of the epoch that stopped it
    stops too."""

    def __init__(self, min_lr: float) -> None:
        self.min_lr = float(min_lr)
        self.stopped = False

    def on_train_start(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        if self.stopped:
            trainer.should_stop = True

    def on_train_epoch_end(self, trainer: L.Trainer, pl_module: L.LightningModule) -> None:
        lrs = [g["lr"] for opt in trainer.optimizers for g in opt.param_groups]
        if lrs and max(lrs) < self.min_lr:
            trainer.should_stop = self.stopped = True

    def state_dict(self) -> dict[str, bool]:
        return {"stopped": self.stopped}

    def load_state_dict(self, state_dict: dict[str, Any]) -> None:
        self.stopped = bool(state_dict.get("stopped", False))


class StepCheckpoint(ModelCheckpoint):
    """``last.ckpt`` every N optimizer steps, except on an epoch's last batch: a checkpoint there
    precedes the epoch's validation, which Lightning would skip on resume. The epoch-end checkpoint
    (after validation and the lr step) takes its place."""

    def on_train_batch_end(
        self, trainer: L.Trainer, pl_module: L.LightningModule, outputs: Any, batch: Any, batch_idx: int
    ) -> None:
        if batch_idx + 1 < trainer.num_training_batches:
            super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)


class AtomicCheckpointIO(TorchCheckpointIO):
    """Checkpoints written to a sibling temporary file and renamed when complete: a kill while
    ``last.ckpt`` is written leaves the previous one (Lightning's own writer stages the file in the
    system temporary folder and copies it over when that is another file system). ``torch.save`` builds the
    file in memory and one plain write stores it: torch's own file writer reports a full disk as
    ``RuntimeError: basic_ios::clear``, this way it is a :class:`lio.outputs.WriteError` naming the checkpoint."""

    def save_checkpoint(self, checkpoint: dict[str, Any], path: Any, storage_options: Any | None = None) -> None:
        if storage_options is not None:
            raise TypeError("storage_options are not supported")
        buf = io.BytesIO()
        torch.save(checkpoint, buf)
        atomic_write_bytes(path, buf.getbuffer())


def _make_trainer(L: Any, **kwargs: Any) -> Any:
    """``L.Trainer(**kwargs)``; a trainer section this machine cannot run (no GPU for ``accelerator: gpu``,
    too many devices) is one :class:`LioError` naming the section."""
    try:
        return L.Trainer(**kwargs)
    except Exception as exc:  # Lightning's MisconfigurationException and friends
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else exc.__class__.__name__
        raise LioError(
            f"this machine cannot run it: {msg} (accelerator {kwargs.get('accelerator')!r}, "
            f"devices {kwargs.get('devices')!r})",
            field="trainer",
        ) from None


#: What a run that failed before its first checkpoint leaves behind (a rerun may start over in it).
_FAILED_RUN_RESIDUE = {"config.yaml", "logs", "checkpoints"}


def prepare_run_dir(out: Path, resume: bool, model: dict | None = None) -> Path | None:
    """A new run needs an empty folder; ``--resume`` needs ``checkpoints/last.ckpt`` in it, of the
    same ``model`` section (name and options) when one is given."""
    last = out / "checkpoints" / "last.ckpt"
    if resume:
        if not last.is_file():
            raise LioError("nothing to resume: no checkpoints/last.ckpt", path=out)
        try:
            state = torch.load(last, map_location="cpu", weights_only=True, mmap=True)  # no code on load
        except Exception as exc:  # a truncated or foreign file: torch raises many types
            raise LioError(f"cannot resume: not a readable checkpoint ({exc.__class__.__name__})", path=last) from None
        if not isinstance(state, dict) or "state_dict" not in state or "loops" not in state:
            raise LioError("cannot resume: not a Lightning training checkpoint", path=last)
        hp = state.get("hyper_parameters")
        saved = hp.get("config", {}).get("model") if isinstance(hp, dict) else None
        if model is not None and isinstance(saved, dict) and saved != model:
            raise LioError(
                f"cannot resume: the run trains model {saved.get('name')!r} with options "
                f"{saved.get('options')}, the config asks for {model.get('name')!r} with options "
                f"{model.get('options')}",
                path=last,
            )
        for stale in last.parent.glob(".*.tmp*"):  # the write a kill interrupted
            stale.unlink(missing_ok=True)
        return last
    if out.exists() and any(out.iterdir()):
        names = {p.name for p in out.iterdir()}
        ckpts = out / "checkpoints"
        if names <= _FAILED_RUN_RESIDUE and not (ckpts.is_dir() and any(ckpts.iterdir())):
            for name in names:  # a run that failed before its first checkpoint: start over
                p = out / name
                shutil.rmtree(p) if p.is_dir() else p.unlink()
            return None
        raise LioError("run folder exists and is not empty; use --resume or choose another --out", path=out)
    return None


def train(
    cfg: TrainConfig,
    out: str | Path,
    *,
    resume: bool = False,
    progress: bool = True,
    callbacks: list[L.Callback] | None = None,
    log_every_n_steps: int = 10,
) -> dict[str, Any]:
    """Train ``cfg`` into run folder ``out``; returns a summary (steps, epochs, best checkpoint, val metrics)."""
    from lightning.pytorch.utilities import rank_zero_only

    out = Path(out)
    leader = rank_zero_only.rank == 0  # type: ignore[attr-defined]  # DDP children re-run the command: only rank 0 checks and writes
    existed = out.exists()  # new or empty (prepare_run_dir) unless resuming
    kw: dict[str, Any] = {"progress": progress, "callbacks": callbacks, "log_every_n_steps": log_every_n_steps}
    if not leader:
        return _train_in(cfg, out, resume, existed, leader, out / "checkpoints" / "last.ckpt" if resume else None, **kw)
    if out.exists() and not out.is_dir():
        raise LioError("is not a folder; choose another --out", path=out)
    if out.is_symlink() and not out.exists():  # a link to a folder is followed: the run writes in place
        raise LioError(f"is a symbolic link to {os.readlink(out)}, which does not exist", path=out)
    out.mkdir(parents=True, exist_ok=True)  # the run holds the folder's lock from its first check to its end
    try:
        with exclusive_folder(out, "lio train"):
            ckpt_path = prepare_run_dir(out, resume, to_dict(cfg)["model"])
            return _train_in(cfg, out, resume, existed, leader, ckpt_path, **kw)
    except LioError:
        if not existed and out.is_dir() and not any(out.iterdir()):
            out.rmdir()  # refused before anything was written: leave nothing
        raise


def _train_in(
    cfg: TrainConfig, out: Path, resume: bool, existed: bool, leader: bool, ckpt_path: Path | None, **kw: Any
) -> dict[str, Any]:
    """:func:`train` once the run folder is checked (and, for the leader, locked)."""
    datamodule = WindowDataModule(cfg.data, cfg.optim.batch_size, seed=cfg.optim.seed)
    datamodule.setup("fit")  # reads and checks every train/val sequence before anything is written
    try:
        return _fit(
            cfg,
            out,
            datamodule,
            resume=resume,
            ckpt_path=ckpt_path,
            leader=leader,
            **kw,
        )
    except (LioError, OSError) as exc:
        err = _failure(exc, out)
        last = out / "checkpoints" / "last.ckpt"
        if leader and not resume and not last.exists():
            shutil.rmtree(out, ignore_errors=True)  # failed before the first checkpoint: leave nothing
            if existed:
                with contextlib.suppress(OSError):
                    out.mkdir()
        elif leader and isinstance(err, WriteError) and last.exists():  # a full disk: the resume point stays
            err = WriteError(err.path or out, f"{err.reason}; {last} holds the run so far: free space, then --resume")
        if err is exc:
            raise
        raise err from None


def _failure(exc: LioError | OSError, out: Path) -> LioError | OSError:
    """What a failed fit reports: a write error in the run folder (or one naming no file: a logger's
    ``write``) as a :class:`WriteError` naming the file (or the run folder); anything else as it is."""
    if isinstance(exc, LioError):
        return exc
    named = [Path(f) for f in (exc.filename, exc.filename2) if f is not None]
    inside = [f for f in named if f.absolute().is_relative_to(out.absolute())]
    if inside or not named:
        return write_error(exc, inside[0] if inside else out)
    return exc


def _fit(
    cfg: TrainConfig,
    out: Path,
    datamodule: WindowDataModule,
    *,
    resume: bool,
    ckpt_path: Path | None,
    leader: bool,
    progress: bool,
    callbacks: list[L.Callback] | None,
    log_every_n_steps: int,
) -> dict[str, Any]:
    from lightning.pytorch.callbacks import LearningRateMonitor
    from lightning.pytorch.loggers import CSVLogger

    if cfg.trainer.threads is not None:
        torch.set_num_threads(int(cfg.trainer.threads))
    L.seed_everything(cfg.optim.seed, workers=True, verbose=False)
    module = VelocityModule(to_dict(cfg))
    if leader and not resume:
        import yaml

        atomic_write_text(out / "config.yaml", yaml.safe_dump(to_dict(cfg), sort_keys=False))
    ckpt_dir = out / "checkpoints"
    best = ModelCheckpoint(
        dirpath=ckpt_dir,
        filename="best",
        monitor=cfg.checkpoint_monitor,
        mode="min",
        save_top_k=1,
        enable_version_counter=False,
    )
    last = StepCheckpoint(
        dirpath=ckpt_dir,
        filename="last",
        every_n_train_steps=cfg.optim.checkpoint_every_n_steps,
        save_top_k=1,
        enable_version_counter=False,
    )
    last_epoch = ModelCheckpoint(
        dirpath=ckpt_dir, filename="last", save_on_train_epoch_end=True, save_top_k=1, enable_version_counter=False
    )
    o, t = cfg.optim, cfg.trainer
    trainer = _make_trainer(
        L,
        default_root_dir=out,
        max_epochs=o.max_epochs,
        accelerator=t.accelerator,
        devices=t.devices,
        num_nodes=t.num_nodes,
        strategy=t.strategy,
        precision=t.precision,
        gradient_clip_val=o.grad_clip_norm,
        limit_train_batches=o.limit_train_batches,
        limit_val_batches=o.limit_val_batches,
        logger=CSVLogger(out, name="logs"),  # logs/version_K/metrics.csv, one per (resumed) session
        callbacks=[best, last, last_epoch, LearningRateMonitor("epoch"), StopBelowLr(o.min_lr), *(callbacks or [])],
        plugins=[AtomicCheckpointIO()],
        enable_progress_bar=progress,
        enable_model_summary=False,
        use_distributed_sampler=False,
        log_every_n_steps=log_every_n_steps,
        num_sanity_val_steps=0,
    )
    with contextlib.redirect_stdout(sys.stderr):  # the progress bar is not the caller's stdout (lio train's JSON)
        trainer.fit(module, datamodule=datamodule, ckpt_path=str(ckpt_path) if ckpt_path else None, weights_only=True)
    metrics = {k: float(v) for k, v in trainer.callback_metrics.items() if torch.is_tensor(v) and v.numel() == 1}
    return {
        "global_rank": int(trainer.global_rank),
        "global_step": int(trainer.global_step),
        "epochs": int(trainer.current_epoch),
        "best_checkpoint": str(ckpt_dir / "best.ckpt") if (ckpt_dir / "best.ckpt").exists() else None,
        "last_checkpoint": str(ckpt_dir / "last.ckpt"),
        "metrics": {k: v for k, v in metrics.items() if math.isfinite(v)},
    }
