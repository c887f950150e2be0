"""Cross-validation folds (``lio crossval``) and selection on out-of-fold predictions (``--folds`` of
``lio tune`` and ``lio calibrate``): every non-test sequence is scored with a network that never trained on
it, and the test split is never folded."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from conftest import tiny_train_doc

from lio.cli import main
from lio.crossval import CROSSVAL_FILE, load_crossval, plan_folds, train_folds
from lio.data.simulator import simulate_dataset
from lio.data.splits import cv_folds, read_splits
from lio.errors import LioError

TINY = tiny_train_doc(lr=1.0e-3, max_epochs=1, nll_start_epoch=1, limit_train_batches=3, limit_val_batches=2)


def _main(args: list[str]) -> int:
    with pytest.raises(SystemExit) as e:
        main(args)
    return int(e.value.code or 0)


@pytest.mark.parametrize("n, k", [(7, 3), (38, 5), (2, 2), (5, 5)])
def test_cv_folds_partition_the_sequences(n, k):
    names = [f"s{i:02d}" for i in range(n)]
    folds = cv_folds(names, k, seed=1)
    flat = [x for f in folds for x in f]
    assert sorted(flat) == names and len(set(flat)) == n
    assert max(map(len, folds)) - min(map(len, folds)) <= 1
    assert folds == cv_folds(list(reversed(names)), k, seed=1)  # the order given does not matter
    if n > k:
        assert cv_folds(names, k, seed=2) != folds


def test_cv_folds_refuse_impossible_k():
    with pytest.raises(LioError, match="2 <= folds <= 3"):
        cv_folds(["a", "b", "c"], 4)
    with pytest.raises(LioError, match="folds"):
        cv_folds(["a", "b", "c"], 1)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    d = tmp_path_factory.mktemp("cv") / "data"
    simulate_dataset(d, n_sequences=8, duration_s=20.0, seed=5, progress=False)
    return d


def test_plan_folds_hold_out_and_stop_on_other_folds(data):
    splits = read_splits(data)
    pool = set(splits["train"] + splits["val"])
    for k in (2, 3):
        folds = plan_folds(data, k, seed=0)
        assert sorted(x for f in folds for x in f.held_out) == sorted(pool)  # each non-test sequence once
        for f in folds:
            assert not set(f.held_out) & set(f.train) and not set(f.held_out) & set(f.val)
            assert not (set(f.train) | set(f.val) | set(f.held_out)) & set(splits["test"])
            if k > 2:
                assert not set(f.val) & set(f.train)  # early stopping on a fold it does not train on
            assert set(f.train) | set(f.val) | set(f.held_out) == pool


@pytest.fixture(scope="module")
def crossval(data, tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("cvout")
    cfg = root / "tiny.yaml"
    cfg.write_text(yaml.safe_dump(TINY))
    out = root / "cv"
    assert _main(["crossval", str(cfg), "--data", str(data), "--folds", "3", "--out", str(out)]) == 0
    return out


def test_crossval_trains_one_network_per_fold_on_the_other_folds(crossval, data):
    cv = load_crossval(crossval)
    assert cv.k == 3 and len(cv.folds) == 3
    for f in cv.folds:
        assert f.checkpoint is not None and f.checkpoint.is_file()
        fold_splits = read_splits(crossval / "folds" / str(f.index) / "data")
        run_cfg = yaml.safe_load((crossval / "folds" / str(f.index) / "run" / "config.yaml").read_text())
        assert Path(run_cfg["data"]["dir"]).resolve() == (crossval / "folds" / str(f.index) / "data").resolve()
        assert fold_splits["test"] == list(f.held_out) and fold_splits["train"] == list(f.train)
    pairs = cv.out_of_fold()
    splits = read_splits(data)
    assert sorted(p.stem for p, _ in pairs) == sorted(splits["train"] + splits["val"])
    assert len({c for _, c in pairs}) == 3


def test_crossval_again_reuses_the_finished_folds(crossval, data):
    ckpts = [f.checkpoint for f in load_crossval(crossval).folds]
    stamps = [c.stat().st_mtime_ns for c in ckpts]
    tiny = crossval.parent / "tiny.yaml"
    cv = train_folds(data, tiny, crossval, k=3, log=lambda m: None, progress=False)
    assert [f.checkpoint for f in cv.folds] == ckpts
    assert [c.stat().st_mtime_ns for c in ckpts] == stamps
    other = crossval / "other.yaml"  # another recipe: trained beside the first, which stays
    other.write_text(yaml.safe_dump({**TINY, "optim": {**TINY["optim"], "lr": 2.0e-3}}))
    cv2 = train_folds(data, other, crossval, k=3, log=lambda m: None, progress=False)
    assert all(f.checkpoint.parent.parent.name == "run-2" for f in cv2.folds) and all(c.is_file() for c in ckpts)


def test_crossval_refuses_a_folder_of_other_folds(crossval, data, tmp_path):
    tiny = crossval.parent / "tiny.yaml"
    with pytest.raises(LioError, match="other folds"):
        train_folds(data, tiny, crossval, k=2, log=lambda m: None, progress=False)
    with pytest.raises(LioError, match="other folds"):
        train_folds(data, tiny, crossval, k=3, seed=7, log=lambda m: None, progress=False)


def test_tune_and_calibrate_on_the_folds(crossval, data, tmp_path):
    out = tmp_path / "tune"
    args = ["tune", str(data), "--folds", str(crossval), "--methods", "ekf", "--trials", "2", "--out", str(out)]
    assert _main([*args, "--workers", "1"]) == 0
    tuning = json.loads((out / "tuning.json").read_text())
    oof = sorted(p.stem for p, _ in load_crossval(crossval).out_of_fold())
    assert tuning["split"] == "out-of-fold" and sorted(tuning["sequences"]) == oof
    assert tuning["folds"] == str(crossval)
    cal = tmp_path / "cal.yaml"
    assert _main(["calibrate", str(data), "--folds", str(crossval), "--out", str(cal)]) == 0
    doc = yaml.safe_load(cal.read_text())
    assert set(doc) == {"network_calibration", "ekf", "smoother"} and "the folds of" in cal.read_text().splitlines()[0]


def test_evaluate_on_the_folds_scores_each_sequence_with_its_folds_network(crossval, data, tmp_path):
    out = tmp_path / "ev"
    args = ["evaluate", str(data), "--folds", str(crossval), "--methods", "network,motionless", "--out", str(out)]
    assert _main([*args, "--workers", "1"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    pairs = load_crossval(crossval).out_of_fold()
    assert summary["split"] == "out-of-fold" and summary["sequences"] == len(pairs)
    assert sorted(s["sequence"] for s in summary["per_sequence"]) == sorted(p.stem for p, _ in pairs)


def test_folds_refused_with_a_checkpoint_or_another_data_set(crossval, data, tmp_path, capsys):
    ckpt = str(load_crossval(crossval).folds[0].checkpoint)
    assert _main(["tune", str(data), "--folds", str(crossval), "--checkpoint", ckpt, "--out", str(tmp_path / "t")]) == 2
    assert "not both" in capsys.readouterr().err
    other = tmp_path / "other"
    other.mkdir()
    (other / "splits.json").write_text((data / "splits.json").read_text())
    assert _main(["calibrate", str(other), "--folds", str(crossval)]) == 2
    assert "the folds are of" in capsys.readouterr().err
    assert _main(["calibrate", str(data), "--folds", str(tmp_path / "missing")]) == 2
    assert (tmp_path / "missing" / CROSSVAL_FILE).name in capsys.readouterr().err
