"""PyShoe / UofT foot-mounted INS data set (Wagstaff et al., IEEE Sensors J. 2020): Vicon trials.

Source: one ``.mat`` per trial (``data/vicon/processed/<trial>.mat``), read with
:func:`scipy.io.loadmat`. Keys used:

* ``ts`` (1, N) [s]; ``imu`` (N, 6) = accelerometer [m/s^2] then gyroscope [rad/s] in the
  sensor frame; ``gt`` (N, 3) Vicon position of the foot [m] on the same timestamps;
* ``zv_<detector>_opt`` (1, N) zero-velocity labels (1 = foot static) for shoe, ared, amvd, mbgtd,
  vicon; ``best_detector``; ``trial_error`` (1, 5) published ZUPT-INS error [m] per detector (same
  order); ``best_error``. These are optional.

There is **no orientation ground truth**. The converter builds one, and says so:

1. **Sensor -> body.** At rest the accelerometer of most trials reads about -9.8 on z (z points
   down); the canonical body frame must read +g along its up axis at rest, so the body frame
   is the sensor frame turned 180 deg about x: ``body = diag(1, -1, -1) @ sensor`` for both
   vectors (a proper rotation). Three trials (2018-02-22-*) read +9 on z at rest: their sensor z
   already points up and they are kept as recorded. Decided per trial from the mean
   accelerometer over the first rest period; recorded in ``sensor_to_body``.
2. **Attitude.** ``ahrs.filters.Madgwick`` (IMU variant, gain 0.1) on gyroscope +
   accelerometer, started by accelerometer levelling (roll/pitch from the first rest period, yaw
   0). ahrs returns scalar-first quaternions (``w, x, y, z``, reordered here) of ``R_wb`` (body to a
   z-up world: verified on a synthetic rotation, it is not ``R_bw``). The accelerometer correction
   is applied only at zero-velocity samples (during a swing the foot accelerates by several g
   and would tilt the estimate); in between the filter integrates the gyroscope. Zero-velocity
   labels: ``zv_<best_detector>_opt`` if present, else the first of shoe/ared/amvd/mbgtd/vicon,
   else a simple angular-rate + specific-force detector. The file's labels are also written as
   ``imu/stance`` (the training target of a learned stance detector). No gyroscope bias is removed:
   subtracting the median rate of the first rest period made the yaw fit below worse on the
   42 Vicon trials (median relative stride residual 4.9 % vs 3.9 % without).
3. **The Vicon frame is mirrored.** Vicon z is up, but (x, y, z) is left-handed with respect to
   the IMU: the ZUPT stride displacements below match the Vicon ones only after a reflection
   (on every trial with motion: e.g. 2017-11-22-11-22-03 residual 1.67 m per stride without,
   0.02 m with). PyShoe's own evaluation is consistent with this: it aligns its NED (z-down)
   INS output to Vicon x-y with a 2-D rotation only. The world frame written here is the Vicon
   frame with **y negated** (``gt/p = diag(1, -1, 1) @ gt``), which is right-handed and z-up.
4. **Yaw offset.** The estimator's yaw is arbitrary. Per stride (between two zero-velocity
   periods, swing 0.15-3 s) the world-frame acceleration ``R_wb acc - [0, 0, g]`` is integrated
   from zero velocity, the velocity error at the next rest is removed linearly (ZUPT de-drift),
   and the horizontal displacement ``d_est`` is compared with the Vicon displacement ``d_ref``
   over the same interval. The yaw offset is the 2-D Procrustes rotation
   ``psi = atan2(sum d_est x d_ref, sum d_est . d_ref)`` (least squares, so long strides weigh
   more). ``gt/q_xyzw = Rz(psi) R_est`` = ``device/q_xyzw``. Recorded: ``yaw_offset_deg``,
   ``yaw_fit_strides``, ``yaw_fit_rms_m`` (RMS of ``|Rz(psi) d_est - d_ref|``), ``yaw_fit_rel_rms``
   (that / RMS stride length), ``yaw_fit_angle_rms_deg`` (per-stride heading residual, strides
   > 0.2 m), ``yaw_fit_drift_deg_per_s`` (linear trend of that residual: a diagnostic, not
   applied), ``yaw_fit_reliable`` (>= 5 strides > 0.2 m and relative residual < 0.3).
   Measured on the 42 trials: median relative residual 3.8 % (1.7-19 %; the high end are the
   short shuffling strides of the 2018 trials, 3-5 cm absolute), median heading residual 1.4 deg
   per stride (max 5.8 deg, a running trial with a saturating gyroscope); one trial
   (2018-02-09-11-16-53, 2 cm of horizontal motion) has no usable strides and is flagged
   unreliable.

Sensor noise (``imu_noise``): the process noise of the data set's own zero-velocity-aided INS
(0.5 deg/s, 0.5 m/s^2 per 200 Hz sample: 10x and 26x the VN-100 datasheet's white noise, which a
foot's shocks exceed); the bias random walks are not published and lio's ``consumer`` preset's are
used (said in ``imu_noise.source``).
``imu_mounting`` is ``"foot"``.

``gt/p`` is the Vicon position of the foot marker (not of the IMU: a lever arm of some cm).
``gt/q_xyzw`` is **estimated, not measured** (``orientation_source``). Names: the file stem.
No official splits (seeded 8:1:1).
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal, overload

import numpy as np

from lio import GRAVITY_M_S2
from lio.data.converters.common import build_sequence
from lio.data.sensors import imu_noise_attr
from lio.data.sequence import Sequence, check_time
from lio.errors import LioError
from lio.geometry import Rotation, rot_z

DESCRIPTION = "PyShoe foot-mounted Vicon trials (.mat); orientation estimated (ahrs Madgwick + yaw fit to Vicon)"

DETECTORS = ("shoe", "ared", "amvd", "mbgtd", "vicon")
#: Madgwick gain [rad/s-ish]; the yaw-fit residuals barely change over 0.03-1.0.
MADGWICK_GAIN = 0.1
#: Zero-velocity runs closer than this are one rest period [s].
ZV_MERGE_GAP_S = 0.1
#: A swing between two rest periods used for the yaw fit lasts this long [s].
SWING_S = (0.15, 3.0)
#: Strides at least this long [m] count for the heading residual and the reliability rule.
LONG_STRIDE_M = 0.2
MIN_LONG_STRIDES = 5
MAX_REL_RESIDUAL = 0.3
#: Left-handed Vicon (x, y, z-up) -> right-handed z-up world.
VICON_TO_WORLD = np.diag([1.0, -1.0, 1.0])
#: Fallback detector (no labels in the file): |gyro| and | |acc| - g | below these over 5 samples.
ZV_GYRO_RAD_S = 0.6
ZV_ACC_M_S2 = 1.0


def discover(src: Path) -> list[tuple[str, Path]]:
    """A ``.mat`` file, or a folder of them (not recursive). Name = file stem."""
    src = Path(src)
    if src.is_file():
        if src.suffix.lower() != ".mat":
            raise LioError("expected a .mat file or a folder of them", path=src)
        return [(src.stem, src)]
    items = [(p.stem, p) for p in sorted(src.iterdir()) if p.is_file() and p.suffix.lower() == ".mat"]
    if not items:
        raise LioError("no .mat files found", path=src)
    return items


def _loadmat(path: Path) -> dict:
    import scipy.io

    if not path.is_file():
        raise LioError("missing file", path=path)
    try:
        return scipy.io.loadmat(str(path))
    except Exception as exc:  # scipy raises ValueError/OSError/TypeError/zlib errors/... on bad files
        raise LioError(
            f"not a readable MATLAB file (truncated or corrupt?): {exc.__class__.__name__}: {exc}", path=path
        ) from None


@overload
def _numeric(m: dict, key: str, path: Path, *, required: Literal[True] = True) -> np.ndarray: ...
@overload
def _numeric(m: dict, key: str, path: Path, *, required: bool) -> np.ndarray | None: ...
def _numeric(m: dict, key: str, path: Path, *, required: bool = True) -> np.ndarray | None:
    if key not in m:
        if required:
            raise LioError("missing key", path=path, field=key)
        return None
    arr = np.asarray(m[key])
    if arr.dtype.kind not in "fiub":
        raise LioError(f"expected numbers, got dtype {arr.dtype}", path=path, field=key)
    arr = arr.astype(np.float64)
    if not np.all(np.isfinite(arr)):
        i = int(np.argwhere(~np.isfinite(arr))[0, 0])
        raise LioError(f"NaN or Inf at row {i}", path=path, field=key)
    return arr


@overload
def _vector(m: dict, key: str, n: int | None, path: Path, *, required: Literal[True] = True) -> np.ndarray: ...
@overload
def _vector(m: dict, key: str, n: int | None, path: Path, *, required: bool) -> np.ndarray | None: ...
def _vector(m: dict, key: str, n: int | None, path: Path, *, required: bool = True) -> np.ndarray | None:
    arr = _numeric(m, key, path, required=required)
    if arr is None:
        return None
    if arr.ndim != 2 or min(arr.shape) != 1:
        raise LioError(f"shape {arr.shape}, expected (1, N)", path=path, field=key)
    arr = arr.ravel()
    if n is not None and arr.shape[0] != n:
        raise LioError(f"{arr.shape[0]} samples, expected {n} (as imu)", path=path, field=key)
    return arr


def _string(m: dict, key: str) -> str | None:
    v = m.get(key)
    if v is None:
        return None
    a = np.asarray(v).ravel()
    if a.size == 0 or a.dtype.kind not in "US":
        return None
    return str(a[0]).strip()


def runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """Half-open index ranges ``[start, stop)`` where ``mask`` is true."""
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return list(zip(np.nonzero(d == 1)[0].tolist(), np.nonzero(d == -1)[0].tolist(), strict=True))


def rest_periods(t: np.ndarray, zv: np.ndarray, merge_gap_s: float = ZV_MERGE_GAP_S) -> list[tuple[int, int]]:
    """Zero-velocity runs, with runs separated by less than ``merge_gap_s`` merged."""
    out: list[list[int]] = []
    for a, b in runs(zv):
        if out and t[a] - t[out[-1][1] - 1] < merge_gap_s:
            out[-1][1] = b
        else:
            out.append([a, b])
    return [(a, b) for a, b in out]


def simple_zero_velocity(acc: np.ndarray, gyro: np.ndarray, window: int = 5) -> np.ndarray:
    """Foot static where |gyro| and | |acc| - g | stay small over a centred window (fallback)."""
    g = float(np.median(np.linalg.norm(acc, axis=1)))
    quiet = (np.linalg.norm(gyro, axis=1) < ZV_GYRO_RAD_S) & (np.abs(np.linalg.norm(acc, axis=1) - g) < ZV_ACC_M_S2)
    k = np.ones(window) / window
    return np.convolve(quiet.astype(float), k, mode="same") > 0.999


def sensor_to_body(acc_rest: np.ndarray) -> np.ndarray:
    """``diag(1, -1, -1)`` (180 deg about x) when the sensor's z reads down at rest, else identity."""
    return np.diag([1.0, -1.0, -1.0]) if float(np.mean(acc_rest[:, 2])) < 0.0 else np.eye(3)


