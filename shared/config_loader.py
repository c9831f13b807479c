"""YAML -> validated, frozen dataclasses, with errors that name the file, the field and the expectation.

A config dataclass declares its fields with types and defaults; `load_dataclass` walks the YAML mapping
against them (nested dataclasses, lists, tuples, optionals, literals, numbers with optional bounds and names
from a registry given in field metadata, and `tagged` fields: one of several dataclasses chosen by the
mapping's `kind`) and raises ConfigError on the first mismatch or on an unknown key.
"""

from __future__ import annotations

import dataclasses
import reprlib
import types
import typing
from collections.abc import Callable, Collection, Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

from shared.errors import ConfigError

T = TypeVar("T")


def bounded(default: Any, lo: float | None = None, hi: float | None = None, **kw: Any) -> Any:
    """A dataclass field with an allowed closed range, checked on load."""
    return dataclasses.field(default=default, metadata={"lo": lo, "hi": hi}, **kw)


def one_of(default: Any, choices: Collection[Any], **kw: Any) -> Any:
    """A dataclass field whose value must be one of `choices`, checked on load as a Literal is: for names that
    live in a registry (a Literal would repeat them), e.g. the forecaster kinds. `choices` is read at each
    load, not copied, so a registry's dict passed here stays the one list of names."""
    return dataclasses.field(default=default, metadata={"choices": choices}, **kw)


def tagged(table: Mapping[str, type], default: str, tag: str = "kind") -> Any:
    """A dataclass field holding one of several dataclasses, chosen by the value of the mapping's `tag` key
    (`default` when the key is absent) in `table` (tag value -> dataclass, whose own fields include `tag`).
    The field's default is `table[default]()`. The caller gives the table, so the loader needs to know
    none of the types."""
    return dataclasses.field(default_factory=table[default], metadata={"tagged": (tag, default, table)})


MAX_CONFIG_CHARS = 1 << 20
MAX_FLOW_DEPTH = 64


def _flow_depth(text: str) -> int:
    """The deepest nesting of YAML flow collections ([...], {...}) in `text`, counting brackets anywhere."""
    depth = deepest = 0
    for ch in text:
        if ch in "[{":
            depth += 1
            deepest = max(deepest, depth)
        elif ch in "]}":
            depth = max(depth - 1, 0)
    return deepest


MAX_EXPANDED_NODES = 100_000  # a config holds a few hundred values; a billion laughs holds 10^9


def expanded_size(node: yaml.Node, limit: int) -> int:
    """How many values `node` stands for once its aliases are expanded (a node reached twice counts
    twice), counted over the graph without expanding it; stops as soon as the count passes `limit`. A
    recursive alias counts as more than `limit`."""
    sizes: dict[int, int] = {}

    def size(n: yaml.Node) -> int:
        key = id(n)
        if key in sizes:
            if sizes[key] < 0:  # still being counted: the node contains itself
                return limit + 1
            return sizes[key]
        sizes[key] = -1
        total = 1
        children: list[yaml.Node] = []
        if isinstance(n, yaml.SequenceNode):
            children = list(n.value)
        elif isinstance(n, yaml.MappingNode):
            children = [c for pair in n.value for c in pair]
        for c in children:
            total += size(c)
            if total > limit:
                break
        sizes[key] = total
        return total

    return size(node)


def _load_bounded(text: str, p: Path) -> Any:
    """`yaml.safe_load(text)`, refusing a document whose aliases expand beyond MAX_EXPANDED_NODES values
    (PyYAML shares an aliased node, but walking or printing the result expands it: a "billion laughs"
    takes gigabytes)."""
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None
        if expanded_size(node, MAX_EXPANDED_NODES) > MAX_EXPANDED_NODES:
            raise ConfigError(f"{p}: not valid YAML: its aliases (*name) expand to more than "
                              f"{MAX_EXPANDED_NODES} values")
        return loader.construct_document(node)
    finally:
        loader.dispose()


