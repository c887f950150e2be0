"""lio benchmark: the benchmark files' schema, the shipped benchmarks, and a tiny one end to end."""

from __future__ import annotations

import json

import pytest
import torch
import yaml
from conftest import REPO

import lio.benchmark as bench
import lio.benchmark_config as benchmark_config
import lio.benchmark_report as benchmark_report
import lio.zoo as zoo
from lio.benchmark import load_benchmark, run_benchmark
from lio.cli import main
from lio.errors import LioError
from lio.resources import config_file, pretrained_dir


def _main(args):
    with pytest.raises(SystemExit) as e:
        main(args)
    return e.value.code


def _tiny(tmp_path, **changes):
    doc = {
        "name": "tiny",
        "description": "tiny simulated benchmark",
        "data": {"simulate": {"sequences": 5, "duration_s": 12.0, "seed": 3}, "licence": "generated"},
        "models": [{"name": "ionext", "model": "ionext"}, {"name": "resnet_tlio", "model": "resnet_tlio"}],
        "budgets": {
            "small": {
                "train": "small",
                "max_epochs": 1,
                "options": {"widths": [8, 16, 16, 16], "depths": [1, 1, 1, 1]},
            }
        },
        "filter": {"tune_trials": 2, "tune_methods": ["ekf"]},
        "methods": ["network", "ekf"],
        "workers": 1,
        "pretrained": "ionext",
        **changes,
    }
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(doc))
    return path


@pytest.mark.parametrize("name", ["sim", "pyshoe", "euroc", "tumvi"])
def test_shipped_benchmarks_load(name):
    cfg, path = load_benchmark(name)
    assert cfg.name == name and path == REPO / "lio" / "configs" / "benchmarks" / f"{name}.yaml"
    assert set(cfg.budgets) == {"small", "full"}
    assert {m.model for m in cfg.models} >= {"ionext", "resnet_tlio"}
    for b in cfg.budgets.values():
        assert config_file(b.train).is_file()
    if cfg.data.convert is not None:
        assert str(cfg.data.convert.source).startswith("../shared/data/")  # from the checkout's root
        assert cfg.data.licence


@pytest.mark.parametrize("name", ["sim", "pyshoe"])
def test_every_baseline_has_a_train_config_at_each_budget(name, tmp_path):
    from lio.ablation import _train_config
    from network.registry import build_model, count_parameters, get_config

    cfg, path = load_benchmark(name)
    registered = {"ionext", "resnet_tlio", "ronin_resnet", "ronin_lstm", "ronin_tcn", "imunet"}
    registered |= {"rnin", "eqnio", "ctin", "imot", "sbiptvt"}
    assert {m.model for m in cfg.models} == registered
    for budget in ("small", "full"):
        exp = bench._ablation(cfg, budget, tmp_path, tmp_path / "runs", path)
        for spec in exp.models:
            train_cfg = _train_config(spec, exp.datasets[0], spec.name, path)
            options = train_cfg.model.options
            if budget == "full":  # the published sizes: the recipe's defaults
                assert options == {}, spec.name
            elif spec.model in ("ionext", "resnet_tlio", "ronin_resnet", "eqnio"):
                assert options["widths"] == [24, 48, 96, 192], spec.name  # carried from the shipped small
            get_config(spec.model, **options)
    small = {s.name: s for s in bench._ablation(cfg, "small", tmp_path, tmp_path / "runs", path).models}
    ctin = _train_config(small["ctin"], exp.datasets[0], "ctin", path).model
    assert count_parameters(build_model(ctin.name, **ctin.options)) < count_parameters(build_model("ctin"))


def test_budget_options_must_name_a_defined_budget(tmp_path):
    path = _tiny(tmp_path, models=[{"name": "ionext", "model": "ionext", "budget_options": {"huge": {}}}])
    with pytest.raises(LioError, match="huge") as e:
        load_benchmark(path)
    assert "budget_options" in str(e.value) and str(path) in str(e.value)


