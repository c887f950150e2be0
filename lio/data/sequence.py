"""The canonical sequence: one HDF5 file per recording (docs/architecture.md, section Canonical sequence).

Layout (all float64, SI units, body-frame IMU, world frame z up)::

    imu/t (N,)  imu/gyro (N,3) [rad/s]  imu/acc (N,3) [m/s^2, specific force]
    gt/t (M,)   gt/p (M,3) [m]  gt/q_xyzw (M,4) [R_wb]  gt/v (M,3) [m/s, optional]
    device/q_xyzw (N,4)   orientation from the device's own estimator (optional)
    imu/stance (N,) uint8 zero-velocity labels on imu/t, 1 = sensor at rest (optional; a training target)
    attrs: name, source, format_version, imu_rate_hz, notes, plus free extras; optional
           imu_noise = {the four IMU_NOISE_KEYS densities, "source"} (JSON), checked here

Every dataset is written chunked with HDF5's Fletcher-32 checksum, and the root attribute
``content_sha256`` is a SHA-256 digest of every dataset and attribute (:func:`content_digest`). A read
refuses a file whose digest does not match, a dataset stored without its checksum, a format-2 file without
a digest and a format-1 file (older lio: reconvert it).

Every converter writes this and everything else reads only this. Validation runs on
both read and write and raises :class:`~lio.errors.LioError` naming file and field.
"""

from __future__ import annotations

import hashlib
import json
import math
import unicodedata
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from lio.errors import LioError
from lio.outputs import NAME_MAX_BYTES, atomic_path

FORMAT_VERSION = 2
"""Version of the on-disk layout; bump on any incompatible change. 2: the ``content_sha256`` digest."""
#: Root attribute holding the hex SHA-256 of the file's content (:func:`content_digest`).
DIGEST_ATTR = "content_sha256"

#: Above this (rad/s) a gyroscope almost certainly reports deg/s (2000 deg/s = 34.9 rad/s).
MAX_PLAUSIBLE_GYRO_RAD_S = 35.0
#: Specific-force norm at the quietest samples must lie in this band (m/s^2): ~1 means "g units".
ACC_NORM_BAND_M_S2 = (4.0, 16.0)
#: Relative jitter allowed in ``imu/t`` spacing around ``1 / imu_rate_hz``.
UNIFORM_TOL = 1e-3
#: Rows per HDF5 chunk; each chunk carries its own Fletcher-32 checksum.
H5_CHUNK_ROWS = 16384
#: Attribute holding the sensor's noise model, and its four continuous-time densities (SI units): white
#: rate noise [rad/s/sqrt(Hz)], white specific-force noise [m/s^2/sqrt(Hz)], gyro bias random walk
#: [rad/s^2/sqrt(Hz)], accelerometer bias random walk [m/s^3/sqrt(Hz)]; plus ``"source"`` (text).
IMU_NOISE_ATTR = "imu_noise"
IMU_NOISE_KEYS = (
    "gyro_noise_density_rad_s_sqrthz",
    "acc_noise_density_m_s2_sqrthz",
    "gyro_bias_rw_rad_s2_sqrthz",
    "acc_bias_rw_m_s3_sqrthz",
)


@dataclass(frozen=True)
class ImuData:
    """Body-frame IMU samples on a uniform time grid."""

    t_s: np.ndarray  # (N,)
    gyro_rad_s: np.ndarray  # (N, 3)
    acc_m_s2: np.ndarray  # (N, 3) specific force

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class GroundTruth:
    """Ground-truth pose of the body (IMU) frame in the world frame."""

    t_s: np.ndarray  # (M,)
    p_w_m: np.ndarray  # (M, 3)
    q_wb_xyzw: np.ndarray  # (M, 4)
    v_w_m_s: np.ndarray | None = None  # (M, 3)

    def __len__(self) -> int:
        return int(self.t_s.shape[0])


@dataclass(frozen=True)
class Sequence:
    """One recording in the canonical form (see module docstring)."""

    name: str
    imu: ImuData
    imu_rate_hz: float
    gt: GroundTruth | None = None
    device_q_wb_xyzw: np.ndarray | None = None  # (N, 4), on imu.t_s
    stance_labels: np.ndarray | None = None  # (N,) bool on imu.t_s: zero-velocity labels of the recording
    source: str = ""
    notes: str = ""
    attrs: dict[str, Any] = field(default_factory=dict)

    @property
    def duration_s(self) -> float:
        return float(self.imu.t_s[-1] - self.imu.t_s[0])

    def replace(self, **changes: Any) -> Sequence:
        return replace(self, **changes)


