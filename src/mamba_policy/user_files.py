"""The one way in for the YAML files a user hands us (camera files, policy and train presets, experiment files,
cluster profiles): read with limits, then checked against a typed schema made from the dataclass the file fills.

A careless or hostile file must end at once in one line naming the file and its line and column, or the key and
what was expected. So aliases may expand to at most :data:`MAX_EXPANDED_NODES` values and nesting (through
aliases too) may go :data:`MAX_DEPTH` levels deep: a "billion laughs" file would otherwise hang or exhaust memory
wherever it is hashed or copied, and deep nesting overflows the parser's stack. Keys may not repeat (the later
one would silently win). Values are type-checked by OmegaConf structured configs against the dataclass, which
stays the one source of truth: a fractional width is refused, never truncated.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import re
import sys
import types
import typing
from pathlib import Path
from typing import Any, Literal, Mapping, Optional, Union

import yaml

MAX_DEPTH = 64  # levels of nesting; our deepest file (an experiment) has 5
MAX_EXPANDED_NODES = 10_000  # values after aliases are expanded; our largest preset has a few hundred

_Base = getattr(yaml, "CSafeLoader", yaml.SafeLoader)
_OPEN = (yaml.BlockMappingStartToken, yaml.BlockSequenceStartToken, yaml.FlowMappingStartToken,
         yaml.FlowSequenceStartToken)
_CLOSE = (yaml.BlockEndToken, yaml.FlowMappingEndToken, yaml.FlowSequenceEndToken)
_MERGE_TAG = "tag:yaml.org,2002:merge"


class UserFileError(ValueError):
    """A file the user handed us is not what it must be; the message names the file and where."""


def _where(what: str, source: str, mark: Any = None) -> str:
    at = f"{what} {source}" if what else str(source)
    if mark is not None:
        at += f", line {mark.line + 1}, column {mark.column + 1}"
    return at


class _Loader(_Base):  # type: ignore[misc, valid-type]
    """Safe YAML with YAML 1.2 exponents (``1e-4`` is a number, as OmegaConf reads it) and the limits above,
    checked on the composed node graph before any value is built."""

    source = ""
    what = ""

    def construct_document(self, node: yaml.Node) -> Any:
        _check_graph(node, self.what, self.source)
        return super().construct_document(node)


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:[0-9][0-9_]*)(?:\.[0-9_]*)?[eE][-+]?[0-9]+$"),
    list("-+0123456789"))


def _children(node: yaml.Node) -> list[yaml.Node]:
    if isinstance(node, yaml.SequenceNode):
        return list(node.value)
    if isinstance(node, yaml.MappingNode):
        return [n for pair in node.value for n in pair]
    return []


def _check_graph(root: yaml.Node, what: str, source: str) -> None:
    """Expanded size and depth of every node, without recursion (aliases share nodes, so each is measured
    once); a cycle, a repeated key, too many values or too deep a nesting is an error naming its line."""
    memo: dict[int, tuple[int, int]] = {}
    on_path: set[int] = set()
    stack: list[tuple[yaml.Node, bool]] = [(root, False)]
    while stack:
        node, done = stack.pop()
        key = id(node)
        if done:
            on_path.discard(key)
            kids = _children(node)
            size = 1 + sum(memo[id(k)][0] for k in kids)
            depth = 1 + max((memo[id(k)][1] for k in kids), default=0)
            memo[key] = (size, depth)
            if size > MAX_EXPANDED_NODES:
                raise UserFileError(f"{_where(what, source, node.start_mark)}: YAML aliases expand to more than "
                                    f"{MAX_EXPANDED_NODES} values (an alias bomb?); write the values out instead")
            if depth > MAX_DEPTH:
                raise UserFileError(f"{_where(what, source, node.start_mark)}: nested more than {MAX_DEPTH} "
                                    "levels deep (through aliases)")
            continue
        if key in memo:
            continue
        if key in on_path:
            raise UserFileError(f"{_where(what, source, node.start_mark)}: a YAML alias refers to the value "
                                "that contains it")
        if isinstance(node, yaml.MappingNode):
            seen: set[str] = set()
            for k, _ in node.value:
                if isinstance(k, yaml.ScalarNode) and k.tag != _MERGE_TAG:
                    if k.value in seen:
                        raise UserFileError(f"{_where(what, source, k.start_mark)}: key {k.value!r} appears twice")
                    seen.add(k.value)
        on_path.add(key)
        stack.append((node, True))
        stack.extend((k, False) for k in _children(node) if id(k) not in memo)


def _check_nesting(text: str, what: str, source: str) -> None:
    """Nesting depth from the token stream (which the scanner makes without recursion), before the composer,
    which recurses, sees the file."""
    depth = 0
    for token in yaml.scan(text, Loader=_Base):
        if isinstance(token, _OPEN):
            depth += 1
            if depth > MAX_DEPTH:
                raise UserFileError(f"{_where(what, source, token.start_mark)}: nested more than {MAX_DEPTH} "
                                    "levels deep")
        elif isinstance(token, _CLOSE):
            depth -= 1


def parse_yaml(text: str, source: str, what: str = "") -> Any:
    """The plain value (dicts, lists, scalars) of YAML (or JSON) ``text``; ``source`` and ``what`` name it in
    errors ("camera file /x/cam.yaml, line 3, column 7: ...")."""
    try:
        _check_nesting(text, what, source)
        loader = _Loader(text)
        loader.source, loader.what = source, what
        try:
            return loader.get_single_data()
        finally:
            loader.dispose()
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        problem = err.problem or err.context or "not valid YAML"
        context = ""
        if err.context and err.problem:
            context = f" ({err.context}"
            if err.context_mark is not None and err.context_mark is not mark:
                context += f" at line {err.context_mark.line + 1}, column {err.context_mark.column + 1}"
            context += ")"
        raise UserFileError(f"{_where(what, source, mark)}: {problem}{context}") from None
    except yaml.reader.ReaderError as err:  # a control character, a bad encoding
        code = err.character if isinstance(err.character, int) else ord(str(err.character)[:1] or "\0")
        raise UserFileError(f"{_where(what, source)}: character #x{code:04x} at position {err.position} "
                            f"is not allowed in YAML ({err.reason})") from None
    except yaml.YAMLError as err:
        raise UserFileError(f"{_where(what, source)}: not valid YAML: {' '.join(str(err).split())}") from None
    except RecursionError:
        raise UserFileError(f"{_where(what, source)}: nested too deeply") from None


def read_yaml(path: str | Path, what: str = "") -> Any:
    """:func:`parse_yaml` of a file; a missing file stays a FileNotFoundError naming it."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError as err:
        raise UserFileError(f"{_where(what, str(path))}: not UTF-8 text (byte {err.start})") from None
    return parse_yaml(text, str(path), what)


