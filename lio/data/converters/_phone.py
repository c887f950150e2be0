"""Helpers shared by the phone-data converters (RoNIN, RIDI, IMUNet, OxIOD).

Small, generic pieces that :mod:`lio.data.converters.common` does not (yet) have:
filename-safe names, unit-quaternion checks that name the file, a sampling-rate sanity
check (catches ns read as s), list-file parsing for official splits, a seeded val carve
and a gravity self-check of a ground-truth orientation against the accelerometer.
"""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from lio.data.sequence import Sequence
from lio.errors import LioError
from lio.geometry import Rotation, interpolate_rotations

#: A plausible raw IMU / pose rate [Hz]. Outside it the time unit is almost surely wrong.
RATE_BAND_HZ = (10.0, 5000.0)
#: Mean world-frame specific force further than this from +z means a frame/order mix-up.
MAX_GRAVITY_TILT_DEG = 30.0
#: Seed and fraction of the validation set carved from an official train list.
VAL_SEED = 0
VAL_FRACTION = 0.1


def safe_name(text: str) -> str:
    """A filename-safe sequence name: runs of other characters become ``_``."""
    s = re.sub(r"[^A-Za-z0-9._-]+", "_", str(text)).strip("._")
    return s or "sequence"


def names_for_folders(src: Path, folders: list[Path]) -> list[tuple[str, Path]]:
    """``(name, folder)`` per sequence folder: the folder name, or on a clash its path below ``src``."""
    alt = {}
    for f in folders:
        try:
            alt[f] = "__".join(f.relative_to(src).parts) or f.name
        except ValueError:
            alt[f] = f.name
    return unique_names([(safe_name(f.name), f) for f in folders], alt=alt)


def unique_names(items: list[tuple[str, Path]], *, alt: dict[Path, str] | None = None) -> list[tuple[str, Path]]:
    """Make names unique: a clashing name is replaced by its ``alt`` (e.g. a path-derived name),
    and if that still clashes, numbered. Order is kept."""
    counts: dict[str, int] = {}
    for name, _ in items:
        counts[name] = counts.get(name, 0) + 1
    out: list[tuple[str, Path]] = []
    seen: set[str] = set()
    for name, path in items:
        n = name
        if counts[name] > 1 and alt is not None and path in alt:
            n = safe_name(alt[path])
        base, k = n, 2
        while n in seen:
            n = f"{base}_{k}"
            k += 1
        seen.add(n)
        out.append((n, path))
    return out


def unit_quaternions(q: np.ndarray, *, path: Path | str, field: str, tol: float = 0.1) -> np.ndarray:
    """(N, 4) quaternions normalised; :class:`LioError` naming file and field when a norm is far
    from 1 (a column shift or mix-up, not rounding) or all-zero."""
    q = np.asarray(q, dtype=float)
    if q.ndim != 2 or q.shape[1] != 4:
        raise LioError(f"shape {q.shape}, expected (N, 4)", path=path, field=field)
    n = np.linalg.norm(q, axis=1)
    bad = ~np.isfinite(n) | (np.abs(n - 1.0) > tol)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise LioError(
            f"quaternion norm {n[i]:.4g} at row {i} is not 1: wrong columns or wxyz/xyzw mix-up?",
            path=path,
            field=field,
        )
    return q / n[:, None]


def check_rate(t_s: np.ndarray, *, path: Path | str, field: str, unit: str = "s") -> float:
    """Median rate of ``t_s`` [Hz]; :class:`LioError` if it is implausible (wrong time unit)."""
    t = np.asarray(t_s, dtype=float)
    if t.shape[0] < 2:
        raise LioError("fewer than 2 samples", path=path, field=field)
    d = np.diff(t)
    med = float(np.median(d))
    if not np.isfinite(med) or med <= 0:
        # let check_time report the exact row later; here only the unit matters
        return float("nan")
    rate = 1.0 / med
    lo, hi = RATE_BAND_HZ
    if not lo <= rate <= hi:
        raise LioError(
            f"median sampling rate {rate:.4g} Hz after reading the time as {unit} is implausible: wrong time unit?",
            path=path,
            field=field,
        )
    return rate


def read_list(path: Path) -> list[str]:
    """Entries of a list file: one per line, first comma/space-separated token, ``#`` comments skipped."""
    try:
        lines = path.read_text(errors="replace").splitlines()
    except OSError as exc:
        raise LioError(f"cannot read list file ({exc.strerror})", path=path) from None
    out = []
    for line in lines:
        s = line.strip()
        if not s or s.startswith("#"):
            continue
        tok = re.split(r"[,\s]+", s)[0].strip().rstrip("/")
        if tok:
            out.append(tok)
    return out