def _check_array(arr: np.ndarray, shape_tail: tuple[int, ...], where: str, path: str | None) -> np.ndarray:
    arr = np.asarray(arr)
    if arr.dtype.kind not in "fiu":
        raise LioError(f"expected numbers, got dtype {arr.dtype}", path=path, field=where)
    arr = arr.astype(np.float64, copy=False)
    if arr.ndim != 1 + len(shape_tail) or tuple(arr.shape[1:]) != shape_tail:
        want = "(N" + "".join(f", {d}" for d in shape_tail) + ")"
        raise LioError(f"shape {arr.shape}, expected {want}", path=path, field=where)
    if arr.shape[0] == 0:
        raise LioError("is empty", path=path, field=where)
    if not np.all(np.isfinite(arr)):
        bad = np.argwhere(~np.isfinite(arr))[0]
        raise LioError(f"non-finite value at row {int(bad[0])}", path=path, field=where)
    return arr


def check_time(t_s: np.ndarray, where: str, path: str | None = None) -> np.ndarray:
    """Finite, 1-D and strictly increasing (no duplicates) timestamps in seconds."""
    t = _check_array(t_s, (), where, path)
    d = np.diff(t)
    if np.any(d <= 0):
        i = int(np.argmax(d <= 0))
        kind = "duplicate" if d[i] == 0 else "non-monotonic"
        raise LioError(f"{kind} timestamp at row {i + 1} ({t[i]:.9g} -> {t[i + 1]:.9g})", path=path, field=where)
    return t


def check_quaternions(q_xyzw: np.ndarray, where: str, path: str | None = None, tol: float = 1e-3) -> np.ndarray:
    """(N, 4) finite unit quaternions (|q| within ``tol`` of 1)."""
    q = _check_array(q_xyzw, (4,), where, path)
    n = np.linalg.norm(q, axis=1)
    bad = np.abs(n - 1.0) > tol
    if np.any(bad):
        i = int(np.argmax(bad))
        raise LioError(f"quaternion at row {i} has norm {n[i]:.6g}, not unit", path=path, field=where)
    return q


def check_imu_noise(value: Any, path: str | Path | None = None) -> dict[str, Any]:
    """The ``imu_noise`` attribute (a mapping or its JSON text) as ``{key: float, ..., "source": str}``:
    exactly the four :data:`IMU_NOISE_KEYS`, each a positive finite number, and a text ``source``."""
    p = None if path is None else str(path)
    if isinstance(value, (str, bytes)):
        try:
            value = json.loads(value)
        except ValueError:
            raise LioError("is not JSON", path=p, field=IMU_NOISE_ATTR) from None
    if not isinstance(value, dict):
        raise LioError(f"expected a mapping, got {type(value).__name__}", path=p, field=IMU_NOISE_ATTR)
    unknown = set(value) - {*IMU_NOISE_KEYS, "source"}
    if unknown:
        raise LioError(f"unknown key {sorted(unknown)[0]!r}", path=p, field=IMU_NOISE_ATTR)
    out: dict[str, Any] = {}
    for key in IMU_NOISE_KEYS:
        v = value.get(key)
        number = isinstance(v, (int, float, np.integer, np.floating)) and not isinstance(v, bool)
        x = float(v) if number else math.nan  # type: ignore[arg-type]
        if not (math.isfinite(x) and x > 0):
            raise LioError(f"must be a positive finite number, got {v!r}", path=p, field=f"{IMU_NOISE_ATTR}.{key}")
        out[key] = x
    src = value.get("source", "")
    if not isinstance(src, str):
        raise LioError(f"must be text, got {src!r}", path=p, field=f"{IMU_NOISE_ATTR}.source")
    out["source"] = src
    return out


def imu_noise_of(seq: Sequence) -> dict[str, Any] | None:
    """The sequence's ``imu_noise`` attribute, checked (:func:`check_imu_noise`), or None without one."""
    value = seq.attrs.get(IMU_NOISE_ATTR)
    return None if value is None else check_imu_noise(value, seq.name)


