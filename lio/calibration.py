"""Statistical consistency of covariances: the network's calibration, the filter's NIS and NEES (core).

Network calibration (section ``network_calibration:`` of the ``--config`` YAML): the predicted
covariance ``C`` (network frame) becomes::

    C' = D C D,   D = diag(sqrt(s_x), sqrt(s_y), sqrt(s_z)),   then C'_kk <- max(C'_kk, sigma_floor^2)

(raising diagonal entries keeps ``C'`` positive definite). The per-axis scale that maximises the
Gaussian likelihood of errors ``e`` (N, 3) under variances ``s_k sigma_k^2`` is closed form,
``s_k = mean_n(e_nk^2 / sigma_nk^2)`` (exact for a diagonal covariance); a floor is then chosen on
a grid when it lowers the NLL.

Diagnostics: the NLL per dimension ``mean_n 0.5 (e^T C^-1 e + log det C) / 3`` (the training loss's
``val_nll``, without ``0.5 log 2 pi``), the fraction of per-axis errors inside 1/2/3 sigma
(68.3 / 95.4 / 99.7 % for a Gaussian) and of 3-D Mahalanobis distances inside the chi-square(3)
quantiles of the same probabilities.

Filter consistency: the mean NIS of ``n`` accepted 3-D updates is ``chi2(3 n) / n`` for a consistent
filter with independent innovations, which gives its 95 % band; NEES of position (3 dof) and yaw
(1 dof) against ground truth, averaged over a run.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from lio.config import NonNegativeFloat, PositiveFloat, lio_config
from lio.errors import LioError

#: Probabilities of the 1/2/3-sigma intervals of a 1-D Gaussian.
SIGMA_PROBS = tuple(math.erf(k / math.sqrt(2.0)) for k in (1, 2, 3))  # 2 Phi(k) - 1
#: Floors tried by :func:`fit_calibration` [m/s] (0 = none).
CONFIG_DIGITS = 6  # significant digits of a fitted value written into a config
FLOOR_GRID_M_S = (0.0, *np.geomspace(1e-3, 1.0, 31).tolist())


@lio_config
class NetworkCalibration:
    """``network_calibration:``: per-axis variance scale (network frame) and a sigma floor [m/s]."""

    cov_scale: tuple[PositiveFloat, PositiveFloat, PositiveFloat] = (1.0, 1.0, 1.0)
    sigma_floor_m_s: NonNegativeFloat = 0.0

    @property
    def identity(self) -> bool:
        return self.cov_scale == (1.0, 1.0, 1.0) and self.sigma_floor_m_s == 0.0

    def apply(self, cov: np.ndarray) -> np.ndarray:
        """``C' = D C D`` then each variance floored at ``sigma_floor_m_s^2``; ``cov`` (..., 3, 3)."""
        return calibrate_cov(cov, np.asarray(self.cov_scale), self.sigma_floor_m_s)


def calibrate_cov(cov: np.ndarray, scale: np.ndarray, floor_m_s: float = 0.0) -> np.ndarray:
    """``D cov D`` with ``D = diag(sqrt(scale))``, diagonal floored at ``floor_m_s^2`` (a copy)."""
    d = np.sqrt(np.asarray(scale, dtype=np.float64))
    out = np.asarray(cov, dtype=np.float64) * d[:, None] * d[None, :]
    if floor_m_s > 0:
        i = np.arange(3)
        out[..., i, i] = np.maximum(out[..., i, i], floor_m_s**2)
    return out


@dataclass(frozen=True)
class CalibrationDiagnostics:
    """How well covariances ``C`` describe errors ``e`` (see module docstring)."""

    windows: int
    nll: float  # per dimension, the training loss's val_nll
    within_sigma_axis: tuple[tuple[float, float, float], ...]  # [axis][1/2/3 sigma] fractions
    within_sigma_3d: tuple[float, float, float]  # Mahalanobis^2 inside chi2(3) of SIGMA_PROBS
    mean_sq_ratio: tuple[float, float, float]  # mean(e_k^2 / C_kk): 1 when calibrated

    def to_json(self) -> dict:
        return {
            "windows": self.windows,
            "nll": self.nll,
            "within_1_2_3_sigma": {
                "x": list(self.within_sigma_axis[0]),
                "y": list(self.within_sigma_axis[1]),
                "z": list(self.within_sigma_axis[2]),
                "3d": list(self.within_sigma_3d),
                "expected": list(SIGMA_PROBS),
            },
            "mean_sq_ratio": list(self.mean_sq_ratio),
        }


