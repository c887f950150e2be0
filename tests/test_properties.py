"""Property-based tests (hypothesis) of the canonical reader/writer and the converters' text parsers.

- a random valid sequence written and read back is the same sequence, array for array;
- a random HDF5 file shaped like a sequence but with wrong arrays or attributes (shapes, dtypes,
  NaN, empty, groups for datasets, odd attribute types) is refused with :class:`LioError` and
  nothing else;
- random CSV / TUM text into the parsers and a converter gives a valid result or :class:`LioError`,
  never another exception.

Kept fast: few examples each (``LIO_PROPERTY_EXAMPLES=2000`` for a deep run), no deadline (the shared
CI machine is slow and its timing noisy).
"""

from __future__ import annotations

import os
import tempfile
import warnings
from pathlib import Path

import h5py
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from lio.data.converters import euroc
from lio.data.converters.common import read_numeric_csv
from lio.data.converters.ridi import read_header_csv
from lio.data.converters.rnin import read_senseins
from lio.data.sequence import GroundTruth, ImuData, Sequence, read_sequence, validate, write_sequence
from lio.errors import LioError, LioWarning
from lio.trajectory import read_tum
from tests.test_converters_nav import write_euroc_seq

EXAMPLES = int(os.environ.get("LIO_PROPERTY_EXAMPLES", "25"))
SETTINGS = settings(
    max_examples=EXAMPLES, deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large]
)
NAME_CHARS = st.characters(whitelist_categories=("L", "N", "P", "S"), blacklist_characters="/\\")
#: Free text, NUL and lone surrogates (a file name's undecodable bytes) included.
TEXT = st.sampled_from(["", "a\x00b", "dir_\udcff/x", "ü ✓\n"]) | st.text(
    st.characters(codec=None) | st.sampled_from(["\x00", "\udcff", "\n"]), max_size=40
)


def _stored(text: str) -> str:
    """What the file keeps of free text: UTF-8, with unencodable characters and NUL as escapes."""
    return text.encode("utf-8", "backslashreplace").decode("utf-8").replace("\x00", "\\x00")


@pytest.fixture(autouse=True)
def _quiet_lio_warnings():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", LioWarning)
        yield


_TMP_ROOT: list[Path] = []  # this module's temporary root while its tests run (_tmp_root)


@pytest.fixture(scope="module", autouse=True)
def _tmp_root():
    with tempfile.TemporaryDirectory(prefix="lio-prop-") as root:
        _TMP_ROOT.append(Path(root))
        yield
        _TMP_ROOT.pop()


def _tmp() -> Path:
    """A fresh folder per example (hypothesis reuses function-scoped fixtures across examples), removed
    with the module's temporary root."""
    return Path(tempfile.mkdtemp(dir=_TMP_ROOT[-1]))


# ----------------------------------------------------------------------------- valid sequences


@st.composite
def sequences(draw) -> Sequence:
    n = draw(st.integers(2, 300))
    rate = draw(st.sampled_from([50.0, 100.0, 200.0, 400.0]) | st.floats(10.0, 500.0))
    t0 = draw(st.floats(-1e5, 2e9))
    seed = draw(st.integers(0, 2**32 - 2))
    rng = np.random.default_rng(seed)
    t = t0 + np.arange(n) / rate
    gyro = rng.uniform(-5.0, 5.0, (n, 3))
    g_dir = Rotation.random(random_state=seed).apply([0.0, 0.0, 1.0])
    acc = 9.81 * g_dir + rng.uniform(-1.0, 1.0, (n, 3))
    gt = None
    if draw(st.booleans()):
        m = draw(st.integers(2, 200))
        t_gt = np.sort(rng.uniform(t[0], t[-1], m))
        t_gt = t_gt[np.concatenate([[True], np.diff(t_gt) > 1e-9])]
        if t_gt.shape[0] >= 1:
            q = Rotation.random(t_gt.shape[0], random_state=seed).as_quat().reshape(-1, 4)
            v = rng.normal(size=(t_gt.shape[0], 3)) if draw(st.booleans()) else None
            gt = GroundTruth(t_gt, rng.normal(scale=100.0, size=(t_gt.shape[0], 3)), q, v)
    dev = Rotation.random(n, random_state=seed + 1).as_quat().reshape(-1, 4) if draw(st.booleans()) else None
    extras = draw(
        st.dictionaries(
            st.from_regex(r"\Ax_[a-z0-9_]{1,12}\Z"),
            st.integers(-(2**62), 2**62) | st.floats(allow_nan=False) | st.booleans() | st.lists(st.floats(-1e9, 1e9)),
            max_size=4,
        )
    )
    return Sequence(
        name=draw(st.text(NAME_CHARS, min_size=1, max_size=30).filter(lambda s: s not in (".", ".."))),
        imu=ImuData(t, gyro, acc),
        imu_rate_hz=rate,
        gt=gt,
        device_q_wb_xyzw=dev,
        source=draw(TEXT),
        notes=draw(TEXT),
        attrs=extras,
    )


