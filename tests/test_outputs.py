"""Atomic files (lio.outputs.atomic_path / atomic_write): whole or not at all."""

from __future__ import annotations

import json

import pytest

from lio.outputs import atomic_path, atomic_write, atomic_write_json, atomic_write_text


def test_write_replaces_the_file_only_when_complete(tmp_path):
    path = tmp_path / "sub" / "a.txt"
    atomic_write_text(path, "one\n")
    assert path.read_text() == "one\n"
    with pytest.raises(RuntimeError):
        with atomic_write(path) as fh:
            fh.write("two, half written")
            raise RuntimeError("interrupted")
    assert path.read_text() == "one\n"
    assert [p.name for p in path.parent.iterdir()] == ["a.txt"]  # no temporary file left


def test_atomic_path_keeps_the_suffix_and_json_is_indented(tmp_path):
    with atomic_path(tmp_path / "fig.png") as tmp:
        assert tmp.suffix == ".png" and tmp.name.startswith(".lio-") and tmp.parent == tmp_path
        tmp.write_bytes(b"png")
    assert (tmp_path / "fig.png").read_bytes() == b"png"
    atomic_write_json(tmp_path / "m.json", {"a": 1})
    assert (tmp_path / "m.json").read_text() == json.dumps({"a": 1}, indent=2) + "\n"
    with pytest.raises(ValueError):
        with atomic_path(tmp_path / "never.bin"):
            raise ValueError("before the writer created the file")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["fig.png", "m.json"]
