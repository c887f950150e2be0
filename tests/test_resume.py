"""``lio train --resume`` reproduces the uninterrupted run: the final weights (rtol 1e-5) and the
learning-rate schedule, from any ``last.ckpt`` the run writes and after a real SIGKILL."""

from __future__ import annotations

import csv
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import lightning as L
import pytest
import torch
import yaml
from conftest import tiny_train_doc

from lio.data.simulator import simulate_dataset
from network.train import AtomicCheckpointIO, TrainConfig, load_train_config, prepare_run_dir, train

REPO = Path(__file__).resolve().parents[1]

# 11 batches an epoch, a step checkpoint every 4 steps; lr 1e-2 with patience 0 makes the plateau
# scheduler cut the lr twice in 6 epochs, so a skipped or late scheduler step changes the weights
TINY = {
    **tiny_train_doc(lr=1.0e-2, max_epochs=6, nll_start_epoch=1, plateau_patience=0, checkpoint_every_n_steps=4),
    "trainer": {"accelerator": "cpu", "threads": 1},
}


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    """A simulated 4 x 10 s data set (two training sequences) and the tiny config beside it."""
    root = tmp_path_factory.mktemp("resume")
    simulate_dataset(root / "data", n_sequences=4, duration_s=10.0, seed=3, progress=False)
    (root / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    return root


def _config(root: Path, **data) -> TrainConfig:
    cfg = load_train_config(root / "tiny.yaml", data=root / "data")
    return replace(cfg, data=replace(cfg.data, **data))


@pytest.fixture(scope="module")
def setup(data) -> tuple[Path, TrainConfig, Path]:
    """The uninterrupted run, with a copy of every ``last.ckpt`` it wrote in ``snapshots/``."""
    cfg = _config(data)
    snaps = data / "snapshots"
    snaps.mkdir()
    train(cfg, data / "full", progress=False, callbacks=[_CopyLastCheckpoint(data / "full", snaps)])
    return data, cfg, data / "full"


class _CopyLastCheckpoint(L.Callback):
    """Copies every new ``last.ckpt`` into ``dest`` (checked at the hooks that follow a save)."""

    def __init__(self, run: Path, dest: Path) -> None:
        self.path, self.dest, self.seen = run / "checkpoints" / "last.ckpt", dest, None

    def _copy(self, *args) -> None:
        if self.path.is_file() and (key := (self.path.stat().st_ino, self.path.stat().st_mtime_ns)) != self.seen:
            self.seen = key
            shutil.copy(self.path, self.dest / f"{len(list(self.dest.iterdir())):03d}.ckpt")

    on_train_batch_start = on_train_epoch_start = on_train_epoch_end = on_train_end = _copy


def _checkpoint(run: Path) -> dict:
    return torch.load(run / "checkpoints" / "last.ckpt", map_location="cpu", weights_only=True)


def _assert_same_weights(a: dict, b: dict) -> None:
    assert a["global_step"] == b["global_step"] and a["epoch"] == b["epoch"]
    for k, v in a["state_dict"].items():
        torch.testing.assert_close(b["state_dict"][k], v, rtol=1e-5, atol=1e-7, msg=k)
    sa, sb = a["lr_schedulers"][0], b["lr_schedulers"][0]
    assert (sb["last_epoch"], sb["_last_lr"], sb["num_bad_epochs"]) == (
        sa["last_epoch"],
        sa["_last_lr"],
        sa["num_bad_epochs"],
    )


def _logged(run: Path, column: str, key: str) -> dict[int, float]:
    """``column`` by ``key`` (step or epoch) over every session's metrics.csv; sessions must agree."""
    out: dict[int, float] = {}
    for f in sorted((run / "logs").glob("version_*/metrics.csv")):
        for row in csv.DictReader(f.open()):
            if row.get(column):
                k, v = int(row[key]), float(row[column])
                assert out.setdefault(k, v) == pytest.approx(v, rel=1e-5), (f, k)
    return out


def _lr_schedule(run: Path) -> dict[int, float]:
    return _logged(run, "lr-Adam", "step")


@pytest.mark.slow
def test_resume_from_every_last_checkpoint_gives_the_uninterrupted_run(setup, tmp_path):
    root, cfg, full = setup
    want = _checkpoint(full)
    assert sorted(set(_lr_schedule(full).values())) == [1e-4, 1e-3, 1e-2]  # the scheduler did cut twice
    snaps = sorted((root / "snapshots").iterdir())
    assert len(snaps) >= 15
    for snap in snaps:
        run = tmp_path / snap.stem
        (run / "checkpoints").mkdir(parents=True)
        shutil.copy(snap, run / "checkpoints" / "last.ckpt")
        train(cfg, run, resume=True, progress=False)
        _assert_same_weights(want, _checkpoint(run))


def _start(root: Path, out: Path, *extra: str) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "MKL_NUM_THREADS": "1", "PYTHONPATH": str(REPO)}
    cmd = [sys.executable, "-m", "lio.cli", "train", str(root / "tiny.yaml"), "--data", str(root / "data")]
    return subprocess.Popen(
        [*cmd, "--out", str(out), *extra], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _kill_when(proc: subprocess.Popen, run: Path, ready: Callable[[dict], bool]) -> dict:
    """SIGKILL ``proc`` once its ``last.ckpt`` satisfies ``ready``; return the checkpoint left."""
    path, deadline = run / "checkpoints" / "last.ckpt", time.monotonic() + 300
    while time.monotonic() < deadline and proc.poll() is None:
        try:
            if path.is_file() and ready(torch.load(path, map_location="cpu", weights_only=True)):
                break
        except Exception:  # caught between the file's replacement and its last byte: look again
            pass
        time.sleep(0.02)
    assert proc.poll() is None, proc.communicate()[1][-3000:]
    proc.send_signal(signal.SIGKILL)
    proc.communicate()
    assert proc.returncode == -signal.SIGKILL
    return _checkpoint(run)


def _epoch_done(ckpt: dict) -> bool:
    """Whether ``ckpt`` was written at an epoch's end (after its validation)."""
    progress = ckpt["loops"]["fit_loop"]["epoch_progress"]["current"]
    return progress["processed"] == progress["started"]


@pytest.mark.slow
def test_sigkill_twice_and_resume_gives_the_uninterrupted_run(setup):
    root, _, full = setup
    run = root / "killed"
    # inside epoch 2 (the first checkpoint there is a step checkpoint), then at the end of epoch 3
    # (that checkpoint lives for 4 steps; should the poll miss it, inside epoch 5)
    first = _kill_when(_start(root, run), run, lambda c: c["epoch"] >= 2)
    second = _kill_when(
        _start(root, run, "--resume"), run, lambda c: (c["epoch"] >= 3 and _epoch_done(c)) or c["epoch"] >= 5
    )
    assert second["global_step"] > first["global_step"]
    done = _start(root, run, "--resume")
    _, err = done.communicate(timeout=300)
    assert done.returncode == 0, err[-3000:]
    _assert_same_weights(_checkpoint(full), _checkpoint(run))
    assert _lr_schedule(run) == _lr_schedule(full)
    val_full, val_run = _logged(full, "val_nll", "epoch"), _logged(run, "val_nll", "epoch")
    assert val_run.keys() == val_full.keys() and val_run == pytest.approx(val_full, rel=1e-5)


def _at_epoch_end(ckpt: Path) -> bool:
    return _epoch_done(torch.load(ckpt, map_location="cpu", weights_only=True))


@pytest.mark.slow
def test_resume_with_loader_workers(setup, tmp_path):
    """Loader workers copy the dataset's epoch when they start: resumed at an epoch's end and inside
    one, a run with a worker gives the weights of the run without."""
    root, _, full = setup
    snaps = sorted((root / "snapshots").iterdir())
    picks = [next(s for s in snaps[3:] if _at_epoch_end(s)), next(s for s in snaps[3:] if not _at_epoch_end(s))]
    for snap in picks:
        run = tmp_path / snap.stem
        (run / "checkpoints").mkdir(parents=True)
        shutil.copy(snap, run / "checkpoints" / "last.ckpt")
        train(_config(root, num_workers=1), run, resume=True, progress=False)
        _assert_same_weights(_checkpoint(full), _checkpoint(run))


class _RecordEpochs(L.Callback):
    def __init__(self) -> None:
        self.rows: list[tuple[int, int, int, list[int]]] = []

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
        sampler = trainer.train_dataloader.batch_sampler
        self.rows.append((trainer.current_epoch, sampler.epoch, sampler.dataset.epoch, batch["start"].tolist()))


def test_every_epoch_draws_its_own_permutation_and_augmentation(data, tmp_path):
    cfg = _config(data)
    cfg = replace(cfg, optim=replace(cfg.optim, max_epochs=3, limit_train_batches=2, limit_val_batches=1))
    rec = _RecordEpochs()
    train(cfg, tmp_path / "run", progress=False, callbacks=[rec])
    assert [r[:3] for r in rec.rows] == [(e, e, e) for e in range(3) for _ in range(2)]
    firsts = [r[3] for r in rec.rows[::2]]
    assert firsts[0] != firsts[1] != firsts[2] != firsts[0]


def test_a_torn_checkpoint_write_leaves_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "run" / "checkpoints" / "last.ckpt"
    AtomicCheckpointIO().save_checkpoint({"state_dict": {}, "loops": {}, "global_step": 1}, path)

    def torn(obj, f) -> None:
        f.write(b"PK\x03\x04 cut here")  # the checkpoint is built in memory, then written in one piece
        raise KeyboardInterrupt

    monkeypatch.setattr(torch, "save", torn)
    with pytest.raises(KeyboardInterrupt):
        AtomicCheckpointIO().save_checkpoint({"global_step": 2}, path)
    assert torch.load(path, weights_only=True)["global_step"] == 1
    assert list(path.parent.iterdir()) == [path]
    # a SIGKILL leaves the temporary sibling: --resume removes it
    stale = path.with_name(".last.ckpt.123.abcd1234.tmp.ckpt")
    stale.write_bytes(b"PK\x03\x04 cut here")
    assert prepare_run_dir(tmp_path / "run", resume=True) == path and not stale.exists()


class _Jitter(L.Callback):
    """Stands in for a model that draws random numbers while training (dropout): a torch.randn
    nudge of the weights after every step."""

    def on_train_batch_end(self, trainer, pl_module, *args) -> None:
        with torch.no_grad():
            for p in pl_module.parameters():
                p.add_(1e-3 * torch.randn_like(p))


@pytest.mark.slow
def test_resume_continues_torchs_random_stream(data, tmp_path):
    cfg = _config(data)
    cfg = replace(cfg, optim=replace(cfg.optim, max_epochs=2))
    snaps = tmp_path / "snapshots"
    snaps.mkdir()
    train(cfg, tmp_path / "full", progress=False, callbacks=[_Jitter(), _CopyLastCheckpoint(tmp_path / "full", snaps)])
    mid = [s for s in sorted(snaps.iterdir()) if not _at_epoch_end(s)]
    for snap in (mid[0], mid[-1]):  # in the first and in the second epoch
        run = tmp_path / snap.stem
        (run / "checkpoints").mkdir(parents=True)
        shutil.copy(snap, run / "checkpoints" / "last.ckpt")
        train(cfg, run, resume=True, progress=False, callbacks=[_Jitter()])
        _assert_same_weights(_checkpoint(tmp_path / "full"), _checkpoint(run))


@pytest.mark.slow
def test_a_run_stopped_by_min_lr_stays_stopped_on_resume(data, tmp_path):
    """The paper's stop (lr < min_lr) ends the run early; resumed from its last checkpoint, it ends too."""
    cfg = _config(data)
    cfg = replace(cfg, optim=replace(cfg.optim, min_lr=0.5 * cfg.optim.lr))
    first = train(cfg, tmp_path / "run", progress=False)
    assert first["epochs"] < cfg.optim.max_epochs
    again = train(cfg, tmp_path / "run", resume=True, progress=False)
    assert (again["global_step"], again["epochs"]) == (first["global_step"], first["epochs"])