def read_mapping(path: str | Path, what: str = "") -> dict:
    """:func:`read_yaml` of a file that must hold a mapping (an empty file is an empty one)."""
    data = read_yaml(path, what)
    if data is None:
        return {}
    if not isinstance(data, dict):
        raise UserFileError(f"{_where(what, str(path))} must hold a YAML mapping of settings, "
                            f"not {_kind_of(data)}")
    return data


# -- typed schemas -------------------------------------------------------------------------------------------

def _kind_of(value: Any) -> str:
    if isinstance(value, bool):
        return "true/false"
    return {dict: "a mapping", list: "a list", str: "a string", int: "an integer", float: "a number",
            type(None): "null"}.get(type(value), type(value).__name__)


def _shown(value: Any) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _optional_arg(t: Any) -> Any:
    """X for Optional[X] (or X | None), else None."""
    if typing.get_origin(t) in (Union, types.UnionType):
        args = [a for a in typing.get_args(t) if a is not type(None)]
        if len(args) == 1 and len(typing.get_args(t)) == 2:
            return args[0]
    return None


def _hints(cls: type) -> dict[str, Any]:
    return typing.get_type_hints(cls)


def _file_type(t: Any, f: dataclasses.Field | None = None) -> Any:
    """The type a file spells a field in: the field's ``metadata["file"]`` where the file's form differs from
    the Python one (a crop box is two lists), Literals as strings (checked after), dataclasses as schemas."""
    if f is not None and "file" in f.metadata:
        return f.metadata["file"]
    inner = _optional_arg(t)
    if inner is not None:
        return Optional[_file_type(inner)]
    origin = typing.get_origin(t)
    if origin is Literal:
        return str if all(isinstance(a, str) for a in typing.get_args(t)) else Any
    if dataclasses.is_dataclass(t):
        return file_schema(t)
    if origin is list:
        (arg,) = typing.get_args(t) or (Any,)
        return list[_file_type(arg)]
    if origin is dict:
        key, value = typing.get_args(t) or (str, Any)
        return dict[key, _file_type(value)]
    if t in (int, float, str, bool) or t is Any:
        return t
    return Any


