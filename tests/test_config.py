"""YAML configs into typed dataclasses: unknown keys and wrong types name key and file."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import pytest

from lio.config import PositiveFloat, PositiveInt, Vector3, from_dict, lio_config, load_yaml, to_dict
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
    data: Path | None = None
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


# ------------------------------------------------------------------------------------------------
# the rules of lio_config classes: YAML scalars are taken as written, bounds on the fields


@lio_config
class Rules:
    n: PositiveInt = 1
    x: PositiveFloat = 1.0
    flag: bool = False
    v: Vector3 = (0.0, 0.0, 0.0)
    mode: int | str = 1
    items: tuple[Inner, ...] = ()


@pytest.mark.parametrize(
    "doc, needle",
    [
        ({"n": 3.0}, "n: expected an integer, got 3.0"),
        ({"n": "3"}, "n: expected an integer, got '3'"),
        ({"n": True}, "n: expected an integer, got True"),
        ({"n": 0}, "n: must be >= 1, got 0"),
        ({"x": "1.5"}, "x: expected a number"),
        ({"x": True}, "x: expected a number"),
        ({"x": float("nan")}, "x: must be a finite number"),
        ({"x": float("inf")}, "x: must be a finite number"),
        ({"x": -1}, "x: must be > 0"),
        ({"flag": 1}, "flag: expected true/false"),
        ({"flag": "yes"}, "flag: expected true/false"),
        ({"v": [1, 2]}, "v: expected 3 items, got 2"),
        ({"v": [1, 2, 3, 4]}, "v: expected 3 items, got 4"),
        ({"mode": 1.5}, "mode: expected int | str, got 1.5"),
        ({"items": [{"lr": 1}, {"lrr": 2}]}, "items[1].lrr: unknown key (known: lr, kind)"),
        ({"items": {"lr": 1}}, "items: expected a list"),
        ({"items": [3]}, "items[0]: expected a mapping, got int"),
    ],
)
def test_rules_refuse_with_the_key_path(doc, needle):
    with pytest.raises(LioError) as err:
        from_dict(Rules, doc, where="sec", path="f.yaml")
    assert str(err.value).startswith("f.yaml: sec.") and needle in str(err.value)


def test_rules_accept_yaml_forms():
    cfg = from_dict(Rules, {"n": 2, "x": 3, "v": [1, 2, 3], "mode": "auto", "items": [{"lr": 2}]})
    assert cfg == Rules(n=2, x=3.0, v=(1.0, 2.0, 3.0), mode="auto", items=(Inner(lr=2.0),))
    assert isinstance(cfg.x, float) and isinstance(cfg.v, tuple) and isinstance(cfg.items[0], Inner)
    assert from_dict(Outer, {"data": "a/b"}).data == Path("a/b")
    assert from_dict(Rules, None) == Rules()


def test_construction_and_replace_validate_and_stay_frozen():
    import dataclasses
    import pickle

    with pytest.raises(LioError, match="^n: must be >= 1, got 0$"):
        Rules(n=0)
    with pytest.raises(LioError, match="^nn: unknown key"):
        Rules(nn=1)
    with pytest.raises(LioError, match="^v: expected 3 items"):
        Rules(v=(1.0, 2.0))
    cfg = Rules()
    assert dataclasses.replace(cfg, n=5).n == 5
    with pytest.raises(LioError, match="x: must be > 0"):
        dataclasses.replace(cfg, x=0.0)
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.n = 2
    assert pickle.loads(pickle.dumps(Outer(inner=Inner(lr=2.0)))) == Outer(inner=Inner(lr=2.0))


def test_plain_dataclasses_follow_the_same_rules():
    @dataclass(frozen=True)
    class Plain:
        n: int = 1
        v: tuple[float, float] = (0.0, 0.0)

    assert from_dict(Plain, {"n": 2, "v": [1, 2]}) == Plain(n=2, v=(1.0, 2.0))
    with pytest.raises(LioError, match="n: expected an integer"):
        from_dict(Plain, {"n": 2.0})
    with pytest.raises(LioError, match=r"m: unknown key \(known: n, v\)"):
        from_dict(Plain, {"m": 2})


def test_model_options_use_the_same_layer():
    from network.registry import get_config

    assert get_config("ionext", widths=[8, 16, 32, 64], depths=[1, 1, 1, 1]).widths == (8, 16, 32, 64)
    with pytest.raises(LioError, match=r"model 'ionext': stem_kernel: expected an integer, got 4.0"):
        get_config("ionext", stem_kernel=4.0)
    with pytest.raises(LioError, match=r"model 'resnet_tlio': widthz: unknown key \(known: in_channels"):
        get_config("resnet_tlio", widthz=[1])


@lio_config
class Span:
    lo: float = 0.0
    hi: float = 1.0

    def __post_init__(self) -> None:
        if not self.lo < self.hi:
            raise LioError(f"must exceed lo = {self.lo}, got {self.hi}", field="hi")


@lio_config
class Spans:
    spans: tuple[Span, ...] = ()


def test_cross_field_rules_name_the_nested_key():
    with pytest.raises(LioError) as err:
        from_dict(Spans, {"spans": [{}, {"lo": 2}]}, where="sec", path="f.yaml")
    assert str(err.value) == "f.yaml: sec.spans[1].hi: must exceed lo = 2.0, got 1.0"
    with pytest.raises(LioError) as err:
        Span(lo=2)
    assert str(err.value) == "hi: must exceed lo = 2.0, got 1.0"


def test_yaml_exponent_floats_are_numbers(tmp_path):
    """YAML 1.1 (PyYAML's default) reads ``3e-4`` as a string; lio's configs read it as YAML 1.2 does."""
    f = tmp_path / "c.yaml"
    f.write_text('optim:\n  lr: 3e-4\n  weight_decay: 1E-5\nn: 10\nq: "3e-4"\nbig: 2.0e+3\nneg: -5e2\n')
    data = load_yaml(f)
    assert data["optim"] == {"lr": 3e-4, "weight_decay": 1e-5}
    assert data["n"] == 10 and isinstance(data["n"], int)
    assert data["q"] == "3e-4" and data["big"] == 2000.0 and data["neg"] == -500.0
    from network.train import TrainConfig

    cfg = from_dict(TrainConfig, {"optim": data["optim"]}, path=f)
    assert cfg.optim.lr == 3e-4


def test_yaml_booleans_are_true_and_false_only(tmp_path):
    """YAML 1.1 reads ``off`` / ``on`` / ``yes`` / ``no`` as booleans; lio reads them as YAML 1.2 does:
    ``zupt: {mode: off}`` selects the mode ``off``."""
    f = tmp_path / "c.yaml"
    f.write_text("ekf:\n  zupt:\n    mode: off\n  gating: false\na: on\nb: yes\nc: True\nd: 'no'\n")
    data = load_yaml(f)
    assert data["ekf"] == {"zupt": {"mode": "off"}, "gating": False}
    assert data["a"] == "on" and data["b"] == "yes" and data["c"] is True and data["d"] == "no"
    from filter.ekf import EkfConfig

    cfg = from_dict(EkfConfig, data["ekf"], path=f)
    assert cfg.zupt.mode == "off" and cfg.gating is False


@pytest.mark.parametrize(
    "section,key,value",
    [
        ("optim", "batch_size", 0),
        ("optim", "batch_size", -4),
        ("optim", "lr", -1.0),
        ("optim", "lr", float("nan")),
        ("optim", "weight_decay", -1.0),
        ("optim", "plateau_factor", 1.0),
        ("optim", "max_epochs", -1),
        ("optim", "max_epochs", 0),
        ("data", "num_workers", -1),
        ("trainer", "precision", "bad"),
        ("trainer", "accelerator", "quantum"),
    ],
)
def test_training_values_are_range_checked(tmp_path, section, key, value):
    """Every training value out of its range is one LioError naming the key and the file (not a
    traceback from inside Lightning after the run folder was made)."""
    import yaml

    from network.train import load_train_config

    f = tmp_path / "t.yaml"
    f.write_text(yaml.safe_dump({"model": {"name": "ionext"}, section: {key: value}}))
    with pytest.raises(LioError, match=rf"t\.yaml: {section}\.{key}"):
        load_train_config(f)


def test_base_composes_and_overrides_merge_key_by_key(tmp_path):
    from lio.config import load_yaml

    (tmp_path / "parent.yaml").write_text("a: {x: 1, y: 2}\nb: [1, 2]\n")
    (tmp_path / "child.yaml").write_text("base: parent.yaml\na: {y: 3}\nb: [4]\n")
    assert load_yaml(tmp_path / "child.yaml") == {"a": {"x": 1, "y": 3}, "b": [4]}
    (tmp_path / "shipped.yaml").write_text("base: small\noptim: {lr: 3e-4}\n")  # a shipped name as the base
    doc = load_yaml(tmp_path / "shipped.yaml")
    assert doc["optim"]["lr"] == 3e-4 and doc["optim"]["max_epochs"] == load_yaml("small")["optim"]["max_epochs"]
    (tmp_path / "loop.yaml").write_text("base: loop.yaml\n")
    with pytest.raises(LioError, match="includes itself"):
        load_yaml(tmp_path / "loop.yaml")
    (tmp_path / "missing.yaml").write_text("base: nowhere\n")
    with pytest.raises(LioError, match=r"missing.yaml: base: no such config file or shipped config 'nowhere'"):
        load_yaml(tmp_path / "missing.yaml")


def test_set_overrides_read_yaml_values_and_refuse_malformed_ones():
    from lio.config import apply_overrides

    doc = apply_overrides({"optim": {"lr": 1.0, "seed": 0}}, ["optim.lr=3e-4", "model.options.widths=[8, 16]"])
    assert doc == {"optim": {"lr": 3e-4, "seed": 0}, "model": {"options": {"widths": [8, 16]}}}
    for bad in ("optim.lr", "=3", "optim..lr=1", "a=[1,"):
        with pytest.raises(LioError, match="--set"):
            apply_overrides({}, [bad])


def test_duplicate_keys_are_refused_with_their_line(tmp_path):
    from lio.config import load_yaml

    f = tmp_path / "dup.yaml"
    f.write_text("ekf: {a: 1}\nsmoother: {}\nekf: {b: 2}\n")
    with pytest.raises(LioError, match=r"dup.yaml: duplicate key 'ekf' at line 3"):
        load_yaml(f)


def test_shipped_configs_by_name_and_lio_configs(capsys):
    from lio.cli import main
    from lio.resources import config_file, configs_dir, shipped_config_names

    names = shipped_config_names()
    assert {"small", "ionext", "demo", "tune/default", "benchmarks/euroc", "models/ctin"} <= set(names)
    assert config_file("tune/stance") == configs_dir() / "tune" / "stance.yaml"
    assert config_file("../small") == Path("../small")  # no escape from the package's folder
    with pytest.raises(SystemExit) as e:
        main(["configs", "small"])
    assert e.value.code in (0, None) and capsys.readouterr().out == (configs_dir() / "small.yaml").read_text()
    with pytest.raises(SystemExit) as e:
        main(["configs", "nope"])
    assert e.value.code == 2 and "no shipped configuration" in capsys.readouterr().err
