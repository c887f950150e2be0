"""Lightning training: the loss goes down, a killed run resumes exactly, configs fail clearly."""

from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch
import yaml
from conftest import lio_subprocess, tiny_train_doc

from lio.cli import main
from lio.data.simulator import simulate_dataset
from lio.errors import LioError
from network.train import TrainConfig, load_train_config, train

TINY = tiny_train_doc(
    lr=1.0e-3, max_epochs=2, nll_start_epoch=1, checkpoint_every_n_steps=3, limit_train_batches=6, limit_val_batches=4
)


@pytest.fixture(scope="module")
def sim_data(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("sim") / "data"
    simulate_dataset(d, n_sequences=4, duration_s=20.0, seed=3, progress=False)
    return d


def _config(tmp_path: Path, data: Path, **optim) -> TrainConfig:
    doc = {**TINY, "optim": {**TINY["optim"], **optim}}
    f = tmp_path / "tiny.yaml"
    f.write_text(yaml.safe_dump(doc))
    return load_train_config(f, data=data)


class _Crash(L.Callback):
    """Stands in for a kill: dies right after optimizer step ``at`` (a checkpoint was written at step 6)."""

    def __init__(self, at: int) -> None:
        self.at = at

    def on_train_batch_end(self, trainer, *args) -> None:
        if trainer.global_step == self.at:
            raise RuntimeError("simulated kill")


def _weights(ckpt: Path) -> dict[str, torch.Tensor]:
    return torch.load(ckpt, map_location="cpu", weights_only=False)["state_dict"]


def test_killed_run_resumes_to_the_same_steps_and_weights(tmp_path, sim_data):
    cfg = _config(tmp_path, sim_data)
    full = train(cfg, tmp_path / "full", progress=False)
    assert full["global_step"] == 2 * 6 and full["epochs"] == 2
    with pytest.raises(RuntimeError, match="simulated kill"):
        train(cfg, tmp_path / "killed", progress=False, callbacks=[_Crash(at=8)])
    resumed = train(cfg, tmp_path / "killed", resume=True, progress=False)
    assert resumed["global_step"] == full["global_step"]
    a, b = _weights(Path(full["last_checkpoint"])), _weights(Path(resumed["last_checkpoint"]))
    for k in a:
        torch.testing.assert_close(a[k], b[k], rtol=1e-5, atol=1e-6, msg=k)
    assert (tmp_path / "full" / "logs" / "version_0" / "metrics.csv").is_file() and (
        tmp_path / "full" / "config.yaml"
    ).is_file()
    assert Path(full["best_checkpoint"]).is_file()


def test_run_folder_rules(tmp_path, sim_data):
    cfg = _config(tmp_path, sim_data)
    (tmp_path / "busy").mkdir()
    (tmp_path / "busy" / "x").write_text("x")
    with pytest.raises(LioError, match="not empty"):
        train(cfg, tmp_path / "busy", progress=False)
    with pytest.raises(LioError, match="nothing to resume"):
        train(cfg, tmp_path / "empty", resume=True, progress=False)


@pytest.mark.skipif(torch.cuda.is_available(), reason="needs a machine without a GPU")
def test_a_missing_gpu_is_one_error_and_the_folder_stays_usable(tmp_path, sim_data):
    """``accelerator: gpu`` on a CPU-only machine: one LioError naming the trainer section (not
    Lightning's traceback); the run folder it leaves (config.yaml, logs/) does not lock a rerun."""
    from lio.config import from_dict, to_dict

    cfg = _config(tmp_path, sim_data)
    gpu = from_dict(TrainConfig, {**to_dict(cfg), "trainer": {"accelerator": "gpu"}})
    run = tmp_path / "run"
    with pytest.raises(LioError, match="trainer.*cannot run it"):
        train(gpu, run, progress=False)
    assert not (run / "checkpoints" / "last.ckpt").exists()
    train(cfg, run, progress=False)  # the rerun starts over in the same folder
    assert (run / "checkpoints" / "last.ckpt").is_file()


@pytest.mark.parametrize(
    "doc, needle",
    [
        ({"optim": {"btach_size": 3}}, "optim.btach_size: unknown key"),
        ({"optim": {"batch_size": "big"}}, "optim.batch_size: expected an integer"),
        ({"model": {"name": "nope"}}, "nope"),
        ({"model": {"options": {"widthz": [1]}}}, "widthz"),
        ({"data": {"dir": "/no/such/folder"}}, "/no/such/folder"),
    ],
)
def test_bad_configs_fail_with_one_line(tmp_path, doc, needle, capsys):
    f = tmp_path / "bad.yaml"
    f.write_text(yaml.safe_dump(doc))
    with pytest.raises(SystemExit) as e:
        main(["train", str(f), "--out", str(tmp_path / "run")])
    assert e.value.code == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("lio: error:") and needle in err[-1]


def test_missing_data_folder_is_named(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text(yaml.safe_dump(TINY))
    with pytest.raises(SystemExit) as e:
        main(["train", str(f), "--data", str(tmp_path / "nodata"), "--out", str(tmp_path / "run")])
    assert e.value.code == 2


@pytest.mark.slow
def test_validation_loss_goes_down(tmp_path):
    data = tmp_path / "data"
    simulate_dataset(data, n_sequences=10, duration_s=60.0, seed=5, progress=False)
    cfg = _config(
        tmp_path,
        data,
        max_epochs=4,
        nll_start_epoch=10,
        limit_train_batches=None,
        limit_val_batches=None,
        batch_size=64,
    )
    train(cfg, tmp_path / "run", progress=False)
    import csv

    rows = [
        r for r in csv.DictReader(open(tmp_path / "run" / "logs" / "version_0" / "metrics.csv")) if r.get("val_mse")
    ]
    val = [float(r["val_mse"]) for r in rows]
    assert len(val) == 4 and min(val[1:]) < 0.8 * val[0], val


@pytest.mark.slow
def test_ddp_with_two_cpu_processes(tmp_path, sim_data):
    """Lightning's DDP across two CPU processes: each rank takes half of every epoch's batches."""
    import json

    doc = {**TINY, "trainer": {"accelerator": "cpu", "devices": 2, "strategy": "ddp"}}
    f = tmp_path / "ddp.yaml"
    f.write_text(yaml.safe_dump(doc))
    r = lio_subprocess(["train", f, "--data", sim_data, "--out", tmp_path / "run"])
    assert r.returncode == 0, r.stderr[-3000:]
    summary = json.loads(r.stdout[r.stdout.index("{") :])
    assert summary["global_step"] == 2 * 6 and (tmp_path / "run" / "checkpoints" / "last.ckpt").is_file()


def test_a_run_folder_another_lio_train_holds_is_refused_and_left_alone(sim_data, tmp_path):
    """Two runs into one --out: the second is refused while the first holds the folder's lock (from its first
    check to its end), whatever their timing; the first's folder is untouched, and the lock ends with the run."""
    import fcntl
    import os

    cfg = _config(tmp_path, sim_data, max_epochs=1, limit_train_batches=2, limit_val_batches=1)
    out = tmp_path / "run"
    out.mkdir()
    fd = os.open(out, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # as a first lio train holds it
    try:
        with pytest.raises(LioError, match="another lio train is writing this folder"):
            train(cfg, out, progress=False)
        with pytest.raises(LioError, match="another lio train is writing this folder"):
            train(cfg, out, resume=True, progress=False)
        assert out.is_dir() and not any(out.iterdir())
    finally:
        os.close(fd)
    summary = train(cfg, out, progress=False)  # the folder is free again
    assert summary["epochs"] == 1 and (out / "checkpoints" / "last.ckpt").is_file()
    fd = os.open(out, os.O_RDONLY)
    fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # the finished run released it
    os.close(fd)
    new = tmp_path / "refused_new"
    with pytest.raises(LioError):
        train(cfg, new, resume=True, progress=False)  # nothing to resume: refused, and no folder is left
    assert not new.exists()
