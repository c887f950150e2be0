"""lio tune: the search space as data, seeded and resumable studies, tuned.yaml, atomic outputs."""

from __future__ import annotations

import json
import shutil

import pytest

from lio.cli import main
from lio.data.simulator import simulate_dataset
from lio.errors import LioError
from lio.settings import load_filter_settings
from lio.tuning import PENALTY_RATIO, settings_value, tune

SIGMA = 0.2


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("tune") / "data"
    simulate_dataset(d, n_sequences=6, duration_s=20.0, seed=3, progress=False)
    return d


def _tune(data, out, trials, **kw):
    args = dict(methods=["ekf"], oracle_sigma_m_s=SIGMA, split="train", workers=1, progress=False, log=lambda m: None)
    return tune(data, out, trials=trials, **{**args, **kw})


@pytest.fixture(scope="module")
def tuned(data, tmp_path_factory):
    out = tmp_path_factory.mktemp("tuned") / "out"
    return _tune(data, out, trials=5)


def test_tuned_yaml_is_the_best_trial_and_beats_the_default_config(tuned, data, tmp_path):
    from lio.evaluation import evaluate

    s = json.loads((tuned.out / "tuning.json").read_text())
    done = [t for t in s["trials"] if t["state"] == "complete"]
    assert len(done) == 5 and s["best"] == min(done, key=lambda t: t["value"])
    assert {t["number"] for t in done} == set(range(5))
    settings = load_filter_settings(tuned.out / "tuned.yaml", oracle=True)
    assert set(s["best"]["params"]) == {
        "ekf.imu.noise_scale",
        "ekf.meas_cov_scale",
        "ekf.update_rate_hz",
        "ekf.gate_chi2",
    }
    for path, value in s["best"]["params"].items():
        assert settings_value(settings, path) == value
    # trial 0 is the default config, scored as lio evaluate scores it on the same split
    default = evaluate(data, tmp_path / "ev", split="train", methods=["ekf"], oracle_sigma_m_s=SIGMA, progress=False)
    assert s["baseline"]["number"] == 0
    assert s["baseline"]["value"] == pytest.approx(default.methods["ekf"].ate_norm, rel=1e-9)
    assert s["best"]["value"] <= default.methods["ekf"].ate_norm
    assert s["failed_runs"] == 0 and s["split"] == "train" and s["oracle_sigma_m_s"] == SIGMA
    assert (tuned.out / "tuning.png").stat().st_size > 5000


def test_rerun_continues_the_study_and_other_problems_are_refused(tuned, data, tmp_path):
    out = tmp_path / "out"
    shutil.copytree(tuned.out, out)
    first = json.loads((out / "tuning.json").read_text())["trials"]
    more = _tune(data, out, trials=7)
    trials = more.summary["trials"]
    assert len(trials) == 7 and trials[:5] == first
    assert len({json.dumps(t["params"], sort_keys=True) for t in trials}) == 7  # no trial repeated on resume
    before = (out / "tuning.json").read_text()
    for kw in ({"methods": ["smoother"]}, {"oracle_sigma_m_s": 0.3}, {"split": "val"}):
        with pytest.raises(LioError, match="different"):
            _tune(data, out, trials=8, **kw)
    assert (out / "tuning.json").read_text() == before


def test_a_bad_space_path_fails_before_any_trial(data, tmp_path, capsys):
    space = tmp_path / "space.yaml"
    space.write_text("ekf:\n  - {path: ekf.imu.noise_scalx, kind: log_float, low: 0.1, high: 10.0}\n")
    args = [
        "tune",
        str(data),
        "--oracle",
        "0.2",
        "--split",
        "train",
        "--space",
        str(space),
        "--out",
        str(tmp_path / "o"),
    ]
    with pytest.raises(SystemExit) as e:
        main(args)
    err = capsys.readouterr().err.strip()
    assert e.value.code == 2 and "ekf.imu.noise_scalx" in err and "\n" not in err
    assert not (tmp_path / "o").exists()


