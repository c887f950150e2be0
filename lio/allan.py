"""Allan deviation of a static IMU recording and the noise model it implies (``lio allan``).

Per axis (gyro x y z [rad/s], accelerometer x y z [m/s^2]) the overlapping Allan deviation
``sigma(tau)`` (allantools ``oadev``, about 20 values of ``tau`` per decade from one sample to a ninth
of the record) is fitted with the three independent terms of IEEE Std 952::

    sigma^2(tau) = N^2 / tau  +  (0.664 B)^2  +  K^2 tau / 3

by non-negative least squares on ``sigma^2`` relative to the measured one, each ``tau`` weighted by
``sqrt(clusters)`` (a long ``tau`` has few independent clusters). Reported per axis:

* ``N`` white-noise density (rad/s/sqrt(Hz), m/s^2/sqrt(Hz)): the slope -1/2 line ``N / sqrt(tau)``,
  read at ``tau = 1 s``;
* ``B`` bias instability: the flat minimum of ``sigma`` divided by 0.664 (``sqrt(2 ln 2 / pi)``);
* ``K`` rate random walk (rad/s^2/sqrt(Hz), m/s^3/sqrt(Hz)): the slope +1/2 line ``K sqrt(tau / 3)``,
  read at ``tau = 3 s``. When the record is too short to show it (the fit gives 0) ``K`` is the upper
  bound ``min_tau sigma(tau) sqrt(3 / tau)`` and ``random_walk_bound_only`` says so.

The filter's model (:class:`AllanResult.noise`) takes per sensor the RMS over its three axes. Input:
a static recording (the body at rest; constant biases and gravity do not matter).
"""

from __future__ import annotations

import copy
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from lio.data.sequence import IMU_NOISE_KEYS
from lio.errors import LioError
from lio.outputs import atomic_path

__all__ = [
    "AXES",
    "MIN_TAU_S",
    "MAX_ACC_NORM_SPREAD_M_S2",
    "AxisFit",
    "AllanResult",
    "allan_fit",
    "fit_axis",
    "write_allan_files",
]

AXES = ("gyro_x", "gyro_y", "gyro_z", "acc_x", "acc_y", "acc_z")
#: The record must give the Allan deviation at least up to this tau [s] (with >= 9 clusters).
MIN_TAU_S = 10.0
#: Static: the 1 s means of the accelerometer norm stay within this band [m/s^2] (a tilt of the body
#: does not change the norm; a motion does).
MAX_ACC_NORM_SPREAD_M_S2 = 0.1
#: sigma at the flat part of the curve = 0.664 B (bias instability, IEEE Std 952).
FLICKER_FACTOR = math.sqrt(2.0 * math.log(2.0) / math.pi)


@dataclass(frozen=True)
class AxisFit:
    """One axis: white-noise density ``N``, bias instability ``B``, rate random walk ``K`` (SI units)."""

    white_noise_density: float
    bias_instability: float
    random_walk: float
    random_walk_bound_only: bool
    tau_at_minimum_s: float


@dataclass(frozen=True)
class AllanResult:
    """The curves (``adev[:, i]`` for ``AXES[i]`` at ``taus_s``) and the fits of every axis."""

    name: str
    imu_rate_hz: float
    duration_s: float
    taus_s: np.ndarray  # (T,)
    adev: np.ndarray  # (T, 6)
    fits: tuple[AxisFit, ...]  # 6, in AXES order

    def noise(self) -> dict[str, float]:
        """The four ``imu_noise`` densities: per sensor the RMS over its three axes."""

        def rms(axes: range, attr: str) -> float:
            return float(np.sqrt(np.mean([getattr(self.fits[i], attr) ** 2 for i in axes])))

        g, a = range(0, 3), range(3, 6)
        values = (
            rms(g, "white_noise_density"),
            rms(a, "white_noise_density"),
            rms(g, "random_walk"),
            rms(a, "random_walk"),
        )
        return dict(zip(IMU_NOISE_KEYS, values, strict=True))

    def bias_instability(self) -> dict[str, float]:
        """Per sensor the RMS over its three axes of ``B`` [rad/s], [m/s^2]."""
        return {
            "gyro_bias_instability_rad_s": float(np.sqrt(np.mean([f.bias_instability**2 for f in self.fits[:3]]))),
            "acc_bias_instability_m_s2": float(np.sqrt(np.mean([f.bias_instability**2 for f in self.fits[3:]]))),
        }


