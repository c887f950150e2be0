"""Issue 27, item 7: a sequence file carries a SHA-256 content digest (``content_sha256``) over every dataset
and attribute; a damaged or tampered file is refused on read with a :class:`LioError`, including the damage
HDF5's Fletcher-32 cannot see."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest

from lio.data.sequence import (
    DIGEST_ATTR,
    FORMAT_VERSION,
    content_digest,
    read_header,
    read_sequence,
    write_sequence,
)
from lio.data.simulator import simulate_sequence
from lio.errors import LioError

DIGEST_MSG = "content digest does not match: the file is damaged or was changed after writing; reconvert it"


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> Path:
    """A simulated 12 s walk with every optional dataset (ground-truth velocity, device orientation, stance)."""
    seq = simulate_sequence("walk", 12.0, seed=1)
    stance = (np.arange(len(seq.imu)) % 50 < 20).astype(np.uint8)
    return write_sequence(seq.replace(stance_labels=stance), tmp_path_factory.mktemp("digest") / "walk.h5")


def _copy(good: Path, tmp_path: Path, name: str = "bad.h5") -> Path:
    return Path(shutil.copy(good, tmp_path / name))


def _datasets(path: Path) -> list[str]:
    names: list[str] = []
    with h5py.File(path, "r") as f:
        f.visititems(lambda k, obj: names.append(k) if isinstance(obj, h5py.Dataset) else None)
    return sorted(names)


def _refused(path: Path, match: str = DIGEST_MSG) -> LioError:
    with pytest.raises(LioError) as err:
        read_sequence(path)
    assert match in str(err.value) and str(path) in str(err.value), str(err.value)
    assert "\n" not in str(err.value)
    return err.value


def _flip_bit(x: float, bit: int = 0) -> float:
    """``x`` with bit ``bit`` of its float64 mantissa inverted (0: the last one)."""
    u = np.array([x], dtype="<f8").view("<u8")
    u ^= np.uint64(1 << bit)
    return float(u.view("<f8")[0])


def test_an_untouched_file_reads_and_carries_its_digest(good):
    seq = read_sequence(good)
    assert seq.stance_labels is not None and seq.gt is not None and seq.gt.v_w_m_s is not None
    assert seq.device_q_wb_xyzw is not None and DIGEST_ATTR not in seq.attrs
    with h5py.File(good, "r") as f:
        assert int(f.attrs["format_version"]) == FORMAT_VERSION == 2
        stored = f.attrs[DIGEST_ATTR]
        assert isinstance(stored, str) and len(stored) == 64 and stored == content_digest(f)
        assert all(f[k].fletcher32 for k in _datasets(good))
    assert read_header(good)["name"] == "walk"


def test_rewriting_what_was_read_gives_the_same_digest(good, tmp_path):
    again = write_sequence(read_sequence(good), tmp_path / "again.h5")
    with h5py.File(good, "r") as a, h5py.File(again, "r") as b:
        assert a.attrs[DIGEST_ATTR] == b.attrs[DIGEST_ATTR]


def test_four_zero_bytes_of_gt_p_that_fletcher_misses_are_refused(good, tmp_path):
    """0.0 -> 2.1e-314: the low four bytes 0x00 -> 0xFF; Fletcher-32 sums 16-bit words modulo 65535 and
    cannot tell 0x0000 from 0xFFFF."""
    bad = _copy(good, tmp_path)
    with h5py.File(bad, "r") as f:
        assert f["gt/p"][0, 0] == 0.0
        offset = f["gt/p"].id.get_chunk_info(0).byte_offset  # row 0, column 0: the chunk's first 8 bytes
    raw = bytearray(bad.read_bytes())
    assert raw[offset : offset + 8] == bytes(8)
    raw[offset : offset + 4] = b"\xff" * 4
    bad.write_bytes(bytes(raw))
    with h5py.File(bad, "r") as f:  # Fletcher-32 passes: HDF5 reads the damaged value without complaint
        assert f["gt/p"][0, 0] == pytest.approx(2.1e-314, rel=0.01)
    _refused(bad)


@pytest.mark.parametrize("bit", [0, 32])  # 2**-53 and 2**-21 (0.625 -> 0.6250004768) at t = 0.625 s
def test_a_bit_flipped_in_imu_t_is_refused(good, tmp_path, bit):
    bad = _copy(good, tmp_path)
    with h5py.File(bad, "r+") as f:  # through HDF5, so the chunk's Fletcher-32 is recomputed
        t = f["imu/t"][()]
        row = int(np.flatnonzero(t == 0.625)[0])
        t[row] = _flip_bit(t[row], bit)
        assert t[row] != 0.625 and abs(t[row] - 0.625) < 5e-7
        f["imu/t"][row] = t[row]
    _refused(bad)


def test_a_low_bit_flipped_in_any_dataset_is_refused(good, tmp_path):
    names = _datasets(good)
    assert {"imu/t", "imu/gyro", "imu/acc", "imu/stance", "gt/t", "gt/p", "gt/q_xyzw", "gt/v", "device/q_xyzw"} <= set(
        names
    )
    for name in names:
        bad = _copy(good, tmp_path, f"{name.replace('/', '_')}.h5")
        with h5py.File(bad, "r+") as f:
            data = f[name][()]
            flat = data.reshape(-1)
            i = flat.size // 2 + 1
            flat[i] = 1 - flat[i] if data.dtype == np.uint8 else _flip_bit(float(flat[i]))
            f[name][...] = data
        _refused(bad)


NOISE_KEYS = [
    "gyro_noise_density_rad_s_sqrthz",
    "acc_noise_density_m_s2_sqrthz",
    "gyro_bias_rw_rad_s2_sqrthz",
    "acc_bias_rw_m_s3_sqrthz",
]


@pytest.mark.parametrize("key", NOISE_KEYS)
@pytest.mark.parametrize("change", ["times 7.5", "low bit"])
def test_a_changed_noise_density_is_refused(good, tmp_path, key, change):
    bad = _copy(good, tmp_path)
    with h5py.File(bad, "r+") as f:
        noise = json.loads(f.attrs["imu_noise"])
        noise[key] = noise[key] * 7.5 if change == "times 7.5" else _flip_bit(noise[key])
        f.attrs["imu_noise"] = json.dumps(noise)
    _refused(bad)


@pytest.mark.parametrize(
    "where,key,value",
    [
        ("/", "imu_error_model", None),  # the simulator's full noise model: one figure changed
        ("/", "notes", "edited"),
        ("/", "source", "elsewhere"),
        ("/", "imu_rate_hz", _flip_bit(200.0)),
        ("imu", "imu_rate_hz", 400.0),
        ("/", "added_later", 1.0),
        ("gt/p", "units", "mm"),
    ],
)
def test_a_changed_or_added_attribute_is_refused(good, tmp_path, where, key, value):
    bad = _copy(good, tmp_path)
    with h5py.File(bad, "r+") as f:
        if key == "imu_error_model":
            model = json.loads(f.attrs[key])
            model["gyro_bias_correlation_time_s"] *= 7.5
            value = json.dumps(model)
        f[where].attrs[key] = value
    _refused(bad)


def test_a_removed_attribute_or_an_added_dataset_is_refused(good, tmp_path):
    bad = _copy(good, tmp_path)
    with h5py.File(bad, "r+") as f:
        del f.attrs["imu_error_model"]
    _refused(bad)
    bad = _copy(good, tmp_path, "extra.h5")
    with h5py.File(bad, "r+") as f:
        f.create_dataset("extra/x", data=np.arange(4.0), chunks=(4,), fletcher32=True)
    _refused(bad)


def test_a_dataset_rewritten_without_its_checksum_is_refused(good, tmp_path):
    bad = _copy(good, tmp_path)
    with h5py.File(bad, "r+") as f:
        acc = f["imu/acc"][()]
        del f["imu/acc"]
        f.create_dataset("imu/acc", data=acc)  # same values, contiguous, no Fletcher-32
        assert not f["imu/acc"].fletcher32
    err = _refused(bad, "stored without its Fletcher-32 checksum")
    assert err.field == "imu/acc"


def test_a_removed_digest_is_refused(good, tmp_path):
    bad = _copy(good, tmp_path)
    with h5py.File(bad, "r+") as f:
        del f.attrs[DIGEST_ATTR]
    err = _refused(bad, "reconvert it")
    assert err.field == DIGEST_ATTR and "missing" in str(err)
    with pytest.raises(LioError, match=DIGEST_ATTR):
        read_header(bad)


@pytest.mark.parametrize("digest", ["0" * 64, "not hex", b"\xff"])
def test_a_replaced_digest_is_refused(good, tmp_path, digest):
    bad = _copy(good, tmp_path)
    with h5py.File(bad, "r+") as f:
        f.attrs[DIGEST_ATTR] = np.void(digest) if isinstance(digest, bytes) else digest
    _refused(bad)


def test_a_version_1_file_is_refused_as_written_by_an_older_lio(good, tmp_path):
    old = _copy(good, tmp_path, "v1.h5")
    with h5py.File(old, "r+") as f:  # what lio wrote before the digest
        f.attrs["format_version"] = 1
        del f.attrs[DIGEST_ATTR]
    for reader in (read_sequence, read_header):
        with pytest.raises(LioError) as err:
            reader(old)
        msg = str(err.value)
        assert err.value.field == "format_version" and str(old) in msg, msg
        assert "older lio" in msg and "lio convert" in msg, msg


def test_random_raw_bit_flips_in_stored_data_are_lio_errors(good, tmp_path):
    """A bit flipped at a random offset inside a dataset's stored chunk bytes: refused by Fletcher-32 (the
    dataset named) or by the digest, always a LioError, never a bare HDF5 exception."""
    rng = np.random.default_rng(7)
    raw = good.read_bytes()
    with h5py.File(good, "r") as f:
        chunks = [(k, f[k].id.get_chunk_info(i)) for k in _datasets(good) for i in range(f[k].id.get_num_chunks())]
    for n in range(40):
        name, info = chunks[int(rng.integers(len(chunks)))]
        offset = info.byte_offset + int(rng.integers(info.size))
        bad = bytearray(raw)
        bad[offset] ^= 1 << int(rng.integers(8))
        path = tmp_path / f"flip{n}.h5"
        path.write_bytes(bytes(bad))
        with pytest.raises(LioError) as err:
            read_sequence(path)
        msg = str(err.value)
        assert "checksum" in msg or DIGEST_MSG in msg, msg
