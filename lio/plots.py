"""The figures of ``lio filter``, ``lio evaluate``, ``lio ablate`` and ``lio allan`` (matplotlib, headless).

Each function draws data that a computation module returned and writes one PNG atomically
(:func:`lio.outputs.atomic_path`).
"""

from __future__ import annotations

from collections.abc import Collection
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from lio.outputs import atomic_path

if TYPE_CHECKING:  # pragma: no cover
    from lio.allan import AllanResult
    from lio.data.sequence import Sequence
    from lio.trajectory import Trajectory


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


#: matplotlib's warning for a character its font lacks (a sequence named in CJK or with emoji): the figure is
#: still written, with a box for the glyph; one warning per character would bury the command's output.
_MISSING_GLYPH = r"Glyph \d+ .* missing from font"


def _tight(fig: Any) -> None:
    """``fig.tight_layout()`` (it draws the text too) without the missing-glyph warnings."""
    import warnings

    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message=_MISSING_GLYPH, category=UserWarning)
        fig.tight_layout()


def _save(fig: Any, path: Path, **kwargs: Any) -> Path:
    import warnings

    path = Path(path)
    with warnings.catch_warnings(), atomic_path(path) as tmp:
        warnings.filterwarnings("ignore", message=_MISSING_GLYPH, category=UserWarning)
        fig.savefig(tmp, dpi=110, **kwargs)
    _pyplot().close(fig)
    return path


def plot_trajectories(path: Path, seq: Sequence, trajectories: dict[str, Trajectory]) -> Path:
    """``trajectory.png``: top view and height over time, ground truth and every estimate."""
    plt = _pyplot()
    fig, (ax, az) = plt.subplots(1, 2, figsize=(12, 5), gridspec_kw={"width_ratios": [1.2, 1]})
    if seq.gt is not None:
        ax.plot(seq.gt.p_w_m[:, 0], seq.gt.p_w_m[:, 1], "k-", lw=1.8, label="ground truth")
        az.plot(seq.gt.t_s - seq.imu.t_s[0], seq.gt.p_w_m[:, 2], "k-", lw=1.8, label="ground truth")
    for name, traj in trajectories.items():
        p = traj.p_w_m
        ax.plot(p[:, 0], p[:, 1], "-", lw=1.1, label=name)
        az.plot(traj.t_s - seq.imu.t_s[0], p[:, 2], "-", lw=1.1, label=name)
    ax.set(xlabel="x [m]", ylabel="y [m]", title=f"{seq.name}: top view")
    ax.axis("equal")
    az.set(xlabel="t [s]", ylabel="z [m]", title="height")
    for a in (ax, az):
        a.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="best")
    _tight(fig)
    return _save(fig, path)