def test_the_test_split_is_refused_unless_allowed(data, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        main(["tune", str(data), "--oracle", "0.2", "--split", "test", "--out", str(tmp_path / "o")])
    assert e.value.code == 2 and "meaningless" in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    report = _tune(data, tmp_path / "o", trials=1, split="test", allow_test=True)
    assert report.summary["split"] == "test" and report.best["baseline"]


def test_a_failed_run_is_a_counted_penalty(data, tmp_path):
    space = tmp_path / "space.yaml"  # 7 Hz does not divide the 200 Hz IMU: every EKF run fails
    space.write_text("ekf:\n  - {path: ekf.update_rate_hz, kind: categorical, choices: [7]}\n")
    report = _tune(data, tmp_path / "o", trials=1, space=space)
    train = json.loads((data / "splits.json").read_text())["train"]
    assert report.best["value"] == pytest.approx(PENALTY_RATIO)
    assert report.summary["failed_runs"] == len(train) and report.summary["baseline"] is None
    assert "update rate 7 Hz must divide" in report.best["failures"][0]


def test_a_failure_leaves_nothing(data, tmp_path, monkeypatch):
    import lio.tuning

    def broken(*args, **kwargs):
        raise RuntimeError("a bug")

    monkeypatch.setattr(lio.tuning, "trial_scores", broken)
    with pytest.raises(RuntimeError):
        _tune(data, tmp_path / "o", trials=2)
    assert list(tmp_path.iterdir()) == []


def test_a_shared_storage_holds_one_study_for_several_output_folders(data, tmp_path):
    url = f"sqlite:///{tmp_path / 'shared.db'}"
    a = _tune(data, tmp_path / "a", trials=2, storage=url, study_name="walk")
    b = _tune(data, tmp_path / "b", trials=3, storage=url, study_name="walk")
    assert len(a.summary["trials"]) == 2 and b.summary["trials"][:2] == a.summary["trials"]
    assert len(b.summary["trials"]) == 3 and not (tmp_path / "b" / "study.db").exists()
    with pytest.raises(LioError, match="different methods"):
        _tune(data, tmp_path / "c", trials=3, storage=url, study_name="walk", methods=["smoother"])
    assert not (tmp_path / "c").exists()


def test_help_explains(capsys):
    with pytest.raises(SystemExit) as e:
        main(["tune", "--help"])
    out = capsys.readouterr().out
    assert e.value.code == 0 and "tuned.yaml" in out and "--storage" in out and "--allow-test" in out


def test_an_interrupt_keeps_the_completed_trials_and_a_rerun_continues(data, tmp_path, monkeypatch):
    import lio.tuning

    real, calls = lio.tuning.trial_scores, []

    def interrupted_in_the_third(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt
        return real(*args, **kwargs)

    monkeypatch.setattr(lio.tuning, "trial_scores", interrupted_in_the_third)
    with pytest.raises(KeyboardInterrupt):
        _tune(data, tmp_path / "o", trials=3)
    kept = json.loads((tmp_path / "o" / "tuning.json").read_text())
    assert kept["complete_trials"] == 2 and [t["state"] for t in kept["trials"]] == ["complete", "complete", "fail"]
    report = _tune(data, tmp_path / "o", trials=3)
    assert report.summary["complete_trials"] == 3 and report.summary["trials"][:2] == kept["trials"][:2]


def test_trial_scores_normalise_by_length_and_penalise_failed_runs():
    from lio.tuning import trial_scores

    rows = [
        {"sequence": "a", "length_m": 100.0, "methods": {"ekf": {"ate_m": 1.0, "rte_m": 2.0}}, "failed": {}},
        {"sequence": "b", "length_m": 300.0, "methods": {"ekf": {"ate_m": 5.0, "rte_m": 6.0}}, "failed": {}},
    ]
    value, per = trial_scores(rows, ["ekf"], "ate")
    assert value == pytest.approx(6.0 / 400.0) and per["ekf"]["failed_runs"] == 0
    value, per = trial_scores(rows, ["ekf"], "ate+rte")
    assert value == pytest.approx(6.0 / 400.0 + 8.0 / 400.0)
    rows[1] = {"sequence": "b", "length_m": 300.0, "methods": {}, "failed": {"ekf": "diverged at t=3.00 s"}}
    value, per = trial_scores(rows, ["ekf"], "ate")
    assert value == pytest.approx((1.0 + PENALTY_RATIO * 300.0) / 400.0) and per["ekf"]["failed_runs"] == 1


def test_per_sequence_errors_sum_to_the_objective(tuned):
    """Every complete trial's per-sequence errors, summed over the split's length, are its objective."""
    s = json.loads((tuned.out / "tuning.json").read_text())
    for t in (t for t in s["trials"] if t["state"] == "complete"):
        rows = t["per_sequence"]
        assert len(rows) == len(s["sequences"])
        total = sum(r["error_m"] for r in rows) / sum(r["length_m"] for r in rows)
        assert total == pytest.approx(t["value"], rel=1e-12)
    assert s["selection"] == {
        "rule": "best",
        "best": s["best"]["number"],
        "selected": s["best"]["number"],
        "why": "best",
    }
    assert s["selected"] == s["best"]


def _trial(number, errors, baseline=False):
    rows = [{"sequence": f"s{i}", "length_m": 10.0, "error_m": e} for i, e in enumerate(errors)]
    return {"number": number, "value": sum(errors) / (10.0 * len(errors)), "baseline": baseline, "per_sequence": rows}


def test_one_se_keeps_the_base_config_unless_the_best_is_clearly_better():
    """Paired differences (base - best) [0.5, -0.1, 0.2, 0.2]: D = 0.8 / 40 = 0.02, SE = 2 x std / 40 = 0.0122:
    D > SE, the best is taken; [0.5, -0.3, 0.1, 0.1]: D = 0.01, SE = 0.0167: the base is kept."""
    from lio.tuning import select_trial

    base, best = _trial(0, [1.5, 1.0, 1.2, 1.2], baseline=True), _trial(3, [1.0, 1.1, 1.0, 1.0])
    chosen, why = select_trial([base, best], "one_se")
    assert chosen is best and why["difference"] == pytest.approx(0.02)
    assert why["standard_error"] == pytest.approx(2 * 0.2449489742783178 / 40)
    base = _trial(0, [1.5, 0.8, 1.1, 1.1], baseline=True)
    chosen, why = select_trial([base, best], "one_se")
    assert chosen is base and why["selected"] == 0 and why["difference"] < why["standard_error"]
    assert select_trial([base, best], "best")[0] is best
    one = [_trial(0, [2.0], baseline=True), _trial(1, [1.0])]  # one sequence: no standard error
    chosen, why = select_trial(one, "one_se")
    assert chosen is one[1] and "at least 2 sequences" in why["why"]


def test_select_one_se_writes_the_selected_trial(data, tmp_path):
    """``--select one_se``: tuned.yaml holds the selected trial's values and says why."""
    from lio.tuning import select_trial

    rep = _tune(data, tmp_path / "o", trials=3, select="one_se")
    s = json.loads((tmp_path / "o" / "tuning.json").read_text())
    done = [t for t in s["trials"] if t["state"] == "complete"]
    want, _ = select_trial(done, "one_se")
    assert s["selected"]["number"] == want["number"] == s["selection"]["selected"]
    settings = load_filter_settings(tmp_path / "o" / "tuned.yaml", oracle=True)
    for path, value in rep.selected["params"].items():
        assert settings_value(settings, path) == value
    assert "selected:" in (tmp_path / "o" / "tuned.yaml").read_text().splitlines()[0]
    with pytest.raises(LioError, match="--select"):
        _tune(data, tmp_path / "p", trials=1, select="median")


@pytest.mark.parametrize("name", ["default", "no_rest", "scale", "stance", "zupt_shoe", "zupt_learned"])
def test_shipped_search_spaces_build_valid_configs_at_their_bounds(tmp_path, name):
    from pathlib import Path

    import yaml

    from lio.tuning import check_space, load_space

    f = Path(__file__).resolve().parents[1] / "lio" / "configs" / "tune" / f"{name}.yaml"
    methods = list(yaml.safe_load(f.read_text()))
    space = load_space(f, methods)
    assert {p.path.split(".")[0] for p in space} <= {"ekf", "smoother", "velocity_rts"}
    check_space([p for p in space if p.kind != "divisor"], {}, oracle=False, tmp=tmp_path)
