"""Learning windows: 1 s IMU windows in the local gravity-aligned frame, with targets.

For a window of ``W`` samples starting at IMU sample ``k`` (docs/architecture.md, section Network frame)::

    x_w(t)   = R_wb(t) x_b(t)                  each sample rotated into the world
    x_n(t)   = Rz(psi_k)^T x_w(t)              yaw of the window's first sample removed
    v_target = Rz(psi_k)^T (p(t_{k+W}) - p(t_k)) / (W / rate)     mean velocity, 3-D

Two input frames (``input_frame``), one target: ``"network"`` gives the 6 channels ``x_n``; ``"body"``
(AirIO's lesson for drones) gives 15: the raw body-frame samples ``x_b`` and the attitude
``R_nb(t) = Rz(psi_k)^T R_wb(t)`` row-major, so that what the IMU observes in its own axes (thrust along
body z, rotor drag) is not mixed by the rotation; such a network rotates its output into the network
frame itself (``network.body_frame``).

``R_wb`` comes from ground truth (slerped onto the IMU grid) or the device's own
orientation estimate. Channels are ``[gyro xyz, acc xyz]`` (rad/s, m/s^2, gravity kept:
``acc_z ~ +9.81`` at rest). Preprocessed world-frame arrays are cached as ``.npy`` files
and memory-mapped, so a 60-hour data set never has to fit in RAM; each worker process
opens its own maps lazily.

Training augmentations (TLIO's, in its order): a constant bias per window
(gyro U(+-0.05) rad/s, acc U(+-0.2) m/s^2), a gravity-direction tilt by U(0, 5 deg) about a
random horizontal axis (input only), and a yaw rotation U(-pi, pi) of input AND target.
Random numbers derive from ``(seed, epoch, index)``, so a resumed run sees the same data.
"""

from __future__ import annotations

import collections.abc
import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Literal, get_args

import numpy as np

from lio.config import NonNegativeFloat, PositiveFloat, PositiveInt, lio_config
from lio.data.sequence import FORMAT_VERSION, Sequence, read_sequence
from lio.data.splits import split_files
from lio.envelope import MotionEnvelope, motion_envelope
from lio.errors import LioError
from lio.geometry import Rotation, interpolate_positions, interpolate_rotations, rot_z, yaw_rad
from lio.outputs import atomic_write, atomic_write_text

OrientationSource = Literal["gt", "device"]
ORIENTATION_SOURCES = get_args(OrientationSource)
InputFrame = Literal["network", "body"]
INPUT_FRAMES = get_args(InputFrame)
#: Channels of a window per input frame: [gyro xyz, acc xyz] (+ R_nb row-major for "body").
INPUT_CHANNELS = {"network": 6, "body": 15}


@lio_config
class WindowConfig:
    """How sequences are cut: window length, stride and the orientation source."""

    window_s: PositiveFloat = 1.0
    stride_samples: PositiveInt = 10
    orientation_source: OrientationSource = "gt"
    random_shift: bool = False  # train: shift each start by U{0..stride-1} samples (TLIO's jitter)
    input_frame: InputFrame = "network"


@lio_config
class Augmentation:
    """TLIO's training augmentations (half-widths of the uniform draws); ``Augmentation.none()`` disables all."""

    yaw: bool = True
    gyro_bias_rad_s: NonNegativeFloat = 0.05
    acc_bias_m_s2: NonNegativeFloat = 0.2
    gravity_tilt_deg: NonNegativeFloat = 5.0

    @staticmethod
    def none() -> Augmentation:
        return Augmentation(yaw=False, gyro_bias_rad_s=0.0, acc_bias_m_s2=0.0, gravity_tilt_deg=0.0)


def orientations_at(seq: Sequence, t_s: np.ndarray, orientation_source: str = "gt") -> Rotation:
    """``R_wb`` at times ``t_s`` from the ground truth (slerp) or the device's own estimate (slerp
    between its samples, which are on the IMU time stamps)."""
    if orientation_source == "gt":
        if seq.gt is None:
            raise LioError("has no ground truth for orientation_source 'gt'", path=seq.name, field="gt")
        return interpolate_rotations(t_s, seq.gt.t_s, seq.gt.q_wb_xyzw)
    if orientation_source != "device":
        raise LioError(f"must be one of {ORIENTATION_SOURCES}, got {orientation_source!r}", field="orientation_source")
    if seq.device_q_wb_xyzw is None:
        raise LioError(
            "has no device orientation for orientation_source 'device'", path=seq.name, field="device/q_xyzw"
        )
    if t_s.shape == seq.imu.t_s.shape and np.array_equal(t_s, seq.imu.t_s):
        return Rotation.from_quat(seq.device_q_wb_xyzw)
    return interpolate_rotations(t_s, seq.imu.t_s, seq.device_q_wb_xyzw)


