"""Configuration is data: YAML mappings validated into typed, frozen dataclasses (pydantic).

A config class is declared with :func:`lio_config` and states its rules on the fields::

    @lio_config
    class WindowConfig:
        window_s: PositiveFloat = 1.0
        orientation_source: Literal["gt", "device"] = "gt"
        b_g_rad_s: tuple[float, float, float] = (0.0, 0.0, 0.0)

Rules, the same for YAML (:func:`from_dict`) and for direct construction: an unknown key is an
error; ``int``, ``bool`` and ``str`` take only their own type (``3.0``, ``"3"``, ``1`` or
``yes`` are refused), ``float`` takes ints too; floats must be finite; lists are accepted for tuple
fields and strings for ``Path`` fields; nested config classes take mappings. Every violation
raises one :class:`~lio.errors.LioError` naming the key path (``optim.batch_size``,
``datasets[0].split``) and the file. Cross-field rules live in ``__post_init__`` and raise
:class:`~lio.errors.LioError` naming their field; from YAML it is reported under the config's key
path (``trainer.threads``).

A plain ``dataclasses.dataclass`` given to :func:`from_dict` gets the same rules on its own fields.
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import types
import typing
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Annotated, Any, TypeVar, cast

import pydantic
import typing_extensions
from pydantic import ConfigDict, Field, TypeAdapter, ValidationError
from pydantic_core import PydanticCustomError

from lio.errors import LioError

T = TypeVar("T")

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegativeFloat = Annotated[float, Field(ge=0)]
PositiveInt = Annotated[int, Field(ge=1)]
NonNegativeInt = Annotated[int, Field(ge=0)]
Probability = Annotated[float, Field(ge=0, le=1)]
Vector3 = tuple[float, float, float]

_CONFIG = ConfigDict(extra="forbid", allow_inf_nan=False)
_STRICT_SCALARS = ("int", "bool", "str", "float")


def _yaml_rules(schema: Any) -> None:
    """Make a pydantic core schema follow the rules above, in place: strict scalars (lax
    pydantic would turn ``"3"`` or ``3.0`` into 3 and ``"yes"`` into True), unknown keys refused."""
    if isinstance(schema, dict):
        kind = schema.get("type")
        if kind in _STRICT_SCALARS:
            schema["strict"] = True
        elif kind == "dataclass-args":
            schema["extra_behavior"] = "forbid"
        for key, value in schema.items():
            if key not in ("metadata", "serialization", "default"):
                _yaml_rules(value)
    elif isinstance(schema, list):
        for item in schema:
            _yaml_rules(item)


def _core_schema_hook(cls: type, source: Any, handler: Any) -> Any:
    schema = handler(source)
    _yaml_rules(schema)
    return schema


class _PlainDataclassRules:
    """``Annotated`` marker applying the rules to a plain ``dataclasses.dataclass`` (its own fields;
    nested plain dataclasses keep pydantic's defaults: declare them with :func:`lio_config`)."""

    def __get_pydantic_core_schema__(self, source: Any, handler: Any) -> Any:
        schema = copy.deepcopy(handler.resolve_ref_schema(handler(source)))
        _yaml_rules(schema)
        return schema


def _located_post_init(post_init: Any) -> Any:
    """``__post_init__`` whose :class:`LioError` becomes a pydantic error, so that pydantic locates
    it in a nested config (``trainer.threads``); :func:`_lio_error` turns it back."""

    @functools.wraps(post_init)
    def __post_init__(self: Any, *args: Any) -> None:
        try:
            post_init(self, *args)
        except LioError as exc:
            raise PydanticCustomError("lio_error", "{message}", {"message": str(exc), "error": exc}) from None

    return __post_init__


@typing_extensions.dataclass_transform(frozen_default=True, field_specifiers=(dataclasses.field, Field))
def lio_config(cls: type[T]) -> type[T]:
    """Declare a frozen config dataclass validated by pydantic with the module's rules; a bad
    value at construction raises :class:`LioError` naming the field."""
    cls.__get_pydantic_core_schema__ = classmethod(_core_schema_hook)  # type: ignore[attr-defined]
    if "__post_init__" in cls.__dict__:
        cls.__post_init__ = _located_post_init(cls.__dict__["__post_init__"])  # type: ignore[attr-defined]
    out = pydantic.dataclasses.dataclass(cls, frozen=True, config=_CONFIG)
    init = out.__init__

    @functools.wraps(init)
    def __init__(self: Any, *args: Any, **kwargs: Any) -> None:
        try:
            init(self, *args, **kwargs)
        except ValidationError as exc:
            raise _lio_error(out, exc, "", None) from None

    out.__init__ = __init__  # type: ignore[method-assign]
    return cast("type[T]", out)  # pydantic types the result as its own PydanticDataclass


def is_lio_config(cls: Any) -> bool:
    """Whether ``cls`` was declared with :func:`lio_config`."""
    hook = getattr(cls, "__dict__", {}).get("__get_pydantic_core_schema__")
    return pydantic.dataclasses.is_pydantic_dataclass(cls) and getattr(hook, "__func__", None) is _core_schema_hook


@functools.cache
def _adapter(cls: type) -> TypeAdapter:
    if is_lio_config(cls):
        return TypeAdapter(cls)
    if not dataclasses.is_dataclass(cls):
        raise TypeError(f"{cls!r} is not a dataclass")
    # a run-time Annotated of a class variable is not a static type form
    return TypeAdapter(Annotated[cls, _PlainDataclassRules()])  # type: ignore[arg-type]


def from_dict(cls: type[T], data: Any, *, where: str = "", path: str | Path | None = None) -> T:
    """Validate mapping ``data`` (``None``: all defaults) into config class ``cls``.

    ``where`` prefixes the key path in errors (the YAML section), ``path`` names the file."""
    p = None if path is None else str(path)
    try:
        # functools.cache types its arguments as Hashable, which mypy does not see type[T] as
        return _adapter(cls).validate_python({} if data is None else data)  # type: ignore[arg-type]
    except ValidationError as exc:
        raise _lio_error(cls, exc, where, p) from None
    except LioError as exc:  # a cross-field rule in __post_init__
        if exc.path is None and p is not None:
            raise LioError(str(exc), path=p) from None
        raise


# ------------------------------------------------------------------------------------------------
# pydantic's ValidationError -> one LioError


def _strip(tp: Any) -> Any:
    """``tp`` without ``Annotated`` and ``Optional`` wrappers."""
    while True:
        if typing.get_origin(tp) is Annotated:
            tp = typing.get_args(tp)[0]
            continue
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        if typing.get_origin(tp) in (typing.Union, types.UnionType) and len(args) == 1:
            tp = args[0]
            continue
        return tp


def _is_union(tp: Any) -> bool:
    return typing.get_origin(tp) in (typing.Union, types.UnionType)


def _init_fields(cls: type) -> list[str]:
    return [f.name for f in dataclasses.fields(cls) if f.init]


def _locate(cls: type, loc: tuple) -> tuple[str, Any, Any, bool]:
    """Dotted key path of pydantic's ``loc``, the type there, the dataclass holding it, and whether
    the error is one member of a union failing (pydantic adds the member's tag to ``loc``)."""
    key, tp, owner, union_member = "", cls, cls, False
    for item in loc:
        tp = _strip(tp)
        union_member = False
        if isinstance(item, int):
            key += f"[{item}]"
            args = typing.get_args(tp)
            fixed = typing.get_origin(tp) is tuple and args and args[-1] is not Ellipsis
            tp = (args[item] if item < len(args) else Any) if fixed else (args[0] if args else Any)
        elif _is_union(tp):  # a tag naming the member that failed, not a key
            members = [a for a in typing.get_args(tp) if a is not type(None)]
            tp = next((m for m in members if getattr(_strip(m), "__name__", None) == item), Any)
            union_member = True
        else:
            key += f".{item}" if key else str(item)
            if dataclasses.is_dataclass(tp):
                owner, tp = tp, _field_types(tp).get(item, Any)
            else:
                tp = Any
    return key, tp, owner, union_member


def _field_types(cls: type) -> dict[str, Any]:
    try:
        return typing.get_type_hints(cls, include_extras=True)
    except Exception:  # a class whose annotations do not resolve here (defined in a function)
        fields = getattr(cls, "__pydantic_fields__", {})
        return {name: info.annotation for name, info in fields.items()}


def _type_name(tp: Any) -> str:
    tp = _strip(tp)
    if _is_union(tp):
        return " | ".join(_type_name(a) for a in typing.get_args(tp))
    return getattr(tp, "__name__", None) or str(tp).replace("typing.", "")


_MESSAGES = {
    "int_type": "expected an integer",
    "int_parsing": "expected an integer",
    "int_from_float": "expected an integer",
    "float_type": "expected a number",
    "float_parsing": "expected a number",
    "bool_type": "expected true/false",
    "bool_parsing": "expected true/false",
    "string_type": "expected a string",
    "path_type": "expected a path",
    "tuple_type": "expected a list",
    "list_type": "expected a list",
    "dict_type": "expected a mapping",
    "dataclass_type": "expected a mapping",
    "finite_number": "must be a finite number",
}
_BOUNDS = {
    "greater_than": ("gt", ">"),
    "greater_than_equal": ("ge", ">="),
    "less_than": ("lt", "<"),
    "less_than_equal": ("le", "<="),
}


def _message(err: Mapping[str, Any], tp: Any, owner: type) -> str:
    kind, value = err["type"], err.get("input")
    got = f", got {value!r}"
    if kind in ("extra_forbidden", "unexpected_keyword_argument"):
        return f"unknown key (known: {', '.join(_init_fields(owner))})"
    if kind in ("missing", "missing_argument"):
        return "required key is missing"
    if kind == "literal_error":
        return f"must be one of {list(typing.get_args(_strip(tp)))}{got}"
    if kind in _BOUNDS:
        name, op = _BOUNDS[kind]
        return f"must be {op} {err['ctx'][name]}{got}"
    if kind in ("too_short", "too_long"):
        n = len(typing.get_args(_strip(tp)))
        return f"expected {n} items, got {len(value)}" if isinstance(value, (list, tuple)) else err["msg"]
    if kind in ("dataclass_type", "dict_type"):
        return f"{_MESSAGES[kind]}, got {type(value).__name__}"
    if kind in _MESSAGES:
        return _MESSAGES[kind] + got
    return err["msg"][:1].lower() + err["msg"][1:] + got


def _lio_error(cls: type, exc: ValidationError, where: str, path: str | None) -> LioError:
    """The first error of ``exc`` as a :class:`LioError` naming ``where``-prefixed key path and file."""
    located = []
    for err in exc.errors(include_url=False):
        loc = tuple(err["loc"])
        if err["type"] == "missing" and loc and isinstance(loc[-1], int):
            loc, err = loc[:-1], {**err, "type": "too_short"}  # a fixed-length tuple one item short
        located.append((err, loc, *_locate(cls, loc)))
    # a union whose members all failed shows one error per member: prefer an error inside a member
    # (a nested config's bad key) to the union's "expected A | B"
    err, loc, key, tp, owner, union_member = next((e for e in located if not e[-1]), located[0])
    if err["type"] == "lio_error":  # a cross-field rule of the config at ``key``
        inner = err["ctx"]["error"]
        if inner.path is not None:
            return inner
        key = ".".join(k for k in (key, inner.field) if k)
        msg = str(inner).removeprefix(f"{inner.field}: ") if inner.field else str(inner)
    elif union_member:
        key, tp, owner, _ = _locate(cls, loc[:-1])
        msg = f"expected {_type_name(tp)}, got {err.get('input')!r}"
    else:
        msg = _message(err, tp, owner)
    field = ".".join(k for k in (where, key) if k).replace(".[", "[") or None
    return LioError(msg, path=path, field=field)


# ------------------------------------------------------------------------------------------------
# files and plain data


def to_dict(obj: Any) -> Any:
    """Plain YAML/JSON-ready form of a (nested) config dataclass."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: to_dict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (list, tuple)):
        return [to_dict(v) for v in obj]
    if isinstance(obj, Path):
        return str(obj)
    return obj


@functools.cache
def _yaml_loader() -> type:
    """PyYAML's safe loader with YAML 1.2's floats and booleans: ``3e-4`` and ``1E5`` are numbers (YAML 1.1,
    PyYAML's default, reads an exponent without a dot as a string), and only ``true`` / ``false`` are
    booleans (YAML 1.1 also reads ``on``, ``off``, ``yes``, ``no``: ``zupt: {mode: off}`` is the string)."""
    import re

    import yaml

    class Loader(yaml.SafeLoader):
        def construct_mapping(self, node: Any, deep: bool = False) -> dict:
            seen: set[Any] = set()
            for key_node, _ in node.value:
                key = self.construct_object(key_node, deep=True)
                if key in seen:
                    raise yaml.constructor.ConstructorError(None, None, f"duplicate key {key!r}", key_node.start_mark)
                seen.add(key)
            return super().construct_mapping(node, deep=deep)

    Loader.yaml_implicit_resolvers = {
        k: [(tag, rx) for tag, rx in v if tag != "tag:yaml.org,2002:bool"]
        for k, v in yaml.SafeLoader.yaml_implicit_resolvers.items()
    }
    Loader.add_implicit_resolver(
        "tag:yaml.org,2002:bool", re.compile(r"^(?:true|True|TRUE|false|False|FALSE)$"), list("tTfF")
    )

    pattern = re.compile(
        r"""^(?:[-+]?(?:[0-9][0-9_]*)\.[0-9_]*(?:[eE][-+]?[0-9]+)?
        |[-+]?(?:[0-9][0-9_]*)(?:[eE][-+]?[0-9]+)
        |\.[0-9_]+(?:[eE][-+]?[0-9]+)?
        |[-+]?\.(?:inf|Inf|INF)
        |\.(?:nan|NaN|NAN))$""",
        re.X,
    )
    Loader.add_implicit_resolver("tag:yaml.org,2002:float", pattern, list("-+0123456789."))
    return Loader


def read_yaml(path: str | Path) -> dict:
    """Read one YAML mapping file as it is (YAML 1.2 floats: ``3e-4`` is a number); :class:`LioError` for
    a missing file, a syntax error, a duplicate key or a top level that is not a mapping."""
    import yaml

    path = Path(path)
    if path.is_dir():
        raise LioError("is a folder, not a YAML config file", path=path)
    if not path.is_file():
        raise LioError("no such config file", path=path)
    try:
        data = yaml.load(path.read_text(), Loader=_yaml_loader())  # a yaml.SafeLoader subclass
    except UnicodeDecodeError:
        raise LioError("not a text file; expected a YAML config", path=path) from None
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        line = f" at line {mark.line + 1}" if mark is not None else ""
        problem = getattr(exc, "problem", "") or ""
        what = problem if problem.startswith("duplicate key") else "invalid YAML"
        raise LioError(f"{what}{line}", path=path) from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise LioError("top level must be a mapping", path=path)
    return data


def merge_overrides(base: dict, overrides: dict) -> dict:
    """``overrides`` over ``base``: mappings merge key by key, every other value replaces."""
    out = dict(base)
    for key, value in overrides.items():
        if isinstance(value, dict) and isinstance(out.get(key), dict):
            out[key] = merge_overrides(out[key], value)
        else:
            out[key] = value
    return out


def load_yaml(path: str | Path, _chain: tuple[Path, ...] = ()) -> dict:
    """A YAML configuration: a file, or a shipped configuration's name (:func:`lio.resources.config_file`).

    A top-level ``base: REF`` composes: the base (a path relative to this file's folder, or a shipped name)
    is read first and this file's keys are merged over it (:func:`merge_overrides`)."""
    from lio.resources import config_file

    path = config_file(path)
    data = read_yaml(path)
    ref = data.pop("base", None)
    if ref is None:
        return data
    if not isinstance(ref, str) or not ref:
        raise LioError("expected the path or the name of a YAML config", path=path, field="base")
    local = path.parent / ref
    base_path = config_file(local if local.is_file() else ref)
    if base_path.resolve() in _chain or base_path.resolve() == path.resolve():
        raise LioError(f"{ref!r} includes itself", path=path, field="base")
    if not base_path.is_file():
        raise LioError(f"no such config file or shipped config {ref!r}", path=path, field="base")
    return merge_overrides(load_yaml(base_path, (*_chain, path.resolve())), data)


def parse_override(text: str) -> tuple[str, Any]:
    """``--set key.path=value`` -> (``key.path``, the value read as YAML: ``3e-4`` a number, ``[1, 2]`` a list)."""
    import yaml

    key, sep, value = text.partition("=")
    if not sep or not key or any(not part.isidentifier() for part in key.split(".")):
        raise LioError(f"--set expects KEY.PATH=VALUE, got {text!r}", field="--set")
    try:
        return key, yaml.load(value, Loader=_yaml_loader())
    except yaml.YAMLError:
        raise LioError(f"--set {key}: the value {value!r} is not valid YAML", field="--set") from None


def apply_overrides(doc: dict, settings: Sequence[str]) -> dict:
    """``doc`` with each ``KEY.PATH=VALUE`` of ``settings`` set (:func:`parse_override`), nested mappings created."""
    for text in settings:
        key, value = parse_override(text)
        nested: Any = value
        for part in reversed(key.split(".")):
            nested = {part: nested}
        doc = merge_overrides(doc, nested)
    return doc


__all__ = [
    "lio_config",
    "is_lio_config",
    "from_dict",
    "to_dict",
    "load_yaml",
    "read_yaml",
    "merge_overrides",
    "parse_override",
    "apply_overrides",
    "PositiveFloat",
    "NonNegativeFloat",
    "PositiveInt",
    "NonNegativeInt",
    "Probability",
    "Vector3",
]
