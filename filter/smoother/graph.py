"""The gtsam factors of the smoother's graph: priors, IMU factors, network and zero-velocity factors,
and the graph of a range of keyframes (docs/filters_smoother.md, section The graph)."""

from __future__ import annotations

import copy
import math

import numpy as np

from filter.frontend import InitialState
from filter.smoother.config import SmootherConfig
from filter.smoother.factors import gauss_markov_factor, network_factor
from filter.smoother.measurements import _Measurements
from filter.smoother.prepare import _Prepared
from filter.strapdown import step_rotvecs
from lio.geometry import Rotation

#: Integration uncertainty of gtsam's preintegration (covariance ``sigma^2 I`` = 1e-8): the error of
#: integrating velocity to position, small next to the IMU noise.
INTEGRATION_SIGMA = 1e-4
#: Variance factor on the noise densities of an IMU factor that bridges a gap (interpolated samples are
#: no measurement: the factor keeps the chain, not the motion).
GAP_NOISE_INFLATION = 100.0
#: Threshold of the network factor's kernel (``robust_kernel``) in whitened (sigma) units: Huber's 1.345
#: (95 % efficiency on Gaussian residuals), for the Cauchy kernel too.
ROBUST_K = 1.345
#: Threshold of the zero-velocity kernel (``zupt_robust_kernel``) in whitened units (sigma
#: ``zupt.meas_sigma_m_s``): a true stance stays inside, a false detection's many sigmas pull linearly.
ZUPT_ROBUST_K = 2.0
#: Sigma [m/s] of an axis of the network's Gauss-Markov error whose ``network_bias_sigma_m_s`` is 0: that
#: axis is white at each keyframe (``phi = 0``) with this sigma, holding its error at about zero (the
#: information form takes no zero sigma).
NETWORK_BIAS_ZERO_SIGMA_M_S = 1e-4


def _prior_covariance(st: InitialState) -> np.ndarray:
    """``M P M^T`` over gtsam's tangents ``[dtheta_b, dp_b | dv | db_a, db_g]`` (15x15) from the additive
    ``P`` over ``[dtheta_w, dv, dp_w, db_g, db_a]``: ``dtheta_b = R^T dtheta_w``, ``dp_b = R^T dp_w``."""
    M = np.zeros((15, 15))
    M[0:3, 0:3] = st.R_wb.T
    M[3:6, 6:9] = st.R_wb.T
    M[6:9, 3:6] = np.eye(3)
    M[9:12, 12:15] = np.eye(3)
    M[12:15, 9:12] = np.eye(3)
    C = M @ st.P @ M.T
    return 0.5 * (C + C.T)


