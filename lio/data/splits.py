"""``splits.json``: ``{"train": [...], "val": [...], "test": [...]}`` (+ ``"method"``)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from lio.errors import LioError
from lio.outputs import atomic_write_json

SPLIT_NAMES = ("train", "val", "test")


def random_split(names: list[str], seed: int = 0, ratios: tuple[int, int, int] = (8, 1, 1)) -> dict[str, list[str]]:
    """Seeded random ``train:val:test`` split (the paper's 8:1:1 by default).

    With at least 3 sequences every split gets at least one; order within a split is sorted.
    """
    names = sorted(names)
    n = len(names)
    perm = np.random.default_rng(seed).permutation(n)
    total = sum(ratios)
    n_val = int(round(n * ratios[1] / total))
    n_test = int(round(n * ratios[2] / total))
    if n >= 3:
        n_val, n_test = max(n_val, 1), max(n_test, 1)
    n_train = n - n_val - n_test
    picked = [names[i] for i in perm]
    return {
        "train": sorted(picked[:n_train]),
        "val": sorted(picked[n_train : n_train + n_val]),
        "test": sorted(picked[n_train + n_val :]),
    }


def cv_folds(names: list[str], k: int, seed: int = 0) -> list[list[str]]:
    """``names`` in ``k`` seeded folds of near-equal size (a permutation dealt round-robin; each fold sorted).
    Needs ``2 <= k <= len(names)``."""
    names = sorted(names)
    if not 2 <= k <= len(names):
        raise LioError(f"need 2 <= folds <= {len(names)} (the sequences to fold), got {k}", field="folds")
    perm = np.random.default_rng(seed).permutation(len(names))
    return [sorted(names[i] for i in perm[f::k]) for f in range(k)]


def write_splits(out_dir: Path, splits: dict[str, list[str]], method: str) -> Path:
    """Write ``splits.json`` recording how the lists were made (``method``)."""
    doc: dict[str, list[str] | str] = {k: list(splits.get(k, [])) for k in SPLIT_NAMES}
    doc["method"] = method
    path = Path(out_dir) / "splits.json"
    return atomic_write_json(path, doc)


def read_splits(data_dir: str | Path) -> dict[str, list[str]]:
    """Read ``splits.json`` of a data set folder; :class:`LioError` if absent or malformed."""
    path = Path(data_dir) / "splits.json"
    if not path.is_file():
        raise LioError("no splits.json in the data set folder", path=path)
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise LioError(f"not valid JSON ({exc.msg}, line {exc.lineno})", path=path) from None
    out = {}
    for k in SPLIT_NAMES:
        v = doc.get(k, [])
        if not isinstance(v, list) or not all(isinstance(s, str) for s in v):
            raise LioError("must be a list of sequence names", path=path, field=k)
        out[k] = v
    return out


def split_files(data_dir: str | Path, split: str) -> list[Path]:
    """The ``.h5`` files that ``splits.json`` of ``data_dir`` lists under ``split``; :class:`LioError`
    if the split is not one of ``SPLIT_NAMES``, the folder or a listed file is missing or the split is empty."""
    data_dir = Path(data_dir)
    if split not in SPLIT_NAMES:
        raise LioError(f"unknown split {split!r}; choose one of {', '.join(SPLIT_NAMES)}", field="--split")
    if not data_dir.is_dir():
        raise LioError("data folder does not exist", path=data_dir)
    names = read_splits(data_dir).get(split)
    if not names:
        raise LioError(f"split {split!r} is empty", path=data_dir / "splits.json")
    files = [data_dir / f"{n}.h5" for n in names]
    for n, f in zip(names, files, strict=True):
        if not f.is_file():
            raise LioError(f"splits.json lists {n!r} but {f.name} is missing", path=data_dir)
    return files
