"""The fixed-lag smoother: gtsam's ``IncrementalFixedLagSmoother`` over iSAM2, fed one keyframe at a
time (docs/filters_smoother.md, section Fixed lag)."""

from __future__ import annotations

import math
import time

import numpy as np

from filter.smoother.config import MARGINALS_EVERY, SmootherConfig
from filter.smoother.graph import _GraphBuilder, _progress
from filter.smoother.lm import _first_line
from filter.smoother.marginals import _sigmas_from_cov
from filter.smoother.measurements import _Measurements
from filter.smoother.result import SmootherResult, _empty_arrays, _Solve
from lio.geometry import Rotation
from lio.status import OK, RunStatus, Status

#: iSAM2 relinearises the variables whose update exceeds this (rad / m / m/s; gtsam's default 0.1
#: halved) ...
ISAM_RELINEARIZE_THRESHOLD = 0.05
#: ... checked every this many updates (half a second of keyframes at 10 Hz).
ISAM_RELINEARIZE_SKIP = 5
#: Extra iSAM2 ``update()`` calls (relinearisation steps) per keyframe: none, one update per keyframe.
FIXED_LAG_EXTRA_ITERATIONS = 0


class _FixedLag:
    """IncrementalFixedLagSmoother over iSAM2 (QR) fed one keyframe at a time, with its outputs."""

    def __init__(self, gb: _GraphBuilder, meas: _Measurements, cfg: SmootherConfig):
        gtsam = gb.gtsam
        self.gb, self.meas, self.cfg = gb, meas, cfg
        isam = gtsam.ISAM2Params()
        isam.setRelinearizeThreshold(ISAM_RELINEARIZE_THRESHOLD)
        isam.relinearizeSkip = int(ISAM_RELINEARIZE_SKIP)
        isam.setFactorization("QR")  # Cholesky hits IndeterminantLinearSystem on these stiff IMU chains
        self.smoother = gtsam.IncrementalFixedLagSmoother(float(cfg.lag_s), isam)
        self.by_j: dict[int, list[int]] = {}
        for m in range(meas.z.shape[0]):
            self.by_j.setdefault(int(meas.j[m]), []).append(m)
        self.t_kf = gb.prep.t_kf
        K = self.t_kf.shape[0]
        self.out = _empty_arrays(K)
        self.lag_p, self.lag_q = np.full((K, 3), np.nan), np.full((K, 4), np.nan)
        self.p_sig = np.full((K, 3), np.nan) if cfg.marginals else None
        self.yaw_sig = np.full(K, np.nan) if cfg.marginals else None
        st = gb.prep.st
        self.pose = gtsam.Pose3(gtsam.Rot3(st.R_wb), st.p_w_m)
        self.vel = np.array(st.v_w_m_s, dtype=float)
        self.bias = gb.bias_hat
        self.net_bias = np.zeros(3)  # the network's Gauss-Markov error N(k), with network_bias
        self.n_factors = 0
        self.next_lagged = 0

    def add(self, k: int) -> None:
        """Keyframe k: its IMU factor (about the current bias; with the Gauss-Markov factor), its
        measurements, the pim prediction as its initial value (``N(k)``: ``phi N(k-1)``); one update; the
        estimate of k into the outputs."""
        gb, gtsam = self.gb, self.gb.gtsam
        factors = gtsam.NonlinearFactorGraph()
        if k == 0:
            for f in gb.prior_factors():
                factors.add(f)
        else:
            pim = gb.pim(k - 1, self.bias)
            for f in gb.imu_factors(k - 1, pim):
                factors.add(f)
            if pim is not None:
                nav = pim.predict(gtsam.NavState(self.pose, self.vel), self.bias)
                self.pose, self.vel = nav.pose(), np.asarray(nav.velocity())
        for m in self.by_j.get(k, []):
            factors.add(gb.net_factor(self.meas, m))
        for f in gb.zupt_factors([k]):
            factors.add(f)
        values = gtsam.Values()
        values.insert(gb.X(k), self.pose)
        values.insert(gb.V(k), self.vel)
        values.insert(gb.B(k), self.bias)
        t = float(self.t_kf[k])
        stamps = {gb.X(k): t, gb.V(k): t, gb.B(k): t}
        if gb.bias_sigma is not None:
            if k > 0:
                self.net_bias = self.net_bias * math.exp(-(t - float(self.t_kf[k - 1])) / self.cfg.network_bias_tau_s)
            values.insert(gb.N(k), self.net_bias)
            stamps[gb.N(k)] = t
        self.n_factors += int(factors.size())
        self.smoother.update(factors, values, stamps)
        for _ in range(FIXED_LAG_EXTRA_ITERATIONS):
            self.smoother.update()
        self._store(k)

    def _store(self, k: int) -> None:
        """The smoother's estimate of keyframe k: the next prediction's start and its outputs."""
        gb, sm = self.gb, self.smoother
        self.pose = sm.calculateEstimatePose3(gb.X(k))
        self.vel = np.asarray(sm.calculateEstimateVector(gb.V(k)))
        self.bias = sm.calculateEstimateConstantBias(gb.B(k))
        if gb.bias_sigma is not None:
            self.net_bias = np.asarray(sm.calculateEstimateVector(gb.N(k)))
        R = self.pose.rotation().matrix()
        self.out["p"][k] = self.pose.translation()
        self.out["q"][k] = Rotation.from_matrix(R).as_quat()
        self.out["v"][k] = self.vel
        self.out["bg"][k] = self.bias.gyroscope()
        self.out["ba"][k] = self.bias.accelerometer()
        if self.p_sig is not None and self.yaw_sig is not None and k % MARGINALS_EVERY == 0:
            self.p_sig[k], self.yaw_sig[k] = _sigmas_from_cov(R, sm.marginalCovariance(gb.X(k)))

    def read_lagged(self, upto_time: float | None) -> None:
        """Each keyframe's estimate just before it leaves the window (``None``: all remaining ones)."""
        K = self.t_kf.shape[0]
        while self.next_lagged < K and (upto_time is None or self.t_kf[self.next_lagged] < upto_time + 1e-6):
            try:
                P = self.smoother.calculateEstimatePose3(self.gb.X(self.next_lagged))
                self.lag_p[self.next_lagged] = P.translation()
                self.lag_q[self.next_lagged] = Rotation.from_matrix(P.rotation().matrix()).as_quat()
            except Exception:  # noqa: BLE001 - already marginalised: keep NaN
                pass
            self.next_lagged += 1

    def window_error(self) -> float:
        """gtsam's error of the factors left in the window (NaN where it cannot be evaluated)."""
        try:
            return float(self.smoother.getFactors().error(self.smoother.calculateEstimate()))
        except Exception:  # noqa: BLE001
            return float("nan")