#: The longest sequence name [bytes]: the longest file lio names after a sequence, the window cache's
#: ``<name>-<12 hex>.stance.npy`` (:mod:`lio.data.windows`), is 24 bytes longer and must fit a file name.
MAX_NAME_BYTES = NAME_MAX_BYTES - len("-0123456789ab.stance.npy")


def check_name(name: str, path: str | Path | None = None) -> str:
    """A sequence name is a plain file name (outputs are written under it): not empty, not ``.`` or
    ``..``, no path separator, NUL or other control character, at most :data:`MAX_NAME_BYTES` bytes of UTF-8 (every
    file named after it then fits a file system's 255-byte names, :data:`lio.outputs.NAME_MAX_BYTES`)."""
    p = None if path is None else str(path)
    if not name:
        raise LioError("sequence name is empty", path=p, field="name")
    if name in (".", "..") or any(c in name for c in "/\\\0") or name != name.strip():
        raise LioError(f"sequence name {name[:60]!r} is not a plain file name", path=p, field="name")
    if len(name.encode("utf-8", "surrogateescape")) > MAX_NAME_BYTES:
        raise LioError(
            f"sequence name {name[:60]!r}... is too long: at most {MAX_NAME_BYTES} bytes, so that the files "
            f"named after it fit the {NAME_MAX_BYTES} bytes of a file name",
            path=p,
            field="name",
        )
    if _storable_text(name) != name:
        raise LioError(f"sequence name {name[:60]!r} is not valid UTF-8 text", path=p, field="name")
    bad = next((c for c in name if unicodedata.category(c) in _CONTROL_CATEGORIES), None)
    if bad is not None:
        raise LioError(
            f"sequence name {name[:60]!r} holds a control character (U+{ord(bad):04X}); "
            "it would break folder names and summary rows",
            path=p,
            field="name",
        )
    return name


#: Unicode categories refused in a sequence name: control characters (newline, tab, NUL, ESC, ...)
#: and the line and paragraph separators; any printable text (accents, CJK, emoji) stays allowed.
_CONTROL_CATEGORIES = frozenset({"Cc", "Zl", "Zp"})