def world_frame_imu(R_wb: np.ndarray | Rotation, gyro_b: np.ndarray, acc_b: np.ndarray) -> np.ndarray:
    """``[R_wb gyro, R_wb acc]`` (N, 6) float32: every sample rotated into the world with its own
    orientation (the first step of the network frame)."""
    rot = R_wb if isinstance(R_wb, Rotation) else Rotation.from_matrix(R_wb)
    return np.concatenate([rot.apply(gyro_b), rot.apply(acc_b)], axis=1).astype(np.float32)


def rotate_windows(x_w: np.ndarray, R_nw: np.ndarray) -> np.ndarray:
    """Network-frame windows (B, 6, W) float32 from world-frame window samples ``x_w`` (B, W, 6):
    ``x_n = R_nw x_w`` per window, ``R_nw`` (B, 3, 3) (``Rz(psi_0)^T``, times an augmentation)."""
    Mt = np.swapaxes(np.asarray(R_nw), 1, 2).astype(np.float32)
    x_w = np.asarray(x_w, dtype=np.float32)
    out = np.concatenate([x_w[:, :, :3] @ Mt, x_w[:, :, 3:] @ Mt], axis=2)
    return np.ascontiguousarray(out.transpose(0, 2, 1))


def network_frame_windows(imu_w: np.ndarray, yaw_rad_w: np.ndarray, k_starts: np.ndarray, W: int) -> np.ndarray:
    """THE network-frame window builder: (B, 6, W) float32 over samples ``k .. k + W - 1`` of the world-frame
    samples ``imu_w`` (N, 6) (:func:`world_frame_imu`), the yaw ``psi_k`` (of ``yaw_rad_w`` (N,)) of each
    window's first sample removed: ``x_n = Rz(psi_k)^T x_w``. Training (:class:`WindowDataset`) and
    every estimator's open-loop input go through :func:`rotate_windows`; the EKF's closed loop has a
    tested fast path of the same formula."""
    k_starts = np.asarray(k_starts, dtype=np.int64)
    x_w = imu_w[k_starts[:, None] + np.arange(W)]
    return rotate_windows(x_w, rot_z(-np.asarray(yaw_rad_w)[k_starts]))


def body_frame_windows(
    imu_w: np.ndarray, R_wb: np.ndarray, k_starts: np.ndarray, W: int, R_nw: np.ndarray
) -> np.ndarray:
    """Body-frame windows (B, 15, W) float32 over samples ``k .. k + W - 1`` of ``imu_w`` (N, 6) and ``R_wb``
    (N, 3, 3); ``R_nw`` (B, 3, 3) per window (``Rz(psi_k)^T``, times an augmentation): see
    :func:`body_windows`."""
    idx = np.asarray(k_starts, dtype=np.int64)[:, None] + np.arange(W)
    return body_windows(np.asarray(imu_w)[idx], np.asarray(R_wb)[idx], R_nw)


def body_windows(x_w: np.ndarray, R_wb: np.ndarray, R_nw: np.ndarray) -> np.ndarray:
    """(B, 15, W) float32 from window samples ``x_w`` (B, W, 6) and their ``R_wb`` (B, W, 3, 3): the raw
    samples ``x_b = R_wb^T x_w`` (6 channels) and the attitude ``R_nb = R_nw R_wb`` row-major (9)."""
    R = np.asarray(R_wb, dtype=np.float32)
    x_w = np.asarray(x_w, dtype=np.float32)
    x_b = np.concatenate([np.einsum("bwji,bwj->bwi", R, x_w[..., :3]), np.einsum("bwji,bwj->bwi", R, x_w[..., 3:])], 2)
    R_nb = np.einsum("bij,bwjk->bwik", np.asarray(R_nw, dtype=np.float32), R).reshape(R.shape[0], R.shape[1], 9)
    return np.ascontiguousarray(np.concatenate([x_b, R_nb], axis=2).transpose(0, 2, 1), dtype=np.float32)


