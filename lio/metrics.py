"""Trajectory metrics as the IONext paper defines them: the project's one metrics module
(docs/architecture.md, section Metrics).

All positions are world-frame ``p_w_m`` (N, 3) in metres; with ``dims=2`` only the horizontal
components ``x, y`` enter (positions, displacements and path lengths alike).

- ATE  = sqrt(mean_k ||e_k||^2),  e_k = p_est(t_k) - p_gt(t_k)
- RTE  = sqrt(mean_k ||(p_est(t_k + D) - p_est(t_k)) - (p_gt(t_k + D) - p_gt(t_k))||^2)
  over every ground-truth sample t_k with t_k + D inside the span (positions at t_k + D by
  linear interpolation); a sequence shorter than D scores its end-to-end drift x D / duration
  (RoNIN's rule). The paper's D is 60 s (``MetricOptions.rte_window_s``); ``metrics.json`` and
  ``lio evaluate`` report beside it the short-horizon RTE over ``D = SHORT_RTE_WINDOW_S`` = 5 s
  (``rte_5s_m``), the drift within a few strides.
- ALE  = |L_est - L_gt|, both path lengths on the same time grid (default 1 s).
- Over a set: m_bar = sum_i m_i / sum_j L_j (plain ratios; tables print x 100), with a percentile
  bootstrap interval over the sequences (:func:`bootstrap_interval`).

- ARMSE (PyShoe's foot-mounted INS metric, :func:`armse_2d_yaw_aligned`): both trajectories start at
  the origin, the estimate is rotated about z so that its horizontal direction at its first point
  ``align_distance_m`` from the start matches the ground truth's there, then
  ``mean_k sqrt((e_x,k^2 + e_y,k^2) / 2)``.

Alignment (``align``), fitted on all associated positions (``dims`` components) and applied to the
estimate before ATE, RTE and ALE, as evo and OpenVINS' ov_eval do:

- ``none``: the paper's protocol, only the shared start position (the default);
- ``posyaw``: yaw about gravity + translation (4-DoF: what inertial odometry cannot observe),
  :func:`lio.geometry.posyaw_alignment`;
- ``se3``: rotation + translation (Umeyama), ``sim3``: with scale, :func:`lio.geometry.umeyama_alignment`.

ATE changes with every alignment. ALE is invariant to a rigid alignment (a rotated, shifted path
has the same length) and scales by s under ``sim3``. RTE is invariant to the translation but not to
the rotation: it compares world-frame displacements, ``||R d_est - d_gt||`` (evo's RPE compares
relative poses and is invariant to both).

``ronin=True`` gives RoNIN's per-component RMSE (the Euclidean RMSE / sqrt(dims)) for ATE and
RTE. With identity rotations ATE equals evo's APE (no alignment, translation part) and RTE evo's
RPE translation part with ``all_pairs`` and a delta of D in frames on uniform data.
"""

from __future__ import annotations

from dataclasses import replace
from typing import Literal, get_args

import numpy as np

from lio.config import PositiveFloat, lio_config
from lio.data.sequence import check_time
from lio.errors import LioError
from lio.geometry import interpolate_positions, posyaw_alignment, umeyama_alignment

__all__ = [
    "MetricOptions",
    "ALIGNMENTS",
    "Alignment",
    "align_estimate",
    "ate_m",
    "rte_m",
    "path_length_m",
    "ale_m",
    "score_trajectory",
    "armse_2d_yaw_aligned",
    "length_normalised",
    "bootstrap_interval",
    "TIME_TOL_S",
    "MIN_OVERLAP_FRACTION",
    "MIN_MATCHED_POSES",
    "SHORT_RTE_WINDOW_S",
]