def level_quaternion_xyzw(acc_mean: np.ndarray) -> np.ndarray:
    """Roll/pitch from a mean specific force at rest, yaw 0: ``R_wb @ acc ~ [0, 0, |acc|]``."""
    ax, ay, az = acc_mean
    roll = np.arctan2(ay, az)
    pitch = np.arctan2(-ax, np.hypot(ay, az))
    return Rotation.from_euler("ZYX", [0.0, pitch, roll]).as_quat()


def estimate_orientation(
    t: np.ndarray, acc: np.ndarray, gyro: np.ndarray, zv: np.ndarray, q0_xyzw: np.ndarray, gain: float = MADGWICK_GAIN
) -> Rotation:
    """``ahrs`` Madgwick (IMU), accelerometer used only at zero-velocity samples; returns ``R_wb``."""
    from ahrs.filters import Madgwick

    mf = Madgwick(frequency=200.0, gain=gain)
    n = t.shape[0]
    Q = np.empty((n, 4))
    Q[0] = np.r_[q0_xyzw[3], q0_xyzw[:3]]  # ahrs works in w, x, y, z
    dt = np.diff(t)
    none = np.zeros(3)
    for k in range(1, n):
        w = gyro[k]
        if not np.any(w):
            w = w + 1e-15  # ahrs skips the whole update (also the accelerometer) for an exactly zero rate
        Q[k] = mf.updateIMU(Q[k - 1], w, acc[k] if zv[k] else none, dt=float(dt[k - 1]))
    return Rotation.from_quat(np.concatenate([Q[:, 1:], Q[:, :1]], axis=1))


