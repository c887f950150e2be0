"""The entry point :func:`run_smoother`: preparation, measurements, batch or fixed-lag, the window
refinement passes and the plausibility checks of the solution."""

from __future__ import annotations

import dataclasses
import time

import numpy as np

from filter.health import residual_divergence, tilt_divergence
from filter.smoother.batch import _run_batch
from filter.smoother.config import SmootherConfig
from filter.smoother.factors import network_error_and_jacobians
from filter.smoother.fixed_lag import _run_fixed_lag
from filter.smoother.lm import SOLVED
from filter.smoother.measurements import _Measurements, _query_source, _request_pairs, _window_orientations
from filter.smoother.prepare import _prepare, _Prepared, _sample_orientations
from filter.smoother.result import SmootherResult, _Solve
from filter.sources import MeasurementSource
from lio.calibration import mahalanobis_sq
from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import Rotation
from lio.status import RunStatus, Status

#: Batch, ``needs_imu`` sources: rebuild the windows from the solution and re-solve this often; ``"auto"``:
#: once where the initial values were chunked (no rest calibrated the gyro bias: the attitude the first
#: windows were cut on drifts), else never.
WINDOW_REFINE_PASSES: str | int = "auto"

DEFAULT_CONFIG = SmootherConfig()
"""The default settings of :func:`run_smoother` (one shared instance; the config is frozen)."""


def run_smoother(
    seq: Sequence,
    source: MeasurementSource | None,
    config: SmootherConfig = DEFAULT_CONFIG,
    mode: str = "batch",
    init: str = "gt",
    progress: bool = False,
) -> SmootherResult:
    """Smooth ``seq`` with the measurements of ``source`` (``None``: IMU, priors and zero-velocity factors
    only): keyframe states in the world frame, SI units (docs/filters_smoother.md).

    ``mode``: ``"batch"`` (Levenberg-Marquardt over the whole sequence) or ``"fixed_lag"``
    (``IncrementalFixedLagSmoother``, causal per-keyframe output). ``init``: ``"gt"`` (first
    ground-truth pose), ``"static"`` (accelerometer levelling at rest, no ground truth) or
    ``"device"`` (as static, yaw from the device's orientation).
    Raises :class:`LioError` for bad input (no ground truth for ``init="gt"``, a sequence shorter
    than one window, an unknown mode); numerical and source failures are reported in ``status``.
    """
    if mode not in ("batch", "fixed_lag"):
        raise LioError(f"must be 'batch' or 'fixed_lag', got {mode!r}", field="mode")
    cfg = config
    t_start = time.perf_counter()
    prep = _prepare(seq, cfg, init, source)
    counters = dict(prep.counters)
    counters["keyframes"] = int(prep.kf.shape[0])
    i_req, j_req, n_gap = _request_pairs(prep, cfg)
    counters["meas_requested"] = int(i_req.shape[0])
    counters["meas_skipped_gap"] = n_gap
    needs_imu = source is not None and source.needs_imu
    R_samples = _sample_orientations(prep)
    R_windows = _window_orientations(prep, cfg, seq) if needs_imu else None
    meas, src_status = _query_source(source, prep, cfg, i_req, j_req, R_windows, counters)
    run = _Solve(prep, cfg, meas, counters, {"prepare_s": time.perf_counter() - t_start}, progress, init)
    if mode == "batch":
        res = _run_batch(run, R_samples)
        for _ in range(_refine_passes(cfg, res) if needs_imu and src_status is None else 0):
            if res.status.status not in SOLVED:
                break
            R_new = _sample_orientations(prep, Rotation.from_quat(res.q_wb_xyzw).as_matrix(), res.b_g)
            meas, src_status = _query_source(source, prep, cfg, i_req, j_req, R_new, counters)
            if src_status is not None:
                break
            res = _run_batch(dataclasses.replace(run, meas=meas), R_new)
    else:
        res = _run_fixed_lag(run)
    if src_status is not None:
        res.status = src_status
    elif res.status.status in SOLVED:
        why = _implausible(res, prep, meas, cfg)
        res.status = RunStatus(Status.DIVERGED, why) if why else res.status
    res.warnings = list(prep.warnings) + res.warnings
    res.timings_s["total_s"] = time.perf_counter() - t_start
    return res


def _refine_passes(cfg: SmootherConfig, res: SmootherResult) -> int:
    """:data:`WINDOW_REFINE_PASSES`, with ``"auto"`` = 1 where the batch's initial values were chunked."""
    if WINDOW_REFINE_PASSES == "auto":
        return int(res.counters.get("init_chunked", 0) > 0)
    return int(WINDOW_REFINE_PASSES)


def _implausible(res: SmootherResult, prep: _Prepared, meas: _Measurements, cfg: SmootherConfig) -> str | None:
    """:mod:`filter.health`'s checks of the solution: tilt at rest-like samples, and the network factors'
    residuals ``Rz(psi_i)^T (p_j - p_i) / T - z`` whitened by their (scaled) covariance."""
    imu = prep.imu
    why = tilt_divergence(
        res.t_s, res.q_wb_xyzw, imu.t_s, imu.gyro_rad_s, imu.acc_m_s2, cfg.health, cfg.imu.gravity_m_s2
    )
    if why or meas.z.shape[0] == 0:
        return why
    R_kf = Rotation.from_quat(res.q_wb_xyzw).as_matrix()
    r = np.stack(
        [
            network_error_and_jacobians(R_kf[i], res.p_w_m[i], R_kf[j], res.p_w_m[j], z, T, want_jacobians=False)[0]
            for i, j, z, T in zip(meas.i, meas.j, meas.z, meas.T, strict=True)
        ]
    )
    return residual_divergence(res.t_s[meas.j], mahalanobis_sq(r, meas.cov), cfg.health)