#: Timestamps this close count as equal (TUM files carry %.9f seconds; GT may carry more digits).
TIME_TOL_S = 1e-6
#: The estimate must cover at least this fraction of the ground-truth time span, and at least this
#: fraction of the estimate's own span must lie inside the ground truth's ...
MIN_OVERLAP_FRACTION = 0.5
#: How the estimate is aligned to the ground truth before scoring (module docstring).
Alignment = Literal["none", "posyaw", "se3", "sim3"]
ALIGNMENTS: tuple[str, ...] = get_args(Alignment)
#: ... with at least this many estimated poses inside the ground-truth span.
MIN_MATCHED_POSES = 2
#: D [s] of the short-horizon RTE reported beside the paper's 60 s (``rte_5s_m`` in ``metrics.json``).
SHORT_RTE_WINDOW_S = 5.0
#: Time units a foreign file may carry instead of seconds (for the hint when nothing overlaps).
_TIME_UNITS = (("ns", 1e9), ("us", 1e6), ("ms", 1e3))


@lio_config
class MetricOptions:
    """Settings shared by all metrics.

    ``rte_window_s`` D [s]; ``length_grid_s`` path-length grid spacing [s]; ``dims`` 3, or 2 for
    horizontal (x, y) only; ``ronin`` divides ATE and RTE by sqrt(dims) (per-component RMSE);
    ``align`` none / posyaw / se3 / sim3 (module docstring).
    """

    rte_window_s: PositiveFloat = 60.0
    length_grid_s: PositiveFloat = 1.0
    dims: Literal[2, 3] = 3
    ronin: bool = False
    align: Alignment = "none"


def _positions(p: np.ndarray, dims: int, where: str, n: int | None = None) -> np.ndarray:
    p = np.asarray(p, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] < dims or (n is not None and p.shape[0] != n):
        want = f"({'N' if n is None else n}, >={dims})"
        raise LioError(f"shape {p.shape}, expected {want}", field=where)
    if p.shape[0] == 0:
        raise LioError("is empty", field=where)
    if not np.all(np.isfinite(p[:, :dims])):
        i = int(np.argwhere(~np.isfinite(p[:, :dims]))[0, 0])
        raise LioError(f"non-finite position at row {i}", field=where)
    return p[:, :dims]


def _rmse(e: np.ndarray, opts: MetricOptions) -> float:
    """sqrt(mean ||e_k||^2) over rows of (K, dims) errors; / sqrt(dims) in RoNIN mode."""
    r = float(np.sqrt(np.einsum("ij,ij->", e, e) / e.shape[0]))
    return r / np.sqrt(opts.dims) if opts.ronin else r


def ate_m(p_est: np.ndarray, p_gt: np.ndarray, opts: MetricOptions = MetricOptions()) -> float:
    """Absolute trajectory error: RMSE of ``||p_est_k - p_gt_k||`` over already-associated samples."""
    gt = _positions(p_gt, opts.dims, "p_gt")
    est = _positions(p_est, opts.dims, "p_est", gt.shape[0])
    return _rmse(est - gt, opts)


def rte_m(t: np.ndarray, p_est: np.ndarray, p_gt: np.ndarray, opts: MetricOptions = MetricOptions()) -> float:
    """Relative trajectory error over a window D = ``opts.rte_window_s`` on associated samples at ``t``.

    RMSE over every start ``t_k`` with ``t_k + D <= t_end`` of
    ``||(p_est(t_k + D) - p_est(t_k)) - (p_gt(t_k + D) - p_gt(t_k))||`` (``p(t_k + D)`` by linear
    interpolation). If the span is shorter than D: ``||drift_end-to-end|| * D / duration``.
    """
    t = check_time(t, "t")
    if t.shape[0] < 2:
        raise LioError("needs at least 2 samples", field="t")
    gt = _positions(p_gt, opts.dims, "p_gt", t.shape[0])
    est = _positions(p_est, opts.dims, "p_est", t.shape[0])
    e = est - gt  # error at each sample; RTE differences it over D
    D = float(opts.rte_window_s)
    duration = float(t[-1] - t[0])
    n_starts = int(np.searchsorted(t, t[-1] - D + TIME_TOL_S, side="right"))  # t_k + D <= t_end
    if n_starts == 0:
        return _rmse((e[-1:] - e[:1]) * (D / duration), opts)
    e_end = interpolate_positions(t[:n_starts] + D, t, e)
    return _rmse(e_end - e[:n_starts], opts)