def zupt_strides(
    t: np.ndarray, R_wb: Rotation, acc: np.ndarray, zv: np.ndarray, p_ref: np.ndarray, g_m_s2: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per swing between rest periods: horizontal ZUPT displacement in the estimator frame,
    the reference displacement over the same interval, and the swing's mid time."""
    a_w = R_wb.apply(acc) - np.array([0.0, 0.0, g_m_s2])
    rests = rest_periods(t, zv)
    d_est, d_ref, t_mid = [], [], []
    for (_, e1), (s2, _) in zip(rests[:-1], rests[1:], strict=True):
        a, b = e1 - 1, s2  # last rest sample before, first rest sample after the swing
        if not SWING_S[0] <= t[b] - t[a] <= SWING_S[1]:
            continue
        dt = np.diff(t[a : b + 1])
        v = np.vstack([np.zeros(3), np.cumsum(a_w[a:b] * dt[:, None], axis=0)])
        tau = (t[a : b + 1] - t[a]) / (t[b] - t[a])
        v -= np.outer(tau, v[-1])  # the foot is at rest again at b: remove the drift linearly
        d = np.sum(0.5 * (v[1:] + v[:-1]) * dt[:, None], axis=0)
        d_est.append(d[:2])
        d_ref.append(p_ref[b, :2] - p_ref[a, :2])
        t_mid.append(0.5 * (t[a] + t[b]))
    return np.reshape(d_est, (-1, 2)), np.reshape(d_ref, (-1, 2)), np.asarray(t_mid, dtype=float)


def fit_yaw(d_est: np.ndarray, d_ref: np.ndarray) -> tuple[float, np.ndarray]:
    """2-D Procrustes: the rotation about z that best maps ``d_est`` onto ``d_ref`` (least squares)."""
    cross = np.sum(d_est[:, 0] * d_ref[:, 1] - d_est[:, 1] * d_ref[:, 0])
    dot = np.sum(d_est * d_ref)
    psi = float(np.arctan2(cross, dot))
    c, s = np.cos(psi), np.sin(psi)
    res = d_ref - d_est @ np.array([[c, -s], [s, c]]).T
    return psi, res


def yaw_fit_report(d_est: np.ndarray, d_ref: np.ndarray, t_mid: np.ndarray) -> dict:
    """The offset and its quality figures (see the module docstring)."""
    if d_est.shape[0] == 0:
        return {"psi": 0.0, "yaw_fit_strides": 0, "yaw_fit_reliable": False}
    psi, res = fit_yaw(d_est, d_ref)
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1))))
    length = float(np.sqrt(np.mean(np.sum(d_ref**2, axis=1))))
    long = np.linalg.norm(d_ref, axis=1) > LONG_STRIDE_M
    out = {
        "psi": psi,
        "yaw_fit_strides": int(d_est.shape[0]),
        "yaw_fit_long_strides": int(long.sum()),
        "yaw_fit_rms_m": round(rms, 4),
        "yaw_fit_rel_rms": round(rms / length, 4) if length > 0 else None,
    }
    if long.any():
        c, s = np.cos(psi), np.sin(psi)
        de = d_est[long] @ np.array([[c, -s], [s, c]]).T
        dr = d_ref[long]
        ang = np.angle(np.exp(1j * (np.arctan2(dr[:, 1], dr[:, 0]) - np.arctan2(de[:, 1], de[:, 0]))))
        out["yaw_fit_angle_rms_deg"] = round(float(np.degrees(np.sqrt(np.mean(ang**2)))), 3)
        if long.sum() >= 3 and np.ptp(t_mid[long]) > 0:
            slope = np.polyfit(t_mid[long] - t_mid[long].mean(), ang, 1)[0]
            out["yaw_fit_drift_deg_per_s"] = round(float(np.degrees(slope)), 4)
    out["yaw_fit_reliable"] = bool(
        long.sum() >= MIN_LONG_STRIDES
        and out["yaw_fit_rel_rms"] is not None
        and out["yaw_fit_rel_rms"] < MAX_REL_RESIDUAL
    )
    return out