def _storable_text(text: str) -> str:
    """``text`` as HDF5 can store it: characters UTF-8 cannot encode (lone surrogates, e.g. a file
    name's undecodable bytes) and NUL written as backslash escapes."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8").replace("\0", "\\x00")


def validate(seq: Sequence, path: str | Path | None = None) -> Sequence:
    """Check shapes, finiteness, time order, uniform IMU rate, unit sanity and the ``imu_noise`` attribute.

    Returns the sequence with every array as float64. Raises :class:`LioError`.
    """
    p = None if path is None else str(path)
    check_name(seq.name, p)
    rate = float(seq.imu_rate_hz)
    if not np.isfinite(rate) or rate <= 0:
        raise LioError(f"imu_rate_hz must be positive, got {seq.imu_rate_hz}", path=p, field="imu_rate_hz")
    t = check_time(seq.imu.t_s, "imu/t", p)
    if t.shape[0] < 2:
        raise LioError("needs at least 2 IMU samples", path=p, field="imu/t")
    dt = np.diff(t)
    if np.max(np.abs(dt * rate - 1.0)) > UNIFORM_TOL:
        i = int(np.argmax(np.abs(dt * rate - 1.0)))
        raise LioError(
            f"not uniform at {rate:g} Hz: step {dt[i]:.6g} s at row {i + 1} (resample first)", path=p, field="imu/t"
        )
    gyro = _check_array(seq.imu.gyro_rad_s, (3,), "imu/gyro", p)
    acc = _check_array(seq.imu.acc_m_s2, (3,), "imu/acc", p)
    for name, arr in (("imu/gyro", gyro), ("imu/acc", acc)):
        if arr.shape[0] != t.shape[0]:
            raise LioError(f"{arr.shape[0]} rows but imu/t has {t.shape[0]}", path=p, field=name)
    gmax = float(np.percentile(np.linalg.norm(gyro, axis=1), 99.5))
    if gmax > MAX_PLAUSIBLE_GYRO_RAD_S:
        raise LioError(f"angular rate {gmax:.1f} rad/s is implausible: are the units deg/s?", path=p, field="imu/gyro")
    # at rest the specific-force norm is g: judge it on the quietest 10 % of samples (smallest
    # angular rate), so that running or a shaking device does not look like wrong units
    quiet = np.argsort(np.linalg.norm(gyro, axis=1))[: max(1, t.shape[0] // 10)]
    acc_norm = float(np.linalg.norm(np.median(acc[quiet], axis=0)))
    lo, hi = ACC_NORM_BAND_M_S2
    if not lo <= acc_norm <= hi:
        hint = " (looks like units of g)" if 0.5 < acc_norm < 1.5 else ""
        raise LioError(
            f"specific-force norm {acc_norm:.3g} m/s^2 at the quietest samples is far from g{hint}",
            path=p,
            field="imu/acc",
        )
    imu = ImuData(t, gyro, acc)
    dev = None
    if seq.device_q_wb_xyzw is not None:
        dev = check_quaternions(seq.device_q_wb_xyzw, "device/q_xyzw", p)
        if dev.shape[0] != t.shape[0]:
            raise LioError(f"{dev.shape[0]} rows but imu/t has {t.shape[0]}", path=p, field="device/q_xyzw")
    stance = None if seq.stance_labels is None else check_stance_labels(seq.stance_labels, t.shape[0], p)
    gt = None
    if seq.gt is not None:
        gt_t = check_time(seq.gt.t_s, "gt/t", p)
        if gt_t.shape[0] < 2:
            raise LioError("needs at least 2 ground-truth samples", path=p, field="gt/t")
        gp = _check_array(seq.gt.p_w_m, (3,), "gt/p", p)
        gq = check_quaternions(seq.gt.q_wb_xyzw, "gt/q_xyzw", p)
        gv = None if seq.gt.v_w_m_s is None else _check_array(seq.gt.v_w_m_s, (3,), "gt/v", p)
        for name, col in (("gt/p", gp), ("gt/q_xyzw", gq), ("gt/v", gv)):
            if col is not None and col.shape[0] != gt_t.shape[0]:
                raise LioError(f"{col.shape[0]} rows but gt/t has {gt_t.shape[0]}", path=p, field=name)
        if gt_t[-1] < t[0] or gt_t[0] > t[-1]:
            raise LioError("ground truth does not overlap the IMU time span", path=p, field="gt/t")
        gt = GroundTruth(gt_t, gp, gq, gv)
    attrs = seq.attrs
    if IMU_NOISE_ATTR in attrs:
        attrs = {**attrs, IMU_NOISE_ATTR: check_imu_noise(attrs[IMU_NOISE_ATTR], p)}
    return replace(seq, imu=imu, imu_rate_hz=rate, gt=gt, device_q_wb_xyzw=dev, stance_labels=stance, attrs=attrs)


def check_stance_labels(labels: np.ndarray, n: int, path: str | None = None) -> np.ndarray:
    """(N,) bool from zero-velocity labels given as bool or 0 / 1 numbers, one per IMU sample."""
    lab = np.asarray(labels)
    if lab.dtype.kind not in "biuf":
        raise LioError(f"expected 0 / 1 labels, got dtype {lab.dtype}", path=path, field="imu/stance")
    if lab.shape != (n,):
        raise LioError(f"shape {lab.shape}, expected ({n},) like imu/t", path=path, field="imu/stance")
    if lab.dtype.kind != "b" and not np.all((lab == 0) | (lab == 1)):
        bad = int(np.argmax((lab != 0) & (lab != 1)))
        raise LioError(f"labels must be 0 or 1, got {lab[bad]!r} at row {bad}", path=path, field="imu/stance")
    return lab.astype(bool)


def _attr_value(value: Any) -> Any:
    if isinstance(value, str):
        return _storable_text(value)
    if isinstance(value, (int, float, bool, np.integer, np.floating)):
        return value
    return _storable_text(json.dumps(value))


def _dataset(group, name: str, data: np.ndarray) -> None:
    """A dataset in row chunks (up to ``H5_CHUNK_ROWS``), each with a Fletcher-32 checksum: damaged
    bytes fail the read."""
    chunks = (min(int(data.shape[0]), H5_CHUNK_ROWS), *data.shape[1:])
    group.create_dataset(name, data=data, chunks=chunks, fletcher32=True)


def _field(h: Any, data: bytes | np.ndarray) -> None:
    """One field of the canonical serialisation: its length (8 bytes, little-endian), then its bytes."""
    h.update((data.nbytes if isinstance(data, np.ndarray) else len(data)).to_bytes(8, "little"))
    h.update(data)


def _value_fields(h: Any, value: Any) -> None:
    """An attribute value or a dataset's data as fields: a tag, then for text its UTF-8, for bytes the
    bytes, for numbers and arrays the little-endian dtype, the shape and the raw C-order bytes."""
    if isinstance(value, str):
        _field(h, b"str")
        _field(h, value.encode("utf-8", "surrogatepass"))
    elif isinstance(value, bytes):
        _field(h, b"bytes")
        _field(h, value)
    elif isinstance(value, (np.ndarray, np.generic, int, float, complex)) and np.asarray(value).dtype.kind != "O":
        arr = np.asarray(value)
        arr = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<"))
        _field(h, b"array")
        _field(h, (arr.dtype.str if arr.dtype.fields is None else repr(arr.dtype.descr)).encode())
        _field(h, repr(arr.shape).encode())
        _field(h, arr.reshape(-1).view(np.uint8))
    elif isinstance(value, np.ndarray) and value.ndim > 0:  # variable-length items (text): each in turn
        _field(h, b"items")
        _field(h, repr(value.shape).encode())
        for item in value.reshape(-1):
            _value_fields(h, item)
    else:  # anything else h5py hands back (an empty attribute, a reference): its type and repr
        _field(h, b"other")
        _field(h, f"{type(value).__name__}:{value!r}".encode("utf-8", "backslashreplace"))


def _dataset_names(f: Any) -> list[str]:
    """The paths of every dataset in the open HDF5 file ``f``, sorted."""
    import h5py

    names: list[str] = []

    def visit(name: str, obj: Any) -> None:
        if isinstance(obj, h5py.Dataset):
            names.append(name)

    f.visititems(visit)
    return sorted(names)


def content_digest(f: Any, datasets: dict[str, np.ndarray] | None = None) -> str:
    """Hex SHA-256 of an open sequence file's content, in sorted path order over the root, every group and
    every dataset: its kind and path, a dataset's data (dtype, shape, raw bytes: ``datasets[path]`` when
    given, else read) and each attribute (sorted by name: name, then value as :func:`_value_fields`).
    Every attribute counts except the digest itself (``content_sha256`` on the root)."""
    import h5py

    if datasets is None:
        datasets = {k: np.asarray(f[k][()]) for k in _dataset_names(f)}
    paths: list[str] = []
    f.visit(paths.append)
    h = hashlib.sha256(b"lio-sequence-content-v2")
    for name in ["/", *sorted(paths)]:
        obj = f[name]
        if isinstance(obj, h5py.Dataset):
            _field(h, b"dataset")
            _field(h, name.encode())
            _value_fields(h, datasets[name] if name in datasets else np.asarray(obj[()]))
        else:
            _field(h, b"group")
            _field(h, name.encode())
        for key in sorted(obj.attrs):
            if name == "/" and key == DIGEST_ATTR:
                continue
            _field(h, b"attr")
            _field(h, key.encode("utf-8", "surrogatepass"))
            _value_fields(h, obj.attrs[key])
    return h.hexdigest()


def write_sequence(seq: Sequence, path: str | Path) -> Path:
    """Validate and write ``seq`` to ``path`` atomically (temp file + rename). HDF5 writes into memory and
    the file is one plain write: a full disk is an ``OSError``, not a crash inside the HDF5 library."""
    import io

    import h5py

    path = Path(path)
    seq = validate(seq, path)
    buf = io.BytesIO()
    with h5py.File(buf, "w") as f:
        f.attrs["name"] = seq.name
        f.attrs["source"] = _storable_text(seq.source)
        f.attrs["format_version"] = FORMAT_VERSION
        f.attrs["imu_rate_hz"] = float(seq.imu_rate_hz)
        f.attrs["notes"] = _storable_text(seq.notes)
        for key, value in seq.attrs.items():
            f.attrs[key] = _attr_value(value)
        g = f.create_group("imu")
        g.attrs["imu_rate_hz"] = float(seq.imu_rate_hz)
        _dataset(g, "t", seq.imu.t_s)
        _dataset(g, "gyro", seq.imu.gyro_rad_s)
        _dataset(g, "acc", seq.imu.acc_m_s2)
        if seq.stance_labels is not None:
            _dataset(g, "stance", seq.stance_labels.astype(np.uint8))
        if seq.gt is not None:
            g = f.create_group("gt")
            _dataset(g, "t", seq.gt.t_s)
            _dataset(g, "p", seq.gt.p_w_m)
            _dataset(g, "q_xyzw", seq.gt.q_wb_xyzw)
            if seq.gt.v_w_m_s is not None:
                _dataset(g, "v", seq.gt.v_w_m_s)
        if seq.device_q_wb_xyzw is not None:
            _dataset(f.create_group("device"), "q_xyzw", seq.device_q_wb_xyzw)
        f.attrs[DIGEST_ATTR] = content_digest(f)  # of the bytes as stored, read back
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getbuffer())
    return path


def _read_attr(v: Any) -> Any:
    """Attributes as written by :func:`_attr_value`: lists and dicts come back from their JSON."""
    if isinstance(v, bytes):
        v = v.decode()
    if isinstance(v, np.generic):
        return v.item()
    if isinstance(v, str) and v[:1] in "[{":
        try:
            return json.loads(v)
        except json.JSONDecodeError:
            return v
    return v


_RESERVED_ATTRS = {"name", "source", "format_version", "imu_rate_hz", "notes", DIGEST_ATTR}


def _open_h5(path: Path):
    """``h5py.File(path)`` read-only, or :class:`LioError` for a missing, folder or non-HDF5 path."""
    import h5py

    if path.is_dir():
        raise LioError("is a folder; give one sequence .h5 file", path=path)
    if not path.is_file():
        raise LioError("no such file", path=path)
    try:
        return h5py.File(path, "r")
    except OSError as exc:
        raise LioError(f"not a readable HDF5 file ({exc.__class__.__name__})", path=path) from None


def _text_attr(f, key: str) -> str:
    v = f.attrs.get(key, "")
    return v.decode() if isinstance(v, bytes) else str(v)


def _check_version(f, path: Path) -> int:
    """The file's ``format_version``; :class:`LioError` when missing, not an integer or newer than this lio."""
    version = f.attrs.get("format_version")
    if version is None:
        raise LioError("missing attribute; not a lio sequence", path=path, field="format_version")
    try:
        v = int(version)
    except (TypeError, ValueError):
        raise LioError(f"must be an integer, got {_read_attr(version)!r}", path=path, field="format_version") from None
    if v > FORMAT_VERSION:
        raise LioError(
            f"version {v} is newer than this lio reads ({FORMAT_VERSION})", path=path, field="format_version"
        )
    return v