def test_euroc_and_tumvi_state_their_split():
    eu, _ = load_benchmark("euroc")
    assert eu.split is not None
    airio_train = {"MH_03_medium", "MH_05_difficult", "V1_02_medium", "V2_01_easy", "V2_03_difficult"}
    assert set(eu.split.train) | set(eu.split.val) == airio_train  # AirIO's training flights that exist here
    assert set(eu.split.test) == {"V1_01_easy", "V1_03_difficult"} and eu.filter.folds == 5
    tv, _ = load_benchmark("tumvi")
    assert tv.split is not None and (len(tv.split.train), len(tv.split.val), len(tv.split.test)) == (1, 1, 1)


def test_unknown_key_names_key_and_file(tmp_path):
    path = _tiny(tmp_path, epochs=3)
    with pytest.raises(LioError) as e:
        load_benchmark(path)
    assert "epochs" in str(e.value) and str(path) in str(e.value)
    path = _tiny(tmp_path, filter={"tune_trails": 3})
    with pytest.raises(LioError) as e:
        load_benchmark(path)
    assert "tune_trails" in str(e.value) and str(path) in str(e.value)


def test_bad_budget_is_refused(tmp_path):
    path = _tiny(tmp_path, budgets={"medium": {"train": "demo"}})
    with pytest.raises(LioError, match="medium"):
        load_benchmark(path)
    with pytest.raises(LioError, match="budget 'full' is not defined"):
        run_benchmark(_tiny(tmp_path), tmp_path / "out", budget="full", progress=False, log=lambda m: None)
    no_space = _tiny(tmp_path, models=[{"name": "ionext", "model": "ionext", "space": "tune/nope"}])
    with pytest.raises(LioError, match=r"models\[0\]\.space: no such search space file"):
        load_benchmark(no_space)