class _GraphBuilder:
    """The factors of one prepared sequence: keys ``X(k)`` (Pose3 ``R_wb``, ``p_w``), ``V(k)`` (world
    velocity) and ``B(k)`` (``ConstantBias([b_a, b_g])``) per keyframe k, and with ``network_bias`` ``N(k)``
    (Vector3: the network's Gauss-Markov error in the network frame); IMU parameters for gravity
    ``[0, 0, -g]`` (z up)."""

    def __init__(self, prep: _Prepared, cfg: SmootherConfig):
        import gtsam
        from gtsam.symbol_shorthand import B, N, V, X

        self.gtsam = gtsam
        self.prep = prep
        self.cfg = cfg
        self.X, self.V, self.B, self.N = X, V, B, N
        sig = np.asarray(cfg.network_bias_sigma_m_s, dtype=float)
        #: Per-axis stationary sigmas of ``N(k)`` (the zero ones at NETWORK_BIAS_ZERO_SIGMA_M_S), or None: no N keys.
        self.bias_sigma = np.where(sig > 0, sig, NETWORK_BIAS_ZERO_SIGMA_M_S) if cfg.network_bias else None
        self.params = self._params(1.0)
        self.params_gap = self._params(GAP_NOISE_INFLATION)
        self.bias_hat = gtsam.imuBias.ConstantBias(prep.st.b_a_m_s2, prep.st.b_g_rad_s)
        imu = prep.imu
        self.acc_mid = 0.5 * (imu.acc_m_s2[1:] + imu.acc_m_s2[:-1])

    def without_bias(self) -> _GraphBuilder:
        """This builder without the ``N`` keys (the initial values are solved without them)."""
        out = copy.copy(self)
        out.bias_sigma = None
        return out

    @property
    def variables_per_keyframe(self) -> int:
        return 3 if self.bias_sigma is None else 4

    def gauss_markov_factor(self, k: int):
        """The Gauss-Markov factor ``N(k+1) - phi N(k)`` over keyframe interval k (duration ``dt``):
        ``phi = exp(-dt / tau)``, covariance ``diag(sigma^2 (1 - phi^2))``; an axis of sigma 0 gets
        ``phi = 0`` and :data:`NETWORK_BIAS_ZERO_SIGMA_M_S`. ``None`` without ``N`` keys."""
        if self.bias_sigma is None:
            return None
        dt = float(self.prep.t_kf[k + 1] - self.prep.t_kf[k])
        on = np.asarray(self.cfg.network_bias_sigma_m_s, dtype=float) > 0
        tau = self.cfg.network_bias_tau_s
        phi = np.where(on, math.exp(-dt / tau), 0.0)
        q = np.where(on, -math.expm1(-2.0 * dt / tau), 1.0)  # 1 - phi^2
        return gauss_markov_factor(self.N(k), self.N(k + 1), phi, self.bias_sigma * np.sqrt(q))

    def _params(self, inflation: float, gyro_extra_rad2_s: float = 0.0):
        """IMU parameters; ``gyro_extra_rad2_s`` is added to the gyro's density squared (saturation)."""
        gtsam = self.gtsam
        n = self.prep.imu.noise
        p = gtsam.PreintegrationCombinedParams.MakeSharedU(self.cfg.imu.gravity_m_s2)
        q_g = n.gyro_noise_density_rad_s_sqrthz**2 * inflation + gyro_extra_rad2_s
        p.setGyroscopeCovariance(np.eye(3) * q_g)
        p.setAccelerometerCovariance(np.eye(3) * n.acc_noise_density_m_s2_sqrthz**2 * inflation)
        p.setIntegrationCovariance(np.eye(3) * INTEGRATION_SIGMA**2)
        p.setBiasOmegaCovariance(np.eye(3) * n.gyro_bias_rw_rad_s2_sqrthz**2)
        p.setBiasAccCovariance(np.eye(3) * n.acc_bias_rw_m_s3_sqrthz**2)
        return p

    def pim(self, k: int, bias=None):
        """Preintegrated measurements over keyframe interval k -> k+1 (None if the chain is broken),
        linearised about ``bias`` (a ``ConstantBias``; default the initial estimate ``bias_hat``). Step n
        gets the rate ``phi_n / dt + b_g`` (strapdown's rotation vector about ``b_g``: gtsam integrates
        ``Exp((rate - b_g) dt) = Exp(phi_n)``) and the midpoint specific force. An interval with
        saturated gyro samples spreads their added attitude variance over its length."""
        kind = self.prep.interval_kind[k]
        if kind == 2:
            return None
        a, b = self.prep.kf[k], self.prep.kf[k + 1]
        imu, dt = self.prep.imu, self.prep.imu.dt_s
        params = self.params_gap if kind == 1 else self.params
        extra = 0.0 if imu.gyro_var_extra_rad2 is None else float(imu.gyro_var_extra_rad2[a:b].sum())
        if extra > 0.0:
            params = self._params(GAP_NOISE_INFLATION if kind == 1 else 1.0, extra / ((b - a) * dt))
        pim = self.gtsam.PreintegratedCombinedMeasurements(params, self.bias_hat if bias is None else bias)
        b_g = np.asarray((self.bias_hat if bias is None else bias).gyroscope())
        phi, _ = step_rotvecs(imu.omega_int[a:b], imu.gyro_rad_s[a : b + 1], dt, b_g, jacobian=False)
        rate = phi / dt + b_g
        for n in range(b - a):
            pim.integrateMeasurement(self.acc_mid[a + n], rate[n], dt)
        return pim

    def imu_factors(self, k: int, pim) -> list:
        """Factors between keyframes k and k+1 (and the Gauss-Markov factor, :meth:`gauss_markov_factor`);
        a broken chain gets weak links so the graph stays well posed."""
        gm = self.gauss_markov_factor(k)
        return self._imu_factors(k, pim) + ([] if gm is None else [gm])

    def _imu_factors(self, k: int, pim) -> list:
        gtsam = self.gtsam
        X, V, B = self.X, self.V, self.B
        if pim is not None:
            return [gtsam.CombinedImuFactor(X(k), V(k), X(k + 1), V(k + 1), B(k), B(k + 1), pim)]
        g = float(self.prep.interval_gap_s[k] + self.cfg.keyframe_dt_s)
        n = self.prep.imu.noise
        pose_sig = np.array([0.5 * g] * 3 + [3.0 * g] * 3)  # rad, m: up to ~30 deg/s, 3 m/s
        bias_sig = np.concatenate(
            [
                np.full(3, n.acc_bias_rw_m_s3_sqrthz * math.sqrt(g)),
                np.full(3, n.gyro_bias_rw_rad_s2_sqrthz * math.sqrt(g)),
            ]
        )
        return [
            gtsam.BetweenFactorPose3(X(k), X(k + 1), gtsam.Pose3(), gtsam.noiseModel.Diagonal.Sigmas(pose_sig)),
            gtsam.BetweenFactorVector(V(k), V(k + 1), np.zeros(3), gtsam.noiseModel.Isotropic.Sigma(3, 2.0 + 5.0 * g)),
            gtsam.BetweenFactorConstantBias(
                B(k), B(k + 1), gtsam.imuBias.ConstantBias(), gtsam.noiseModel.Diagonal.Sigmas(bias_sig)
            ),
        ]

    def prior_factors(self) -> list:
        """Priors on X(0), V(0), B(0) from the initial state with covariance ``M P M^T``
        (:func:`_prior_covariance`): three factors when it is block diagonal, else one joint Gaussian
        (docs/filters_smoother.md, section Priors); with ``N`` keys also the stationary ``N(0) ~ N(0,
        diag(sigma^2))``."""
        out = self._state_priors()
        if self.bias_sigma is not None:
            noise = self.gtsam.noiseModel.Diagonal.Sigmas(self.bias_sigma)
            out.append(self.gtsam.PriorFactorVector(self.N(0), np.zeros(3), noise))
        return out

    def _state_priors(self) -> list:
        gtsam = self.gtsam
        st = self.prep.st
        X, V, B = self.X(0), self.V(0), self.B(0)
        pose = gtsam.Pose3(gtsam.Rot3(st.R_wb), st.p_w_m)
        v0 = np.asarray(st.v_w_m_s, dtype=float)
        C = _prior_covariance(st)
        if not (np.any(C[:6, 6:]) or np.any(C[6:9, 9:])):
            cov = gtsam.noiseModel.Gaussian.Covariance
            return [
                gtsam.PriorFactorPose3(X, pose, cov(C[:6, :6])),
                gtsam.PriorFactorVector(V, v0, cov(C[6:9, 6:9])),
                gtsam.PriorFactorConstantBias(B, self.bias_hat, cov(C[9:, 9:])),
            ]
        A = np.linalg.cholesky(np.linalg.inv(C)).T  # |A d|^2 = d^T C^-1 d
        jf = gtsam.JacobianFactor(
            X, A[:, :6], V, A[:, 6:9], B, A[:, 9:], np.zeros(15), gtsam.noiseModel.Unit.Create(15)
        )
        lin = gtsam.Values()
        lin.insert(X, pose)
        lin.insert(V, v0)
        lin.insert(B, self.bias_hat)
        return [gtsam.LinearContainerFactor(jf, lin)]

    def _robust(self, kernel: str, k: float, base):
        """``base`` inside a Huber or Cauchy m-estimator of threshold ``k`` (whitened units), or as is."""
        est = self.gtsam.noiseModel.mEstimator
        if kernel == "none":
            return base
        return self.gtsam.noiseModel.Robust.Create((est.Huber if kernel == "huber" else est.Cauchy).Create(k), base)

    def zupt_factors(self, ks) -> list:
        """Zero-velocity priors ``V(k) = 0`` (sigma ``zupt.meas_sigma_m_s``, kernel ``zupt_robust_kernel``)
        on the stance keyframes among ``ks``."""
        cfg = self.cfg
        noise = self.gtsam.noiseModel.Isotropic.Sigma(3, cfg.zupt.meas_sigma_m_s)
        noise = self._robust(cfg.zupt_robust_kernel, ZUPT_ROBUST_K, noise)
        stance = self.prep.stance_kf
        return [self.gtsam.PriorFactorVector(self.V(int(k)), np.zeros(3), noise) for k in ks if stance[k]]

    def net_factor(self, meas: _Measurements, m: int):
        """The network factor of measurement ``m`` (kernel ``robust_kernel``), with ``N(j)`` (the EKF's
        Gauss-Markov error at the update, clone ``j``) where there are ``N`` keys."""
        base = self.gtsam.noiseModel.Gaussian.Covariance(meas.cov[m])
        base = self._robust(self.cfg.robust_kernel, ROBUST_K, base)
        i, j = int(meas.i[m]), int(meas.j[m])
        key_b = None if self.bias_sigma is None else self.N(j)
        return network_factor(self.X(i), self.X(j), meas.z[m], float(meas.T[m]), base, key_b)

    def values(self, ks, R, p, v, bg, ba, n=None):
        """gtsam Values of keyframes ``ks`` from per-keyframe arrays (``N(k)``: ``n[k]``, zero without ``n``)."""
        gtsam = self.gtsam
        out = gtsam.Values()
        for k in ks:
            out.insert(self.X(k), gtsam.Pose3(gtsam.Rot3(R[k]), p[k]))
            out.insert(self.V(k), v[k])
            out.insert(self.B(k), gtsam.imuBias.ConstantBias(ba[k], bg[k]))
            if self.bias_sigma is not None:
                out.insert(self.N(k), np.zeros(3) if n is None else np.asarray(n[k], dtype=float))
        return out

    def key_dims(self, ks) -> list[tuple[int, int]]:
        """``(key, tangent dimension)`` of the variables of keyframes ``ks``."""
        out = [(self.X(k), 6) for k in ks] + [(self.V(k), 3) for k in ks] + [(self.B(k), 6) for k in ks]
        return out if self.bias_sigma is None else out + [(self.N(k), 3) for k in ks]

    def read(self, values, ks, out: dict[str, np.ndarray]) -> None:
        """Keyframes ``ks`` from ``values`` into the arrays ``out`` (keys R or q, p, v, bg, ba; n where
        ``out`` has it and there are ``N`` keys)."""
        read_n = self.bias_sigma is not None and "n" in out
        for k in ks:
            P = values.atPose3(self.X(k))
            R = P.rotation().matrix()
            if "R" in out:
                out["R"][k] = R
            if "q" in out:
                out["q"][k] = Rotation.from_matrix(R).as_quat()
            out["p"][k] = P.translation()
            out["v"][k] = values.atVector(self.V(k))
            b = values.atConstantBias(self.B(k))
            out["bg"][k] = b.gyroscope()
            out["ba"][k] = b.accelerometer()
            if read_n:
                out["n"][k] = values.atVector(self.N(k))


