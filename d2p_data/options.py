"""Helpers shared by every stage's frozen options dataclass.

Field docstrings (a string literal right after a field) are the single source of help
text: the CLI and docs read them from here, so they never drift from the code.
"""

from __future__ import annotations

import ast
import dataclasses
import functools
import inspect
import math
import types
import typing
from typing import Any, Literal, TypeVar, get_args, get_origin

from .errors import InputError

OptionsT = TypeVar("OptionsT")


def options_to_dict(opts: Any) -> dict[str, Any]:
    """Every field, a nested options dataclass (a backend's settings) as a mapping of its own."""
    return {f.name: _nested(getattr(opts, f.name), options_to_dict) for f in dataclasses.fields(opts)}


def _nested(value: Any, convert) -> Any:
    return convert(value) if dataclasses.is_dataclass(value) else value


@functools.cache
def nested_options(cls: type) -> dict[str, type]:
    """The fields of an options dataclass that are options dataclasses themselves (a backend's
    settings), with their types: read from a mapping, layered key by key, flagged with a prefix."""
    hints = typing.get_type_hints(cls)
    return {f.name: hints[f.name] for f in dataclasses.fields(cls) if dataclasses.is_dataclass(hints[f.name])}


def check_bounds(opts: Any, bounds: dict[str, tuple[float, float]]) -> None:
    """Raise ValueError naming the first field outside its closed interval [lo, hi]: every
    numeric option is checked when the options are read, never when a stage first uses it."""
    for name, (lo, hi) in bounds.items():
        value = getattr(opts, name)
        if not lo <= value <= hi:
            raise ValueError(f"{name} must be in [{lo!r}, {hi!r}], got {value!r}")


def runtime_option(default: Any) -> Any:
    """A field that says how to run, not what to compute (a thread count): changing it must
    not change a result, so it is left out of the options hash and never reruns a stage."""
    return dataclasses.field(default=default, metadata={"runtime": True})


def result_options(opts: Any) -> dict[str, Any]:
    """The options a stage's result depends on: every field but the runtime ones."""
    return {
        f.name: _nested(getattr(opts, f.name), result_options)
        for f in dataclasses.fields(opts)
        if not f.metadata.get("runtime")
    }


@functools.cache
def _class_nodes(filename: str) -> dict[str, ast.ClassDef]:
    """Every class statement of a source file, by qualified name. One parse per module:
    inspect.getsource parses the whole module again for each class it is asked for, which
    took 57 ms of every command's start for the stages' options."""
    try:
        with open(filename, encoding="utf-8") as fh:
            tree = ast.parse(fh.read(), filename)
    except (OSError, SyntaxError, UnicodeDecodeError):
        return {}
    found: dict[str, ast.ClassDef] = {}

    def visit(body: list[ast.stmt], prefix: str) -> None:
        for node in body:
            if isinstance(node, ast.ClassDef):
                found[prefix + node.name] = node
                visit(node.body, f"{prefix}{node.name}.")

    visit(tree.body, "")
    return found


def _class_node(klass: type) -> ast.ClassDef | None:
    try:
        filename = inspect.getsourcefile(klass)
    except TypeError:  # a class defined in C, or in a module without a file
        return None
    return _class_nodes(filename).get(klass.__qualname__) if filename else None


@functools.cache
def field_docs(cls: type) -> dict[str, str]:
    """Attribute docstrings of a dataclass, by field name."""
    docs: dict[str, str] = {}
    for klass in reversed(cls.__mro__):
        if not dataclasses.is_dataclass(klass):
            continue
        node = _class_node(klass)
        if node is None:
            continue
        body = node.body
        for node, following in zip(body, body[1:]):
            if (
                isinstance(node, ast.AnnAssign)
                and isinstance(node.target, ast.Name)
                and isinstance(following, ast.Expr)
                and isinstance(following.value, ast.Constant)
                and isinstance(following.value.value, str)
            ):
                docs[node.target.id] = " ".join(following.value.value.split())
    return docs