def _check(err: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    err, cov = np.asarray(err, dtype=np.float64), np.asarray(cov, dtype=np.float64)
    if err.ndim != 2 or err.shape[1] != 3 or cov.shape != (len(err), 3, 3):
        raise LioError(f"need errors (N, 3) and covariances (N, 3, 3), got {err.shape} and {cov.shape}", field="cov")
    if len(err) == 0:
        raise LioError("no windows to calibrate on", field="windows")
    return err, cov


def gaussian_nll(err: np.ndarray, cov: np.ndarray) -> float:
    """``mean_n 0.5 (e^T C^-1 e + log det C) / 3`` (no ``0.5 log 2 pi``)."""
    err, cov = _check(err, cov)
    L = np.linalg.cholesky(0.5 * (cov + np.swapaxes(cov, 1, 2)))
    z = np.linalg.solve(L, err[:, :, None])[:, :, 0]
    log_det = 2.0 * np.log(np.diagonal(L, axis1=1, axis2=2)).sum(1)
    return float(np.mean(0.5 * ((z * z).sum(1) + log_det) / 3.0))


def diagnose(err: np.ndarray, cov: np.ndarray) -> CalibrationDiagnostics:
    """NLL and the 1/2/3-sigma fractions of errors ``err`` (N, 3) under covariances ``cov`` (N, 3, 3)."""
    err, cov = _check(err, cov)
    var = np.diagonal(cov, axis1=1, axis2=2)
    z = np.abs(err) / np.sqrt(var)
    axis = tuple(tuple(float(np.mean(z[:, k] < m)) for m in (1, 2, 3)) for k in range(3))
    maha = mahalanobis_sq(err, cov)
    from scipy.stats import chi2  # imported here: scipy.stats costs a second at start-up

    q = chi2.ppf(SIGMA_PROBS, 3)
    ratio = np.mean(err**2 / var, axis=0)
    return CalibrationDiagnostics(
        int(len(err)),
        gaussian_nll(err, cov),
        axis,  # type: ignore[arg-type]
        tuple(float(np.mean(maha < qi)) for qi in q),  # type: ignore[arg-type]
        tuple(float(r) for r in ratio),  # type: ignore[arg-type]
    )


def closed_form_scale(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """The per-axis variance scale of maximum likelihood, ``s_k = mean_n(e_nk^2 / C_nkk)`` (3,)."""
    err, cov = _check(err, cov)
    return np.mean(err**2 / np.diagonal(cov, axis1=1, axis2=2), axis=0)


@dataclass(frozen=True)
class CalibrationFit:
    """:func:`fit_calibration`'s result: the calibration and the diagnostics before and after."""

    calibration: NetworkCalibration
    before: CalibrationDiagnostics
    after: CalibrationDiagnostics
    correlation: ErrorCorrelation | None = None  # the errors' time correlation (fit_error_correlation)

    def to_json(self) -> dict:
        out = {
            "network_calibration": {
                "cov_scale": list(self.calibration.cov_scale),
                "sigma_floor_m_s": self.calibration.sigma_floor_m_s,
            },
            "before": self.before.to_json(),
            "after": self.after.to_json(),
        }
        if self.correlation is not None:
            out["correlation"] = self.correlation.to_json()
        return out

    def config_sections(self) -> dict:
        """The ``--config`` sections it sets: ``network_calibration`` and, with the errors' correlation, the
        EKF's and the smoother's ``network_bias_sigma_m_s`` / ``network_bias_tau_s`` (``ekf``,
        ``smoother``), to ``CONFIG_DIGITS`` significant digits so that a refit whose sums differ in the last
        bits writes the same config."""
        doc = _significant(self.to_json(), CONFIG_DIGITS)
        sections = {"network_calibration": doc["network_calibration"]}
        if self.correlation is not None:
            corr = doc["correlation"]
            for estimator in ("ekf", "smoother"):  # own lists: no YAML aliases between the sections
                sections[estimator] = {
                    "network_bias_sigma_m_s": list(corr["network_bias_sigma_m_s"]),
                    "network_bias_tau_s": corr["network_bias_tau_s"],
                }
        return sections


def _significant(value: Any, digits: int) -> Any:
    """``value`` (JSON: dicts, lists, numbers) with every float rounded to ``digits`` significant digits."""
    if isinstance(value, dict):
        return {k: _significant(v, digits) for k, v in value.items()}
    if isinstance(value, list):
        return [_significant(v, digits) for v in value]
    if isinstance(value, float) and np.isfinite(value):
        return float(f"{value:.{digits}g}")
    return value


def fit_calibration(
    err: np.ndarray, cov: np.ndarray, floors_m_s: tuple[float, ...] | None = FLOOR_GRID_M_S
) -> CalibrationFit:
    """The closed-form per-axis scale and, of the floors ``floors_m_s`` (``None``: none), the one with the
    lowest NLL, kept only when it lowers the NLL by more than 1e-4. With a floor ``f`` the scale solves
    its likelihood equation ``s_k = mean(e_k^2 / sigma_k^2)`` over the windows above the floor
    (``s_k sigma_k^2 > f^2``), by fixed-point iteration from the closed form."""
    err, cov = _check(err, cov)
    scale = closed_form_scale(err, cov)
    if not np.all(np.isfinite(scale) & (scale > 0)):
        raise LioError(f"cannot fit a variance scale: {scale.tolist()}", field="cov_scale")
    best = (gaussian_nll(err, calibrate_cov(cov, scale)), scale, 0.0)
    ratio = err**2 / np.diagonal(cov, axis1=1, axis2=2)
    var = np.diagonal(cov, axis1=1, axis2=2)
    for f in floors_m_s or ():
        if f <= 0:
            continue
        s = scale.copy()
        for _ in range(20):
            above = s * var > f * f
            s = np.array([ratio[above[:, k], k].mean() if above[:, k].any() else s[k] for k in range(3)])
        nll = gaussian_nll(err, calibrate_cov(cov, s, f))
        if nll < best[0] - 1e-4:
            best = (nll, s, float(f))
    cal = NetworkCalibration(cov_scale=tuple(float(x) for x in best[1]), sigma_floor_m_s=best[2])  # type: ignore[arg-type]
    return CalibrationFit(cal, diagnose(err, cov), diagnose(err, cal.apply(cov)))


# ------------------------------------------------------------------------------------------------
# Time correlation of the network's errors

#: Correlation times tried by :func:`fit_error_correlation` [s].
TAU_GRID_S = tuple(np.geomspace(0.25, 300.0, 81).tolist())
#: Bias fractions below this count as none (the axis' Gauss-Markov sigma is set to 0).
MIN_BIAS_FRACTION = 0.01


@dataclass(frozen=True)
class ErrorCorrelation:
    """:func:`fit_error_correlation`'s result: per network-frame axis the stationary sigma [m/s] of the
    Gauss-Markov part of the velocity error, its fraction of the error variance, and the shared correlation
    time [s]; the pooled autocorrelation it was fitted to (``lags_s``, ``acf`` (L, 3))."""

    sigma_m_s: tuple[float, float, float]
    bias_fraction: tuple[float, float, float]
    tau_s: float
    lags_s: np.ndarray
    acf: np.ndarray

    def to_json(self) -> dict:
        return {
            "network_bias_sigma_m_s": list(self.sigma_m_s),
            "network_bias_tau_s": self.tau_s,
            "bias_fraction": list(self.bias_fraction),
        }


def error_autocorrelation(err_seqs: list[np.ndarray], max_lag: int) -> np.ndarray:
    """``rho_k(l) = sum e_k(t) e_k(t + l) / sum e_k(t)^2`` per axis, pooled over the sequences (not demeaned:
    a bias that lasts a whole recording is part of what is measured); lags ``0 .. max_lag`` samples, (L, 3)."""
    num = np.zeros((max_lag + 1, 3))
    cnt = np.zeros(max_lag + 1)
    for e in err_seqs:
        e = np.asarray(e, dtype=np.float64)
        for lag in range(min(max_lag, len(e) - 1) + 1):
            num[lag] += np.einsum("ij,ij->j", e[: len(e) - lag], e[lag:])
            cnt[lag] += len(e) - lag
    if cnt[0] == 0 or np.any(num[0] <= 0):
        raise LioError("no errors to correlate (or an axis without any)", field="windows")
    cov = num / np.maximum(cnt, 1)[:, None]
    return cov / cov[0]


def fit_error_correlation(
    err_seqs: list[np.ndarray], dt_s: float, window_s: float, max_lag_s: float = 60.0
) -> ErrorCorrelation:
    """The network's window-velocity errors ``e`` (per sequence (N_i, 3), network frame, one window every
    ``dt_s``) as white noise plus a first-order Gauss-Markov process. Past the windows' overlap
    (lags >= ``window_s + dt_s``) the white part's autocorrelation is 0, so there
    ``rho_k(l) = phi_k exp(-l / tau)``: ``tau`` on :data:`TAU_GRID_S` minimising the squared misfit of the
    horizontal axes, ``phi_k`` its least-squares fraction (clipped to [0, 1]), and
    ``sigma_k = sqrt(phi_k mean(e_k^2))`` (0 where ``phi_k`` < :data:`MIN_BIAS_FRACTION`)."""
    if not (dt_s > 0 and window_s > 0):
        raise LioError(f"need dt_s > 0 and window_s > 0, got {dt_s:g}, {window_s:g}", field="dt_s")
    longest = max((len(e) for e in err_seqs), default=0)
    max_lag = min(int(round(max_lag_s / dt_s)), longest // 2)
    first = int(math.ceil((window_s + dt_s) / dt_s - 1e-9))
    if max_lag < first + 2:
        raise LioError(
            f"the recordings are too short to fit the errors' correlation (need > {2 * (first + 2) * dt_s:.1f} s)",
            field="windows",
        )
    rho = error_autocorrelation(err_seqs, max_lag)
    lags = np.arange(max_lag + 1) * dt_s
    lag_fit, rho_fit = lags[first:], rho[first:]
    best: tuple[float, float, np.ndarray] = (math.inf, TAU_GRID_S[0], np.zeros(3))
    for tau in TAU_GRID_S:
        g = np.exp(-lag_fit / tau)
        phi = np.clip(g @ rho_fit / (g @ g), 0.0, 1.0)
        sse = float(np.sum((rho_fit[:, :2] - g[:, None] * phi[None, :2]) ** 2))
        if sse < best[0]:
            best = (sse, float(tau), phi)
    _, tau, phi = best
    phi = np.where(phi < MIN_BIAS_FRACTION, 0.0, phi)
    mean_sq = np.mean(np.concatenate([np.asarray(e, dtype=np.float64) for e in err_seqs]) ** 2, axis=0)
    sigma = np.sqrt(phi * mean_sq)
    return ErrorCorrelation(
        tuple(float(x) for x in sigma),  # type: ignore[arg-type]
        tuple(float(x) for x in phi),  # type: ignore[arg-type]
        tau,
        lags,
        rho,
    )


# ------------------------------------------------------------------------------------------------
# Filter consistency


def nis_band95(n: int, dof: int = 3) -> tuple[float, float]:
    """The 95 % band of the mean of ``n`` independent ``chi2(dof)`` values, ``chi2(dof n) / n``."""
    from scipy.stats import chi2

    if n < 1:
        raise LioError(f"need at least one NIS value, got {n}", field="nis")
    return float(chi2.ppf(0.025, dof * n) / n), float(chi2.ppf(0.975, dof * n) / n)


def nis_summary(nis: np.ndarray, accepted: np.ndarray, dof: int = 3) -> dict:
    """``{"nis_mean", "nis_count", "nis_dof", "nis_band95", "nis_inside"}`` of the accepted, finite NIS
    values (``None`` for the mean and band without any)."""
    x = np.asarray(nis, dtype=np.float64)[np.asarray(accepted, dtype=bool)]
    return nis_pooled(float(np.sum(x[np.isfinite(x)])), int(np.isfinite(x).sum()), dof)


def nis_pooled(nis_sum: float, count: int, dof: int = 3) -> dict:
    """:func:`nis_summary` from the sum and the count of the NIS values."""
    if count < 1:
        return {"nis_mean": None, "nis_count": 0, "nis_dof": dof, "nis_band95": None, "nis_inside": None}
    mean, band = nis_sum / count, nis_band95(count, dof)
    return {
        "nis_mean": mean,
        "nis_count": count,
        "nis_dof": dof,
        "nis_band95": list(band),
        "nis_inside": bool(band[0] <= mean <= band[1]),
    }


def mahalanobis_sq(err: np.ndarray, cov: np.ndarray) -> np.ndarray:
    """``e_k^T P_k^-1 e_k`` (K,) of errors ``err`` (K, d) with covariances ``cov`` (K, d, d); NaN where
    either is not finite (NIS with the innovation covariance, NEES with the state's)."""
    err, cov = np.asarray(err, dtype=np.float64), np.asarray(cov, dtype=np.float64)
    ok = np.all(np.isfinite(err), axis=1) & np.all(np.isfinite(cov), axis=(1, 2))
    out = np.full(err.shape[0], np.nan)
    if ok.any():
        e, P = err[ok], cov[ok]
        out[ok] = np.einsum("ki,ki->k", e, np.linalg.solve(P, e[:, :, None])[:, :, 0])
    return out


def nees_mean(err: np.ndarray, cov: np.ndarray) -> float:
    """Mean over samples of ``e^T P^-1 e`` (:func:`mahalanobis_sq`) for errors ``err`` (K, d) and
    covariances ``cov`` (K, d, d); non-finite samples are left out."""
    m = mahalanobis_sq(err, cov)
    m = m[np.isfinite(m)]
    return float(np.mean(m)) if m.size else math.nan
