"""Timed trajectories: the TUM text format and velocity integration.

A :class:`Trajectory` is the pose of the body frame in the world frame:
``p_w_m`` (N, 3) in metres and ``q_wb_xyzw`` (N, 4) scalar-last, identity where an estimator
knows no orientation. On disk it is the TUM format that evo and SLAM tools exchange, one
pose per row::

    # t x y z qx qy qz qw
    12.345000000 0.1 0.2 0.3 0.0 0.0 0.0 1.0

whitespace-separated, ``#`` comments and blank lines allowed, timestamps strictly increasing.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from lio.data.sequence import check_time
from lio.errors import LioError
from lio.outputs import atomic_write

__all__ = ["Trajectory", "read_tum", "write_tum", "integrate_velocity", "TUM_COLUMNS"]

TUM_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
#: A quaternion whose norm is further than this from 1 is a column mix-up, not rounding.
QUAT_NORM_TOL = 0.1


@dataclass(frozen=True)
class Trajectory:
    """Poses ``(t_s, p_w_m, q_wb_xyzw)``; ``q_wb_xyzw=None`` means identity (position only)."""

    t_s: np.ndarray  # (N,) seconds, strictly increasing
    p_w_m: np.ndarray  # (N, 3) world position of the body
    q_wb_xyzw: np.ndarray | None = None  # (N, 4) R_wb, scalar-last

    def __post_init__(self) -> None:
        t = np.asarray(self.t_s, dtype=np.float64).reshape(-1)
        p = np.asarray(self.p_w_m, dtype=np.float64)
        if p.shape != (t.shape[0], 3):
            raise LioError(f"shape {p.shape}, expected ({t.shape[0]}, 3)", field="p_w_m")
        if self.q_wb_xyzw is None:
            q = np.tile([0.0, 0.0, 0.0, 1.0], (t.shape[0], 1))
        else:
            q = np.asarray(self.q_wb_xyzw, dtype=np.float64)
            if q.shape != (t.shape[0], 4):
                raise LioError(f"shape {q.shape}, expected ({t.shape[0]}, 4)", field="q_wb_xyzw")
        object.__setattr__(self, "t_s", t)
        object.__setattr__(self, "p_w_m", p)
        object.__setattr__(self, "q_wb_xyzw", q)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    @property
    def duration_s(self) -> float:
        return float(self.t_s[-1] - self.t_s[0]) if len(self) else 0.0


def _diagnose_tum(path: Path) -> None:
    """Slow pass over a TUM file that failed the fast parse: raise naming the first bad line."""
    with open(path, errors="replace") as fh:
        for lineno, line in enumerate(fh, start=1):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != len(TUM_COLUMNS):
                raise LioError(f"line {lineno} has {len(parts)} columns, expected 8 (t x y z qx qy qz qw)", path=path)
            try:
                vals = [float(v) for v in parts]
            except ValueError:
                raise LioError(f"line {lineno} is not numeric: {s[:60]!r}", path=path) from None
            if not all(np.isfinite(vals)):
                raise LioError(f"line {lineno} holds NaN or Inf", path=path)
    raise LioError("could not be parsed as TUM (t x y z qx qy qz qw)", path=path)


def _data_line_numbers(path: Path) -> np.ndarray:
    """1-based file line numbers of the data rows (for error messages only)."""
    with open(path, errors="replace") as fh:
        return np.array([n for n, ln in enumerate(fh, start=1) if ln.strip() and not ln.lstrip().startswith("#")])


def read_tum(path: str | Path) -> Trajectory:
    """Read a TUM trajectory ``t x y z qx qy qz qw`` (``#`` comments allowed).

    Quaternions are normalised (a norm off by more than ``QUAT_NORM_TOL`` is an error).
    Raises :class:`LioError` naming the file and line on a missing or empty file, a wrong
    column count, a non-numeric cell, NaN/Inf, a file cut inside its last line, or timestamps
    that do not strictly increase.
    """
    import warnings

    path = Path(path)
    if path.is_dir():
        raise LioError("is a folder; give a TUM trajectory file (t x y z qx qy qz qw)", path=path)
    if not path.is_file():
        raise LioError("no such file", path=path)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # loadtxt warns on an empty file
            data = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
    except (ValueError, UnicodeDecodeError):
        _diagnose_tum(path)
        raise AssertionError("unreachable") from None  # pragma: no cover
    if data.size == 0:
        raise LioError("no data rows (empty trajectory)", path=path)
    if data.shape[1] != len(TUM_COLUMNS) or not np.all(np.isfinite(data)):
        _diagnose_tum(path)
    from lio.data.converters.common import check_not_cut

    check_not_cut(path, delimiter=None)
    t = data[:, 0]
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0)) + 1
        line = int(_data_line_numbers(path)[i])
        kind = "repeats" if d[i - 1] == 0 else "goes back"
        raise LioError(f"line {line}: time {kind} ({t[i - 1]:.9f} -> {t[i]:.9f}); must strictly increase", path=path)
    q = data[:, 4:8]
    n = np.linalg.norm(q, axis=1)
    bad = np.abs(n - 1.0) > QUAT_NORM_TOL
    if np.any(bad):
        i = int(np.argmax(bad))
        line = int(_data_line_numbers(path)[i])
        raise LioError(f"line {line}: quaternion (qx qy qz qw) has norm {n[i]:.4g}, not unit", path=path)
    return Trajectory(t.copy(), data[:, 1:4].copy(), q / n[:, None])


def write_tum(path: str | Path, traj: Trajectory) -> Path:
    """Write ``traj`` as TUM text atomically (:func:`lio.outputs.atomic_write`).

    Time is written with ``%.9f`` (ns), positions and quaternions with ``%.9f`` (nm, 1e-9).
    """
    path = Path(path)
    t = check_time(traj.t_s, "t_s", str(path))
    assert traj.q_wb_xyzw is not None  # __post_init__ makes a missing orientation the identity
    block = np.column_stack([t, traj.p_w_m, traj.q_wb_xyzw])
    if not np.all(np.isfinite(block)):
        i = int(np.argwhere(~np.isfinite(block))[0, 0])
        raise LioError(f"non-finite pose at row {i}", path=path, field="trajectory")
    with atomic_write(path) as fh:
        np.savetxt(fh, block, fmt="%.9f", header=" ".join(TUM_COLUMNS), comments="# ")
    return path


def integrate_velocity(
    t_s: np.ndarray,
    v_w_m_s: np.ndarray,
    p0_w_m: np.ndarray,
    t0_s: float | None = None,
    *,
    scheme: str = "trapezoid",
) -> Trajectory:
    """Positions from world-frame velocity samples ``v_w_m_s`` (N, 3) at times ``t_s`` (N,).

    ``scheme="trapezoid"`` (default): ``v_k`` is the velocity at ``t_k`` (a mean-velocity window
    stamped at its centre), ``p_k = p_{k-1} + (v_{k-1} + v_k) / 2 (t_k - t_{k-1})``; second order.
    ``scheme="hold"`` (piecewise constant, RoNIN's ``cumsum(v dt)``): ``v_k`` is the mean velocity
    over ``(t_{k-1}, t_k]``, ``p_k = p_{k-1} + v_k (t_k - t_{k-1})``; exact for windows
    ``(p(t_k) - p(t_k - T)) / T`` stamped at their end with stride ``T``.

    ``p0_w_m`` is the position at ``t0_s``. With ``t0_s=None`` it is the position at ``t_s[0]``
    and the result has N poses at ``t_s``; with ``t0_s < t_s[0]`` the pose at ``t0_s`` is
    prepended (N + 1 poses) and ``v_0`` is held over ``(t0_s, t_s[0]]`` by both schemes.
    Orientation is identity (unknown).
    """
    t = check_time(np.asarray(t_s, dtype=np.float64), "t_s")
    v = np.asarray(v_w_m_s, dtype=np.float64)
    p0 = np.asarray(p0_w_m, dtype=np.float64).reshape(-1)
    if v.shape != (t.shape[0], 3):
        raise LioError(f"shape {v.shape}, expected ({t.shape[0]}, 3)", field="v_w_m_s")
    if p0.shape != (3,):
        raise LioError(f"shape {p0.shape}, expected (3,)", field="p0_w_m")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(p0))):
        raise LioError("non-finite velocity or start position", field="v_w_m_s")
    if t0_s is not None and float(t0_s) != t[0]:
        if not float(t0_s) < t[0]:
            raise LioError(f"t0_s = {t0_s} must not be after the first sample ({t[0]})", field="t0_s")
        t = np.concatenate([[float(t0_s)], t])
        v = np.concatenate([v[:1], v])  # v_0 held over (t0, t_s[0]]
    dt = np.diff(t)[:, None]
    if scheme == "hold":
        steps = v[1:] * dt
    elif scheme == "trapezoid":
        steps = 0.5 * (v[1:] + v[:-1]) * dt
    else:
        raise LioError(f"unknown scheme {scheme!r}; use 'hold' or 'trapezoid'", field="scheme")
    p = p0 + np.concatenate([np.zeros((1, 3)), np.cumsum(steps, axis=0)])
    return Trajectory(t, p)