def test_cli_bad_budget_and_unknown_name_one_line(capsys):
    assert _main(["benchmark", "sim", "--budget", "huge"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--budget" in err[0] and "'small', 'full'" in err[0]
    assert _main(["benchmark", "nosuch"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nosuch" in err[0] and "pyshoe" in err[0] and "sim" in err[0]


def test_data_needs_exactly_one_source(tmp_path):
    path = _tiny(
        tmp_path,
        data={"simulate": {"sequences": 3}, "convert": {"format": "pyshoe", "source": "x"}},
    )
    with pytest.raises(LioError, match="exactly one of simulate: and convert:"):
        load_benchmark(path)


def test_data_root_replaces_the_source_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(REPO)  # a relative source is read from the working folder
    cfg, _ = load_benchmark("pyshoe")
    assert benchmark_config.data_source(cfg, None) == (REPO.parent / "shared" / "data" / "pyshoe_vicon")
    assert benchmark_config.data_source(cfg, tmp_path) == tmp_path / "pyshoe_vicon"


@pytest.mark.slow
def test_tiny_benchmark_end_to_end(tmp_path, monkeypatch):
    # one epoch on a minute of walks: lio.envelope rightly calls its estimates implausible (metres of climb in
    # seconds); this test is about the benchmark's files, so the estimate check is off here
    monkeypatch.setattr("lio.envelope.estimate_outside", lambda *args: [])
    before = _checkout_state()
    path = _tiny(tmp_path)
    (tmp_path / "results").mkdir()
    speed_table = {"models": {"ionext": {"parameters": 1, "latency_ms": {}}}}  # tools/bench_models.py's
    (tmp_path / "results" / "bench_models.json").write_text(json.dumps(speed_table))
    res = run_benchmark(path, tmp_path / "out", progress=False, log=lambda m: None)
    assert (tmp_path / "out" / "pretrained" / "tiny" / "model.ckpt").is_file()  # the candidate, in OUT only
    assert _checkout_state() == before
    written = benchmark_report.publish(tmp_path / "out", tmp_path / "results", tmp_path / "models")
    assert tmp_path / "models" / "tiny" in written
    assert set(res["models"]) == {"ionext", "resnet_tlio"}
    for r in res["models"].values():
        assert set(r["methods"]) == {"network", "ekf"}
        assert r["methods"]["network"]["orientation"] == "gt" and r["methods"]["ekf"]["orientation"] == "filter"
        assert r["tuning"]["trials"] == 2 and r["epochs"] == 1 and r["test_sequences"] == 1
        for e in r["methods"].values():
            assert e["ate_x100"] > 0 and e["ate_m"] > 0
    for k in ("data", "train ionext", "tune ionext", "evaluate ionext", "train resnet_tlio", "total"):
        assert res["wall_s"][k] >= 0
    for k in ("cpu", "cpu_count", "torch_threads", "git_commit"):
        assert res["machine"][k]
    assert res["command"].startswith("lio benchmark ") and res["budget"] == "small" and res["date"]
    on_disk = json.loads((tmp_path / "results" / "tiny.json").read_text())
    assert (
        on_disk["models"]["ionext"]["methods"]["ekf"]["ate_x100"]
        == res["models"]["ionext"]["methods"]["ekf"]["ate_x100"]
    )
    assert "| resnet_tlio |" in (tmp_path / "results" / "tiny.md").read_text()
    assert "[tiny](tiny.md)" in (tmp_path / "results" / "README.md").read_text()
    assert (tmp_path / "out" / "benchmark.json").is_file()
    card = (tmp_path / "models" / "tiny" / "MODEL_CARD.md").read_text()
    for word in ("licence", "split", "budget", "validation", "IMU rate", "window", "orientation source"):
        assert word in card
    assert [r["name"] for r in zoo.list_pretrained(tmp_path / "models")] == ["tiny"]
    # a rerun reuses the data, the trained runs and the finished tuning studies
    again = run_benchmark(path, tmp_path / "out", progress=False, log=lambda m: None)
    assert again["models"]["ionext"]["train_wall_s"] == res["models"]["ionext"]["train_wall_s"]
    assert again["wall_s"]["train ionext"] < 5
    assert not res["models"]["ionext"]["train_reused"] and again["models"]["ionext"]["train_reused"]
    wall = benchmark_report.benchmark_table(again).split("- wall time [s]: ")[1].splitlines()[0]
    assert f"(reused run, trained in {res['models']['ionext']['train_wall_s']} s)" in wall


def test_tune_each_runs_one_study_per_method_in_order(tmp_path):
    """``tune_each``: the smoother's study starts from the config the EKF's study tuned, and the page says so."""
    path = _tiny(
        tmp_path,
        models=[{"name": "ionext", "model": "ionext"}],
        filter={"tune_trials": 2, "tune_methods": ["ekf", "smoother"], "tune_each": True},
        methods=["network", "ekf", "smoother"],
    )
    res = run_benchmark(path, tmp_path / "out", progress=False, log=lambda m: None)
    studies = res["models"]["ionext"]["tuning"]["per_method"]
    assert list(studies) == ["ekf", "smoother"] and all(t["trials"] == 2 for t in studies.values())
    tune_dir = tmp_path / "out" / "tune" / "small" / "ionext"
    ekf_doc = yaml.safe_load((tune_dir / "ekf" / "tuned.yaml").read_text())
    final = yaml.safe_load((tune_dir / "smoother" / "tuned.yaml").read_text())
    assert final["ekf"] == ekf_doc["ekf"]  # carried from the first study
    assert res["models"]["ionext"]["filter_config"].endswith("smoother/tuned.yaml")
    assert set(res["models"]["ionext"]["methods"]) == {"network", "ekf", "smoother"}
    cfg, _ = load_benchmark(path)
    r = res["models"]["ionext"]
    ckpt = tmp_path / "out" / r["checkpoint"]
    facts = benchmark_report.card_facts(cfg, res, r, "small", ckpt)
    assert "one study per method in order: 2 trials of ekf, val ATE" in str(facts)
    assert "; 2 trials of smoother, val ATE" in str(facts)


@pytest.mark.parametrize("where", ["filter", "model"])
def test_filter_space_is_the_search_space_of_the_studies(tmp_path, where):
    """``filter.space`` or a model's ``space``: lio tune searches the given file's parameters (here the no-rest
    space's gyro-bias prior)."""
    space = "tune/no_rest"
    model = {"name": "ionext", "model": "ionext", **({"space": space} if where == "model" else {})}
    path = _tiny(
        tmp_path,
        models=[model],
        filter={"tune_trials": 1, "tune_methods": ["ekf"], **({"space": space} if where == "filter" else {})},
        methods=["network", "ekf"],
    )
    run_benchmark(path, tmp_path / "out", progress=False, log=lambda m: None)
    study = json.loads((tmp_path / "out" / "tune" / "small" / "ionext" / "tuning.json").read_text())
    assert "ekf.init.sigma_b_g_rad_s" in {p["path"] for p in study["space"]}


def _module(widths):
    from lio.config import from_dict, to_dict
    from network.train import TrainConfig, VelocityModule

    options = {"widths": widths, "depths": [1, 1, 1, 1]}
    return VelocityModule(to_dict(from_dict(TrainConfig, {"model": {"name": "ionext", "options": options}})))


def _same(a, b):
    return all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values(), strict=True))


def test_init_from_starts_a_new_run_from_the_given_weights(tmp_path):
    from types import SimpleNamespace

    from conftest import save_tiny_checkpoint

    from network.model_files import load_checkpoint_model

    ckpt = save_tiny_checkpoint(tmp_path / "init.ckpt", randomise=lambda m: [p.data.normal_() for p in m.parameters()])
    want, _ = load_checkpoint_model(ckpt)
    module = _module([8, 16, 32, 64])
    cb = bench._init_weights(ckpt)
    cb.on_fit_start(SimpleNamespace(ckpt_path="resumed.ckpt"), module)  # a resumed run keeps its own weights
    assert not _same(module.model, want)
    cb.on_fit_start(SimpleNamespace(ckpt_path=None), module)
    assert _same(module.model, want)
    with pytest.raises(LioError, match="do not fit"):
        cb.on_fit_start(SimpleNamespace(ckpt_path=None), _module([8, 16, 16, 16]))


def test_switches_are_tried_flipped_at_the_tuned_settings(tmp_path):
    """``filter.switches``: after the study each boolean option is scored on val both ways (lio tune's
    baseline trials) and the lower val ATE keeps; the record and the model card say which."""
    path = _tiny(
        tmp_path,
        models=[{"name": "ionext", "model": "ionext"}],
        filter={"tune_trials": 1, "tune_methods": ["ekf"], "switches": ["ekf.scale_states"]},
        methods=["network", "ekf"],
    )
    res = run_benchmark(path, tmp_path / "out", progress=False, log=lambda m: None)
    tune_dir = tmp_path / "out" / "tune" / "small" / "ionext"
    scores = {
        v: json.loads((tune_dir / f"ekf.scale_states_{v}" / "tuning.json").read_text())["selected"]["value"]
        for v in ("false", "true")
    }
    rec = res["models"]["ionext"]["tuning"]["per_method"]["ekf.scale_states"]
    want = scores["true"] < scores["false"]
    assert rec["params"] == {"ekf.scale_states": want}
    assert rec["val_objective_base"] == scores["false"] and rec["val_objective"] == min(scores.values())
    final = yaml.safe_load((tmp_path / "out" / res["models"]["ionext"]["filter_config"]).read_text())
    assert final["ekf"].get("scale_states", False) is want
    cfg, _ = load_benchmark(path)
    ckpt = tmp_path / "out" / res["models"]["ionext"]["checkpoint"]
    assert (
        "2 trials of ekf.scale_states"
        in benchmark_report.card_facts(cfg, res, res["models"]["ionext"], "small", ckpt)["filter"]
    )


def test_a_switch_of_an_untuned_method_is_refused(tmp_path):
    path = _tiny(tmp_path, filter={"tune_trials": 1, "tune_methods": ["ekf"], "switches": ["smoother.robust"]})
    with pytest.raises(LioError, match="not an option of a tuned method") as e:
        load_benchmark(path)
    assert e.value.field == "filter.switches[0]"


def test_publish_needs_a_finished_benchmark_and_the_library_never_writes_the_checkout(tmp_path):
    with pytest.raises(LioError, match="no benchmark.json"):
        benchmark_report.publish(tmp_path, tmp_path / "results", tmp_path / "models")
    assert pretrained_dir() == REPO / "lio" / "pretrained"


def _checkout_state():
    """Every file of the checkout's published results and pretrained models, with its modification time."""
    files = [*(REPO / "docs" / "results").rglob("*"), *pretrained_dir().rglob("*")]
    return sorted((str(f), f.stat().st_mtime_ns) for f in files)


def test_filter_selected_on_cross_validation_folds(tmp_path):
    """``filter.folds``: the pretrained model's fold networks (lio crossval), its calibration and its tuning on
    every non-test sequence out-of-fold; benchmark.json and the model card say so."""
    path = _tiny(
        tmp_path,
        models=[{"name": "ionext", "model": "ionext"}],
        filter={"tune_trials": 1, "tune_methods": ["ekf"], "folds": 2},
    )
    res = run_benchmark(path, tmp_path / "out", progress=False, log=lambda m: None)
    r = res["models"]["ionext"]
    splits = json.loads((tmp_path / "out" / "data" / "splits.json").read_text())
    non_test = sorted(splits["train"] + splits["val"])
    assert r["selection"]["folds"] == 2 and r["selection"]["sequences"] == len(non_test)
    study = json.loads((tmp_path / "out" / "tune" / "small" / "ionext" / "tuning.json").read_text())
    assert study["split"] == "out-of-fold" and sorted(study["sequences"]) == non_test
    base = yaml.safe_load((tmp_path / "out" / "crossval" / "small" / "ionext" / "base.yaml").read_text())
    assert "network_calibration" in base and "network_bias_tau_s" in base["ekf"]
    cfg, _ = load_benchmark(path)
    facts = benchmark_report.card_facts(cfg, res, r, "small", tmp_path / "out" / r["checkpoint"])
    assert "out-of-fold" in str(facts) and "2 cross-validation folds" in str(facts)


def test_folds_need_two_and_known_models(tmp_path):
    for filt, words in (
        ({"tune_trials": 1, "folds": 1}, "folds >= 2"),
        ({"tune_trials": 1, "folds": 2, "folds_models": ["nope"]}, "no model named 'nope'"),
    ):
        with pytest.raises(LioError, match=words):
            load_benchmark(_tiny(tmp_path, filter=filt))


def test_published_figures_are_printed_beside_lio_per_sequence(tmp_path, monkeypatch):
    # one epoch on a minute of walks: its estimates climb metres in seconds, which lio.envelope rightly calls
    # implausible; this test is about the page's rows for usable runs, so the estimate check is off here
    monkeypatch.setattr("lio.envelope.estimate_outside", lambda *args: [])
    path = _tiny(tmp_path, models=[{"name": "ionext", "model": "ionext"}], filter={"tune_trials": None})
    cfg, _ = load_benchmark(path)
    out = tmp_path / "out"
    res = run_benchmark(path, out, progress=False, log=lambda m: None)
    test = res["data"]["split"]["test"]
    pub = {"source": "a paper", "ate_m": {"their network": {test[0]: 1.5}}, "note": "their protocol"}
    path2 = _tiny(tmp_path, models=[{"name": "ionext", "model": "ionext"}], filter={"tune_trials": None}, published=pub)
    res2 = run_benchmark(path2, out, progress=False, log=lambda m: None)  # reuses the run
    page = benchmark_report.benchmark_table(res2)
    assert "published figures of a paper" in page and "| their network (published) | 1.500 |" in page
    ate = res2["models"]["ionext"]["ate_m_per_sequence"][test[0]]["ekf"]
    assert f"| lio ionext ekf | {ate:.3f} |" in page and "their protocol" in page
    assert benchmark_report.published_rows(res) == [] and cfg.published is None
    assert "ionext: ATE x100, 95 % bootstrap interval over the test sequences: network [" in page
    ratio = ate / res2["models"]["ionext"]["ate_m_per_sequence"][test[0]]["network"]
    assert f"ionext: ATE over the network's per test sequence: {test[0]}: ekf {ratio:.2f}" in page
