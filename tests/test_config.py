"""YAML configs into typed dataclasses: unknown keys and wrong types name key and file."""

from __future__ import annotations

from dataclasses import field
from pathlib import Path
from typing import Literal, Optional

import pytest

from lio.config import from_dict, lio_config, load_yaml, to_dict
from lio.errors import LioError


@lio_config
class Inner:
    lr: float = 1e-4
    kind: Literal["a", "b"] = "a"


@lio_config
class Outer:
    name: str = "x"
    epochs: int = 3
    widths: tuple[int, ...] = (1, 2)
    data: Optional[Path] = None
    inner: Inner = field(default_factory=Inner)


def test_load_nested_with_overrides(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("name: run\nwidths: [4, 8]\ninner:\n  lr: 1\n  kind: b\n")
    data = load_yaml(f)
    cfg = from_dict(Outer, {**data, "epochs": 7, "inner": {**data["inner"], "kind": "a"}}, path=f)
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
        from_dict(Outer, load_yaml(f), path=f)
    assert needle in str(err.value) and str(f) in str(err.value)


def test_missing_file(tmp_path):
    with pytest.raises(LioError, match="no such config file"):
        load_yaml(tmp_path / "nope.yaml")