def read_yaml(path: str | Path) -> dict[str, Any]:
    """The top-level mapping of a YAML file; ConfigError if unreadable or not a mapping."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise ConfigError(f"{p}: cannot read config file ({exc.strerror})") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(f"{p}: not UTF-8 text (byte {exc.start})") from None
    if len(text) > MAX_CONFIG_CHARS:
        raise ConfigError(f"{p}: {len(text)} characters: a config file is at most {MAX_CONFIG_CHARS}")
    if _flow_depth(text) > MAX_FLOW_DEPTH:
        # PyYAML parses nesting recursively: 20 000 '[' take it most of a second to refuse (found by `coop fuzz`)
        raise ConfigError(f"{p}: not valid YAML: nested deeper than {MAX_FLOW_DEPTH} levels")
    try:
        data = _load_bounded(text, p)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{p}: not valid YAML: {exc}") from None
    except RecursionError:  # found by `coop fuzz`: PyYAML parses nesting recursively
        raise ConfigError(f"{p}: not valid YAML: nested too deeply") from None
    except ValueError as exc:  # found by `coop fuzz`: e.g. an integer of more than 4300 digits
        raise ConfigError(f"{p}: not valid YAML: {str(exc)[:120]}") from None
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise ConfigError(f"{p}: expected a mapping at the top level, got {type(data).__name__}")
    return data


_REPR = reprlib.Repr()
_REPR.maxlevel, _REPR.maxstring, _REPR.maxother = 2, 60, 60


def _shown(value: Any) -> str:
    """`repr(value)` cut short (a few items of a list, 60 characters of a string): an error stays one line."""
    return _REPR.repr(value)


def _describe(tp: Any) -> str:
    if isinstance(tp, type):
        return tp.__name__
    return str(tp).replace("typing.", "")


def _convert(value: Any, tp: Any, where: str, meta: dict[str, Any] | None = None) -> Any:
    origin = get_origin(tp)
    if tp is Any:
        return value
    if meta and "tagged" in meta:
        tag, default, table = meta["tagged"]
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        chosen = value.get(tag, default)
        if not isinstance(chosen, str) or chosen not in table:
            raise ConfigError(f"{where}.{tag}: expected one of {list(table)}, got {_shown(chosen)}")
        return _build(table[chosen], value, where)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where, meta)
            except ConfigError as exc:
                errors.append(str(exc))
        raise ConfigError(errors[0] if len(errors) == 1 else f"{where}: expected {_describe(tp)}, got {_shown(value)}")
    if origin is Literal:
        if value not in get_args(tp):
            raise ConfigError(f"{where}: expected one of {list(get_args(tp))}, got {_shown(value)}")
        return value
    if dataclasses.is_dataclass(tp):
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        return _build(tp, value, where)  # type: ignore[arg-type]
    if origin in (list, tuple):
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {type(value).__name__}")
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                raise ConfigError(f"{where}: expected a list of {len(args)} items, got {len(value)}")
            return tuple(_convert(v, a, f"{where}[{i}]", meta) for i, (v, a) in enumerate(zip(value, args)))
        item = args[0] if args else Any
        items = [_convert(v, item, f"{where}[{i}]", meta) for i, v in enumerate(value)]
        return tuple(items) if origin is tuple else items
    if origin is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{where}: expected a mapping, got {type(value).__name__}")
        kt, vt = get_args(tp) or (Any, Any)
        return {_convert(k, kt, where): _convert(v, vt, f"{where}.{k}") for k, v in value.items()}
    if tp is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: expected true or false, got {_shown(value)}")
        return value
    if tp in (int, float):
        ok = isinstance(value, int) if tp is int else isinstance(value, (int, float))
        if isinstance(value, bool) or not ok:
            raise ConfigError(f"{where}: expected {'an integer' if tp is int else 'a number'}, got {_shown(value)}")
        try:
            value = tp(value)
        except OverflowError:  # found by `coop fuzz`: an integer too large for a float
            raise ConfigError(f"{where}: expected a finite number, got an integer of {value.bit_length()} bits") from None
        if value != value or value in (float("inf"), float("-inf")):
            raise ConfigError(f"{where}: expected a finite number, got {_shown(value)}")
        lo = (meta or {}).get("lo")
        hi = (meta or {}).get("hi")
        if lo is not None and value < lo:
            raise ConfigError(f"{where}: expected a value >= {lo}, got {value}")
        if hi is not None and value > hi:
            raise ConfigError(f"{where}: expected a value <= {hi}, got {value}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: expected a string, got {_shown(value)}")
        if "\0" in value:  # found by `coop fuzz`: no name or path may hold one (the OS refuses them)
            raise ConfigError(f"{where}: expected a string without NUL characters")
        return value
    raise ConfigError(f"{where}: unsupported type {_describe(tp)}")


def _build(cls: type[T], data: dict[str, Any], where: str) -> T:
    hints = get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = [k for k in data if k not in fields]
    if unknown:
        inside = f"{where}: " if where else ""  # a top-level key: the file name alone says where
        raise ConfigError(f"{inside}unknown field '{unknown[0]}' (allowed: {', '.join(fields)})")
    kwargs = {}
    for name, f in fields.items():
        sub = f"{where}.{name}" if where else name
        if name in data:
            kwargs[name] = _convert(data[name], hints[name], sub, dict(f.metadata))
            choices = f.metadata.get("choices")
            if choices is not None and kwargs[name] not in choices:
                raise ConfigError(f"{sub}: expected one of {list(choices)}, got {_shown(kwargs[name])}")
        elif f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
            raise ConfigError(f"{where or 'top level'}: missing required field '{name}'")
    try:
        obj = cls(**kwargs)
    except ValueError as exc:  # __post_init__ cross-field checks
        raise ConfigError(f"{where or 'top level'}: {exc}") from None
    return obj


def load_dataclass(cls: type[T], data: dict[str, Any], source: str | Path) -> T:
    """Build `cls` from a mapping; ConfigError messages start with `source` (the file name)."""
    try:
        return _build(cls, data, "")
    except ConfigError as exc:
        raise ConfigError(f"{source}: {exc}") from None


LOADER_GROUP = "coop.config_loaders"


def registered_loaders() -> dict[str, Callable[[str | Path], Any]]:
    """The config loaders the packages register in the `coop.config_loaders` entry-point group of
    pyproject.toml, by name (each takes a YAML path and returns its config, or raises ConfigError): how a
    tool in shared/ (`coop fuzz`) reaches a package's config without importing that package by name."""
    from importlib.metadata import entry_points

    return {ep.name: ep.load() for ep in entry_points(group=LOADER_GROUP)}


def load_file(cls: type[T], path: str | Path) -> T:
    """Read a YAML file and build `cls` from it."""
    return load_dataclass(cls, read_yaml(path), path)