def carve_val(train: list[str], *, fraction: float = VAL_FRACTION, seed: int = VAL_SEED) -> tuple[list[str], list[str]]:
    """Split ``train`` into (train, val): a seeded ``fraction`` (at least one when there are 2 or more)."""
    names = sorted(train)
    if len(names) < 2:
        return names, []
    n_val = max(1, int(round(len(names) * fraction)))
    perm = np.random.default_rng(seed).permutation(len(names))
    val = sorted(names[i] for i in perm[:n_val])
    rest = sorted(names[i] for i in perm[n_val:])
    return rest, val


def official_from_lists(names: list[str], train: list[str] | None, val: list[str] | None, test: list[str] | None):
    """Intersect official lists with the converted ``names``; carve val from train when there is
    no val list. ``None`` when no converted sequence appears in any list."""
    have = set(names)
    tr = sorted(have.intersection(train or []))
    te = sorted(have.intersection(test or []))
    va = sorted(have.intersection(val or [])) if val is not None else None
    if not tr and not te and not va:
        return None
    if va is None:
        tr, va = carve_val(tr)
    return {"train": tr, "val": va, "test": te}


def specific_force_tilt_deg(r_wb: Rotation, acc_b: np.ndarray) -> float | None:
    """Angle between +z and the mean of ``R_wb @ acc_b`` [deg] (None for a zero mean)."""
    f_w = r_wb.apply(acc_b).mean(axis=0)
    n = float(np.linalg.norm(f_w))
    if n == 0:
        return None
    return float(np.degrees(np.arccos(np.clip(f_w[2] / n, -1.0, 1.0))))


def gravity_tilt_deg(seq: Sequence) -> float | None:
    """Angle between +z and the mean of ``R_wb(gt) @ acc`` over the sequence [deg] (None without gt)."""
    if seq.gt is None:
        return None
    t = seq.imu.t_s
    inside = (t >= seq.gt.t_s[0]) & (t <= seq.gt.t_s[-1])
    if inside.sum() < 2:
        return None
    rot = interpolate_rotations(t[inside], seq.gt.t_s, seq.gt.q_wb_xyzw)
    return specific_force_tilt_deg(rot, seq.imu.acc_m_s2[inside])


def device_orientation(
    t_s: np.ndarray, acc_b: np.ndarray, t_q_s: np.ndarray, q_xyzw: np.ndarray, *, what: str
) -> tuple[np.ndarray | None, np.ndarray | None, str]:
    """A logger's orientation as ``(t, q_wb_xyzw, note)`` for ``device/q_xyzw``: ``q`` or its inverse
    (loggers differ in direction), whichever rotates the mean specific force to within
    :data:`MAX_GRAVITY_TILT_DEG` of +z; ``(None, None, why)`` when neither does (not a z-up world)."""
    q = np.asarray(q_xyzw, dtype=float)
    n = np.linalg.norm(q, axis=1)
    if q.shape[0] < 2 or np.any(np.abs(n - 1.0) > 0.1):
        return None, None, f"{what}: left out (not unit quaternions)"
    r = Rotation.from_quat(q / n[:, None])
    inside = (t_s >= t_q_s[0]) & (t_s <= t_q_s[-1])
    if inside.sum() < 2:
        return None, None, f"{what}: left out (does not overlap the IMU)"
    tilts = []
    for rot, direction in ((r, "as R_wb"), (r.inv(), "inverted to R_wb")):
        tilt = specific_force_tilt_deg(interpolate_rotations(t_s[inside], t_q_s, rot.as_quat()), acc_b[inside])
        if tilt is not None and tilt <= MAX_GRAVITY_TILT_DEG:
            return t_q_s, rot.as_quat(), f"{what} ({direction}; mean specific force {tilt:.1f} deg from +z)"
        tilts.append(tilt)
    return None, None, f"{what}: left out (rotates the mean specific force {tilts[0]:.0f} deg from +z: not z-up)"


def with_gravity_check(
    seq: Sequence, *, path: Path | str, max_deg: float = MAX_GRAVITY_TILT_DEG, field: str = "orientation"
) -> Sequence:
    """Record ``gravity_check_deg`` in the attributes; :class:`LioError` when the ground-truth
    orientation does not rotate the specific force to +z (a frame or quaternion-order error)."""
    tilt = gravity_tilt_deg(seq)
    if tilt is None:
        return seq
    if tilt > max_deg:
        raise LioError(
            f"ground-truth orientation rotates the mean specific force {tilt:.1f} deg away from +z "
            "(frame or quaternion-order mix-up?)",
            path=path,
            field=field,
        )
    attrs = dict(seq.attrs)
    attrs["gravity_check_deg"] = round(tilt, 3)
    return seq.replace(attrs=attrs)


def rot_wxyz(q_wxyz: np.ndarray) -> Rotation:
    """scipy :class:`Rotation` from scalar-first quaternions (N, 4) or (4,)."""
    q = np.asarray(q_wxyz, dtype=float)
    return Rotation.from_quat(np.concatenate([q[..., 1:4], q[..., :1]], axis=-1))
