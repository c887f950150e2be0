"""Shared pieces of the converters: robust table reading and canonical assembly."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lio.data.resample import WARN_GAP_S, long_gaps, resample_imu, resample_labels, resample_orientation
from lio.data.sequence import GroundTruth, ImuData, Sequence, check_stance_labels, check_time
from lio.errors import LioError, warn
from lio.geometry import normalize_quat_xyzw

#: The mean world-frame specific force of a recording must have z in this band [m/s^2] ...
GRAVITY_Z_BAND = (7.5, 12.0)
#: ... and a horizontal part below this [m/s^2]; otherwise the orientation is not R_wb of the IMU.
GRAVITY_XY_MAX = 2.5


def check_world_gravity(f_w_mean: np.ndarray, *, path: Path, field: str, what: str) -> np.ndarray:
    """:class:`LioError` unless the mean world-frame specific force ``f_w_mean`` points up at about g.

    Catches a wrong quaternion order, shifted columns or a pose of another body than the IMU;
    ``what`` says how ``f_w_mean`` was obtained (for the message).
    """
    f_w = np.asarray(f_w_mean, dtype=float)
    if not (GRAVITY_Z_BAND[0] <= f_w[2] <= GRAVITY_Z_BAND[1]) or np.hypot(f_w[0], f_w[1]) > GRAVITY_XY_MAX:
        raise LioError(
            f"{what} averages {np.round(f_w, 2).tolist()} m/s^2, expected about [0, 0, +9.8]: "
            "wrong quaternion order or columns, or not the IMU's pose?",
            path=path,
            field=field,
        )
    return f_w


def trim_to_span(t_s: np.ndarray, t_ref_s: np.ndarray, tol_s: float = 1e-9) -> tuple[np.ndarray, float, float]:
    """``(keep, cut_start_s, cut_end_s)``: the samples of ``t_s`` inside ``[t_ref[0], t_ref[-1]]`` (``tol_s``
    slack) and the seconds dropped at each end (first kept - first sample, last sample - last kept).
    Used to trim the IMU to the ground truth's span, so that every IMU sample has truth."""
    keep = (t_s >= t_ref_s[0] - tol_s) & (t_s <= t_ref_s[-1] + tol_s)
    if not keep.any():
        return keep, float(t_s[-1] - t_s[0]), 0.0
    kept = t_s[keep]
    return keep, float(kept[0] - t_s[0]), float(t_s[-1] - kept[-1])


def covering_slice(t_s: np.ndarray, t_start_s: float, t_end_s: float, tol_s: float = 1e-9) -> slice:
    """The samples of ``t_s`` (increasing) that cover ``[t_start, t_end]``: those inside, plus the last one
    before ``t_start`` and the first one after ``t_end`` where they exist (so that interpolating
    ``t_s`` onto the span never clamps)."""
    i0 = max(int(np.searchsorted(t_s, t_start_s + tol_s, side="right")) - 1, 0)
    i1 = min(int(np.searchsorted(t_s, t_end_s - tol_s, side="left")), t_s.shape[0] - 1)
    return slice(i0, max(i1, i0) + 1)


def require_file(path: Path) -> Path:
    if not path.is_file():
        raise LioError("missing file", path=path)
    return path


#: Bytes at the end of a file that :func:`check_not_cut` inspects.
TAIL_BYTES = 1 << 16


def _cells(line: str, delimiter: str | None) -> list[str]:
    s = line.strip()
    return [c.strip() for c in (s.split(delimiter) if delimiter else s.split())]


def check_not_cut(path: Path, delimiter: str | None = ",") -> None:
    """:class:`LioError` naming the line when a text table ends inside a number.

    A file cut by an interrupted copy or download ends without a newline, inside its last line; a
    cut inside the last column leaves a row with the right number of cells but a shortened number.
    So: when the last line is not newline-terminated and its last cell is shorter than the median
    last cell of the complete rows before it (same cell count, from the last ``TAIL_BYTES``), the
    file is refused. A complete file without a final newline passes (its last cell is as long as
    the others); a short unterminated line is fixed by appending a newline.
    """
    try:
        with open(path, "rb") as fh:
            size = fh.seek(0, 2)
            fh.seek(max(0, size - TAIL_BYTES))
            tail = fh.read().decode(errors="replace")
    except OSError:
        return  # the parser reports an unreadable file
    if not tail or tail.endswith(("\n", "\r")):
        return
    lines = tail.splitlines()[1 if size > TAIL_BYTES else 0 :]  # the first may be a partial line
    last = _cells(lines[-1], delimiter) if lines else []
    if not last or last[0].startswith("#"):
        return
    before = [_cells(ln, delimiter) for ln in lines[:-1]]
    widths = [len(c[-1]) for c in before if len(c) == len(last)]
    width = float(np.median(widths)) if len(widths) >= 3 else 0.0
    if len(last[-1]) < width:
        with open(path, "rb") as fh:
            lineno = 1 + sum(block.count(b"\n") for block in iter(lambda: fh.read(1 << 20), b""))
        raise LioError(
            f"line {lineno} ends inside a number ({last[-1]!r} without a newline; the column's values have "
            f"~{width:.0f} characters): truncated file? (if the line is complete, end it with a newline)",
            path=path,
        )