def _check_current(f, path: Path, version: int) -> None:
    """Refuse a file of an older format (no content digest: reconvert it) or one without its digest."""
    if version < FORMAT_VERSION:
        raise LioError(
            f"version {version} was written by an older lio (this lio reads {FORMAT_VERSION}, with a content "
            "digest); reconvert it with `lio convert`",
            path=path,
            field="format_version",
        )
    if DIGEST_ATTR not in f.attrs:
        raise LioError(
            "missing: the file was changed after writing or not written by lio; reconvert it",
            path=path,
            field=DIGEST_ATTR,
        )


def _check_integrity(f, path: Path, version: int, datasets: dict[str, np.ndarray]) -> None:
    """Refuse an older format, a missing digest, a dataset stored without its Fletcher-32 checksum and a
    content digest (:func:`content_digest`) that differs from the stored one."""
    _check_current(f, path, version)
    for key in datasets:
        if not f[key].fletcher32:
            raise LioError(
                "stored without its Fletcher-32 checksum: the file was changed after writing; reconvert it",
                path=path,
                field=key,
            )
    stored = f.attrs[DIGEST_ATTR]
    stored = stored.decode("utf-8", "replace") if isinstance(stored, bytes) else stored
    try:
        actual = content_digest(f, datasets)
    except (TypeError, ValueError) as exc:
        raise LioError(f"unreadable attribute ({exc})", path=path) from None
    if not isinstance(stored, str) or stored != actual:
        raise LioError(
            "content digest does not match: the file is damaged or was changed after writing; reconvert it",
            path=path,
            field=DIGEST_ATTR,
        )