def _read_trial(m: dict, path: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """``t`` [s], the sensor-frame ``acc_s`` [m/s^2] and ``gyro_s`` [rad/s], Vicon ``gt`` [m], all (N, ...)."""
    imu = _numeric(m, "imu", path)
    if imu.ndim != 2 or imu.shape[1] != 6:
        raise LioError(f"shape {imu.shape}, expected (N, 6): accelerometer then gyroscope", path=path, field="imu")
    n = imu.shape[0]
    if n < 3:
        raise LioError(f"only {n} samples", path=path, field="imu")
    t = check_time(_vector(m, "ts", n, path), "ts", str(path))
    gt = _numeric(m, "gt", path)
    if gt.ndim != 2 or gt.shape[1] != 3 or gt.shape[0] != n:
        raise LioError(
            f"shape {gt.shape}, expected ({n}, 3) Vicon positions on the imu timestamps", path=path, field="gt"
        )
    return t, imu[:, :3], imu[:, 3:], gt


def _zero_velocity(
    m: dict, best: str | None, acc_s: np.ndarray, gyro_s: np.ndarray, path: Path
) -> tuple[np.ndarray, str, bool]:
    """Zero-velocity mask (N,), its source and whether it is the file's labels: those of ``best``, else
    of the first detector with labels, else :func:`simple_zero_velocity`."""
    n = acc_s.shape[0]
    order = ([best] if best in DETECTORS else []) + [d for d in DETECTORS if d != best]
    for det in order:
        lab = _vector(m, f"zv_{det}_opt", n, path, required=False)
        if lab is not None:
            return lab > 0.5, f"zv_{det}_opt (labels in the file)", True
    return simple_zero_velocity(acc_s, gyro_s), "simple |gyro|/|acc| detector (no labels in the file)", False


def _tilt_deg(R_wb: Rotation, acc: np.ndarray) -> np.ndarray:
    """Angle [deg] between the world-frame specific force ``R_wb acc`` and world z, per sample."""
    f_w = R_wb.apply(acc)
    return np.degrees(np.arccos(np.clip(f_w[:, 2] / np.linalg.norm(f_w, axis=1), -1.0, 1.0)))


def _published_attrs(m: dict, best: str | None, path: Path) -> dict:
    """PyShoe's own ZUPT-INS errors and best detector, where the file has them."""
    attrs: dict = {}
    err = _numeric(m, "trial_error", path, required=False)
    if err is not None and err.size == len(DETECTORS):
        attrs["pyshoe_trial_error_m"] = dict(zip(DETECTORS, np.round(err.ravel(), 4).tolist(), strict=True))
    if best is not None:
        attrs["pyshoe_best_detector"] = best
    be = _numeric(m, "best_error", path, required=False)
    if be is not None and be.size == 1:
        attrs["pyshoe_best_error_m"] = round(float(be.ravel()[0]), 4)
    return attrs


def _frame_attrs(C: np.ndarray, zv_source: str, psi: float, rep: dict, tilt_deg: np.ndarray, g_local: float) -> dict:
    """The attributes saying how the frames and the orientation were built (module docstring)."""
    return {
        "dataset": "pyshoe",
        "time_unit_read": "s",
        "quaternion_order_read": "none in the file; ahrs output w,x,y,z reordered to x,y,z,w",
        "orientation_source": f"ahrs Madgwick (IMU, gain {MADGWICK_GAIN}, accelerometer at zero-velocity samples) "
        "+ yaw fit to Vicon (estimated, not measured)",
        "zero_velocity_source": zv_source,
        "sensor_to_body": C.tolist(),
        "vicon_to_world": VICON_TO_WORLD.tolist(),
        "world_frame": "Vicon room with y negated (the processed Vicon frame is left-handed), z up",
        "gt_position_source": "Vicon position of the foot marker (not the IMU origin)",
        "yaw_offset_deg": round(float(np.degrees(psi)), 4),
        **rep,
        "tilt_at_rest_median_deg": round(float(np.median(tilt_deg)), 4),
        "local_gravity_m_s2": round(g_local, 4),
        "imu_mounting": "foot",
        "imu_noise": imu_noise_attr("VN-100 foot-mounted (PyShoe)"),
    }


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    path = Path(path)
    m = _loadmat(path)
    t, acc_s, gyro_s, gt = _read_trial(m, path)
    n = t.shape[0]
    best = _string(m, "best_detector")
    zv, zv_source, zv_labelled = _zero_velocity(m, best, acc_s, gyro_s, path)
    rests = rest_periods(t, zv)

    # 1. sensor -> body
    first = rests[0] if rests and rests[0][0] == 0 else (0, min(20, n))
    a0 = first[0]
    a1 = max(a0 + 1, min(first[1], int(np.searchsorted(t, t[a0] + 1.0))))  # up to 1 s of the first rest
    C = sensor_to_body(acc_s[a0:a1])
    acc, gyro = acc_s @ C.T, gyro_s @ C.T

    # 2. attitude in the estimator's arbitrary-yaw frame
    R_est = estimate_orientation(t, acc, gyro, zv, level_quaternion_xyzw(acc[a0:a1].mean(axis=0)))

    # 3. + 4. right-handed Vicon world and the yaw offset
    p_w = gt @ VICON_TO_WORLD.T
    g_local = float(np.median(np.linalg.norm(acc[zv], axis=1))) if zv.any() else GRAVITY_M_S2
    d_est, d_ref, t_mid = zupt_strides(t, R_est, acc, zv, p_w, g_local)
    rep = yaw_fit_report(d_est, d_ref, t_mid)
    psi = rep.pop("psi")
    if d_est.shape[0]:
        _, res_unmirrored = fit_yaw(d_est, d_ref * np.array([1.0, -1.0]))
        rep["yaw_fit_rms_unmirrored_m"] = round(float(np.sqrt(np.mean(np.sum(res_unmirrored**2, axis=1)))), 4)
    R_wb = Rotation.from_matrix(rot_z(psi)) * R_est
    q = R_wb.as_quat()

    sel = zv if zv.any() else np.arange(n) < a1
    tilt = _tilt_deg(R_wb[np.nonzero(sel)[0]], acc[sel])
    attrs = {**_frame_attrs(C, zv_source, psi, rep, tilt, g_local), **_published_attrs(m, best, path)}
    notes = "PyShoe Vicon trial; gt/q_xyzw and device/q_xyzw are ESTIMATED (Madgwick + yaw fit), not measured."
    if not attrs["yaw_fit_reliable"]:
        notes += " WARNING: too little horizontal motion for a reliable yaw fit; heading may be arbitrary."
    return build_sequence(
        name,
        source=f"pyshoe:{path}",
        imu_rate_hz=imu_rate_hz,
        t_imu_s=t,
        gyro_rad_s=gyro,
        acc_m_s2=acc,
        gt_t_s=t,
        gt_p_w_m=p_w,
        gt_q_wb_xyzw=q,
        device_t_s=t,
        device_q_wb_xyzw=q,
        stance_labels=zv if zv_labelled else None,
        notes=notes,
        attrs=attrs,
        path=path,
    )


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    """The Vicon trials come without train/test lists: None (seeded 8:1:1)."""
    return None