@functools.cache
def file_schema(cls: type) -> type:
    """An OmegaConf structured-config dataclass with ``cls``'s fields, spelled as files spell them (see
    :func:`_file_type`); fields without a default are required (OmegaConf's ``???``)."""
    hints = _hints(cls)
    fields = []
    for f in dataclasses.fields(cls):
        ft = _file_type(hints[f.name], f)
        if f.default is not dataclasses.MISSING:
            default = f.default
            fields.append((f.name, ft, dataclasses.field(default=default if not isinstance(default, tuple)
                                                         else list(default))))
        elif f.default_factory is not dataclasses.MISSING:
            factory = f.default_factory
            fields.append((f.name, ft, dataclasses.field(default_factory=lambda fac=factory: _plain(fac()))))
        else:
            fields.append((f.name, ft, dataclasses.field(default="???")))
    return dataclasses.make_dataclass(f"{cls.__name__}File", fields)


def _plain(value: Any) -> Any:
    """Defaults as OmegaConf takes them: tuples as lists, dataclass instances as mappings, numpy values as
    Python ones."""
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        return {f.name: _plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
    if isinstance(value, (tuple, list)):
        return [_plain(v) for v in value]
    if hasattr(value, "dtype") and hasattr(value, "tolist"):  # a numpy scalar or array
        return value.tolist()
    return value


def _path_parts(key: str) -> list[str | int]:
    parts: list[str | int] = []
    for name, index in re.findall(r"([^.\[\]]+)|\[(\d+)\]", key):
        parts.append(int(index) if index else (int(name) if name.isdigit() else name))
    return parts


def type_at(cls: type, key: str) -> Any:
    """The declared type at a dotted ``key`` (``intrinsics.width``, ``down_dims[0]``) of a dataclass, or Any."""
    t: Any = cls
    for part in _path_parts(key):
        inner = _optional_arg(t)
        t = inner if inner is not None else t
        if isinstance(part, int):
            args = typing.get_args(t)
            t = args[0] if typing.get_origin(t) is list and args else Any
        elif dataclasses.is_dataclass(t):
            hints = _hints(t)
            if part not in hints:
                return Any
            f = next(f for f in dataclasses.fields(t) if f.name == part)
            t = f.metadata.get("file", hints[part])
        elif typing.get_origin(t) is dict:
            args = typing.get_args(t)
            t = args[1] if args else Any
        else:
            return Any
    return t


def expected(t: Any) -> str:
    """What a value of type ``t`` looks like in a file, in words."""
    inner = _optional_arg(t)
    if inner is not None:
        return f"{expected(inner)} or null"
    origin = typing.get_origin(t)
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(t))
    if origin is list:
        args = typing.get_args(t)
        return f"a list of {_plural(args[0]) if args else 'values'}"
    if origin is dict or t is dict:
        return "a mapping"
    if dataclasses.is_dataclass(t):
        return "a mapping with keys " + ", ".join(f.name for f in dataclasses.fields(t))
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}.get(t, "a value")


def _plural(t: Any) -> str:
    if typing.get_origin(t) is list:
        args = typing.get_args(t)
        return f"lists of {_plural(args[0]) if args else 'values'}"
    if dataclasses.is_dataclass(t):
        return "mappings"
    return {int: "integers", float: "numbers", str: "strings", bool: "true/false values"}.get(t, "values")


_MISSING_VALUE = object()