def cdf_plot(path: Path, errors: dict[str, list[np.ndarray]], what: str) -> Path:
    """Empirical CDF of per-sample errors [m] per method (the IONext paper's Fig. 4 a-b); ``errors``:
    method -> the per-sequence error arrays, pooled."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(5.5, 4.2))
    for name, parts in errors.items():
        e = np.sort(np.concatenate(parts))
        ax.plot(e, np.arange(1, e.size + 1) / e.size, lw=1.5, label=name)
    ax.set(xlabel=f"{what} [m]", ylabel="cumulative probability", title=f"CDF of {what}", ylim=(0, 1.01))
    ax.set_xlim(left=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    _tight(fig)
    return _save(fig, path)


def radar_chart(path: Path, axes: list[str], series: dict[tuple[str, str], list[float]], title: str) -> Path:
    """One radar chart: an axis per entry of ``axes`` (x100, scaled by its largest value), a polygon per
    ``(model, method)`` series (colour = model, line style = method)."""
    plt = _pyplot()
    v = np.array(list(series.values()), dtype=float) * 100.0  # (S, A), x100
    finite = np.where(np.isfinite(v), v, np.nan)
    top = np.nanmax(finite, axis=0) if np.isfinite(finite).any() else np.ones(v.shape[1])
    top = np.where(np.isfinite(top) & (top > 0), top, 1.0)
    scaled = np.where(np.isfinite(v), v, top) / top  # a non-finite value is drawn at the axis maximum
    angles = np.linspace(0.0, 2 * np.pi, len(axes), endpoint=False)
    closed = np.append(angles, angles[:1])
    models = list(dict.fromkeys(k[0] for k in series))
    methods = list(dict.fromkeys(k[1] for k in series))
    colours = plt.get_cmap("tab10" if len(models) <= 10 else "tab20")
    styles = ["-", "--", ":", "-."]
    fig = plt.figure(figsize=(6.4, 6.0))
    ax = fig.add_subplot(projection="polar")
    ax.set_theta_offset(np.pi / 2)  # first axis up, clockwise
    ax.set_theta_direction(-1)
    for (model, method), row in zip(series, scaled, strict=True):
        c = colours(models.index(model) % colours.N)
        ls = styles[methods.index(method) % len(styles)]
        ax.plot(closed, np.append(row, row[:1]), ls, color=c, lw=1.6, label=f"{model} / {method}")
        ax.fill(closed, np.append(row, row[:1]), color=c, alpha=0.06)
    ax.set_xticks(angles)
    ax.set_xticklabels([f"{a}\n(max {t:.2f})" for a, t in zip(axes, top, strict=True)], fontsize=9)
    ax.set_ylim(0, 1.05)
    ax.set_yticks([0.25, 0.5, 0.75, 1.0])
    ax.set_yticklabels([])
    ax.set_title(title, fontsize=10, pad=18)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    _tight(fig)
    return _save(fig, path, bbox_inches="tight")


def allan_plot(path: Path, result: AllanResult) -> Path:
    """``allan.png``: log-log Allan deviation of the six axes (gyro left, accelerometer right) with the
    fitted lines ``N / sqrt(tau)`` (dashed), ``K sqrt(tau / 3)`` (dotted) and the floor ``0.664 B``."""
    from lio.allan import AXES, FLICKER_FACTOR

    plt = _pyplot()
    fig, axs = plt.subplots(1, 2, figsize=(12, 5))
    tau = result.taus_s
    colours = ("tab:red", "tab:green", "tab:blue")
    for i, (name, fit) in enumerate(zip(AXES, result.fits, strict=True)):
        ax, c = axs[i // 3], colours[i % 3]
        ax.loglog(tau, result.adev[:, i], "-", color=c, lw=1.6, label=name)
        ax.loglog(tau, fit.white_noise_density / np.sqrt(tau), "--", color=c, lw=0.9)
        ax.loglog(tau, fit.random_walk * np.sqrt(tau / 3.0), ":", color=c, lw=1.1)
        ax.axhline(FLICKER_FACTOR * fit.bias_instability, color=c, lw=0.6, alpha=0.5)
    for ax, unit in zip(axs, ("rad/s", "m/s$^2$"), strict=True):
        sensor = result.adev[:, :3] if unit == "rad/s" else result.adev[:, 3:]
        lo, hi = np.nanmin(sensor) / 3, np.nanmax(sensor) * 3
        ax.set(xlabel="tau [s]", ylabel=f"Allan deviation [{unit}]", ylim=(lo, hi))
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8, title="-- N/sqrt(tau)  .. K sqrt(tau/3)", title_fontsize=7)
    fig.suptitle(f"{result.name}: {result.duration_s / 60:.1f} min at {result.imu_rate_hz:g} Hz")
    _tight(fig)
    return _save(fig, path)


def tuning_plot(
    path: Path,
    numbers: list[int],
    values: list[float],
    params: dict[str, list[Any]],
    *,
    log_scale: Collection[str] = (),
    title: str = "",
) -> Path:
    """``tuning.png`` of ``lio tune``: the objective per trial with the running best, then a panel per
    parameter (its value against the objective; log axes for ``log_scale`` parameters)."""
    plt = _pyplot()
    n = 1 + len(params)
    cols = min(3, n)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(4.6 * cols, 3.6 * rows), squeeze=False)
    v = np.asarray(values, dtype=float)
    wide = v.size and np.nanmin(v) > 0 and np.nanmax(v) / np.nanmin(v) > 20  # penalties: log objective axis
    ax = axes[0, 0]
    ax.plot(numbers, v, "o", ms=4, alpha=0.7, label="trial")
    ax.step(numbers, np.minimum.accumulate(v) if v.size else v, where="post", color="k", lw=1.4, label="best so far")
    ax.set(xlabel="trial", ylabel="objective", title="objective per trial", yscale="log" if wide else "linear")
    ax.legend(fontsize=8)
    for k, (name, xs) in enumerate(params.items(), start=1):
        ax = axes[k // cols, k % cols]
        pos: list[Any] = list(xs)
        if all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs):
            ax.set_xscale("log" if name in log_scale else "linear")
        else:  # categorical labels
            labels = sorted({str(x) for x in xs})
            pos = [labels.index(str(x)) for x in xs]
            ax.set_xticks(range(len(labels)), labels)
        ax.plot(pos, v, "o", ms=4, alpha=0.7)
        if v.size:
            best = int(np.nanargmin(v))
            ax.plot([pos[best]], [v[best]], "r*", ms=11)
        ax.set(xlabel=name, ylabel="objective", yscale="log" if wide else "linear")
    for k in range(n, rows * cols):
        axes[k // cols, k % cols].axis("off")
    for a in axes.flat:
        a.grid(alpha=0.3)
    if title:
        fig.suptitle(title, fontsize=10)
    _tight(fig)
    return _save(fig, path)
