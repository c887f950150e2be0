"""A Rerun recording (``.rrd``) of one sequence and the estimators run on it (``lio filter --rerun``).

Everything lies on one timeline, ``time`` (a duration: seconds since the sequence's first IMU
sample). Time series are bulk logged with ``send_columns`` at their full rate -- no downsampling:
a 10-minute sequence at 200 Hz (120k IMU rows, 120k ground-truth poses) writes in about a second.
Series are styled by static ``SeriesLines`` / ``SeriesPoints`` naming each column.

Entity paths (``<m>`` is the method's name in ``runs``, e.g. ``ekf``, ``smoother``, ``network``):

==================================  =====================================================================
``world``                           static view coordinates, right-handed, z up
``world/gt``                        static ``LineStrips3D``: the whole ground-truth path
``world/gt/pose``                   ``Transform3D`` over time (translation + orientation), with static axes
``world/<m>``, ``world/<m>/pose``   each method's trajectory, likewise
``imu/gyro``, ``imu/acc``           IMU samples, x/y/z [rad/s], [m/s^2]
``network/velocity/{x,y,z}``        network-only run: mean window velocity, mean -/+ 1 sigma, true [m/s]
``network_rts/velocity/{x,y,z}``    velocity Kalman filter + RTS: smoothed velocity, -/+ 1 sigma, measured [m/s]
``network_rts/nis``                 its filter's NIS and the chi-square 95 % bound (3 degrees of freedom)
``<m>/sigma/position``              EKF, network_rts (and smoother where marginals exist): 1-sigma position [m]
``<m>/sigma/yaw``                   1-sigma yaw [deg]
``<m>/bias/gyro``, ``<m>/bias/acc`` estimated biases x/y/z [rad/s], [m/s^2]
``ekf/innovation``                  innovation z - h x/y/z [m/s] (network frame) of every attempted update
``ekf/innovation_sigma``            +sqrt(diag S) x/y/z [m/s]
``ekf/nis``                         NIS and the chi-square 95 % bound for 3 degrees of freedom (7.81)
``ekf/gating/accepted``             1 = update applied, 0 = gated or skipped (points)
``ekf/gating/log``                  ``TextLog`` line per update that was not applied, with its reason
``summary``                         static ``TextDocument``: each method's status and run time
==================================  =====================================================================

The file is written atomically (:func:`lio.outputs.atomic_write`): to a temporary file in the destination
folder, renamed over ``path`` when complete. The SDK encodes into memory (its binary stream, read once at the
end: each read is a stream of its own) and lio writes the bytes with an ordinary file write: the SDK's own file
writer (``RecordingStream.save``) is not used, since on a full disk its thread dies and the next flush raises
``RuntimeError`` or blocks in native code, where no signal reaches Python. A write error names ``path``
(:class:`lio.outputs.WriteError`); the read waits at most :data:`ENCODE_TIMEOUT_S` for the encoder.
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lio.errors import LioError
from lio.outputs import atomic_write

if TYPE_CHECKING:  # pragma: no cover
    from lio.data.sequence import Sequence
    from lio.results import EstimatorResult

#: The longest wait for the SDK to encode what was logged [s] (it encodes in memory: seconds at most).
ENCODE_TIMEOUT_S = 60.0
#: chi-square 95 % quantile, 3 degrees of freedom (``scipy.stats.chi2.ppf(0.95, 3)``).
CHI2_3DOF_95 = 7.814727903251178

_XYZ = ["x", "y", "z"]
_GT_COLOR = (230, 230, 230)
_METHOD_COLORS = {
    "network": (31, 119, 180),
    "ekf": (255, 127, 14),
    "smoother": (44, 160, 44),
    "smoother_fixed_lag": (214, 39, 40),
    "network_rts": (23, 190, 207),
    "network_ekf_att": (148, 103, 189),
}
_OTHER_COLORS = [(148, 103, 189), (140, 86, 75), (227, 119, 194), (188, 189, 34), (23, 190, 207)]


def _color(name: str, i: int) -> tuple[int, int, int]:
    return _METHOD_COLORS.get(name, _OTHER_COLORS[i % len(_OTHER_COLORS)])


class _Writer:
    """Thin helpers over one ``RecordingStream`` and the sequence's time origin."""

    def __init__(self, rr: Any, rec: Any, t0_s: float) -> None:
        self.rr, self.rec, self.t0 = rr, rec, t0_s

    def _time(self, t_s: np.ndarray):
        return [self.rr.TimeColumn("time", duration=np.asarray(t_s, dtype=np.float64) - self.t0)]

    def scalars(
        self, path: str, t_s: np.ndarray, y: np.ndarray, names: list[str], *, colors=None, points: bool = False
    ) -> None:
        """Columns of ``y`` (N,) or (N, C) as named series; rows with a non-finite value are dropped."""
        rr = self.rr
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        y = np.asarray(y, dtype=np.float64).reshape(t.shape[0], -1)
        keep = np.isfinite(t) & np.all(np.isfinite(y), axis=1)
        if not keep.all():
            t, y = t[keep], y[keep]
        style = (
            rr.SeriesPoints(names=names, colors=colors, marker_sizes=[2.0] * len(names))
            if points
            else rr.SeriesLines(names=names, colors=colors)
        )
        self.rec.log(path, style, static=True)
        if t.shape[0]:
            self.rec.send_columns(path, indexes=self._time(t), columns=rr.Scalars.columns(scalars=y))

    def trajectory(
        self, name: str, t_s: np.ndarray, p_w_m: np.ndarray, q_xyzw: np.ndarray | None, color: tuple[int, int, int]
    ) -> None:
        """``world/<name>`` static path + ``world/<name>/pose`` moving transform with axes."""
        rr = self.rr
        t = np.asarray(t_s, dtype=np.float64)
        p = np.asarray(p_w_m, dtype=np.float64)
        keep = np.isfinite(t) & np.all(np.isfinite(p), axis=1)
        q = None
        if q_xyzw is not None:
            q = np.asarray(q_xyzw, dtype=np.float64)
            keep &= np.all(np.isfinite(q), axis=1)
        t, p = t[keep], p[keep]
        if q is not None:
            q = q[keep]
        base = f"world/{name}"
        self.rec.log(
            base, rr.LineStrips3D([p.astype(np.float32)], colors=[color], radii=[0.03], labels=[name]), static=True
        )
        if not t.shape[0]:
            return
        self.rec.log(f"{base}/pose", rr.TransformAxes3D(0.5), static=True)
        self.rec.log(
            f"{base}/pose/body",
            rr.Points3D([[0.0, 0.0, 0.0]], colors=[color], radii=[0.12], labels=[name]),
            static=True,
        )
        cols = (
            rr.Transform3D.columns(translation=p, quaternion=q)
            if q is not None
            else rr.Transform3D.columns(translation=p)
        )
        self.rec.send_columns(f"{base}/pose", indexes=self._time(t), columns=cols)


