"""The network's time-correlated velocity error: white noise plus a first-order Gauss-Markov process,
fitted on the errors' autocorrelation (:func:`lio.calibration.fit_error_correlation`) and modelled by
the EKF as 3 more error states (``ekf.network_bias_sigma_m_s``, ``network_bias_tau_s``).

Checked against independent truth: the fit recovers the fraction and correlation time of synthetic
errors generated with known ones; the EKF fed by an oracle whose velocities carry a Gauss-Markov error
is consistent (NEES of position and yaw within the chi-square bounds of the runs' average) with the
states and overconfident without them."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from filter.ekf import run_ekf
from filter.sources import OracleSource
from lio.calibration import error_autocorrelation, fit_error_correlation
from lio.errors import LioError
from tests.test_ekf import ORACLE_CFG, _bounds, _nees_runs, _sim_uncached

DT_S = 0.05  # one window every 10 samples at 200 Hz


def _gauss_markov(n: int, dt_s: float, sigma: np.ndarray, tau_s: float, rng) -> np.ndarray:
    """A stationary first-order Gauss-Markov sequence (n, 3) of sigmas ``sigma`` (3,)."""
    a = np.exp(-dt_s / tau_s)
    w = rng.normal(size=(n, 3)) * sigma * np.sqrt(1 - a * a)
    b = np.empty((n, 3))
    b[0] = rng.normal(size=3) * sigma
    for k in range(1, n):
        b[k] = a * b[k - 1] + w[k]
    return b


def _window_errors(n: int, sigma_w: np.ndarray, sigma_b: np.ndarray, tau_s: float, rng) -> np.ndarray:
    """Errors of overlapping 1 s windows (a 20-sample moving average of white noise, rescaled to ``sigma_w``)
    plus a Gauss-Markov part."""
    white = rng.normal(size=(n + 19, 3))
    ma = np.stack([np.convolve(white[:, k], np.ones(20) / 20, mode="valid") for k in range(3)], axis=1)
    return ma / ma.std(axis=0) * sigma_w + _gauss_markov(n, DT_S, sigma_b, tau_s, rng)


def test_fit_recovers_fraction_and_correlation_time():
    rng = np.random.default_rng(0)
    sigma_w, sigma_b, tau = np.array([0.1, 0.1, 0.05]), np.array([0.1, 0.06, 0.0]), 8.0
    errs = [_window_errors(2400, sigma_w, sigma_b, tau, rng) for _ in range(16)]  # 16 x 120 s
    fit = fit_error_correlation(errs, DT_S, 1.0)  # measured: tau 7.25 s, phi 0.52 / 0.22 / 0.01
    phi = sigma_b**2 / (sigma_w**2 + sigma_b**2)  # 0.5, 0.26, 0
    assert fit.tau_s == pytest.approx(tau, rel=0.25)
    np.testing.assert_allclose(fit.bias_fraction, phi, atol=0.08)
    np.testing.assert_allclose(fit.sigma_m_s[:2], sigma_b[:2], rtol=0.2)
    assert fit.sigma_m_s[2] < 0.02
    rho = error_autocorrelation(errs, 10)
    assert rho[0] == pytest.approx(np.ones(3)) and np.all(rho[10, :2] > rho[10, 2])  # correlated within a window


def test_fit_refuses_recordings_too_short():
    with pytest.raises(LioError, match="too short"):
        fit_error_correlation([np.ones((30, 3))], DT_S, 1.0)


class _BiasedOracle(OracleSource):
    """The oracle's mean velocities plus a Gauss-Markov error in the network frame, drawn once per run on a
    fine grid and read at each request's window start."""

    def __init__(self, seq, sigma_m_s: float, sigma_b: np.ndarray, tau_s: float, seed: int) -> None:
        super().__init__(seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, sigma_m_s, seed=seed)
        self.t_b = np.arange(seq.gt.t_s[0] - 2.0, seq.gt.t_s[-1] + 2.0, 0.01)
        self.b = _gauss_markov(len(self.t_b), 0.01, sigma_b, tau_s, np.random.default_rng(500 + seed))

    def __call__(self, t_i_s, t_j_s, imu_n=None):
        z, cov = super().__call__(t_i_s, t_j_s, imu_n)
        t = np.atleast_1d(t_i_s).astype(float)
        return z + np.stack([np.interp(t, self.t_b, self.b[:, k]) for k in range(3)], axis=1), cov


def _nees(cfg, n_runs: int, sigma_b: np.ndarray, tau_s: float) -> dict[str, float]:
    """Average NEES over ``n_runs`` 60 s phone-grade runs and t in [10, 60] s, the oracle's velocities carrying
    the Gauss-Markov error (:func:`tests.test_ekf._nees_runs`)."""
    anees, _ = _nees_runs(
        range(200, 200 + n_runs),
        "phone_no_scale",
        cfg,
        make_source=lambda seq, seed: _BiasedOracle(seq, 0.05, sigma_b, tau_s, seed),
    )
    return anees


def test_gauss_markov_states_make_the_filter_consistent():
    """12 runs x 60 s, oracle 0.05 m/s white plus a Gauss-Markov error of 0.15 m/s and 10 s (horizontal;
    vertical 0.02 m/s). Measured (seeds 200-211): with the states position / yaw NEES 3.42 / 1.07 (bounds
    1.78-4.54 / 0.37-1.94), without them 1905 / 84.6 (the signature of white errors assumed)."""
    sigma_b, tau = np.array([0.15, 0.15, 0.02]), 10.0
    n = 12
    with_states = replace(ORACLE_CFG, network_bias_sigma_m_s=tuple(sigma_b), network_bias_tau_s=tau)
    nees = _nees(with_states, n, sigma_b, tau)
    for key, dof in (("p", 3), ("yaw", 1)):
        lo, hi = _bounds(n, dof)
        assert lo < nees[key] < hi, (key, nees, (lo, hi))
    white = _nees(ORACLE_CFG, n, sigma_b, tau)
    assert white["p"] > 3 * _bounds(n, 3)[1], white


def test_bias_states_layout():
    """3 more error states between the evolving states and the clones; a run without them is unchanged."""
    seq, _ = _sim_uncached(7, 20.0, "phone_no_scale")
    base = run_ekf(seq, _BiasedOracle(seq, 0.05, np.zeros(3), 10.0, 7), ORACLE_CFG)
    off = run_ekf(seq, _BiasedOracle(seq, 0.05, np.zeros(3), 10.0, 7), replace(ORACLE_CFG, network_bias_tau_s=3.0))
    np.testing.assert_array_equal(base.p_w_m, off.p_w_m)  # tau alone does not switch the states on
    on = run_ekf(
        seq,
        _BiasedOracle(seq, 0.05, np.zeros(3), 10.0, 7),
        replace(ORACLE_CFG, network_bias_sigma_m_s=(1e-6, 1e-6, 1e-6)),
    )
    np.testing.assert_allclose(on.p_w_m, base.p_w_m, atol=1e-4)  # a vanishing Gauss-Markov error: the same run
