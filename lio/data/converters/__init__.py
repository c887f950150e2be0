"""Converters from public data set layouts to canonical sequences.

Each format is a module in this package exposing:

* ``DESCRIPTION: str`` — one line for ``lio convert --help``;
* ``discover(src: Path) -> list[tuple[str, Path]]`` — the sequences under ``src``
  as (canonical name, path of that sequence's files); raises ``LioError`` if none;
* ``load(name: str, path: Path, imu_rate_hz: float) -> Sequence`` — one sequence in
  canonical form (body frame, SI units, ``q_xyzw``, uniform IMU);
* ``official_splits(src: Path, names: list[str]) -> dict[str, list[str]] | None`` — the
  data set's own lists where they exist, else ``None`` (then a seeded 8:1:1 split);
* optionally ``OPTIONS: tuple[str, ...]`` — keyword options (``lio convert``'s format options,
  e.g. ``imu_topic``) that its ``discover`` and ``load`` take as ``**options``.

:func:`convert` drives any of them and writes the folder atomically. The resampler fills raw IMU
gaps by linear interpolation; a gap of ``WARN_GAP_S`` (1 s) or more is a warning on stderr and a
sentence in the sequence's ``notes``, and a gap longer than ``max_gap_s`` (``--max-gap``, default
``MAX_GAP_S`` = 5 s) refuses the conversion, naming the sequence and the gap: seconds of invented
IMU would corrupt training and filtering silently. Split such a recording at the gap, or raise
``--max-gap`` (``inf`` accepts every gap) to keep it whole.
"""

from __future__ import annotations

import importlib
from pathlib import Path
from types import ModuleType

from lio.data.resample import MAX_GAP_S, check_rate_hz
from lio.data.sequence import Sequence, check_name, write_sequence
from lio.data.splits import random_split, write_splits
from lio.errors import LioError
from lio.outputs import WriteError, atomic_output_dir, check_free_space, check_new_output_dir, os_error_text

#: format name -> module (imported lazily).
FORMATS: dict[str, str] = {
    "ronin": "lio.data.converters.ronin",
    "ridi": "lio.data.converters.ridi",
    "oxiod": "lio.data.converters.oxiod",
    "tlio": "lio.data.converters.tlio",
    "rnin": "lio.data.converters.rnin",
    "imunet": "lio.data.converters.imunet",
    "euroc": "lio.data.converters.euroc",
    "tumvi": "lio.data.converters.tumvi",
    "pyshoe": "lio.data.converters.pyshoe",
    "csv": "lio.data.converters.csv",
    "rosbag": "lio.data.converters.rosbag",
}


def get_converter(fmt: str) -> ModuleType:
    """The converter module of format ``fmt``; :class:`LioError` for an unknown name."""
    if fmt not in FORMATS:
        raise LioError(f"unknown format {fmt!r}; choose one of: {', '.join(FORMATS)}")
    return importlib.import_module(FORMATS[fmt])


def _nbytes(seq) -> int:
    """Bytes of a sequence's arrays (about its ``.h5`` size)."""
    arrays = [seq.imu.t_s, seq.imu.gyro_rad_s, seq.imu.acc_m_s2, seq.device_q_wb_xyzw]
    if seq.gt is not None:
        arrays += [seq.gt.t_s, seq.gt.p_w_m, seq.gt.q_wb_xyzw, seq.gt.v_w_m_s]
    return sum(int(a.nbytes) for a in arrays if a is not None)