def read_numeric_csv(
    path: Path, *, min_cols: int, exact_cols: int | None = None, skip_header: bool | None = None, delimiter: str = ","
) -> np.ndarray:
    """Read a numeric CSV into a float64 (rows, cols) array.

    Header lines (a first line that does not parse as numbers, or lines starting with
    ``#``) are skipped. Wrong column counts, ragged or truncated rows (:func:`check_not_cut`),
    non-numeric cells and NaN/Inf raise :class:`LioError` naming the file and the row.
    """
    require_file(path)
    rows: list[list[float]] = []
    ncols = None
    with open(path, errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = [p.strip() for p in (s.split(delimiter) if delimiter else s.split())]
            try:
                vals = [float(p) for p in parts]
            except ValueError:
                if not rows and (skip_header is None or skip_header):
                    continue  # a header row
                raise LioError(f"row {lineno} is not numeric: {s[:60]!r}", path=path) from None
            if ncols is None:
                ncols = len(vals)
                if ncols < min_cols or (exact_cols is not None and ncols != exact_cols):
                    want = exact_cols if exact_cols is not None else f"at least {min_cols}"
                    raise LioError(f"row {lineno} has {ncols} columns, expected {want}", path=path)
            elif len(vals) != ncols:
                raise LioError(f"row {lineno} has {len(vals)} columns, expected {ncols} (truncated file?)", path=path)
            if not all(np.isfinite(vals)):
                raise LioError(f"row {lineno} holds NaN or Inf", path=path)
            rows.append(vals)
    if not rows:
        raise LioError("no data rows", path=path)
    check_not_cut(path, delimiter or None)
    return np.asarray(rows, dtype=np.float64)


def describe_long_gaps(gaps: list[tuple[float, float]]) -> str:
    """One sentence on the gaps of ``WARN_GAP_S`` or more (longest first), or "" when there are none."""
    long = sorted(long_gaps(gaps, WARN_GAP_S), key=lambda g: g[0] - g[1])
    if not long:
        return ""
    a, b = long[0]
    more = f" and {len(long) - 1} more of >= {WARN_GAP_S:g} s" if len(long) > 1 else ""
    return f"IMU gap of {b - a:.3g} s at t = {a:.3f} s{more} filled by linear interpolation."


def build_sequence(
    name: str,
    *,
    source: str,
    imu_rate_hz: float,
    t_imu_s: np.ndarray,
    gyro_rad_s: np.ndarray,
    acc_m_s2: np.ndarray,
    gt_t_s: np.ndarray | None = None,
    gt_p_w_m: np.ndarray | None = None,
    gt_q_wb_xyzw: np.ndarray | None = None,
    gt_v_w_m_s: np.ndarray | None = None,
    device_t_s: np.ndarray | None = None,
    device_q_wb_xyzw: np.ndarray | None = None,
    stance_labels: np.ndarray | None = None,
    notes: str = "",
    attrs: dict | None = None,
    path: Path | None = None,
) -> Sequence:
    """Resample the IMU to ``imu_rate_hz`` and assemble a validated-shape :class:`Sequence`.

    Ground truth keeps its own timestamps, cropped to the samples that cover the IMU span
    (:func:`covering_slice`: one sample beyond each end where there is one); the device orientation is
    slerped onto the IMU grid, zero-velocity labels (on ``t_imu_s``) taken at the nearest raw sample.
    Quaternions must already be ``xyzw``.
    Every raw IMU gap is recorded in ``imu_gaps_s``; gaps of ``WARN_GAP_S`` or more, which the
    resampler fills by linear interpolation, are also stated in ``notes`` and issued as a
    :class:`~lio.errors.LioWarning` (``lio convert`` refuses those above ``--max-gap``).
    """
    p = None if path is None else str(path)
    t, gyro, acc, info = resample_imu(t_imu_s, gyro_rad_s, acc_m_s2, imu_rate_hz, path=p)
    gap_note = describe_long_gaps(info["imu_gaps_s"])
    if gap_note:
        warn(gap_note, path=p or name)
        notes = f"{notes} {gap_note}".strip()
    all_attrs = {"original_rate_hz": info["original_rate_hz"], "imu_gaps_s": info["imu_gaps_s"]}
    all_attrs.update(attrs or {})
    gt = None
    if gt_t_s is not None:
        gt_t = check_time(np.asarray(gt_t_s, dtype=float), "ground-truth timestamps", p)
        if np.count_nonzero((gt_t >= t[0] - 1e-9) & (gt_t <= t[-1] + 1e-9)) < 2:
            raise LioError("ground truth does not overlap the IMU time span", path=p)
        keep = covering_slice(gt_t, float(t[0]), float(t[-1]))
        q = normalize_quat_xyzw(np.asarray(gt_q_wb_xyzw)[keep], where="ground-truth orientation", path=p)
        v = None if gt_v_w_m_s is None else np.asarray(gt_v_w_m_s, dtype=float)[keep]
        gt = GroundTruth(gt_t[keep], np.asarray(gt_p_w_m, dtype=float)[keep], q, v)
    dev = None
    if device_q_wb_xyzw is not None:
        dt = t if device_t_s is None else check_time(np.asarray(device_t_s, dtype=float), "device timestamps", p)
        dev = resample_orientation(t, dt, device_q_wb_xyzw, where="device orientation", path=p)
    stance = None
    if stance_labels is not None:
        t_raw = np.asarray(t_imu_s, dtype=float)
        stance = resample_labels(t, t_raw, check_stance_labels(stance_labels, t_raw.shape[0], p))
    return Sequence(
        name=name,
        imu=ImuData(t, gyro, acc),
        imu_rate_hz=float(imu_rate_hz),
        gt=gt,
        device_q_wb_xyzw=dev,
        stance_labels=stance,
        source=source,
        notes=notes,
        attrs=all_attrs,
    )
