"""Network covariance calibration (closed-form scale, floor, diagnostics), its one point of application,
lio calibrate, and the calibration / consistency / orientation keys of lio evaluate's summary."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
from conftest import save_tiny_checkpoint
from scipy.stats import chi2

from lio.calibration import (
    SIGMA_PROBS,
    NetworkCalibration,
    closed_form_scale,
    diagnose,
    fit_calibration,
    gaussian_nll,
    nis_summary,
)
from lio.cli import main
from lio.data.sequence import write_sequence
from lio.data.simulator import simulate_dataset, simulate_sequence
from lio.errors import LioError
from lio.inference import LoadedNet
from lio.settings import load_filter_settings


def _errors(rng, n: int, scale, floor_m_s: float = 0.0):
    """Diagonal predicted covariances and errors whose true variance is ``scale * sigma^2 + floor^2``."""
    sigma = rng.uniform(0.05, 0.5, size=(n, 3))
    cov = np.zeros((n, 3, 3))
    cov[:, [0, 1, 2], [0, 1, 2]] = sigma**2
    err = rng.standard_normal((n, 3)) * np.sqrt(np.asarray(scale) * sigma**2 + floor_m_s**2)
    return err, cov


def test_closed_form_scale_recovers_a_known_scale_and_the_gaussian_fractions():
    rng = np.random.default_rng(0)
    true_scale = np.array([4.0, 0.25, 9.0])
    err, cov = _errors(rng, 40_000, true_scale)
    np.testing.assert_allclose(closed_form_scale(err, cov), true_scale, rtol=0.03)
    fit = fit_calibration(err, cov)
    np.testing.assert_allclose(fit.calibration.cov_scale, true_scale, rtol=0.03)
    assert fit.calibration.sigma_floor_m_s < 0.05  # no floor in the truth: none (or a negligible one) chosen
    # after calibration: 68.3 / 95.4 / 99.7 % per axis and in 3-D, within sampling error (n = 40000)
    for axis in fit.after.within_sigma_axis:
        np.testing.assert_allclose(axis, SIGMA_PROBS, atol=0.01)
    np.testing.assert_allclose(fit.after.within_sigma_3d, SIGMA_PROBS, atol=0.01)
    np.testing.assert_allclose(fit.after.mean_sq_ratio, 1.0, rtol=1e-9)
    # before: x (variance x4 too small) far too few inside 1 sigma, y (x4 too large) far too many
    assert fit.before.within_sigma_axis[0][0] < 0.45 and fit.before.within_sigma_axis[1][0] > 0.9
    assert fit.after.nll < fit.before.nll - 0.1


def test_nll_is_the_gaussian_negative_log_likelihood_per_dimension():
    rng = np.random.default_rng(1)
    A = rng.standard_normal((5, 3, 3))
    cov = A @ np.swapaxes(A, 1, 2) + 0.1 * np.eye(3)
    err = rng.standard_normal((5, 3))
    from scipy.stats import multivariate_normal

    logpdf = [multivariate_normal(np.zeros(3), c).logpdf(e) for e, c in zip(err, cov, strict=True)]
    expected = np.mean(-np.asarray(logpdf) / 3 - 0.5 * np.log(2 * np.pi))
    assert gaussian_nll(err, cov) == pytest.approx(expected, rel=1e-10)


def test_a_floor_is_chosen_when_errors_have_a_constant_part():
    rng = np.random.default_rng(2)
    err, cov = _errors(rng, 20_000, [1.0, 1.0, 1.0], floor_m_s=0.3)
    fit = fit_calibration(err, cov)
    assert 0.1 < fit.calibration.sigma_floor_m_s < 0.6
    no_floor = fit_calibration(err, cov, floors_m_s=None)
    assert no_floor.calibration.sigma_floor_m_s == 0.0 and fit.after.nll < no_floor.after.nll - 0.01
    np.testing.assert_allclose(fit.after.within_sigma_axis[0], SIGMA_PROBS, atol=0.03)


def test_calibration_apply_scales_per_axis_and_floors_the_variances():
    cal = NetworkCalibration(cov_scale=(4.0, 1.0, 0.25), sigma_floor_m_s=0.2)
    cov = np.array([[[0.01, 0.005, 0.0], [0.005, 0.02, 0.0], [0.0, 0.0, 0.16]]])
    out = cal.apply(cov)
    np.testing.assert_allclose(out[0], [[0.04, 0.01, 0.0], [0.01, 0.04, 0.0], [0.0, 0.0, 0.04]])
    assert np.all(np.linalg.eigvalsh(out) > 0)
    assert NetworkCalibration().identity and not cal.identity
    with pytest.raises(LioError):
        diagnose(np.zeros((0, 3)), np.zeros((0, 3, 3)))


def test_nis_summary_band_holds_a_consistent_filter():
    rng = np.random.default_rng(3)
    nis = chi2.rvs(3, size=500, random_state=rng)
    s = nis_summary(nis, np.ones(500, bool))
    assert s["nis_count"] == 500 and s["nis_inside"] and s["nis_band95"][0] < 3 < s["nis_band95"][1]
    assert not nis_summary(2 * nis, np.ones(500, bool))["nis_inside"]
    assert nis_summary(nis, np.zeros(500, bool))["nis_mean"] is None


def test_config_section_is_validated(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("network_calibration: {cov_scale: [2.0, 3.0, 4.0], sigma_floor_m_s: 0.05}\n")
    cal = load_filter_settings(f, oracle=False).network_calibration
    assert cal.cov_scale == (2.0, 3.0, 4.0) and cal.sigma_floor_m_s == 0.05
    assert load_filter_settings(None, oracle=False).network_calibration.identity
    for bad in ("{cov_scale: [2.0, -1.0, 4.0]}", "{cov_scale: [1.0, 1.0]}", "{sigma_floor: 0.1}"):
        f.write_text(f"network_calibration: {bad}\n")
        with pytest.raises(LioError, match="network_calibration"):
            load_filter_settings(f, oracle=False)


# ------------------------------------------------------------------------------------------------
# applied in one place: every estimator sees the calibrated covariance

RAW_VAR = np.array([0.01, 0.02, 0.03])
CAL = NetworkCalibration(cov_scale=(4.0, 9.0, 16.0), sigma_floor_m_s=0.3)
CAL_VAR = np.maximum(RAW_VAR * np.array(CAL.cov_scale), 0.09)  # 0.09, 0.18, 0.48


def _rows(x, n: int) -> np.ndarray:
    return np.broadcast_to(x, (n, len(x)))


def _fake_net(path: Path) -> LoadedNet:
    def predict(imu):
        n = len(imu)
        return np.zeros((n, 3)), np.broadcast_to(np.diag(RAW_VAR), (n, 3, 3)).copy()

    return LoadedNet(predict, {"window_samples": 200, "imu_rate_hz": 200.0}, path)


def test_every_estimator_uses_the_calibrated_covariance(tmp_path, monkeypatch):
    from dataclasses import replace

    import filter.smoother
    import filter.velocity_rts
    from lio.estimators import ESTIMATORS, RunContext

    seq_file = write_sequence(simulate_sequence("walk", 20.0, seed=1), tmp_path / "walk.h5")
    from lio.data.sequence import read_sequence

    seq = read_sequence(seq_file)
    settings = replace(load_filter_settings(None, oracle=False), network_calibration=CAL)
    seen = {}

    def fake_smoother(seq, source, config, mode, init):
        _, cov = source(np.zeros(2), np.ones(2), np.zeros((2, 6, 200), np.float32))
        seen[mode] = cov
        raise RuntimeError("stop here")

    monkeypatch.setattr(filter.smoother, "run_smoother", fake_smoother)
    run_rts = filter.velocity_rts.run_velocity_rts

    def spy_rts(t, v, cov, p0, cfg):
        seen["rts"] = cov
        return run_rts(t, v, cov, p0, cfg)

    monkeypatch.setattr(filter.velocity_rts, "run_velocity_rts", spy_rts)
    ctx = RunContext(seq_file, seq, settings, net=_fake_net(tmp_path / "fake.pt"))
    results = {}
    for name, est in ESTIMATORS.items():
        if name.startswith("smoother"):
            with pytest.raises(RuntimeError, match="stop here"):
                est.run(ctx)
        else:
            results[name] = est.run(ctx)
    for mode in ("batch", "fixed_lag"):
        np.testing.assert_allclose(np.diagonal(seen[mode], axis1=1, axis2=2), _rows(CAL_VAR, 2))
    net_only = results["network"].diagnostics
    np.testing.assert_allclose(np.diagonal(net_only.cov_n, axis1=1, axis2=2), _rows(CAL_VAR, len(net_only.cov_n)))
    # world frame: the yaw rotation keeps z and the trace of the horizontal block; network_rts smooths these
    np.testing.assert_array_equal(seen["rts"], net_only.cov_w)
    np.testing.assert_allclose(net_only.cov_w[:, 2, 2], CAL_VAR[2])
    np.testing.assert_allclose(net_only.cov_w[:, 0, 0] + net_only.cov_w[:, 1, 1], CAL_VAR[0] + CAL_VAR[1])
    ekf = results["ekf"].diagnostics
    assert len(ekf.updates.R) > 5
    meas_cov_scale = settings.ekf.meas_cov_scale
    np.testing.assert_allclose(
        np.diagonal(ekf.updates.R, axis1=1, axis2=2), _rows(meas_cov_scale * CAL_VAR, len(ekf.updates.R))
    )
    # the calibration replaces, never compounds: calibrating twice is calibrating once
    twice = ctx.net.calibrated(CAL)
    np.testing.assert_allclose(twice.predict(np.zeros((1, 6, 200), np.float32))[1][0], np.diag(CAL_VAR))


# ------------------------------------------------------------------------------------------------
# lio calibrate and lio evaluate


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("cal") / "data"
    simulate_dataset(d, n_sequences=10, duration_s=20.0, seed=6, progress=False)
    return d


@pytest.fixture(scope="module")
def tiny_ckpt(tmp_path_factory):
    return save_tiny_checkpoint(tmp_path_factory.mktemp("ckpt") / "tiny.ckpt")


def test_calibrate_cli_writes_a_config_that_filter_settings_take(tmp_path, data, tiny_ckpt, capsys):
    out = tmp_path / "cal.yaml"
    with pytest.raises(SystemExit) as e:
        main(["calibrate", str(data), "--checkpoint", str(tiny_ckpt), "--split", "val", "--out", str(out)])
    assert e.value.code == 0
    printed = capsys.readouterr().out
    assert "before" in printed and "after" in printed and "3d" in printed
    cal = load_filter_settings(out, oracle=False).network_calibration
    assert not cal.identity and all(s > 0 for s in cal.cov_scale)
    from lio.evaluation import calibrate

    fit = calibrate(data, tiny_ckpt, split="val", progress=False)
    np.testing.assert_allclose(cal.cov_scale, fit.calibration.cov_scale, rtol=5e-6)  # CONFIG_DIGITS = 6
    ekf = load_filter_settings(out, oracle=False).ekf  # the errors' time correlation goes to the EKF's section
    assert fit.correlation is not None and ekf.network_bias_tau_s == pytest.approx(fit.correlation.tau_s, rel=5e-6)
    last_bits = tuple(s * (1 + 1e-13) for s in fit.calibration.cov_scale)
    nudged = dataclasses.replace(  # a refit whose sums differ in the last bits writes the same config
        fit, calibration=dataclasses.replace(fit.calibration, cov_scale=last_bits)
    )
    assert nudged.config_sections() == fit.config_sections()
    np.testing.assert_allclose(ekf.network_bias_sigma_m_s, fit.correlation.sigma_m_s, rtol=5e-6)
    smoother = load_filter_settings(out, oracle=False).smoother  # ... and to the smoother's, the same keys
    assert smoother.network_bias_sigma_m_s == ekf.network_bias_sigma_m_s
    assert smoother.network_bias_tau_s == ekf.network_bias_tau_s
    assert "time-correlated error" in printed
    assert fit.after.nll <= fit.before.nll
    with pytest.raises(SystemExit) as e:
        main(["calibrate", str(data), "--checkpoint", str(tmp_path / "missing.ckpt")])
    assert e.value.code == 2


def test_evaluate_summary_has_calibration_consistency_and_orientation(tmp_path, data, tiny_ckpt):
    from lio.evaluation import evaluate

    cfg = tmp_path / "c.yaml"
    cfg.write_text(
        "network_orientation_source: device\nnetwork_calibration: {cov_scale: [2.0, 2.0, 0.5], sigma_floor_m_s: 0.01}\n"
    )
    out = tmp_path / "ev"
    report = evaluate(
        data, out, split="val", methods=["network", "ekf"], checkpoint=tiny_ckpt, config=cfg, progress=False
    )
    s = json.loads((out / "summary.json").read_text())
    assert report.to_json() == s
    assert s["orientation"] == {"network": "device", "ekf": "filter"}
    cal = s["network_calibration"]
    assert cal["orientation"] == "device" and cal["applied"] == {"cov_scale": [2.0, 2.0, 0.5], "sigma_floor_m_s": 0.01}
    assert cal["windows"] > 10 and cal["within_1_2_3_sigma"]["expected"] == pytest.approx(list(SIGMA_PROBS))
    assert all(0 <= f <= 1 for f in cal["within_1_2_3_sigma"]["3d"])
    c = s["consistency"]["ekf"]
    assert c["nis_count"] > 0 and c["nis_band95"][0] < 3 < c["nis_band95"][1]
    assert c["nees_pos_mean"] is not None and c["nees_pos_mean"] >= 0 and c["nees_yaw_mean"] >= 0
    per_seq = s["per_sequence"][0]["consistency"]["ekf"]
    assert set(per_seq) >= {"nis_mean", "nis_count", "nis_band95", "nees_pos_mean", "nees_yaw_mean"}
    md = (out / "summary.md").read_text()
    assert "| network | device |" in md and "| ekf | filter |" in md and "3d" in md and "mean NIS" in md


def test_tables_name_the_orientation_source_of_every_method():
    from lio.ablation import ablation_table
    from lio.evaluation import method_table

    errors = {"ate_norm": 0.05, "rte_norm": 0.2, "ale_norm": 0.03}
    rows = method_table({"network": errors, "ekf": errors}, {"network": "device", "ekf": "filter"})
    assert rows[0].startswith("| method | orientation |")
    assert rows[2].startswith("| network | device | 5.00 |") and rows[3].startswith("| ekf | filter | 5.00 |")
    model = {"methods": {"network": errors, "ekf": errors}, "orientation": {"network": "gt", "ekf": "filter"}}
    result = {
        "methods": ["network", "ekf"],
        "models": ["m"],
        "datasets": {
            "sim": {"split": "test", "sequences": 1, "total_length_m": 10.0, "dir": "d", "models": {"m": model}}
        },
    }
    assert "network: gt, ekf: filter" in ablation_table(result)