def write_dataset(
    out_dir: str | Path, sequences, *, splits_fn, total: int | None = None, progress: bool = True, desc: str = "writing"
) -> Path:
    """Write an iterable of sequences and ``splits.json`` into ``out_dir``, atomically.

    Files go to a hidden sibling folder first, which is renamed to ``out_dir`` only when
    everything succeeded; on any error or interrupt it is removed, so no half-written
    data set is ever left behind. ``splits_fn(names) -> (splits, method)``.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    with atomic_output_dir(out_dir) as tmp:
        names: list[str] = []
        for seq in tqdm(sequences, total=total, desc=desc, unit="seq", disable=not progress):
            if seq.name in names:
                raise LioError(f"two sequences map to the same name {seq.name!r}", path=out_dir)
            check_free_space(tmp, 1.1 * _nbytes(seq) + 1e6, f"{seq.name}.h5", path=out_dir)
            try:
                write_sequence(seq, tmp / f"{seq.name}.h5")
            except WriteError as exc:  # a full disk, a write error
                raise LioError(f"cannot write {seq.name}.h5: {exc.reason}", path=out_dir) from None
            except LioError as exc:  # name the sequence, not the hidden temporary file
                msg = str(exc).split(": ", 1)[-1] if exc.path else str(exc)
                where = f"{seq.name} ({seq.source})" if seq.source else seq.name
                raise LioError(msg, path=where) from None
            except OSError as exc:  # a full disk, a write error
                raise LioError(f"cannot write {seq.name}.h5: {os_error_text(exc)}", path=out_dir) from None
            names.append(seq.name)
        if not names:
            raise LioError("no sequences were written", path=out_dir)
        splits, method = splits_fn(names)
        write_splits(tmp, splits, method)
    return out_dir


def check_gaps(seq: Sequence, max_gap_s: float) -> Sequence:
    """``seq`` unless one of its raw IMU gaps (``imu_gaps_s``) is longer than ``max_gap_s``: then
    :class:`LioError` naming the sequence, the gap and the ``--max-gap`` option."""
    too_long = [(float(a), float(b)) for a, b in seq.attrs.get("imu_gaps_s", []) if b - a > max_gap_s]
    if too_long:
        a, b = max(too_long, key=lambda g: g[1] - g[0])
        raise LioError(
            f"IMU gap of {b - a:.3g} s at t = {a:.3f} s is longer than --max-gap {max_gap_s:g} s; "
            "split the recording there, or raise --max-gap to fill it by interpolation",
            path=f"{seq.name} ({seq.source})" if seq.source else seq.name,
        )
    return seq


def format_options(mod: ModuleType, fmt: str, options: dict | None) -> dict:
    """The options given (``None`` values dropped) that format ``fmt`` takes; :class:`LioError` for another."""
    given = {k: v for k, v in (options or {}).items() if v is not None}
    unknown = sorted(set(given) - set(getattr(mod, "OPTIONS", ())))
    if unknown:
        flag = "--" + unknown[0].replace("_", "-")
        raise LioError(f"does not apply to format {fmt!r}", field=flag)
    return given


def convert(
    fmt: str,
    src: str | Path,
    out_dir: str | Path,
    *,
    imu_rate_hz: float = 200.0,
    seed: int = 0,
    progress: bool = True,
    max_gap_s: float = MAX_GAP_S,
    options: dict | None = None,
) -> Path:
    """Convert the data set at ``src`` (format ``fmt``) into canonical files in ``out_dir``; a raw
    IMU gap longer than ``max_gap_s`` refuses it (module docstring); ``options``: the format's own
    keyword options (its ``OPTIONS``)."""
    mod = get_converter(fmt)
    opts = format_options(mod, fmt, options)
    imu_rate_hz = check_rate_hz(imu_rate_hz, field="--rate")
    if not max_gap_s > 0:  # inf allowed: accept every gap
        raise LioError(f"must be a number of seconds > 0, got {max_gap_s:g}", field="--max-gap")
    src = Path(src)
    if not src.exists():
        raise LioError("no such file or folder", path=src)
    check_new_output_dir(Path(out_dir))
    items = mod.discover(src, **opts)
    if not items:
        raise LioError(f"no {fmt} sequences found", path=src)
    for name, path in items:  # a name derived from a folder or file name: refused before any work
        check_name(name, path)

    def sequences():
        for name, path in items:
            yield check_gaps(mod.load(name, path, imu_rate_hz, **opts), max_gap_s)

    def splits_fn(names):
        official = mod.official_splits(src, names)
        if official is not None:
            return official, f"official lists of the {fmt} data set"
        return random_split(names, seed=seed), f"random 8:1:1, seed {seed}"

    return write_dataset(
        out_dir, sequences(), splits_fn=splits_fn, total=len(items), progress=progress, desc=f"convert {fmt}"
    )