@dataclass(frozen=True)
class WindowSamples:
    """Per-IMU-sample inputs of the window builder: ``imu_w`` (N, 6) (:func:`world_frame_imu`), the yaw
    ``yaw`` (N,) of ``R_wb`` and, for a ``"body"`` input frame, ``R_wb`` (N, 3, 3)."""

    imu_w: np.ndarray
    yaw: np.ndarray
    input_frame: InputFrame = "network"
    R_wb: np.ndarray | None = None

    @classmethod
    def of(cls, rot: Rotation | np.ndarray, gyro_b: np.ndarray, acc_b: np.ndarray, input_frame: str) -> WindowSamples:
        """The samples of body-frame ``gyro_b``, ``acc_b`` (N, 3) on the attitudes ``rot`` (N)."""
        if input_frame not in INPUT_FRAMES:
            raise LioError(f"must be one of {INPUT_FRAMES}, got {input_frame!r}", field="input_frame")
        R = rot.as_matrix() if isinstance(rot, Rotation) else np.asarray(rot, dtype=float)
        body = input_frame == "body"
        return cls(world_frame_imu(R, gyro_b, acc_b), yaw_rad(R), input_frame, R.astype(np.float32) if body else None)  # type: ignore[arg-type]

    def windows(self, k_starts: np.ndarray, W: int) -> np.ndarray:
        """THE window builder of every estimator: (B, C, W) float32 starting at samples ``k_starts``, the yaw of
        each window's first sample removed (:func:`network_frame_windows` or :func:`body_frame_windows`)."""
        k_starts = np.asarray(k_starts, dtype=np.int64)
        if self.R_wb is None:
            return network_frame_windows(self.imu_w, self.yaw, k_starts, W)
        return body_frame_windows(self.imu_w, self.R_wb, k_starts, W, rot_z(-self.yaw[k_starts]))


def world_frame_arrays(seq: Sequence, orientation_source: str = "gt") -> dict[str, np.ndarray]:
    """Per-IMU-sample arrays a window needs: ``imu_w`` (N, 6) float32 = [R_wb gyro, R_wb acc],
    ``yaw`` (N,) of R_wb, ``p_w`` (N, 3) ground-truth position (NaN outside the ground truth),
    ``valid`` (N,) bool where orientation (and position) are known, ``stance`` (N,) float32 zero-velocity labels
    (1 at rest, 0 moving, -1 where the recording has none), ``R_wb`` (N, 3, 3) float32."""
    t = seq.imu.t_s
    rot = orientations_at(seq, t, orientation_source)
    if orientation_source == "gt":
        assert seq.gt is not None  # orientations_at raised otherwise
        valid = (t >= seq.gt.t_s[0] - 1e-9) & (t <= seq.gt.t_s[-1] + 1e-9)
    else:
        valid = np.ones(t.shape[0], dtype=bool)
    imu_w = world_frame_imu(rot, seq.imu.gyro_rad_s, seq.imu.acc_m_s2)
    if seq.gt is not None:
        p = interpolate_positions(t, seq.gt.t_s, seq.gt.p_w_m)
        in_gt = (t >= seq.gt.t_s[0] - 1e-9) & (t <= seq.gt.t_s[-1] + 1e-9)
        p[~in_gt] = np.nan
    else:
        p = np.full((t.shape[0], 3), np.nan)
    stance = np.full(t.shape[0], -1.0, np.float32)
    if seq.stance_labels is not None:
        stance = seq.stance_labels.astype(np.float32)
    R = rot.as_matrix()
    return {"imu_w": imu_w, "yaw": yaw_rad(R), "p_w": p, "valid": valid, "stance": stance, "R_wb": R.astype(np.float32)}