def _length_grid(t: np.ndarray, grid_s: float) -> np.ndarray:
    """``t0, t0 + grid, ...`` strictly before ``t_end``, then ``t_end``."""
    t0, t1 = float(t[0]), float(t[-1])
    n = int(np.floor((t1 - t0) / grid_s + 1e-9))
    g = t0 + grid_s * np.arange(n + 1)
    g = g[g < t1 - TIME_TOL_S]
    return np.append(g, t1)


def path_length_m(t: np.ndarray, p: np.ndarray, grid_s: float = 1.0, *, dims: int = 3) -> float:
    """Path length ``sum ||p(g_{i+1}) - p(g_i)||`` on the grid ``g = t0, t0 + grid_s, ..., t_end``.

    Positions on the grid by linear interpolation; only the first ``dims`` components count.
    The coarse grid keeps sensor noise and gait bobbing from inflating the length.
    """
    t = check_time(t, "t")
    p = _positions(p, dims, "p", t.shape[0])
    if not (np.isfinite(grid_s) and grid_s > 0):
        raise LioError(f"must be a positive number of seconds, got {grid_s}", field="grid_s")
    if t.shape[0] < 2:
        return 0.0
    pg = interpolate_positions(_length_grid(t, float(grid_s)), t, p)
    return float(np.sum(np.linalg.norm(np.diff(pg, axis=0), axis=1)))


def ale_m(t: np.ndarray, p_est: np.ndarray, p_gt: np.ndarray, opts: MetricOptions = MetricOptions()) -> float:
    """Absolute length error ``|L_est - L_gt|``, both on the same ``opts.length_grid_s`` grid over ``t``."""
    l_est = path_length_m(t, p_est, opts.length_grid_s, dims=opts.dims)
    l_gt = path_length_m(t, p_gt, opts.length_grid_s, dims=opts.dims)
    return abs(l_est - l_gt)


def _overlap_fraction(t_est: np.ndarray, t_gt: np.ndarray) -> float:
    """Fraction of the estimate's span ``[t_est[0], t_est[-1]]`` inside the ground truth's span."""
    overlap = min(t_est[-1], t_gt[-1]) - max(t_est[0], t_gt[0])
    span = t_est[-1] - t_est[0]
    return float(np.clip(overlap / span, 0.0, 1.0)) if span > 0 else float(t_gt[0] <= t_est[0] <= t_gt[-1])


def check_time_overlap(t_est: np.ndarray, t_gt: np.ndarray) -> None:
    """:class:`LioError` unless >= ``MIN_MATCHED_POSES`` estimated poses and >= ``MIN_OVERLAP_FRACTION``
    of the estimate's span lie inside the ground-truth span; tells a time unit mix-up (ns, us, ms: e.g. a
    TUM file written with nanosecond stamps) from a clock offset (:func:`_time_hint`)."""
    n_in = int(np.count_nonzero((t_est >= t_gt[0] - TIME_TOL_S) & (t_est <= t_gt[-1] + TIME_TOL_S)))
    frac = _overlap_fraction(t_est, t_gt)
    if n_in >= MIN_MATCHED_POSES and frac >= MIN_OVERLAP_FRACTION:
        return
    raise LioError(
        f"only {n_in} of {t_est.shape[0]} estimated poses lie inside the ground truth's time span "
        f"[{t_gt[0]:.3f}, {t_gt[-1]:.3f}] s and {frac:.0%} of the estimate's span [{t_est[0]:.6g}, {t_est[-1]:.6g}] "
        f"overlaps it (need >= {MIN_MATCHED_POSES} poses and >= {MIN_OVERLAP_FRACTION:.0%}){_time_hint(t_est, t_gt)}",
        field="t_est",
    )


#: Span ratios within this factor of 1 (or of 1e3, 1e6, 1e9) count as "the same length" in :func:`_time_hint`.
SPAN_RATIO_TOL = 2.0


