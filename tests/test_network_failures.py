"""One failure policy: a bad network output (non-finite, covariance not positive definite) is a counted,
skipped measurement in the network-only estimators too (the EKF and the smoother already skip and count)."""

from __future__ import annotations

import numpy as np
import pytest

from lio.errors import LioError


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    from conftest import save_tiny_checkpoint

    from lio.data.sequence import write_sequence
    from lio.data.simulator import simulate_sequence
    from lio.inference import load_velocity_net

    d = tmp_path_factory.mktemp("fail")
    seq = simulate_sequence("walk", 20.0, seed=5)
    return seq, write_sequence(seq, d / "walk.h5"), load_velocity_net(save_tiny_checkpoint(d / "tiny.ckpt"))


BAD_V, BAD_COV_NAN, BAD_COV_NEG = [5, 6], [40], [70, 200]


def _corrupting(net):
    from lio.inference import LoadedNet

    def predict(imu):
        v, cov = net.predict(imu)
        v, cov = v.copy(), cov.copy()
        v[BAD_V] = np.nan
        cov[BAD_COV_NAN, 0, 0] = np.inf
        cov[BAD_COV_NEG] = -np.eye(3)
        return v, cov

    return LoadedNet(predict, net.meta, net.path)


def test_network_only_and_network_rts_skip_and_count_bad_windows(setup):
    from filter.sources import usable_measurements
    from lio.pipeline import run_methods, score_runs
    from lio.settings import load_filter_settings
    from lio.trajectory import integrate_velocity

    seq, f, net = setup
    settings = load_filter_settings(None, oracle=False)
    clean = run_methods(f, seq, ["network"], net=net, settings=settings, log=lambda m: None)["network"].diagnostics
    runs = run_methods(f, seq, ["network", "network_rts"], net=_corrupting(net), settings=settings, log=lambda m: None)
    k = clean.t_center_s.shape[0]
    bad = sorted(BAD_V + BAD_COV_NAN + BAD_COV_NEG)
    want = {"meas_requested": k, "meas_used": k - len(bad), "meas_nonfinite": 3, "meas_bad_cov": 2}
    for m in ("network", "network_rts"):
        assert runs[m].counters == want, m
        assert runs[m].status.usable and np.all(np.isfinite(runs[m].trajectory.p_w_m))
    # the used windows are the clean ones, integrated across the holes from the same start
    kept = np.setdiff1d(np.arange(k), bad)
    r = runs["network"].diagnostics
    np.testing.assert_array_equal(r.t_center_s, clean.t_center_s[kept])
    np.testing.assert_allclose(r.v_w_m_s, clean.v_w_m_s[kept])
    p0 = clean.trajectory.p_w_m[0]
    expected = integrate_velocity(clean.t_center_s[kept], clean.v_w_m_s[kept], p0)
    np.testing.assert_allclose(r.trajectory.p_w_m, expected.p_w_m, atol=1e-9)
    np.testing.assert_array_equal(runs["network_rts"].diagnostics.t_s, r.t_center_s)
    assert np.isfinite(score_runs(seq, runs)["methods"]["network_rts"]["ate_m"])
    # the mask on its own: a zero (singular) covariance is not positive definite
    keep, c = usable_measurements(np.zeros((2, 3)), np.stack([np.eye(3), np.zeros((3, 3))]))
    assert keep.tolist() == [True, False] and c["meas_bad_cov"] == 1


def test_a_network_with_no_usable_output_is_an_error(setup):
    from lio.inference import LoadedNet
    from lio.network_only import network_only

    seq, f, net = setup
    nan_net = LoadedNet(
        lambda imu: (np.full((imu.shape[0], 3), np.nan), np.full((imu.shape[0], 3, 3), np.nan)), net.meta, net.path
    )
    with pytest.raises(LioError, match="usable window predictions"):
        network_only(f, seq, nan_net)


def test_network_on_a_given_attitude_equals_the_paper_protocol_on_the_same_attitude(setup):
    """``network_only_on_attitude`` fed the ground-truth attitude gives ``network``'s windows, predictions
    and trajectory (one window builder); ``network_ekf_att`` runs on the EKF's attitude, shares the EKF
    run with ``ekf`` and reports its orientation as the filter's."""
    from lio.estimators import orientation_of
    from lio.network_only import network_only, network_only_on_attitude
    from lio.pipeline import run_methods
    from lio.settings import load_filter_settings

    seq, f, net = setup
    ref = network_only(f, seq, net)
    r = network_only_on_attitude(seq, net, seq.gt.t_s, seq.gt.q_wb_xyzw)
    np.testing.assert_allclose(r.t_center_s, ref.t_center_s, atol=1e-9)
    np.testing.assert_allclose(r.v_w_m_s, ref.v_w_m_s, atol=1e-5)
    np.testing.assert_allclose(r.trajectory.p_w_m, ref.trajectory.p_w_m, atol=1e-4)
    settings = load_filter_settings(None, oracle=False)
    runs = run_methods(f, seq, ["ekf", "network_ekf_att"], net=net, settings=settings, log=lambda m: None)
    att = runs["network_ekf_att"]
    assert att.status.usable and np.all(np.isfinite(att.trajectory.p_w_m))
    assert att.wall_s >= runs["ekf"].wall_s  # the EKF's run, once, plus the windows
    assert orientation_of("network_ekf_att", settings) == "filter"
    # a different attitude gives different windows: a 10 deg yaw offset rotates the trajectory
    from scipy.spatial.transform import Rotation

    q_off = (Rotation.from_euler("z", 10, degrees=True) * Rotation.from_quat(seq.gt.q_wb_xyzw)).as_quat()
    off = network_only_on_attitude(seq, net, seq.gt.t_s, q_off)
    assert not np.allclose(off.trajectory.p_w_m, ref.trajectory.p_w_m, atol=1e-3)
