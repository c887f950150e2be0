"""Cross-validation folds and their networks: ``lio crossval``, and the out-of-fold predictions that
``lio tune``, ``lio calibrate`` and ``lio evaluate`` select on (``--folds``).

The sequences of a data set's ``train`` and ``val`` lists (never ``test``) are dealt into ``k`` seeded folds
(:func:`lio.data.splits.cv_folds`). Fold ``f``'s network is trained on the other folds and predicts fold
``f`` only: every non-test sequence is then scored by a network that never saw it. Early stopping and the
checkpoint choice use fold ``f + 1`` (mod ``k``), held out of ``f``'s training too; with ``k = 2`` there is
no third fold and the network's checkpoint is chosen on its own training fold.

Each fold is a folder ``OUT/folds/<f>/``: ``data/`` (links to the data set's files and a ``splits.json``
with ``train``, ``val`` = the early-stopping fold, ``test`` = the held-out fold) and ``run/`` (``lio train``'s
run folder, resumed when killed, reused when finished). ``OUT/crossval.json`` lists the folds, their
held-out sequences and checkpoints.
"""

from __future__ import annotations

import json
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from lio.errors import LioError
from lio.outputs import atomic_write_json

#: The cross-validation's description in its output folder.
CROSSVAL_FILE = "crossval.json"


@dataclass(frozen=True)
class Fold:
    """One fold: the sequences it holds out (scored with its network), the early-stopping fold's, the
    training sequences, and the network's checkpoint (``None`` until trained)."""

    index: int
    held_out: tuple[str, ...]
    val: tuple[str, ...]
    train: tuple[str, ...]
    checkpoint: Path | None = None
    epochs: int | None = None
    train_wall_s: float | None = None

    def to_json(self, root: Path) -> dict[str, Any]:
        ckpt = None if self.checkpoint is None else str(self.checkpoint.relative_to(root))
        return {
            "index": self.index,
            "held_out": list(self.held_out),
            "val": list(self.val),
            "train": list(self.train),
            "checkpoint": ckpt,
            "epochs": self.epochs,
            "train_wall_s": self.train_wall_s,
        }


@dataclass(frozen=True)
class CrossVal:
    """``crossval.json``: the data set folded, ``k``, the seed, the training config and the folds."""

    data_dir: Path
    k: int
    seed: int
    config: str
    folds: tuple[Fold, ...]
    root: Path  # the folder crossval.json is in (checkpoints are relative to it)

    def to_json(self) -> dict[str, Any]:
        return {
            "data_dir": str(self.data_dir),
            "k": self.k,
            "seed": self.seed,
            "config": self.config,
            "folds": [f.to_json(self.root) for f in self.folds],
        }

    def out_of_fold(self) -> list[tuple[Path, Path]]:
        """``(sequence file, checkpoint of the fold that held it out)`` for every non-test sequence."""
        pairs = []
        for f in self.folds:
            if f.checkpoint is None:
                raise LioError(f"fold {f.index} has no trained network; run lio crossval again", path=self.root)
            pairs += [(self.data_dir / f"{name}.h5", f.checkpoint) for name in f.held_out]
        return pairs


def plan_folds(data_dir: Path, k: int, seed: int) -> list[Fold]:
    """The ``k`` folds of ``data_dir``'s ``train`` + ``val`` sequences (module docstring)."""
    from lio.data.splits import cv_folds, read_splits

    splits = read_splits(data_dir)
    parts = cv_folds(splits["train"] + splits["val"], k, seed)
    folds = []
    for f in range(k):
        val = parts[(f + 1) % k] if k > 2 else parts[1 - f]
        train = [n for g, p in enumerate(parts) if g != f and (k == 2 or g != (f + 1) % k) for n in p]
        folds.append(Fold(f, tuple(parts[f]), tuple(val), tuple(sorted(train))))
    return folds