def _uniforms(seed: int, epoch: int, index: np.ndarray, n: int) -> np.ndarray:
    """Counter-based U[0, 1) numbers, (len(index), n): a pure function of (seed, epoch, index, slot).

    SplitMix64 finaliser over a counter, vectorised; the same window gets the same numbers
    whether it is fetched alone or in any batch, in any worker.
    """
    with np.errstate(over="ignore"):
        base = np.uint64((seed * 0x9E3779B1 + epoch * 0x85EBCA77) & 0xFFFFFFFFFFFFFFFF)
        z = base + np.asarray(index, dtype=np.uint64)[:, None] * np.uint64(64) + np.arange(n, dtype=np.uint64)
        z = z * np.uint64(0x9E3779B97F4A7C15)
        z = (z ^ (z >> np.uint64(30))) * np.uint64(0xBF58476D1CE4E5B9)
        z = (z ^ (z >> np.uint64(27))) * np.uint64(0x94D049BB133111EB)
        z = z ^ (z >> np.uint64(31))
    return (z >> np.uint64(11)).astype(np.float64) / float(1 << 53)


def _default_cache_dir(data_dir: Path) -> Path:
    cand = data_dir / ".lio_cache"
    try:
        cand.mkdir(exist_ok=True)
        if os.access(cand, os.W_OK):
            return cand
    except OSError:
        pass
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "lio" / "windows"


def _cache_key(path: Path, orientation_source: str) -> str:
    st = path.stat()
    ident = f"{path.resolve()}|{st.st_size}|{st.st_mtime_ns}|{orientation_source}|v{FORMAT_VERSION}|windows2"
    return f"{path.stem}-{hashlib.sha1(ident.encode()).hexdigest()[:12]}"


def _save_npy_atomic(path: Path, arr: np.ndarray) -> None:
    with atomic_write(path, "wb") as fh:
        np.save(fh, arr)