def _run_fixed_lag(run: _Solve) -> SmootherResult:
    """Every keyframe through :class:`_FixedLag`: the causal estimates, each keyframe's last one in the
    window (``p_lagged_w_m``), the window's final error; a failed update stops the run (status
    ``optimizer_failed: at keyframe k: ...``, the keyframes after it NaN)."""
    t0 = time.perf_counter()
    prep, cfg = run.prep, run.cfg
    fl = _FixedLag(_GraphBuilder(prep, cfg), run.meas, cfg)
    K = prep.kf.shape[0]
    status, k_done = OK, -1
    try:
        for k in _progress(range(K), run.progress, K, "fixed-lag"):
            fl.add(k)
            if k + 1 < K:
                fl.read_lagged(float(fl.t_kf[k + 1]) - cfg.lag_s)
            k_done = k
        fl.read_lagged(None)
        total_error = fl.window_error()
    except Exception as exc:  # noqa: BLE001 - IndeterminantLinearSystemException etc.
        why = f"at keyframe {k_done + 1}: {exc.__class__.__name__}: {_first_line(exc)}"
        status = RunStatus(Status.OPTIMIZER_FAILED, why)
        total_error = float("nan")
    counters = dict(run.counters)
    counters.update(run.factor_counts(fl.n_factors, fl.gb.variables_per_keyframe * K))
    timings = dict(run.timings)
    timings["optimize_s"] = time.perf_counter() - t0
    fit = {"status": status, "counters": counters, "final_error": total_error, "initial_error": float("nan")}
    fit.update(iterations=K * (1 + FIXED_LAG_EXTRA_ITERATIONS), timings=timings)
    return run.result("fixed_lag", fl.out, fit, fl.p_sig, fl.yaw_sig, lagged=(fl.lag_p, fl.lag_q))