@SETTINGS
@given(seq=sequences())
def test_write_then_read_is_the_same_sequence(seq):
    seq = validate(seq)
    back = read_sequence(write_sequence(seq, _tmp() / "s.h5"))
    assert (back.name, back.imu_rate_hz) == (seq.name, seq.imu_rate_hz)
    assert (back.source, back.notes) == (_stored(seq.source), _stored(seq.notes))
    for a, b in (
        (back.imu.t_s, seq.imu.t_s),
        (back.imu.gyro_rad_s, seq.imu.gyro_rad_s),
        (back.imu.acc_m_s2, seq.imu.acc_m_s2),
    ):
        np.testing.assert_array_equal(a, b)
    assert (back.gt is None) == (seq.gt is None) and (back.device_q_wb_xyzw is None) == (seq.device_q_wb_xyzw is None)
    if seq.gt is not None:
        np.testing.assert_array_equal(back.gt.t_s, seq.gt.t_s)
        np.testing.assert_array_equal(back.gt.p_w_m, seq.gt.p_w_m)
        np.testing.assert_array_equal(back.gt.q_wb_xyzw, seq.gt.q_wb_xyzw)
        assert (back.gt.v_w_m_s is None) == (seq.gt.v_w_m_s is None)
    if seq.device_q_wb_xyzw is not None:
        np.testing.assert_array_equal(back.device_q_wb_xyzw, seq.device_q_wb_xyzw)
    assert back.attrs == seq.attrs


# ----------------------------------------------------------------------------- invalid files

_DTYPES = ["f8", "f4", "i4", "u1", "?", "c16", "S4"]


@st.composite
def arrays(draw) -> np.ndarray | str:
    """A random array (any shape, dtype, NaN/Inf) or ``"group"`` (a group where a dataset belongs)."""
    if draw(st.integers(0, 12)) == 0:
        return "group"
    dtype = draw(st.sampled_from(_DTYPES))
    shape = tuple(draw(st.lists(st.integers(0, 6), min_size=0, max_size=3)))
    size = int(np.prod(shape)) if shape else 1
    vals = draw(st.lists(st.floats(allow_nan=True, allow_infinity=True, width=32), min_size=size, max_size=size))
    arr = np.asarray(vals, dtype=np.float64).reshape(shape)
    if dtype == "S4":
        return np.asarray(arr.astype(str), dtype="S4")
    with np.errstate(invalid="ignore", over="ignore"):
        return np.nan_to_num(arr, nan=0, posinf=1, neginf=-1).astype(dtype) if dtype[0] in "iu?" else arr.astype(dtype)


_ATTR_VALUES = (
    st.integers(-5, 5)
    | st.floats(allow_nan=True, allow_infinity=True)
    | TEXT
    | st.binary(max_size=12)
    | st.lists(st.integers(0, 3), max_size=3).map(np.asarray)
)


@st.composite
def broken_files(draw) -> dict:
    """The pieces of a sequence file, each either valid-looking or replaced by a random value."""
    n = draw(st.integers(2, 40))
    t = np.arange(n) / 100.0
    good = {
        "imu/t": t,
        "imu/gyro": np.zeros((n, 3)),
        "imu/acc": np.tile([0.0, 0.0, 9.81], (n, 1)),
        "gt/t": t,
        "gt/p": np.zeros((n, 3)),
        "gt/q_xyzw": np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
        "device/q_xyzw": np.tile([0.0, 0.0, 0.0, 1.0], (n, 1)),
    }
    data = {k: (draw(arrays()) if draw(st.booleans()) else v) for k, v in good.items() if draw(st.integers(0, 5))}
    attrs = {"format_version": 1, "imu_rate_hz": 100.0, "name": "s", "notes": "", "source": ""}
    attrs = {k: (draw(_ATTR_VALUES) if draw(st.booleans()) else v) for k, v in attrs.items() if draw(st.integers(0, 6))}
    return {"data": data, "attrs": attrs}


def _write_raw(path: Path, doc: dict) -> Path:
    with h5py.File(path, "w") as f:
        for k, v in doc["attrs"].items():
            if isinstance(v, str):
                v = _stored(v)  # h5py stores no NUL or surrogate in a text attribute
            f.attrs[k] = np.void(v) if isinstance(v, bytes) and b"\x00" in v else v
        for key, arr in doc["data"].items():
            if isinstance(arr, str):
                f.require_group(key)
            else:
                f.create_dataset(key, data=arr)
    return path