class WindowDataset:
    """Map-style dataset of IMU windows over canonical sequences (numpy; torch-DataLoader ready).

    ``ds[i]`` gives one window as a dict; ``ds.__getitems__(indices)`` a whole batch as a dict
    of stacked arrays (vectorised; torch's DataLoader calls it when present):

    * ``imu``: (C, W) / (B, C, W) float32, network frame, channels [gyro xyz, acc xyz] (C = 6), or for
      ``input_frame="body"`` the body-frame samples and ``R_nb`` (C = 15, :func:`body_windows`)
    * ``v_mean``: (3,) / (B, 3) float32, mean velocity target in the network frame [m/s]
    * ``stance``: (W,) / (B, W) float32 zero-velocity label per sample (1 at rest, 0 moving, -1 unknown)
    * ``seq``: sequence index, ``start``: first IMU sample index, ``yaw0``: psi_k [rad]
    """

    def __init__(
        self,
        files: collections.abc.Sequence[str | Path],
        config: WindowConfig = WindowConfig(),
        augment: Augmentation | None = None,
        *,
        cache_dir: str | Path | None = None,
        seed: int = 0,
        require_targets: bool = True,
    ) -> None:
        if not files:
            raise LioError("no sequences given to the window dataset")
        self.config = config
        self.augment = augment
        self.seed = int(seed)
        self.epoch = 0
        self.files = [Path(f) for f in files]
        self.names: list[str] = []
        imu_rate_hz: float | None = None
        cache = Path(cache_dir) if cache_dir is not None else _default_cache_dir(self.files[0].parent)
        cache.mkdir(parents=True, exist_ok=True)
        self._arrays_paths: list[dict[str, Path]] = []
        self._start_ok: list[np.ndarray] = []
        starts: list[np.ndarray] = []
        seq_ids: list[np.ndarray] = []
        for i, f in enumerate(self.files):
            paths, meta = self._prepare(f, cache)
            if imu_rate_hz is None:
                imu_rate_hz = meta["imu_rate_hz"]
            elif abs(meta["imu_rate_hz"] - imu_rate_hz) > 1e-6:
                raise LioError(
                    f"IMU rate {meta['imu_rate_hz']} Hz differs from {imu_rate_hz} Hz of the others",
                    path=f,
                    field="imu_rate_hz",
                )
            self.names.append(meta["name"])
            self._arrays_paths.append(paths)
            mask = self._start_mask(paths, require_targets, int(round(config.window_s * imu_rate_hz)))
            self._start_ok.append(mask)
            s = np.nonzero(mask)[0]
            s = s[s % config.stride_samples == 0] if config.stride_samples > 1 else s
            starts.append(s.astype(np.int64))
            seq_ids.append(np.full(s.shape[0], i, dtype=np.int32))
        assert imu_rate_hz is not None  # files is not empty
        self.imu_rate_hz: float = imu_rate_hz
        self.window_samples = int(round(config.window_s * imu_rate_hz))
        self.starts = np.concatenate(starts)
        self.seq_index = np.concatenate(seq_ids)
        if self.starts.size == 0:
            raise LioError(f"no complete {config.window_s:g} s windows in {len(files)} sequence(s)")
        self._maps: list[dict[str, np.ndarray]] | None = None
        self._envelope: MotionEnvelope | None = None

    @classmethod
    def from_split(
        cls,
        data_dir: str | Path,
        split: str,
        config: WindowConfig = WindowConfig(),
        augment: Augmentation | None = None,
        **kwargs,
    ) -> WindowDataset:
        """Windows over the sequences that ``splits.json`` lists under ``split``."""
        return cls(split_files(data_dir, split), config, augment, **kwargs)

    # -- preprocessing and cache -------------------------------------------------------------
    def _prepare(self, f: Path, cache: Path) -> tuple[dict[str, Path], dict]:
        key = _cache_key(f, self.config.orientation_source)
        names = ("imu_w", "yaw", "p_w", "ok", "stance") + (("R_wb",) if self.config.input_frame == "body" else ())
        paths = {k: cache / f"{key}.{k}.npy" for k in names}
        meta_path = cache / f"{key}.json"
        if meta_path.is_file() and all(p.is_file() for p in paths.values()):
            return paths, json.loads(meta_path.read_text())
        seq = read_sequence(f)
        src = self.config.orientation_source
        if (seq.gt if src == "gt" else seq.device_q_wb_xyzw) is None:
            what = "ground truth" if src == "gt" else "device orientation (device/q_xyzw)"
            raise LioError(f"has no {what} for orientation_source {src!r}", path=f)
        arrs = world_frame_arrays(seq, src)
        arrs["ok"] = arrs.pop("valid")
        for k, p in paths.items():
            _save_npy_atomic(p, arrs[k])
        meta = {"name": seq.name, "imu_rate_hz": seq.imu_rate_hz, "n": len(seq.imu), "has_gt": seq.gt is not None}
        atomic_write_text(meta_path, json.dumps(meta))
        return paths, meta

    @staticmethod
    def _start_mask(paths: dict[str, Path], require_targets: bool, W: int) -> np.ndarray:
        """``mask[k]``: a window of ``W`` samples may start at sample k (samples k..k+W usable; k+W for
        the target)."""
        usable = np.load(paths["ok"])
        if require_targets:
            usable = usable & np.all(np.isfinite(np.load(paths["p_w"], mmap_mode="r")), axis=1)
        n = usable.shape[0]
        mask = np.zeros(n, dtype=bool)
        if n >= W + 1:
            bad = np.concatenate([[0], np.cumsum(~usable)])
            k = np.arange(0, n - W)
            mask[k] = bad[k + W + 1] - bad[k] == 0
        return mask

    def motion_envelope(self) -> MotionEnvelope:
        """The :class:`~lio.envelope.MotionEnvelope` of these sequences (norms of the world-frame samples are
        the raw IMU's; positions on the IMU grid), computed once."""
        if self._envelope is None:
            recs = []
            for m in self._open():
                t = np.arange(m["p_w"].shape[0]) / self.imu_rate_hz
                recs.append((m["imu_w"][:, :3], m["imu_w"][:, 3:], t, m["p_w"]))
            self._envelope = motion_envelope(recs)
        return self._envelope

    def _open(self) -> list[dict[str, np.ndarray]]:
        if self._maps is None:
            self._maps = [{k: np.load(p, mmap_mode="r") for k, p in paths.items()} for paths in self._arrays_paths]
        return self._maps

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state["_maps"] = None  # each worker process maps the files itself
        return state

    # -- access ---------------------------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.starts.shape[0])

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation random stream of an epoch (call before each epoch)."""
        self.epoch = int(epoch)

    def __getitem__(self, i: int) -> dict[str, np.ndarray]:
        batch = self.__getitems__([int(i)])
        return {k: v[0] for k, v in batch.items()}

    def __getitems__(self, indices) -> dict[str, np.ndarray]:
        idx = np.asarray(indices, dtype=np.int64)
        if idx.size and (idx.min() < -len(self) or idx.max() >= len(self)):
            raise IndexError("window index out of range")
        idx = idx % len(self)
        maps = self._open()
        W = self.window_samples
        B = idx.shape[0]
        u = _uniforms(self.seed, self.epoch, idx, 10)  # slot 0: shift; 1-9: augmentations
        starts = self.starts[idx].copy()
        seqs = self.seq_index[idx]
        if self.config.random_shift and self.config.stride_samples > 1:
            shifted = starts + np.floor(u[:, 0] * self.config.stride_samples).astype(np.int64)
            for s in np.unique(seqs):
                sel = np.nonzero(seqs == s)[0]
                mask = self._start_ok[s]
                cand = np.minimum(shifted[sel], mask.shape[0] - 1)
                starts[sel] = np.where(mask[cand], cand, starts[sel])
        body = self.config.input_frame == "body"
        imu_w = np.empty((B, W, 6), dtype=np.float32)
        R_wb = np.empty((B, W, 3, 3), dtype=np.float32) if body else None
        yaw0 = np.empty(B)
        dp = np.empty((B, 3))
        stance = np.empty((B, W), dtype=np.float32)
        for s in np.unique(seqs):
            m = maps[s]
            sel = np.nonzero(seqs == s)[0]
            st = starts[sel]
            imu_w[sel] = m["imu_w"][st[:, None] + np.arange(W)]
            if R_wb is not None:
                R_wb[sel] = m["R_wb"][st[:, None] + np.arange(W)]
            stance[sel] = m["stance"][st[:, None] + np.arange(W)]
            yaw0[sel] = m["yaw"][st]
            dp[sel] = m["p_w"][st + W] - m["p_w"][st]
        Rt = np.swapaxes(rot_z(yaw0), 1, 2)  # Rz(psi_k)^T, (B, 3, 3)
        v = np.einsum("bij,bj->bi", Rt, dp) * (self.imu_rate_hz / W)
        biases = None
        if self.augment is not None:
            # x_aug = R_yaw R_tilt (Rz^T x_w + b): one rotation per window, applied once
            M, b_gyro, b_acc, R_yaw = self._augmentation(self.augment, u[:, 1:])
            if body:  # the biases are the sensor's, in its own axes: the draws before M
                b_gyro, b_acc = (np.einsum("bji,bj->bi", M, b).astype(np.float32) for b in (b_gyro, b_acc))
            Rt = M @ Rt
            v = np.einsum("bij,bj->bi", R_yaw, v)
            biases = (b_gyro, b_acc)
        imu = rotate_windows(imu_w, Rt) if R_wb is None else body_windows(imu_w, R_wb, Rt)
        if biases is not None:
            b_gyro, b_acc = biases
            imu[:, 0:3] += b_gyro[:, :, None]
            imu[:, 3:6] += b_acc[:, :, None]
        return {
            "imu": imu,
            "v_mean": v.astype(np.float32),
            "stance": stance,
            "seq": seqs.astype(np.int64),
            "start": starts,
            "yaw0": yaw0,
        }

    @staticmethod
    def _augmentation(a: Augmentation, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """TLIO's augmentations ``a`` from (B, 9) uniforms (3 gyro bias, 3 acc bias, tilt axis, tilt
        angle, yaw): returns ``M = R_yaw R_tilt`` (B,3,3), the biases as they appear after
        ``M`` (float32, (B,3) each) and ``R_yaw`` (for the target)."""
        B = u.shape[0]
        b_gyro = a.gyro_bias_rad_s * (2 * u[:, 0:3] - 1)
        b_acc = a.acc_bias_m_s2 * (2 * u[:, 3:6] - 1)
        R_tilt = np.broadcast_to(np.eye(3), (B, 3, 3))
        if a.gravity_tilt_deg > 0:
            phi = 2 * np.pi * u[:, 6]
            ang = np.deg2rad(a.gravity_tilt_deg) * u[:, 7]
            axis = np.stack([np.cos(phi), np.sin(phi), np.zeros(B)], axis=1)
            R_tilt = Rotation.from_rotvec(axis * ang[:, None]).as_matrix()
        R_yaw = rot_z(np.pi * (2 * u[:, 8] - 1)) if a.yaw else np.broadcast_to(np.eye(3), (B, 3, 3))
        M = R_yaw @ R_tilt
        b_gyro = np.einsum("bij,bj->bi", M, b_gyro).astype(np.float32)
        b_acc = np.einsum("bij,bj->bi", M, b_acc).astype(np.float32)
        return M, b_gyro, b_acc, R_yaw