def _log_network(w: _Writer, name: str, r: Any) -> None:
    """``NetworkOnlyResult``: per-window mean velocity with its 1-sigma band and the true velocity."""
    t = np.asarray(r.t_center_s, dtype=np.float64)
    v = np.asarray(r.v_w_m_s, dtype=np.float64)
    sig = np.sqrt(np.clip(np.diagonal(np.asarray(r.cov_w, dtype=np.float64), axis1=1, axis2=2), 0.0, None))
    v_true = None if r.v_true_w_m_s is None else np.asarray(r.v_true_w_m_s, dtype=np.float64)
    c = _color(name, 0)
    band = tuple(int(0.55 * x + 0.45 * 255) for x in c)
    for k, ax in enumerate(_XYZ):
        cols = [v[:, k], v[:, k] - sig[:, k], v[:, k] + sig[:, k]]
        names = [f"v_{ax} mean", f"v_{ax} -1 sigma", f"v_{ax} +1 sigma"]
        colors = [c, band, band]
        if v_true is not None:
            cols.append(v_true[:, k])
            names.append(f"v_{ax} true")
            colors.append(_GT_COLOR)
        w.scalars(f"{name}/velocity/{ax}", t, np.column_stack(cols), names, colors=colors)


def _log_states(w: _Writer, name: str, t: np.ndarray, b_g, b_a, sigma_p, sigma_yaw) -> None:
    """Biases and marginal sigmas shared by the EKF and the smoother (skips what is missing)."""
    if b_g is not None:
        w.scalars(f"{name}/bias/gyro", t, b_g, [f"b_g {a} [rad/s]" for a in _XYZ])
    if b_a is not None:
        w.scalars(f"{name}/bias/acc", t, b_a, [f"b_a {a} [m/s^2]" for a in _XYZ])
    if sigma_p is not None:
        sp = np.asarray(sigma_p, dtype=np.float64)
        if sp.ndim == 3:  # a (K, 3, 3) covariance instead of sigmas
            sp = np.sqrt(np.clip(np.diagonal(sp, axis1=1, axis2=2), 0.0, None))
        if np.isfinite(sp).any():
            w.scalars(f"{name}/sigma/position", t, sp, [f"sigma p_{a} [m]" for a in _XYZ])
    if sigma_yaw is not None:
        sy = np.asarray(sigma_yaw, dtype=np.float64)
        if np.isfinite(sy).any():
            w.scalars(f"{name}/sigma/yaw", t, np.degrees(sy), ["sigma yaw [deg]"])


