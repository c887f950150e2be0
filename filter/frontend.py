"""The inertial front end shared by the EKF and the smoother: one IMU stream, one initial state.

IMU stream (:func:`prepare_imu`)
--------------------------------
The recording is put on its rate grid ``t_k = t_0 + k / imu_rate_hz``. A grid sample is *bad* when it
is missing from the time stamps, non-finite, beyond any sensor's range (:data:`MAX_GYRO_RAD_S`,
:data:`MAX_ACC_M_S2`: a corrupt value), or inside one of the canonical ``imu_gaps_s`` intervals
(written by converters that resampled across a gap). Runs of at most ``max_interp_samples`` bad
samples are linearly interpolated (counted); longer runs, and bad runs at either end, are *gaps*: no
estimator integrates invented IMU across them (the EKF bridges them with a constant-velocity model,
the smoother with an inflated IMU factor or a broken chain). The step integrals of the gyro
(:func:`filter.strapdown.gyro_step_integrals`: the cubic rule, trapezoid next to gaps) are computed
once here; every attitude integration in lio uses them.

A gyro whose range is exceeded reads its full-scale value while the true rate is higher (a foot's
swing: 500 deg/s and more). :func:`gyro_saturation` finds those samples (``imu.gyro_range_rad_s``, or
``auto``: plateaus at an axis' maximum) and the estimators widen the attitude noise of every step that
touches one by :data:`SATURATION_SIGMA_RAD_S` (a rate error of that size: variance ``sigma^2 dt^2``).

Initial state (:func:`initial_state`)
-------------------------------------
``gt``: the first ground-truth pose at the first grid sample inside the ground truth, velocity from
``gt/v`` or the slope of a quadratic fitted to ``gt/p`` over +-50 ms, the gyro bias from a rest
starting there (as ``static``) when there is one; ``static``: accelerometer levelling over the
detected initial rest (:mod:`filter.rest`), zero velocity, the gyro bias from the rest mean, yaw 0, and
the levelling error's correlation with the accelerometer bias in the prior; ``device``: as static with
the device's yaw (and, without a rest, its whole attitude). The result is one :class:`InitialState`:
the nominal state and its 15x15 covariance in additive errors ``[dtheta, dv, dp, db_g, db_a]``
(rotation error global: ``R = Exp(dtheta) R_hat``). The EKF starts from it; the smoother turns it into
its prior factors.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal, Protocol

import numpy as np

from filter.noise import AUTO_FALLBACK_PRESET, IMU_NOISE_PRESETS, ImuNoise
from filter.rest import RestDetection, initial_attitude, initial_rest_samples
from filter.strapdown import gyro_step_integrals
from lio import GRAVITY_M_S2
from lio.config import NonNegativeInt, PositiveFloat, Vector3, lio_config
from lio.data.sequence import IMU_NOISE_KEYS, Sequence, imu_noise_of
from lio.errors import LioError
from lio.geometry import Rotation, interpolate_positions, interpolate_rotations

__all__ = [
    "ImuConfig",
    "InitConfig",
    "ImuInitSections",
    "ImuStream",
    "mask_runs",
    "gyro_saturation",
    "InitialState",
    "INIT_METHODS",
    "prepare_imu",
    "initial_state",
    "parse_imu_gaps",
]

_DEG = math.pi / 180.0
INIT_METHODS = ("gt", "static", "device")

#: Rate uncertainty [rad/s] of a saturated gyro sample: the true rate exceeds the reading by an unknown
#: amount (a foot's swing: several rad/s past a 500 deg/s range).
SATURATION_SIGMA_RAD_S = 5.0
#: The EKF's velocity sigma [m/s] at a detected initial rest (``static`` / ``device`` init): still to the
#: detector's noise (the smoother's constant is looser).
STATIC_SIGMA_V_M_S = 0.01
#: Velocity sigma [m/s] of ``static`` / ``device`` without a detected rest (v = 0 assumed): a walking speed.
NO_REST_SIGMA_V_M_S = 1.0
#: Roll / pitch sigma [rad] without a detected rest: levelled on a moving accelerometer, 5 deg.
NO_REST_SIGMA_TILT_RAD = 5.0 * _DEG


@lio_config
class ImuConfig:
    """The sensor as both estimators see it (YAML section ``imu`` of ``ekf`` and ``smoother``)."""

    noise: str | ImuNoise = "auto"
    """``"auto"``: the sequence's ``imu_noise`` attribute (the sensor's model, written by the converter
    or the simulator) when it has one, else the :data:`AUTO_FALLBACK_PRESET` preset; or a preset of
    :data:`filter.noise.IMU_NOISE_PRESETS`; or explicit densities. Resolved by :func:`prepare_imu`."""
    noise_scale: PositiveFloat = 1.0
    """Multiplies the four densities."""
    gravity_m_s2: PositiveFloat = GRAVITY_M_S2
    max_interp_samples: NonNegativeInt = 4
    """Runs of at most this many bad samples are interpolated; longer runs are gaps."""
    gyro_range_rad_s: Literal["auto", "none"] | PositiveFloat = "auto"
    """The gyro's full-scale range: a sample with an axis at or above 99.5 % of it is saturated.
    ``auto``: detected (:func:`gyro_saturation`); ``none``: never saturated."""

    def __post_init__(self) -> None:
        if isinstance(self.noise, str) and self.noise != "auto" and self.noise not in IMU_NOISE_PRESETS:
            raise LioError(
                f"unknown preset {self.noise!r}; choose auto or one of: {', '.join(IMU_NOISE_PRESETS)}",
                field="noise",  # relative to the config at its key (``ekf.imu``, ``smoother.imu``)
            )

    @property
    def densities(self) -> ImuNoise:
        """The configured densities scaled by ``noise_scale``, without a sequence (``auto``: the fallback
        preset); the estimators use :attr:`ImuStream.noise` (:meth:`resolve_noise`)."""
        n = self.noise if isinstance(self.noise, ImuNoise) else IMU_NOISE_PRESETS[_preset_name(self.noise)]
        return n.scaled(float(self.noise_scale))

    def resolve_noise(self, seq: Sequence) -> tuple[ImuNoise, str]:
        """The densities for ``seq`` (scaled by ``noise_scale``) and where they came from."""
        attr = imu_noise_of(seq) if self.noise == "auto" else None
        if isinstance(self.noise, ImuNoise):
            n, src = self.noise, "densities in the config"
        elif attr is not None:
            n = ImuNoise(**{k: attr[k] for k in IMU_NOISE_KEYS})
            src = f"sequence attribute imu_noise ({attr['source'] or 'no source given'})"
        else:
            name = _preset_name(self.noise)
            n, src = IMU_NOISE_PRESETS[name], f"preset {name!r}"
            if self.noise == "auto":
                src += " (auto: the sequence has no imu_noise attribute)"
        s = float(self.noise_scale)
        return n.scaled(s), src if s == 1.0 else f"{src} x noise_scale {s:g}"


def _preset_name(noise: str) -> str:
    return AUTO_FALLBACK_PRESET if noise == "auto" else noise


@lio_config
class InitConfig:
    """Initial state and its prior (YAML section ``init`` of ``ekf`` and ``smoother``). SI units."""

    b_g_rad_s: Vector3 = (0.0, 0.0, 0.0)
    b_a_m_s2: Vector3 = (0.0, 0.0, 0.0)
    sigma_roll_pitch_rad: PositiveFloat = 1.0 * _DEG
    sigma_yaw_rad: PositiveFloat = 0.1 * _DEG
    sigma_v_m_s: PositiveFloat = 0.1
    sigma_p_m: PositiveFloat = 1e-3
    sigma_b_g_rad_s: PositiveFloat = 5e-3
    """Prior on the gyro bias (phone turn-on bias after OS calibration: a few 0.1 deg/s)."""
    sigma_b_a_m_s2: PositiveFloat = 0.1
    """Prior on the accelerometer bias (phone: a few mg to 10 mg)."""
    bias_from_rest: bool = True
    """Initialise b_g with the mean gyro over the rest (earth rate, 7e-5 rad/s, is ignored)."""
    static_sigma_v_m_s: ClassVar[float] = STATIC_SIGMA_V_M_S
    """Velocity sigma of ``static`` / ``device`` after a detected rest (not a setting: each estimator's
    constant)."""

    def rest_detection(self, gravity_m_s2: float) -> RestDetection:
        """The initial-rest detection (:class:`filter.rest.RestDetection`, its documented defaults). Without
        a rest, ``static`` levels on the first ``RestDetection.min_s``."""
        return RestDetection(gravity_m_s2=gravity_m_s2)


class _HasImuInit(Protocol):
    @property
    def imu(self) -> ImuConfig: ...

    @property
    def init(self) -> InitConfig: ...


class ImuInitSections:
    """What an estimator's settings derive from their shared sections ``imu`` and ``init`` (a base of
    :class:`filter.ekf.EkfConfig` and :class:`filter.smoother.SmootherConfig`)."""

    @property
    def rest_detection(self: _HasImuInit) -> RestDetection:
        """The initial-rest detection at the configured gravity (:meth:`InitConfig.rest_detection`)."""
        return self.init.rest_detection(self.imu.gravity_m_s2)

    @property
    def noise(self: _HasImuInit) -> ImuNoise:
        """The configured densities (scaled) without a sequence; a run uses ``prepare_imu(...).noise``."""
        return self.imu.densities


@dataclass
class ImuStream:
    """The IMU on its rate grid (see the module docstring)."""

    t_s: np.ndarray  # (N,) grid times
    gyro_rad_s: np.ndarray  # (N, 3), bad samples interpolated
    acc_m_s2: np.ndarray  # (N, 3)
    omega_int: np.ndarray  # (N-1, 3) gyro step integrals
    gap: np.ndarray  # (N,) bool: sample inside a gap (not usable)
    gap_cum: np.ndarray  # (N+1,) prefix count of gap samples
    grid_index: np.ndarray  # (len(seq.imu.t_s),) grid index of every given sample
    imu_rate_hz: float
    counters: dict[str, int]
    noise: ImuNoise  # the densities the estimators use (ImuConfig.resolve_noise)
    noise_source: str  # where they came from
    gyro_var_extra_rad2: np.ndarray | None = None  # (N-1,) added attitude variance per step (saturation)

    @property
    def dt_s(self) -> float:
        return 1.0 / self.imu_rate_hz

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def gap_samples(self, k0: np.ndarray | int, k1: np.ndarray | int) -> np.ndarray:
        """Number of gap samples in ``k0 .. k1`` inclusive (vectorised)."""
        return self.gap_cum[np.asarray(k1) + 1] - self.gap_cum[np.asarray(k0)]


def parse_imu_gaps(attrs: dict | None) -> list[tuple[float, float]]:
    """The canonical ``imu_gaps_s`` attribute as ``[(t_start_s, t_end_s), ...]`` (malformed items dropped)."""
    g = attrs.get("imu_gaps_s") if attrs else None
    if g is None:
        return []
    if isinstance(g, (str, bytes)):
        try:
            g = json.loads(g)
        except ValueError:
            return []
    out = []
    for item in g:
        try:
            out.append((float(item[0]), float(item[1])))
        except (TypeError, ValueError, IndexError):
            continue
    return out


def _to_grid(seq: Sequence) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, float]:
    """Grid times, gyro and acc on the grid (NaN where no sample), and each sample's grid index."""
    rate = float(seq.imu_rate_hz)
    if not (math.isfinite(rate) and rate > 0):
        raise LioError(f"imu_rate_hz must be positive, got {seq.imu_rate_hz}", path=seq.name, field="imu_rate_hz")
    t = np.asarray(seq.imu.t_s, dtype=float)
    if t.ndim != 1 or t.shape[0] < 2 or not np.all(np.isfinite(t)):
        raise LioError("needs at least 2 finite timestamps", path=seq.name, field="imu/t")
    idx = np.rint((t - t[0]) * rate).astype(np.int64)
    if np.any(np.diff(idx) <= 0):
        i = int(np.argmax(np.diff(idx) <= 0))
        raise LioError(
            f"timestamps not increasing on the {rate:g} Hz grid at row {i + 1}", path=seq.name, field="imu/t"
        )
    n = int(idx[-1]) + 1
    gyro = np.full((n, 3), np.nan)
    acc = np.full((n, 3), np.nan)
    gyro[idx] = np.asarray(seq.imu.gyro_rad_s, dtype=float)
    acc[idx] = np.asarray(seq.imu.acc_m_s2, dtype=float)
    return t[0] + np.arange(n) / rate, gyro, acc, idx, rate


