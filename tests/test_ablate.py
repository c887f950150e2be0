"""lio ablate: models x data sets x estimators in one table, checked against lio evaluate's scoring."""

from __future__ import annotations

import contextlib
import io
import json
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import tiny_train_doc
from PIL import Image

from lio.ablation import ablation_table, find_run_dir, load_ablation_config, run_ablation, write_radar_plots
from lio.cli import main
from lio.data.sequence import read_sequence
from lio.data.simulator import simulate_dataset
from lio.errors import LioError
from lio.metrics import length_normalised, path_length_m, score_trajectory
from lio.trajectory import read_tum
from network.train import load_train_config, train

TINY = tiny_train_doc(
    lr=1.0e-3, max_epochs=2, nll_start_epoch=0, checkpoint_every_n_steps=3, limit_train_batches=3, limit_val_batches=2
)
METHODS = ["network", "ekf", "smoother"]


@pytest.fixture(scope="module", autouse=True)
def one_torch_thread():
    """Tiny models gain nothing from a second thread; on a busy 2-core machine it costs several-fold."""
    import torch

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def exp_dir(tmp_path_factory) -> Path:
    """A folder with a tiny data set, a given checkpoint and an experiment file using relative paths."""
    d = tmp_path_factory.mktemp("ablate")
    simulate_dataset(d / "data", n_sequences=4, duration_s=20.0, seed=3, progress=False)
    simulate_dataset(d / "data100", n_sequences=3, duration_s=5.0, seed=1, imu_rate_hz=100.0, progress=False)
    (d / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    train(load_train_config(d / "tiny.yaml", data=d / "data"), d / "given_run", progress=False)
    _write_exp(d / "exp.yaml")
    return d


def _write_exp(path: Path, **changes) -> Path:
    doc = {
        "datasets": [{"name": "sim", "dir": "data", "split": "test"}],
        "methods": METHODS,
        "models": [
            {"name": "given", "checkpoint": "given_run/checkpoints/best.ckpt"},
            {"name": "no_agu", "train": "tiny.yaml", "model": "ionext_no_agu", "max_epochs": 1},
        ],
        "workers": 1,
        "runs_dir": "runs",
    }
    doc.update(changes)
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


@pytest.fixture(scope="module")
def ablated(exp_dir) -> tuple[Path, str]:
    """``lio ablate exp.yaml`` through the CLI: the output folder and what it printed on stderr."""
    out, err = exp_dir / "out", io.StringIO()
    with contextlib.redirect_stderr(err), pytest.raises(SystemExit) as e:
        main(["ablate", str(exp_dir / "exp.yaml"), "--out", str(out)])
    assert e.value.code == 0, err.getvalue()[-2000:]
    return out, err.getvalue()


def test_numbers_are_the_evaluation_of_each_model(ablated, exp_dir):
    out, err = ablated
    result = json.loads((out / "ablation.json").read_text())
    test = json.loads((exp_dir / "data" / "splits.json").read_text())["test"]
    entry = result["datasets"]["sim"]
    assert entry["sequences"] == len(test) and set(entry["models"]) == {"given", "no_agu"}
    for model in ("given", "no_agu"):
        summary = json.loads((out / "evaluate" / "sim" / model / "summary.json").read_text())
        assert entry["models"][model]["methods"] == {
            m: {k: summary["methods"][m][k] for k in ("ate_norm", "rte_norm", "ale_norm")} for m in METHODS
        }
        # independent truth: rescore every written trajectory against the sequence's ground truth
        rows = {m: [] for m in METHODS}
        for name in test:
            gt = read_sequence(exp_dir / "data" / f"{name}.h5").gt
            scores = {
                m: score_trajectory(
                    *(lambda t: (t.t_s, t.p_w_m))(
                        read_tum(out / "evaluate" / "sim" / model / "sequences" / name / f"{m}.tum")
                    ),
                    gt.t_s,
                    gt.p_w_m,
                )
                for m in METHODS
            }
            length = path_length_m(gt.t_s, gt.p_w_m)  # the normaliser: the ground truth alone
            for m in METHODS:
                rows[m].append({"length_m": length, **{k: scores[m][k] for k in ("ate_m", "rte_m", "ale_m")}})
        for m in METHODS:
            norm = length_normalised(rows[m])
            for k in ("ate_norm", "rte_norm", "ale_norm"):
                assert entry["models"][model]["methods"][m][k] == pytest.approx(norm[k], rel=1e-4), (model, m, k)
        assert entry["total_length_m"] == pytest.approx(norm["total_length_m"], rel=1e-6)
    assert entry["models"]["given"]["checkpoint"] == str(exp_dir / "given_run" / "checkpoints" / "best.ckpt")
    assert Path(entry["models"]["no_agu"]["checkpoint"]).is_file()  # kept in runs_dir
    for needle in ("training ionext_no_agu", "given on sim: evaluating", "no_agu on sim: evaluating"):
        assert needle in err


def test_table_has_every_row_and_the_plot_is_an_image(ablated):
    out, _ = ablated
    result = json.loads((out / "ablation.json").read_text())
    md = (out / "ablation.md").read_text()
    assert "| model | method | sim ATE | sim RTE | sim ALE |" in md
    for model in ("given", "no_agu"):
        for m in METHODS:
            line = next(ln for ln in md.splitlines() if ln.startswith(f"| {model} | {m} |"))
            v = result["datasets"]["sim"]["models"][model]["methods"][m]
            cells = [c.strip("* ") for c in line.strip("|").split("|")[2:]]
            assert cells == [f"{100 * v[k]:.2f}" for k in ("ate_norm", "rte_norm", "ale_norm")]
    with Image.open(out / "radar_sim.png") as im:
        im.verify()
        assert im.format == "PNG" and min(im.size) > 200
    assert not (out / "radar_ate.png").exists()  # the per-metric layout needs three data sets
    assert not list(out.parent.glob(".out.partial-*"))


def test_three_data_sets_give_the_papers_radar_layout(tmp_path):
    rng = np.random.default_rng(0)
    result = {
        "methods": ["network", "ekf"],
        "models": ["a", "b"],
        "datasets": {
            d: {
                "dir": d,
                "split": "test",
                "sequences": 2,
                "total_length_m": 100.0,
                "models": {
                    m: {
                        "methods": {
                            k: {
                                "ate_norm": rng.uniform(0.01, 0.1),
                                "rte_norm": rng.uniform(0.01, 0.1),
                                "ale_norm": float("nan") if (d, m, k) == ("r", "b", "ekf") else 0.02,
                            }
                            for k in ("network", "ekf")
                        }
                    }
                    for m in ("a", "b")
                },
            }
            for d in ("p", "q", "r")
        },
    }
    paths = write_radar_plots(tmp_path, result)
    assert sorted(p.name for p in paths) == [
        "radar_ale.png",
        "radar_ate.png",
        "radar_p.png",
        "radar_q.png",
        "radar_r.png",
        "radar_rte.png",
    ]
    for p in paths:
        with Image.open(p) as im:
            im.verify()
    md = ablation_table(result)
    assert len([ln for ln in md.splitlines() if ln.startswith(("| a |", "| b |"))]) == 4 and "nan" in md


def test_an_identical_run_in_runs_dir_is_reused(ablated, exp_dir, monkeypatch):
    import network.train

    def no_training(*a, **k):
        raise AssertionError("retrained")

    monkeypatch.setattr(network.train, "train", no_training)
    lines: list[str] = []
    r = run_ablation(exp_dir / "exp.yaml", exp_dir / "out2", progress=False, log=lines.append).to_json()
    first = json.loads((ablated[0] / "ablation.json").read_text())
    assert r["datasets"]["sim"]["models"] == first["datasets"]["sim"]["models"]
    assert any("reusing ionext_no_agu" in ln for ln in lines), lines


def test_find_run_dir_skips_a_different_config(tmp_path):
    cfg = load_train_config(_tiny(tmp_path), data=tmp_path)
    (tmp_path / "runs" / "m").mkdir(parents=True)
    (tmp_path / "runs" / "m" / "config.yaml").write_text("model: {name: other}\n")
    assert find_run_dir(tmp_path / "runs", "m", cfg) == (tmp_path / "runs" / "m-2", "new")


def _tiny(folder: Path) -> Path:
    (folder / "tiny.yaml").write_text(yaml.safe_dump(TINY))
    return folder / "tiny.yaml"


@pytest.mark.parametrize(
    "change, needle",
    [
        ({"modles": []}, "modles: unknown key"),
        ({"datasets": [{"name": "sim", "dir": "data", "spilt": "test"}]}, "datasets[0].spilt: unknown key"),
        ({"methods": ["network", "ukf"]}, "unknown method 'ukf'"),
        ({"methods": ["ekf", "ekf"]}, "listed twice"),
        ({"models": [{"name": "a", "checkpoint": "missing.ckpt"}]}, "no such checkpoint"),
        ({"models": [{"name": "a", "checkpoint": 3}]}, "models[0].checkpoint: expected a path or a mapping"),
        ({"models": [{"name": "a", "train": "tiny.yaml", "model": "nope"}]}, "unknown model 'nope'"),
        ({"models": [{"name": "a", "train": "tiny.yaml", "options": {"widthz": 1}}]}, "widthz"),
        ({"models": [{"name": "a", "train": "no_such.yaml"}]}, "no such training config"),
        ({"models": [{"name": "a"}]}, "no checkpoint for data set 'sim'"),
        ({"models": [{"name": "a", "checkpoint": {"simm": "given_run/checkpoints/best.ckpt"}}]}, "'simm'"),
        ({"models": [{"name": "a", "train": "tiny.yaml"}, {"name": "a", "train": "tiny.yaml"}]}, "duplicate name 'a'"),
        ({"datasets": [{"name": "sim", "dir": "nodata"}]}, "does not exist"),
        ({"datasets": [{"name": "sim", "dir": "data", "split": "nosuch"}]}, "split 'nosuch'"),
        ({"filter_config": "nofilter.yaml"}, "no such filter config"),
        ({"datasets": [{"name": "sim", "dir": "data"}, {"name": "slow", "dir": "data100"}]}, "IMU rate 100 Hz"),
    ],
)
def test_bad_experiments_fail_before_any_work(exp_dir, tmp_path, monkeypatch, change, needle, capsys):
    import lio.evaluation
    import network.train

    def heavy(*a, **k):
        raise AssertionError("heavy work started before validation finished")

    monkeypatch.setattr(network.train, "train", heavy)
    monkeypatch.setattr(lio.evaluation, "evaluate", heavy)
    exp = _write_exp(exp_dir / f"bad_{tmp_path.name}.yaml", **change)
    out = tmp_path / "out"
    with pytest.raises(LioError) as e:
        run_ablation(exp, out, progress=False, log=lambda m: None)
    assert needle in str(e.value) and str(exp) in str(e.value)
    with pytest.raises(SystemExit) as s:
        main(["ablate", str(exp), "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert s.value.code == 2 and err[-1].startswith("lio: error:") and needle in err[-1]
    assert not out.exists() and not list(tmp_path.glob(".out.partial-*"))


def test_an_error_midway_leaves_no_output(exp_dir, tmp_path, monkeypatch):
    import lio.evaluation

    real, calls = lio.evaluation.evaluate, []

    def second_fails(*a, **k):
        calls.append(1)
        if len(calls) == 2:
            raise LioError("simulated failure in the second evaluation")
        return real(*a, **k)

    monkeypatch.setattr(lio.evaluation, "evaluate", second_fails)
    ckpt = str(exp_dir / "given_run" / "checkpoints" / "best.ckpt")
    exp = _write_exp(
        exp_dir / "midway.yaml",
        methods=["network"],
        models=[{"name": "a", "checkpoint": ckpt}, {"name": "b", "checkpoint": ckpt}],
    )
    out = tmp_path / "out"
    with pytest.raises(LioError, match="simulated failure"):
        run_ablation(exp, out, progress=False, log=lambda m: None)
    assert len(calls) == 2 and not out.exists() and not list(tmp_path.glob(".out.partial-*"))


def test_example_experiment_loads_and_help():
    cfg = load_ablation_config("ablation")  # the shipped example, by name
    assert [m.name for m in cfg.models] == ["ionext", "ionext_no_agu", "ionext_no_adm", "resnet_tlio"]
    assert cfg.models[0].train.is_file() and cfg.methods == ("network", "ekf", "smoother")
    assert cfg.models[0].train.name == "ionext.yaml"  # train: ionext names the shipped recipe
    with contextlib.redirect_stdout(io.StringIO()) as buf, pytest.raises(SystemExit) as e:
        main(["ablate", "--help"])
    assert e.value.code == 0 and "CONFIG.yaml" in buf.getvalue()