def _fold_data(data_dir: Path, fold: Fold, folder: Path) -> Path:
    """``folder``: links to the fold's sequence files and its ``splits.json`` (test = the held-out fold)."""
    from lio.data.splits import write_splits

    folder.mkdir(parents=True, exist_ok=True)
    for name in dict.fromkeys(fold.train + fold.val + fold.held_out):
        src, link = (data_dir / f"{name}.h5").resolve(), folder / f"{name}.h5"
        if not src.is_file():
            raise LioError(f"splits.json lists {name!r} but {src.name} is missing", path=data_dir)
        if link.is_symlink() or link.exists():
            link.unlink()
        link.symlink_to(src)
    splits = {"train": list(fold.train), "val": list(fold.val), "test": list(fold.held_out)}
    write_splits(folder, splits, f"cross-validation fold {fold.index}")
    return folder


def _train_fold(config: Any, fold_dir: Path, overrides: list[str], max_epochs: int | None, progress: bool):
    """Train (or resume, or reuse) the fold's network in ``fold_dir/run`` (``run-2``, ... when an earlier run
    there trained another configuration: :func:`lio.run_folders.find_run_dir`); its checkpoint and summary.
    ``config``: a training YAML (or shipped name), or a ``network.train.TrainConfig`` whose data folder is
    replaced by the fold's."""
    import shutil
    from dataclasses import replace

    from lio.run_folders import TRAIN_SUMMARY, find_run_dir
    from network.train import load_train_config, train

    data = (fold_dir / "data").resolve()
    if isinstance(config, str | Path):
        cfg = load_train_config(config, data=data, max_epochs=max_epochs, overrides=overrides)
    else:
        cfg = replace(config, data=replace(config.data, dir=data))
    run, state = find_run_dir(fold_dir, "run", cfg)
    if state == "new" and run.exists():
        shutil.rmtree(run)  # killed before its first checkpoint: nothing to keep
    if state != "done":
        t0 = time.perf_counter()
        summary = train(cfg, run, resume=state == "resume", progress=progress)
        atomic_write_json(run / TRAIN_SUMMARY, {**summary, "wall_s": round(time.perf_counter() - t0, 1)})
    best = run / "checkpoints" / "best.ckpt"
    return (best if best.is_file() else run / "checkpoints" / "last.ckpt"), json.loads(
        (run / TRAIN_SUMMARY).read_text()
    )


def _train_fold_job(job: tuple) -> tuple[int, Path, dict]:
    """One fold's training as a job (locally or on a Dask worker): ``(index, checkpoint, summary)``."""
    index, config, fold_dir, overrides, max_epochs, progress = job
    ckpt, summary = _train_fold(config, fold_dir, overrides, max_epochs, progress)
    return index, ckpt, summary


def _trained_folds(jobs: list[tuple], folds: list[Fold], log: Any) -> Iterator[tuple[int, Path, dict]]:
    """The folds' trainings one after the other here, or all at once on the Dask scheduler of
    ``lio.cluster.scheduler`` (results in completion order)."""
    from lio.cluster import DaskPool, current_scheduler

    def said(f: Fold) -> str:
        return f"training on {len(f.train)}, early stopping on {len(f.val)}, holding out {len(f.held_out)} sequences"

    address = current_scheduler()
    if address is None:
        for job, fold in zip(jobs, folds, strict=True):
            log(f"fold {fold.index + 1}/{len(folds)}: {said(fold)}")
            yield _train_fold_job(job)
        return
    log(
        f"{len(jobs)} folds to the Dask scheduler at {address}: "
        + "; ".join(f"{f.index + 1}: {said(f)}" for f in folds)
    )
    with DaskPool(address) as pool:
        yield from pool.map(_train_fold_job, [(*job[:5], False) for job in jobs])  # no progress bars on workers