def _time_hint(t_est: np.ndarray, t_gt: np.ndarray) -> str:
    """Why an estimate misses the ground truth's span, told by the spans' lengths: about 1e3, 1e6 or 1e9
    times the ground truth's = a unit mix-up ("; ... look like ns ..."); about the same length but not
    overlapping = a clock offset ("; ... offset by about N s ..."); else ""."""
    span_est, span_gt = float(t_est[-1] - t_est[0]), float(t_gt[-1] - t_gt[0])
    if not (span_est > 0 and span_gt > 0):
        return ""
    ratio = span_est / span_gt
    for unit, scale in _TIME_UNITS:
        if 1 / SPAN_RATIO_TOL <= ratio / scale <= SPAN_RATIO_TOL:
            t = t_est / scale
            fits = np.mean((t >= t_gt[0] - 1.0) & (t <= t_gt[-1] + 1.0)) >= MIN_OVERLAP_FRACTION
            how = "they fit" if fits else "the lengths match"
            return (
                f"; the estimate's timestamps look like {unit} (their span, {span_est:.6g}, is {ratio:.3g} times the "
                f"ground truth's {span_gt:.3f} s; divided by {scale:g} {how}): write seconds"
            )
    if 1 / SPAN_RATIO_TOL <= ratio <= SPAN_RATIO_TOL:
        offset = 0.5 * float((t_est[0] + t_est[-1]) - (t_gt[0] + t_gt[-1]))
        return (
            f"; the estimate's times are offset by about {offset:.6g} s from the ground truth's (their spans have "
            f"about the same length, {span_est:.3f} s and {span_gt:.3f} s): write them on the ground truth's clock"
        )
    return ""


