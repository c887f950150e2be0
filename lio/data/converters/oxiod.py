"""OxIOD: ``<scene>/<session>/raw/imuK.csv`` + ``viK.csv`` (Chen et al., 2018).

There is no official loader; the layout follows the data set's ReadMe and the third-party IPB
OxIOD card (and agrees with IMUNet's reader, which takes rotation rate from columns 4-6 and user
acceleration from 10-12). Files have no header.

``imuK.csv``, iPhone / CoreMotion, 16 columns (the only iPhone layout documented):

====  =====================================  ==========================================
col   content                                conversion
====  =====================================  ==========================================
0     time, unix seconds (0.01 s resolution)  float64 seconds
1-3   attitude roll, pitch, yaw [rad]        ``R_wb = Rz(yaw) Rx(pitch) Ry(roll)`` ->
                                             ``device/q_xyzw`` (CoreMotion frame: z up,
                                             arbitrary yaw)
4-6   rotation rate x, y, z [rad/s]          body-frame gyro as is
7-9   gravity x, y, z [G]                    specific force = ``-(gravity + user_acc) *
10-12 user acceleration x, y, z [G]          9.80665`` (iOS reports acceleration with the
                                             opposite sign to Android: (0, 0, -1) G screen
                                             up at rest -> +9.81 on body z here)
13-15 magnetic field [uT]                    not used
====  =====================================  ==========================================

``multi devices/nexus 5`` holds Android long tables, 5 columns: time [ms], sensor type
(1 accelerometer [m/s^2, already specific force], 4 gyroscope [rad/s], 2 magnetometer), x,
y, z. The gyroscope is interpolated onto the accelerometer's times; no device orientation.
Other column counts raise :class:`LioError` (no 17/18/20-column variant is documented).

``viK.csv`` (``handK.csv`` in ``trolley/data2``), Vicon, 9 columns: time [unix ns], frame
number, translation x, y, z [m], rotation quaternion **x, y, z, w** (scalar last, as lio).
Rows whose translation and quaternion are all zero are tracker dropouts and are dropped
(counted in ``gt_dropout_rows``).

Ground truth and its caveats (recorded in the attributes):

* ``gt/q_xyzw`` is the orientation of the **Vicon marker body**, not of the phone's IMU: the
  phone <-> marker extrinsic is not published (~170-180 deg about body z, per the IPB card) and
  is *not* estimated here. ``gt/p`` is the marker-body origin (lever arm to the IMU unknown).
* Because of that extrinsic, ``gt/q`` does **not** rotate the IMU's specific force to +z when
  the phone is tilted (pocket, bag: ~180 deg off). The gravity self-check is therefore only
  recorded (``gravity_check_deg``), not enforced as in the other phone converters. To help
  downstream code, the extrinsic ``X`` (phone -> marker) and the yaw between the CoreMotion and
  Vicon worlds are *estimated* from ``R_dev(t) X = Rz(psi) R_marker(t)`` (:func:`estimate_extrinsic`)
  and recorded in ``oxiod_extrinsic_phone_to_marker_xyzw``, ``oxiod_world_yaw_offset_rad`` and
  ``oxiod_extrinsic_residual_deg`` — **not applied**: ``R_wb(phone) = R(gt/q) * X^-1``. When the
  motion is about one axis only (a trolley) the fit is degenerate and nothing is recorded.
* Clocks: Vicon time is converted to seconds (unit picked among ns/us/ms/s as the one whose
  span overlaps the IMU's, normally ns) and used as it is, i.e. the two unix clocks are
  *assumed* equal; their offset (typically < 0.1 s, up to ~1.7 s in some running/slow
  walking files per the IPB card) is not estimated. Only if no unit makes the spans overlap
  and the two files have the same number of rows are they taken as synchronised row by row
  (IMU time used for both). Otherwise :class:`LioError`.

Timestamps must be strictly increasing, with one narrow, recorded exception: OxIOD's iPhone
files contain rows written in swapped order (``..37, .39, .38, .40``); an isolated adjacent
transposition whose swap restores strict order is swapped back (``imu_rows_swapped``).
Duplicates and any other reversal raise :class:`LioError`.

Discovery takes every ``raw/imuK.csv`` below ``src`` (``syn/`` copies are ignored), skipping
``large scale`` (Tango ground truth in separate folders, not supported) and the recordings in
:data:`KNOWN_BROKEN`. Names: ``<scene>_<session>_<K>`` made filename-safe, e.g.
``slow_walking_data1_3``.

Official splits: each scene's ``Train.txt`` / ``Test.txt`` (entries ``dataN`` for all of a
session, or ``dataN/imuK.csv``). No val lists: val = seeded 10 % of train (seed 0). Scenes
without lists (multi users, multi devices) are converted but left out of the splits.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from lio import STANDARD_GRAVITY_M_S2
from lio.data.converters._phone import (
    check_rate,
    gravity_tilt_deg,
    official_from_lists,
    read_list,
    safe_name,
    unique_names,
    unit_quaternions,
)
from lio.data.converters.common import build_sequence, read_numeric_csv
from lio.data.sequence import Sequence, check_time
from lio.errors import LioError
from lio.geometry import Rotation, interpolate_rotations

DESCRIPTION = "OxIOD: <scene>/<session>/raw/imuK.csv (iOS CoreMotion, G units) + viK.csv (Vicon, xyzw)"

G_IOS = STANDARD_GRAVITY_M_S2
IOS_COLUMNS = 16
ANDROID_COLUMNS = 5
VICON_COLUMNS = 9
#: Below this per-sample contrast of the yaw scan the extrinsic fit is degenerate (not recorded).
MIN_EXTRINSIC_CONTRAST = 0.01

#: (scene, session, K) -> why it is skipped. Per the IPB OxIOD card: the Vicon times were
#: exported in scientific notation (1e4 s resolution) and the IMU times rounded to whole
#: seconds, so the two cannot be synchronised.
KNOWN_BROKEN: dict[tuple[str, str, int], str] = {
    ("handbag", "data2", 3): "timestamps destroyed in the release (vi3.csv in 1.5E+18 notation, imu3.csv whole "
    "seconds)",
    ("multi users", "user5", 5): "timestamps destroyed in the release (vi5.csv in 1.5E+18 notation, imu5.csv whole s)",
}

_IMU_RE = re.compile(r"^imu(\d+)\.csv$", re.IGNORECASE)


def _key(imu_path: Path) -> tuple[str, str, int]:
    m = _IMU_RE.match(imu_path.name)
    k = int(m.group(1)) if m else -1
    return imu_path.parent.parent.parent.name, imu_path.parent.parent.name, k


def _name(imu_path: Path) -> str:
    scene, session, k = _key(imu_path)
    return safe_name(f"{scene}_{session}_{k}")


def _is_large_scale(p: Path) -> bool:
    return any(part.lower() == "large scale" for part in p.parts)


def _broken_reason(imu_path: Path) -> str | None:
    scene, session, k = _key(imu_path)
    return KNOWN_BROKEN.get((scene.lower(), session.lower(), k))


# --------------------------------------------------------------------------- discovery


def discover(src: Path) -> list[tuple[str, Path]]:
    """``(name, imuK.csv)`` for the data set root, a scene, a session, its ``raw/`` or one file."""
    src = Path(src)
    if src.is_file():
        if not _IMU_RE.match(src.name) or src.parent.name != "raw":
            raise LioError("expected an OxIOD raw/imuK.csv file or a folder holding raw/ recordings", path=src)
        files = [src]
    else:
        files = sorted(p for p in src.rglob("imu*.csv") if p.parent.name == "raw" and _IMU_RE.match(p.name))
    kept = []
    for p in files:
        if _is_large_scale(p):
            continue
        reason = _broken_reason(p)
        if reason is not None:
            if src.is_file():
                raise LioError(f"skipped: {reason}", path=p)
            continue
        kept.append(p)
    if not kept:
        if files and all(_is_large_scale(p) for p in files):
            raise LioError("'large scale' has Tango ground truth in separate folders; not supported", path=src)
        raise LioError("no OxIOD recordings (<scene>/<session>/raw/imuK.csv) found", path=src)
    alt = {p: f"{p.parent.parent.parent.name}_{p.parent.parent.name}_{p.stem}" for p in kept}
    return unique_names([(_name(p), p) for p in kept], alt=alt)


# --------------------------------------------------------------------------- reading


def _unswap_adjacent(t: np.ndarray, rows: np.ndarray) -> tuple[np.ndarray, int]:
    """Swap back isolated adjacent transpositions (t[i] > t[i+1] that a swap of rows i, i+1
    makes strictly increasing). Returns (rows, count); anything else is left for check_time."""
    d = np.diff(t)
    bad = np.nonzero(d < 0)[0]
    if bad.size == 0:
        return rows, 0
    rows = rows.copy()
    n = 0
    for i in bad:
        lo = rows[i - 1, 0] if i >= 1 else -np.inf
        hi = rows[i + 2, 0] if i + 2 < rows.shape[0] else np.inf
        a, b = rows[i, 0], rows[i + 1, 0]
        if b < a and lo < b and a < hi:
            rows[[i, i + 1]] = rows[[i + 1, i]]
            n += 1
    return rows, n


def _read_ios(path: Path, table: np.ndarray) -> dict:
    table, swapped = _unswap_adjacent(table[:, 0], table)
    t = table[:, 0]
    check_rate(t, path=path, field="time (column 1)", unit="seconds")
    check_time(t, "time (column 1)", str(path))
    roll, pitch, yaw = table[:, 1], table[:, 2], table[:, 3]
    r_dev = Rotation.from_euler("ZXY", np.stack([yaw, pitch, roll], axis=1))  # Rz(yaw) Rx(pitch) Ry(roll)
    gyro = table[:, 4:7]
    f = -(table[:, 7:10] + table[:, 10:13]) * G_IOS
    return {
        "t": t,
        "gyro": gyro,
        "acc": f,
        "q_dev": r_dev.as_quat(),
        "swapped": swapped,
        "layout": "iOS CoreMotion, 16 columns",
    }


def _read_android(path: Path, table: np.ndarray) -> dict:
    t_all = table[:, 0] / 1e3
    kind = table[:, 1]
    out = {}
    for code, label in ((1, "accelerometer"), (4, "gyroscope")):
        sel = kind == code
        if sel.sum() < 2:
            raise LioError(f"no {label} rows (sensor type {code})", path=path, field="sensor type (column 2)")
        ts = t_all[sel]
        check_rate(ts, path=path, field=f"{label} time (column 1)", unit="milliseconds")
        check_time(ts, f"{label} time (column 1)", str(path))
        out[label] = (ts, table[sel, 2:5])
    ta, acc = out["accelerometer"]
    tg, gyro = out["gyroscope"]
    keep = (ta >= tg[0]) & (ta <= tg[-1])
    if keep.sum() < 2:
        raise LioError("accelerometer and gyroscope times do not overlap", path=path, field="time (column 1)")
    ta, acc = ta[keep], acc[keep]
    gyro_i = np.stack([np.interp(ta, tg, gyro[:, k]) for k in range(3)], axis=1)
    return {
        "t": ta,
        "gyro": gyro_i,
        "acc": acc,
        "q_dev": None,
        "swapped": 0,
        "layout": "Android long table (time ms, type, x, y, z); gyro interpolated to accelerometer times",
    }


def _read_imu(path: Path) -> dict:
    table = read_numeric_csv(path, min_cols=ANDROID_COLUMNS, skip_header=False)
    ncol = table.shape[1]
    if ncol == IOS_COLUMNS:
        return _read_ios(path, table)
    if ncol == ANDROID_COLUMNS:
        return _read_android(path, table)
    raise LioError(
        f"has {ncol} columns; expected {IOS_COLUMNS} (iPhone: time, attitude x3, rotation rate x3, gravity x3, "
        f"user acc x3, magnetometer x3) or {ANDROID_COLUMNS} (Android: time ms, type, x, y, z)",
        path=path,
    )


def _vicon_path(imu_path: Path) -> Path:
    match = _IMU_RE.match(imu_path.name)
    if match is None:
        raise LioError("not an OxIOD IMU file name (imuK.csv)", path=imu_path)
    k = match.group(1)
    for stem in ("vi", "hand"):
        p = imu_path.parent / f"{stem}{k}.csv"
        if p.is_file():
            return p
    raise LioError(f"missing file (the Vicon ground truth of {imu_path.name})", path=imu_path.parent / f"vi{k}.csv")


def _vicon_times(v_raw: np.ndarray, t_imu: np.ndarray, n_imu_rows: int, n_vi_rows: int, path: Path):
    """(times in s, how) for the Vicon rows; see the module docstring."""
    t0, t1 = float(t_imu[0]), float(t_imu[-1])
    for scale, unit in ((1e9, "ns"), (1e6, "us"), (1e3, "ms"), (1.0, "s")):
        v = v_raw / scale
        vspan = float(v[-1] - v[0])
        overlap = min(t1, float(v[-1])) - max(t0, float(v[0]))
        comparable = 0.5 <= vspan / max(t1 - t0, 1e-12) <= 2.0
        if comparable and overlap >= 0.5 * min(t1 - t0, vspan):
            return v, f"Vicon clock read as unix {unit}, assumed equal to the phone clock (offset not estimated)"
    if n_imu_rows == n_vi_rows:
        return None, "Vicon times do not overlap the IMU's; files taken as synchronised row by row (IMU time)"
    raise LioError(
        f"Vicon times ({v_raw[0]:.6g} .. {v_raw[-1]:.6g}) overlap the IMU's ({t0:.6g} .. {t1:.6g} s) in no unit, "
        f"and the row counts differ ({n_vi_rows} vs {n_imu_rows})",
        path=path,
        field="time (column 1)",
    )


# --------------------------------------------------------------------------- extrinsic estimate


def estimate_extrinsic(
    t_imu: np.ndarray, q_dev_xyzw: np.ndarray, gt_t: np.ndarray, q_gt_xyzw: np.ndarray, max_samples: int = 4000
) -> dict | None:
    """Fit ``R_dev(t) X = Rz(psi) R_marker(t)`` in least squares (clocks taken as equal).

    ``R_dev`` is the iOS attitude (z-up world, arbitrary yaw), ``R_marker`` the Vicon marker
    body (z-up Vicon world), ``X`` the constant phone -> marker rotation and ``psi`` the yaw
    between the two worlds. For each ``psi`` the best ``X`` is a Procrustes (SVD) solution;
    ``psi`` is found on a 0.5 deg grid and refined. Returns ``X`` (xyzw), ``psi`` and the median
    residual angle, or None when the spans do not overlap. Not applied to the ground truth.
    """
    inside = np.nonzero((t_imu >= gt_t[0]) & (t_imu <= gt_t[-1]))[0]
    if inside.size < 10:
        return None
    idx = inside[:: max(1, inside.size // max_samples)]
    r_d = Rotation.from_quat(q_dev_xyzw[idx]).as_matrix()
    r_m = interpolate_rotations(t_imu[idx], gt_t, q_gt_xyzw).as_matrix()
    e1 = np.diag([1.0, 1.0, 0.0])
    e2 = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]])
    e3 = np.diag([0.0, 0.0, 1.0])
    m1, m2, m3 = (np.einsum("kji,jl,klm->im", r_d, e, r_m) for e in (e1, e2, e3))

    def solve(psi: float):
        u, sv, vt = np.linalg.svd(np.cos(psi) * m1 + np.sin(psi) * m2 + m3)
        d = np.sign(np.linalg.det(u @ vt)) or 1.0
        return sv[0] + sv[1] + d * sv[2], u @ np.diag([1.0, 1.0, d]) @ vt

    grid = np.radians(np.arange(0.0, 360.0, 0.5))
    scores = np.array([solve(p)[0] for p in grid])
    # With rotation about one axis only (e.g. a trolley turning about z) every psi fits equally
    # well (hand-eye degeneracy): the score curve is then flat.
    contrast = float((scores.max() - scores.min()) / idx.size)
    if contrast < MIN_EXTRINSIC_CONTRAST:
        return {"observable": False, "contrast": contrast}
    psi = float(grid[int(np.argmax(scores))])
    for step in (np.radians(0.05), np.radians(0.005)):
        fine = psi + step * np.arange(-10, 11)
        psi = float(fine[int(np.argmax([solve(p)[0] for p in fine]))])
    _, x = solve(psi)
    rz = Rotation.from_euler("z", psi).as_matrix()
    resid = Rotation.from_matrix(np.swapaxes(r_d @ x, 1, 2) @ rz @ r_m).magnitude()
    return {
        "observable": True,
        "contrast": contrast,
        "x_xyzw": Rotation.from_matrix(x).as_quat(),
        "psi_rad": float(np.arctan2(np.sin(psi), np.cos(psi))),
        "residual_deg": float(np.degrees(np.median(resid))),
    }


# --------------------------------------------------------------------------- loading


def load(name: str, path: Path, imu_rate_hz: float) -> Sequence:
    imu_path = Path(path)
    vi_path = _vicon_path(imu_path)
    imu = _read_imu(imu_path)
    n_imu_rows = imu["t"].shape[0]
    vi = read_numeric_csv(vi_path, min_cols=VICON_COLUMNS, exact_cols=VICON_COLUMNS, skip_header=False)
    n_vi_rows = vi.shape[0]
    v_t, how = _vicon_times(vi[:, 0], imu["t"], n_imu_rows, n_vi_rows, vi_path)
    if v_t is None:
        v_t = imu["t"]
    dropout = np.all(vi[:, 2:9] == 0.0, axis=1)
    v_t, vi = v_t[~dropout], vi[~dropout]
    if vi.shape[0] < 2:
        raise LioError("fewer than 2 valid Vicon rows", path=vi_path)
    check_time(v_t, "time (column 1)", str(vi_path))
    q_gt = unit_quaternions(vi[:, 5:9], path=vi_path, field="rotation x,y,z,w (columns 6-9)")

    attrs = {
        "oxiod_scene": imu_path.parent.parent.parent.name,
        "oxiod_session": imu_path.parent.parent.name,
        "imu_layout": imu["layout"],
        "imu_rows_swapped": int(imu["swapped"]),
        "gt_file": vi_path.name,
        "gt_time": how,
        "gt_dropout_rows": int(dropout.sum()),
        "quaternion_order_read": "xyzw (Vicon rotation columns)",
        "gt_orientation_source": "Vicon marker body; phone<->marker extrinsic unknown (~180 deg about z), not applied",
        "gt_position_source": "Vicon marker-body origin (lever arm to the IMU unknown)",
        "device_orientation_source": "iOS CoreMotion attitude Rz(yaw) Rx(pitch) Ry(roll), z up, arbitrary yaw"
        if imu["q_dev"] is not None
        else "none (Android file)",
    }
    notes = (
        "OxIOD: gt orientation is the Vicon marker body, not the IMU (extrinsic unknown, ~180 deg about z); "
        "Vicon and phone clocks assumed equal."
    )
    if imu["swapped"]:
        notes += f" {imu['swapped']} adjacent swapped IMU rows were put back in time order."
    seq = build_sequence(
        name,
        source=f"oxiod:{imu_path}",
        imu_rate_hz=imu_rate_hz,
        t_imu_s=imu["t"],
        gyro_rad_s=imu["gyro"],
        acc_m_s2=imu["acc"],
        gt_t_s=v_t,
        gt_p_w_m=vi[:, 2:5],
        gt_q_wb_xyzw=q_gt,
        device_t_s=None if imu["q_dev"] is None else imu["t"],
        device_q_wb_xyzw=imu["q_dev"],
        notes=notes,
        attrs=attrs,
        path=imu_path,
    )
    # The marker orientation is not the IMU's, so the gravity self-check is recorded, not enforced.
    extra: dict[str, Any] = {}
    tilt = gravity_tilt_deg(seq)
    if tilt is not None:
        extra["gravity_check_deg"] = round(tilt, 3)
        extra["gravity_check_note"] = "gt/q (marker body) applied to the IMU's specific force; not enforced"
    if seq.device_q_wb_xyzw is not None and seq.gt is not None:
        est = estimate_extrinsic(seq.imu.t_s, seq.device_q_wb_xyzw, seq.gt.t_s, seq.gt.q_wb_xyzw)
        if est is not None and not est["observable"]:
            extra["oxiod_extrinsic_note"] = (
                f"not estimated: the motion does not make it observable (score "
                f"contrast {est['contrast']:.3g} < {MIN_EXTRINSIC_CONTRAST})"
            )
        elif est is not None:
            extra.update(
                {
                    "oxiod_extrinsic_phone_to_marker_xyzw": [round(float(v), 9) for v in est["x_xyzw"]],
                    "oxiod_world_yaw_offset_rad": round(est["psi_rad"], 9),
                    "oxiod_extrinsic_residual_deg": round(est["residual_deg"], 4),
                    "oxiod_extrinsic_note": "estimate, NOT applied: R_wb(phone) = R(gt/q) * X^-1 with "
                    "X = oxiod_extrinsic_phone_to_marker_xyzw; device/q = Rz(yaw offset) R_wb",
                }
            )
    return seq.replace(attrs={**seq.attrs, **extra})


# --------------------------------------------------------------------------- splits


def official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None:
    items = discover(Path(src))
    by_key: dict[tuple[str, str, int], str] = {}
    by_session: dict[tuple[str, str], list[str]] = {}
    scenes: dict[str, Path] = {}
    for name, p in items:
        scene, session, k = _key(p)
        by_key[(scene, session, k)] = name
        by_session.setdefault((scene, session), []).append(name)
        scenes[scene] = p.parent.parent.parent
    lists: dict[str, list[str]] = {}
    for scene, sdir in scenes.items():
        for split, fname in (("train", "Train.txt"), ("test", "Test.txt")):
            lp = sdir / fname
            if not lp.is_file():
                continue
            out = lists.setdefault(split, [])
            for entry in read_list(lp):
                parts = [s for s in entry.replace("\\", "/").split("/") if s]
                session = parts[0]
                m = _IMU_RE.match(parts[-1]) if len(parts) > 1 else None
                if m:
                    nm = by_key.get((scene, session, int(m.group(1))))
                    if nm is not None:
                        out.append(nm)
                else:
                    out.extend(by_session.get((scene, session), []))
    if not lists:
        return None
    return official_from_lists(names, lists.get("train", []), None, lists.get("test", []))