def train_folds(
    data_dir: str | Path,
    config: Any,
    out: str | Path,
    *,
    k: int = 5,
    seed: int = 0,
    overrides: list[str] | None = None,
    max_epochs: int | None = None,
    progress: bool = True,
    log: Any = print,
) -> CrossVal:
    """``lio crossval``: the folds of ``data_dir`` and one network per fold trained with ``config`` (a training
    YAML or shipped name, or a ``TrainConfig``) into ``out`` (module docstring); ``crossval.json`` rewritten
    after every fold, so that a killed run loses one fold at most."""
    from lio.resources import config_file

    data_dir, out = Path(data_dir).resolve(), Path(out)
    cfg_path = config_file(config) if isinstance(config, str | Path) else config
    config_name = str(config) if isinstance(config, str | Path) else f"{config.model.name} (lio benchmark)"
    folds = plan_folds(data_dir, k, seed)
    _check_same_folds(out, data_dir, folds)
    out.mkdir(parents=True, exist_ok=True)
    jobs = []
    for fold in folds:
        fold_dir = out / "folds" / str(fold.index)
        _fold_data(data_dir, fold, fold_dir / "data")
        jobs.append((fold.index, cfg_path, fold_dir, list(overrides or []), max_epochs, progress))
    trained: dict[int, Fold] = {}
    for index, ckpt, summary in _trained_folds(jobs, folds, log):
        f = folds[index]
        trained[index] = Fold(
            index, f.held_out, f.val, f.train, ckpt.resolve(), summary.get("epochs"), summary.get("wall_s")
        )
        cv = CrossVal(data_dir, k, seed, config_name, tuple(trained.get(g.index, g) for g in folds), out.resolve())
        atomic_write_json(out / CROSSVAL_FILE, cv.to_json())
    return cv


def _check_same_folds(out: Path, data_dir: Path, folds: list[Fold]) -> None:
    """:class:`LioError` when ``out`` holds an earlier cross-validation of other folds: its fold networks
    trained on other sequences, so continuing there would score sequences with networks that saw them."""
    f = out / CROSSVAL_FILE
    if not f.is_file():
        return
    try:
        doc = json.loads(f.read_text())
        same = Path(doc["data_dir"]) == data_dir and [list(x["held_out"]) for x in doc["folds"]] == [
            list(x.held_out) for x in folds
        ]
    except (OSError, ValueError, KeyError, TypeError):
        same = False
    if not same:
        raise LioError("holds a cross-validation of other folds or data; choose another --out", path=out)


def load_crossval(path: str | Path) -> CrossVal:
    """``crossval.json`` (or the folder holding it), every fold trained and every file present."""
    path = Path(path)
    if path.is_dir() or path.suffix != ".json":
        path = path / CROSSVAL_FILE
    try:
        doc = json.loads(path.read_text())
        root = path.parent.resolve()
        folds = tuple(
            Fold(
                int(f["index"]),
                tuple(f["held_out"]),
                tuple(f["val"]),
                tuple(f["train"]),
                None if f["checkpoint"] is None else root / f["checkpoint"],
                f.get("epochs"),
                f.get("train_wall_s"),
            )
            for f in doc["folds"]
        )
        cv = CrossVal(Path(doc["data_dir"]), int(doc["k"]), int(doc["seed"]), str(doc["config"]), folds, root)
    except OSError as exc:
        raise LioError(f"cannot read: {exc.strerror or exc} (lio crossval writes it)", path=path) from None
    except (ValueError, KeyError, TypeError) as exc:
        raise LioError(f"not a lio crossval file ({type(exc).__name__}: {exc})", path=path) from None
    for seq_file, ckpt in cv.out_of_fold():
        for p in (seq_file, ckpt):
            if not p.is_file():
                raise LioError(f"{p} is missing", path=path)
    return cv


def first_checkpoint(folds: str | Path) -> Path:
    """The first fold's checkpoint: what a command checks its measurement source with (rate, windows) before
    it scores each sequence with its own fold's network."""
    first = load_crossval(folds).folds[0].checkpoint
    assert first is not None  # load_crossval: every fold trained
    return first


def scored_files(
    data_dir: str | Path, split: str, checkpoint: str | Path | None, folds: str | Path | None = None
) -> list[tuple[Path, Path | None]]:
    """The sequences a command scores and the checkpoint each is scored with: ``split``'s with ``checkpoint``
    (``None``: the oracle), or with ``folds`` (a ``crossval.json`` of ``data_dir``) every non-test sequence with
    the network of the fold that held it out."""
    from lio.data.splits import split_files

    if folds is None:
        ckpt = None if checkpoint is None else Path(checkpoint)
        return [(f, ckpt) for f in split_files(data_dir, split)]
    cv = load_crossval(folds)
    if cv.data_dir.resolve() != Path(data_dir).resolve():
        raise LioError(f"the folds are of {cv.data_dir}, not of {data_dir}", path=folds, field="--folds")
    return [(f, c) for f, c in cv.out_of_fold()]