def _log_ekf(w: _Writer, name: str, r: Any) -> None:
    """``EkfResult``: states, sigmas, innovations, NIS against its 95 % bound, gating decisions."""
    from filter.ekf import UPDATE_OUTCOMES

    rr = w.rr
    _log_states(w, name, r.t_s, r.b_g_rad_s, r.b_a_m_s2, r.sigma_p_m, r.sigma_yaw_rad)
    for key, k in (("gyro", getattr(r, "scale_g", None)), ("acc", getattr(r, "scale_a", None))):
        if k is not None:  # ekf.scale_states
            w.scalars(f"{name}/scale/{key}", r.t_s, 100.0 * np.asarray(k), [f"k {a} [%]" for a in _XYZ])
    u = r.updates
    t_u = np.asarray(u.t_s, dtype=np.float64)
    if not t_u.shape[0]:
        return
    w.scalars(f"{name}/innovation", t_u, u.innovation, [f"r_{a} [m/s]" for a in _XYZ])
    s_diag = np.sqrt(np.clip(np.diagonal(np.asarray(u.S, dtype=np.float64), axis1=1, axis2=2), 0.0, None))
    w.scalars(f"{name}/innovation_sigma", t_u, s_diag, [f"sqrt(S_{a}{a}) [m/s]" for a in _XYZ])
    nis = np.asarray(u.nis, dtype=np.float64)
    w.scalars(
        f"{name}/nis",
        t_u,
        np.column_stack([nis, np.full_like(nis, CHI2_3DOF_95)]),
        ["NIS", "chi2(3) 95 %"],
        colors=[_color(name, 0), (200, 30, 30)],
    )
    accepted = np.asarray(u.accepted, dtype=bool)
    w.scalars(f"{name}/gating/accepted", t_u, accepted.astype(np.float64), ["accepted"], points=True)
    rejected = np.flatnonzero(~accepted)
    if rejected.size:
        outcome = np.asarray(u.outcome, dtype=np.int64)[rejected]
        text = [
            f"update {i}: {UPDATE_OUTCOMES[o] if 0 <= o < len(UPDATE_OUTCOMES) else o}"
            + (f", NIS {nis[i]:.1f}" if np.isfinite(nis[i]) else "")
            for i, o in zip(rejected.tolist(), outcome.tolist(), strict=True)
        ]
        w.rec.send_columns(
            f"{name}/gating/log",
            indexes=w._time(t_u[rejected]),
            columns=rr.TextLog.columns(text=text, level=["WARN"] * len(text)),
        )


def _log_smoother(w: _Writer, name: str, r: Any) -> None:
    """``SmootherResult``: biases and, where the marginals were computed, sigmas."""
    _log_states(w, name, r.t_s, r.b_g, r.b_a, r.p_sigma_m, r.yaw_sigma_rad)