def _rate_attr(f, path: Path) -> float:
    rate = f.attrs.get("imu_rate_hz")
    if rate is None:
        raise LioError("missing attribute", path=path, field="imu_rate_hz")
    try:
        return float(rate)
    except (TypeError, ValueError):
        raise LioError(f"must be a number [Hz], got {_read_attr(rate)!r}", path=path, field="imu_rate_hz") from None


def read_header(path: str | Path) -> dict[str, Any]:
    """A sequence file's name, IMU rate and which groups it holds, without reading the arrays.

    ``{"name", "imu_rate_hz", "has_gt", "has_device", "has_stance"}``; :class:`LioError` as :func:`read_sequence`
    for a file that is missing, not HDF5 or not a lio sequence (the arrays are checked on a full read).
    """
    path = Path(path)
    f = _open_h5(path)
    try:
        with f:
            version = _check_version(f, path)
            if "imu" not in f:
                raise LioError("missing group; not a lio sequence", path=path, field="imu")
            _check_current(f, path, version)
            return {
                "name": check_name(_text_attr(f, "name") or path.stem, path),
                "imu_rate_hz": _rate_attr(f, path),
                "has_gt": "gt" in f,
                "has_device": "device" in f,
                "has_stance": "imu/stance" in f,
            }
    except OSError as exc:
        raise LioError(f"corrupt HDF5 file ({exc})", path=path) from None