def associate(
    t_est: np.ndarray,
    p_est: np.ndarray,
    t_gt: np.ndarray,
    p_gt: np.ndarray,
    opts: MetricOptions = MetricOptions(),
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pair an estimate with ground truth: ``(t, p_est, p_gt)`` on the shared ground-truth timestamps.

    Ground-truth samples outside the estimate's time span (``TIME_TOL_S`` slack) are dropped and the
    estimate is linearly interpolated onto the rest; the overlap must hold >= 2 samples and cover
    >= 50 % of the ground-truth span, and the estimate must overlap it as :func:`check_time_overlap`
    asks (else :class:`LioError`). No alignment beyond the shared start
    pose: the estimate is translated so that its first shared position equals the ground truth's
    (no rotation, no scale, no Umeyama), as the paper's protocol integrates from the true start.
    Positions keep only ``opts.dims`` components.
    """
    t_est = check_time(t_est, "t_est")
    t_gt = check_time(t_gt, "t_gt")
    p_est = _positions(p_est, opts.dims, "p_est", t_est.shape[0])
    p_gt = _positions(p_gt, opts.dims, "p_gt", t_gt.shape[0])
    inside = (t_gt >= t_est[0] - TIME_TOL_S) & (t_gt <= t_est[-1] + TIME_TOL_S)
    n_in = int(np.count_nonzero(inside))
    if n_in < 2:
        raise LioError(
            f"estimate [{t_est[0]:.3f}, {t_est[-1]:.3f}] s overlaps only {n_in} ground-truth samples "
            f"of [{t_gt[0]:.3f}, {t_gt[-1]:.3f}] s{_time_hint(t_est, t_gt)}",
            field="t_est",
        )
    t = t_gt[inside]
    gt_span = float(t_gt[-1] - t_gt[0])
    if t[-1] - t[0] < MIN_OVERLAP_FRACTION * gt_span:
        raise LioError(
            f"estimate covers {t[-1] - t[0]:.3f} s of the {gt_span:.3f} s ground truth (< {MIN_OVERLAP_FRACTION:.0%})",
            field="t_est",
        )
    check_time_overlap(t_est, t_gt)
    gt = p_gt[inside]
    same_times = t.shape == t_est.shape and np.array_equal(t, t_est)
    est = p_est if same_times else interpolate_positions(t, t_est, p_est)
    return t, est + (gt[0] - est[0]), gt


def align_estimate(p_est: np.ndarray, p_gt: np.ndarray, align: str) -> np.ndarray:
    """The associated estimate (N, dims) mapped onto the ground truth by ``align`` (module docstring):
    ``s R p_est + t`` with the least-squares ``R, t`` (and ``s`` for sim3); ``none`` returns it as is."""
    if align == "none":
        return p_est
    if align == "posyaw":
        R, t = posyaw_alignment(p_est, p_gt)
        scale = 1.0
    elif align in ("se3", "sim3"):
        R, t, scale = umeyama_alignment(p_est, p_gt, with_scale=align == "sim3")
    else:
        raise LioError(f"unknown alignment {align!r}; expected one of {', '.join(ALIGNMENTS)}", field="align")
    return scale * p_est @ R.T + t


def score_trajectory(
    t_est: np.ndarray,
    p_est: np.ndarray,
    t_gt: np.ndarray,
    p_gt: np.ndarray,
    opts: MetricOptions = MetricOptions(),
    *,
    short_rte: bool = False,
) -> dict[str, float]:
    """Score an estimate against ground truth: ``{"ate_m", "rte_m", "ale_m", "length_m", "duration_s"}``,
    with ``short_rte`` also ``"rte_5s_m"`` (the RTE over :data:`SHORT_RTE_WINDOW_S`, same association).

    Association and the shared start as :func:`associate`, then ``opts.align`` (:func:`align_estimate`).
    ``length_m`` is the ground truth's path length over the shared span on the length grid
    (horizontal with ``dims=2``), ``duration_s`` that span.
    """
    t, est, gt = associate(t_est, p_est, t_gt, p_gt, opts)
    est = align_estimate(est, gt, opts.align)
    out = {
        "ate_m": ate_m(est, gt, opts),
        "rte_m": rte_m(t, est, gt, opts),
        "ale_m": ale_m(t, est, gt, opts),
        "length_m": path_length_m(t, gt, opts.length_grid_s, dims=opts.dims),
        "duration_s": float(t[-1] - t[0]),
    }
    if short_rte:
        out["rte_5s_m"] = rte_m(t, est, gt, replace(opts, rte_window_s=SHORT_RTE_WINDOW_S))
    return out


def error_samples(
    t_est: np.ndarray,
    p_est: np.ndarray,
    t_gt: np.ndarray,
    p_gt: np.ndarray,
    opts: MetricOptions = MetricOptions(),
) -> dict[str, np.ndarray]:
    """The per-sample errors behind ATE and RTE, for CDF plots (the paper's Fig. 4 a-b).

    ``"ate"``: ``||p_est(t_k) - p_gt(t_k)||`` at every shared ground-truth sample; ``"rte"``: the
    D-window displacement error at every start ``t_k`` (RoNIN's scaled end-to-end drift when the
    span is shorter than D). Both in metres, /sqrt(dims) in RoNIN mode; after ``opts.align``.
    """
    t, est, gt = associate(t_est, p_est, t_gt, p_gt, opts)
    est = align_estimate(est, gt, opts.align)
    e = est - gt
    scale = 1.0 / np.sqrt(opts.dims) if opts.ronin else 1.0
    D = float(opts.rte_window_s)
    n_starts = int(np.searchsorted(t, t[-1] - D + TIME_TOL_S, side="right"))
    if n_starts == 0:
        rel = (e[-1:] - e[:1]) * (D / float(t[-1] - t[0]))
    else:
        rel = interpolate_positions(t[:n_starts] + D, t, e) - e[:n_starts]
    return {"ate": np.linalg.norm(e, axis=1) * scale, "rte": np.linalg.norm(rel, axis=1) * scale}


def length_normalised(
    per_sequence: list[dict], keys: tuple[str, ...] = ("ate_m", "rte_m", "ale_m")
) -> dict[str, float | int]:
    """Length-normalise metrics over a set: ``m_bar = sum_i m_i / sum_j L_j`` (a plain ratio).

    Each entry needs ``length_m`` and every key; ``"ate_m"`` becomes ``"ate_norm"`` etc. Adds
    ``"total_length_m"`` and ``"sequences"``. This is the length-weighted mean of ``m_i / L_i``.
    """
    if not per_sequence:
        raise LioError("no sequences to normalise", field="per_sequence")
    for i, s in enumerate(per_sequence):
        for k in ("length_m", *keys):
            if k not in s:
                raise LioError(f"entry {i} has no {k!r}", field="per_sequence")
    total = float(sum(float(s["length_m"]) for s in per_sequence))
    if not (np.isfinite(total) and total > 0):
        raise LioError(f"total path length is {total:g} m; cannot normalise", field="length_m")
    out: dict[str, float | int] = {}
    for k in keys:
        name = (k[:-2] if k.endswith("_m") else k) + "_norm"
        out[name] = float(sum(float(s[k]) for s in per_sequence)) / total
    out["total_length_m"] = total
    out["sequences"] = len(per_sequence)
    return out


#: Resamples of :func:`bootstrap_interval`.
BOOTSTRAP_RESAMPLES = 2000


def bootstrap_interval(
    per_sequence: list[dict],
    key: str = "ate_m",
    level: float = 0.95,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = 0,
) -> tuple[float, float]:
    """Percentile bootstrap interval of the length-normalised ``key`` over a set of sequences: the sequences
    resampled with replacement ``n_resamples`` times (seeded), each resample's ``sum m_i / sum L_i``, and
    the ``(1 - level) / 2`` and ``(1 + level) / 2`` quantiles. Each entry needs ``length_m`` and ``key``."""
    if not per_sequence:
        raise LioError("no sequences to resample", field="per_sequence")
    if not 0 < level < 1:
        raise LioError(f"must be in (0, 1), got {level}", field="level")
    m = np.array([float(s[key]) for s in per_sequence])
    L = np.array([float(s["length_m"]) for s in per_sequence])
    pick = np.random.default_rng(seed).integers(0, len(m), size=(int(n_resamples), len(m)))
    ratios = m[pick].sum(axis=1) / L[pick].sum(axis=1)
    lo, hi = np.quantile(ratios, [(1 - level) / 2, (1 + level) / 2])
    return float(lo), float(hi)


def armse_2d_yaw_aligned(
    t_est: np.ndarray, p_est: np.ndarray, t_gt: np.ndarray, p_gt: np.ndarray, align_distance_m: float = 0.8
) -> float:
    """PyShoe's yaw-aligned 2-D average RMSE [m] (docs/architecture.md, section Metrics).

    The estimate is associated with the ground truth as in :func:`associate`; both start at the
    origin; ``a`` is the estimate's first sample at least ``align_distance_m`` (horizontally) from the
    start (its farthest sample if none is); the estimate is rotated about z by the angle from its
    ``a``-th horizontal position to the ground truth's; ARMSE = ``mean_k sqrt((e_x^2 + e_y^2) / 2)``.
    """
    if not (np.isfinite(align_distance_m) and align_distance_m > 0):
        raise LioError(f"must be a positive distance, got {align_distance_m}", field="align_distance_m")
    _, est, gt = associate(t_est, p_est, t_gt, p_gt, MetricOptions(dims=2))
    est, gt = est - est[0], gt - gt[0]
    r = np.linalg.norm(est, axis=1)
    far = np.nonzero(r >= align_distance_m)[0]
    a = int(far[0]) if far.size else int(np.argmax(r))
    angle = np.arctan2(gt[a, 1], gt[a, 0]) - np.arctan2(est[a, 1], est[a, 0])
    c, s = np.cos(angle), np.sin(angle)
    e = est @ np.array([[c, -s], [s, c]]).T - gt
    return float(np.mean(np.sqrt(0.5 * np.einsum("ij,ij->i", e, e))))
