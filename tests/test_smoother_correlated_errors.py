"""The smoother's model of the network's time-correlated velocity error (``smoother.network_bias_sigma_m_s``,
``network_bias_tau_s``): one Vector3 variable ``N(k)`` per keyframe, a first-order Gauss-Markov chain,
added to the network factor at the measurement's later keyframe ``j`` (docs/filters_smoother.md, section
Correlated network error).

Checked against independent truth: the factors' Jacobians against finite differences; the batch smoother
fed by an oracle whose velocities carry a known Gauss-Markov error (``tests.test_correlated_errors``'s
``_BiasedOracle``) is consistent with the variables and far overconfident without them."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

gtsam = pytest.importorskip("gtsam")

from filter.frontend import ImuConfig  # noqa: E402
from filter.smoother import SmootherConfig, network_factor, run_smoother  # noqa: E402
from filter.smoother.config import MARGINALS_EVERY, SmootherInitConfig  # noqa: E402
from filter.smoother.factors import gauss_markov_factor, network_error_and_jacobians  # noqa: E402
from filter.smoother.graph import NETWORK_BIAS_ZERO_SIGMA_M_S, _GraphBuilder  # noqa: E402
from filter.smoother.measurements import _Measurements  # noqa: E402
from filter.smoother.prepare import _prepare  # noqa: E402
from lio.calibration import fit_error_correlation  # noqa: E402
from lio.config import from_dict  # noqa: E402
from lio.data.simulator import simulate_sequence_with_truth  # noqa: E402
from lio.errors import LioError  # noqa: E402
from lio.geometry import Rotation, yaw_rad  # noqa: E402
from lio.metrics import score_trajectory  # noqa: E402
from tests.test_correlated_errors import _BiasedOracle  # noqa: E402
from tests.test_ekf import _bounds, _perturbed_init, _sim_uncached  # noqa: E402

SIGMA_B = np.array([0.15, 0.15, 0.02])  # the Gauss-Markov error of tests/test_correlated_errors.py
TAU_S = 10.0
ON = SmootherConfig(marginals=True, network_bias_sigma_m_s=tuple(SIGMA_B), network_bias_tau_s=TAU_S)


@pytest.fixture(scope="module")
def walk():
    """60 s phone-grade pedestrian (seed 3, tests/test_smoother.py's), with its truth."""
    return simulate_sequence_with_truth("walk", 60.0, 3, "phone")


def _biased(seq, seed=3):
    return _BiasedOracle(seq, 0.05, SIGMA_B, TAU_S, seed)


@pytest.fixture(scope="module")
def batch_on(walk):
    seq, _ = walk
    return run_smoother(seq, _biased(seq), ON, mode="batch")


def _ate(res, seq) -> float:
    return score_trajectory(res.t_s, res.p_w_m, seq.gt.t_s, seq.gt.p_w_m)["ate_m"]


# ------------------------------------------------------------------ settings


def test_settings_and_their_validation():
    assert not SmootherConfig().network_bias and SmootherConfig().network_bias_sigma_m_s == (0.0, 0.0, 0.0)
    assert SmootherConfig().network_bias_tau_s == 10.0
    assert not SmootherConfig(network_bias_tau_s=3.0).network_bias  # tau alone does not switch them on
    assert SmootherConfig(network_bias_sigma_m_s=(0.0, 0.0, 0.1)).network_bias
    cfg = from_dict(SmootherConfig, {"network_bias_sigma_m_s": [0.1, 0.2, 0.0], "network_bias_tau_s": 5.0})
    assert cfg.network_bias_sigma_m_s == (0.1, 0.2, 0.0) and cfg.network_bias_tau_s == 5.0
    for bad in ({"network_bias_sigma_m_s": [0.1, -0.1, 0.0]}, {"network_bias_tau_s": 0.0}):
        with pytest.raises(LioError, match="network_bias"):
            from_dict(SmootherConfig, bad, where="smoother")
    with pytest.raises(LioError, match="network_bias_sigma_m_s"):
        from_dict(SmootherConfig, {"network_bias_sigma_m_s": [0.1, 0.1]}, where="smoother")


def test_calibration_writes_the_smoothers_section_too(tmp_path):
    """``CalibrationFit.config_sections``: the fitted Gauss-Markov error in ``ekf:`` and ``smoother:`` alike
    (separate lists: no YAML aliases), which both configs take; without a correlation neither."""
    import yaml

    from lio.calibration import fit_calibration
    from lio.settings import load_filter_settings

    rng = np.random.default_rng(0)
    err = rng.normal(size=(2000, 3)) * 0.1
    fit = fit_calibration(err, np.tile(np.eye(3) * 0.01, (2000, 1, 1)))
    assert set(fit.config_sections()) == {"network_calibration"}
    errs = [_gm_errors(rng) for _ in range(8)]
    fit = replace(fit, correlation=fit_error_correlation(errs, 0.05, 1.0))
    sections = fit.config_sections()
    assert set(sections) == {"network_calibration", "ekf", "smoother"}
    assert sections["smoother"] == sections["ekf"]
    assert set(sections["smoother"]) == {"network_bias_sigma_m_s", "network_bias_tau_s"}
    text = yaml.safe_dump(sections, sort_keys=False)
    assert "&id" not in text and "*id" not in text
    path = tmp_path / "cal.yaml"
    path.write_text(text)
    settings = load_filter_settings(path, oracle=False)
    assert settings.smoother.network_bias and settings.smoother.network_bias_tau_s == settings.ekf.network_bias_tau_s
    assert settings.smoother.network_bias_sigma_m_s == settings.ekf.network_bias_sigma_m_s


def _gm_errors(rng, n: int = 2400) -> np.ndarray:
    """White errors plus a 0.1 m/s, 8 s Gauss-Markov part on a 0.05 s grid (n, 3)."""
    a = math.exp(-0.05 / 8.0)
    b = np.zeros((n, 3))
    b[0] = rng.normal(size=3) * 0.1
    for k in range(1, n):
        b[k] = a * b[k - 1] + rng.normal(size=3) * 0.1 * math.sqrt(1 - a * a)
    return b + rng.normal(size=(n, 3)) * 0.1


# ------------------------------------------------------------------ factors and Jacobians


def _random_pose(rng):
    R = Rotation.from_rotvec(rng.normal(size=3)).as_matrix()
    return gtsam.Pose3(gtsam.Rot3(R), rng.normal(size=3) * 3.0)


def _numerical_jacobians(factor, values, dims, eps=1e-6) -> list[np.ndarray]:
    """Central differences of ``factor.unwhitenedError`` along each key's tangent (gtsam's retract)."""
    out = []
    for key, d in dims:
        J = np.zeros((3, d))
        for c in range(d):
            step = np.zeros(d)
            step[c] = eps
            plus, minus = gtsam.VectorValues(), gtsam.VectorValues()
            for other, d_other in dims:
                plus.insert(other, step if other == key else np.zeros(d_other))
                minus.insert(other, -step if other == key else np.zeros(d_other))
            J[:, c] = (factor.unwhitenedError(values.retract(plus)) - factor.unwhitenedError(values.retract(minus))) / (
                2 * eps
            )
        out.append(J)
    return out


def test_network_factor_with_the_bias_key_matches_finite_differences():
    """Error ``Rz(psi_i)^T (p_j - p_i) / T + b - z``; its Jacobians (through gtsam's linearisation) w.r.t.
    both poses and the bias equal central differences, the bias' is the identity."""
    rng = np.random.default_rng(11)
    for _ in range(10):
        Pi, Pj, b = _random_pose(rng), _random_pose(rng), rng.normal(size=3) * 0.2
        z, T = rng.normal(size=3), float(rng.uniform(0.5, 1.5))
        f = network_factor(1, 2, z, T, gtsam.noiseModel.Unit.Create(3), key_b=3)
        v = gtsam.Values()
        v.insert(1, Pi)
        v.insert(2, Pj)
        v.insert(3, b)
        err0 = network_error_and_jacobians(
            Pi.rotation().matrix(), Pi.translation(), Pj.rotation().matrix(), Pj.translation(), z, T, False
        )[0]
        psi = yaw_rad(Pi.rotation().matrix())
        c, s = math.cos(psi), math.sin(psi)
        RzT = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        np.testing.assert_allclose(f.unwhitenedError(v), RzT @ (Pj.translation() - Pi.translation()) / T + b - z)
        np.testing.assert_allclose(f.unwhitenedError(v), err0 + b, atol=1e-12)
        A, _ = f.linearize(v).jacobian()  # unit noise: the unwhitened Jacobian, keys in order 1, 2, 3
        N_i, N_j, N_b = _numerical_jacobians(f, v, [(1, 6), (2, 6), (3, 3)])
        np.testing.assert_allclose(A[:, :6], N_i, atol=1e-6)
        np.testing.assert_allclose(A[:, 6:12], N_j, atol=1e-6)
        np.testing.assert_allclose(A[:, 12:], N_b, atol=1e-8)
        np.testing.assert_allclose(A[:, 12:], np.eye(3), atol=0)
    # a full covariance whitens all three blocks alike
    L = rng.normal(size=(3, 3))
    cov = L @ L.T + 0.1 * np.eye(3)
    fw = network_factor(1, 2, z, T, gtsam.noiseModel.Gaussian.Covariance(cov), key_b=3)
    Aw, bw = fw.linearize(v).jacobian()
    J = np.hstack([N_i, N_j, N_b])
    np.testing.assert_allclose(Aw.T @ Aw, J.T @ np.linalg.solve(cov, J), atol=1e-5)
    e = err0 + b
    np.testing.assert_allclose(fw.error(v), 0.5 * e @ np.linalg.solve(cov, e), rtol=1e-10)


def test_gauss_markov_factor_is_the_linear_first_order_chain():
    """``N(k+1) - phi N(k)`` whitened by ``sigma``: error, Jacobians (central differences) and gtsam's error."""
    rng = np.random.default_rng(12)
    phi, sig = np.array([0.99, 0.9, 0.0]), np.array([0.02, 0.05, 1e-4])
    f = gauss_markov_factor(1, 2, phi, sig)
    a, b = rng.normal(size=3), rng.normal(size=3)
    v = gtsam.Values()
    v.insert(1, a)
    v.insert(2, b)
    r = (b - phi * a) / sig
    assert f.error(v) == pytest.approx(0.5 * r @ r, rel=1e-12)
    A, rhs = f.linearize(v).jacobian()
    np.testing.assert_allclose(A, np.hstack([np.diag(-phi / sig), np.diag(1 / sig)]), rtol=1e-12)
    np.testing.assert_allclose(-rhs, r, rtol=1e-10)  # gtsam's b = -whitened error at the linearisation point
    lc = gtsam.NonlinearFactorGraph()
    lc.add(f)
    for c in range(3):  # along the tangents: the whitened error moves by the columns of A
        d = np.zeros(3)
        d[c] = 1e-3
        for key, col in ((1, c), (2, 3 + c)):
            delta = gtsam.VectorValues()
            delta.insert(1, d if key == 1 else np.zeros(3))
            delta.insert(2, d if key == 2 else np.zeros(3))
            moved = v.retract(delta)
            r2 = (moved.atVector(2) - phi * moved.atVector(1)) / sig
            np.testing.assert_allclose((r2 - r) / 1e-3, A[:, col], rtol=1e-7, atol=1e-6)


def test_graph_of_the_states(walk):
    """Per keyframe one ``N`` key (zero), a prior on ``N(0)``, a Gauss-Markov factor per interval (with
    ``phi = exp(-dt / tau)``, ``sigma^2 (1 - phi^2)``, also across a broken IMU chain), the network factor
    on ``X(i), X(j), N(j)``; none of it with the default settings."""
    seq, _ = walk
    flagged = seq.replace(attrs={**seq.attrs, "imu_gaps_s": "[[20.0, 20.5]]"})  # breaks the IMU chain
    cfg = replace(ON, network_bias_sigma_m_s=(0.15, 0.15, 0.0))
    prep = _prepare(flagged, cfg, "gt")
    gb, off = _GraphBuilder(prep, cfg), _GraphBuilder(prep, SmootherConfig())
    K = prep.kf.shape[0]
    assert off.bias_sigma is None and off.variables_per_keyframe == 3 and gb.variables_per_keyframe == 4
    assert len(off.key_dims(range(K))) == 3 * K and len(gb.key_dims(range(K))) == 4 * K
    assert off.values(range(3), *[np.zeros((3, 3, 3)) + np.eye(3)] + [np.zeros((3, 3))] * 4).size() == 9
    vals = gb.values(range(3), *[np.zeros((3, 3, 3)) + np.eye(3)] + [np.zeros((3, 3))] * 4)
    assert vals.size() == 12 and np.all(vals.atVector(gb.N(2)) == 0)
    assert len(gb.prior_factors()) == len(off.prior_factors()) + 1
    prior = gb.prior_factors()[-1]
    v0 = gtsam.Values()
    v0.insert(gb.N(0), np.array([0.15, 0.3, 0.0]))
    assert list(prior.keys()) == [gb.N(0)] and prior.error(v0) == pytest.approx(0.5 * (1 + 4))
    broken = int(np.flatnonzero(prep.interval_kind == 2)[0])
    for k in (0, broken):
        pim = gb.pim(k)
        assert (pim is None) == (k == broken)
        fs, fs_off = gb.imu_factors(k, pim), off.imu_factors(k, pim)
        assert len(fs) == len(fs_off) + 1 and list(fs[-1].keys()) == [gb.N(k), gb.N(k + 1)]
        dt = float(prep.t_kf[k + 1] - prep.t_kf[k])
        phi = math.exp(-dt / TAU_S)
        A, _ = fs[-1].linearize(_zeros(gb, k)).jacobian()
        s = 0.15 * math.sqrt(1 - phi * phi)
        expected = np.diag([-phi / s, -phi / s, 0.0])
        np.testing.assert_allclose(A[:, :3], expected, rtol=1e-9)  # the zero-sigma axis: white, phi = 0
        np.testing.assert_allclose(np.diag(A[:, 3:]), [1 / s, 1 / s, 1 / NETWORK_BIAS_ZERO_SIGMA_M_S], rtol=1e-9)


def _zeros(gb, k):
    v = gtsam.Values()
    v.insert(gb.N(k), np.zeros(3))
    v.insert(gb.N(k + 1), np.zeros(3))
    return v


def test_network_factor_takes_the_bias_at_the_later_keyframe(walk, batch_on):
    """As the EKF adds ``b_n`` at the update (clone ``j``): each network factor's third key is ``N(j)``;
    the counters count one more variable per keyframe and one more factor per keyframe."""
    seq, _ = walk
    prep = _prepare(seq, ON, "gt")
    gb = _GraphBuilder(prep, ON)

    meas = _Measurements(np.array([3]), np.array([13]), np.array([1.0]), np.zeros((1, 3)), np.eye(3)[None] * 0.01)
    assert list(gb.net_factor(meas, 0).keys()) == [gb.X(3), gb.X(13), gb.N(13)]
    K = batch_on.counters["keyframes"]
    off = run_smoother(seq, _biased(seq), SmootherConfig(marginals=True))
    assert batch_on.counters["variables"] == off.counters["variables"] + K
    assert batch_on.counters["factors"] == off.counters["factors"] + K  # K - 1 Gauss-Markov factors, one prior


# ------------------------------------------------------------------ runs


def test_default_settings_leave_the_smoother_unchanged(walk):
    """Sigma all zero (any tau): the same arrays, bit for bit; a vanishing sigma: nearly the same run."""
    seq, _ = walk
    base = run_smoother(seq, _biased(seq), SmootherConfig(marginals=True))
    tau = run_smoother(seq, _biased(seq), SmootherConfig(marginals=True, network_bias_tau_s=3.0))
    for name in ("p_w_m", "v_w_m_s", "q_wb_xyzw", "b_g", "b_a", "p_sigma_m", "yaw_sigma_rad"):
        np.testing.assert_array_equal(getattr(tau, name), getattr(base, name))
    assert tau.final_error == base.final_error and tau.counters == base.counters
    tiny = run_smoother(seq, _biased(seq), replace(SmootherConfig(marginals=True), network_bias_sigma_m_s=(1e-6,) * 3))
    assert tiny.ok and np.max(np.linalg.norm(tiny.p_w_m - base.p_w_m, axis=1)) < 1e-4


def test_states_absorb_the_correlated_error_batch_chunked_fixed_lag(walk, batch_on):
    """On the walk with a 0.15 m/s Gauss-Markov error: the states halve the batch ATE (measured 5.8 ->
    2.8 m); the exact chunked batch (three 20 s chunks, forward and backward, ``N(a)`` in the separators)
    reaches the single graph's optimum (measured 5 mm); fixed lag runs with the states (ATE 2.9 m),
    its marginals included."""
    seq, _ = walk
    off = run_smoother(seq, _biased(seq), SmootherConfig())
    assert batch_on.ok, batch_on.status
    assert _ate(batch_on, seq) < 0.7 * _ate(off, seq)
    q = slice(None, None, MARGINALS_EVERY)
    assert np.all(np.isfinite(batch_on.p_sigma_m[q])) and np.all(np.isfinite(batch_on.yaw_sigma_rad[q]))
    chunked = replace(ON, batch_chunk_after_s=30.0, batch_chunk_s=20.0, batch_chunk_lookahead_s=0.0)
    c = run_smoother(seq, _biased(seq), chunked)
    assert c.ok and c.counters["batch_chunks"] == 3 and c.counters["factors"] == batch_on.counters["factors"]
    assert c.final_error == pytest.approx(batch_on.final_error, rel=1e-4)
    assert np.max(np.linalg.norm(c.p_w_m - batch_on.p_w_m, axis=1)) < 0.03
    np.testing.assert_allclose(c.yaw_sigma_rad[q], batch_on.yaw_sigma_rad[q], rtol=0.01)
    look = run_smoother(seq, _biased(seq), replace(chunked, batch_chunk_lookahead_s=10.0))
    assert look.ok and _ate(look, seq) < 0.7 * _ate(off, seq)
    f = run_smoother(seq, _biased(seq), ON, mode="fixed_lag")
    assert f.ok, f.status
    assert _ate(f, seq) < 0.7 * _ate(off, seq)
    assert np.all(np.isfinite(f.p_sigma_m[q])) and np.all(np.isfinite(f.p_lagged_w_m))


# ------------------------------------------------------------------ consistency

#: Priors matching the simulator's phone turn-on biases (tests/test_ekf.py's ORACLE_CFG), the oracle's
#: white covariance as reported.
CONSISTENCY_CFG = SmootherConfig(
    imu=ImuConfig(noise="phone"),
    meas_cov_scale=1.0,
    marginals=True,
    init=SmootherInitConfig(sigma_b_g_rad_s=3.5e-3, sigma_b_a_m_s2=0.049),
)


def _nees(cfg: SmootherConfig, n_runs: int) -> dict[str, float]:
    """Average NEES over ``n_runs`` 60 s phone-grade runs (seeds 200 ...) and the marginals' keyframes
    with t in [10, 60] s, the oracle's velocities carrying the Gauss-Markov error, the initial state drawn
    from the prior. Position: ``sum_axes (e / sigma)^2`` with the world-axis sigmas the result reports
    (``p_sigma_m``, the diagonal of the marginal position covariance): mean 3 when consistent; yaw:
    ``(e / yaw_sigma)^2``."""
    p, yaw = [], []
    for seed in range(200, 200 + n_runs):
        seq, _ = _sim_uncached(seed, 60.0, "phone_no_scale")
        init = _perturbed_init(seq, cfg, np.random.default_rng(1000 + seed))
        res = run_smoother(seq, _biased(seq, seed), cfg, mode="batch", init=init)  # type: ignore[arg-type]
        assert res.ok, res.status
        q = np.isfinite(res.p_sigma_m[:, 0]) & (res.t_s >= 10.0)
        k = np.rint((res.t_s[q] - seq.imu.t_s[0]) * seq.imu_rate_hz).astype(int)
        e = res.p_w_m[q] - seq.gt.p_w_m[k]
        p.append(np.sum((e / res.p_sigma_m[q]) ** 2, axis=1))
        R_gt = Rotation.from_quat(seq.gt.q_wb_xyzw[k]).as_matrix()
        dpsi = np.angle(np.exp(1j * (yaw_rad(Rotation.from_quat(res.q_wb_xyzw[q]).as_matrix()) - yaw_rad(R_gt))))
        yaw.append(dpsi**2 / res.yaw_sigma_rad[q] ** 2)
    return {"p": float(np.mean(p, axis=0).mean()), "yaw": float(np.mean(yaw, axis=0).mean())}


def test_gauss_markov_states_make_the_smoother_consistent():
    """12 runs x 60 s (about 1 s each), oracle 0.05 m/s white plus a Gauss-Markov error of 0.15 m/s and
    10 s (vertical 0.02 m/s), batch smoother. Measured (seeds 200-211): position NEES 3.51 with the states
    (bounds 1.78-4.54), 521 without. Yaw: 0.24 with, 5.7 without; the smoother's yaw is pessimistic on
    these runs even with white errors and no states (0.33; its preset noise densities are 1.6-1.7x the
    simulated ones), so only its overconfidence is bounded here."""
    n = 12
    with_states = replace(CONSISTENCY_CFG, network_bias_sigma_m_s=tuple(SIGMA_B), network_bias_tau_s=TAU_S)
    nees = _nees(with_states, n)
    lo, hi = _bounds(n, 3)
    assert lo < nees["p"] < hi, (nees, (lo, hi))
    assert nees["yaw"] < _bounds(n, 1)[1], nees
    white = _nees(CONSISTENCY_CFG, n)
    assert white["p"] > 3 * hi, white