def _read_datasets(f, path: Path) -> dict[str, np.ndarray]:
    """Every dataset of the open file ``f`` by path, read in full (each chunk's Fletcher-32 checked);
    :class:`LioError` naming the dataset whose stored bytes fail their checksum or cannot be read."""
    out: dict[str, np.ndarray] = {}
    for key in _dataset_names(f):
        try:
            out[key] = np.asarray(f[key][()])
        except OSError as exc:
            damaged = any(w in str(exc).lower() for w in ("checksum", "filter"))
            hint = ": the stored data fail their checksum, the file is damaged" if damaged else ""
            raise LioError(f"unreadable{hint} ({exc})", path=path, field=key) from None
        except (KeyError, TypeError, ValueError) as exc:
            raise LioError(f"unreadable ({exc})", path=path, field=key) from None
    return out


def _sequence_of(f, data: dict[str, np.ndarray], path: Path) -> Sequence:
    """The (unvalidated) sequence held by the open file ``f`` whose datasets are ``data``."""

    def get(key: str) -> np.ndarray:
        if key not in data:
            raise LioError("missing dataset", path=path, field=key)
        return data[key]

    def get_opt(key: str) -> np.ndarray | None:
        return get(key) if key in f else None

    gt = None
    if "gt" in f:
        gt = GroundTruth(get("gt/t"), get("gt/p"), get("gt/q_xyzw"), get_opt("gt/v"))
    return Sequence(
        name=_text_attr(f, "name") or path.stem,
        imu=ImuData(get("imu/t"), get("imu/gyro"), get("imu/acc")),
        imu_rate_hz=_rate_attr(f, path),
        gt=gt,
        device_q_wb_xyzw=get_opt("device/q_xyzw"),
        stance_labels=get_opt("imu/stance"),
        source=_text_attr(f, "source"),
        notes=_text_attr(f, "notes"),
        attrs={k: _read_attr(v) for k, v in f.attrs.items() if k not in _RESERVED_ATTRS},
    )


def read_sequence(path: str | Path) -> Sequence:
    """Read and validate a canonical sequence file, then check that it is of the current format and that its
    content digest (:func:`content_digest`) and Fletcher-32 checksums hold; :class:`LioError` on any problem.

    The content checks run first, so a bad value is named as such; a change they cannot see fails the digest.
    """
    path = Path(path)
    f = _open_h5(path)
    try:
        with f:
            version = _check_version(f, path)
            data = _read_datasets(f, path)
            seq = validate(_sequence_of(f, data, path), path)
            _check_integrity(f, path, version, data)
    except OSError as exc:
        raise LioError(f"corrupt HDF5 file ({exc})", path=path) from None
    return seq