def _value_at(data: Any, key: str) -> Any:
    """The value at ``key`` as written (interpolations unresolved), or _MISSING_VALUE."""
    from omegaconf import OmegaConf

    try:
        if OmegaConf.is_config(data):
            data = OmegaConf.to_container(data, resolve=False)
        for part in _path_parts(key):
            data = data[part]
    except Exception:  # noqa: BLE001 - only a better message is at stake; the caller has the error
        return _MISSING_VALUE
    return data


def describe_config_error(err: Exception, schema: type, data: Any = None, prefix: str = "") -> str:
    """One phrase for an OmegaConf error against ``schema``: the key and what was expected, in the file's
    words (``intrinsics.width must be an integer, got 640.5``), instead of OmegaConf's node names."""
    from omegaconf.errors import ConfigKeyError, MissingMandatoryValue

    key = str(getattr(err, "full_key", "") or "")
    named = f"{prefix}{key}" if key else prefix.rstrip(".") or "the file"
    if isinstance(err, MissingMandatoryValue):
        return f"missing key {named} ({expected(type_at(schema, key))})"
    if isinstance(err, ConfigKeyError) and key:
        parts = _path_parts(key)
        parent = type_at(schema, ".".join(str(p) for p in parts[:-1])) if len(parts) > 1 else schema
        known = [f.name for f in dataclasses.fields(parent)] if dataclasses.is_dataclass(parent) else []
        return f"unknown key {named}" + (f"; known: {', '.join(known)}" if known else "")
    value = _value_at(data, key) if data is not None and key else _MISSING_VALUE
    if key and type_at(schema, key) is not Any:
        got = f", got {_kind_of(value)} {_shown(value)}" if value is not _MISSING_VALUE else ""
        return f"{named} must be {expected(type_at(schema, key))}{got}"
    lines = str(getattr(err, "msg", "") or err).splitlines()
    msg = " ".join(line.strip() for line in lines
                   if not line.strip().startswith(("full_key:", "object_type=", "reference_type=")))
    return f"{named}: {msg}" if key else msg


def check_literals(value: Any, cls: type, where: str, prefix: str = "") -> None:
    """Literal-typed fields (which OmegaConf reads as strings) hold one of their choices."""
    hints = _hints(cls)
    for f in dataclasses.fields(cls):
        t, v = hints[f.name], value.get(f.name) if isinstance(value, dict) else None
        if typing.get_origin(t) is Literal and v not in typing.get_args(t):
            raise UserFileError(f"{where}: {prefix}{f.name} must be {expected(t)}, got {_shown(v)}")
        if dataclasses.is_dataclass(t) and isinstance(v, dict):
            check_literals(v, t, where, f"{prefix}{f.name}.")


def merge_located(schema: type, data: Any) -> Any:
    """``OmegaConf.merge(OmegaConf.structured(schema), data)`` one top-level key at a time, so that an error
    inside a list (whose OmegaConf key is relative to the element) gets its full path, ``methods[1].overrides``,
    in its ``full_key``."""
    from omegaconf import DictConfig, OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    cfg = OmegaConf.structured(schema)
    for key in list(data.keys()):
        part = OmegaConf.masked_copy(data, [key]) if isinstance(data, DictConfig) else {key: data[key]}
        try:
            cfg = OmegaConf.merge(cfg, part)
        except OmegaConfBaseException as err:
            err.full_key = _locate(schema, str(key), part, err)  # type: ignore[attr-defined]
            raise
    return cfg


def _locate(schema: type, key: str, part: Any, err: Exception) -> str:
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    full = str(getattr(err, "full_key", "") or "")
    if full == key or full.startswith((key + ".", key + "[")):
        return full
    t = type_at(schema, key)
    t = _optional_arg(t) or t
    value = _value_at(part, key)
    args = typing.get_args(t)
    if typing.get_origin(t) is list and args and dataclasses.is_dataclass(args[0]) and isinstance(value, list):
        for i, element in enumerate(value):
            try:
                OmegaConf.merge(OmegaConf.structured(args[0]), element)
            except OmegaConfBaseException as inner:
                sub = str(getattr(inner, "full_key", "") or "")
                return f"{key}[{i}].{sub}" if sub else f"{key}[{i}]"
            except Exception:  # noqa: BLE001 - not a mapping: the element itself is wrong
                return f"{key}[{i}]"
    if full.isdigit():
        return f"{key}[{full}]"
    return f"{key}.{full}" if full else key