@SETTINGS
@given(doc=broken_files())
def test_a_broken_file_is_a_lio_error_or_a_valid_sequence(doc):
    path = _write_raw(_tmp() / "b.h5", doc)
    try:
        seq = read_sequence(path)
    except LioError:
        return
    assert validate(seq).imu.t_s.shape[0] >= 2


@SETTINGS
@given(raw=st.binary(max_size=2000), keep=st.integers(0, 4000))
def test_random_bytes_or_a_cut_file_are_a_lio_error(raw, keep):
    good = write_sequence(validate(_sample_sequence()), _tmp() / "g.h5").read_bytes()
    for blob in (raw, good[:keep], good[:keep] + raw):
        path = _tmp() / "x.h5"
        path.write_bytes(blob)
        with pytest.raises(LioError):
            read_sequence(path)


def _sample_sequence() -> Sequence:
    n = 50
    t = np.arange(n) / 100.0
    return Sequence("s", ImuData(t, np.zeros((n, 3)), np.tile([0.0, 0.0, 9.81], (n, 1))), 100.0)


# ----------------------------------------------------------------------------- text parsers

_CELLS = (
    st.floats(allow_nan=True, allow_infinity=True).map(repr)
    | st.integers(-(10**20), 10**20).map(str)
    | st.sampled_from(["", " ", "nan", "inf", "-", "1e400", "0x10", "1,5", '"1"', "#", "t", "\t"])
    | st.text(max_size=6)
)


@st.composite
def csv_texts(draw) -> bytes:
    """Rows of random cells (numbers mostly) joined by a delimiter, maybe cut, maybe with a header."""
    ncols = draw(st.integers(1, 9))
    rows = draw(st.lists(st.lists(_CELLS, min_size=max(1, ncols - 1), max_size=ncols + 1), max_size=30))
    delim = draw(st.sampled_from([",", ",", ";", " ", "\t"]))
    lines = [delim.join(r) for r in rows]
    if draw(st.booleans()):
        lines.insert(0, delim.join(f"c{i}" for i in range(ncols)))
    text = draw(st.sampled_from(["\n", "\r\n"])).join(lines) + draw(st.sampled_from(["", "\n"]))
    blob = text.encode("utf-8", errors="replace")
    cut = draw(st.integers(0, len(blob)))
    return blob[:cut] if draw(st.booleans()) else blob


@SETTINGS
@given(blob=csv_texts() | st.binary(max_size=300), min_cols=st.integers(1, 8))
def test_read_numeric_csv_gives_a_table_or_a_lio_error(blob, min_cols):
    path = _tmp() / "t.csv"
    path.write_bytes(blob)
    try:
        table = read_numeric_csv(path, min_cols=min_cols)
    except LioError:
        return
    assert table.ndim == 2 and table.shape[1] >= min_cols and np.all(np.isfinite(table))


@SETTINGS
@given(blob=csv_texts() | st.binary(max_size=300))
def test_headed_csv_parsers_give_columns_or_a_lio_error(blob):
    path = _tmp() / "t.csv"
    path.write_bytes(blob)
    for parse in (lambda p: read_header_csv(p, required=()), read_senseins):
        try:
            cols = parse(path)
        except LioError:
            continue
        assert all(np.all(np.isfinite(v)) for v in cols.values())


@SETTINGS
@given(blob=csv_texts() | st.binary(max_size=300))
def test_read_tum_gives_a_trajectory_or_a_lio_error(blob):
    path = _tmp() / "e.tum"
    path.write_bytes(blob)
    try:
        traj = read_tum(path)
    except LioError:
        return
    assert len(traj) >= 1 and np.all(np.diff(traj.t_s) > 0) and np.all(np.isfinite(traj.p_w_m))


@pytest.fixture(scope="module")
def euroc_template(tmp_path_factory) -> Path:
    return write_euroc_seq(tmp_path_factory.mktemp("euroc"), "MH_prop", gt_cols=17, duration_s=3.0)


@settings(SETTINGS, max_examples=max(1, EXAMPLES * 3 // 5))
@given(which=st.sampled_from(["imu0", "state_groundtruth_estimate0"]), blob=csv_texts(), keep_lines=st.integers(0, 700))
def test_euroc_converter_gives_a_sequence_or_a_lio_error(euroc_template, which, blob, keep_lines):
    """A EuRoC folder whose IMU or ground-truth CSV is random text, or the real file cut at any line
    with random text appended."""
    import shutil

    seq_dir = _tmp() / "MH_prop"
    shutil.copytree(euroc_template, seq_dir)
    csv = seq_dir / "mav0" / which / "data.csv"
    lines = csv.read_bytes().splitlines(keepends=True)
    csv.write_bytes(b"".join(lines[:keep_lines]) + blob if keep_lines % 2 else blob)
    try:
        seq = euroc.load("MH_prop", seq_dir, 200.0)
    except LioError:
        return
    assert validate(seq).imu.t_s.shape[0] >= 2