def field_help(cls: type, name: str) -> str:
    return field_docs(cls).get(name, "")


def _type_name(tp: Any) -> str:
    if get_origin(tp) is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", str(tp))


def coerce_value(tp: Any, value: Any, where: str) -> Any:
    """Check (and gently coerce: int -> float) one value against a field type."""
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return coerce_value(arg, value, where)
            except InputError as exc:
                errors.append(exc)
        raise InputError(f"{where}: expected {' or '.join(_type_name(a) for a in args)}, got {value!r}")
    if origin is Literal:
        if value not in get_args(tp):
            raise InputError(f"{where}: expected {_type_name(tp)}, got {value!r}")
        return value
    if origin is dict or tp is dict:
        if not isinstance(value, dict) or not all(isinstance(k, str) for k in value):
            raise InputError(f"{where}: expected a mapping with string keys, got {value!r}")
        return dict(value)
    if origin in (tuple, list):
        if not isinstance(value, (list, tuple)):
            raise InputError(f"{where}: expected a list, got {value!r}")
        (item_tp, *_rest) = get_args(tp) or (Any,)
        return tuple(coerce_value(item_tp, v, f"{where}[{i}]") for i, v in enumerate(value))
    if tp is Any:
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise InputError(f"{where}: expected a number, got {value!r}")
        if not math.isfinite(value):
            raise InputError(f"{where}: expected a finite number, got {value!r}")
        return float(value)
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise InputError(f"{where}: expected an integer, got {value!r}")
        return value
    if tp is bool:
        if not isinstance(value, bool):
            raise InputError(f"{where}: expected true or false, got {value!r}")
        return value
    if tp is str:
        if not isinstance(value, str):
            raise InputError(f"{where}: expected a string, got {value!r}")
        return value
    raise InputError(f"{where}: unsupported option type {tp!r}")


def options_from_dict(
    cls: type[OptionsT], data: dict[str, Any], *, where: str = "options", base: OptionsT | None = None
) -> OptionsT:
    """Build options from a mapping, rejecting unknown keys and wrong types.

    `base` supplies the values of keys that `data` does not set (category defaults). A field
    typed as an options dataclass (a backend's settings) takes a mapping, read the same way
    over that field's default."""
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}  # type: ignore[arg-type]
    unknown = sorted(set(data) - set(fields))
    if unknown:
        renamed = getattr(cls, "RENAMED", {}).get(unknown[0])
        raise InputError(
            f"{where}: unknown option {unknown[0]!r}" + (f" (it is {renamed!r} now)" if renamed else ""),
            hint="known options: " + ", ".join(sorted(fields)),
        )
    values = {name: getattr(base, name) for name in fields} if base is not None else {}
    nested = nested_options(cls)
    for key, value in data.items():
        if key in nested:
            if not isinstance(value, dict):
                raise InputError(f"{where}.{key}: expected a mapping of {key} settings, got {value!r}")
            inner = values.get(key, fields[key].default)
            values[key] = options_from_dict(nested[key], value, where=f"{where}.{key}", base=inner)
        else:
            values[key] = coerce_value(hints[key], value, f"{where}.{key}")
    try:
        return cls(**values)
    except (TypeError, ValueError) as exc:
        raise InputError(f"{where}: {exc}") from None


def merge_layers(cls: type, layers: list[dict[str, Any]]) -> dict[str, Any]:
    """Option mappings of several layers (category preset, manifest, command line), later
    layers winning key by key, also inside a nested options dataclass's mapping."""
    nested = nested_options(cls)
    merged: dict[str, Any] = {}
    for layer in layers:
        for key, value in layer.items():
            if key in nested and isinstance(value, dict) and isinstance(merged.get(key), dict):
                merged[key] = {**merged[key], **value}
            else:
                merged[key] = value
    return merged