def _taus(n: int, rate_hz: float, per_decade: int = 20) -> np.ndarray:
    m_max = max(n // 9, 1)
    m = np.unique(np.round(np.logspace(0, np.log10(m_max), int(per_decade * np.log10(max(m_max, 10))) + 1)))
    return m.astype(int) / float(rate_hz)


def fit_axis(taus_s: np.ndarray, adev: np.ndarray, n_samples: int, rate_hz: float) -> AxisFit:
    """The fits of one axis (module docstring) from its Allan deviation ``adev`` at ``taus_s``."""
    from scipy.optimize import nnls

    avar = adev**2
    clusters = np.maximum(n_samples / (taus_s * rate_hz) - 1.0, 1.0)
    w = np.sqrt(clusters) / avar
    A = np.stack([1.0 / taus_s, np.ones_like(taus_s), taus_s / 3.0], axis=1) * w[:, None]
    (n2, _, k2), _ = nnls(A, avar * w)
    i_min = int(np.argmin(adev))
    k_bound = float(np.min(adev * np.sqrt(3.0 / taus_s)))
    bound_only = k2 <= 0.0
    return AxisFit(
        white_noise_density=math.sqrt(n2) if n2 > 0 else float(np.min(adev * np.sqrt(taus_s))),
        bias_instability=float(adev[i_min] / FLICKER_FACTOR),
        random_walk=k_bound if bound_only else min(math.sqrt(k2), k_bound),
        random_walk_bound_only=bool(bound_only),
        tau_at_minimum_s=float(taus_s[i_min]),
    )


def _check_static(t_s: np.ndarray, acc_m_s2: np.ndarray, rate_hz: float, name: str) -> None:
    """:class:`LioError` unless the record is long enough and static (module constants)."""
    duration = float(t_s[-1] - t_s[0])
    if duration < 9.0 * MIN_TAU_S:
        raise LioError(
            f"{duration:.1f} s is too short for the Allan deviation at tau = {MIN_TAU_S:g} s "
            f"(needs {9 * MIN_TAU_S:g} s of static data)",
            path=name,
            field="imu/t",
        )
    block = max(1, int(round(rate_hz)))
    nb = acc_m_s2.shape[0] // block
    norms = np.linalg.norm(acc_m_s2[: nb * block], axis=1).reshape(nb, block).mean(axis=1)
    spread = float(np.ptp(norms))
    if spread > MAX_ACC_NORM_SPREAD_M_S2:
        raise LioError(
            f"not static: the 1 s means of the accelerometer norm vary by {spread:.3g} m/s^2 "
            f"(more than {MAX_ACC_NORM_SPREAD_M_S2:g})",
            path=name,
            field="imu/acc",
        )


def allan_fit(
    t_s: np.ndarray, gyro_rad_s: np.ndarray, acc_m_s2: np.ndarray, imu_rate_hz: float, name: str = ""
) -> AllanResult:
    """Allan deviation and fits of a static recording on a uniform grid (``(N,)``, ``(N, 3)``, ``(N, 3)``)."""
    import allantools

    rate = float(imu_rate_hz)
    _check_static(np.asarray(t_s, float), np.asarray(acc_m_s2, float), rate, name)
    x = np.concatenate([np.asarray(gyro_rad_s, float), np.asarray(acc_m_s2, float)], axis=1)
    taus_req = _taus(x.shape[0], rate)
    curves = []
    for i in range(6):
        taus, adev, _, _ = allantools.oadev(x[:, i], rate=rate, data_type="freq", taus=taus_req)
        curves.append(np.asarray(adev, float))
    taus = np.asarray(taus, float)
    adev_all = np.stack(curves, axis=1)
    fits = tuple(fit_axis(taus, adev_all[:, i], x.shape[0], rate) for i in range(6))
    return AllanResult(name, rate, float(t_s[-1] - t_s[0]), taus, adev_all, fits)


def write_allan_files(result: AllanResult, out_dir: Path) -> tuple[Path, Path]:
    """``allan.yaml`` (sections ``ekf:`` and ``smoother:`` with ``imu: {noise: {...}}``, for
    ``lio filter --config``) and ``allan.json`` (curves, per-axis fits, the model) in ``out_dir``."""
    import yaml

    noise = result.noise()
    section = {"imu": {"noise": {k: float(f"{v:.4g}") for k, v in noise.items()}}}
    header = (
        f"# lio allan {result.name}: {result.duration_s:.0f} s static at {result.imu_rate_hz:g} Hz; "
        "white-noise densities and rate random walks (RMS over the axes) of the Allan deviation.\n"
        "# Filters commonly inflate these x2 to x10 for unmodelled errors (imu: noise_scale).\n"
    )
    yaml_path, json_path = Path(out_dir) / "allan.yaml", Path(out_dir) / "allan.json"
    with atomic_path(yaml_path) as tmp:
        tmp.write_text(header + yaml.safe_dump({"ekf": section, "smoother": copy.deepcopy(section)}, sort_keys=False))
    doc = {
        "sequence": result.name,
        "imu_rate_hz": result.imu_rate_hz,
        "duration_s": result.duration_s,
        "imu_noise": noise,
        **result.bias_instability(),
        "axes": {
            name: {**asdict(fit), "adev": result.adev[:, i].tolist()}
            for i, (name, fit) in enumerate(zip(AXES, result.fits, strict=True))
        },
        "taus_s": result.taus_s.tolist(),
    }
    with atomic_path(json_path) as tmp:
        tmp.write_text(json.dumps(doc, indent=1))
    return yaml_path, json_path