def mask_runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end (exclusive) indices of the runs of ``True`` in a boolean ``mask``."""
    d = np.diff(np.concatenate([[0], np.asarray(mask).astype(np.int8), [0]]))
    return np.nonzero(d == 1)[0], np.nonzero(d == -1)[0]


def _split_bad_runs(bad: np.ndarray, max_interp: int) -> tuple[np.ndarray, int, int]:
    """Gap mask from the bad-sample mask: interior runs of <= ``max_interp`` samples are not gaps.
    Returns ``(gap, n_interpolated, n_gaps)``."""
    n = bad.shape[0]
    gap = np.zeros(n, dtype=bool)
    n_interp = n_gaps = 0
    for s0, e0 in zip(*mask_runs(bad), strict=True):
        if e0 - s0 <= max_interp and s0 > 0 and e0 < n:
            n_interp += int(e0 - s0)
        else:
            gap[s0:e0] = True
            n_gaps += 1
    return gap, n_interp, n_gaps


#: Readings beyond any inertial sensor's range (MEMS gyros reach +-4000 deg/s = 70 rad/s, accelerometers
#: for navigation +-32 g; impact sensors more) are corrupt samples: bad, like a non-finite one.
MAX_GYRO_RAD_S = 200.0
MAX_ACC_M_S2 = 5000.0

#: The smallest full-scale range of MEMS gyros (+-125 deg/s): lower plateaus are not clipping.
MIN_GYRO_RANGE_RAD_S = 125.0 * _DEG


def gyro_saturation(gyro_rad_s: np.ndarray, range_rad_s: str | float) -> tuple[np.ndarray, np.ndarray]:
    """Saturated samples (N,) of ``gyro_rad_s`` (N, 3) and the per-axis clip level (3,), ``inf`` on an
    axis found unclipped.

    ``auto``: an axis is clipped when its maximum magnitude ``m`` is held to within 1.5 % for at least 4
    samples, entered and left steeply (the samples two before and two after average below 96 % of
    ``m``), at least 3 times, and ``m`` is at least :data:`MIN_GYRO_RANGE_RAD_S` (a constant-rate turn is
    a plateau too); its level is ``0.985 m``. A smooth peak enters and leaves its top 1.5 %
    gradually (97-98 % two samples out at 200 Hz). A given range clips every axis at 99.5 % of it."""
    g = np.abs(np.asarray(gyro_rad_s, dtype=float))
    level = np.full(3, np.inf)
    n = g.shape[0]
    if range_rad_s == "auto" and n:
        for c in range(3):
            m = float(np.nanmax(g[:, c]))
            s0, e0 = mask_runs(g[:, c] >= 0.985 * m)
            ok = (e0 - s0 >= 4) & (s0 >= 2) & (e0 + 1 < n)
            s0, e0 = s0[ok], e0[ok]
            steep = 0.5 * (g[s0 - 2, c] + g[e0 + 1, c]) < 0.96 * m
            if m >= MIN_GYRO_RANGE_RAD_S and np.count_nonzero(steep) >= 3:
                level[c] = 0.985 * m
    elif range_rad_s != "none" and not isinstance(range_rad_s, str):
        level[:] = 0.995 * float(range_rad_s)
    return np.any(g >= level, axis=1), level


def _saturation_variance(sat: np.ndarray, dt_s: float) -> np.ndarray | None:
    """Per-step attitude variance (N-1,): ``(SATURATION_SIGMA_RAD_S dt)^2`` for a step with a saturated end
    sample."""
    if not sat.any():
        return None
    step = sat[:-1] | sat[1:]
    return np.where(step, (SATURATION_SIGMA_RAD_S * dt_s) ** 2, 0.0)


def prepare_imu(seq: Sequence, cfg: ImuConfig = ImuConfig()) -> ImuStream:
    """The sequence's IMU on its rate grid with bad samples interpolated or marked as gaps, and its
    noise densities (:meth:`ImuConfig.resolve_noise`)."""
    noise, noise_source = cfg.resolve_noise(seq)
    tg, gyro, acc, idx, rate = _to_grid(seq)
    n = tg.shape[0]
    given_bad = ~(np.isfinite(gyro[idx]).all(axis=1) & np.isfinite(acc[idx]).all(axis=1))
    bad = ~(np.isfinite(gyro).all(axis=1) & np.isfinite(acc).all(axis=1))
    with np.errstate(invalid="ignore"):
        implausible = ~bad & ((np.abs(gyro) > MAX_GYRO_RAD_S).any(axis=1) | (np.abs(acc) > MAX_ACC_M_S2).any(axis=1))
    bad |= implausible
    n_flagged = 0
    for a, b in parse_imu_gaps(seq.attrs):
        inside = (tg > a + 1e-9) & (tg < b - 1e-9)
        n_flagged += int(np.count_nonzero(inside & ~bad))
        bad |= inside
    good = ~bad
    if np.count_nonzero(good) < 2:
        raise LioError("fewer than 2 finite IMU samples", path=seq.name, field="imu")
    gap, n_interp, n_gaps = _split_bad_runs(bad, int(cfg.max_interp_samples))
    if bad.any():
        gi, bi = np.nonzero(good)[0], np.nonzero(bad)[0]
        for arr in (gyro, acc):
            for c in range(3):
                arr[bi, c] = np.interp(bi, gi, arr[gi, c])
    cubic_ok = None
    if gap.any():  # a step may use the cubic only if samples k-1 .. k+2 are all outside gaps
        gpad = np.concatenate([[True], gap, [True, True]])
        cubic_ok = ~(gpad[0 : n - 1] | gpad[1:n] | gpad[2 : n + 1] | gpad[3 : n + 2])
    saturated, _ = gyro_saturation(gyro, cfg.gyro_range_rad_s)
    counters = {
        "imu_samples": n,
        "imu_gyro_saturated": int(np.count_nonzero(saturated)),
        "imu_nonfinite": int(np.count_nonzero(given_bad)),
        "imu_implausible": int(np.count_nonzero(implausible)),
        "imu_missing": n - idx.shape[0],
        "imu_flagged_gap": n_flagged,
        "imu_interpolated": n_interp,
        "imu_gap_samples": int(np.count_nonzero(gap)),
        "imu_gaps": n_gaps,
        "imu_noise_from_sequence": int(noise_source.startswith("sequence attribute")),
    }
    return ImuStream(
        tg,
        gyro,
        acc,
        gyro_step_integrals(gyro, 1.0 / rate, cubic_ok),
        gap,
        np.concatenate([[0], np.cumsum(gap)]),
        idx,
        rate,
        counters,
        noise,
        noise_source,
        _saturation_variance(saturated, 1.0 / rate),
    )


@dataclass
class InitialState:
    """Nominal state at grid sample ``k0`` (time ``t_s``) and its 15x15 covariance in additive errors
    ``[dtheta, dv, dp, db_g, db_a]`` (``R = Exp(dtheta) R_hat``, world axes)."""

    t_s: float
    R_wb: np.ndarray
    v_w_m_s: np.ndarray
    p_w_m: np.ndarray
    b_g_rad_s: np.ndarray
    b_a_m_s2: np.ndarray
    P: np.ndarray
    info: dict[str, Any] = field(default_factory=dict)
    k0: int = 0


def _prior(sig_rp: float, sig_yaw: float, sig_v: float, sig_p: float, sig_bg: float, sig_ba: float) -> np.ndarray:
    return np.diag(np.repeat([sig_rp, sig_rp, sig_yaw, sig_v, sig_p, sig_bg, sig_ba], [1, 1, 1, 3, 3, 3, 3]) ** 2)


def _gt_velocity(gt, t0: float, half_width_s: float = 0.05) -> tuple[np.ndarray, str]:
    """World velocity at ``t0``: ``gt/v`` interpolated, else the slope at ``t0`` of a quadratic fitted to
    ``gt/p`` within ``t0 +- half_width_s`` (one-sided at the ends; robust to motion-capture noise)."""
    if gt.v_w_m_s is not None:
        return interpolate_positions(np.array([t0]), gt.t_s, gt.v_w_m_s)[0], "gt/v"
    sel = np.abs(gt.t_s - t0) <= half_width_s + 1e-9
    if np.count_nonzero(sel) < 3:
        sel = np.argsort(np.abs(gt.t_s - t0))[:3]
    tau = gt.t_s[sel] - t0
    if tau.shape[0] < 2 or np.ptp(tau) <= 0:
        return np.zeros(3), "zero (one ground-truth sample)"
    A = np.stack([np.ones_like(tau), tau, tau**2], axis=1)[:, : min(3, tau.shape[0])]
    coef = np.linalg.lstsq(A, gt.p_w_m[sel], rcond=None)[0]
    return coef[1], "finite differences of gt/p"


def _rest_samples(imu: ImuStream, k0: int, cfg: InitConfig, imu_cfg: ImuConfig) -> int:
    """Length in samples of the rest starting at grid sample ``k0`` (0: none); a rest ends at a gap."""
    m = k0 + int(np.argmax(imu.gap[k0:])) if imu.gap[k0:].any() else len(imu)
    return initial_rest_samples(
        imu.t_s[k0:m], imu.gyro_rad_s[k0:m], imu.acc_m_s2[k0:m], cfg.rest_detection(imu_cfg.gravity_m_s2)
    )


def _rest_gyro_bias(imu: ImuStream, k0: int, n: int, cfg: InitConfig) -> tuple[np.ndarray, float]:
    """The gyro bias and its sigma from ``n`` rest samples at ``k0``: the mean gyro over them and
    ``sqrt(N_g^2 / T + (1e-4)^2)``; the configured prior without a rest or with ``bias_from_rest`` off."""
    if n == 0 or not cfg.bias_from_rest:
        return np.array(cfg.b_g_rad_s, float), float(cfg.sigma_b_g_rad_s)
    T = n * imu.dt_s
    sig = math.sqrt(imu.noise.gyro_noise_density_rad_s_sqrthz**2 / T + (1e-4) ** 2)
    return imu.gyro_rad_s[k0 : k0 + n].mean(axis=0), sig


def _init_gt(seq: Sequence, imu: ImuStream, cfg: InitConfig, imu_cfg: ImuConfig) -> InitialState:
    if seq.gt is None:
        raise LioError("init 'gt' needs ground truth", path=seq.name, field="gt")
    gt = seq.gt
    k0 = int(np.searchsorted(imu.t_s, gt.t_s[0] - 1e-9))
    if k0 >= len(imu) - 1 or imu.t_s[k0] > gt.t_s[-1] + 1e-9:
        raise LioError("ground truth does not cover the IMU", path=seq.name, field="gt/t")
    t0 = float(imu.t_s[k0])
    R = interpolate_rotations(np.array([t0]), gt.t_s, gt.q_wb_xyzw).as_matrix()[0]
    p = interpolate_positions(np.array([t0]), gt.t_s, gt.p_w_m)[0]
    v, vsrc = _gt_velocity(gt, t0)
    n_rest = _rest_samples(imu, k0, cfg, imu_cfg)
    b_g, sig_bg = _rest_gyro_bias(imu, k0, n_rest, cfg)
    P = _prior(cfg.sigma_roll_pitch_rad, cfg.sigma_yaw_rad, cfg.sigma_v_m_s, cfg.sigma_p_m, sig_bg, cfg.sigma_b_a_m_s2)
    rest_s = n_rest * imu.dt_s if cfg.bias_from_rest else 0.0
    info = {"method": "gt", "velocity_from": vsrc, "rest_s": rest_s, "rest_detected": rest_s > 0}
    return InitialState(t0, R, v, p, b_g, np.array(cfg.b_a_m_s2, float), P, info, k0)


def _device_attitude(seq: Sequence, imu: ImuStream) -> np.ndarray:
    if seq.device_q_wb_xyzw is None:
        raise LioError("init 'device' needs device/q_xyzw", path=seq.name, field="device/q_xyzw")
    return Rotation.from_quat(np.asarray(seq.device_q_wb_xyzw, float)[0]).as_matrix()


def _init_static(seq: Sequence, imu: ImuStream, cfg: InitConfig, imu_cfg: ImuConfig, use_device: bool) -> InitialState:
    g, noise, dt = imu_cfg.gravity_m_s2, imu.noise, imu.dt_s
    n_rest = _rest_samples(imu, 0, cfg, imu_cfg)
    R_dev = _device_attitude(seq, imu) if use_device else None
    b_a, b_g = np.array(cfg.b_a_m_s2, float), np.array(cfg.b_g_rad_s, float)
    info: dict[str, Any] = {
        "method": "device" if use_device else "static",
        "rest_s": n_rest * dt,
        "rest_detected": n_rest > 0,
    }
    if n_rest == 0:
        w = max(2, int(round(RestDetection.min_s * imu.imu_rate_hz)))
        R = initial_attitude(imu.acc_m_s2[:w].mean(axis=0) - b_a, at_rest=False, R_device_wb=R_dev)
        P = _prior(
            NO_REST_SIGMA_TILT_RAD,
            cfg.sigma_yaw_rad,
            NO_REST_SIGMA_V_M_S,
            cfg.sigma_p_m,
            cfg.sigma_b_g_rad_s,
            cfg.sigma_b_a_m_s2,
        )
        return InitialState(float(imu.t_s[0]), R, np.zeros(3), np.zeros(3), b_g, b_a, P, info, 0)
    R = initial_attitude(imu.acc_m_s2[:n_rest].mean(axis=0) - b_a, at_rest=True, R_device_wb=R_dev)
    T = n_rest * dt
    b_g, sig_bg = _rest_gyro_bias(imu, 0, n_rest, cfg)
    P = _prior(
        noise.acc_noise_density_m_s2_sqrthz / math.sqrt(T) / g,
        cfg.sigma_yaw_rad,
        cfg.static_sigma_v_m_s,
        cfg.sigma_p_m,
        sig_bg,
        cfg.sigma_b_a_m_s2,
    )
    # the levelling error is driven by the accelerometer bias: dtheta = (1/g) e_z x (R db_a)
    Mx = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 0.0]]) @ R / g
    Sba = np.eye(3) * cfg.sigma_b_a_m_s2**2
    P[0:3, 0:3] += Mx @ Sba @ Mx.T
    P[0:3, 12:15] = Mx @ Sba
    P[12:15, 0:3] = (Mx @ Sba).T
    rp = Rotation.from_matrix(R).as_euler("ZYX")
    info.update(roll_rad=float(rp[2]), pitch_rad=float(rp[1]))
    return InitialState(float(imu.t_s[0]), R, np.zeros(3), np.zeros(3), b_g, b_a, P, info, 0)


def initial_state(
    seq: Sequence,
    imu: ImuStream,
    method: str | InitialState,
    cfg: InitConfig = InitConfig(),
    imu_cfg: ImuConfig = ImuConfig(),
) -> InitialState:
    """The initial state by ``method`` (``"gt"``, ``"static"``, ``"device"``) or a given
    :class:`InitialState` (its time rounded onto the grid); ``info["t_s"]`` records the start time."""
    if isinstance(method, InitialState):
        k0 = int(np.clip(np.rint((method.t_s - imu.t_s[0]) * imu.imu_rate_hz), 0, len(imu) - 2))
        st = InitialState(
            float(imu.t_s[k0]),
            method.R_wb,
            method.v_w_m_s,
            method.p_w_m,
            method.b_g_rad_s,
            method.b_a_m_s2,
            method.P,
            {"method": "given", **method.info},
            k0,
        )
    elif method == "gt":
        st = _init_gt(seq, imu, cfg, imu_cfg)
    elif method in ("static", "device"):
        st = _init_static(seq, imu, cfg, imu_cfg, method == "device")
    else:
        raise LioError(f"unknown init {method!r}; choose gt, static or device", field="init")
    st.info["t_s"] = float(imu.t_s[st.k0])
    st.info["imu_noise"] = imu.noise_source
    return st