def _segment_graph(
    gb: _GraphBuilder,
    meas: _Measurements,
    s: dict[str, np.ndarray],
    k0: int,
    k1: int,
    anchor: list | None,
    progress: bool = False,
    net: np.ndarray | None = None,
):
    """Factors on keyframes ``k0 .. k1``: the priors (``anchor is None``) or ``anchor``, the IMU factors
    preintegrated about the biases in ``s``, the network factors inside (or those of the mask ``net``),
    the zero-velocity factors (from ``k0 + 1`` with an anchor: ``k0``'s belongs to the chunk before)."""
    gtsam = gb.gtsam
    graph = gtsam.NonlinearFactorGraph()
    for f in gb.prior_factors() if anchor is None else anchor:
        graph.add(f)
    for k in _progress(range(k0, k1), progress, k1 - k0, "imu factors"):
        for f in gb.imu_factors(k, gb.pim(k, gtsam.imuBias.ConstantBias(s["ba"][k], s["bg"][k]))):
            graph.add(f)
    for m in np.nonzero((meas.i >= k0) & (meas.j <= k1) if net is None else net)[0]:
        graph.add(gb.net_factor(meas, int(m)))
    for f in gb.zupt_factors(range(k0 if anchor is None else k0 + 1, k1 + 1)):
        graph.add(f)
    return graph


def _with_factors(gb: _GraphBuilder, graph, *factors):
    """``graph`` and the ``factors`` that are not ``None``, as a new graph."""
    out = gb.gtsam.NonlinearFactorGraph()
    out.push_back(graph)
    for f in factors:
        if f is not None:
            out.add(f)
    return out


def _progress(iterable, enabled: bool, total: int, desc: str):
    """``iterable`` with a tqdm progress bar when ``enabled``."""
    if not enabled:
        return iterable
    from tqdm import tqdm

    return tqdm(iterable, total=total, desc=desc, leave=False)