def validate(data: Mapping[str, Any], cls: type, where: str) -> dict[str, Any]:
    """``data`` checked against ``cls``'s file schema (unknown and missing keys, types, Literal choices);
    returns it as plain values with the defaults filled in. ``where`` names the file in errors."""
    from omegaconf import OmegaConf
    from omegaconf.errors import OmegaConfBaseException

    schema = file_schema(cls)
    if not isinstance(data, Mapping):
        raise UserFileError(f"{where} must hold a mapping of settings, not {_kind_of(data)}")
    try:
        cfg = merge_located(schema, data)
    except OmegaConfBaseException as err:
        raise UserFileError(f"{where}: {describe_config_error(err, cls, data)}") from None
    except (ValueError, TypeError) as err:  # a value OmegaConf cannot hold at all (a date, bytes)
        raise UserFileError(f"{where}: {' '.join(str(err).split())}") from None
    try:
        plain = OmegaConf.to_container(cfg, resolve=True, throw_on_missing=True)
    except OmegaConfBaseException as err:
        raise UserFileError(f"{where}: {describe_config_error(err, cls, data)}") from None
    check_literals(plain, cls, where)
    return plain  # type: ignore[return-value]


def non_finite(value: Any, key: str = "") -> tuple[str, float] | None:
    """The first key (dotted) of a dataclass, mapping or list holding a NaN or infinite float, with it."""
    if isinstance(value, float):
        return (key, value) if not math.isfinite(value) else None
    if dataclasses.is_dataclass(value) and not isinstance(value, type):
        items = [(f"{key}.{f.name}" if key else f.name, getattr(value, f.name)) for f in dataclasses.fields(value)]
    elif isinstance(value, Mapping):
        items = [(f"{key}.{k}" if key else str(k), v) for k, v in value.items()]
    elif isinstance(value, (list, tuple)):
        items = [(f"{key}[{i}]", v) for i, v in enumerate(value)]
    else:
        return None
    for sub, v in items:
        found = non_finite(v, sub)
        if found is not None:
            return found
    return None


__all__ = ["MAX_DEPTH", "MAX_EXPANDED_NODES", "UserFileError", "describe_config_error", "expected", "file_schema",
           "merge_located", "non_finite", "parse_yaml", "read_mapping", "read_yaml", "type_at", "validate"]


def check_int(name: str, value, low: int, high: int) -> int:
    """A numeric option inside its documented range, or a ValueError naming it: refused before any work
    (an absurd count would otherwise build its seeds or workers for minutes first); the commands' range check."""
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ValueError(f"{name} must be an integer in {low}..{high}, got {value!r}")
    return value


def run_command(parser, argv=None) -> int:
    """Parse ``argv`` and run the chosen subcommand's ``func``: its exit code, or 2 with the help when none is
    chosen. Bad input (arguments, files, overrides) ends in one line naming the problem and exit code 2;
    anything else keeps its traceback. Both the ``mamba-policy`` and the torch-free ``mamba-policy-edge``
    commands run through here."""
    args = parser.parse_args(argv)
    if not getattr(args, "func", None):
        parser.print_help()
        return 2
    try:
        return int(args.func(args) or 0)
    except Exception as err:  # noqa: BLE001 - only bad input is turned into a message, see _is_bad_input
        if not _is_bad_input(err):
            raise
        print(f"{parser.prog} {args.command}: error: {_one_line(err)}", file=sys.stderr)
        return 2


def _is_bad_input(err: Exception) -> bool:
    """Errors that mean the user's input is wrong, not a bug."""
    if isinstance(err, (ValueError, OSError)):
        return True
    return type(err).__module__.startswith("omegaconf")  # a bad override (unknown key, wrong type)


def _one_line(err: Exception) -> str:
    text = " ".join(str(err).split())
    if isinstance(err, OSError) and err.filename and str(err.filename) not in text:
        text = f"{err.filename}: {text}"
    return text or type(err).__name__
