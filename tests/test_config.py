"""YAML configs into typed dataclasses: unknown keys and wrong types name key and file."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import pytest

from lio.config import load_config, to_dict
from lio.errors import LioError


@dataclass(frozen=True)
class Inner:
    lr: float = 1e-4
    kind: Literal["a", "b"] = "a"


@dataclass(frozen=True)
class Outer:
    name: str = "x"
    epochs: int = 3
    widths: tuple[int, ...] = (1, 2)
    data: Optional[Path] = None
    inner: Inner = field(default_factory=Inner)


def test_load_nested_with_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("name: run\nwidths: [4, 8]\ninner:\n  lr: 1\n  kind: b\n")
    cfg = load_config(Outer, f, overrides={"epochs": 7, "inner": {"kind": "a"}})
    assert cfg == Outer(name="run", epochs=7, widths=(4, 8), inner=Inner(lr=1.0, kind="a"))
    assert to_dict(cfg)["inner"] == {"lr": 1.0, "kind": "a"}


@pytest.mark.parametrize(
    "text, needle",
    [
        ("epochz: 3\n", "epochz: unknown key"),
        ("inner:\n  lrr: 3\n", "inner.lrr: unknown key"),
        ("epochs: three\n", "epochs: expected an integer"),
        ("inner:\n  kind: c\n", "inner.kind: must be one of"),
        ("widths: [1, x]\n", "widths[1]: expected an integer"),
        ("name: [unclosed\n", "invalid YAML at line"),
        ("- 1\n- 2\n", "top level must be a mapping"),
    ],
)
def test_errors_name_key_and_file(tmp_path, text, needle):
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(LioError) as err:
        load_config(Outer, f)
    assert needle in str(err.value) and str(f) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(LioError, match="no such config file"):
        load_config(Outer, tmp_path / "nope.yaml")