def _log_velocity_rts(w: _Writer, name: str, r: Any) -> None:
    """``VelocityRtsResult``: smoothed velocity with its 1-sigma band and the measurements, position sigma, NIS."""
    t = np.asarray(r.t_s, dtype=np.float64)
    v = np.asarray(r.v_smooth_w_m_s, dtype=np.float64)
    sig = np.asarray(r.sigma_v_smooth_m_s, dtype=np.float64)
    z = np.asarray(r.z_w_m_s, dtype=np.float64)
    c = _color(name, 0)
    band = tuple(int(0.55 * x + 0.45 * 255) for x in c)
    for k, ax in enumerate(_XYZ):
        w.scalars(
            f"{name}/velocity/{ax}",
            t,
            np.column_stack([v[:, k], v[:, k] - sig[:, k], v[:, k] + sig[:, k], z[:, k]]),
            [f"v_{ax} smoothed", f"v_{ax} -1 sigma", f"v_{ax} +1 sigma", f"v_{ax} measured"],
            colors=[c, band, band, (127, 127, 127)],
        )
    _log_states(w, name, t, None, None, r.sigma_p_smooth_m, None)
    nis = np.asarray(r.nis, dtype=np.float64)
    w.scalars(
        f"{name}/nis",
        t,
        np.column_stack([nis, np.full_like(nis, CHI2_3DOF_95)]),
        ["NIS", "chi2(3) 95 %"],
        colors=[c, (200, 30, 30)],
    )


def _loggers() -> dict[type, tuple[str, Any]]:
    """Diagnostics type -> (kind, logging function)."""
    from filter.ekf import EkfResult
    from filter.smoother import SmootherResult
    from filter.velocity_rts import VelocityRtsResult
    from lio.network_only import NetworkOnlyResult

    return {
        NetworkOnlyResult: ("network", _log_network),
        EkfResult: ("ekf", _log_ekf),
        SmootherResult: ("smoother", _log_smoother),
        VelocityRtsResult: ("velocity_rts", _log_velocity_rts),
    }


def _kind(diagnostics: Any) -> str | None:
    """What an estimator's diagnostics are (by type), ``None`` for none or an unknown type."""
    entry = _loggers().get(type(diagnostics))
    return None if entry is None else entry[0]


def write_recording(path: str | Path, seq: Sequence, runs: dict[str, EstimatorResult], *, app_id: str = "lio") -> Path:
    """Write ``seq`` (IMU, ground truth) and ``runs`` (trajectories, diagnostics) to ``path`` (``.rrd``).

    See the module docstring for the entity paths. All series are at their full rate (bulk
    ``send_columns``; no downsampling). Returns ``path``. The file appears only when complete.
    """
    import rerun as rr

    path = Path(path)
    rec = rr.RecordingStream(app_id)
    stream = rr.binary_stream(recording=rec)  # encoded in memory; lio writes the bytes
    try:
        _log_recording(rr, rec, seq, runs)
        try:
            data = stream.read(flush=True, flush_timeout_sec=ENCODE_TIMEOUT_S)
        except Exception as exc:  # the SDK's timeout, a failed encoder
            raise LioError(f"the Rerun SDK did not encode the recording ({exc})", path=path) from None
    finally:
        rec.disconnect()
    with atomic_write(path, "wb") as fh:
        fh.write(data or b"")
    return path


def _log_recording(rr: Any, rec: Any, seq: Sequence, runs: dict[str, EstimatorResult]) -> None:
    """Everything of the module docstring's table into ``rec``."""
    rec.send_recording_name(seq.name)
    w = _Writer(rr, rec, float(seq.imu.t_s[0]))
    rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
    w.scalars("imu/gyro", seq.imu.t_s, seq.imu.gyro_rad_s, [f"gyro {a} [rad/s]" for a in _XYZ])
    w.scalars("imu/acc", seq.imu.t_s, seq.imu.acc_m_s2, [f"acc {a} [m/s^2]" for a in _XYZ])
    if seq.gt is not None:
        w.trajectory("gt", seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, _GT_COLOR)
    lines = [
        f"# {seq.name}",
        "",
        f"{seq.duration_s:.1f} s at {seq.imu_rate_hz:g} Hz, {seq.imu.t_s.shape[0]} IMU samples",
        "",
        "| method | status | wall [s] |",
        "|---|---|---|",
    ]
    loggers = _loggers()
    for i, (name, run) in enumerate(runs.items()):
        lines.append(f"| {name} | {run.status} | {run.wall_s:.2f} |")
        tr = run.trajectory
        w.trajectory(name, tr.t_s, tr.p_w_m, tr.q_wb_xyzw, _color(name, i))
        entry = loggers.get(type(run.diagnostics))
        if entry is not None:
            entry[1](w, name, run.diagnostics)
    rec.log("summary", rr.TextDocument("\n".join(lines), media_type=rr.MediaType.MARKDOWN), static=True)
