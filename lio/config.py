"""Configuration is data: YAML files validated into typed, frozen dataclasses.

:func:`from_dict` walks a dataclass's fields recursively (nested dataclasses, ``list``/
``tuple`` of items, ``Optional``, ``Literal``, ``bool``/``int``/``float``/``str``/``Path``)
and raises :class:`~lio.errors.LioError` naming the offending key path and the file for an
unknown key, a wrong type or a value outside a ``Literal``'s choices.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from pathlib import Path
from typing import Any, TypeVar

from lio.errors import LioError

T = TypeVar("T")


def _fail(msg: str, where: str, path: str | None):
    raise LioError(msg, path=path, field=where or None)


def _convert(tp: Any, value: Any, where: str, path: str | None) -> Any:
    origin = typing.get_origin(tp)
    args = typing.get_args(tp)
    if tp is Any:
        return value
    if origin in (typing.Union, types.UnionType):
        if value is None and type(None) in args:
            return None
        errors = []
        for a in args:
            if a is type(None):
                continue
            try:
                return _convert(a, value, where, path)
            except LioError as exc:
                errors.append(str(exc))
        _fail(f"{value!r} does not match {tp}", where, path)
    if origin is typing.Literal:
        if value not in args:
            _fail(f"must be one of {list(args)}, got {value!r}", where, path)
        return value
    if dataclasses.is_dataclass(tp):
        return from_dict(tp, value, where=where, path=path)
    if origin in (list, tuple):
        if not isinstance(value, (list, tuple)):
            _fail(f"expected a list, got {type(value).__name__}", where, path)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                _fail(f"expected {len(args)} items, got {len(value)}", where, path)
            return tuple(_convert(a, v, f"{where}[{i}]", path) for i, (a, v) in enumerate(zip(args, value)))
        item = args[0] if args else Any
        out = [_convert(item, v, f"{where}[{i}]", path) for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin is dict:
        if not isinstance(value, dict):
            _fail(f"expected a mapping, got {type(value).__name__}", where, path)
        return dict(value)
    if tp is bool:
        if not isinstance(value, bool):
            _fail(f"expected true/false, got {value!r}", where, path)
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            _fail(f"expected an integer, got {value!r}", where, path)
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            _fail(f"expected a number, got {value!r}", where, path)
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            _fail(f"expected a string, got {value!r}", where, path)
        return value
    if tp is Path:
        if not isinstance(value, (str, Path)):
            _fail(f"expected a path, got {value!r}", where, path)
        return Path(value)
    return value


def from_dict(cls: type[T], data: Any, *, where: str = "", path: str | Path | None = None) -> T:
    """Build dataclass ``cls`` from a mapping; unknown keys and wrong types are errors."""
    p = None if path is None else str(path)
    if data is None:
        data = {}
    if not isinstance(data, dict):
        _fail(f"expected a mapping, got {type(data).__name__}", where, p)
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init}
    for key in data:
        if key not in fields:
            name = f"{where}.{key}" if where else str(key)
            _fail(f"unknown key (known: {', '.join(fields)})", name, p)
    kwargs = {}
    for name, value in data.items():
        sub = f"{where}.{name}" if where else name
        kwargs[name] = _convert(hints[name], value, sub, p)
    try:
        return cls(**kwargs)
    except TypeError as exc:
        _fail(str(exc), where, p)
    except LioError as exc:
        if exc.path is None and p is not None:
            raise LioError(str(exc), path=p) from None
        raise


def to_dict(obj: Any) -> Any:
    """Plain YAML/JSON-ready form of a (nested) config dataclass."""
    if dataclasses.is_dataclass(obj):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


def load_yaml(path: str | Path) -> dict:
    """Read a YAML mapping; :class:`LioError` for a missing file or a syntax error."""
    import yaml

    path = Path(path)
    if path.is_dir():
        raise LioError("is a folder, not a YAML config file", path=path)
    if not path.is_file():
        raise LioError("no such config file", path=path)
    try:
        data = yaml.safe_load(path.read_text())
    except UnicodeDecodeError:
        raise LioError("not a text file; expected a YAML config", path=path) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        raise LioError(f"invalid YAML{line}", path=path) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise LioError("top level must be a mapping", path=path)
    return data


def load_config(cls: type[T], path: str | Path, overrides: dict | None = None) -> T:
    """Load YAML ``path`` into dataclass ``cls``; ``overrides`` (nested dict) win over the file."""
    data = load_yaml(path)
    if overrides:
        data = _merge(data, overrides)
    return from_dict(cls, data, path=path)


def _merge(base: dict, over: dict) -> dict:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out.get(k) or {}, v) if isinstance(v, dict) else v
    return out
